//! The Verlet list's build: the particles' frame and largest speed, the
//! cell list, the half-stencil search by runs of cells, and the candidates
//! in their canonical order (see the parent module's notes).

use mesoflow_abi::periodic::min_image;
use rayon::prelude::*;

use super::Collider;
use crate::particles::{min_len, Particles, CHUNK};

/// A candidate pair's sort key: the (first, second) index order.
pub(super) fn key(a: u32, b: u32) -> u64 {
    (u64::from(a) << 32) | u64::from(b)
}

impl Collider {
    /// Rebuild the Verlet list: every pair closer than its radii plus the
    /// skin, by ids (lower first), in cell order.
    ///
    /// Positions are first gathered into cell order, so that the search
    /// reads contiguous memory; each cell is paired with itself and with
    /// the 13 neighbours of a half stencil, visited as runs of consecutive
    /// cells along x (the next cell in its own row, three cells in each of
    /// four rows; split in two where a row wraps): 5 ranges of particles
    /// per cell instead of 14 (1e5 spheres of the cooling gas: 27 → 18.5 ms
    /// per build on one thread, the same list). On a
    /// grid thinner than 3 cells in some direction, the full deduplicated
    /// stencil, cell by cell.
    pub(super) fn build_candidates(&mut self, p: &Particles, lengths: [f64; 3], dt: f64) {
        let n = p.len();
        let origin = self.origin;
        // The frame and the largest speed in it first: the skin must cover
        // the approach over a step.
        self.set_frame_and_speed(p);
        let skin = self.skin.max(self.speed_skin * self.speed * dt);
        self.built_skin = skin;
        // Cells at least the reach wide, and no more than about two per
        // particle (a dilute gas would otherwise sweep mostly empty cells).
        let mut g = lengths.map(|l| ((l / (self.d_max + skin)).floor() as usize).max(1));
        while g[0] * g[1] * g[2] > 2 * n.max(1) && g.iter().any(|&k| k > 1) {
            let k = (0..3).max_by_key(|&k| g[k]).unwrap_or(0);
            g[k] = (g[k] * 3 / 4).max(1);
        }
        let nc = g[0] * g[1] * g[2];
        self.cell_of.resize(n, 0);
        let x = &p.x;
        self.cell_of.par_chunks_mut(CHUNK).enumerate().for_each(|(k, cs)| {
            for (m, c) in cs.iter_mut().enumerate() {
                let i = k * CHUNK + m;
                let mut idx = [0usize; 3];
                for d in 0..3 {
                    idx[d] = ((crate::interp::floor((x[d][i] - origin[d]) / lengths[d] * g[d] as f64)).max(0.0)
                        as usize)
                        .min(g[d] - 1);
                }
                *c = (idx[0] + g[0] * (idx[1] + g[1] * idx[2])) as u32;
            }
        });
        self.start.clear();
        self.start.resize(nc + 1, 0);
        for &c in &self.cell_of {
            self.start[c as usize + 1] += 1;
        }
        for c in 0..nc {
            self.start[c + 1] += self.start[c];
        }
        let mut next = self.start.clone();
        self.order.resize(n, 0);
        for (i, &c) in self.cell_of.iter().enumerate() {
            self.order[next[c as usize]] = i as u32;
            next[c as usize] += 1;
        }
        // Cell-ordered copies: x, y, z, radius + skin/2.
        let order = &self.order;
        let gathered: Vec<[f64; 4]> = order
            .par_iter()
            .with_min_len(CHUNK)
            .map(|&i| {
                let i = i as usize;
                [x[0][i], x[1][i], x[2][i], 0.5 * p.d[i] + 0.5 * skin]
            })
            .collect();
        // Neighbour cell offsets (in −1..=1 per direction).
        let thin = g.iter().any(|&k| k < 3);
        // On a grid thinner than 3 cells somewhere: the full stencil
        // without repeats, each pair taken once by b after a. Otherwise
        // the half stencil by rows (below).
        let offsets: Vec<[usize; 3]> = if thin {
            let per: Vec<Vec<usize>> = (0..3)
                .map(|d| {
                    let mut v: Vec<usize> = [g[d] - 1, 0, 1].iter().map(|o| o % g[d]).collect();
                    v.sort_unstable();
                    v.dedup();
                    v
                })
                .collect();
            let mut o = Vec::new();
            for &z in &per[2] {
                for &y in &per[1] {
                    for &xo in &per[0] {
                        o.push([xo, y, z]);
                    }
                }
            }
            o
        } else {
            Vec::new()
        };
        let start = &self.start;
        let id = &p.id;
        // Fixed blocks of cells (not one task, nor one Vec, per cell).
        const CELLS: usize = 1024;
        let per_block: Vec<Vec<u64>> = (0..nc.div_ceil(CELLS))
            .into_par_iter()
            .map(|blk| {
                let mut out = Vec::new();
                for c in blk * CELLS..((blk + 1) * CELLS).min(nc) {
                    let (a0, a1) = (start[c], start[c + 1]);
                    if a0 == a1 {
                        continue;
                    }
                    let ci = [c % g[0], (c / g[0]) % g[1], c / (g[0] * g[1])];
                    // Runs of consecutive neighbour cells (their particles
                    // are contiguous), and whether a run starts in this
                    // cell (each pair within it once: b after a).
                    let mut runs = [(0usize, 0usize, false); 27];
                    let mut nr = 0;
                    let mut run = |b0: usize, b1: usize, own: bool| {
                        runs[nr] = (b0, b1, own);
                        nr += 1;
                    };
                    if thin {
                        for o in &offsets {
                            // o[d] < g[d]: one conditional subtraction wraps.
                            let q = [0, 1, 2].map(|d| {
                                let v = ci[d] + o[d];
                                if v >= g[d] {
                                    v - g[d]
                                } else {
                                    v
                                }
                            });
                            let cq = q[0] + g[0] * (q[1] + g[1] * q[2]);
                            run(start[cq], start[cq + 1], true);
                        }
                    } else {
                        // The half stencil by rows along x: this cell and
                        // the next, then three cells in each of four rows.
                        let (ix, last) = (ci[0], g[0] - 1);
                        let row = c - ix;
                        if ix < last {
                            run(a0, start[c + 2], true);
                        } else {
                            run(a0, a1, true);
                            run(start[row], start[row + 1], false);
                        }
                        for (dy, dz) in [(1, 0), (g[1] - 1, 1), (0, 1), (1, 1)] {
                            let y = if ci[1] + dy >= g[1] {
                                ci[1] + dy - g[1]
                            } else {
                                ci[1] + dy
                            };
                            let z = if ci[2] + dz >= g[2] {
                                ci[2] + dz - g[2]
                            } else {
                                ci[2] + dz
                            };
                            let rb = g[0] * (y + g[1] * z);
                            if ix == 0 {
                                run(start[rb], start[rb + 2], false);
                                run(start[rb + last], start[rb + last + 1], false);
                            } else if ix == last {
                                run(start[rb + last - 1], start[rb + last + 1], false);
                                run(start[rb], start[rb + 1], false);
                            } else {
                                run(start[rb + ix - 1], start[rb + ix + 2], false);
                            }
                        }
                    }
                    for &(b0, b1, own) in &runs[..nr] {
                        for ka in a0..a1 {
                            let pa = gathered[ka];
                            let lo = if own { (ka + 1).max(b0) } else { b0 };
                            for (kb, pb) in gathered.iter().enumerate().take(b1).skip(lo) {
                                let mut r2 = 0.0;
                                for k in 0..3 {
                                    let dx = min_image(pb[k] - pa[k], lengths[k]);
                                    r2 += dx * dx;
                                }
                                let reach = pa[3] + pb[3];
                                if r2 < reach * reach {
                                    let (a, b) = (order[ka], order[kb]);
                                    // Orient by id, so history keeps its sense.
                                    out.push(if id[a as usize] < id[b as usize] {
                                        key(a, b)
                                    } else {
                                        key(b, a)
                                    });
                                }
                            }
                        }
                    }
                }
                out
            })
            .collect();
        // In the canonical order of (first, second) particle index: the
        // pairs handed to the model, and so the order in which their
        // forces are summed, depend only on the particles' current order
        // and positions — not on when the list was built (a restart
        // rebuilds it at another step than the uninterrupted run did).
        self.cand.clear();
        for b in &per_block {
            self.cand.extend_from_slice(b);
        }
        self.cand.par_sort_unstable();
    }

