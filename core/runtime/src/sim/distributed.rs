//! One rank of a run distributed over MPI ranks (`mpirun -np N mesoflow
//! run CASE`).
//!
//! Each rank holds the particles of its block of cells (x-pencils, see
//! `docs/distributed.md`), in the order the serial run holds them: the
//! serial array restricted to the block, kept by each particle's key (its
//! place in the serial array at the last sort). The collision stage finds
//! the contacts of the own particles against copies of the neighbours'
//! particles within reach (ghosts) and applies each own particle's terms
//! in the serial order; after every step the particles move to the ranks
//! of their new cells, their contact history with them. The sort by cell
//! comes at the serial run's steps. So every particle takes the serial
//! run's arithmetic in the serial order, bit for bit.
//!
//! Two-way coupling deposits each rank's block from its particles and the
//! ghosts one cell around it, and assembles the blocks on every rank
//! ([`Simulation::deposit_blocks`]), unless the gas runs on the blocks
//! too (`[parallel] fluid = "blocks"`, `fluid_blocks.rs`), where the
//! block's deposit, αf and exchange source stay on it; the gas's local
//! response deposits its particles' fluid forces the same way and sums
//! its gas-weighted means over every rank's particles exactly
//! ([`Simulation::particle_sums`]). What a rank does not distribute yet: by default the gas,
//! advanced whole on every rank from the assembled deposit (the same bits
//! everywhere); the statistics, sampled
//! by rank 0 from the whole state gathered in the serial order
//! ([`Simulation::global`]), with what else only the whole state gives
//! (the setup's and the end's outputs). Snapshots and checkpoints are
//! written by every rank, its part (`sim/snapshot.rs`,
//! `checkpoint/format3.rs`), and monitor rows reduced.

use std::collections::{HashMap, HashSet};

use super::setup::deposition_weights;
use super::*;
use crate::collide::SharedList;
use crate::parallel::{
    ghosts_within, migrate_with, ownership, with_ghosts, Cart, Columns, Contacts, GhostPlan, Owners, Reach,
    PARTICLE_VALUES,
};

/// The setup of model `t` for `cart`'s block with `host`: the block's
/// mesh, where it sits in the box, and `halo` ghost layers.
pub(super) fn block_setup<'a>(
    case: &'a Case,
    t: &'a ModelTable,
    cart: &Cart<'_>,
    host: HostV2,
    halo: usize,
) -> ModelSetupV3<'a> {
    let b = cart.block;
    let mut setup = model_setup(case, t, host);
    let whole = setup.scene.mesh;
    setup.scene.mesh.cells = b.cells;
    for d in 0..3 {
        setup.scene.mesh.origin[d] = whole.origin[d] + b.offset[d] as f64 * whole.spacing[d];
    }
    setup.domain.offset = b.offset;
    setup.domain.halo = halo;
    setup
}

/// The whole box's fields, one after the other, assembled on every rank
/// of `cart` from each rank's `block` (its interior fields one after the
/// other; every rank calls this together).
pub(super) fn assemble_fields(cart: &Cart<'_>, block: &[f64]) -> Vec<f64> {
    let nb = cart.block.len();
    let mut whole = Vec::with_capacity(block.len() / nb.max(1) * cart.decomp.global.iter().product::<usize>());
    for part in block.chunks_exact(nb) {
        whole.extend(cart.assemble(part));
    }
    whole
}

/// One choice for every rank: a model on the blocks only if each rank
/// built its own (a rank without one would skip the exchanges the others
/// wait in). Otherwise none, and rank 0 says `instead` and why.
pub(super) fn agreed_on_blocks<T>(cart: &Cart<'_>, made: std::result::Result<T, String>, instead: &str) -> Option<T> {
    let refused = cart.all_gather(&[u64::from(made.is_err())]);
    let Some(first) = refused.iter().position(|r| r[0] != 0) else {
        return made.ok();
    };
    if cart.rank == 0 {
        let why = match &made {
            Err(m) => m.clone(),
            Ok(_) => format!("rank {first} could not build it for its block"),
        };
        eprintln!("mesoflow: {instead} (its block was refused: {why})");
    }
    None
}

