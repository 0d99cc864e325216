//! The state a checkpoint holds: written by every rank, its part; restored
//! whole.

use super::fluid_blocks::on_block;
use super::setup::deposition_weights;
use super::*;
use crate::parallel::{Cart, Columns, Owners, PARTICLE_VALUES};
use mesoflow_abi::CellState;

impl Simulation {
    /// What this process writes of a checkpoint
    /// ([`crate::checkpoint::write`]): the particles it holds with their
    /// keys in the serial order, their contacts, and its block of the
    /// coupling fields and of the fluid's state (alone: all of it). Every
    /// rank calls this together.
    pub fn checkpoint_part(&self) -> Result<crate::checkpoint::RankPart<'_>> {
        use crate::checkpoint::{r3, Field, FluidPart, ParticleSource, PARTICLE_WORDS};
        let total = self.particles_total();
        let (block, cart) = self.snapshot_block();
        let cells = self.mesh.cells;
        let nc = self.mesh.n_cells();
        let p = &self.particles;
        let particles = match self.dist.as_ref().map(|d| d.keys()) {
            // Alone: the arrays themselves, in the serial order.
            None => ParticleSource::Arrays {
                id: &p.id,
                x: r3(&p.x),
                u: r3(&p.u),
                w: r3(&p.w),
                d: &p.d,
            },
            // Records with their keys, to be dealt out by id range.
            Some((cell, place)) => {
                let mut recs = Vec::with_capacity(p.len() * PARTICLE_WORDS);
                for i in 0..p.len() {
                    recs.extend([p.id[i], cell[i], place[i]]);
                    for v in [&p.x, &p.u, &p.w] {
                        recs.extend(v.iter().map(|c| c[i].to_bits()));
                    }
                    recs.push(p.d[i].to_bits());
                }
                ParticleSource::Records(recs)
            }
        };
        let (mut contacts, mut history_len) = (Vec::new(), 0);
        if let Some(col) = &self.collider {
            history_len = col.history_len;
            for ((a, b), v) in &col.history {
                contacts.extend([*a, *b]);
                contacts.extend(v.iter().map(|x| x.to_bits()));
            }
        }
        // The coupling fields: the gas's block holds its own (two-way);
        // otherwise the whole box's, which every rank holds.
        // A whole-box field, if the run holds it.
        fn whole(v: &[f64], nc: usize) -> Field<'_> {
            match v.len() == nc {
                true => Field::held(v),
                false => Field::Absent,
            }
        }
        let c = &self.coupling;
        let mut coupling: [Field<'_>; 6] = Default::default();
        match on_block(&self.dist).filter(|_| c.two_way) {
            Some(on) => {
                for (k, v) in on.coupling_parts().into_iter().enumerate() {
                    coupling[k] = if v.is_empty() { Field::Absent } else { Field::Block(v) };
                }
            }
            None => {
                for (k, v) in [c.alpha_p(), &c.alpha_f, &c.alpha_f_prev].into_iter().enumerate() {
                    coupling[k] = whole(v, nc);
                }
            }
        }
        if let Some(r) = &c.response {
            for k in 0..3 {
                coupling[3 + k] = whole(&r.rate[k], nc);
            }
        }
        // Kept as the plugin's vector: converting it would copy it.
        let bytes = rerr(self.fluid.save_state(), "checkpoint: fluid")?;
        let fluid = match on_block(&self.dist) {
            // The block's cell state (the gas on blocks saves no other).
            Some(_) => FluidPart::Cells {
                state: bytes,
                whole: false,
            },
            // A cell state of the whole box: each rank writes its block.
            None => match CellState::parse(&bytes) {
                Ok((_, arrays)) if arrays.iter().all(|a| a.len() == 8 * nc) => FluidPart::Cells {
                    state: bytes,
                    whole: true,
                },
                _ => FluidPart::Bytes(bytes),
            },
        };
        Ok(crate::checkpoint::RankPart {
            cart,
            cells,
            block,
            total,
            particles,
            history_len,
            contacts,
            coupling,
            fluid,
        })
    }

    /// The state at a step boundary but the particles, contacts and
    /// fields, for a checkpoint (with [`Simulation::checkpoint_part`], the
    /// complete state): what rank 0 writes. The statistics model's state
    /// is rank 0's (alone: the model's).
    pub fn checkpoint_state(&self) -> Result<crate::checkpoint::SimState> {
        let c = &self.coupling;
        let statistics = match &self.statistics {
            // Kept as the plugin's vector: converting it would copy it.
            Some(st) if self.is_root() => rerr(st.save_state(), "checkpoint: statistics")?,
            _ => Default::default(),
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
            // The particles, contacts and fields: `checkpoint_part`.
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
            contacts: Vec::new(),
            history_len: 0,
            history: Vec::new(),
            fluid: Default::default(),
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
        self.restore_state(st, true)
    }

    /// [`Simulation::restore_checkpoint`]; with `whole` false, `st` holds
    /// a rank's own particles (in the serial order) and their contacts,
    /// which the rank's distribution takes as they are (no sort, no fluid
    /// at them yet).
    pub(super) fn restore_state(&mut self, st: crate::checkpoint::SimState, whole: bool) -> Result<()> {
        let n = self.particles.len();
        if whole && st.id.len() != n {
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
        if self.coupling.two_way && whole {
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
        if self.gas_on_block.is_some() || !whole {
            return Ok(());
        }
        self.interpolate()
    }

    /// Continue from this rank's part of a checkpoint
    /// ([`crate::checkpoint::read_ranks`]), every rank together: the
    /// particles of each rank's id range go to the ranks of their cells,
    /// which keep them in the serial order (by their keys), and each
    /// contact to the ranks of its two particles (through the ranks of
    /// their ids); the rest of the state is restored as
    /// [`Simulation::restore_checkpoint`] restores it. The run is then
    /// distributed with these particles ([`Simulation::distribute`]).
    pub fn restore_part(&mut self, part: crate::checkpoint::RankRead, cart: &'static Cart<'static>) -> Result<()> {
        use crate::checkpoint::PARTICLE_WORDS;
        use crate::parallel::ranges::{coords_of, range_of, route_to};
        let mesh = self.mesh;
        let owners = Owners::new(&cart.decomp);
        let [nx, ny, _] = mesh.cells;
        let owner_of = |r: &[u64]| {
            let x = [3, 4, 5].map(|k| f64::from_bits(r[k]));
            let g = crate::particles::Particles::cell_of(&mesh, x);
            owners.of((g / nx) % ny, g / (nx * ny))
        };
        // The particles of this rank's id range, to the ranks of their cells.
        let dest: Vec<[usize; 2]> = part.particles.chunks_exact(PARTICLE_WORDS).map(owner_of).collect();
        let mine = route_to(cart, PARTICLE_WORDS, &part.particles, &dest);
        let mut own = Columns::from_records(PARTICLE_VALUES, &mine);
        drop(mine);
        // The serial order: by key.
        let mut order: Vec<usize> = (0..own.len()).collect();
        order.sort_unstable_by_key(|&i| (own.prev_cell[i], own.prev_place[i]));
        let mut sorted = Columns::new(PARTICLE_VALUES);
        for &i in &order {
            sorted.push_from(&own, i);
        }
        own = sorted;
        // Each contact to the id ranges of its two particles, then on to
        // the ranks holding them.
        let h = part.sim.history_len as usize;
        let cw = 2 + h;
        let (ranks, total) = (cart.decomp.ranks(), self.particles.len());
        let mut recs = Vec::with_capacity(part.contacts.len() * 2);
        let mut to = Vec::new();
        for r in part.contacts.chunks_exact(cw) {
            let (qa, qb) = (
                range_of(r[0] as usize, ranks, total),
                range_of(r[1] as usize, ranks, total),
            );
            let both = [qa, qb];
            for &q in &both[..if qa == qb { 1 } else { 2 }] {
                recs.extend_from_slice(r);
                to.push(coords_of(cart, q));
            }
        }
        let at_ranges = route_to(cart, cw, &recs, &to);
        let (lo, held) = (part.lo, dest.len());
        let (mut recs, mut to) = (Vec::new(), Vec::new());
        for r in at_ranges.chunks_exact(cw) {
            let mut owners: Vec<[usize; 2]> = r[..2]
                .iter()
                .filter_map(|&id| (id as usize).checked_sub(lo).filter(|&k| k < held))
                .map(|k| dest[k])
                .collect();
            owners.dedup();
            for o in owners {
                recs.extend_from_slice(r);
                to.push(o);
            }
        }
        let contacts = route_to(cart, cw, &recs, &to);
        let mut st = part.sim;
        let mut pairs: Vec<&[u64]> = contacts.chunks_exact(cw).collect();
        pairs.sort_unstable_by_key(|r| (r[0], r[1]));
        pairs.dedup_by_key(|r| (r[0], r[1]));
        for r in pairs {
            st.contacts.extend_from_slice(&r[..2]);
            st.history.extend(r[2..].iter().map(|&b| f64::from_bits(b)));
        }
        let keys = (std::mem::take(&mut own.prev_cell), std::mem::take(&mut own.prev_place));
        let p = own.into_particles();
        (st.id, st.x, st.u, st.w, st.d) = (p.id, p.x, p.u, p.w, p.d);
        self.restore_state(st, false)?;
        if let Some(g) = &mut self.gas_on_block {
            g.restored_of_block = part.fluid_of_block;
        }
        self.restored_keys = Some(keys);
        Ok(())
    }

    /// Whether the gas was built for this rank's block at the setup (and
    /// takes its part of a checkpoint's state when the run is distributed).
    pub fn gas_on_blocks(&self) -> bool {
        self.gas_on_block.is_some()
    }
}
