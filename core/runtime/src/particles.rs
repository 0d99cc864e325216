//! Particles as a structure of arrays, their initial arrangement, the
//! periodic wrap, and the counting sort by cell that keeps interpolation
//! and deposition cache-friendly and order-independent.

use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};
use rand_pcg::Pcg64;
use rayon::prelude::*;

use mesoflow_abi::MeshV1;

use crate::case::{Arrangement, Case};

/// Items per parallel chunk. Fixed, so that chunked reductions do not
/// depend on the number of threads.
pub const CHUNK: usize = 4096;

/// A light per-particle pass (the update) of at most this many chunks
/// runs as one task: waking a second thread for a pass of a few tens of
/// microseconds costs more than it saves (10^4 spheres of the cooling gas
/// on 2 threads: the update took 72 µs per step as three tasks, 39 as one;
/// medians of 7 alternated runs).
/// Tasks never change what a chunk computes, so the results do not depend
/// on it.
pub const MIN_CHUNKS: usize = 4;

/// The least number of chunks per task for a light pass over `chunks`
/// chunks (see [`MIN_CHUNKS`]).
pub fn min_len(chunks: usize) -> usize {
    if chunks <= MIN_CHUNKS {
        chunks.max(1)
    } else {
        1
    }
}

/// Buffers of the counting sort, kept across steps: allocating them anew
/// every step costs more than the sort (page faults).
#[derive(Debug, Clone, Default)]
pub struct SortWork {
    cell: Vec<u32>,
    perm: Vec<u32>,
    /// The running cell starts (u32, like the permutation).
    next: Vec<u32>,
    /// The gather's target, values and then the ids' bits.
    spare: Vec<f64>,
}

/// All particles (structure of arrays). Order changes (sorting by cell);
/// `id` is the identity.
#[derive(Debug, Clone, Default)]
pub struct Particles {
    /// Particle ids, 0..N at creation.
    pub id: Vec<u64>,
    /// Positions per component.
    pub x: [Vec<f64>; 3],
    /// Velocities per component.
    pub u: [Vec<f64>; 3],
    /// Angular velocities per component.
    pub w: [Vec<f64>; 3],
    /// Diameters.
    pub d: Vec<f64>,
    /// Start of each cell's particles after the last sort (length cells + 1).
    pub cell_start: Vec<usize>,
    /// Sort buffers.
    pub work: SortWork,
    /// Number of sorts that reordered the particles (indices change then).
    pub reorders: u64,
}

/// Counts (a, b, c) with a·b·c = n whose spacings L/a, L/b, L/c are as
/// equal as possible.
pub fn lattice_counts(n: usize, lengths: [f64; 3]) -> [usize; 3] {
    let mut best = [n, 1, 1];
    let mut best_score = f64::INFINITY;
    let divisors = |m: usize| {
        (1..=m)
            .take_while(move |d| d * d <= m)
            .filter(move |d| m.is_multiple_of(*d))
            .flat_map(move |d| [d, m / d])
    };
    for a in divisors(n) {
        for b in divisors(n / a) {
            let c = n / a / b;
            let h = [lengths[0] / a as f64, lengths[1] / b as f64, lengths[2] / c as f64];
            let score = h.iter().cloned().fold(0.0, f64::max) / h.iter().cloned().fold(f64::INFINITY, f64::min);
            if score < best_score {
                best_score = score;
                best = [a, b, c];
            }
        }
    }
    best
}

impl Particles {
    /// Number of particles.
    pub fn len(&self) -> usize {
        self.id.len()
    }

    /// True when there are none.
    pub fn is_empty(&self) -> bool {
        self.id.is_empty()
    }