/// A rank's part of a distributed run.
pub struct Distributed {
    cart: &'static Cart<'static>,
    /// Where every rank writes its part of the snapshots (none: nowhere).
    pub(super) snapshot_dir: Option<std::path::PathBuf>,
    /// The coupling filter on this rank's block (its y and z lines
    /// solved whole through the host's transposes), when the case's
    /// filter model takes a block; none: the filter runs on the assembled
    /// deposit, the whole box on every rank.
    block_filter: Option<FilterV1Box>,
    /// The host the block filter was built with (its exchanges' counts).
    block_host: HostV2,
    /// The gas on this rank's block, when the fluid model takes one
    /// (none: every rank advances the whole box).
    pub(super) fluid_block: Option<super::fluid_blocks::FluidOnBlock>,
    /// The host the fluid on the block was built with (its exchanges'
    /// counts).
    fluid_host: HostV2,
    owners: Owners,
    /// Each own particle's key: the cell of the last sort (or 0) and its
    /// place there (or in the whole array).
    key_cell: Vec<u64>,
    key_place: Vec<u64>,
    /// The largest particle diameter in the box.
    d_max: f64,
    /// The ghosts of the last neighbour-list build and how to refresh them
    /// (none: the own particles changed since, by a migration).
    plan: Option<GhostPlan>,
    /// The own particles and the ghosts in the serial order, as the
    /// collision stage sees them: rebuilt with the list, refreshed in
    /// place between builds (the same particles at the same indices).
    ext: Particles,
    /// Per particle of `ext`: own (its index among them) or a ghost (its
    /// index among them).
    ext_of: Vec<(bool, u32)>,
    owned: Vec<bool>,
    to_own: Vec<u32>,
    ext_mass: Vec<f64>,
    /// The ghosts' motion at the last refresh (nine values each).
    ghost_motion: Vec<f64>,
    /// How far a contact reached at the last build, and the thinnest
    /// block's width along a split direction (none split: no limit).
    contact: f64,
    thinnest: f64,
    /// At the last build: the skin, the distance from the block within
    /// which a particle's partners were all held (the strays and a
    /// margin) and those particles' ids (sorted).
    build_skin: f64,
    allowance: f64,
    complete: Vec<u64>,
    /// Time since the last build.
    since_build: f64,
    /// The own particles changed (a migration) since the ghosts were
    /// chosen.
    migrated: bool,
}

impl Distributed {
    /// The ranks' grid and this rank's place on it.
    pub fn cart(&self) -> &'static Cart<'static> {
        self.cart
    }

    /// Each own particle's key in the serial order: the cell of the last
    /// sort (or 0) and its place there (or in the whole array).
    pub(super) fn keys(&self) -> (&[u64], &[u64]) {
        (&self.key_cell, &self.key_place)
    }

    fn columns(&self, p: &Particles) -> Columns {
        Columns::of(p, &self.key_cell, &self.key_place)
    }

    /// The grid coordinates owning the cell `g` of the box `mesh`.
    fn owner(&self, mesh: &MeshV1, g: usize) -> [usize; 2] {
        let [nx, ny, _] = mesh.cells;
        self.owners.of((g / nx) % ny, g / (nx * ny))
    }

    /// The farthest an own particle has gone out of this rank's block
    /// (along a split direction) since the last migration.
    fn stray(&self, mesh: &MeshV1, p: &Particles) -> f64 {
        (0..p.len()).map(|i| self.outside(mesh, p, i)).fold(0.0, f64::max)
    }

    /// Hold the own particles `p` and the ghosts within `reach` of the
    /// block in one array in the serial order (`ext`), with the plan to
    /// refresh the ghosts and where each particle of `ext` comes from.
    fn choose_ghosts(&mut self, mesh: &MeshV1, p: &Particles, reach: f64, rho: f64) {
        let own = self.columns(p);
        let (g, plan) = ghosts_within(self.cart, mesh, Reach::Distance(reach), &own);
        let (all, from) = with_ghosts(&own, &g);
        let (owned, to_own) = ownership(&from);
        let mut ext = all.into_particles();
        // A new array: the list follows no permutation into it.
        ext.reorders = self.ext.reorders + 2;
        self.ext_of = from;
        self.ext_mass = ext
            .d
            .iter()
            .map(|d| rho * std::f64::consts::PI * d * d * d / 6.0)
            .collect();
        self.ext = ext;
        self.owned = owned;
        self.to_own = to_own;
        self.plan = Some(plan);
    }

    /// The ids, sorted, of the particles of `p` within `allowance` of this
    /// rank's block along the split directions.
    fn within(&self, mesh: &MeshV1, p: &Particles, allowance: f64) -> Vec<u64> {
        let mut ids: Vec<u64> = (0..p.len())
            .filter(|&i| self.outside(mesh, p, i) <= allowance)
            .map(|i| p.id[i])
            .collect();
        ids.sort_unstable();
        ids
    }

