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

/// Buffers of the counting sort, kept across steps: allocating them anew
/// every step costs more than the sort (page faults).
#[derive(Debug, Clone, Default)]
pub struct SortWork {
    cell: Vec<u32>,
    perm: Vec<u32>,
    next: Vec<usize>,
    spare: Vec<f64>,
    spare_id: Vec<u64>,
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
    /// Diameters.
    pub d: Vec<f64>,
    /// Start of each cell's particles after the last sort (length cells + 1).
    pub cell_start: Vec<usize>,
    /// Sort buffers.
    pub work: SortWork,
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
    pub fn initial(case: &Case) -> Particles {
        let n = case.scene.n_particles;
        let spec = &case.spec.particles;
        let l = case.scene.mesh.lengths();
        let o = case.scene.mesh.origin;
        let mut rng = Pcg64::seed_from_u64(spec.seed);
        let mut x = [vec![0.0; n], vec![0.0; n], vec![0.0; n]];
        match spec.arrangement {
            Arrangement::Random => {
                for i in 0..n {
                    for c in 0..3 {
                        x[c][i] = o[c] + rng.random::<f64>() * l[c];
                    }
                }
            }
            Arrangement::Lattice => {
                let m = lattice_counts(n, l);
                for i in 0..n {
                    let idx = [i % m[0], (i / m[0]) % m[1], i / (m[0] * m[1])];
                    for c in 0..3 {
                        x[c][i] = o[c] + (idx[c] as f64 + 0.5) * l[c] / m[c] as f64;
                    }
                }
            }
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
        Particles {
            id: (0..n as u64).collect(),
            x,
            u,
            d: vec![case.scene.d_p; n],
            cell_start: Vec::new(),
            work: SortWork::default(),
        }
    }

    /// Put every position back into the periodic box [origin, origin + L).
    pub fn wrap(&mut self, mesh: &MeshV1) {
        let l = mesh.lengths();
        for c in 0..3 {
            let (o, lc) = (mesh.origin[c], l[c]);
            self.x[c].par_chunks_mut(CHUNK).for_each(|chunk| {
                for x in chunk {
                    if *x < o || *x >= o + lc {
                        let mut r = o + (*x - o).rem_euclid(lc);
                        // rem_euclid can round up to exactly lc.
                        if r >= o + lc {
                            r -= lc;
                        }
                        *x = r;
                    }
                }
            });
        }
    }

    /// Cell index of a wrapped position.
    #[inline]
    pub fn cell_of(mesh: &MeshV1, p: [f64; 3]) -> usize {
        let mut idx = [0usize; 3];
        for c in 0..3 {
            let s = ((p[c] - mesh.origin[c]) / mesh.spacing[c]).floor();
            // A wrapped position just below L can round to the next cell.
            idx[c] = (s.max(0.0) as usize).min(mesh.cells[c] - 1);
        }
        mesh.index(idx[0], idx[1], idx[2])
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
        w.next.clear();
        w.next.extend_from_slice(&start[..nc]);
        w.perm.resize(n, 0);
        for (i, &c) in w.cell.iter().enumerate() {
            let slot = &mut w.next[c as usize];
            w.perm[*slot] = i as u32;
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
        }
        gather(&mut self.d);
        for e in extra.iter_mut() {
            gather(e);
        }
        w.spare_id.resize(n, 0);
        w.spare_id
            .par_chunks_mut(CHUNK)
            .zip(perm.par_chunks(CHUNK))
            .for_each(|(out, idx)| {
                for (o, &i) in out.iter_mut().zip(idx) {
                    *o = self.id[i as usize];
                }
            });
        std::mem::swap(&mut self.id, &mut w.spare_id);
    }
}

/// The sub-range `r` of three component arrays as a view.
pub fn view3(a: &[Vec<f64>; 3], r: std::ops::Range<usize>) -> mesoflow_abi::Vec3Ref<'_> {
    mesoflow_abi::Vec3Ref::new(&a[0][r.clone()], &a[1][r.clone()], &a[2][r])
}

/// Sum of `v` in fixed-size chunks, then the chunk sums in order: the same
/// bits whatever the number of threads.
pub fn det_sum(v: &[f64]) -> f64 {
    let parts: Vec<f64> = v.par_chunks(CHUNK).map(|c| c.iter().sum::<f64>()).collect();
    parts.iter().sum()
}

/// Deterministic sum of f(i) for i in 0..n.
pub fn det_sum_by(n: usize, f: impl Fn(usize) -> f64 + Sync) -> f64 {
    let parts: Vec<f64> = (0..n.div_ceil(CHUNK))
        .into_par_iter()
        .map(|k| (k * CHUNK..((k + 1) * CHUNK).min(n)).map(&f).sum::<f64>())
        .collect();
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
            d: vec![1.0; 4],
            cell_start: vec![],
            work: SortWork::default(),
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
            d: vec![],
            cell_start: vec![],
            work: SortWork::default(),
        };
        p.wrap(&mesh);
        for &x in &p.x[0] {
            assert!((0.0..2.0).contains(&x), "{x}");
        }
        assert_eq!(p.x[0][1], 0.0);
        assert_eq!(p.x[0][2], 1.5);
    }
}
