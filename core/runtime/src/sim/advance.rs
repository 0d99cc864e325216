//! The particle update: contacts, the integrators, the periodic wrap, the exchange of two-way coupling and the sort by cell.

use super::response::phi3;
use super::*;

/// φ₁(z) = (1 − e^(−z))/z and φ₂(z) = (z − 1 + e^(−z))/z², accurate for
/// all z ≥ 0: a series below 1e-2, where the closed forms cancel.
#[inline]
pub fn phi12(z: f64) -> (f64, f64) {
    if z < 1e-2 {
        phi12_series(z)
    } else {
        phi12_closed(z)
    }
}

#[inline]
pub(super) fn phi12_series(z: f64) -> (f64, f64) {
    // Truncation error below z⁶/7! ≈ 2e-16 at z = 1e-2.
    let phi1 = 1.0 - z / 2.0 * (1.0 - z / 3.0 * (1.0 - z / 4.0 * (1.0 - z / 5.0 * (1.0 - z / 6.0))));
    let phi2 = 0.5 * (1.0 - z / 3.0 * (1.0 - z / 4.0 * (1.0 - z / 5.0 * (1.0 - z / 6.0 * (1.0 - z / 7.0)))));
    (phi1, phi2)
}

#[inline]
pub(super) fn phi12_closed(z: f64) -> (f64, f64) {
    let em = (-z).exp_m1(); // e^(−z) − 1, without cancellation
    (-em / z, (z + em) / (z * z))
}

pub(crate) use mesoflow_abi::periodic::wrap;

/// Three arrays shared by parallel tasks that each own a chunk.
struct SharedMut {
    ptr: [*mut f64; 3],
    len: usize,
}

// SAFETY: tasks access disjoint chunks (see `chunk`).
unsafe impl Sync for SharedMut {}
unsafe impl Send for SharedMut {}

impl SharedMut {
    pub(super) fn new3(v: &mut [Vec<f64>; 3]) -> SharedMut {
        let len = v[0].len().min(v[1].len()).min(v[2].len());
        let [a, b, c] = v;
        SharedMut {
            ptr: [a.as_mut_ptr(), b.as_mut_ptr(), c.as_mut_ptr()],
            len,
        }
    }

    /// The range `r` of the three arrays (empty if they are shorter).
    ///
    /// # Safety
    /// No two live chunks may overlap.
    #[allow(clippy::mut_from_ref)]
    unsafe fn chunk(&self, r: std::ops::Range<usize>) -> [&mut [f64]; 3] {
        if r.end > self.len {
            return Default::default();
        }
        self.ptr
            .map(|p| unsafe { std::slice::from_raw_parts_mut(p.add(r.start), r.end - r.start) })
    }
}

impl Simulation {
    /// Masses and moments of inertia, recomputed after a reorder.
    pub(super) fn refresh_masses(&mut self) {
        let p = &self.particles;
        let s = &mut self.scratch;
        if s.mass.len() == p.len() && s.mass_at == p.reorders {
            return;
        }
        let rho = self.case.scene.rho_p;
        s.mass.clear();
        s.mass
            .extend(p.d.iter().map(|d| rho * std::f64::consts::PI * d * d * d / 6.0));
        s.inertia.clear();
        s.inertia.extend(s.mass.iter().zip(&p.d).map(|(m, d)| m * d * d / 10.0));
        s.mass_at = p.reorders;
    }

    pub(super) fn collide(&mut self) -> Result<()> {
        if self.collider.is_none() {
            return Ok(());
        }
        if self.dist.is_some() {
            return self.collide_distributed();
        }
        self.refresh_masses();
        let (Some(col), p, s) = (&mut self.collider, &self.particles, &self.scratch) else {
            return Ok(());
        };
        col.compute(p, self.mesh.lengths(), &s.mass, self.clock.dt_sub)?;
        col.commit_history(p);
        Ok(())
    }

