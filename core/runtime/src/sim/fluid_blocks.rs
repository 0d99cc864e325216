//! The gas on the ranks' blocks: in a distributed run, a fluid model that
//! takes a block (a setup whose domain has ghost layers) and whose state
//! is a [`CellState`] advances only its rank's block. The coupling stays
//! on the blocks with it: each rank deposits its block's αp and momentum,
//! forms its block's αf and exchange source and fills their ghosts from
//! the neighbouring blocks, which its fluid step and its particles'
//! stencils read. The particles take the fluid from the block's ghosted
//! fields, when they hold every rank's stencils. The block's fields and
//! coupling are assembled from every rank's only when something reads the
//! whole box (outputs, monitors, statistics, checkpoints, the gas's local
//! response, a particle beyond the ghosts, the αf guard's rare
//! redistribution) — and, for a checkpoint, the gas gathers its state to
//! rank 0 as the whole box's cell state, the state the same model saves on
//! one process. A fluid model that refuses a block, or whose state is not
//! a cell state, advances the whole box on every rank, as before (rank 0
//! says why).

use mesoflow_abi::{encode_cells, CellState, GhostedV1};

use send_wrapper::SendWrapper;

use super::distributed::Distributed;
use super::*;
use crate::interp::BlockSamples;
use crate::parallel::{Cart, GhostedField};

/// A rank's gas on its block.
pub struct FluidOnBlock {
    /// The block's ghosted layout (the decomposition's halo).
    layout: GhostedV1,
    /// The whole box's cell behind each stored cell of the block (ghosts:
    /// their periodic images).
    image: Vec<usize>,
    /// The whole box's cell of each interior cell of the block, in order.
    interior: Vec<usize>,
    /// The fields assembled from the blocks: velocity, momentum, pressure
    /// gradient and viscous stress, 3 components each (empty as the model
    /// leaves them).
    fields: [Vec<f64>; 12],
    /// The coupling on the block (two-way; empty otherwise): αf at the
    /// step's start and at its end (which the particles' stencils read) and
    /// the exchange source, with ghosts: the fluid step's inputs.
    inputs: [Vec<f64>; 5],
    /// The block's filtered αp, its interior (x fastest), for the whole
    /// box's when assembled.
    alpha_p: Vec<f64>,
    /// Where `fields` hold the model's current fields: the same on every
    /// rank, so that every rank takes the same collective steps.
    assembled: Assembled,
    /// Where the simulation's whole-box coupling arrays (αf, αf at the
    /// step's start, the deposit: [`Coupling`]) hold the block's current
    /// ones; elsewhere they are empty.
    coupling_at: Assembled,
    /// Where the block's samples sit in the whole box.
    samples: BlockSamples,
    /// This is rank 0.
    root: bool,
    /// Counts since the setup: the block's fields assembled whole, and the
    /// particles' interpolations from the block and from the whole box.
    pub counts: BlockCounts,
}

/// Where the fields assembled from the blocks are the model's current
/// ones.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Assembled {
    /// Nowhere: the model's fields have changed since.
    Nowhere,
    /// On rank 0 (for what it writes); the other ranks hold none.
    OnRoot,
    /// On every rank.
    Everywhere,
}

/// What the gas on a rank's block did, counted since the setup.
#[derive(Clone, Copy, Debug, Default)]
pub struct BlockCounts {
    /// The block's fields assembled into the whole box's.
    pub assemblies: u64,
    /// The block's coupling (αf, αp, the exchange source) assembled into
    /// the whole box's.
    pub coupling_assemblies: u64,
    /// The fluid at the particles interpolated from the block's ghosted
    /// fields.
    pub on_block: u64,
    /// The same from the assembled whole box's (a particle's stencil
    /// beyond the ghosts on some rank).
    pub whole: u64,
}

