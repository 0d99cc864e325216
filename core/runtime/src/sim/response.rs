//! `[coupling] fluid_response = "local"`: the particles see the gas respond
//! to them over the step (`docs/coupling.md`).
//!
//! With the fluid frozen over a step, a particle relaxes toward a gas that
//! in fact moves toward the particles at the rate φβ (φ = ρp αp/(ρf αf),
//! the local mass loading: ~10 at the CIT mean, 50-100 in clusters); the
//! error per step is first order in φβΔt and the scheme overshoots for
//! (1 + φ)(1 − e^(−βΔt)) > 2. Here each neighbourhood is a homogeneous
//! suspension over the step: the gas u and the particles' mean fluid force
//! f̄ obey
//!
//! ```text
//! du/dt = −φ f̄ + c,      df̄/dt = −κ f̄ + β (c − g),      κ = (1 + φ) β,
//! ```
//!
//! with c the gas's acceleration by everything but the particles, taken
//! from its last step (the step's velocity change less its exchange
//! source). So the gas at a particle is u_f + A t + B (1 − e^(−κt)), with
//! f̄∞ = (c − g)/(1 + φ), A = c − φ f̄∞, B = −φ (f̄₀ − f̄∞)/κ, and the
//! exponential integrator takes that exactly (the φ₁, φ₂, φ₃ of the drag's
//! rate β, and of κ). φ, f̄₀ (the filtered deposit of each particle's fluid
//! force) and c come from the step's start, at each particle. The exchange
//! is still what the particles actually received: momentum is conserved
//! exactly whatever the model. A homogeneous suspension is integrated
//! exactly at any Δt (after the first step, which has no gas history and
//! is frozen). With the mean gas momentum held (`body_force = "fluid"`)
//! the gas as a whole cannot respond: the gas-weighted mean of the
//! responses (each particle standing for the gas of its neighbourhood, its
//! mass over φ) is taken out of every particle's A and B.

use super::advance::phi12;
use super::*;

/// φ₃(z) = (z²/2 − z + 1 − e^(−z))/z³, accurate for all z ≥ 0 (a series
/// below 0.5, where the closed form cancels).
#[inline]
pub fn phi3(z: f64) -> f64 {
    if z < 0.5 {
        // Σ (−z)^k/(k + 3)!, truncated below 1e-17 at z = 0.5.
        let mut term = 1.0 / 6.0;
        let mut sum = term;
        for k in 1..14 {
            term *= -z / (k + 3) as f64;
            sum += term;
        }
        sum
    } else {
        let (_, p2) = phi12(z);
        (0.5 - p2) / z
    }
}

/// The local response's state: the gas's acceleration by everything but
/// the particles over its last step, at the faces (checkpointed), and the
/// per-particle model of the current step.
#[derive(Debug, Default)]
pub struct Response {
    /// c per velocity component at its faces; empty before the first
    /// fluid step (then the step is frozen).
    pub rate: [Vec<f64>; 3],
    /// The deposit of the particles' fluid forces (4 fields: αp and αp f).
    dep: Vec<f64>,
    /// Per particle: A, B (per component), κ and φ of this step.
    pub(super) a: [Vec<f64>; 3],
    pub(super) b: [Vec<f64>; 3],
    pub(super) kappa: Vec<f64>,
    pub(super) phi: Vec<f64>,
    /// This step uses the model (a gas history exists).
    pub(super) active: bool,
}

impl Response {
    /// Words (f64) it holds per cell and per particle.
    pub fn words() -> (usize, usize) {
        (7, 8)
    }
}

impl Simulation {
    /// The model of this step at each particle, from the state at its
    /// start (after the first forces stage).
    pub(super) fn response_setup(&mut self) -> Result<()> {
        if self.coupling.response.is_none() {
            return Ok(());
        }
        // The response reads the whole box's αf.
        self.assemble_coupling(super::fluid_blocks::Assembled::Everywhere)?;
        let Some(mut r) = self.coupling.response.take() else {
            return Ok(());
        };
        let done = self.response_setup_in(&mut r);
        self.coupling.response = Some(r);
        done
    }

