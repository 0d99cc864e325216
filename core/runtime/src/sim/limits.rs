//! The time-step limits and the choice of Δt and of the particle sub-steps.

use super::*;

/// A fixed step the limits refuse before it is taken: the state is still
/// the last step's end, which the run keeps in a checkpoint so that it can
/// continue with a smaller step (`--new-time-step`).
#[derive(Debug)]
pub struct StepRefused(pub String);

impl std::fmt::Display for StepRefused {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for StepRefused {}

impl Simulation {
    /// The largest drag rate β over the particles (zero without drag,
    /// where β stays at its initial zeros; any order gives the same
    /// maximum, so the pass runs on the pool).
    fn beta_max(&self) -> f64 {
        if self.drag.is_none() {
            return 0.0;
        }
        let b = self
            .scratch
            .beta
            .par_chunks(CHUNK)
            .map(|b| b.iter().cloned().fold(0.0, f64::max))
            .reduce(|| 0.0, f64::max);
        // Distributed: the largest over every rank's particles (the step
        // it limits is the ranks' one step).
        self.max_over_ranks(b)
    }

    /// The step limits that apply now (the fluid's, the explicit drag
    /// limit of `rk2`, the explicit two-way coupling limit, the particle
    /// CFL of two-way coupling), tightest first. A limit that is not a positive number (NaN, 0, negative) is an
    /// error naming its source.
    pub fn limits(&self) -> Result<Vec<Limit>> {
        Ok(self.limits_and_bound()?.0)
    }

    /// The limits and the coupling's no-overshoot bound, from one pass
    /// over β and one over the cells (`choose_dt` runs this every step).
    pub(super) fn limits_and_bound(&self) -> Result<(Vec<Limit>, Option<Limit>)> {
        // The αf the next step starts from (two-way; the fluid takes an
        // empty view as αf = 1).
        // With the gas on the ranks' blocks: the block's, with ghosts.
        let alpha_f: &[f64] = match self.fluid_block() {
            Some(on) => on.alpha_f(),
            None if self.coupling.two_way => &self.coupling.alpha_f,
            None => &[],
        };
        let f = rerr(self.fluid.time_step_limit(1.0, alpha_f.into()), "fluid")?;
        let mut v = vec![Limit {
            dt: f.dt,
            name: f.name.into_string(),
        }];
        let bmax = self.beta_max();
        if self.integrator == Integrator::Rk2 && self.drag.is_some() {
            v.push(Limit {
                dt: if bmax > 0.0 { 2.0 / bmax } else { f64::INFINITY },
                name: "explicit drag (rk2: beta dt <= 2)".to_string(),
            });
        }
        let coupling = self.coupling_limits_for(bmax);
        if let Some((stable, _)) = &coupling {
            v.push(stable.clone());
        }
        if self.coupling.two_way {
            // The particles are deposited at the end of the step only: none
            // may cross more than one cell per step in any direction.
            let h = self.mesh.spacing;
            let u = &self.particles.u;
            let n = self.particles.len();
            if self.coupling.response.is_some() {
                // Without the explicit coupling's limits nothing else keeps
                // a particle starting from rest within its cell: the
                // distance |u| Δt + |a| Δt²/2 ≤ Δx, with a the particle's
                // acceleration at the step's start (per component:
                // Δt = 2Δx/(|u| + √(u² + 2|a|Δx))).
                let s = &self.scratch;
                let g = self.case.scene.gravity;
                let dt = (0..n.div_ceil(CHUNK))
                    .into_par_iter()
                    .map(|k| {
                        let mut best = f64::INFINITY;
                        for i in k * CHUNK..((k + 1) * CHUNK).min(n) {
                            for c in 0..3 {
                                let a = (s.fluid_force(u, c, i) + g[c]).abs();
                                let w = u[c][i].abs();
                                let d = 2.0 * h[c] / (w + (w * w + 2.0 * a * h[c]).sqrt());
                                best = best.min(d);
                            }
                        }
                        best
                    })
                    .reduce(|| f64::INFINITY, f64::min);
                v.push(Limit {
                    dt: -self.max_over_ranks(-dt),
                    name: "particle CFL (|up| dt + |ap| dt^2/2 <= dx)".to_string(),
                });
            } else {
                let rate = (0..n.div_ceil(CHUNK))
                    .into_par_iter()
                    .map(|k| {
                        (k * CHUNK..((k + 1) * CHUNK).min(n))
                            .map(|i| (0..3).map(|c| u[c][i].abs() / h[c]).fold(0.0, f64::max))
                            .fold(0.0, f64::max)
                    })
                    .reduce(|| 0.0, f64::max);
                let rate = self.max_over_ranks(rate);
                v.push(Limit {
                    dt: if rate > 0.0 { 1.0 / rate } else { f64::INFINITY },
                    name: "particle CFL (|up| dt/dx <= 1)".to_string(),
                });
            }
        }
        if let Some(bad) = v.iter().find(|l| l.dt.is_nan() || l.dt <= 0.0) {
            bail!(
                "time-step limit of {} is {} (must be a positive number)",
                bad.name,
                bad.dt
            );
        }
        v.sort_by(|a, b| a.dt.total_cmp(&b.dt));
        Ok((v, coupling.map(|(_, bound)| bound)))
    }

