//! The collision stage's runtime half: broad phase, pair list, contact
//! history, and the deterministic sum of pair forces into the particles.
//!
//! * **Broad phase**: a Verlet list of the pairs closer than their radii
//!   plus a skin ([`skin_for`]: 0.3 d in dense suspensions, up to 1 d in
//!   dilute ones; at a build at least [`SPEED_SKIN`] = 8 × the largest
//!   speed × Δt: a fresh list must hold every pair the search predicts to
//!   touch within the step, which takes 2 ×, and 8 × lets it last about
//!   three sub-steps where the particles move fast), rebuilt when a
//!   particle has moved more than half the skin since the last build.
//!   Motion is measured in the frame of the particles' mean velocity at
//!   the build: a common drift changes no separation, so particles falling
//!   together keep their list. The list follows the sort's reorders. It is
//!   built from a cell list (cells at least one diameter plus the skin
//!   wide, an index counting sort; each cell is paired with the half
//!   stencil of its neighbours, taken as five runs of consecutive cells
//!   along x). Separations use the minimum periodic image, so pairs across
//!   the periodic boundary are found like any other.
//! * **The per-step filter** of the list, the kicks and the list build run
//!   on the pool in fixed pieces, joined in order: the same bits on any
//!   number of threads.
//! * **Pairs** are found per block of cells in parallel, each oriented so
//!   that id(i) < id(j), and kept sorted by (index i, index j), also after
//!   a reorder: the pairs handed to the model and the order their forces
//!   are summed in depend only on the current state — not on the number of
//!   threads, nor on when the list was built (so a restart, which rebuilds
//!   it, continues the run bitwise).
//! * **Contact history** (`history_len` values per contact) is kept in a
//!   map keyed by the ids of the pair, carried from step to step, and
//!   dropped when the contact ends.
//! * **Pairs handed to the model** are those that overlap, or that would
//!   touch within the step in free flight along their line of centres.
//! * **Forces** come from the collision model in batched calls over chunks
//!   of the pair list, once per particle step: the mean and the
//!   displacement force of each contact over the step; each particle
//!   takes its contacts' terms in pair order.

use std::collections::HashMap;

use abi_stable::std_types::RResult;
use anyhow::{anyhow, bail, Result};
use mesoflow_abi::{CollisionInputV1, CollisionOutputV1, CollisionScalesV1, CollisionV2Box, Vec3Mut, Vec3Ref};
use rayon::prelude::*;

use crate::particles::Particles;

use mesoflow_abi::periodic::min_image;

mod list;
use list::key;

/// The largest overlap a soft-sphere contact may reach, as a fraction of the
/// smaller diameter: beyond it the centres are about to pass each other,
/// the contact normal is ill-defined and the model no longer describes the
/// pair; the run stops naming it. (Soft contacts do overlap a lot: in
/// `cit-smoke`, with the NGA2 anchor's τcol = 0.027 τp, the largest overlap
/// per step has a median of 0.16 and reaches 0.53 — the collision time is
/// long for the particles' relative speeds.)
pub const MAX_OVERLAP: f64 = 0.9;