impl FluidOnBlock {
    fn new(cart: &Cart<'_>) -> FluidOnBlock {
        let b = cart.block;
        let n = cart.decomp.global;
        let layout = GhostedV1 {
            cells: b.cells,
            halo: cart.decomp.limits.halo,
        };
        let h = layout.halo as isize;
        let wrap = |v: isize, d: usize| (v + b.offset[d] as isize).rem_euclid(n[d] as isize) as usize;
        let mut image = Vec::with_capacity(layout.len());
        for k in -h..b.cells[2] as isize + h {
            for j in -h..b.cells[1] as isize + h {
                for i in -h..b.cells[0] as isize + h {
                    image.push(wrap(i, 0) + n[0] * (wrap(j, 1) + n[1] * wrap(k, 2)));
                }
            }
        }
        let mut interior = Vec::with_capacity(b.len());
        for k in 0..b.cells[2] as isize {
            for j in 0..b.cells[1] as isize {
                for i in 0..b.cells[0] as isize {
                    interior.push(image[layout.at(i, j, k)]);
                }
            }
        }
        FluidOnBlock {
            layout,
            image,
            interior,
            fields: Default::default(),
            inputs: Default::default(),
            alpha_p: Vec::new(),
            assembled: Assembled::Nowhere,
            coupling_at: Assembled::Nowhere,
            root: cart.rank == 0,
            samples: BlockSamples::new(n, b.offset, b.cells, layout.halo),
            counts: BlockCounts::default(),
        }
    }

    /// Where the particles' stencils read from: the block's samples and
    /// its αf with ghosts (empty in one-way coupling).
    pub fn stencil_inputs(&self) -> (&BlockSamples, &[f64]) {
        (&self.samples, &self.inputs[1])
    }

    /// The block's ghosted layout.
    pub fn layout(&self) -> &GhostedV1 {
        &self.layout
    }

    /// The block's αp and αf after the last projection, its interior
    /// cells (x fastest; empty in one-way coupling).
    pub fn alpha_part(&self) -> [Vec<f64>; 2] {
        if self.inputs[1].is_empty() {
            return Default::default();
        }
        [self.alpha_p.clone(), self.layout.interior_of(&self.inputs[1])]
    }

    /// The block's αp, αf and αf at the step's start, its interior cells
    /// (x fastest; empty in one-way coupling): its coupling for a
    /// checkpoint.
    pub fn coupling_parts(&self) -> [Vec<f64>; 3] {
        if self.inputs[1].is_empty() {
            return Default::default();
        }
        [
            self.alpha_p.clone(),
            self.layout.interior_of(&self.inputs[1]),
            self.layout.interior_of(&self.inputs[0]),
        ]
    }

    /// The block's αp after the last projection, its interior cells (x
    /// fastest; empty in one-way coupling).
    pub fn alpha_p(&self) -> &[f64] {
        &self.alpha_p
    }

    /// The block's αf with ghosts, after the last projection (empty in
    /// one-way coupling).
    pub fn alpha_f(&self) -> &[f64] {
        &self.inputs[1]
    }

    /// The block's coupling from the whole box's (the same on every rank):
    /// αf and the 4 deposited fields `dep` (αp, then the exchange
    /// source); αf at the step's start from `prev`, or, without it, the
    /// block's αf so far. Empty arrays (one-way coupling) leave it empty.
    fn coupling_from_whole(&mut self, prev: Option<&[f64]>, alpha_f: &[f64], dep: &[f64]) {
        let mut inputs = std::mem::take(&mut self.inputs);
        match prev {
            Some(p) => self.ghosted(p, &mut inputs[0]),
            None => inputs.swap(0, 1),
        }
        self.ghosted(alpha_f, &mut inputs[1]);
        let nc = dep.len() / 4;
        for c in 0..3 {
            let from = if nc == 0 {
                &[][..]
            } else {
                &dep[(1 + c) * nc..(2 + c) * nc]
            };
            self.ghosted(from, &mut inputs[2 + c]);
        }
        self.inputs = inputs;
        self.alpha_p.clear();
        if nc > 0 {
            self.alpha_p.extend(self.interior.iter().map(|&g| dep[g]));
        }
    }