    /// Apply the contacts of the sub-step and report the particles' motion
    /// to the neighbour list.
    pub(super) fn kick(&mut self, first_sub: bool) -> Result<()> {
        let two_way = self.coupling.two_way;
        let (Some(col), p, s) = (&mut self.collider, &mut self.particles, &mut self.scratch) else {
            return Ok(());
        };
        if two_way && first_sub {
            for c in 0..3 {
                s.fc_imp[c].fill(0.0);
            }
        }
        let (kick, fastest) = col.apply(
            p,
            &s.mass,
            &s.inertia,
            self.clock.dt_sub,
            self.mesh.origin,
            self.mesh.lengths(),
            two_way.then_some(&mut s.fc_imp),
        );
        col.note_motion(self.clock.motion.0 + kick, self.clock.motion.1.max(fastest));
        Ok(())
    }

    /// One integrator stage of one particle sub-step under the smooth
    /// forces (drag, fluid stresses, gravity): a single parallel pass over
    /// fixed chunks of particles, all components at once (update, periodic
    /// wrap, the finite check, and the motion bounds the neighbour list
    /// needs).
    pub(super) fn advance(&mut self, sub: usize, stage: usize) -> Result<()> {
        let dt = self.clock.dt_sub;
        let g = self.case.scene.gravity;
        let integ = self.integrator;
        let stages = integ.stages();
        let two_way = self.coupling.two_way;
        let lengths = self.mesh.lengths();
        let origin = self.mesh.origin;
        let no_drag = self.drag.is_none();
        // The gas's local response over the step (exponential only).
        let resp = self
            .coupling
            .response
            .as_ref()
            .filter(|r| r.active && integ == Integrator::Exponential);
        // The sub-step's start within the fluid step.
        let t_sub = sub as f64 * dt;
        let s = &mut self.scratch;
        let p = &mut self.particles;
        let n = p.len();
        let save_start = stages == 2 && stage == 0;
        if save_start {
            for v in [&mut s.x0, &mut s.u0] {
                for c in v.iter_mut() {
                    c.resize(n, 0.0);
                }
            }
        }
        let start_two_way = two_way && sub == 0 && stage == 0;
        let last_stage = stage + 1 == stages;
        // The step of this stage for the exponential factors.
        let h = match (integ, stage) {
            (Integrator::ExponentialMidpoint, 0) => 0.5 * dt,
            _ => dt,
        };
        let exp = matches!(integ, Integrator::Exponential | Integrator::ExponentialMidpoint);
        let pos_shared = SharedMut::new3(&mut p.x);
        let vel_shared = SharedMut::new3(&mut p.u);
        let pos0_shared = SharedMut::new3(&mut s.x0);
        let vel0_shared = SharedMut::new3(&mut s.u0);
        let vel_start_shared = SharedMut::new3(&mut s.u_start);
        let (beta, uf, rest) = (&s.beta, &s.uf, &s.rest);
        let stress: [Option<&[f64]>; 3] = std::array::from_fn(|c| {
            if s.stress_uniform.is_some() {
                None
            } else {
                Some(s.stress[c].as_slice())
            }
        });
        let stress_u = s.stress_uniform.unwrap_or([0.0; 3]);
        // Without drag and with a uniform acceleration b, every particle's
        // speed changes by at most |b| Δt: the motion bounds follow from
        // the largest speed at the start, no per-particle tracking needed.
        let uniform = no_drag && s.stress_uniform.is_some();
        let b_uniform = (0..3).map(|c| (g[c] + stress_u[c]).powi(2)).sum::<f64>().sqrt();
        let v_start = self.collider.as_ref().map_or(f64::INFINITY, |c| c.speed_bound());
        // The motion bounds are relative to the neighbour list's frame.
        let frame = self.collider.as_ref().map_or([0.0; 3], |c| c.frame());
        let frame_dt = frame.map(|v| v * dt);
        let track = last_stage && !uniform;
        let chunks = (0..n.div_ceil(CHUNK))
            .into_par_iter()
            .with_min_len(min_len(n.div_ceil(CHUNK)))
            .map(|k| {
                let r = k * CHUNK..((k + 1) * CHUNK).min(n);
                // SAFETY: chunk k is this task's in every array.
                let (x, u) = unsafe { (pos_shared.chunk(r.clone()), vel_shared.chunk(r.clone())) };
                let (x0, u0) = if stages == 2 {
                    unsafe { (pos0_shared.chunk(r.clone()), vel0_shared.chunk(r.clone())) }
                } else {
                    Default::default()
                };
                let us = if two_way {
                    unsafe { vel_start_shared.chunk(r.clone()) }
                } else {
                    Default::default()
                };
                // φ₁, φ₂ once per particle (one exp_m1, reused over runs of
                // equal β), then one component at a time: few memory
                // streams per loop, which the prefetchers can follow.
                let len = r.end - r.start;
                let mut phi = Vec::new();
                if exp && !no_drag {
                    phi.resize(len, (1.0, 0.5));
                    let mut last = (f64::NAN, 1.0, 0.5);
                    for (m, i) in r.clone().enumerate() {
                        let z = beta[i] * h;
                        if z != last.0 {
                            let (a, b) = phi12(z);
                            last = (z, a, b);
                        }
                        phi[m] = (last.1, last.2);
                    }
                }
                // With the local response, per particle: φ₃(βh),
                // e^(−βh) h φ₁(φβh), φ₁(κh) and e^(−κ t_sub).
                let extra: Vec<[f64; 4]> = match resp {
                    Some(rp) if !no_drag => r
                        .clone()
                        .enumerate()
                        .map(|(m, i)| {
                            let (z, k) = (beta[i] * h, rp.kappa[i]);
                            let e_z = 1.0 - z * phi[m].0;
                            [
                                phi3(z),
                                e_z * h * phi12(rp.phi[i] * z).0,
                                phi12(k * h).0,
                                (-k * t_sub).exp(),
                            ]
                        })
                        .collect(),
                    _ => Vec::new(),
                };
                // Per particle: displacement² over the sub-step and speed²
                // at its end (last stage only); `bad` flags a non-finite
                // value (0·inf and 0·NaN are NaN; an or, unlike a running
                // sum, does not chain the loop's iterations).
                let mut disp2 = vec![0.0f64; if track { len } else { 0 }];
                let mut speed2 = vec![0.0f64; if track { len } else { 0 }];
                let mut bad = false;
                for c in 0..3 {
                    let (xc, uc) = (&mut *x[c], &mut *u[c]);
                    if save_start {
                        x0[c].copy_from_slice(xc);
                        u0[c].copy_from_slice(uc);
                    }
                    if start_two_way {
                        us[c].copy_from_slice(uc);
                    }
                    let stress_c = stress[c].map(|a| &a[r.clone()]);
                    let b0 = g[c] + stress_u[c];
                    if no_drag {
                        // Constant acceleration: exact for every integrator,
                        // a tight loop per case.
                        let t = if stages == 2 && stage == 0 { 0.5 * dt } else { dt };
                        let acc = |m: usize| b0 + stress_c.map_or(0.0, |a| a[m]);
                        if stages == 1 && stress_c.is_none() && !track {
                            // The common case (a gas-free or collision-only
                            // run): one tight loop that vectorises (the
                            // wrap follows below).
                            for m in 0..len {
                                let inc = uc[m] * t + 0.5 * b0 * t * t;
                                xc[m] += inc;
                                uc[m] += b0 * t;
                                bad |= (inc * 0.0 + uc[m] * 0.0).is_nan();
                            }
                        } else if stages == 1 {
                            for m in 0..len {
                                let b = acc(m);
                                let inc = uc[m] * t + 0.5 * b * t * t;
                                xc[m] += inc;
                                uc[m] += b * t;
                                bad |= (inc * 0.0 + uc[m] * 0.0).is_nan();
                                if track {
                                    disp2[m] += (inc - frame_dt[c]) * (inc - frame_dt[c]);
                                    speed2[m] += (uc[m] - frame[c]) * (uc[m] - frame[c]);
                                }
                            }
                        } else {
                            let (xs, vs) = (&x0[c], &u0[c]);
                            for m in 0..len {
                                let b = acc(m);
                                let inc = vs[m] * t + 0.5 * b * t * t;
                                xc[m] = xs[m] + inc;
                                uc[m] = vs[m] + b * t;
                                bad |= (inc * 0.0 + uc[m] * 0.0).is_nan();
                                if track {
                                    disp2[m] += (inc - frame_dt[c]) * (inc - frame_dt[c]);
                                    speed2[m] += (uc[m] - frame[c]) * (uc[m] - frame[c]);
                                }
                            }
                        }
                    } else if let (Some(rp), false) = (resp, extra.is_empty()) {
                        // The exponential integrator toward the responding
                        // gas u_f + A t + B (1 − e^(−κt)) (module `response`).
                        let (bc, ufc, rc) = (&beta[r.clone()], &uf[c][r.clone()], &rest[c][r.clone()]);
                        let (ra, rb, rphi) = (&rp.a[c][r.clone()], &rp.b[c][r.clone()], &rp.phi[r.clone()]);
                        for m in 0..len {
                            let (p1, p2) = phi[m];
                            let [p3, q, pk, es] = extra[m];
                            let b = b0 + stress_c.map_or(0.0, |a| a[m]) + rc[m];
                            let (be, aa, bb) = (bc[m], ra[m], rb[m]);
                            // The gas's change so far, and what remains of B.
                            let du = aa * t_sub + bb * (1.0 - es);
                            let cb = bb * es;
                            let a = be * (ufc[m] + du - uc[m]) + b;
                            let un = uc[m] + a * dt * p1 + be * aa * dt * dt * p2 + be * cb * (dt * p1 - q);
                            let mut xn = xc[m]
                                + uc[m] * dt
                                + a * dt * dt * p2
                                + be * aa * dt * dt * dt * p3
                                + be * cb * dt * dt * p2;
                            if rphi[m] > 0.0 {
                                xn -= cb * dt * (p1 - pk) / rphi[m];
                            }
                            if track {
                                let d = xn - xc[m];
                                disp2[m] += (d - frame_dt[c]) * (d - frame_dt[c]);
                                speed2[m] += (un - frame[c]) * (un - frame[c]);
                            }
                            xc[m] = xn;
                            uc[m] = un;
                            bad |= (xn * 0.0 + un * 0.0).is_nan();
                        }
                    } else {
                        let (bc, ufc, rc) = (&beta[r.clone()], &uf[c][r.clone()], &rest[c][r.clone()]);
                        for m in 0..len {
                            let (p1, p2) = if exp { phi[m] } else { (1.0, 0.5) };
                            let b = b0 + stress_c.map_or(0.0, |a| a[m]) + rc[m];
                            let (xn, un) = match (integ, stage) {
                                (Integrator::Exponential, _) => {
                                    let a = bc[m] * (ufc[m] - uc[m]) + b;
                                    (xc[m] + uc[m] * dt + a * dt * dt * p2, uc[m] + a * dt * p1)
                                }
                                (Integrator::ExponentialMidpoint, 0) => {
                                    let a = bc[m] * (ufc[m] - u0[c][m]) + b;
                                    (x0[c][m] + u0[c][m] * h + a * h * h * p2, u0[c][m] + a * h * p1)
                                }
                                (Integrator::ExponentialMidpoint, _) => {
                                    // Drag exact from the start of the step,
                                    // the rest at the midpoint.
                                    let a = bc[m] * (ufc[m] - u0[c][m]) + b;
                                    (x0[c][m] + u0[c][m] * dt + a * dt * dt * p2, u0[c][m] + a * dt * p1)
                                }
                                (Integrator::Rk2, 0) => {
                                    let a = bc[m] * (ufc[m] - uc[m]) + b;
                                    (x0[c][m] + 0.5 * dt * u0[c][m], u0[c][m] + 0.5 * dt * a)
                                }
                                (Integrator::Rk2, _) => {
                                    let a = bc[m] * (ufc[m] - uc[m]) + b;
                                    (x0[c][m] + dt * uc[m], u0[c][m] + dt * a)
                                }
                            };
                            if track {
                                // From the start of the sub-step (the
                                // current state is the midpoint at a second
                                // stage).
                                let d = xn - if stages == 2 { x0[c][m] } else { xc[m] };
                                disp2[m] += (d - frame_dt[c]) * (d - frame_dt[c]);
                                speed2[m] += (un - frame[c]) * (un - frame[c]);
                            }
                            xc[m] = xn;
                            uc[m] = un;
                            bad |= (xn * 0.0 + un * 0.0).is_nan();
                        }
                    }
                    // The periodic wrap: a test that vectorises first, as
                    // few particles leave the box in a step.
                    let (o, l) = (origin[c], lengths[c]);
                    if xc.iter().fold(false, |a, &v| a | (v < o) | (v >= o + l)) {
                        for v in xc.iter_mut() {
                            if *v < o || *v >= o + l {
                                *v = wrap(*v, o, l);
                            }
                        }
                    }
                }
                let first_bad = if bad {
                    (0..len).find_map(|m| {
                        (0..3).find_map(|c| {
                            let (xv, uv) = (x[c][m], u[c][m]);
                            (!(xv.is_finite() && uv.is_finite())).then_some((r.start + m, c, xv, uv))
                        })
                    })
                } else {
                    None
                };
                let dmax = disp2.iter().fold(0.0f64, |a, &b| a.max(b));
                let vmax = speed2.iter().fold(0.0f64, |a, &b| a.max(b));
                (first_bad, dmax, vmax)
            })
            .collect::<Vec<_>>();
        let bad = chunks.iter().find_map(|c| c.0);
        if let Some((i, c, x, u)) = bad {
            bail!(
                "stage advance: non-finite state for particle id {} at t = {}: x = {x}, u = {u} (component {c})",
                p.id[i],
                self.clock.time
            );
        }
        if last_stage && uniform {
            self.clock.motion = (v_start * dt + 0.5 * b_uniform * dt * dt, v_start + b_uniform * dt);
        } else if last_stage {
            // The largest displacement and speed of any particle.
            let (d2, v2) = chunks
                .iter()
                .fold((0.0f64, 0.0f64), |a, c| (a.0.max(c.1), a.1.max(c.2)));
            self.clock.motion = (d2.sqrt(), v2.sqrt());
        }
        Ok(())
    }