    /// The explicit two-way coupling's two bounds on Δt, from the densest
    /// cell's mass loading φ_loc = ρp αp/(ρf αf) and the largest drag
    /// coefficient β. Over a step the particles relax toward the fluid
    /// exactly (exponential integrator) but the fluid takes the reaction
    /// explicitly, so the slip w = uf − up of a uniform suspension is
    /// multiplied per step by A = 1 − x, x = (1 + φ_loc)(1 − e^(−βΔt)),
    /// where the exact factor is e^(−(1+φ_loc)βΔt). Stable for x ≤ 2
    /// (|A| ≤ 1); without overshoot — the slip relaxing monotonically as it
    /// does physically — only for x ≤ 1 (A ≥ 0). At x near 2 the run is
    /// stable but the slip flips sign every step, decaying as |A|^n: not an
    /// answer. Returns (stability limit, accuracy bound); None without
    /// two-way coupling or drag, or with the local fluid response.
    pub fn coupling_limits(&self) -> Option<(Limit, Limit)> {
        self.coupling_limits_for(self.beta_max())
    }

    /// The densest cell's mass loading φ_loc = ρp αp/(ρf αf) (0 without
    /// two-way coupling). With the gas on the ranks' blocks, over the
    /// blocks' cells (their ghosts repeat other cells) and then the ranks
    /// (every rank calls this together).
    pub fn local_mass_loading_max(&self) -> f64 {
        let s = &self.case.scene;
        let max = |af: &[f64]| {
            af.iter()
                .map(|af| s.rho_p * (1.0 - af) / (s.rho_f * af))
                .fold(0.0, f64::max)
        };
        match self.fluid_block() {
            Some(on) => self.max_over_ranks(max(on.alpha_f())),
            None => max(&self.coupling.alpha_f),
        }
    }

    pub(super) fn coupling_limits_for(&self, bmax: f64) -> Option<(Limit, Limit)> {
        // Both bounds belong to the frozen fluid: with the gas responding
        // locally (`fluid_response = "local"`, once the gas has a last step
        // to respond from) a uniform suspension relaxes exactly at any Δt,
        // so neither applies.
        let responding = self
            .coupling
            .response
            .as_ref()
            .is_some_and(|r| r.rate[0].len() == self.mesh.n_cells());
        if !self.coupling.two_way || responding || bmax.is_nan() || bmax <= 0.0 {
            return None;
        }
        let phi = self.local_mass_loading_max();
        if phi.is_nan() || phi <= 0.0 {
            return None;
        }
        // x(Δt) = c for Δt = −ln(1 − c/(1 + φ))/β; never reached when 1 + φ ≤ c.
        let at = |c: f64| {
            if 1.0 + phi <= c {
                f64::INFINITY
            } else {
                -(-c / (1.0 + phi)).ln_1p() / bmax
            }
        };
        Some((
            Limit {
                dt: at(2.0),
                name: "explicit two-way coupling ((1+phi_loc)(1-exp(-beta dt)) <= 2)".to_string(),
            },
            Limit {
                dt: at(1.0),
                name: "two-way coupling without overshoot ((1+phi_loc)(1-exp(-beta dt)) <= 1)".to_string(),
            },
        ))
    }

