#!/usr/bin/env python3
"""LAMMPS data file of the cooling granular gas (cases/hcs.toml) for
scripts/lammps/hcs.lmp: N unit spheres (d = 1, m = 1) placed by random
sequential addition without overlap in a periodic cube of volume fraction
phi, Gaussian velocities of variance 1 per component with the mean removed.

Usage: hcs_data.py N PHI SEED OUT
"""
import math
import random
import sys


def main():
    n, phi, seed, out = int(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
    rng = random.Random(seed)
    side = (n * math.pi / 6.0 / phi) ** (1.0 / 3.0)
    g = max(1, int(side))  # cells at least one diameter wide
    h = side / g
    cells = {}
    pos = []
    while len(pos) < n:
        p = [rng.random() * side for _ in range(3)]
        c = [min(g - 1, int(x / h)) for x in p]
        ok = True
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                for dz in (-1, 0, 1):
                    key = ((c[0] + dx) % g, (c[1] + dy) % g, (c[2] + dz) % g)
                    for q in cells.get(key, ()):
                        d2 = 0.0
                        for k in range(3):
                            d = p[k] - q[k]
                            d -= side * round(d / side)
                            d2 += d * d
                        if d2 < 1.0:
                            ok = False
                            break
                    if not ok:
                        break
                if not ok:
                    break
            if not ok:
                break
        if ok:
            pos.append(p)
            cells.setdefault(tuple(c), []).append(p)
    vel = [[rng.gauss(0.0, 1.0) for _ in range(3)] for _ in range(n)]
    mean = [sum(v[k] for v in vel) / n for k in range(3)]
    with open(out, "w") as f:
        f.write("cooling granular gas (scripts/lammps/hcs_data.py)\n\n")
        f.write(f"{n} atoms\n1 atom types\n\n")
        for a in "xyz":
            f.write(f"0 {side!r} {a}lo {a}hi\n")
        f.write("\nAtoms # sphere\n\n")
        for i, p in enumerate(pos):
            f.write(f"{i + 1} 1 1.0 1.909859317102744 {p[0]!r} {p[1]!r} {p[2]!r}\n")
        f.write("\nVelocities\n\n")
        for i, v in enumerate(vel):
            f.write(f"{i + 1} {v[0] - mean[0]!r} {v[1] - mean[1]!r} {v[2] - mean[2]!r} 0 0 0\n")


if __name__ == "__main__":
    main()
