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

    /// Mean velocity of this process's particles (exact sums, rounded
    /// once; the monitor row's over every rank: [`Simulation::monitor_values`]).
    pub fn up_mean(&self) -> [f64; 3] {
        let n = self.particles.len();
        [0, 1, 2].map(|c| crate::exact::exact_sum_by(n, CHUNK, |i| self.particles.u[c][i]).sum() / n.max(1) as f64)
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