/// Collision state owned by the runtime.
pub struct Collider {
    /// The model.
    pub model: CollisionV2Box,
    /// History values per contact.
    pub history_len: usize,
    /// History at the start of the current step, keyed by (id_i, id_j).
    pub history: HashMap<(u64, u64), Vec<f64>>,
    cell_of: Vec<u32>,
    start: Vec<usize>,
    order: Vec<u32>,
    pi: Vec<u32>,
    pj: Vec<u32>,
    sep: [Vec<f64>; 3],
    force: [Vec<f64>; 3],
    force_x: [Vec<f64>; 3],
    ti: [Vec<f64>; 3],
    tj: [Vec<f64>; 3],
    hist: Vec<f64>,
    /// Per-chunk pair buffers of the candidate filter (kept across steps).
    bufs: Vec<PairBuf>,
    /// Contacts (pairs with overlap) at the last stage.
    pub n_contacts: usize,
    /// Largest overlap / dp at the last stage.
    pub max_overlap: f64,
    /// Verlet skin (a fraction of the largest diameter).
    skin: f64,
    /// The skin of the last build: at least `skin`, and wide enough for
    /// the free-flight approach the pair search predicts over a step
    /// (2 × the largest speed × Δt), or a fresh list would lack pairs that
    /// touch within the step: [`SPEED_SKIN`] × that speed × Δt.
    built_skin: f64,
    /// A build's skin is at least this × the largest speed × Δt.
    speed_skin: f64,
    /// The largest diameter.
    d_max: f64,
    /// Candidate pairs of the last build, as keys index(a) << 32 |
    /// index(b) with id(a) < id(b), sorted: valid while the particles keep
    /// their order (or follow a known reorder).
    cand: Vec<u64>,
    /// The inverse of the last reorder (kept across steps).
    inv: Vec<u32>,
    built_at: Option<u64>,
    /// Bound on how far any particle has moved since the last build, and
    /// the largest particle speed now (reported by the runtime).
    moved: f64,
    speed: f64,
    /// The velocity of the frame the motion bounds are measured in: the
    /// particles' mean velocity at the last build. A pair's separation
    /// changes by the difference of its two displacements, which a common
    /// drift leaves unchanged, so particles falling together keep a list
    /// that a bound on their absolute motion would rebuild every sub-step.
    frame: [f64; 3],
    /// Per-particle kick lengths of the last [`Collider::apply`] (kept zero).
    kick: Vec<f64>,
    /// Lower corner of the box.
    origin: [f64; 3],
    /// With ghosts ([`Collider::compute_with_ghosts`]): which particles
    /// this rank owns (empty: all of them, the serial case).
    owned: Vec<bool>,
    /// With ghosts: the frame the ranks share (none: the particles' mean
    /// velocity at each build).
    frame_given: Option<[f64; 3]>,
    /// Verlet-list builds so far, and their wall time.
    pub builds: u64,
    /// Lists carried into a new array ([`Collider::carry`]) so far.
    pub carries: u64,
    /// Wall time spent in Verlet-list builds.
    pub build_time: std::time::Duration,
}

/// What the ranks of a distributed run decide together about their
/// neighbour lists ([`Collider::compute_with_ghosts`]).
#[derive(Debug, Clone, Copy)]
pub struct SharedList {
    /// Rebuild the list now (some rank needs to: see [`Collider::needs_list`]).
    pub rebuild: bool,
    /// The frame the motion bounds are measured in, the same on every rank.
    pub frame: [f64; 3],
}

/// Candidate pairs per task of the per-step filter.
const CAND_CHUNK: usize = 8192;

/// Pairs per batched call of the collision model: small enough that the
/// few hundred to few thousand pairs of a step spread over the pool, large
/// enough that a call's cost is spread over many pairs.
const PAIR_CHUNK: usize = 512;

/// The pairs one task of the candidate filter found: indices and the
/// minimum-image separation.
#[derive(Default)]
struct PairBuf {
    a: Vec<u32>,
    b: Vec<u32>,
    sep: [Vec<f64>; 3],
}

impl PairBuf {
    fn clear(&mut self) {
        self.a.clear();
        self.b.clear();
        for s in &mut self.sep {
            s.clear();
        }
    }

    fn push(&mut self, i: u32, j: u32, r: [f64; 3]) {
        self.a.push(i);
        self.b.push(j);
        for k in 0..3 {
            self.sep[k].push(r[k]);
        }
    }
}

/// Three arrays cut into the same consecutive pieces of `size`.
fn split3(v: &mut [Vec<f64>; 3], size: usize) -> Vec<[&mut [f64]; 3]> {
    let [a, b, c] = v;
    a.chunks_mut(size)
        .zip(b.chunks_mut(size))
        .zip(c.chunks_mut(size))
        .map(|((a, b), c)| [a, b, c])
        .collect()
}