    /// The initial particles of a case (deterministic for a given seed).
    /// With `non_overlapping`, random positions come from random sequential
    /// addition (an error when it cannot place them all) and a lattice too
    /// tight for the diameter is refused.
    pub fn initial(case: &Case, non_overlapping: bool) -> Result<Particles, String> {
        let n = case.scene.n_particles;
        let spec = &case.spec.particles;
        let l = case.scene.mesh.lengths();
        let o = case.scene.mesh.origin;
        let dp = case.scene.d_p;
        let mut rng = Pcg64::seed_from_u64(spec.seed);
        let mut x = [vec![0.0; n], vec![0.0; n], vec![0.0; n]];
        match spec.arrangement {
            Arrangement::Random if non_overlapping => {
                rsa(&mut rng, n, l, o, dp, &mut x)?;
            }
            Arrangement::Lattice if non_overlapping => {
                let m = lattice_counts(n, l);
                let h = (0..3).map(|c| l[c] / m[c] as f64).fold(f64::INFINITY, f64::min);
                if h < dp {
                    return Err(format!(
                        "a lattice of {} x {} x {} particles has spacing {h:.4e} < d_p = {dp:.4e}: the particles overlap",
                        m[0], m[1], m[2]
                    ));
                }
                Self::lattice(n, l, o, &mut x);
            }
            Arrangement::Random => {
                for i in 0..n {
                    for c in 0..3 {
                        x[c][i] = o[c] + rng.random::<f64>() * l[c];
                    }
                }
            }
            Arrangement::Lattice => Self::lattice(n, l, o, &mut x),
            Arrangement::File => {}
        }
        let mut u = [vec![0.0; n], vec![0.0; n], vec![0.0; n]];
        for i in 0..n {
            for c in 0..3 {
                let fluct: f64 = if spec.fluctuation > 0.0 {
                    let z: f64 = StandardNormal.sample(&mut rng);
                    spec.fluctuation * z
                } else {
                    0.0
                };
                u[c][i] = spec.velocity[c] + fluct;
            }
        }
        if spec.arrangement == Arrangement::File {
            let path = case.dir.join(spec.file.as_deref().unwrap_or_default());
            read_csv(&path, n, (o, l), &mut x, &mut u)?;
        }
        Ok(Particles {
            id: (0..n as u64).collect(),
            x,
            u,
            w: [vec![0.0; n], vec![0.0; n], vec![0.0; n]],
            d: vec![case.scene.d_p; n],
            cell_start: Vec::new(),
            work: SortWork::default(),
            reorders: 0,
        })
    }

    fn lattice(n: usize, l: [f64; 3], o: [f64; 3], x: &mut [Vec<f64>; 3]) {
        let m = lattice_counts(n, l);
        for i in 0..n {
            let idx = [i % m[0], (i / m[0]) % m[1], i / (m[0] * m[1])];
            for c in 0..3 {
                x[c][i] = o[c] + (idx[c] as f64 + 0.5) * l[c] / m[c] as f64;
            }
        }
    }

    /// Put every position back into the periodic box [origin, origin + L).
    pub fn wrap(&mut self, mesh: &MeshV1) {
        let l = mesh.lengths();
        for c in 0..3 {
            let (o, lc) = (mesh.origin[c], l[c]);
            self.x[c].par_chunks_mut(CHUNK).for_each(|chunk| {
                for x in chunk {
                    *x = mesoflow_abi::periodic::wrap(*x, o, lc);
                }
            });
        }
    }

    /// Cell index of a wrapped position.
    #[inline]
    pub fn cell_of(mesh: &MeshV1, p: [f64; 3]) -> usize {
        let mut idx = [0usize; 3];
        for c in 0..3 {
            let s = crate::interp::floor((p[c] - mesh.origin[c]) / mesh.spacing[c]);
            // A wrapped position just below L can round to the next cell.
            idx[c] = (s.max(0.0) as usize).min(mesh.cells[c] - 1);
        }
        mesh.index(idx[0], idx[1], idx[2])
    }

    /// The permutation of the last reorder: new index k holds the particle
    /// that had index `last_permutation()[k]`.
    pub fn last_permutation(&self) -> &[u32] {
        &self.work.perm
    }

    /// Stable counting sort by cell; fills `cell_start`.
    pub fn sort_by_cell(&mut self, mesh: &MeshV1) {
        self.sort_by_cell_with(mesh, &mut []);
    }

