//! The coupled time step.
//!
//! [`Simulation::step`] is the whole algorithm, one named, timed stage per
//! line:
//!
//! ```text
//! for each particle sub-step and integrator stage:
//!     interpolate   fluid → particles: u_f, αf, ∇p*, ∇·σ at x_p (trilinear, staggered-aware;
//!                   for the first stage, done at the end of the previous step)
//!     forces        drag law (batched) → β, rest; 𝒜 = β (u_f − u_p) + rest + (−∇p* + ∇·σ)/ρp
//!     collide       contacts over the sub-step (the model integrates each pair)
//!     advance       particle velocities and positions; periodic wrap
//! finish            the exchange Ã of each particle; sort by cell
//! project           particles → mesh: deposit αp and αp Ã (trilinear), filter, αf = 1 − αp
//! body force        the mean pressure gradient G in ∇p*
//! fluid             advance the fluid solver with the exchange −(ρp/ρf) αp Ã
//! interpolate       the new fluid at the particles' final positions (what statistics,
//!                   outputs and the next step's first stage see)
//! sample            statistics, monitors, snapshots
//! ```
//!
//! ## Exact momentum exchange
//!
//! The fluid receives exactly what the particles received: for each
//! particle, Ã⁽ⁱ⁾ = (u⁽ⁱ⁾ₙ₊₁ − u⁽ⁱ⁾ₙ)/Δt − g, the mean fluid force over the
//! step as the integrator actually applied it (drag, pressure and viscous
//! stress, whatever the integrator). Deposition and filter conserve
//! Σ Vp Ã, and the fluid's own terms telescope, so the mixture momentum
//! changes only by gravity and the mean pressure gradient:
//! d/dt [ρf Σ αf uf V + ρp Σ Vp up] = V (ρmix g − G).
//!
//! ## Mean pressure gradient (`[coupling] body_force`)
//!
//! * `mixture` — G = ρmix g with ρmix = ρp⟨αp⟩ + ρf⟨αf⟩: the mixture does
//!   not accelerate.
//! * `fluid` — the mean fluid momentum is held at zero (the fluid solver
//!   removes its mean after each step and reports the equivalent G).
//!
//! The fluid feels −G/ρf, the particles −G/ρp (the G of the previous step;
//! before the first, ρmix g with `mixture`).
//!
//! Particle integrators (`[particles] integrator`):
//!
//! * `exponential` — with a = β (u_f − u) + b held at its start-of-step
//!   value, the exact solution over Δt is
//!   u₁ = u₀ + a₀ Δt φ₁(βΔt), x₁ = x₀ + u₀ Δt + a₀ Δt² φ₂(βΔt) with
//!   φ₁(z) = (1 − e^(−z))/z, φ₂(z) = (z − 1 + e^(−z))/z². Exact for linear
//!   drag in a steady uniform fluid at any Δt/τp, and unconditionally stable.
//! * `rk2` — explicit midpoint: forces recomputed at the half step.
//!   Second order; stable for β Δt ≤ 2, which is checked every stage.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use abi_stable::std_types::RResult;
use anyhow::{anyhow, bail, Result};
use mesoflow_abi::{
    CollisionScalesV1, DomainV1, DragInputV1, DragOutputV1, DragV1Box, FieldV1, FilterV1Box, FluidFieldsV1,
    FluidReportV1, FluidStepV1, FluidV2Box, HostV2, MeshV1, ModelSetupV3, PluginError, SnapshotV1, StatisticsV1Box,
    TableV1, Vec3Mut, Vec3Ref,
};
use rayon::prelude::*;

use crate::case::{BodyForce, Case, CaseError, CouplingMode, FluidResponse, FluidSampling, Integrator, ModelTable};
use crate::collide::Collider;
use crate::deposit::deposit;
use crate::interp::{interpolate_many, Stagger};
use crate::loader::{CreateError, Plugin, Registry};
use crate::particles::{det_sum, min_len, view3, Particles, CHUNK};
use crate::spans::Part;