/// A build's skin is at least this many times the largest speed × the
/// particle step. 2 would do for the step itself (the pair search reaches
/// 2 × speed × Δt), but a list built so is rebuilt at the next sub-step
/// wherever the particles are fast; with 8 it lasts about three. The found
/// pairs, and so the results, do not depend on it: cit-smoke to 6 τp gives
/// the same bits with 3, 6, 8, 10, 12 and 16, and collide 0.36 s per τp
/// with 3 (808 builds), 0.26 with 6, 0.21 with 8 (368 builds), 0.19 with
/// 12, 0.26 with 16 (2 threads), at the same peak resident set (49 MB).
pub const SPEED_SKIN: f64 = 8.0;

/// The Verlet skin in diameters at mean volume fraction `alpha`: 0.3 at
/// αp ≥ 0.05, growing as (0.05/αp)^⅓ below it, at most 1. A pair's list
/// entry costs a test per sub-step, a build a pass over every particle; in
/// a dilute suspension a particle has few candidates either way, so a wider
/// skin costs little per sub-step and lets the list last longer (cit-smoke,
/// αp = 0.01, 0.51 d: 321 → 163 builds over its first 3 τp). The contacts
/// found do not depend on the skin (see the module's notes).
pub fn skin_for(alpha: f64) -> f64 {
    if alpha > 0.0 {
        (0.3 * (0.05 / alpha).cbrt()).clamp(0.3, 1.0)
    } else {
        1.0
    }
}

impl Collider {
    /// A collider for `model` in the box at `origin` with particles no
    /// larger than `d_max`, with the skin `skin` in diameters (the case's
    /// `neighbour_skin`: [`skin_for`] the mean volume fraction by default)
    /// and a build's skin at least `speed_skin` × the largest speed × Δt
    /// ([`SPEED_SKIN`] by default).
    pub fn new(model: CollisionV2Box, origin: [f64; 3], d_max: f64, skin: f64, speed_skin: f64) -> Result<Collider> {
        let history_len = match model.history_len() {
            RResult::ROk(h) => h,
            RResult::RErr(e) => return Err(anyhow!("collision model: {}", e.message)),
        };
        // Build cells hold the radii plus the skin.
        let skin = skin * d_max;
        Ok(Collider {
            model,
            history_len,
            history: HashMap::new(),
            cell_of: Vec::new(),
            start: Vec::new(),
            order: Vec::new(),
            pi: Vec::new(),
            pj: Vec::new(),
            sep: Default::default(),
            force: Default::default(),
            force_x: Default::default(),
            ti: Default::default(),
            tj: Default::default(),
            hist: Vec::new(),
            bufs: Vec::new(),
            n_contacts: 0,
            max_overlap: 0.0,
            skin,
            built_skin: skin,
            speed_skin,
            d_max,
            cand: Vec::new(),
            inv: Vec::new(),
            built_at: None,
            moved: 0.0,
            speed: f64::INFINITY,
            frame: [0.0; 3],
            kick: Vec::new(),
            origin,
            owned: Vec::new(),
            frame_given: None,
            builds: 0,
            carries: 0,
            build_time: std::time::Duration::ZERO,
        })
    }

    /// The model's stable particle step.
    pub fn limit(&self, scales: CollisionScalesV1) -> Result<(f64, String)> {
        match self.model.time_step_limit(scales) {
            RResult::ROk(l) => Ok((l.dt, l.name.into_string())),
            RResult::RErr(e) => Err(anyhow!("collision model: {}", e.message)),
        }
    }

    /// The model's advice for contacts at `approach_speed` (see
    /// [`mesoflow_abi::CollisionV2::advice`]).
    pub fn advice(&self, scales: CollisionScalesV1, approach_speed: f64) -> Result<Vec<String>> {
        match self.model.advice(scales, approach_speed) {
            RResult::ROk(v) => Ok(v.into_iter().map(|s| s.into_string()).collect()),
            RResult::RErr(e) => Err(anyhow!("collision model: {}", e.message)),
        }
    }