    /// [`Simulation::response_setup`] into `r` (taken out of the coupling
    /// meanwhile). On several ranks the deposit is made on the ranks'
    /// blocks and the gas-weighted means summed over every rank's
    /// particles, both in the serial order: the serial run's bits.
    fn response_setup_in(&self, r: &mut Response) -> Result<()> {
        let nc = self.mesh.n_cells();
        r.active = r.rate[0].len() == nc;
        if !r.active {
            return Ok(());
        }
        let n = self.particles.len();
        let s = &self.scratch;
        for v in r.a.iter_mut().chain(r.b.iter_mut()) {
            v.resize(n, 0.0);
        }
        r.kappa.resize(n, 0.0);
        r.phi.resize(n, 0.0);
        // Each particle's fluid force per unit mass, β (u_f − u) + stress +
        // rest: what its exchange counts, less gravity.
        let u = &self.particles.u;
        for c in 0..3 {
            r.a[c]
                .par_iter_mut()
                .with_min_len(CHUNK)
                .enumerate()
                .for_each(|(i, f)| *f = s.fluid_force(u, c, i));
        }
        r.dep.resize(4 * nc, 0.0);
        let filtered = {
            let [f0, f1, f2] = &r.a;
            if self.dist.is_some() {
                let what = "stage project (fluid response): filter";
                self.deposit_values_on_blocks([f0, f1, f2], &mut r.dep, what)?
            } else {
                deposit(&self.mesh, &self.particles, &s.weight, &[f0, f1, f2], &mut r.dep)
                    .map_err(|e| anyhow!("stage project (fluid response): {e}"))?;
                false
            }
        };
        if let (false, Some(f)) = (filtered, &self.filter) {
            rerr(
                f.apply(r.dep.as_mut_slice().into(), 4),
                "stage project (fluid response): filter",
            )?;
        }
        // At the particles: αp (into φ), αp f̄₀ (into A) and c (into B).
        let p = &self.particles;
        let pos = [p.x[0].as_slice(), p.x[1].as_slice(), p.x[2].as_slice()];
        let mesh = self.mesh;
        {
            let d = &r.dep;
            let fields = [
                (&d[..nc], Stagger::centre()),
                (&d[nc..2 * nc], Stagger::centre()),
                (&d[2 * nc..3 * nc], Stagger::centre()),
                (&d[3 * nc..4 * nc], Stagger::centre()),
                (r.rate[0].as_slice(), Stagger::face(0)),
                (r.rate[1].as_slice(), Stagger::face(1)),
                (r.rate[2].as_slice(), Stagger::face(2)),
            ];
            let [a0, a1, a2] = &mut r.a;
            let [b0, b1, b2] = &mut r.b;
            let mut outs = [&mut r.phi[..], a0, a1, a2, b0, b1, b2];
            interpolate_many(&mesh, pos, &fields, &mut outs);
        }
        let ratio = self.case.scene.rho_p / self.case.scene.rho_f;
        let g = self.case.scene.gravity;
        // f̄₀ = (αp f̄₀)/αp (zero where no particle phase is seen).
        for c in 0..3 {
            let (ac, ph) = (&mut r.a[c], &r.phi);
            ac.par_iter_mut()
                .zip(ph.par_iter())
                .with_min_len(CHUNK)
                .for_each(|(v, ap)| *v = if *ap > 0.0 { *v / ap } else { 0.0 });
        }
        let Response { a, b, kappa, phi, .. } = r;
        let [a0, a1, a2] = a;
        let [b0, b1, b2] = b;
        let (beta, af) = (&s.beta, &s.alpha_f);
        kappa
            .par_iter_mut()
            .zip(phi.par_iter_mut())
            .zip(a0.par_iter_mut().zip(a1.par_iter_mut()).zip(a2.par_iter_mut()))
            .zip(b0.par_iter_mut().zip(b1.par_iter_mut()).zip(b2.par_iter_mut()))
            .with_min_len(CHUNK)
            .enumerate()
            .for_each(|(i, (((k, ph), ((a0, a1), a2)), ((b0, b1), b2)))| {
                let ap = *ph;
                let (aa, bb) = ([a0, a1, a2], [b0, b1, b2]);
                if ap.is_nan() || ap <= 0.0 || beta[i] == 0.0 {
                    // No particle phase here, or no drag: nothing responds.
                    *ph = 0.0;
                    *k = 0.0;
                    for c in 0..3 {
                        *aa[c] = 0.0;
                        *bb[c] = 0.0;
                    }
                    return;
                }
                let fi = ratio * ap / af[i];
                *ph = fi;
                *k = (1.0 + fi) * beta[i];
                for c in 0..3 {
                    let f0 = *aa[c];
                    let cc = *bb[c];
                    let f_inf = (cc - g[c]) / (1.0 + fi);
                    *aa[c] = cc - fi * f_inf;
                    *bb[c] = -fi * (f0 - f_inf) / *k;
                }
            });
        if self.case.body_force == BodyForce::Fluid {
            // With the mean gas momentum held (body_force = "fluid") the
            // gas as a whole cannot respond: the responses, weighted by
            // the gas each particle stands for (its mass over φ: the gas
            // of its neighbourhood per particle), are taken out of every
            // particle's A and B; the gas without particles has none.
            let cell = self.mesh.spacing.iter().product::<f64>();
            let gas = self.coupling.alpha_f.iter().sum::<f64>() * self.case.scene.rho_f * cell;
            let rho_p = self.case.scene.rho_p;
            let (w, ph) = (&self.scratch.weight, &r.phi);
            // Particle i's mass (ρp w_i Vcell) over its φ.
            let share = |i: usize| if ph[i] > 0.0 { rho_p * w[i] * cell / ph[i] } else { 0.0 };
            // Σ share·A and Σ share·B per component, over every rank's
            // particles (exact sums, the same bits on any grid).
            let col = |k: usize| if k < 3 { &r.a[k] } else { &r.b[k - 3] };
            let sums = self.particle_sums(6, |k, i| share(i) * col(k)[i]);
            for c in 0..3 {
                let (ma, mb) = (sums[c] / gas, sums[3 + c] / gas);
                r.a[c].par_iter_mut().with_min_len(CHUNK).for_each(|v| *v -= ma);
                r.b[c].par_iter_mut().with_min_len(CHUNK).for_each(|v| *v -= mb);
            }
        }
        Ok(())
    }