    /// How far particle `i` of `p` lies outside this rank's block along the
    /// split directions (0 inside), periodically (the nearer side).
    fn outside(&self, mesh: &MeshV1, p: &Particles, i: usize) -> f64 {
        let b = self.cart.block;
        let mut most = 0.0f64;
        for d in [1usize, 2] {
            if self.cart.decomp.grid[d - 1] == 1 {
                continue;
            }
            let h = mesh.spacing[d];
            let (l, w) = (mesh.cells[d] as f64 * h, b.cells[d] as f64 * h);
            let lo = mesh.origin[d] + b.offset[d] as f64 * h;
            let t = (p.x[d][i] - lo).rem_euclid(l);
            let s = if t >= w + (l - w) / 2.0 { t - l } else { t };
            most = most.max(-s).max(s - w);
        }
        most
    }

    /// The ghosts' reach when the list is carried across a migration: a
    /// partner of a particle within the allowance of the block at the
    /// build was within the allowance and the contact reach of it then,
    /// and has since moved by at most half the skin in the list's frame
    /// plus the drift of the list's `frame` across the split directions.
    fn carry_reach(&self, frame: [f64; 3]) -> f64 {
        let drift = (1..3)
            .filter(|&d| self.cart.decomp.grid[d - 1] > 1)
            .map(|d| frame[d].abs() * self.since_build)
            .fold(0.0, f64::max);
        self.allowance + self.contact + 0.5 * self.build_skin + drift
    }

    /// Whether the list can be carried across the migration that gave this
    /// rank the particles `ids`: each was within the allowance of the block
    /// at the build, and the carry's reach fits in the thinnest block (the
    /// particles have just migrated: none has strayed).
    fn can_carry(&self, ids: &[u64], frame: [f64; 3]) -> bool {
        self.carry_reach(frame) <= self.thinnest && ids.iter().all(|id| self.complete.binary_search(id).is_ok())
    }

    /// The largest of `v` over the ranks.
    fn max(&self, v: &[f64]) -> Vec<f64> {
        let all = self.cart.all_gather(v);
        (0..v.len())
            .map(|k| all.iter().map(|r| r[k]).fold(f64::NEG_INFINITY, f64::max))
            .collect()
    }
}

impl Simulation {
    /// Whether a run of `case` can be distributed over ranks now: what it
    /// uses that the distributed step does not do yet, named. Every case
    /// can be today (the gas's local response was the last one refused);
    /// this stays the one place a run or `check` asks.
    pub fn distributable(_case: &Case) -> std::result::Result<(), String> {
        Ok(())
    }

    /// The part of the distributed run this process holds, if it is one.
    pub fn distributed(&self) -> Option<&Distributed> {
        self.dist.as_deref()
    }

    /// Whether this process writes the run's files (rank 0, or alone).
    pub fn is_root(&self) -> bool {
        self.dist.as_ref().is_none_or(|d| d.cart.rank == 0)
    }