    /// What the fluid forces gave each particle over the step (two-way):
    /// Ã = (Δu − collisions)/Δt − g.
    fn exchange_of_step(&mut self) {
        let fluid_dt = self.clock.dt;
        let g = self.case.scene.gravity;
        let s = &mut self.scratch;
        let p = &self.particles;
        for c in 0..3 {
            let (u, u0, gc, fi) = (&p.u[c], &s.u_start[c], g[c], &s.fc_imp[c]);
            s.exch[c]
                .par_iter_mut()
                .with_min_len(CHUNK)
                .enumerate()
                .for_each(|(i, e)| *e = (u[i] - u0[i] - fi[i]) / fluid_dt - gc);
        }
    }

    /// The end of the particles' part of a step: the exchange of two-way
    /// coupling and the sort by cell.
    pub(super) fn finish_particles(&mut self) -> Result<()> {
        let two_way = self.coupling.two_way;
        if two_way {
            self.exchange_of_step();
        }
        // Two-way coupling deposits from particles sorted by cell every
        // step; otherwise the sort only keeps memory access local, and every
        // 20 steps is enough.
        if self.dist.is_some() {
            // Migrated every step (the exchange with the particles), sorted
            // when the serial run sorts.
            return self.migrate_particles(two_way || self.clock.step.is_multiple_of(20));
        }
        let s = &mut self.scratch;
        let p = &mut self.particles;
        if two_way {
            let [e0, e1, e2] = &mut s.exch;
            p.sort_by_cell_with(&self.mesh, &mut [e0, e1, e2, &mut s.weight]);
        } else if self.clock.step.is_multiple_of(20) {
            p.sort_by_cell_with(&self.mesh, &mut [&mut s.weight]);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::phi12;

    #[test]
    fn phi_functions_match_closed_forms_and_limits() {
        use super::{phi12_closed, phi12_series};
        // The two branches agree where they meet (the closed form of φ₂
        // loses ~2 eps/z to cancellation there: ~5e-14).
        let (a1, a2) = phi12_series(1e-2);
        let (b1, b2) = phi12_closed(1e-2);
        assert!(
            (a1 - b1).abs() < 1e-15 && (a2 - b2).abs() < 1e-13,
            "{a1} {b1} {a2} {b2}"
        );
        // Limits and large z.
        assert_eq!(phi12(0.0), (1.0, 0.5));
        let (p1, p2) = phi12(1e3);
        assert!((p1 - 1e-3).abs() < 1e-18 && (p2 - (1e3 - 1.0) / 1e6).abs() < 1e-18);
        // Against the closed forms evaluated in a well-conditioned range.
        for z in [0.5f64, 1.0, 10.0] {
            let e = (-z).exp();
            let (p1, p2) = phi12(z);
            assert!((p1 - (1.0 - e) / z).abs() < 1e-15 && (p2 - (z - 1.0 + e) / (z * z)).abs() < 1e-15);
        }
    }
}