mod advance;
pub mod distributed;
mod exchange;
mod fluid_blocks;
pub use fluid_blocks::BlockCounts;
mod response;
pub use response::{phi3, Response};
pub mod footprint;
mod forces;
mod limits;
mod monitors;
mod observe;
mod setup;
pub use monitors::MonitorValues;
mod snapshot;
pub use snapshot::FieldPart;
mod state;

pub use advance::phi12;
pub(crate) use advance::wrap;
pub use limits::StepRefused;
pub use setup::model_setup;

/// The named stages of a step, in order.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stage {
    /// Fluid → particles.
    Interpolate,
    /// Drag and resolved stresses.
    Forces,
    /// Collisions.
    Collide,
    /// Particle update, wrap, sort.
    Advance,
    /// Particles → mesh.
    Project,
    /// Mean pressure gradient.
    BodyForce,
    /// Fluid solver.
    Fluid,
    /// Monitors and outputs.
    Sample,
}

impl Stage {
    /// All stages in order.
    pub const ALL: [Stage; 8] = [
        Stage::Interpolate,
        Stage::Forces,
        Stage::Collide,
        Stage::Advance,
        Stage::Project,
        Stage::BodyForce,
        Stage::Fluid,
        Stage::Sample,
    ];

    /// The stage's name in outputs.
    pub fn name(self) -> &'static str {
        match self {
            Stage::Interpolate => "interpolate",
            Stage::Forces => "forces",
            Stage::Collide => "collide",
            Stage::Advance => "advance",
            Stage::Project => "project",
            Stage::BodyForce => "body_force",
            Stage::Fluid => "fluid",
            Stage::Sample => "sample",
        }
    }
}

/// Accumulated wall time per stage.
#[derive(Debug, Clone, Default)]
pub struct Timers {
    /// Wall time inside [`Simulation::step`] (the stages and what lies
    /// between them: Δt choice, sub-step count).
    pub stepping: Duration,
    /// Total per stage, indexed like [`Stage::ALL`].
    pub total: [Duration; 8],
    /// Checkpoints written by this process, and their wall time.
    pub checkpoints: u64,
    /// Wall time spent writing them.
    pub checkpoint: Duration,
}

/// Whatever samples the state after each step (outputs, tests).
pub trait Sampler {
    /// Called after every step (and once before the first).
    fn sample(&mut self, sim: &Simulation) -> Result<()>;

    /// In a distributed run, the snapshots the ranks wrote together
    /// after this step, before [`Sampler::sample`] sees it (rank 0's).
    fn snapshots_written(&mut self, _written: crate::output::Written) {}
}

impl Sampler for () {
    fn sample(&mut self, _: &Simulation) -> Result<()> {
        Ok(())
    }
}

/// Per-particle work arrays, rebuilt every stage.
#[derive(Debug, Default)]
struct Scratch {
    uf: [Vec<f64>; 3],
    alpha_f: Vec<f64>,
    /// (−∇p* + ∇·σ)/ρp at the particles.
    stress: [Vec<f64>; 3],
    beta: Vec<f64>,
    rest: [Vec<f64>; 3],
    x0: [Vec<f64>; 3],
    u0: [Vec<f64>; 3],
    /// Velocities at the start of the step (two-way).
    u_start: [Vec<f64>; 3],
    /// Per-particle exchange Ã = Δu/Δt − g of the last step (two-way).
    exch: [Vec<f64>; 3],
    /// Per-particle deposition weight Vp/Vcell.
    weight: Vec<f64>,
    /// (−∇p* + ∇·σ)/ρp when it is the same for every particle (no
    /// pressure or stress field: the mean pressure gradient only).
    stress_uniform: Option<[f64; 3]>,
    /// `uf` holds an interpolated (not all-zero) velocity.
    uf_nonzero: bool,
    /// Collision impulse per unit mass accumulated over the sub-steps.
    fc_imp: [Vec<f64>; 3],
    mass: Vec<f64>,
    inertia: Vec<f64>,
    /// `Particles::reorders` when `mass` was computed.
    mass_at: u64,
}

