//! Fluid → particles: interpolation of the fluid at the particles, and the drag law.

use super::*;

/// The fluid's fields, each component empty or one value per cell.
pub(super) fn validated_fields<'a>(fluid: &'a FluidV2Box, n: usize, model: &str) -> Result<FluidFieldsV1<'a>> {
    let f = rerr(fluid.fields(), "fluid")?;
    for (name, v) in [
        ("velocity", f.velocity),
        ("momentum", f.momentum),
        ("grad_p", f.grad_p),
        ("div_sigma", f.div_sigma),
    ] {
        match v.len() {
            Some(0) => {}
            Some(len) if len == n => {}
            _ => {
                bail!("fluid model '{model}' returned a `{name}` field whose components are not all empty or {n} long")
            }
        }
    }
    Ok(f)
}

impl Simulation {
    /// The fluid's current fields.
    /// The fluid's current fields (the whole box's: on the ranks' blocks,
    /// assembled from them after every step).
    pub fn fluid_fields(&self) -> Result<FluidFieldsV1<'_>> {
        super::fluid_blocks::fields_of(&self.fluid, &self.dist, self.mesh.n_cells(), &self.case.fluid.model)
    }

    /// The fluid at the particles: from the gas's ghosted block when it
    /// is on the ranks' blocks and holds every particle's stencils on every
    /// rank (otherwise its fields are assembled first), else from the
    /// whole box's fields. The same bits either way.
    pub(super) fn interpolate(&mut self) -> Result<()> {
        if self.fluid_block().is_some() {
            if self.interpolate_on_block()? {
                return Ok(());
            }
            self.assemble_fluid(super::fluid_blocks::Assembled::Everywhere)?;
            self.assemble_coupling(super::fluid_blocks::Assembled::Everywhere)?;
            if let Some(on) = self.dist.as_mut().and_then(|d| d.fluid_block.as_mut()) {
                on.counts.whole += 1;
            }
        }
        let fields =
            super::fluid_blocks::fields_of(&self.fluid, &self.dist, self.mesh.n_cells(), &self.case.fluid.model)?;
        let centre: &[f64] = if self.coupling.two_way {
            &self.coupling.alpha_f
        } else {
            &[]
        };
        let mesh = self.mesh;
        let at = InterpolationAt {
            mesh: &mesh,
            particles: &self.particles,
            rho_p: self.case.scene.rho_p,
            g_mean: self.coupling.g_mean,
        };
        if !at.interpolate(&crate::interp::Whole::of(&mesh), &fields, centre, &mut self.scratch) {
            bail!("stage interpolate: the whole box did not hold a particle's stencil (a defect of the runtime)");
        }
        Ok(())
    }

    /// The fluid at this rank's particles from the gas's ghosted block, if
    /// the block holds every stencil of every rank's particles (every rank
    /// calls this together); false if not, and then the fluid at the
    /// particles is to be interpolated again from the whole box.
    fn interpolate_on_block(&mut self) -> Result<bool> {
        let mesh = self.mesh;
        let Some(d) = self.dist.as_mut() else {
            return Ok(false);
        };
        let cart = d.cart();
        let Some(on) = d.fluid_block.as_mut() else {
            return Ok(false);
        };
        let fields = rerr(self.fluid.fields(), "fluid")?;
        on.check_block_fields(&fields)?;
        let (samples, centre) = on.stencil_inputs();
        let at = InterpolationAt {
            mesh: &mesh,
            particles: &self.particles,
            rho_p: self.case.scene.rho_p,
            g_mean: self.coupling.g_mean,
        };
        let held = at.interpolate(samples, &fields, centre, &mut self.scratch);
        if cart.all_gather(&[u64::from(held)]).iter().any(|r| r[0] == 0) {
            return Ok(false);
        }
        on.counts.on_block += 1;
        Ok(true)
    }

    pub(super) fn forces(&mut self) -> Result<()> {
        let Some(drag) = &self.drag else {
            // β and the rest stay at their initial zeros (sorting keeps them).
            return Ok(());
        };
        let p = &self.particles;
        let s = &mut self.scratch;
        let scene = &self.case.scene;
        let [rx, ry, rz] = &mut s.rest;
        let (uf, af) = (&s.uf, &s.alpha_f);
        let first_bad = AtomicUsize::new(usize::MAX);
        s.beta
            .par_chunks_mut(CHUNK)
            .zip(rx.par_chunks_mut(CHUNK))
            .zip(ry.par_chunks_mut(CHUNK).zip(rz.par_chunks_mut(CHUNK)))
            .enumerate()
            .try_for_each(|(k, ((beta, rx), (ry, rz)))| {
                let r = k * CHUNK..k * CHUNK + beta.len();
                let v3 = |a| view3(a, r.clone());
                let input = DragInputV1 {
                    position: v3(&p.x),
                    velocity: v3(&p.u),
                    fluid_velocity: v3(uf),
                    alpha_f: af[r.clone()].into(),
                    diameter: p.d[r.clone()].into(),
                    rho_p: scene.rho_p,
                    rho_f: scene.rho_f,
                    nu: scene.nu,
                };
                let output = DragOutputV1 {
                    beta: (&mut *beta).into(),
                    rest: Vec3Mut::new(&mut *rx, &mut *ry, &mut *rz),
                };
                if let RResult::RErr(e) = drag.compute(input, output) {
                    bail!("stage forces: drag model: {}", e.message);
                }
                // A NaN or inf is caught here, in the chunk just written,
                // rather than in the particle update it would poison; the
                // first bad particle is reported (whatever the scheduling).
                let ok = |m: usize| {
                    beta[m].is_finite() && beta[m] >= 0.0 && rx[m].is_finite() && ry[m].is_finite() && rz[m].is_finite()
                };
                if let Some(m) = (0..beta.len()).find(|&m| !ok(m)) {
                    first_bad.fetch_min(k * CHUNK + m, Ordering::Relaxed);
                }
                Ok(())
            })?;
        let i = first_bad.into_inner();
        if i < p.len() {
            let model = self.case.drag.as_ref().map_or("?", |d| d.model.as_str());
            let (b, rest) = (s.beta[i], [s.rest[0][i], s.rest[1][i], s.rest[2][i]]);
            let (id, t) = (p.id[i], self.clock.time);
            let what = match (0..3).find(|&c| !rest[c].is_finite()) {
                Some(c) => format!(
                    "a non-finite force for particle id {id} at t = {t}: component {} = {}",
                    ["x", "y", "z"][c],
                    rest[c]
                ),
                None => format!("beta = {b} for particle id {id} at t = {t} (must be finite and >= 0)"),
            };
            bail!(
                "stage forces: drag model '{model}' returned {what} (fluid velocity there: [{}, {}, {}])",
                s.uf[0][i],
                s.uf[1][i],
                s.uf[2][i]
            );
        }
        Ok(())
    }
}

