//! The collision stage's runtime half: broad phase, pair list, contact
//! history, and the deterministic sum of pair forces into the particles.
//!
//! * **Broad phase**: a Verlet list of the pairs closer than their radii
//!   plus a skin of 0.3 d, rebuilt when a particle has moved more than half
//!   the skin since the last build (the list follows the sort's
//!   reorders), from a cell list (cells at least one
//!   diameter plus the skin wide, an index counting sort; each particle
//!   looks at the deduplicated 27 neighbouring cells). Separations use the
//!   minimum periodic image, so pairs across the periodic boundary are
//!   found like any other.
//! * **Pairs** are found per block of cells in parallel and concatenated
//!   in cell order; each pair is oriented so that id(i) < id(j). The list,
//!   and so every result, does not depend on the number of threads.
//! * **Contact history** (`history_len` values per contact) is kept in a
//!   map keyed by the ids of the pair, carried from step to step, and
//!   dropped when the contact ends.
//! * **Forces** come from the collision model in batched calls over chunks
//!   of the pair list; they are summed into the particles serially in pair
//!   order.

use std::collections::HashMap;

use abi_stable::std_types::RResult;
use anyhow::{anyhow, Result};
use mesoflow_abi::{CollisionInputV1, CollisionOutputV1, CollisionScalesV1, CollisionV1Box, Vec3Mut, Vec3Ref};
use rayon::prelude::*;

use crate::particles::{Particles, CHUNK};

/// The minimum periodic image of a separation between two positions in
/// the box (so |dx| < L): no division or rounding call on the hot path.
#[inline]
fn min_image(dx: f64, l: f64) -> f64 {
    if dx > 0.5 * l {
        dx - l
    } else if dx < -0.5 * l {
        dx + l
    } else {
        dx
    }
}

/// Collision state owned by the runtime.
pub struct Collider {
    /// The model.
    pub model: CollisionV1Box,
    /// History values per contact.
    pub history_len: usize,
    /// History at the start of the current step, keyed by (id_i, id_j).
    pub history: HashMap<(u64, u64), Vec<f64>>,
    grid: [usize; 3],
    cell_of: Vec<u32>,
    start: Vec<usize>,
    order: Vec<u32>,
    pi: Vec<u32>,
    pj: Vec<u32>,
    sep: [Vec<f64>; 3],
    force: [Vec<f64>; 3],
    ti: [Vec<f64>; 3],
    tj: [Vec<f64>; 3],
    hist: Vec<f64>,
    /// Contacts (pairs with overlap) at the last stage.
    pub n_contacts: usize,
    /// Largest overlap / dp at the last stage.
    pub max_overlap: f64,
    /// Verlet skin (a fraction of the largest diameter).
    skin: f64,
    /// Candidate pairs (indices, lower id first) and positions at the last
    /// build, valid while the particles keep their order.
    cand_a: Vec<u32>,
    cand_b: Vec<u32>,
    x_build: [Vec<f64>; 3],
    built_at: Option<u64>,
    /// Lower corner of the box.
    origin: [f64; 3],
    /// Verlet-list builds so far.
    pub builds: u64,
}

impl Collider {
    /// A collider for `model` in the box at `origin` of `lengths` with
    /// particles no larger than `d_max`.
    pub fn new(model: CollisionV1Box, origin: [f64; 3], lengths: [f64; 3], d_max: f64) -> Result<Collider> {
        let history_len = match model.history_len() {
            RResult::ROk(h) => h,
            RResult::RErr(e) => return Err(anyhow!("collision model: {}", e.message)),
        };
        // Verlet skin: 0.3 d. Build cells hold the radii plus the skin.
        let skin = 0.3 * d_max;
        let grid = lengths.map(|l| ((l / (d_max + skin)).floor() as usize).max(1));
        Ok(Collider {
            model,
            history_len,
            history: HashMap::new(),
            grid,
            cell_of: Vec::new(),
            start: Vec::new(),
            order: Vec::new(),
            pi: Vec::new(),
            pj: Vec::new(),
            sep: Default::default(),
            force: Default::default(),
            ti: Default::default(),
            tj: Default::default(),
            hist: Vec::new(),
            n_contacts: 0,
            max_overlap: 0.0,
            skin,
            cand_a: Vec::new(),
            cand_b: Vec::new(),
            x_build: Default::default(),
            built_at: None,
            origin,
            builds: 0,
        })
    }

