//! The state a checkpoint holds, written and restored whole.

use super::setup::deposition_weights;
use super::*;

impl Simulation {
    /// The particle and coupling arrays of the state, borrowed, for
    /// [`crate::checkpoint::write`].
    pub fn checkpoint_arrays(&self) -> crate::checkpoint::StateArrays<'_> {
        let (p, c) = (&self.particles, &self.coupling);
        crate::checkpoint::StateArrays {
            id: &p.id,
            x: crate::checkpoint::r3(&p.x),
            u: crate::checkpoint::r3(&p.u),
            w: crate::checkpoint::r3(&p.w),
            d: &p.d,
            alpha_p: c.alpha_p(),
            alpha_f: &c.alpha_f,
            alpha_f_prev: &c.alpha_f_prev,
            response_rate: match &c.response {
                Some(r) => crate::checkpoint::r3(&r.rate),
                None => [&[], &[], &[]],
            },
        }
    }

    /// The rest of the state at a step boundary, for a checkpoint (with
    /// [`Simulation::checkpoint_arrays`], the complete state); `fluid`, the
    /// fluid's state when it was gathered from the ranks' blocks
    /// ([`Simulation::fluid_state_gathered`]; none: the model's own).
    pub fn checkpoint_state(&self, fluid: Option<Vec<u8>>) -> Result<crate::checkpoint::SimState> {
        let c = &self.coupling;
        let mut contacts = Vec::new();
        let mut history = Vec::new();
        let mut history_len = 0;
        if let Some(col) = &self.collider {
            history_len = col.history_len;
            let mut keys: Vec<&(u64, u64)> = col.history.keys().collect();
            keys.sort_unstable();
            for k in keys {
                contacts.extend([k.0, k.1]);
                history.extend_from_slice(&col.history[k]);
            }
        }
        let statistics = match &self.statistics {
            // Kept as the plugin's vector: converting it would copy it.
            Some(st) => rerr(st.save_state(), "checkpoint: statistics")?,
            None => Default::default(),
        };
        Ok(crate::checkpoint::SimState {
            step: self.clock.step,
            time: self.clock.time,
            dt: self.clock.dt,
            dt_sub: self.clock.dt_sub,
            n_sub: self.clock.n_sub,
            statistics_samples: self.statistics_samples,
            limit_dt: self.clock.limit.dt,
            limit_name: self.clock.limit.name.clone(),
            dt_source: self.clock.dt_source.clone(),
            motion: [self.clock.motion.0, self.clock.motion.1],
            epoch: self.clock.epoch,
            // The particle and coupling arrays are written from where they
            // live (`checkpoint_arrays`), not copied here.
            id: Vec::new(),
            x: Default::default(),
            u: Default::default(),
            w: Default::default(),
            d: Vec::new(),
            alpha_p: Vec::new(),
            alpha_f: Vec::new(),
            alpha_f_prev: Vec::new(),
            response_rate: Default::default(),
            g_mean: c.g_mean,
            alpha_f_min_seen: c.alpha_f_min_seen,
            guarded: c.guarded as u64,
            guarded_steps: c.guarded_steps,
            contacts,
            history_len: history_len as u64,
            history,
            fluid: match fluid {
                Some(bytes) => bytes.into(),
                None => rerr(self.fluid.save_state(), "checkpoint: fluid")?,
            },
            statistics,
            fluid_monitors: self.fluid_monitors.clone(),
            timers: std::iter::once(self.timers.stepping)
                .chain(self.timers.total)
                .map(|d| d.as_secs_f64())
                .collect(),
        })
    }

    /// Continue from a checkpoint's state (already checked against this
    /// case by [`crate::checkpoint::read`]).
    pub fn restore_checkpoint(&mut self, st: crate::checkpoint::SimState) -> Result<()> {
        let n = self.particles.len();
        if st.id.len() != n {
            bail!("the checkpoint holds {} particles; this case has {n}", st.id.len());
        }
        if st.alpha_p.len() != self.coupling.alpha_p().len() {
            bail!(
                "the checkpoint's coupling fields have {} cells; this case has {}",
                st.alpha_p.len(),
                self.coupling.alpha_p().len()
            );
        }
        match &mut self.gas_on_block {
            // The gas on the blocks takes its part when the run is
            // distributed.
            Some(g) => g.restored = Some(st.fluid.into_vec()),
            None => rerr(self.fluid.restore_state(st.fluid.as_slice().into()), "restart: fluid")?,
        }
        match &mut self.statistics {
            Some(m) if !st.statistics.is_empty() => {
                rerr(m.restore_state(st.statistics.as_slice().into()), "restart: statistics")?
            }
            Some(_) if st.statistics_samples > 0 => {
                bail!(
                    "the checkpoint has no statistics state, but {} samples were taken",
                    st.statistics_samples
                )
            }
            _ => {}
        }
        let p = &mut self.particles;
        p.id = st.id;
        p.x = st.x;
        p.u = st.u;
        p.w = st.w;
        p.d = st.d;
        self.scratch.weight = deposition_weights(&p.d, self.mesh.spacing.iter().product());
        self.scratch.mass.clear();
        self.clock.motion = (st.motion[0], st.motion[1]);
        if self.coupling.two_way {
            // Sorted by cell at every step: this sort keeps the order (it is
            // stable) and rebuilds the cell ranges the deposition reads.
            let s = &mut self.scratch;
            p.sort_by_cell_with(&self.mesh, &mut [&mut s.weight]);
        }
        let c = &mut self.coupling;
        // αp into the deposition buffer's first field; the exchange there
        // is formed anew by the next projection before the fluid reads it.
        let nc = st.alpha_p.len();
        c.dep[..nc].copy_from_slice(&st.alpha_p);
        c.alpha_f = st.alpha_f;
        c.alpha_f_prev = st.alpha_f_prev;
        match &mut c.response {
            Some(r) => r.rate = st.response_rate,
            None if st.response_rate.iter().any(|v| !v.is_empty()) => {
                bail!("the checkpoint holds a fluid response's state, but this case has coupling.fluid_response = \"frozen\"")
            }
            None => {}
        }
        c.g_mean = st.g_mean;
        c.alpha_f_min_seen = st.alpha_f_min_seen;
        c.guarded = st.guarded as usize;
        c.guarded_steps = st.guarded_steps;
        match &mut self.collider {
            Some(col) => {
                let h = st.history_len as usize;
                if h != col.history_len && !st.contacts.is_empty() {
                    bail!(
                        "the checkpoint's contacts carry {h} history values each; the collision model keeps {}",
                        col.history_len
                    );
                }
                let map = st
                    .contacts
                    .chunks_exact(2)
                    .enumerate()
                    .map(|(k, ij)| ((ij[0], ij[1]), st.history[k * h..(k + 1) * h].to_vec()))
                    .collect();
                col.restore(map);
            }
            None if !st.contacts.is_empty() => bail!("the checkpoint has contacts, but this case has no collisions"),
            None => {}
        }
        self.clock.step = st.step;
        self.clock.time = st.time;
        self.clock.epoch = st.epoch;
        self.clock.dt = st.dt;
        self.clock.dt_sub = st.dt_sub;
        self.clock.n_sub = st.n_sub;
        self.statistics_samples = st.statistics_samples;
        self.clock.limit = Limit {
            dt: st.limit_dt,
            name: st.limit_name,
        };
        self.clock.dt_source = st.dt_source;
        if st.fluid_monitors.len() == self.fluid_monitors.len() {
            self.fluid_monitors = st.fluid_monitors;
        }
        if let Some((first, rest)) = st.timers.split_first() {
            self.timers.stepping = Duration::from_secs_f64(*first);
            for (t, v) in self.timers.total.iter_mut().zip(rest) {
                *t = Duration::from_secs_f64(*v);
            }
        }
        // The fluid at the particles of the restored state (derived, not
        // stored): as the uninterrupted run has it after its step (with
        // the gas on blocks, once the run is distributed).
        if self.gas_on_block.is_some() {
            return Ok(());
        }
        self.interpolate()
    }
}
