//! Particles → mesh and the fluid: deposition, filter, αf and its guard, the mean pressure gradient, the fluid step.

use super::*;

impl Simulation {
    pub(super) fn project(&mut self) -> Result<()> {
        if !self.coupling.two_way {
            // One-way coupling: the fluid does not see the particles.
            return Ok(());
        }
        let ratio = -self.case.scene.rho_p / self.case.scene.rho_f;
        if self.fluid_block().is_some() {
            // The gas on the ranks' blocks: the coupling stays there too.
            let [e0, e1, e2] = &self.scratch.exch;
            let (block, filtered) = self.deposit_on_block([e0, e1, e2], "stage project: filter")?;
            return self.project_on_block(block, filtered, ratio);
        }
        let filtered = if self.dist.is_some() {
            self.deposit_blocks()?
        } else {
            let s = &self.scratch;
            let [e0, e1, e2] = &s.exch;
            deposit(
                &self.mesh,
                &self.particles,
                &s.weight,
                &[e0, e1, e2],
                &mut self.coupling.dep,
            )
            .map_err(|e| anyhow!("stage project: {e}"))?;
            false
        };
        if !filtered {
            self.filter_whole_deposit()?;
        }
        let c = &mut self.coupling;
        std::mem::swap(&mut c.alpha_f_prev, &mut c.alpha_f);
        self.fluid_fraction(ratio)
    }

    /// The case's filter (if any) on the whole box's deposit.
    pub(super) fn filter_whole_deposit(&mut self) -> Result<()> {
        if let Some(f) = &self.filter {
            rerr(
                f.apply(self.coupling.dep.as_mut_slice().into(), 4),
                "stage project: filter",
            )?;
        }
        Ok(())
    }

    /// From the filtered deposit (αp and the momentum), αf into
    /// `coupling.alpha_f` (one value per cell) with its guard, and the
    /// exchange source `ratio` × the momentum in place of the momentum.
    pub(super) fn fluid_fraction(&mut self, ratio: f64) -> Result<()> {
        // The warning from rank 0 alone (every rank forms the same αf).
        let root = self.is_root();
        let c = &mut self.coupling;
        let nc = self.mesh.n_cells();
        let amin = self.case.spec.coupling.alpha_f_min;
        let mut guarded = 0;
        let mut seen = f64::INFINITY;
        let mut added = 0.0;
        for (af, ap) in c.alpha_f.iter_mut().zip(&c.dep[..nc]) {
            let v = 1.0 - ap;
            seen = seen.min(v);
            if v < amin {
                guarded += 1;
                added += amin - v;
                *af = amin;
            } else {
                *af = v;
            }
        }
        if guarded > 0 {
            // The volume the guard adds comes out of the other cells: Σαf
            // is kept, so the target ∇·m = −∂αf/∂t has zero mean (a
            // periodic projection cannot impose a mean divergence).
            // In proportion to each other cell's headroom above the bound,
            // so that none is pushed below it: possible while the headroom
            // covers the volume added.
            let headroom: f64 = c.alpha_f.iter().filter(|af| **af > amin).map(|af| af - amin).sum();
            if headroom.is_nan() || headroom < added {
                bail!(
                    "stage project: the alpha_f guard at t = {} raised {guarded} cells to coupling.alpha_f_min = {amin}, adding a fluid volume fraction of {added:e} (summed over cells) that the other cells' headroom above the bound, {headroom:e}, cannot give back; lower coupling.alpha_f_min or widen the filter",
                    self.clock.time
                );
            }
            let keep = 1.0 - added / headroom;
            for af in c.alpha_f.iter_mut().filter(|af| **af > amin) {
                *af = amin + (*af - amin) * keep;
            }
        }
        if guarded > 0 && c.guarded_steps == 0 && root {
            eprintln!(
                "warning: alpha_f fell to {seen:.4} at t = {}: {guarded} cells raised to coupling.alpha_f_min = {amin}, the volume added taken from the other cells in proportion to their headroom (counted every step in monitor column alpha_f_guarded)",
                self.clock.time
            );
        }
        if guarded > 0 {
            c.guarded_steps += 1;
        }
        c.guarded = guarded;
        c.alpha_f_min_seen = seen;
        // The exchange source, in place of the filtered momentum deposit.
        for v in &mut c.dep[nc..] {
            *v *= ratio;
        }
        Ok(())
    }