    /// The model's stable particle step.
    pub fn limit(&self, scales: CollisionScalesV1) -> Result<(f64, String)> {
        match self.model.time_step_limit(scales) {
            RResult::ROk(l) => Ok((l.dt, l.name.into_string())),
            RResult::RErr(e) => Err(anyhow!("collision model: {}", e.message)),
        }
    }

    /// Find the pairs of particles closer than the sum of their radii:
    /// from the Verlet list (candidates within the radii plus `skin`),
    /// rebuilt when some particle has moved more than skin/2 since.
    fn find_pairs(&mut self, p: &Particles, lengths: [f64; 3]) {
        let n = p.len();
        // One reorder since the build: carry the list through it.
        if self.x_build[0].len() == n && p.reorders > 0 && self.built_at == Some(p.reorders - 1) {
            let perm = p.last_permutation();
            let mut inv = vec![0u32; n];
            for (k, &old) in perm.iter().enumerate() {
                inv[old as usize] = k as u32;
            }
            for v in self.cand_a.iter_mut().chain(self.cand_b.iter_mut()) {
                *v = inv[*v as usize];
            }
            for c in 0..3 {
                let old = std::mem::take(&mut self.x_build[c]);
                self.x_build[c] = perm.iter().map(|&k| old[k as usize]).collect();
            }
            self.built_at = Some(p.reorders);
        }
        // Otherwise a reorder invalidates the index-based list.
        let moved = if self.x_build[0].len() == n && self.built_at == Some(p.reorders) {
            let xb = &self.x_build;
            (0..n)
                .into_par_iter()
                .with_min_len(CHUNK)
                .map(|k| {
                    let mut r2 = 0.0;
                    for c in 0..3 {
                        let dx = min_image(p.x[c][k] - xb[c][k], lengths[c]);
                        r2 += dx * dx;
                    }
                    r2
                })
                .reduce(|| 0.0, f64::max)
                .sqrt()
        } else {
            f64::INFINITY
        };
        if moved > 0.5 * self.skin {
            self.build_candidates(p, lengths);
            self.built_at = Some(p.reorders);
            self.builds += 1;
        }
        self.pi.clear();
        self.pj.clear();
        for s in &mut self.sep {
            s.clear();
        }
        let (x, d) = (&p.x, &p.d);
        for (&i, &j) in self.cand_a.iter().zip(&self.cand_b) {
            let (i, j) = (i as usize, j as usize);
            let mut r = [x[0][j] - x[0][i], x[1][j] - x[1][i], x[2][j] - x[2][i]];
            for k in 0..3 {
                r[k] = min_image(r[k], lengths[k]);
            }
            let reach = 0.5 * (d[i] + d[j]);
            if r[0] * r[0] + r[1] * r[1] + r[2] * r[2] < reach * reach {
                self.pi.push(i as u32);
                self.pj.push(j as u32);
                for k in 0..3 {
                    self.sep[k].push(r[k]);
                }
            }
        }
    }