    /// Make this the rank of `cart` in a distributed run: keep the
    /// particles of its block (of the whole box's, which every rank has
    /// built or restored alike) and their contacts. The coupling filter
    /// is built again through `registry` for the block, if its model
    /// takes one (otherwise rank 0 says why and it filters the whole box).
    pub fn distribute(&mut self, cart: &'static Cart<'static>, registry: &Registry) -> Result<()> {
        Self::distributable(&self.case).map_err(anyhow::Error::msg)?;
        let block_host = crate::host::host_on(self.host.n_threads, cart);
        let block_filter = self.block_filter(cart, registry, block_host)?;
        // The gas built for the block at the setup (`new_on`), with its
        // own host: the block filter's counts stay its own.
        let gas = self.gas_on_block.take();
        let fresh = gas.as_ref().is_some_and(|g| g.restored.is_none());
        let fluid_host = match &gas {
            Some(g) => g.host,
            None => crate::host::host_on(self.host.n_threads, cart),
        };
        let mesh = self.mesh;
        let n = self.particles.len();
        // A restart's own particles come with their keys; otherwise the
        // serial array's order is the key until the next sort.
        let restored = self.restored_keys.take();
        let all = match &restored {
            Some((cell, place)) => Columns::of(&self.particles, cell, place),
            None => Columns::of(&self.particles, &vec![0; n], &(0..n as u64).collect::<Vec<u64>>()),
        };
        let held_max = self.particles.d.iter().cloned().fold(0.0, f64::max);
        let d_max = match restored {
            Some(_) => cart.all_gather(&[held_max]).iter().map(|r| r[0]).fold(0.0, f64::max),
            None => held_max,
        };
        let d = Distributed {
            owners: Owners::new(&cart.decomp),
            cart,
            snapshot_dir: None,
            block_filter,
            block_host,
            fluid_block: None,
            fluid_host,
            key_cell: Vec::new(),
            key_place: Vec::new(),
            d_max,
            plan: None,
            ext: Particles::default(),
            ext_of: Vec::new(),
            owned: Vec::new(),
            to_own: Vec::new(),
            ext_mass: Vec::new(),
            ghost_motion: Vec::new(),
            contact: 0.0,
            thinnest: f64::INFINITY,
            build_skin: 0.0,
            allowance: 0.0,
            complete: Vec::new(),
            since_build: 0.0,
            migrated: false,
        };
        let d = Distributed {
            thinnest: (1..3)
                .filter(|&k| d.cart.decomp.grid[k - 1] > 1)
                .flat_map(|k| (0..d.cart.decomp.grid[k - 1]).map(move |c| (k, c)))
                .map(|(k, c)| d.cart.decomp.part(k, c).1 as f64 * mesh.spacing[k])
                .fold(f64::INFINITY, f64::min),
            ..d
        };
        let mut own = Columns::new(PARTICLE_VALUES);
        match restored {
            Some(_) => own = all,
            None => {
                for i in 0..n {
                    if d.owner(&mesh, all.cell(&mesh, i)) == d.cart.coords {
                        own.push_from(&all, i);
                    }
                }
            }
        }
        self.dist = Some(send_wrapper::SendWrapper::new(d));
        self.take_particles(own);
        if let Some(col) = &mut self.collider {
            let ids: HashSet<u64> = self.particles.id.iter().copied().collect();
            col.history.retain(|(a, b), _| ids.contains(a) || ids.contains(b));
            let kept = std::mem::take(&mut col.history);
            col.restore(kept);
        }
        if let Some(g) = gas {
            self.settle_gas_on_block(cart, g)?;
        }
        // The fluid at the own particles, and their forces, for the first
        // step (as `new` and `restore_checkpoint` leave them).
        self.interpolate()?;
        self.forces()?;
        if fresh {
            // What `new` forms last for the whole gas.
            self.choose_dt(f64::INFINITY)?;
            self.initial_fluid_monitors()?;
        }
        Ok(())
    }

    /// The case's filter built for `cart`'s block, with the host of the
    /// rank's exchanges; none on every rank if the model refuses a block
    /// on any (rank 0 says so: the filter then runs on the whole box on
    /// every rank).
    fn block_filter(
        &self,
        cart: &'static Cart<'static>,
        registry: &Registry,
        host: HostV2,
    ) -> Result<Option<FilterV1Box>> {
        let Some(t) = &self.case.filter else { return Ok(None) };
        let setup = block_setup(&self.case, t, cart, host, 0);
        let made = match registry.new_filter(&t.model, &setup) {
            Ok((f, _)) => Ok(f),
            Err(CreateError::Plugin { error, .. }) => Err(error.message.to_string()),
            // The same on every rank (the same registry and case).
            Err(e) => return Err(super::setup::creation_error(&self.case, t, e)),
        };
        Ok(agreed_on_blocks(
            cart,
            made,
            &format!("the filter '{}' runs on the whole box on every rank", t.model),
        ))
    }

    /// The bytes the block models' exchanges sent to other ranks so far,
    /// `[halo exchanges, transposes]`.
    pub fn plugin_traffic(&self) -> Option<[u64; 2]> {
        self.dist.as_ref().and_then(|d| crate::host::sent_away(&d.block_host))
    }

    /// The bytes the fluid's exchanges on the block sent to other ranks so
    /// far, `[halo exchanges, transposes]` (none: no fluid on blocks).
    pub fn fluid_traffic(&self) -> Option<[u64; 2]> {
        self.dist
            .as_ref()
            .filter(|d| d.fluid_block.is_some())
            .and_then(|d| crate::host::sent_away(&d.fluid_host))
    }

    /// Hold the particles `cols` (this rank's, in the serial order), with
    /// the per-particle work arrays sized for them.
    fn take_particles(&mut self, mut cols: Columns) {
        let Some(d) = &mut self.dist else { return };
        d.migrated = true;
        d.key_cell = std::mem::take(&mut cols.prev_cell);
        d.key_place = std::mem::take(&mut cols.prev_place);
        let mut p = cols.into_particles();
        p.reorders = self.particles.reorders + 1;
        let n = p.len();
        let s = &mut self.scratch;
        for v in [&mut s.uf, &mut s.stress, &mut s.rest] {
            for c in v.iter_mut() {
                c.clear();
                c.resize(n, 0.0);
            }
        }
        s.uf_nonzero = false;
        s.beta.clear();
        s.beta.resize(n, 0.0);
        s.alpha_f.clear();
        s.alpha_f.resize(n, 1.0);
        s.weight = deposition_weights(&p.d, self.mesh.spacing.iter().product());
        s.mass.clear();
        s.inertia.clear();
        if self.coupling.two_way {
            for v in [&mut s.u_start, &mut s.exch, &mut s.fc_imp] {
                for c in v.iter_mut() {
                    c.clear();
                    c.resize(n, 0.0);
                }
            }
        }
        self.particles = p;
    }