/// What the interpolation of the fluid at the particles reads besides the
/// fields: the box, the particles, ρp and the mean pressure gradient of
/// the last fluid step.
struct InterpolationAt<'a> {
    mesh: &'a MeshV1,
    particles: &'a Particles,
    rho_p: f64,
    g_mean: [f64; 3],
}

impl InterpolationAt<'_> {
    /// `fields` (stored as `addr` says) and the centred `centre` (αf, or
    /// empty) at the particles, into `s`; false if `addr` did not hold
    /// every particle's stencils (`s` is then to be made again).
    #[must_use]
    fn interpolate<A: crate::interp::Addressing>(
        &self,
        addr: &A,
        fields: &FluidFieldsV1<'_>,
        centre: &[f64],
        s: &mut Scratch,
    ) -> bool {
        let p = self.particles;
        let pos = [p.x[0].as_slice(), p.x[1].as_slice(), p.x[2].as_slice()];
        let rho_p = self.rho_p;
        // The mean pressure gradient of the last fluid step, for everyone.
        let g_mean = self.g_mean.map(|g| -g / rho_p);
        let fields_stress = [fields.grad_p, fields.div_sigma]
            .iter()
            .any(|f| f.slices().iter().any(|a| !a.is_empty()));
        s.stress_uniform = (!fields_stress).then_some(g_mean);
        let velocity = fields.velocity.slices();
        for c in 0..3 {
            // Kept at zero (filled once: a gas at rest costs nothing).
            if velocity[c].is_empty() && s.uf_nonzero {
                s.uf[c].fill(0.0);
            }
        }
        let (grad_p, div_sigma) = (fields.grad_p.slices(), fields.div_sigma.slices());
        let wanted = crate::interp::FluidFields {
            velocity,
            stress: fields_stress.then(|| {
                (
                    g_mean,
                    std::array::from_fn(|c| [(grad_p[c], -1.0 / rho_p), (div_sigma[c], 1.0 / rho_p)]),
                )
            }),
            // αf at the particles, for drag laws that depend on it.
            centre,
        };
        let held =
            crate::interp::interpolate_fluid(self.mesh, addr, pos, &wanted, &mut s.uf, &mut s.stress, &mut s.alpha_f);
        s.uf_nonzero = velocity.iter().any(|a| !a.is_empty());
        held
    }
}