    /// The same, permuting `extra` per-particle arrays along. Indices are
    /// u32: a block holds fewer than 2³² particles and cells (checked when
    /// the case is read).
    pub fn sort_by_cell_with(&mut self, mesh: &MeshV1, extra: &mut [&mut Vec<f64>]) {
        let n = self.len();
        let nc = mesh.n_cells();
        let w = &mut self.work;
        w.cell.resize(n, 0);
        let x = &self.x;
        w.cell.par_chunks_mut(CHUNK).enumerate().for_each(|(k, cs)| {
            for (m, c) in cs.iter_mut().enumerate() {
                let i = k * CHUNK + m;
                *c = Particles::cell_of(mesh, [x[0][i], x[1][i], x[2][i]]) as u32;
            }
        });
        let start = &mut self.cell_start;
        start.clear();
        start.resize(nc + 1, 0);
        for &c in &w.cell {
            start[c as usize + 1] += 1;
        }
        for c in 0..nc {
            start[c + 1] += start[c];
        }
        // Already in order (no particle changed cell order): nothing to move.
        if w.cell.windows(2).all(|p| p[0] <= p[1]) {
            return;
        }
        self.reorders += 1;
        w.next.clear();
        w.next.extend(start[..nc].iter().map(|&s| s as u32));
        w.perm.resize(n, 0);
        for (i, &c) in w.cell.iter().enumerate() {
            let slot = &mut w.next[c as usize];
            w.perm[*slot as usize] = i as u32;
            *slot += 1;
        }
        let perm = &w.perm;
        let spare = &mut w.spare;
        spare.resize(n, 0.0);
        let mut gather = |v: &mut Vec<f64>| {
            spare
                .par_chunks_mut(CHUNK)
                .zip(perm.par_chunks(CHUNK))
                .for_each(|(out, idx)| {
                    for (o, &i) in out.iter_mut().zip(idx) {
                        *o = v[i as usize];
                    }
                });
            std::mem::swap(v, spare);
        };
        for c in 0..3 {
            gather(&mut self.x[c]);
            gather(&mut self.u[c]);
            gather(&mut self.w[c]);
        }
        gather(&mut self.d);
        for e in extra.iter_mut() {
            gather(e);
        }
        // The ids through the same buffer, as their bits (moved, never
        // computed with: every bit pattern comes back), then copied home.
        let id = &mut self.id;
        spare
            .par_chunks_mut(CHUNK)
            .zip(perm.par_chunks(CHUNK))
            .for_each(|(out, idx)| {
                for (o, &i) in out.iter_mut().zip(idx) {
                    *o = f64::from_bits(id[i as usize]);
                }
            });
        id.par_chunks_mut(CHUNK)
            .zip(spare.par_chunks(CHUNK))
            .for_each(|(out, bits)| {
                for (o, b) in out.iter_mut().zip(bits) {
                    *o = b.to_bits();
                }
            });
    }
}

/// The sub-range `r` of three component arrays as a view.
pub fn view3(a: &[Vec<f64>; 3], r: std::ops::Range<usize>) -> mesoflow_abi::Vec3Ref<'_> {
    mesoflow_abi::Vec3Ref::new(&a[0][r.clone()], &a[1][r.clone()], &a[2][r])
}

/// Read `n` particles (`x,y,z,u,v,w` per row, header first) from `path`.
/// Read `n` particles from a CSV file; positions must lie in the box
/// [o, o + L] (a position on the far face is the periodic image of the
/// near one and is wrapped like every other position).
fn read_csv(
    path: &std::path::Path,
    n: usize,
    (o, l): ([f64; 3], [f64; 3]),
    x: &mut [Vec<f64>; 3],
    u: &mut [Vec<f64>; 3],
) -> Result<(), String> {
    let f = path.display();
    let text = std::fs::read_to_string(path).map_err(|e| format!("{f}: cannot read: {e}"))?;
    let mut lines = text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty());
    let header: Vec<&str> = lines
        .next()
        .map(|(_, l)| l.split(',').map(str::trim).collect())
        .unwrap_or_default();
    if header != ["x", "y", "z", "u", "v", "w"] {
        return Err(format!(
            "{f}:1: the header must be x,y,z,u,v,w (got {})",
            header.join(",")
        ));
    }
    let mut count = 0;
    for (ln, line) in lines {
        if count == n {
            return Err(format!("{f}:{}: more rows than scene.n_particles = {n}", ln + 1));
        }
        let vals: Result<Vec<f64>, _> = line.split(',').map(|v| v.trim().parse::<f64>()).collect();
        let vals = vals.map_err(|e| format!("{f}:{}: {e}", ln + 1))?;
        if vals.len() != 6 || vals.iter().any(|v| !v.is_finite()) {
            return Err(format!("{f}:{}: expected 6 finite numbers", ln + 1));
        }
        for c in 0..3 {
            if !(o[c]..=o[c] + l[c]).contains(&vals[c]) {
                return Err(format!(
                    "{f}:{}: {} = {} is outside the domain [{}, {}]",
                    ln + 1,
                    ["x", "y", "z"][c],
                    vals[c],
                    o[c],
                    o[c] + l[c]
                ));
            }
        }
        for c in 0..3 {
            x[c][count] = vals[c];
            u[c][count] = vals[3 + c];
        }
        count += 1;
    }
    if count != n {
        return Err(format!("{f}: {count} rows for scene.n_particles = {n}"));
    }
    Ok(())
}