    /// The collision stage of one rank: the contacts of its particles
    /// against the ghosts, in the serial order (see the module's notes).
    ///
    /// The ranks rebuild their neighbour lists together, when one of them
    /// needs to; the ghosts are chosen then (all the neighbours' particles
    /// within a list's reach of where the own particles may be, and a
    /// margin) and refreshed in place between builds. After a migration
    /// the list is carried into the new array (own particles and ghosts
    /// chosen anew) when every own particle was, at the build, within the
    /// margin of the block: then every particle that could be its partner
    /// was in the array the list was built over, and is in the new one
    /// (see [`Distributed::carry_reach`]).
    pub(super) fn collide_distributed(&mut self) -> Result<()> {
        self.refresh_masses();
        let mesh = self.mesh;
        let dt = self.clock.dt_sub;
        let rho = self.case.scene.rho_p;
        let time = self.clock.time;
        let (Some(col), Some(d)) = (&mut self.collider, &mut self.dist) else {
            return Ok(());
        };
        let d: &mut Distributed = d;
        let p = &self.particles;
        // One exchange for what the ranks decide together: whether a list
        // must be rebuilt (no list yet, or a migration it cannot be carried
        // across), the motion since the build, the speed bound and the
        // skin (the lists hold each other's particles: the largest motion
        // and speed against the thinnest skin), and the sums of the ranks'
        // common frame for a build, the mean velocity (in any order: it
        // bounds motion, it changes no result).
        let n = p.len();
        let fresh = d.plan.is_none() || !col.has_list_for(&d.ext);
        let carry = d.migrated && !fresh;
        let cannot_carry = carry && !d.can_carry(&self.particles.id, col.frame());
        let (moved, skin) = col.motion_and_skin();
        let mut part = [
            0.0,
            0.0,
            0.0,
            n as f64,
            f64::from(u8::from(fresh || cannot_carry)),
            col.speed_bound(),
            moved,
            skin,
        ];
        for c in 0..3 {
            part[c] = p.u[c].iter().sum();
        }
        let all = d.cart.all_gather(&part);
        let moved = all.iter().map(|r| r[6]).fold(0.0, f64::max);
        let speed = all.iter().map(|r| r[5]).fold(0.0, f64::max);
        let skin = all.iter().map(|r| r[7]).fold(f64::INFINITY, f64::min);
        let rebuild = all.iter().any(|r| r[4] != 0.0) || moved + speed * dt > 0.5 * skin;
        let total = all.iter().map(|r| r[3]).sum::<f64>().max(1.0);
        let frame = [0, 1, 2].map(|c| all.iter().map(|r| r[c]).sum::<f64>() / total);
        col.set_moved(moved);
        if !rebuild {
            col.note_motion(0.0, speed);
        }
        if rebuild {
            // Ghosts within a list's reach of every own particle: the
            // distance the particles have strayed from the block, plus the
            // diameter and the build's skin at the largest speed in the
            // frame, plus a margin for the particles that arrive before
            // the next build.
            let vmax = (0..n)
                .map(|i| (0..3).map(|c| (p.u[c][i] - frame[c]).powi(2)).sum::<f64>().sqrt())
                .fold(0.0, f64::max);
            let m = d.max(&[d.stray(&mesh, p), vmax]);
            let skin = col.build_skin(m[1], dt);
            d.contact = d.d_max + skin;
            d.build_skin = skin;
            d.allowance = m[0] + skin;
            let reach = d.allowance + d.contact;
            // Particles within reach of the block lie in the neighbours'
            // blocks, and are theirs, while the strays and the reach fit
            // in the thinnest block.
            if m[0] + reach > d.thinnest {
                bail!(
                    "stage collide at t = {time}: the contacts of a rank's particles reach {reach:.3e} into its neighbours' blocks ({:.3e} strayed since the last migration, {:.3e} of diameter and neighbour-list skin, {skin:.3e} of margin), beyond what the thinnest block ({:.3e}) holds: run on fewer ranks along the split directions or with a smaller time step",
                    m[0],
                    d.contact,
                    d.thinnest
                );
            }
            d.choose_ghosts(&mesh, p, reach, rho);
            // The particles whose partners are all held: those within the
            // allowance of the block.
            d.complete = d.within(&mesh, &d.ext, d.allowance);
            d.since_build = 0.0;
        } else if carry {
            // The same list, into the array of the own particles after the
            // migration and the ghosts within the carry's reach.
            let old_ids = std::mem::take(&mut d.ext.id);
            d.choose_ghosts(&mesh, p, d.carry_reach(col.frame()), rho);
            let at: rustc_hash::FxHashMap<u64, u32> =
                d.ext.id.iter().enumerate().map(|(k, &id)| (id, k as u32)).collect();
            let map: Vec<u32> = old_ids
                .iter()
                .map(|id| at.get(id).copied().unwrap_or(u32::MAX))
                .collect();
            col.carry(&map, &d.ext);
        } else if let Some(plan) = &d.plan {
            // The same ghosts, moved: only their motion travels.
            plan.refresh_motion(d.cart, p, &mut d.ghost_motion);
            let (ext, g) = (&mut d.ext, &d.ghost_motion);
            for (k, &(mine, i)) in d.ext_of.iter().enumerate() {
                let i = i as usize;
                for c in 0..3 {
                    let (x, u, w) = if mine {
                        (p.x[c][i], p.u[c][i], p.w[c][i])
                    } else {
                        (g[9 * i + c], g[9 * i + 3 + c], g[9 * i + 6 + c])
                    };
                    ext.x[c][k] = x;
                    ext.u[c][k] = u;
                    ext.w[c][k] = w;
                }
            }
        }
        d.migrated = false;
        col.compute_with_ghosts(
            &d.ext,
            &d.owned,
            mesh.lengths(),
            &d.ext_mass,
            dt,
            SharedList { rebuild, frame },
        )?;
        d.since_build += dt;
        col.commit_history(&d.ext);
        col.localize(&d.to_own);
        Ok(())
    }