    /// Choose Δt for the next step: the fixed `time.dt` (checked against
    /// every limit) or `cfl` times the tightest limit; never more than `max_dt`.
    pub fn choose_dt(&mut self, max_dt: f64) -> Result<()> {
        let (limits, accuracy) = self.limits_and_bound()?;
        let tight = limits.first().cloned().unwrap_or(Limit {
            dt: f64::INFINITY,
            name: "none".into(),
        });
        match self.case.dt {
            Some(dt) => {
                if dt > tight.dt {
                    bail!(StepRefused(format!(
                        "{}: time.dt: {dt} exceeds the stability limit {} set by {} at t = {}{}",
                        self.case.locate(&["time", "dt"], Part::Value),
                        tight.dt,
                        tight.name,
                        self.clock.time,
                        if self.integrator == Integrator::Rk2 && tight.name.starts_with("explicit drag") {
                            "; use integrator = \"exponential\" or a smaller dt"
                        } else {
                            ""
                        }
                    )));
                }
                if let Some(a) = accuracy.as_ref().filter(|a| dt > a.dt) {
                    // x = 1 at a.dt fixes 1 + φ_loc = 1/(1 − e^(−β a.dt)).
                    let bmax = self.beta_max();
                    let one_plus_phi = 1.0 / -(-bmax * a.dt).exp_m1();
                    let x = one_plus_phi * -(-bmax * dt).exp_m1();
                    let exact = (-one_plus_phi * bmax * dt).exp();
                    bail!(StepRefused(format!(
                        "{}: time.dt: {dt} exceeds {} set by {} at t = {}: the slip between gas and particles would overshoot, flipping sign every step (amplification {:.3} per step where the exact one is {:.3}); use dt <= {} or drop dt for the cfl rule",
                        self.case.locate(&["time", "dt"], Part::Value),
                        a.dt,
                        a.name,
                        self.clock.time,
                        1.0 - x,
                        exact,
                        a.dt
                    )));
                }
                self.clock.dt = dt;
                self.clock.dt_source = "time.dt (fixed)".into();
            }
            None => {
                if !tight.dt.is_finite() {
                    bail!(CaseError(format!(
                        "{}: time: no stability limit bounds this scene (fluid: {}); give `dt`",
                        self.case.locate(&["time"], Part::Key),
                        limits.first().map_or("none", |l| l.name.as_str())
                    )));
                }
                self.clock.dt = self.case.spec.time.cfl * tight.dt;
                self.clock.dt_source = format!("cfl x {}", tight.name);
                if let Some(a) = accuracy.filter(|a| a.dt < self.clock.dt) {
                    self.clock.dt = a.dt;
                    self.clock.dt_source = a.name;
                }
            }
        }
        self.clock.dt = self.clock.dt.min(max_dt);
        self.clock.limit = tight;
        Ok(())
    }

    /// Number of particle sub-steps for the fluid step `self.clock.dt`.
    pub fn substeps(&self) -> Result<u64> {
        let Some(col) = &self.collider else {
            return Ok(1);
        };
        let (lim, name) = col.limit(self.collision_scales())?;
        if lim.is_nan() || lim <= 0.0 {
            bail!("time-step limit of {name} is {lim} (must be a positive number)");
        }
        // Within a rounding error of a whole number of limits: that number.
        Ok(((self.clock.dt / lim) * (1.0 - 1e-12)).ceil().max(1.0) as u64)
    }