    /// The projection on the block from its filtered deposit `block` (4
    /// interior fields: αp and the momentum, x fastest), where no cell of
    /// any rank's needs the αf guard: αf = 1 − αp and the exchange source
    /// `ratio` × the momentum, cell by cell as the whole box forms them,
    /// their ghosts then filled from the neighbouring blocks (every rank
    /// calls this together). The αf so far becomes the step's start's.
    fn project(&mut self, cart: &Cart<'_>, block: &[f64], ratio: f64) {
        let nb = self.interior.len();
        let len = self.layout.len();
        self.inputs.swap(0, 1);
        for v in &mut self.inputs[1..] {
            v.resize(len, 0.0);
        }
        self.alpha_p.clear();
        self.alpha_p.extend_from_slice(&block[..nb]);
        let [nx, ny, nz] = self.layout.cells;
        let [_, af, e0, e1, e2] = &mut self.inputs;
        for k in 0..nz {
            for j in 0..ny {
                let at = self.layout.at(0, j as isize, k as isize);
                let r = nx * (j + ny * k);
                for (a, p) in af[at..at + nx].iter_mut().zip(&block[r..r + nx]) {
                    *a = 1.0 - p;
                }
                for (c, e) in [&mut *e0, &mut *e1, &mut *e2].into_iter().enumerate() {
                    let m = &block[(1 + c) * nb + r..][..nx];
                    for (e, m) in e[at..at + nx].iter_mut().zip(m) {
                        *e = m * ratio;
                    }
                }
            }
        }
        for v in &mut self.inputs[1..] {
            self.layout.exchange(cart, v);
        }
    }

    /// Every component of the model's block fields `f` empty or one value
    /// per stored cell of the ghosted block.
    pub fn check_block_fields(&self, f: &FluidFieldsV1<'_>) -> Result<()> {
        for v in [f.velocity, f.momentum, f.grad_p, f.div_sigma] {
            if let Some(a) = v
                .slices()
                .iter()
                .find(|a| !a.is_empty() && a.len() != self.layout.len())
            {
                bail!(
                    "a field of the fluid model on this rank's block has {} values; its ghosted block has {}",
                    a.len(),
                    self.layout.len()
                );
            }
        }
        Ok(())
    }

    /// The first non-finite value of the components `v` of the block's
    /// ghosted fields, in the whole box's order over every rank's blocks
    /// (component, whole box's cell, value): every rank calls this
    /// together and gets the same answer.
    pub fn first_non_finite(&self, cart: &Cart<'_>, v: [&[f64]; 3]) -> Option<(usize, usize, f64)> {
        // The interior's x rows in place, in the block's (and so the whole
        // box's) order.
        let [nx, ny, nz] = self.layout.cells;
        let own = v.iter().enumerate().find_map(|(c, a)| {
            if a.is_empty() {
                return None;
            }
            (0..ny * nz)
                .into_par_iter()
                .find_first(|&r| {
                    let at = self.layout.at(0, (r % ny) as isize, (r / ny) as isize);
                    a[at..at + nx].iter().any(|x| !x.is_finite())
                })
                .and_then(|r| {
                    let at = self.layout.at(0, (r % ny) as isize, (r / ny) as isize);
                    let i = a[at..at + nx].iter().position(|x| !x.is_finite())?;
                    Some([c as u64, self.interior[r * nx + i] as u64, a[at + i].to_bits()])
                })
        });
        // The first over the ranks: the lowest component, then cell.
        cart.all_gather(&own.unwrap_or([u64::MAX; 3]))
            .into_iter()
            .map(|r| [r[0], r[1], r[2]])
            .filter(|r| r[0] != u64::MAX)
            .min_by_key(|r| (r[0], r[1]))
            .map(|r| (r[0] as usize, r[1] as usize, f64::from_bits(r[2])))
    }