impl Scratch {
    /// Particle `i`'s fluid force per unit mass along `c` at this stage,
    /// β (u_f − u) + resolved stress + the drag law's rest: what its
    /// exchange counts (no gravity, no contacts).
    #[inline]
    fn fluid_force(&self, u: &[Vec<f64>; 3], c: usize, i: usize) -> f64 {
        let stress = self.stress_uniform.map_or_else(|| self.stress[c][i], |v| v[c]);
        self.beta[i] * (self.uf[c][i] - u[c][i]) + stress + self.rest[c][i]
    }
}

/// The step's clock: where the run is, the step it takes and why, and the
/// motion bound the neighbour list continues from. All of it survives a
/// step and is checkpointed (unlike [`Scratch`], which any step rebuilds).
#[derive(Debug, Clone)]
pub struct Clock {
    /// Current time.
    pub time: f64,
    /// Steps done.
    pub step: u64,
    /// Step size of the last (or next) step.
    pub dt: f64,
    /// Particle sub-steps in the last fluid step.
    pub n_sub: u64,
    /// Particle step of the last fluid step.
    pub dt_sub: f64,
    /// The tightest stability limit at the last step.
    pub limit: Limit,
    /// What chose Δt ("time.dt (fixed)" or the binding limit).
    pub dt_source: String,
    /// The last sub-step's displacement bound and largest speed.
    pub motion: (f64, f64),
    /// Where a fixed step's time grid starts, (n₀, t₀): t = t₀ + (n − n₀) Δt.
    /// (0, 0) unless a restart changed the step (`--new-time-step`).
    pub epoch: (u64, f64),
}

/// The Eulerian side of two-way coupling.
#[derive(Debug, Default)]
pub struct Coupling {
    /// Two-way coupling active.
    pub two_way: bool,
    /// Fluid volume fraction at cell centres, 1 − αp (raised to
    /// `alpha_f_min` where the guard acts), after the last projection.
    pub alpha_f: Vec<f64>,
    /// Fluid volume fraction of the previous step.
    pub alpha_f_prev: Vec<f64>,
    /// The deposited and filtered fields, 4 per cell one after the other:
    /// after a projection the particle volume fraction αp
    /// ([`Coupling::alpha_p`]) and the exchange source −(ρp/ρf) αp Ã
    /// ([`Coupling::exchange`]), transformed in place (no copies).
    dep: Vec<f64>,
    /// Cells raised to `alpha_f_min` at the last projection.
    pub guarded: usize,
    /// Smallest αf before the guard.
    pub alpha_f_min_seen: f64,
    /// Steps in which the guard acted.
    pub guarded_steps: u64,
    /// The mean pressure gradient G of the last fluid step.
    pub g_mean: [f64; 3],
    /// Body acceleration given to the fluid for the next step.
    body: [f64; 3],
    /// `fluid_response = "local"`: the gas's response to the particles
    /// over a step (none: frozen).
    pub response: Option<Response>,
}

thread_local! { pub static PT: std::cell::RefCell<[f64; 6]> = const { std::cell::RefCell::new([0.0; 6]) }; }

impl Coupling {
    /// Filtered particle volume fraction at cell centres (empty in one-way
    /// coupling).
    pub fn alpha_p(&self) -> &[f64] {
        &self.dep[..self.dep.len() / 4]
    }

    /// The exchange source −(ρp/ρf) αp Ã at cell centres, per component.
    pub fn exchange(&self) -> [&[f64]; 3] {
        let nc = self.dep.len() / 4;
        [1, 2, 3].map(|k| &self.dep[k * nc..(k + 1) * nc])
    }
}

/// A model's resolved configuration, as its plugin reports it.
#[derive(Debug, Clone)]
pub struct ModelConfig {
    /// The case section (`fluid`, `drag`, …).
    pub section: String,
    /// The model's name.
    pub model: String,
    /// Its configuration with every default filled in (TOML).
    pub config: String,
}

