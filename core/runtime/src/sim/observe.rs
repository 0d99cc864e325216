//! What the outputs, monitors and statistics read from the state.

use super::*;

impl Simulation {
    /// Whether the fluid's fields are uniform in space now (velocity,
    /// pressure gradient and viscous stress each empty or constant): a
    /// fluid the particles do not act on then stays uniform in the
    /// periodic box, and every particle feels the same forces.
    pub fn fluid_is_uniform(&self) -> Result<bool> {
        let f = self.fluid_fields()?;
        let constant = |v: &Vec3Ref<'_>| {
            v.slices()
                .iter()
                .all(|c| c.first().is_none_or(|a| c.iter().all(|b| b == a)))
        };
        Ok(constant(&f.velocity) && constant(&f.grad_p) && constant(&f.div_sigma))
    }

    /// Mean fluid velocity at the particles (the current fluid at their current positions).
    pub fn uf_at_p_mean(&self) -> [f64; 3] {
        let n = self.particles.len().max(1) as f64;
        [0, 1, 2].map(|c| det_sum(&self.scratch.uf[c]) / n)
    }

    /// Mixture momentum per unit volume, ρf⟨αf uf⟩ + ρp Σ Vp up / V.
    pub fn mixture_momentum(&self) -> Result<[f64; 3]> {
        let f = self.fluid_fields()?;
        let s = &self.case.scene;
        let nc = self.mesh.n_cells() as f64;
        let w = &self.scratch.weight;
        let u = &self.particles.u;
        let np = self.particles.len();
        Ok([0, 1, 2].map(|c| {
            let m = if f.momentum.is_empty() { f.velocity } else { f.momentum };
            let fluid = if m.is_empty() { 0.0 } else { det_sum(m.slices()[c]) / nc };
            // Σ Vp up / V = Σ (Vp/Vcell) up / n_cells.
            let part = det_sum_by(np, |i| w[i] * u[c][i]) / nc;
            s.rho_f * fluid + s.rho_p * part
        }))
    }

    /// The state as the statistics model sees it.
    pub(super) fn snapshot(&self) -> Result<SnapshotV1<'_>> {
        let fluid =
            super::fluid_blocks::fields_of(&self.fluid, &self.dist, self.mesh.n_cells(), &self.case.fluid.model)?;
        let p = &self.particles;
        Ok(SnapshotV1 {
            time: self.clock.time,
            step: self.clock.step,
            id: p.id.as_slice().into(),
            position: Vec3Ref::new(&p.x[0], &p.x[1], &p.x[2]),
            velocity: Vec3Ref::new(&p.u[0], &p.u[1], &p.u[2]),
            diameter: p.d.as_slice().into(),
            fluid_velocity_at_particles: {
                let u = &self.scratch.uf;
                Vec3Ref::new(&u[0], &u[1], &u[2])
            },
            alpha_p: self.coupling.alpha_p().into(),
            fluid,
        })
    }

    /// Hand the statistics model the current state.
    pub fn sample_statistics(&mut self) -> Result<()> {
        let Some(mut st) = self.statistics.take() else {
            return Ok(());
        };
        let r = self.snapshot().and_then(|snap| rerr(st.sample(snap), "statistics"));
        self.statistics = Some(st);
        r
    }

    /// The Eulerian fields the statistics model derives from the current
    /// state (none without a model), each checked to hold one value per
    /// component and cell.
    pub fn statistics_fields(&self) -> Result<Vec<FieldV1>> {
        let Some(st) = &self.statistics else {
            return Ok(Vec::new());
        };
        let fields: Vec<FieldV1> = rerr(st.fields(self.snapshot()?), "statistics")?.into_iter().collect();
        let n = self.mesh.n_cells();
        for f in &fields {
            let plain = !f.name.is_empty() && f.name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_');
            if !plain || !(f.components == 1 || f.components == 3) || f.values.len() != f.components as usize * n {
                bail!(
                    "statistics model '{}': field '{}' is malformed ({} components, {} values for {n} cells; names must be plain, components 1 or 3)",
                    self.case.statistics.as_ref().map(|s| s.model.as_str()).unwrap_or("?"),
                    f.name,
                    f.components,
                    f.values.len()
                );
            }
        }
        Ok(fields)
    }

    /// The statistics model's tables so far (none without a model).
    pub fn statistics_tables(&self) -> Result<Vec<TableV1>> {
        match &self.statistics {
            Some(st) => Ok(rerr(st.tables(), "statistics")?.into_iter().collect()),
            None => Ok(Vec::new()),
        }
    }

    /// Variance over the cells of the filtered particle volume fraction
    /// (0 without two-way coupling, where it is not formed).
    pub fn alpha_p_variance(&self) -> f64 {
        let a = self.coupling.alpha_p();
        if a.is_empty() {
            return 0.0;
        }
        let n = a.len() as f64;
        let mean = det_sum(a) / n;
        det_sum_by(a.len(), |i| (a[i] - mean) * (a[i] - mean)) / n
    }

    /// Mean particle velocity.
    pub fn up_mean(&self) -> [f64; 3] {
        let n = self.particles.len().max(1) as f64;
        [0, 1, 2].map(|c| det_sum(&self.particles.u[c]) / n)
    }

    /// Mean fluid velocity over the mesh (mean of the staggered samples).
    pub fn uf_mean(&self) -> Result<[f64; 3]> {
        let f = self.fluid_fields()?;
        let n = self.mesh.n_cells() as f64;
        Ok([0, 1, 2].map(|c| {
            let v = f.velocity.slices()[c];
            if v.is_empty() {
                0.0
            } else {
                det_sum(v) / n
            }
        }))
    }

    /// The particle velocity's variance per component, ⅓⟨|u_p − ⟨u_p⟩|²⟩
    /// = ⅔ κp. It holds the correlated (cluster) motion as well as the
    /// uncorrelated one, so it is not the granular temperature Θ except in
    /// a homogeneous gas without mean-flow structure (the cooling gas).
    pub fn up_var(&self) -> f64 {
        let u = &self.particles.u;
        let n = self.particles.len();
        let m = self.up_mean();
        det_sum_by(n, |i| {
            let v = [u[0][i] - m[0], u[1][i] - m[1], u[2][i] - m[2]];
            v[0] * v[0] + v[1] * v[1] + v[2] * v[2]
        }) / (3.0 * n.max(1) as f64)
    }

    /// Mean particle kinetic energy per unit mass, ½⟨|u_p|²⟩.
    pub fn ke_p(&self) -> f64 {
        let u = &self.particles.u;
        let n = self.particles.len();
        0.5 * det_sum_by(n, |i| u[0][i] * u[0][i] + u[1][i] * u[1][i] + u[2][i] * u[2][i]) / n.max(1) as f64
    }

    /// Fluid velocity at the particles: the current fluid at their current
    /// positions (between steps; within a step, that of the last stage).
    pub fn uf_at_particles(&self) -> [&[f64]; 3] {
        [&self.scratch.uf[0], &self.scratch.uf[1], &self.scratch.uf[2]]
    }

    /// The drag β at the particles (last forces stage).
    pub fn beta(&self) -> &[f64] {
        &self.scratch.beta
    }
}