    /// What the collision model's step limit may depend on.
    pub fn collision_scales(&self) -> CollisionScalesV1 {
        let p = &self.particles;
        let (u, n) = (&p.u, p.len());
        // The mean velocity in lanes (four running sums per chunk, which
        // vectorise, unlike the monitor's one), the chunks in order: the
        // same value for any number of threads. This runs every step.
        let sums: Vec<[f64; 3]> = (0..n.div_ceil(CHUNK))
            .into_par_iter()
            .with_min_len(min_len(n.div_ceil(CHUNK)))
            .map(|k| [0, 1, 2].map(|c| lane_sum(&u[c][k * CHUNK..((k + 1) * CHUNK).min(n)])))
            .collect();
        let mut mean = [0, 1, 2].map(|c| sums.iter().map(|s| s[c]).sum::<f64>() / n.max(1) as f64);
        if let Some(d) = self.distributed() {
            // Every rank must hand the model the same scales (its limit
            // sets the sub-steps): the mean of all ranks' particles, their
            // sums added in rank order. Not the serial run's bits (its sum
            // runs over the serial array's chunks): the one value of a
            // distributed run that is not, and the default soft-sphere
            // model's limit does not read it (docs/distributed.md).
            let part = [0, 1, 2].map(|c| sums.iter().map(|s| s[c]).sum::<f64>());
            let all = d.cart().all_gather(&[part[0], part[1], part[2], n as f64]);
            let total = all.iter().map(|r| r[3]).sum::<f64>().max(1.0);
            mean = [0, 1, 2].map(|c| all.iter().map(|r| r[c]).sum::<f64>() / total);
        }
        let fl2 = (0..n.div_ceil(CHUNK))
            .into_par_iter()
            .with_min_len(min_len(n.div_ceil(CHUNK)))
            .map(|k| {
                let r = k * CHUNK..((k + 1) * CHUNK).min(n);
                let (a, b, c) = (&u[0][r.clone()], &u[1][r.clone()], &u[2][r]);
                let mut top = [0.0f64; 4];
                for (m, ((a, b), c)) in a.iter().zip(b).zip(c).enumerate() {
                    let v = [a - mean[0], b - mean[1], c - mean[2]];
                    let q = v[0] * v[0] + v[1] * v[1] + v[2] * v[2];
                    let t = &mut top[m % 4];
                    *t = if q > *t { q } else { *t };
                }
                top.iter().fold(0.0, |x: f64, &y| x.max(y))
            })
            .reduce(|| 0.0, f64::max);
        let fl2 = match self.distributed() {
            Some(d) => d.cart().all_gather(&[fl2]).iter().map(|r| r[0]).fold(0.0, f64::max),
            None => fl2,
        };
        let dmin = self.d_min;
        CollisionScalesV1 {
            min_diameter: dmin,
            min_mass: self.case.scene.rho_p * std::f64::consts::PI * dmin.powi(3) / 6.0,
            max_fluctuation: fl2.sqrt(),
            fluid_dt: self.clock.dt,
        }
    }

    /// β may change within a step (nonlinear drag): re-check β Δt ≤ 2.
    pub(super) fn check_rk2_stage(&self) -> Result<()> {
        let bmax = self.beta_max();
        if self.integrator == Integrator::Rk2 && bmax * self.clock.dt_sub > 2.0 {
            bail!(
                "stage forces: beta dt = {} > 2 at the midpoint of the step at t = {}: the rk2 integrator is unstable; use integrator = \"exponential\" or a smaller dt",
                bmax * self.clock.dt_sub,
                self.clock.time
            );
        }
        Ok(())
    }
}

/// The sum of `v` in four interleaved running sums, added at the end: a
/// fixed order (the same bits on any machine and thread count) that the
/// compiler can vectorise.
fn lane_sum(v: &[f64]) -> f64 {
    let mut lanes = [0.0f64; 4];
    let mut it = v.chunks_exact(4);
    for q in &mut it {
        for l in 0..4 {
            lanes[l] += q[l];
        }
    }
    for (l, x) in it.remainder().iter().enumerate() {
        lanes[l] += x;
    }
    (lanes[0] + lanes[1]) + (lanes[2] + lanes[3])
}