/// A time-step limit and what sets it.
#[derive(Debug, Clone, PartialEq)]
pub struct Limit {
    /// Largest stable Δt.
    pub dt: f64,
    /// What sets it.
    pub name: String,
}

/// A running simulation: the case, the state and the model instances.
pub struct Simulation {
    /// The case.
    pub case: Case,
    /// The periodic box and the block of it this process holds (with one
    /// process, the whole box: [`Case::domain`]).
    pub domain: DomainV1,
    /// The mesh of the block.
    pub mesh: MeshV1,
    /// The particles.
    pub particles: Particles,
    /// The fluid solver.
    pub fluid: FluidV2Box,
    /// The drag law (none: no drag).
    pub drag: Option<DragV1Box>,
    /// The projection filter (none: trilinear deposition only).
    pub filter: Option<FilterV1Box>,
    /// The statistics model (none: no statistics).
    pub statistics: Option<StatisticsV1Box>,
    /// Snapshots handed to the statistics model so far.
    pub statistics_samples: u64,
    /// Two-way coupling state.
    pub coupling: Coupling,
    /// Collisions (none: particles pass through each other).
    pub collider: Option<Collider>,
    /// Resolved configurations of the models, by case section.
    pub model_configs: Vec<ModelConfig>,
    /// The fluid solver's own monitor names.
    pub fluid_monitor_names: Vec<String>,
    /// Their latest values.
    pub fluid_monitors: Vec<f64>,
    /// Time, step, Δt and what chose it.
    pub clock: Clock,
    /// Stage timers.
    pub timers: Timers,
    /// Runtime services passed to plugins.
    pub host: HostV2,
    integrator: Integrator,
    scratch: Scratch,
    /// Smallest particle diameter (diameters do not change).
    d_min: f64,
    /// This process's part of a distributed run (none: the whole run),
    /// usable only on the thread that started MPI.
    dist: Option<send_wrapper::SendWrapper<distributed::Distributed>>,
    /// The gas built for this rank's block at the setup, until the run is
    /// distributed (`fluid` is then the block's).
    gas_on_block: Option<fluid_blocks::BlockGas>,
    /// A restart's own particles' keys in the serial order
    /// ([`Simulation::restore_part`]), until the run is distributed.
    restored_keys: Option<(Vec<u64>, Vec<u64>)>,
    /// The monitor row's sums, reduced over the ranks where a row is due
    /// ([`Simulation::prepare_monitors`]).
    monitors: Option<MonitorValues>,
}

pub(super) fn rerr<T>(r: RResult<T, PluginError>, what: &str) -> Result<T> {
    match r {
        RResult::ROk(v) => Ok(v),
        RResult::RErr(e) => Err(anyhow!("{what}: {}", e.message)),
    }
}

pub(super) fn zeros3(n: usize) -> [Vec<f64>; 3] {
    [vec![0.0; n], vec![0.0; n], vec![0.0; n]]
}

impl Simulation {
    /// One coupled step. `max_dt` caps the step (to land on the end time).
    pub fn step(&mut self, max_dt: f64, sampler: &mut dyn Sampler) -> Result<()> {
        let t0 = Instant::now();
        let r = self.step_inner(max_dt, sampler);
        self.timers.stepping += t0.elapsed();
        r
    }