    /// The block's ghosted copy of the whole box's `whole` into `out`
    /// (empty stays empty).
    fn ghosted(&self, whole: &[f64], out: &mut Vec<f64>) {
        out.clear();
        if !whole.is_empty() {
            out.extend(self.image.iter().map(|&g| whole[g]));
        }
    }

    /// The whole box's fields, assembled `to` every rank or rank 0 from
    /// each rank's block of `f`.
    fn assemble(&mut self, cart: &Cart<'_>, f: &FluidFieldsV1<'_>, to: Assembled) -> Result<()> {
        self.check_block_fields(f)?;
        let parts = [f.velocity, f.momentum, f.grad_p, f.div_sigma];
        for (k, v) in parts.iter().enumerate() {
            for (c, a) in v.slices().iter().enumerate() {
                // Whether a component is empty is the model's, the same on
                // every rank.
                if a.is_empty() {
                    self.fields[3 * k + c].clear();
                    continue;
                }
                let own = self.layout.interior_of(a);
                self.fields[3 * k + c] = match to {
                    Assembled::OnRoot => cart.assemble_on_root(&own).unwrap_or_default(),
                    _ => cart.assemble(&own),
                };
            }
        }
        self.assembled = to;
        self.counts.assemblies += 1;
        Ok(())
    }

    /// The assembled fields, as the model's are read.
    pub fn fields(&self) -> FluidFieldsV1<'_> {
        let v = |k: usize| Vec3Ref::new(&self.fields[3 * k], &self.fields[3 * k + 1], &self.fields[3 * k + 2]);
        FluidFieldsV1 {
            velocity: v(0),
            momentum: v(1),
            grad_p: v(2),
            div_sigma: v(3),
        }
    }
}

/// The gas on this rank's block of `dist`, if it is there.
pub(super) fn on_block(dist: &Option<SendWrapper<Distributed>>) -> Option<&FluidOnBlock> {
    dist.as_ref().and_then(|d| d.fluid_block.as_ref())
}

/// The fluid's fields: on this rank's block of `dist`, those assembled
/// from the blocks (an error if the block's have changed since:
/// [`Simulation::assemble_fluid`] comes first); otherwise `fluid`'s own,
/// checked against the `n` cells of the mesh.
pub(super) fn fields_of<'a>(
    fluid: &'a FluidV2Box,
    dist: &'a Option<SendWrapper<Distributed>>,
    n: usize,
    model: &str,
) -> Result<FluidFieldsV1<'a>> {
    match on_block(dist) {
        Some(on) if on.assembled == Assembled::Nowhere || (on.assembled == Assembled::OnRoot && !on.root) => bail!(
            "the fluid's whole fields were read before they were assembled from the ranks' blocks (a defect of the runtime)"
        ),
        Some(on) => Ok(on.fields()),
        None => super::forces::validated_fields(fluid, n, model),
    }
}

/// The fluid step of `fluid` on this rank's block of `dist`, its inputs
/// the block's coupling with its ghosts (its fields assembled when read
/// whole). `step`'s arrays are not read: empty.
pub(super) fn advance_on_block(
    fluid: &mut FluidV2Box,
    dist: &mut Option<SendWrapper<Distributed>>,
    step: &FluidStepV1<'_>,
) -> Result<FluidReportV1> {
    let Some(on) = dist.as_mut().and_then(|d| d.fluid_block.as_mut()) else {
        bail!("no block to advance the fluid on")
    };
    let [a0, a1, e0, e1, e2] = &on.inputs;
    let local = FluidStepV1 {
        alpha_f_old: a0.as_slice().into(),
        alpha_f_new: a1.as_slice().into(),
        exchange: Vec3Ref::new(e0, e1, e2),
        ..*step
    };
    let report = rerr(fluid.advance(local), "stage fluid");
    on.assembled = Assembled::Nowhere;
    report
}