    /// The end of one rank's particle step: every particle to the rank of
    /// its cell, with its contact history; sorted by cell at the steps the
    /// serial run sorts (`resort`).
    pub(super) fn migrate_particles(&mut self, resort: bool) -> Result<()> {
        let Some(d) = &self.dist else { return Ok(()) };
        // Between the serial sorts, only when the particles have strayed a
        // quarter of the way the thinnest block leaves them (the ghosts'
        // reach grows with the strays): a migration changes the own
        // particles, and the neighbour lists are rebuilt after it.
        let strayed = d.stray(&self.mesh, &self.particles) >= 0.25 * (d.thinnest - d.contact);
        if !d
            .cart
            .all_gather(&[u64::from(resort || strayed)])
            .iter()
            .any(|f| f[0] != 0)
        {
            return Ok(());
        }
        let mut cols = d.columns(&self.particles);
        // Two-way: each particle's exchange of the step goes with it (the
        // deposition that follows reads it).
        let two_way = self.coupling.two_way;
        if two_way {
            cols.val.extend(self.scratch.exch.iter_mut().map(std::mem::take));
        }
        let history = self.collider.as_mut().map(|c| Contacts {
            len: c.history_len,
            map: &mut c.history,
        });
        migrate_with(d.cart, &d.owners, &self.mesh, &mut cols, history, resort);
        let exch: Vec<Vec<f64>> = cols.val.drain(PARTICLE_VALUES..).collect();
        self.take_particles(cols);
        if two_way {
            for (to, from) in self.scratch.exch.iter_mut().zip(exch) {
                *to = from;
            }
        }
        Ok(())
    }

    /// The deposit of two-way coupling (αp and αp Ã, trilinear, into
    /// `coupling.dep`) from the particles of every rank
    /// ([`Simulation::deposit_values_on_blocks`]). Whether the blocks were
    /// filtered.
    pub(super) fn deposit_blocks(&mut self) -> Result<bool> {
        let mut dep = std::mem::take(&mut self.coupling.dep);
        let [e0, e1, e2] = &self.scratch.exch;
        let r = self.deposit_values_on_blocks([e0, e1, e2], &mut dep, "stage project: filter");
        self.coupling.dep = dep;
        r
    }

    /// The deposit of αp and αp v (trilinear, into `out`: 4 fields of
    /// n_cells) for the per-particle `values` v from the particles of every
    /// rank ([`Simulation::deposit_on_block`]), the blocks assembled on
    /// every rank, which advances the whole fluid. Whether the blocks were
    /// filtered (if not, the caller filters the whole deposit, as the
    /// serial run does).
    pub(super) fn deposit_values_on_blocks(&self, values: [&[f64]; 3], out: &mut [f64], what: &str) -> Result<bool> {
        let Some(d) = &self.dist else { return Ok(false) };
        let (block, filtered) = self.deposit_on_block(values, what)?;
        out.copy_from_slice(&assemble_fields(d.cart, &block));
        Ok(filtered)
    }

