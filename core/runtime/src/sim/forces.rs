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

    pub(super) fn interpolate(&mut self) -> Result<()> {
        let fields =
            super::fluid_blocks::fields_of(&self.fluid, &self.dist, self.mesh.n_cells(), &self.case.fluid.model)?;
        let mesh = self.mesh;
        let p = &self.particles;
        let pos = [p.x[0].as_slice(), p.x[1].as_slice(), p.x[2].as_slice()];
        let s = &mut self.scratch;
        let rho_p = self.case.scene.rho_p;
        // The mean pressure gradient of the last fluid step, for everyone.
        let g_mean = self.coupling.g_mean.map(|g| -g / rho_p);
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
            centre: if self.coupling.two_way {
                &self.coupling.alpha_f
            } else {
                &[]
            },
        };
        crate::interp::interpolate_fluid(&mesh, pos, &wanted, &mut s.uf, &mut s.stress, &mut s.alpha_f);
        s.uf_nonzero = velocity.iter().any(|a| !a.is_empty());
        Ok(())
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