/// Whether what is assembled `at` serves what is wanted `to`.
fn holds(at: Assembled, to: Assembled) -> bool {
    match to {
        Assembled::Nowhere => true,
        Assembled::OnRoot => at != Assembled::Nowhere,
        Assembled::Everywhere => at == Assembled::Everywhere,
    }
}

/// The case's gas built for a rank's block at the setup, before the
/// particles are distributed.
pub struct BlockGas {
    /// The host it was built with (the exchanges' counts).
    pub host: HostV2,
    /// A checkpoint's cell state for it, kept until its block's part is
    /// taken.
    pub restored: Option<Vec<u8>>,
    /// `restored` is already the block's part (read by block), not the
    /// whole box's.
    pub restored_of_block: bool,
}

/// The case's fluid built for `cart`'s block (its domain with the
/// decomposition's ghost layers) with `host`, if every rank's takes a
/// block and saves a cell state, which the runtime can assemble and split;
/// none on every rank otherwise (rank 0 says why: the gas then advances
/// whole on every rank). Every rank calls this together.
pub(super) fn build_on_block(
    case: &Case,
    registry: &Registry,
    cart: &'static Cart<'static>,
    host: HostV2,
) -> Result<Option<FluidV2Box>> {
    let t = &case.fluid;
    let setup = super::distributed::block_setup(case, t, cart, host, cart.decomp.limits.halo);
    let made = match registry.new_fluid(&t.model, &setup) {
        Ok((f, _)) => match f.save_state() {
            RResult::ROk(state) if CellState::is_cell_state(&state) => Ok(f),
            _ => Err("its state is not a cell state, which the runtime could assemble from blocks".to_string()),
        },
        // An error in the case's keys is the case's (the same on every
        // rank), not a refusal of the block.
        Err(CreateError::Plugin { error, .. }) if error.key.is_none() => Err(error.message.to_string()),
        Err(e) => return Err(super::setup::creation_error(case, t, e)),
    };
    let instead = format!("the fluid '{}' advances the whole box on every rank", t.model);
    Ok(super::distributed::agreed_on_blocks(cart, made, &instead))
}

/// The block `on`'s part of the whole box's cell state `state` of fluid
/// `model`, encoded as its state.
fn block_state(on: &FluidOnBlock, state: &[u8], model: &str, cart: &Cart<'_>) -> Result<Vec<u8>> {
    let (header, arrays) = CellState::parse(state).map_err(|e| anyhow!("restart: fluid: its state: {e}"))?;
    let total = cart.decomp.global.iter().product::<usize>();
    if let Some(a) = arrays.iter().find(|a| a.len() != 8 * total) {
        bail!(
            "restart: fluid '{model}': an array of its state has {} values, not one per cell ({total})",
            a.len() / 8
        );
    }
    let parts: Vec<Vec<f64>> = arrays
        .iter()
        .map(|a| {
            on.interior
                .iter()
                .map(|&g| mesoflow_abi::cell_state::value_at(a, g))
                .collect()
        })
        .collect();
    let views: Vec<&[f64]> = parts.iter().map(|v| v.as_slice()).collect();
    Ok(encode_cells(header, &views))
}