    /// This rank's block of the deposit of αp and αp v (trilinear; 4
    /// interior fields, x fastest) for the per-particle `values` v: each
    /// rank deposits into its block from its particles and the ghosts
    /// within one cell layer (which bring their values), in the serial
    /// order ([`crate::parallel::deposit_block`]: the serial deposition's
    /// additions, cell by cell), filtered on the block if the rank has a
    /// block filter (`what` names it in an error). With whether it was
    /// filtered. Every rank calls this together.
    pub(super) fn deposit_on_block(&self, values: [&[f64]; 3], what: &str) -> Result<(Vec<f64>, bool)> {
        let Some(d) = &self.dist else {
            bail!("{what}: a deposit on blocks without ranks (a defect of the runtime)")
        };
        let mesh = self.mesh;
        let mut own = Columns {
            id: self.particles.id.clone(),
            val: Vec::with_capacity(7),
            prev_cell: d.key_cell.clone(),
            prev_place: d.key_place.clone(),
        };
        own.val.extend(self.particles.x.iter().cloned());
        own.val.push(self.scratch.weight.clone());
        own.val.extend(values.iter().map(|v| v.to_vec()));
        let ghosts = ghosts_within(d.cart, &mesh, Reach::Layers(1), &own).0;
        let (all, _) = with_ghosts(&own, &ghosts);
        let b = d.cart.block;
        let mut block = vec![0.0; 4 * b.len()];
        let vals = [&all.val[4][..], &all.val[5][..], &all.val[6][..]];
        crate::parallel::deposit_block(&mesh, &b, &all, &all.val[3], &vals, &mut block);
        if let Some(f) = &d.block_filter {
            rerr(f.apply(block.as_mut_slice().into(), 4), what)?;
        }
        Ok((block, d.block_filter.is_some()))
    }

    /// Σ Vp/Vcell over every particle ([`Simulation::particle_sums`]).
    pub(super) fn weight_sum(&self) -> f64 {
        let w = &self.scratch.weight;
        self.particle_sums(1, |_, i| w[i])[0]
    }

    /// For each of `k` per-particle values `f(c, i)` (value c of own
    /// particle i), its sum over every rank's particles: each rank's exact
    /// sum ([`ExactSum`]), merged exactly over the ranks and rounded once,
    /// so the same bits alone, on any grid and on any thread count (every
    /// rank calls this together).
    ///
    /// [`ExactSum`]: crate::exact::ExactSum
    pub(super) fn particle_sums(&self, k: usize, f: impl Fn(usize, usize) -> f64 + Sync) -> Vec<f64> {
        let n = self.particles.len();
        let sums = (0..k)
            .map(|c| crate::exact::exact_sum_by(n, CHUNK, |i| f(c, i)))
            .collect();
        self.reduce_exactly(sums, Vec::new(), Vec::new()).0
    }

    /// The largest of `v` over every rank (alone: `v`).
    pub(super) fn max_over_ranks(&self, v: f64) -> f64 {
        match &self.dist {
            Some(d) => d.max(&[v])[0],
            None => v,
        }
    }