    pub(super) fn step_inner(&mut self, max_dt: f64, sampler: &mut dyn Sampler) -> Result<()> {
        let stages = self.integrator.stages();
        // The fluid at the particles is already interpolated for the state
        // the step starts from (at the end of the last step, or by `new`
        // and `restore_checkpoint`).
        self.timed(Stage::Forces, Self::forces)?;
        self.choose_dt(max_dt)?;
        // Particle sub-steps when the collision limit is tighter than Δt.
        self.clock.n_sub = self.substeps()?;
        self.clock.dt_sub = self.clock.dt / self.clock.n_sub as f64;
        self.timed(Stage::Project, Self::response_setup)?;
        for sub in 0..self.clock.n_sub {
            for stage in 0..stages {
                if sub > 0 || stage > 0 {
                    if self.case.spec.particles.fluid_sampling == FluidSampling::SubStep {
                        self.timed(Stage::Interpolate, Self::interpolate)?;
                    }
                    self.timed(Stage::Forces, Self::forces)?;
                    self.check_rk2_stage()?;
                }
                if stage == 0 {
                    // Contacts are integrated over the whole particle step
                    // by the model, from its start: once per sub-step.
                    self.timed(Stage::Collide, Self::collide)?;
                }
                self.timed(Stage::Advance, |s| s.advance(sub as usize, stage))?;
            }
            // The contacts' kicks, after the smooth forces' update.
            self.timed(Stage::Collide, |s| s.kick(sub == 0))?;
        }
        self.timed(Stage::Advance, Self::finish_particles)?;
        self.timed(Stage::Project, Self::project)?;
        self.timed(Stage::BodyForce, Self::body_force)?;
        self.timed(Stage::Fluid, Self::response_before_fluid)?;
        self.timed(Stage::Fluid, Self::fluid_step)?;
        self.timed(Stage::Fluid, Self::response_after_fluid)?;
        // The fluid at the particles for the state at the end of the step
        // (the particles' final positions and order, the new fluid, αf and
        // G): what the statistics and outputs see, and what the next step's
        // first forces stage uses.
        self.timed(Stage::Interpolate, Self::interpolate)?;
        self.clock.step += 1;
        // With a fixed Δt, t = n Δt exactly (no drift from summing), except
        // for a last step shortened to land on the end time.
        self.clock.time = match self.case.dt {
            // (t₀ = 0 adds nothing: the bits of n Δt.)
            Some(dt) if self.clock.dt == dt => self.clock.epoch.1 + (self.clock.step - self.clock.epoch.0) as f64 * dt,
            _ => self.clock.time + self.clock.dt,
        };
        let o = &self.case.spec.output;
        if self.statistics.is_some()
            && self.clock.time >= o.statistics_start * (1.0 - 1e-12)
            && self.clock.step.is_multiple_of(o.statistics_every)
        {
            // Distributed: on rank 0, from the whole state.
            self.timed(Stage::Sample, |s| s.global(Self::sample_statistics).map(|_| ()))?;
            self.statistics_samples += 1;
        }
        if self.dist.is_none() {
            return self.timed(Stage::Sample, |s| sampler.sample(s));
        }
        // Distributed: every rank writes its part of the snapshots due and
        // reduces the sums of a monitor row due; rank 0 writes the row.
        // Nothing is gathered.
        let o = &self.case.spec.output;
        if !crate::output::sampled_at(o, self.clock.step) {
            return Ok(());
        }
        let step = self.clock.step;
        let due = |every: u64| crate::output::Outputs::due(every, step);
        let (fields, particles, monitor) = (due(o.fields_every), due(o.particles_every), due(o.monitor_every));
        let dir = self.dist.as_ref().and_then(|d| d.snapshot_dir.clone());
        if let Some(dir) = dir.filter(|_| fields || particles) {
            let written = self.timed_value(Stage::Sample, |s| {
                crate::output::write_snapshots(s, &dir, fields, particles)
            })?;
            sampler.snapshots_written(written);
        }
        if monitor {
            self.timed(Stage::Sample, Self::prepare_monitors)?;
        }
        match self.is_root() {
            true => self.timed(Stage::Sample, |s| sampler.sample(s)),
            false => Ok(()),
        }
    }

    pub(super) fn timed(&mut self, stage: Stage, f: impl FnOnce(&mut Self) -> Result<()>) -> Result<()> {
        self.timed_value(stage, f)
    }

    pub(super) fn timed_value<R>(&mut self, stage: Stage, f: impl FnOnce(&mut Self) -> Result<R>) -> Result<R> {
        let t0 = Instant::now();
        let r = f(self);
        let i = Stage::ALL.iter().position(|s| *s == stage).unwrap_or(0);
        self.timers.total[i] += t0.elapsed();
        r
    }
}