    /// Find the pairs of particles that overlap now or, closing along their
    /// line of centres, would touch within `dt` in free flight: from the
    /// Verlet list (candidates within the radii plus `skin`), rebuilt when
    /// some particle has moved more than skin/2 since.
    fn find_pairs(&mut self, p: &Particles, lengths: [f64; 3], dt: f64) {
        let n = p.len();
        // One reorder since the build: carry the list through it.
        if p.reorders > 0 && self.built_at == Some(p.reorders - 1) {
            let perm = p.last_permutation();
            self.inv.resize(n, 0);
            for (k, &old) in perm.iter().enumerate() {
                self.inv[old as usize] = k as u32;
            }
            let inv = &self.inv;
            self.cand
                .par_iter_mut()
                .with_min_len(CAND_CHUNK)
                .for_each(|v| *v = key(inv[(*v >> 32) as usize], inv[(*v & 0xffff_ffff) as usize]));
            self.cand.par_sort_unstable();
            self.built_at = Some(p.reorders);
        }
        // Otherwise a reorder invalidates the index-based list. A pair not
        // in the list was farther apart than its radii plus the skin at the
        // build; it cannot touch before the end of this step unless some
        // particle has moved, or can move within the step, by skin/2.
        if self.built_at != Some(p.reorders) || self.moved + self.speed * dt > 0.5 * self.built_skin {
            let t0 = std::time::Instant::now();
            self.build_candidates(p, lengths, dt);
            self.build_time += t0.elapsed();
            self.built_at = Some(p.reorders);
            self.moved = 0.0;
            self.builds += 1;
        }
        // Candidates in fixed chunks on the pool, each filtered into its
        // own buffer, then joined in chunk order: the same pairs in the
        // same order as one serial pass.
        let nb = self.cand.len().div_ceil(CAND_CHUNK);
        self.bufs.resize_with(nb, Default::default);
        let (x, u, d) = (&p.x, &p.u, &p.d);
        let far_by = 2.0 * self.speed * dt;
        let owned = &self.owned;
        self.bufs
            .par_iter_mut()
            .zip(self.cand.par_chunks(CAND_CHUNK))
            .for_each(|(buf, cs)| {
                buf.clear();
                for &c in cs {
                    let (i, j) = ((c >> 32) as usize, (c & 0xffff_ffff) as usize);
                    // With ghosts, a pair of two ghosts is another rank's.
                    if !owned.is_empty() && !owned[i] && !owned[j] {
                        continue;
                    }
                    let mut r = [x[0][j] - x[0][i], x[1][j] - x[1][i], x[2][j] - x[2][i]];
                    for k in 0..3 {
                        r[k] = min_image(r[k], lengths[k]);
                    }
                    let reach = 0.5 * (d[i] + d[j]);
                    let r2 = r[0] * r[0] + r[1] * r[1] + r[2] * r[2];
                    // Out of reach within the step even at the largest speeds.
                    let far = reach + far_by;
                    if r2 >= far * far {
                        continue;
                    }
                    let near = r2 < reach * reach || {
                        // Closing speed along the line of centres, times |r|.
                        let c = (u[0][i] - u[0][j]) * r[0] + (u[1][i] - u[1][j]) * r[1] + (u[2][i] - u[2][j]) * r[2];
                        c > 0.0 && {
                            let dist = r2.sqrt();
                            dist - c / dist * dt < reach
                        }
                    };
                    if near {
                        buf.push(i as u32, j as u32, r);
                    }
                }
            });
        self.pi.clear();
        self.pj.clear();
        for s in &mut self.sep {
            s.clear();
        }
        for buf in &self.bufs {
            self.pi.extend_from_slice(&buf.a);
            self.pj.extend_from_slice(&buf.b);
            for k in 0..3 {
                self.sep[k].extend_from_slice(&buf.sep[k]);
            }
        }
    }

    /// A bound on the particles' largest speed now, in the frame of
    /// [`Collider::frame`].
    pub fn speed_bound(&self) -> f64 {
        self.speed
    }