    /// Call `f` on rank 0 with the whole run's state, as the serial run
    /// holds it: every rank's particles gathered in the serial order with
    /// the fluid at them and their deposition weights, every contact's
    /// history, the contact counts summed and the largest overlap. Alone,
    /// `f` sees the state as it is. Every rank calls this together and
    /// sends its part to rank 0; the others get `None`.
    pub fn global<R>(&mut self, f: impl FnOnce(&mut Simulation) -> Result<R>) -> Result<Option<R>> {
        // The whole gas and coupling, for what rank 0 reads of them.
        self.assemble_fluid(super::fluid_blocks::Assembled::OnRoot)?;
        self.assemble_coupling(super::fluid_blocks::Assembled::OnRoot)?;
        let Some(d) = &self.dist else {
            return f(self).map(Some);
        };
        // Particle records: id, key, then x, u, ω, d, uf and the weight.
        let p = &self.particles;
        let s = &self.scratch;
        let n = p.len();
        const W: usize = 3 + PARTICLE_VALUES + 4;
        let mut rec = Vec::with_capacity(n * W);
        for i in 0..n {
            rec.extend([p.id[i], d.key_cell[i], d.key_place[i]]);
            for c in 0..3 {
                rec.push(p.x[c][i].to_bits());
            }
            for c in 0..3 {
                rec.push(p.u[c][i].to_bits());
            }
            for c in 0..3 {
                rec.push(p.w[c][i].to_bits());
            }
            rec.push(p.d[i].to_bits());
            for c in 0..3 {
                rec.push(s.uf[c][i].to_bits());
            }
            rec.push(s.weight[i].to_bits());
        }
        let recs = d.cart.gather(&rec).concat();
        // Contacts: the pair's ids and its history, from every rank that
        // holds it (the same values); the counts and the largest overlap.
        let (hl, mut hist, stats) = match &self.collider {
            Some(c) => {
                let mut h = Vec::new();
                for ((a, b), v) in &c.history {
                    h.extend([*a, *b]);
                    h.extend(v.iter().map(|x| x.to_bits()));
                }
                (c.history_len, h, [c.n_contacts as f64, c.max_overlap])
            }
            None => (0, Vec::new(), [0.0; 2]),
        };
        hist = d.cart.gather(&hist).concat();
        let counts = d.cart.gather(&stats);
        if d.cart.rank != 0 {
            return Ok(None);
        }
        let mut order: Vec<&[u64]> = recs.chunks_exact(W).collect();
        order.sort_unstable_by_key(|r| (r[1], r[2]));
        let total = order.len();
        let v = |r: &[u64], k: usize| f64::from_bits(r[3 + k]);
        let col = |k: usize| order.iter().map(|r| v(r, k)).collect::<Vec<f64>>();
        let mut whole = Particles {
            id: order.iter().map(|r| r[0]).collect(),
            x: [col(0), col(1), col(2)],
            u: [col(3), col(4), col(5)],
            w: [col(6), col(7), col(8)],
            d: col(9),
            reorders: self.particles.reorders,
            ..Default::default()
        };
        let mut uf = [col(10), col(11), col(12)];
        let mut weight = col(13);
        let mut contacts = HashMap::new();
        if hl > 0 {
            for r in hist.chunks_exact(2 + hl) {
                contacts.insert(
                    (r[0], r[1]),
                    r[2..].iter().map(|&b| f64::from_bits(b)).collect::<Vec<f64>>(),
                );
            }
        }
        debug_assert_eq!(total, whole.len());
        // Swap the whole state in, call, swap back.
        std::mem::swap(&mut self.particles, &mut whole);
        std::mem::swap(&mut self.scratch.uf, &mut uf);
        std::mem::swap(&mut self.scratch.weight, &mut weight);
        let mut kept = None;
        if let Some(c) = &mut self.collider {
            kept = Some((c.n_contacts, c.max_overlap));
            c.n_contacts = counts.iter().map(|r| r[0] as usize).sum();
            c.max_overlap = counts.iter().map(|r| r[1]).fold(0.0, f64::max);
            std::mem::swap(&mut c.history, &mut contacts);
        }
        let r = f(self);
        std::mem::swap(&mut self.particles, &mut whole);
        std::mem::swap(&mut self.scratch.uf, &mut uf);
        std::mem::swap(&mut self.scratch.weight, &mut weight);
        if let (Some(c), Some((nc, mo))) = (&mut self.collider, kept) {
            (c.n_contacts, c.max_overlap) = (nc, mo);
            std::mem::swap(&mut c.history, &mut contacts);
        }
        r.map(Some)
    }

    /// Rank 0's `bytes` on every rank (alone: `bytes`; every rank calls
    /// this together).
    pub fn from_root(&self, bytes: &[u8]) -> Vec<u8> {
        let Some(d) = &self.dist else {
            return bytes.to_vec();
        };
        let mut words = vec![bytes.len() as u64];
        words.extend(bytes.chunks(8).map(|c| {
            let mut w = [0u8; 8];
            w[..c.len()].copy_from_slice(c);
            u64::from_le_bytes(w)
        }));
        let root = d.cart.all_gather(&words).swap_remove(0);
        let len = root.first().map_or(0, |&n| n as usize);
        let mut out: Vec<u8> = root.iter().skip(1).flat_map(|w| w.to_le_bytes()).collect();
        out.truncate(len);
        out
    }

    /// The run directory the ranks of a distributed run write their
    /// snapshots into, every step they are due (none: no snapshots, as for
    /// a run without outputs).
    pub fn write_snapshots_into(&mut self, dir: &std::path::Path) {
        if let Some(d) = self.dist.as_mut() {
            d.snapshot_dir = Some(dir.to_path_buf());
        }
    }

    /// Whether any rank says `flag` (alone: `flag`).
    pub fn any_rank(&self, flag: bool) -> bool {
        match &self.dist {
            Some(d) => d.cart.all_gather(&[u64::from(flag)]).iter().any(|r| r[0] != 0),
            None => flag,
        }
    }
}