impl Simulation {
    /// The gas on this rank's block, once the particles are distributed
    /// (`distribute`): the block's coupling from the whole box's, then
    /// the block's state from a checkpoint's whole one, or the initial
    /// state's projection and body force formed on the blocks (what `new`
    /// forms for the whole gas; the forces and Δt follow).
    pub(super) fn settle_gas_on_block(&mut self, cart: &'static Cart<'static>, gas: BlockGas) -> Result<()> {
        let mut on = FluidOnBlock::new(cart);
        let c = &self.coupling;
        on.coupling_from_whole(Some(&c.alpha_f_prev), &c.alpha_f, &c.dep);
        on.coupling_at = Assembled::Everywhere;
        let Some(d) = self.dist.as_mut() else {
            bail!("the gas on blocks without ranks (a defect of the runtime)")
        };
        let on = d.fluid_block.insert(on);
        if let Some(state) = gas.restored {
            let part = match gas.restored_of_block {
                true => state,
                false => block_state(on, &state, &self.case.fluid.model, cart)?,
            };
            return rerr(
                self.fluid.restore_state(part.as_slice().into()),
                "restart: fluid: its state on this rank's block",
            );
        }
        if self.coupling.two_way {
            self.project()?;
            // αf at the first step's start: the initial αf.
            if let Some(on) = self.dist.as_mut().and_then(|d| d.fluid_block.as_mut()) {
                let [start, now, ..] = &mut on.inputs;
                start.clone_from(now);
            }
            self.initial_body_force()?;
        }
        Ok(())
    }

    /// With the gas on the ranks' blocks: for each component of its
    /// momentum (its velocity if it has none), the whole box's sum in the
    /// serial order ([`det_sum`]) and its largest magnitude, formed on rank
    /// 0 one assembled component at a time and shared (every rank calls
    /// this together); none inside if the gas has neither. None: the gas
    /// is not on blocks.
    pub(super) fn momentum_sums_on_blocks(&self) -> Result<Option<Option<[[f64; 2]; 3]>>> {
        let (Some(d), Some(on)) = (self.dist.as_ref(), self.fluid_block()) else {
            return Ok(None);
        };
        let cart = d.cart();
        let f = rerr(self.fluid.fields(), "fluid")?;
        on.check_block_fields(&f)?;
        let m = if f.momentum.is_empty() { f.velocity } else { f.momentum };
        if m.is_empty() {
            return Ok(Some(None));
        }
        let mut sums = [[0.0; 2]; 3];
        // (Whether a component is empty is the model's, the same on every
        // rank.)
        for (c, v) in m.slices().iter().enumerate().filter(|(_, v)| !v.is_empty()) {
            let own = on.layout.interior_of(v);
            let at_root = cart
                .assemble_on_root(&own)
                .map(|w| [det_sum(&w), w.iter().fold(0.0f64, |a, v| a.max(v.abs()))])
                .unwrap_or_default();
            sums[c] = cart.all_gather(&at_root)[0][..2].try_into().unwrap_or_default();
        }
        Ok(Some(Some(sums)))
    }

    /// The gas on this rank's block, if it is there.
    pub(super) fn fluid_block(&self) -> Option<&FluidOnBlock> {
        on_block(&self.dist)
    }

    /// What the gas on this rank's block did (none: the gas is whole).
    pub fn fluid_block_counts(&self) -> Option<BlockCounts> {
        self.fluid_block().map(|on| on.counts)
    }

    /// With the gas on the ranks' blocks, assemble the whole box's fields
    /// from them `to` every rank or to rank 0, unless they are there
    /// already (every rank calls this together); nothing otherwise.
    pub(super) fn assemble_fluid(&mut self, to: Assembled) -> Result<()> {
        let Some(d) = self.dist.as_mut() else {
            return Ok(());
        };
        let cart = d.cart();
        let Some(on) = d.fluid_block.as_mut() else {
            return Ok(());
        };
        if !holds(on.assembled, to) {
            on.assemble(cart, &rerr(self.fluid.fields(), "fluid")?, to)?;
        }
        Ok(())
    }