    /// The frame (the particles' mean velocity: fixed chunks, summed in
    /// order) and the largest speed in it, exactly.
    fn set_frame_and_speed(&mut self, p: &Particles) {
        // The frame: the mean velocity (fixed chunks, summed in order), and
        // the largest speed in it, exactly (the bound between builds grows
        // from it).
        let (u, n) = (&p.u, p.len());
        let frame = self.frame_given.unwrap_or_else(|| {
            let sums: Vec<[f64; 3]> = (0..n.div_ceil(CHUNK))
                .into_par_iter()
                .with_min_len(min_len(n.div_ceil(CHUNK)))
                .map(|k| {
                    let r = k * CHUNK..((k + 1) * CHUNK).min(n);
                    [0, 1, 2].map(|c| u[c][r.clone()].iter().sum::<f64>())
                })
                .collect();
            [0, 1, 2].map(|c| sums.iter().map(|s| s[c]).sum::<f64>() / n.max(1) as f64)
        });
        self.frame = frame;
        self.speed = (0..n.div_ceil(CHUNK))
            .into_par_iter()
            .with_min_len(min_len(n.div_ceil(CHUNK)))
            .map(|k| {
                (k * CHUNK..((k + 1) * CHUNK).min(n))
                    .map(|i| {
                        let v = [0, 1, 2].map(|c| u[c][i] - frame[c]);
                        v[0] * v[0] + v[1] * v[1] + v[2] * v[2]
                    })
                    .fold(0.0, f64::max)
            })
            .reduce(|| 0.0, f64::max)
            .sqrt();
    }
}