    pub(super) fn body_force(&mut self) -> Result<()> {
        let s = &self.case.scene;
        self.coupling.body = match self.case.body_force {
            BodyForce::None | BodyForce::Fluid => [0.0; 3],
            BodyForce::Mixture => {
                // ⟨αp⟩ of the particles present (the filter conserves it).
                let vol: f64 = self.mesh.lengths().iter().product();
                let ap = self.weight_sum() * self.mesh.spacing.iter().product::<f64>() / vol;
                let rho_mix = s.rho_p * ap + s.rho_f * (1.0 - ap);
                s.gravity.map(|g| -rho_mix * g / s.rho_f)
            }
        };
        Ok(())
    }

    pub(super) fn fluid_step(&mut self) -> Result<()> {
        let c = &self.coupling;
        let empty: &[f64] = &[];
        // With the gas on the ranks' blocks its inputs are the block's
        // coupling ([`super::fluid_blocks::advance_on_block`]).
        let step = if c.two_way && self.fluid_block().is_none() {
            FluidStepV1 {
                time: self.clock.time,
                dt: self.clock.dt,
                alpha_f_old: c.alpha_f_prev.as_slice().into(),
                alpha_f_new: c.alpha_f.as_slice().into(),
                exchange: {
                    let [e0, e1, e2] = c.exchange();
                    Vec3Ref::new(e0, e1, e2)
                },
                body_force: c.body,
                remove_mean_momentum: self.case.body_force == BodyForce::Fluid,
            }
        } else {
            FluidStepV1 {
                time: self.clock.time,
                dt: self.clock.dt,
                alpha_f_old: empty.into(),
                alpha_f_new: empty.into(),
                exchange: Vec3Ref::empty(),
                body_force: if c.two_way { c.body } else { [0.0; 3] },
                remove_mean_momentum: c.two_way && self.case.body_force == BodyForce::Fluid,
            }
        };
        let report = if self.fluid_block().is_some() {
            super::fluid_blocks::advance_on_block(&mut self.fluid, &mut self.dist, &step)?
        } else {
            rerr(self.fluid.advance(step), "stage fluid")?
        };
        if report.monitors.len() != self.fluid_monitor_names.len() {
            bail!(
                "stage fluid: the fluid solver reported {} monitor values for {} names",
                report.monitors.len(),
                self.fluid_monitor_names.len()
            );
        }
        self.fluid_monitors = report.monitors.into_vec();
        // A non-finite velocity stops the run here, naming the cell (the
        // first in the whole box's order, on the blocks too).
        let bad = match self
            .dist
            .as_ref()
            .and_then(|d| d.fluid_block.as_ref().map(|on| (d.cart(), on)))
        {
            Some((cart, on)) => {
                let f = rerr(self.fluid.fields(), "fluid")?;
                on.check_block_fields(&f)?;
                on.first_non_finite(cart, f.velocity.slices())
            }
            None => {
                let f = self.fluid_fields()?;
                first_non_finite(f.velocity.slices())
            }
        };
        if let Some((c, i, v)) = bad {
            let [nx, ny, _] = self.mesh.cells;
            bail!(
                "stage fluid: fluid model '{}' produced a non-finite velocity after the step to t = {}: {} = {} on the face of cell ({}, {}, {})",
                self.case.fluid.model,
                self.clock.time + self.clock.dt,
                ["u_x", "u_y", "u_z"][c],
                v,
                i % nx,
                (i / nx) % ny,
                i / (nx * ny)
            );
        }
        // The applied body acceleration −G/ρf gives G.
        let rf = self.case.scene.rho_f;
        self.coupling.g_mean = report.body_force.map(|b| -rf * b);
        Ok(())
    }
}

/// The first non-finite value of the components `v` (component, index,
/// value), each component in order.
pub(super) fn first_non_finite(v: [&[f64]; 3]) -> Option<(usize, usize, f64)> {
    v.iter().enumerate().find_map(|(c, v)| {
        (0..v.len().div_ceil(CHUNK))
            .into_par_iter()
            .find_first(|&k| {
                v[k * CHUNK..((k + 1) * CHUNK).min(v.len())]
                    .iter()
                    .any(|x| !x.is_finite())
            })
            .and_then(|k| (k * CHUNK..((k + 1) * CHUNK).min(v.len())).find(|&i| !v[i].is_finite()))
            .map(|i| (c, i, v[i]))
    })
}