    /// With the gas on the ranks' blocks in two-way coupling, assemble the
    /// whole box's coupling arrays (αf, αf at the step's start, the
    /// deposit's αp and exchange source) from the blocks' `to` every rank
    /// or to rank 0, unless they are there already (every rank calls this
    /// together); nothing otherwise.
    pub(super) fn assemble_coupling(&mut self, to: Assembled) -> Result<()> {
        if !self.coupling.two_way {
            return Ok(());
        }
        let Some(d) = self.dist.as_mut() else {
            return Ok(());
        };
        let cart = d.cart();
        let Some(on) = d.fluid_block.as_mut() else {
            return Ok(());
        };
        if holds(on.coupling_at, to) {
            return Ok(());
        }
        let whole = |part: &[f64]| match to {
            Assembled::OnRoot => cart.assemble_on_root(part).unwrap_or_default(),
            _ => cart.assemble(part),
        };
        let c = &mut self.coupling;
        let [a0, a1, e0, e1, e2] = &on.inputs;
        c.alpha_f_prev = whole(&on.layout.interior_of(a0));
        c.alpha_f = whole(&on.layout.interior_of(a1));
        c.dep = whole(&on.alpha_p);
        for e in [e0, e1, e2] {
            let part = whole(&on.layout.interior_of(e));
            c.dep.extend_from_slice(&part);
        }
        on.coupling_at = to;
        on.counts.coupling_assemblies += 1;
        Ok(())
    }

    /// The projection with the gas on this rank's block, from its deposit
    /// `block` (4 interior fields: αp and the momentum), `filtered` on the
    /// block if the filter runs there: αf, its guard and the exchange
    /// source `ratio` × the momentum on the block, the whole box's
    /// coupling arrays then emptied (every rank calls this together). The
    /// smallest αf before the guard and the cells it raised are the whole
    /// box's, reduced over the ranks. Two cases take the whole box: a
    /// filter that runs on the whole box, and the guard acting on any rank
    /// (it moves volume between every cell of the box, in the whole box's
    /// order). Then the deposit is assembled on every rank, αf formed
    /// there as one process forms it, and the block takes its part.
    pub(super) fn project_on_block(&mut self, block: Vec<f64>, filtered: bool, ratio: f64) -> Result<()> {
        let amin = self.case.spec.coupling.alpha_f_min;
        let whole_filter = !filtered && self.filter.is_some();
        let Some(d) = self.dist.as_mut() else {
            bail!("no block to project on")
        };
        let cart = d.cart();
        let Some(on) = d.fluid_block.as_mut() else {
            bail!("no block to project on")
        };
        let nb = on.interior.len();
        let on_block = !whole_filter && {
            let mut seen = f64::INFINITY;
            let mut guarded = 0u64;
            for ap in &block[..nb] {
                let v = 1.0 - ap;
                seen = seen.min(v);
                guarded += u64::from(v < amin);
            }
            let all = cart.all_gather(&[guarded, seen.to_bits()]);
            let c = &mut self.coupling;
            c.guarded = all.iter().map(|r| r[0] as usize).sum();
            c.alpha_f_min_seen = all.iter().map(|r| f64::from_bits(r[1])).fold(f64::INFINITY, f64::min);
            c.guarded == 0
        };
        if on_block {
            on.project(cart, &block, ratio);
        } else {
            let nc = self.mesh.n_cells();
            self.coupling.dep = super::distributed::assemble_fields(cart, &block);
            drop(block);
            if whole_filter {
                self.filter_whole_deposit()?;
            }
            self.coupling.alpha_f = vec![0.0; nc];
            self.fluid_fraction(ratio)?;
            let c = &self.coupling;
            if let Some(on) = self.dist.as_mut().and_then(|d| d.fluid_block.as_mut()) {
                on.coupling_from_whole(None, &c.alpha_f, &c.dep);
            }
        }
        let c = &mut self.coupling;
        for v in [&mut c.alpha_f, &mut c.alpha_f_prev, &mut c.dep] {
            *v = Vec::new();
        }
        if let Some(on) = self.dist.as_mut().and_then(|d| d.fluid_block.as_mut()) {
            on.coupling_at = Assembled::Nowhere;
        }
        Ok(())
    }
}