/// Random sequential addition of `n` spheres of diameter `dp` in the
/// periodic box, with a cell list (cells ≥ dp). Fails after 1000 n tries
/// (RSA jams near a volume fraction of 0.38).
fn rsa(rng: &mut Pcg64, n: usize, l: [f64; 3], o: [f64; 3], dp: f64, x: &mut [Vec<f64>; 3]) -> Result<(), String> {
    let g = l.map(|v| ((v / dp).floor() as usize).max(1));
    let mut head = vec![usize::MAX; g[0] * g[1] * g[2]];
    let mut next = vec![usize::MAX; n];
    let cell = |p: [f64; 3]| -> [usize; 3] { [0, 1, 2].map(|c| ((p[c] / l[c] * g[c] as f64) as usize).min(g[c] - 1)) };
    let offs: Vec<Vec<usize>> = (0..3)
        .map(|d| {
            let mut v: Vec<usize> = [g[d] - 1, 0, 1].iter().map(|k| k % g[d]).collect();
            v.sort_unstable();
            v.dedup();
            v
        })
        .collect();
    let (mut placed, mut tries) = (0usize, 0usize);
    while placed < n {
        tries += 1;
        if tries > 1000 * n.max(1) {
            return Err(format!(
                "random sequential addition placed only {placed} of {n} non-overlapping particles (it jams near volume fraction 0.38); use arrangement = \"lattice\" or fewer particles"
            ));
        }
        let p = [
            rng.random::<f64>() * l[0],
            rng.random::<f64>() * l[1],
            rng.random::<f64>() * l[2],
        ];
        let ci = cell(p);
        let mut ok = true;
        'search: for &oz in &offs[2] {
            for &oy in &offs[1] {
                for &ox in &offs[0] {
                    let q = [(ci[0] + ox) % g[0], (ci[1] + oy) % g[1], (ci[2] + oz) % g[2]];
                    let mut j = head[q[0] + g[0] * (q[1] + g[1] * q[2])];
                    while j != usize::MAX {
                        let mut r2 = 0.0;
                        for c in 0..3 {
                            let mut dx = p[c] - (x[c][j] - o[c]);
                            dx -= l[c] * (dx / l[c]).round();
                            r2 += dx * dx;
                        }
                        if r2 < dp * dp {
                            ok = false;
                            break 'search;
                        }
                        j = next[j];
                    }
                }
            }
        }
        if !ok {
            continue;
        }
        let id = ci[0] + g[0] * (ci[1] + g[1] * ci[2]);
        for c in 0..3 {
            x[c][placed] = o[c] + p[c];
        }
        next[placed] = head[id];
        head[id] = placed;
        placed += 1;
    }
    Ok(())
}

/// Sum of `v` in fixed-size chunks, then the chunk sums in order: the same
/// bits whatever the number of threads.
pub fn det_sum(v: &[f64]) -> f64 {
    let parts: Vec<f64> = v.par_chunks(CHUNK).map(|c| c.iter().sum::<f64>()).collect();
    parts.iter().sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lattice_counts_are_cubic_when_possible() {
        assert_eq!(lattice_counts(64, [1.0, 1.0, 1.0]), [4, 4, 4]);
        assert_eq!(lattice_counts(32, [4.0, 1.0, 1.0]), [8, 2, 2]);
        assert_eq!(lattice_counts(7, [1.0, 1.0, 1.0]).iter().product::<usize>(), 7);
    }

    #[test]
    fn sort_by_cell_groups_particles_and_keeps_ids() {
        let mesh = MeshV1 {
            cells: [2, 2, 1],
            spacing: [0.5, 0.5, 1.0],
            origin: [0.0; 3],
        };
        let mut p = Particles {
            id: vec![0, 1, 2, 3],
            x: [vec![0.9, 0.1, 0.6, 0.2], vec![0.9, 0.1, 0.1, 0.7], vec![0.5; 4]],
            u: [vec![0.0, 1.0, 2.0, 3.0], vec![0.0; 4], vec![0.0; 4]],
            w: [vec![0.0; 4], vec![0.0; 4], vec![0.0; 4]],
            d: vec![1.0; 4],
            cell_start: vec![],
            work: SortWork::default(),
            reorders: 0,
        };
        p.sort_by_cell(&mesh);
        assert_eq!(p.id, vec![1, 2, 3, 0]);
        assert_eq!(p.u[0], vec![1.0, 2.0, 3.0, 0.0]);
        assert_eq!(p.cell_start, vec![0, 1, 2, 3, 4]);
    }

    #[test]
    fn wrap_puts_positions_in_the_box() {
        let mesh = MeshV1 {
            cells: [1, 1, 1],
            spacing: [2.0, 2.0, 2.0],
            origin: [0.0; 3],
        };
        let mut p = Particles {
            id: vec![0, 1, 2],
            x: [vec![-1e-17, 2.0, 5.5], vec![0.0; 3], vec![0.0; 3]],
            u: Default::default(),
            w: Default::default(),
            d: vec![],
            cell_start: vec![],
            work: SortWork::default(),
            reorders: 0,
        };
        p.wrap(&mesh);
        for &x in &p.x[0] {
            assert!((0.0..2.0).contains(&x), "{x}");
        }
        assert_eq!(p.x[0][1], 0.0);
        assert_eq!(p.x[0][2], 1.5);
    }
}