    /// The velocity of the frame the motion bounds are measured in (the
    /// runtime reports displacements and speeds relative to it).
    pub fn frame(&self) -> [f64; 3] {
        self.frame
    }

    /// The runtime reports each step's motion: a bound on any particle's
    /// displacement over the step and on the largest speed at its end,
    /// both relative to [`Collider::frame`].
    pub fn note_motion(&mut self, displacement: f64, speed: f64) {
        self.moved += displacement;
        self.speed = speed;
    }

    /// Pairs that overlap now and the largest overlap / dp.
    pub fn overlaps(&mut self, p: &Particles, lengths: [f64; 3]) -> (usize, f64) {
        self.find_pairs(p, lengths, 0.0);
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

    /// Pairs and what their contacts do over the step `dt` from the current
    /// state, kept for [`Collider::apply`]; the history is then that of the
    /// end of the step.
    pub fn compute(&mut self, p: &Particles, lengths: [f64; 3], mass: &[f64], dt: f64) -> Result<()> {
        self.find_pairs(p, lengths, dt);
        let np = self.pi.len();
        let h = self.history_len;
        for v in [&mut self.force, &mut self.force_x, &mut self.ti, &mut self.tj] {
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
        let owned = &self.owned;
        let (pi, pj, sep) = (&self.pi, &self.pj, &self.sep);
        let vel = Vec3Ref::new(&p.u[0], &p.u[1], &p.u[2]);
        let omega = Vec3Ref::new(&p.w[0], &p.w[1], &p.w[2]);
        let [fx, fy, fz] = &mut self.force;
        let [gx, gy, gz] = &mut self.force_x;
        let [ax, ay, az] = &mut self.ti;
        let [bx, by, bz] = &mut self.tj;
        let hc = PAIR_CHUNK * h.max(1);
        let pieces = fx
            .par_chunks_mut(PAIR_CHUNK)
            .zip(fy.par_chunks_mut(PAIR_CHUNK))
            .zip(fz.par_chunks_mut(PAIR_CHUNK))
            .zip(
                ax.par_chunks_mut(PAIR_CHUNK)
                    .zip(ay.par_chunks_mut(PAIR_CHUNK))
                    .zip(az.par_chunks_mut(PAIR_CHUNK)),
            )
            .zip(
                bx.par_chunks_mut(PAIR_CHUNK)
                    .zip(by.par_chunks_mut(PAIR_CHUNK))
                    .zip(bz.par_chunks_mut(PAIR_CHUNK)),
            )
            .zip(
                gx.par_chunks_mut(PAIR_CHUNK)
                    .zip(gy.par_chunks_mut(PAIR_CHUNK))
                    .zip(gz.par_chunks_mut(PAIR_CHUNK)),
            )
            .zip(self.hist.par_chunks_mut(hc))
            .enumerate()
            .map(
                |(k, ((((((fx, fy), fz), ((ax, ay), az)), ((bx, by), bz)), ((gx, gy), gz)), hs))| {
                    let len = fx.len();
                    let r = k * PAIR_CHUNK..k * PAIR_CHUNK + len;
                    let input = CollisionInputV1 {
                        pair_i: pi[r.clone()].into(),
                        pair_j: pj[r.clone()].into(),
                        separation: Vec3Ref::new(&sep[0][r.clone()], &sep[1][r.clone()], &sep[2][r.clone()]),
                        velocity: vel,
                        angular_velocity: omega,
                        diameter: p.d.as_slice().into(),
                        mass: mass.into(),
                        dt,
                    };
                    let output = CollisionOutputV1 {
                        force: Vec3Mut::new(fx, fy, fz),
                        displacement_force: Vec3Mut::new(gx, gy, gz),
                        torque_i: Vec3Mut::new(ax, ay, az),
                        torque_j: Vec3Mut::new(bx, by, bz),
                        history: (&mut hs[..len * h]).into(),
                    };
                    if let RResult::RErr(e) = model.compute(input, output) {
                        return Err(anyhow!("stage collide: collision model: {}", e.message));
                    }
                    // The piece's contacts and its largest overlap / dp
                    // (the first pair of the largest).
                    let (mut contacts, mut worst, mut at) = (0, 0.0f64, 0);
                    for k in r {
                        let (i, j) = (pi[k] as usize, pj[k] as usize);
                        let s = [sep[0][k], sep[1][k], sep[2][k]];
                        let ov = 0.5 * (p.d[i] + p.d[j]) - (s[0] * s[0] + s[1] * s[1] + s[2] * s[2]).sqrt();
                        if ov > 0.0 {
                            // A contact across ranks counts where its
                            // first particle is owned.
                            contacts += usize::from(owned.is_empty() || owned[i]);
                            let rel = ov / p.d[i].min(p.d[j]);
                            if rel > worst {
                                (worst, at) = (rel, k);
                            }
                        }
                    }
                    Ok((contacts, worst, at))
                },
            )
            .collect::<Result<Vec<_>>>()?;
        // In piece order: the first pair of the largest overlap, as one
        // pass would find it.
        let (mut contacts, mut worst, mut at) = (0, 0.0f64, 0);
        for &(c, w, k) in &pieces {
            contacts += c;
            if w > worst {
                (worst, at) = (w, k);
            }
        }
        self.n_contacts = contacts;
        self.max_overlap = worst;
        if worst > MAX_OVERLAP {
            let (i, j) = (self.pi[at] as usize, self.pj[at] as usize);
            let v = (0..3).map(|k| (p.u[k][i] - p.u[k][j]).powi(2)).sum::<f64>().sqrt();
            let dmin = p.d[i].min(p.d[j]);
            let scales = CollisionScalesV1 {
                min_diameter: dmin,
                min_mass: mass[i].min(mass[j]),
                max_fluctuation: v,
                fluid_dt: dt,
            };
            let said = self.advice(scales, v).unwrap_or_default();
            bail!(
                "stage collide: particles id {} and id {} overlap by {worst:.3} of the smaller diameter (limit {MAX_OVERLAP}) at relative speed {v:.3e}: the contacts are too soft for these approach speeds; {}",
                p.id[i],
                p.id[j],
                if said.is_empty() {
                    "make the collision model stiffer (`mesoflow check` prints its advice)".to_string()
                } else {
                    format!("the collision model advises: {}", said.join("; "))
                }
            );
        }
        Ok(())
    }

    /// [`Collider::compute`] for one rank of a distributed run: `p` holds
    /// the rank's own particles and the ghosts (the other ranks' particles
    /// within reach of its block), all in the order the serial run has
    /// them, and `owned` marks the rank's own. Only pairs with an own
    /// particle are found: the serial list's pairs of these particles, in
    /// its order, so each own particle takes the serial run's terms in the
    /// serial order ([`Collider::apply`]). The list is rebuilt, and
    /// measures motion, as `list` says (every rank alike); the pairs found
    /// do not depend on when the list was built. [`Collider::n_contacts`] counts
    /// the contacts whose first particle is own, so that the ranks' counts
    /// add up to the serial one; [`Collider::max_overlap`] is over every
    /// pair found. Then [`Collider::commit_history`] with the same `p`,
    /// and [`Collider::localize`] before [`Collider::apply`] to the own
    /// particles alone.
    pub fn compute_with_ghosts(
        &mut self,
        p: &Particles,
        owned: &[bool],
        lengths: [f64; 3],
        mass: &[f64],
        dt: f64,
        list: SharedList,
    ) -> Result<()> {
        assert_eq!(owned.len(), p.len(), "one ownership flag per particle");
        self.owned.clear();
        self.owned.extend_from_slice(owned);
        self.frame_given = Some(list.frame);
        if list.rebuild {
            self.built_at = None;
        }
        self.compute(p, lengths, mass, dt)
    }

    /// Whether the next [`Collider::compute`] on `p` over `dt` rebuilds the
    /// list (a distributed run's ranks rebuild together: their lists hold
    /// each other's particles).
    pub fn needs_list(&self, p: &Particles, dt: f64) -> bool {
        self.built_at != Some(p.reorders) || self.moved + self.speed * dt > 0.5 * self.built_skin
    }

    /// Whether the list was built over (or carried into) the array `p`
    /// (else the next [`Collider::compute`] rebuilds it, whatever the
    /// motion).
    pub fn has_list_for(&self, p: &Particles) -> bool {
        self.built_at == Some(p.reorders)
    }

    /// The largest motion of any particle in the list's frame since the
    /// build (summed over the sub-steps) and the skin of the build: the
    /// list holds while the motion and the next sub-step's stay within
    /// half the skin.
    pub fn motion_and_skin(&self) -> (f64, f64) {
        (self.moved, self.built_skin)
    }

    /// Take `moved` as the motion since the build (a distributed run's
    /// ranks take the largest of theirs: their lists hold each other's
    /// particles, which move from rank to rank).
    pub fn set_moved(&mut self, moved: f64) {
        self.moved = moved;
    }

    /// Carry the list into the array `p`: `map[k]` is the index in `p` of
    /// particle `k` of the array the list was built over, or `u32::MAX`
    /// for one `p` does not hold, whose pairs are dropped. The list stays
    /// the list of the particles it lists; it is complete for a particle of
    /// `p` only if all the particles within its reach at the build are in
    /// `p` too, which the caller ensures (a distributed rank's own
    /// particles after a migration: `sim::distributed`).
    pub fn carry(&mut self, map: &[u32], p: &Particles) {
        self.cand.retain_mut(|v| {
            let (a, b) = (map[(*v >> 32) as usize], map[(*v & 0xffff_ffff) as usize]);
            if a == u32::MAX || b == u32::MAX {
                return false;
            }
            *v = key(a, b);
            true
        });
        self.cand.par_sort_unstable();
        self.built_at = Some(p.reorders);
        self.carries += 1;
    }

    /// The skin a build at the largest speed `speed` (in the list's frame)
    /// over `dt` takes: pairs closer than their radii plus this are listed.
    pub fn build_skin(&self, speed: f64, dt: f64) -> f64 {
        self.skin.max(self.speed_skin * speed * dt)
    }

    /// The pairs of the last [`Collider::compute`] (or
    /// [`Collider::compute_with_ghosts`]): the indices of their first and
    /// second particles, in the order their terms are applied.
    pub fn pairs(&self) -> (&[u32], &[u32]) {
        (&self.pi, &self.pj)
    }

    /// After [`Collider::compute_with_ghosts`] and
    /// [`Collider::commit_history`]: renumber the pairs for the own
    /// particles alone (`to_own[i]`: the index among them of particle `i`
    /// of the array the pairs were found in, `u32::MAX` for a ghost, whose
    /// terms [`Collider::apply`] then skips).
    pub fn localize(&mut self, to_own: &[u32]) {
        for v in [&mut self.pi, &mut self.pj] {
            for i in v.iter_mut() {
                *i = to_own[*i as usize];
            }
        }
        self.owned.clear();
    }

    /// Give the particles what the contacts of the last [`Collider::compute`]
    /// did over the step `dt`: Δu = F̄ Δt/m, Δx = F̂ Δt²/(2m) (positions
    /// wrapped into the box at `origin`), Δω = T̄ Δt/I. Each particle takes
    /// its contacts' terms in pair order, so the sums do not depend on the
    /// number of threads: the particles are cut into blocks of indices, and
    /// each block's task walks the whole pair list in order, applying the
    /// terms of its own particles (a serial pass is the one-block case).
    /// The velocity kicks per unit mass are also added to `impulse`
    /// (two-way coupling keeps them out of the exchange). Returns the
    /// largest kick length and the largest speed of a kicked particle.
    #[allow(clippy::too_many_arguments)]
    pub fn apply(
        &mut self,
        p: &mut Particles,
        mass: &[f64],
        inertia: &[f64],
        dt: f64,
        origin: [f64; 3],
        lengths: [f64; 3],
        impulse: Option<&mut [Vec<f64>; 3]>,
    ) -> (f64, f64) {
        let n = p.len();
        self.kick.resize(n, 0.0);
        if self.pi.is_empty() || n == 0 {
            return (0.0, 0.0);
        }
        // A task walks every pair: a few blocks (the pool's threads, at
        // most 8) keep that walk small against the terms it applies, and
        // a step with few contacts is one block (a second thread costs
        // more to wake than a hundred pairs take).
        let blocks = rayon::current_num_threads().clamp(1, 8).min(1 + self.pi.len() / 256);
        let bs = n.div_ceil(blocks);
        let (xs, us, ws) = (split3(&mut p.x, bs), split3(&mut p.u, bs), split3(&mut p.w, bs));
        let mut imps: Vec<Option<[&mut [f64]; 3]>> = match impulse {
            Some(v) => split3(v, bs).into_iter().map(Some).collect(),
            None => (0..xs.len()).map(|_| None).collect(),
        };
        let tasks: Vec<_> = xs
            .into_iter()
            .zip(us)
            .zip(ws)
            .zip(imps.drain(..))
            .zip(self.kick.chunks_mut(bs))
            .enumerate()
            .collect();
        let (pi, pj, force, force_x, ti, tj, frame) = (
            &self.pi,
            &self.pj,
            &self.force,
            &self.force_x,
            &self.ti,
            &self.tj,
            self.frame,
        );
        let h = 0.5 * dt * dt;
        tasks
            .into_par_iter()
            .map(|(blk, ((((x, u), w), mut imp), kick))| {
                let lo = blk * bs;
                let hi = lo + kick.len();
                let mine = |i: usize| (lo..hi).contains(&i);
                for k in 0..pi.len() {
                    // The second particle takes the opposite force and
                    // the pair's other torque.
                    for (side, q) in [pi[k] as usize, pj[k] as usize].into_iter().enumerate() {
                        if !mine(q) {
                            continue;
                        }
                        let (m, mut len2) = (q - lo, 0.0f64);
                        for c in 0..3 {
                            let (f, g, t) = if side == 0 {
                                (force[c][k], force_x[c][k], ti[c][k])
                            } else {
                                (-force[c][k], -force_x[c][k], tj[c][k])
                            };
                            let (du, dx) = (f * dt / mass[q], g * h / mass[q]);
                            u[c][m] += du;
                            x[c][m] += dx;
                            len2 += dx * dx;
                            w[c][m] += t * dt / inertia[q];
                            if let Some(imp) = imp.as_mut() {
                                imp[c][m] += du;
                            }
                        }
                        kick[m] += len2.sqrt();
                    }
                }
                let (mut longest, mut fastest) = (0.0f64, 0.0f64);
                for k in 0..pi.len() {
                    for i in [pi[k] as usize, pj[k] as usize] {
                        if !mine(i) {
                            continue;
                        }
                        let m = i - lo;
                        longest = longest.max(kick[m]);
                        kick[m] = 0.0;
                        let mut v2 = 0.0;
                        for c in 0..3 {
                            let (o, l, xv) = (origin[c], lengths[c], x[c][m]);
                            if xv < o || xv >= o + l {
                                x[c][m] = crate::sim::wrap(xv, o, l);
                            }
                            let v = u[c][m] - frame[c];
                            v2 += v * v;
                        }
                        fastest = fastest.max(v2.sqrt());
                    }
                }
                (longest, fastest)
            })
            .reduce(|| (0.0, 0.0), |a, b| (a.0.max(b.0), a.1.max(b.1)))
    }

    /// Replace the contact history (from a checkpoint) and rebuild the
    /// neighbour list at the next step. The pairs evaluated do not depend
    /// on when the list was built (every pair that can touch within the
    /// step is in any valid list, and pairs run in index order), so a
    /// restarted run follows the uninterrupted one bit for bit.
    pub fn restore(&mut self, history: HashMap<(u64, u64), Vec<f64>>) {
        self.history = history;
        self.built_at = None;
        self.moved = 0.0;
    }

    /// Keep the history of the end of the step.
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