    /// Before the fluid step: keep the gas velocity the step starts from.
    pub(super) fn response_before_fluid(&mut self) -> Result<()> {
        if self.coupling.response.is_none() {
            return Ok(());
        }
        // The response reads the whole gas velocity.
        self.assemble_fluid(super::fluid_blocks::Assembled::Everywhere)?;
        let f = super::fluid_blocks::fields_of(&self.fluid, &self.dist, self.mesh.n_cells(), &self.case.fluid.model)?;
        if let Some(r) = &mut self.coupling.response {
            // Into the rate's own arrays (no allocation per step).
            for (dst, src) in r.rate.iter_mut().zip(f.velocity.slices()) {
                dst.clear();
                dst.extend_from_slice(src);
            }
        }
        Ok(())
    }

    /// After the fluid step: c = (uⁿ⁺¹ − uⁿ)/Δt − S/αf at each face, the
    /// gas's acceleration by everything but the particles' exchange S.
    pub(super) fn response_after_fluid(&mut self) -> Result<()> {
        if self.coupling.response.is_some() {
            self.assemble_fluid(super::fluid_blocks::Assembled::Everywhere)?;
            self.assemble_coupling(super::fluid_blocks::Assembled::Everywhere)?;
        }
        let Coupling {
            response: Some(r),
            dep,
            alpha_f: af,
            ..
        } = &mut self.coupling
        else {
            return Ok(());
        };
        let f = super::fluid_blocks::fields_of(&self.fluid, &self.dist, self.mesh.n_cells(), &self.case.fluid.model)?;
        let nc = self.mesh.n_cells();
        let [nx, ny, _] = self.mesh.cells;
        let dt = self.clock.dt;
        // The exchange source, after the αp field in the deposit.
        let ex = [1, 2, 3].map(|k| &dep[k * nc..(k + 1) * nc]);
        for c in 0..3 {
            let u = f.velocity.slices()[c];
            if u.len() != nc {
                // A gas without a velocity field: nothing to respond with.
                r.rate[c].clear();
                continue;
            }
            let stride = [1, nx, nx * ny][c];
            let len = [nx, ny, self.mesh.cells[2]][c];
            let e = ex[c];
            r.rate[c]
                .par_iter_mut()
                .with_min_len(CHUNK)
                .enumerate()
                .for_each(|(i, v)| {
                    // The cell below face i along c, periodic.
                    let pos = (i / stride) % len;
                    let lo = if pos == 0 { i + (len - 1) * stride } else { i - stride };
                    let s = 0.5 * (e[i] + e[lo]) / (0.5 * (af[i] + af[lo]));
                    *v = (u[i] - *v) / dt - s;
                });
        }
        if r.rate.iter().any(|v| v.len() != nc) {
            for v in &mut r.rate {
                v.clear();
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::phi3;

    #[test]
    fn phi3_matches_its_closed_form_and_limit() {
        assert_eq!(phi3(0.0), 1.0 / 6.0);
        // The branches agree where they meet (the closed form loses ~eps/z³).
        let z = 0.5f64 - 1e-12;
        let closed = (z * z / 2.0 - z + 1.0 - (-z).exp()) / (z * z * z);
        assert!((phi3(z) - closed).abs() < 1e-14, "{} {closed}", phi3(z));
        for z in [1.0f64, 3.0, 20.0] {
            let closed = (z * z / 2.0 - z + 1.0 - (-z).exp()) / (z * z * z);
            assert!((phi3(z) - closed).abs() < 1e-15 * closed.max(1.0));
        }
    }
}