    /// Rebuild the Verlet list: every pair closer than its radii plus the
    /// skin, by ids (lower first), in cell order.
    fn build_candidates(&mut self, p: &Particles, lengths: [f64; 3]) {
        let n = p.len();
        let origin = self.origin;
        let skin = self.skin;
        let g = self.grid;
        let nc = g[0] * g[1] * g[2];
        self.cell_of.resize(n, 0);
        let x = &p.x;
        self.cell_of.par_chunks_mut(CHUNK).enumerate().for_each(|(k, cs)| {
            for (m, c) in cs.iter_mut().enumerate() {
                let i = k * CHUNK + m;
                let mut idx = [0usize; 3];
                for d in 0..3 {
                    idx[d] =
                        (((x[d][i] - origin[d]) / lengths[d] * g[d] as f64).floor().max(0.0) as usize).min(g[d] - 1);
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
        // Neighbour offsets per direction, without repeats on thin grids.
        let offs: Vec<Vec<usize>> = (0..3)
            .map(|d| {
                let mut v: Vec<usize> = [g[d] - 1, 0, 1].iter().map(|o| o % g[d]).collect();
                v.sort_unstable();
                v.dedup();
                v
            })
            .collect();
        let (start, order, id, d) = (&self.start, &self.order, &p.id, &p.d);
        // Fixed blocks of cells (not one task, nor one Vec, per cell).
        const CELLS: usize = 256;
        let per_block: Vec<Vec<(u32, u32)>> = (0..nc.div_ceil(CELLS))
            .into_par_iter()
            .map(|blk| {
                let mut out = Vec::new();
                for c in blk * CELLS..((blk + 1) * CELLS).min(nc) {
                    if start[c] == start[c + 1] {
                        continue;
                    }
                    let ci = [c % g[0], (c / g[0]) % g[1], c / (g[0] * g[1])];
                    for &oz in &offs[2] {
                        let qz = (ci[2] + oz) % g[2];
                        for &oy in &offs[1] {
                            let qy = (ci[1] + oy) % g[1];
                            for &ox in &offs[0] {
                                let qx = (ci[0] + ox) % g[0];
                                let cq = qx + g[0] * (qy + g[1] * qz);
                                for &a in &order[start[c]..start[c + 1]] {
                                    let a = a as usize;
                                    let (xa, ya, za) = (x[0][a], x[1][a], x[2][a]);
                                    for &b in &order[start[cq]..start[cq + 1]] {
                                        let b = b as usize;
                                        if b <= a {
                                            continue;
                                        }
                                        let mut r = [x[0][b] - xa, x[1][b] - ya, x[2][b] - za];
                                        for k in 0..3 {
                                            r[k] = min_image(r[k], lengths[k]);
                                        }
                                        let r2 = r[0] * r[0] + r[1] * r[1] + r[2] * r[2];
                                        let reach = 0.5 * (d[a] + d[b]) + skin;
                                        if r2 < reach * reach {
                                            // Orient by id, so history keeps its sense.
                                            out.push(if id[a] < id[b] {
                                                (a as u32, b as u32)
                                            } else {
                                                (b as u32, a as u32)
                                            });
                                        }
                                    }
                                }
                            }
                        }
                    }
                }
                out
            })
            .collect();
        self.cand_a.clear();
        self.cand_b.clear();
        for &(a, b) in per_block.iter().flatten() {
            self.cand_a.push(a);
            self.cand_b.push(b);
        }
        for c in 0..3 {
            self.x_build[c].clone_from(&p.x[c]);
        }
    }

    /// Pairs that overlap now and the largest overlap / dp.
    pub fn overlaps(&mut self, p: &Particles, lengths: [f64; 3]) -> (usize, f64) {
        self.find_pairs(p, lengths);
        let (mut count, mut worst) = (0, 0.0f64);
        for k in 0..self.pi.len() {
            let (i, j) = (self.pi[k] as usize, self.pj[k] as usize);
            let r2: f64 = (0..3).map(|c| self.sep[c][k] * self.sep[c][k]).sum();
            let ov = 0.5 * (p.d[i] + p.d[j]) - r2.sqrt();
            if ov > 0.0 {
                count += 1;
                worst = worst.max(ov / p.d[i].min(p.d[j]));
            }
        }
        (count, worst)
    }

    /// Pairs, forces and torques at the current state; the collision
    /// accelerations are *added* to `acc` and the angular ones to `alpha`.
    #[allow(clippy::too_many_arguments)]
    pub fn compute(
        &mut self,
        p: &Particles,
        lengths: [f64; 3],
        mass: &[f64],
        inertia: &[f64],
        dt: f64,
        elapsed: f64,
        acc: &mut [Vec<f64>; 3],
        alpha: &mut [Vec<f64>; 3],
    ) -> Result<()> {
        self.find_pairs(p, lengths);
        let np = self.pi.len();
        let h = self.history_len;
        for v in [&mut self.force, &mut self.ti, &mut self.tj] {
            for c in v.iter_mut() {
                c.clear();
                c.resize(np, 0.0);
            }
        }
        // One slot per pair even without history, so the chunks line up.
        self.hist.clear();
        self.hist.resize(np * h.max(1), 0.0);
        if h > 0 {
            for k in 0..np {
                let key = (p.id[self.pi[k] as usize], p.id[self.pj[k] as usize]);
                if let Some(v) = self.history.get(&key) {
                    self.hist[k * h..(k + 1) * h].copy_from_slice(v);
                }
            }
        }
        let model = &self.model;
        let (pi, pj, sep) = (&self.pi, &self.pj, &self.sep);
        let vel = Vec3Ref::new(&p.u[0], &p.u[1], &p.u[2]);
        let omega = Vec3Ref::new(&p.w[0], &p.w[1], &p.w[2]);
        let [fx, fy, fz] = &mut self.force;
        let [ax, ay, az] = &mut self.ti;
        let [bx, by, bz] = &mut self.tj;
        let hc = CHUNK * h.max(1);
        fx.par_chunks_mut(CHUNK)
            .zip(fy.par_chunks_mut(CHUNK))
            .zip(fz.par_chunks_mut(CHUNK))
            .zip(
                ax.par_chunks_mut(CHUNK)
                    .zip(ay.par_chunks_mut(CHUNK))
                    .zip(az.par_chunks_mut(CHUNK)),
            )
            .zip(
                bx.par_chunks_mut(CHUNK)
                    .zip(by.par_chunks_mut(CHUNK))
                    .zip(bz.par_chunks_mut(CHUNK)),
            )
            .zip(self.hist.par_chunks_mut(hc))
            .enumerate()
            .try_for_each(|(k, (((((fx, fy), fz), ((ax, ay), az)), ((bx, by), bz)), hs))| {
                let len = fx.len();
                let r = k * CHUNK..k * CHUNK + len;
                let input = CollisionInputV1 {
                    pair_i: pi[r.clone()].into(),
                    pair_j: pj[r.clone()].into(),
                    separation: Vec3Ref::new(&sep[0][r.clone()], &sep[1][r.clone()], &sep[2][r.clone()]),
                    velocity: vel,
                    angular_velocity: omega,
                    diameter: p.d.as_slice().into(),
                    mass: mass.into(),
                    dt,
                    elapsed,
                };
                let output = CollisionOutputV1 {
                    force: Vec3Mut::new(fx, fy, fz),
                    torque_i: Vec3Mut::new(ax, ay, az),
                    torque_j: Vec3Mut::new(bx, by, bz),
                    history: (&mut hs[..len * h]).into(),
                };
                match model.compute(input, output) {
                    RResult::ROk(()) => Ok(()),
                    RResult::RErr(e) => Err(anyhow!("stage collide: collision model: {}", e.message)),
                }
            })?;
        // Sum into the particles, in pair order.
        let (mut contacts, mut worst) = (0, 0.0f64);
        for k in 0..np {
            let (i, j) = (self.pi[k] as usize, self.pj[k] as usize);
            let s = [self.sep[0][k], self.sep[1][k], self.sep[2][k]];
            let ov = 0.5 * (p.d[i] + p.d[j]) - (s[0] * s[0] + s[1] * s[1] + s[2] * s[2]).sqrt();
            if ov > 0.0 {
                contacts += 1;
                worst = worst.max(ov / p.d[i].min(p.d[j]));
            }
            for c in 0..3 {
                let f = self.force[c][k];
                acc[c][i] += f / mass[i];
                acc[c][j] -= f / mass[j];
                alpha[c][i] += self.ti[c][k] / inertia[i];
                alpha[c][j] += self.tj[c][k] / inertia[j];
            }
        }
        self.n_contacts = contacts;
        self.max_overlap = worst;
        Ok(())
    }

    /// Keep the history the last stage predicted for the end of the step.
    pub fn commit_history(&mut self, p: &Particles) {
        let h = self.history_len;
        if h == 0 {
            return;
        }
        let mut next = HashMap::with_capacity(self.pi.len());
        for k in 0..self.pi.len() {
            let v = &self.hist[k * h..(k + 1) * h];
            if v.iter().any(|x| *x != 0.0) {
                next.insert((p.id[self.pi[k] as usize], p.id[self.pj[k] as usize]), v.to_vec());
            }
        }
        self.history = next;
    }
}
