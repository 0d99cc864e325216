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
    CollisionScalesV1, DragInputV1, DragOutputV1, DragV1Box, FieldV1, FilterV1Box, FluidFieldsV1, FluidStepV1,
    FluidV1Box, HostV1, MeshV1, ModelSetupV1, PluginError, SnapshotV1, StatisticsV1Box, TableV1, Vec3Mut, Vec3Ref,
};
use rayon::prelude::*;

use crate::case::{BodyForce, Case, CaseError, CouplingMode, Integrator, ModelTable};
use crate::collide::Collider;
use crate::deposit::deposit;
use crate::interp::{interpolate, Stagger};
use crate::loader::{CreateError, Plugin, Registry};
use crate::particles::{det_sum, det_sum_by, view3, Particles, CHUNK};
use crate::spans::Part;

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
    tmp: Vec<f64>,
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
    /// The last sub-step's displacement bound and largest speed.
    motion: (f64, f64),
}

/// The Eulerian side of two-way coupling.
#[derive(Debug, Default)]
pub struct Coupling {
    /// Two-way coupling active.
    pub two_way: bool,
    /// Filtered particle volume fraction at cell centres.
    pub alpha_p: Vec<f64>,
    /// Fluid volume fraction, this step and the previous one.
    pub alpha_f: Vec<f64>,
    /// Fluid volume fraction of the previous step.
    pub alpha_f_prev: Vec<f64>,
    /// Exchange source −(ρp/ρf) αp Ã at cell centres.
    pub exchange: [Vec<f64>; 3],
    /// Deposition buffer (4 fields).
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
    /// The mesh.
    pub mesh: MeshV1,
    /// The particles.
    pub particles: Particles,
    /// The fluid solver.
    pub fluid: FluidV1Box,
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
    /// Particle sub-steps in the last fluid step.
    pub n_sub: u64,
    /// Particle step of the last fluid step.
    pub dt_sub: f64,
    /// Resolved configurations of the models (TOML), by case section.
    pub model_configs: Vec<(String, String, String)>,
    /// The fluid solver's own monitor names.
    pub fluid_monitor_names: Vec<String>,
    /// Their latest values.
    pub fluid_monitors: Vec<f64>,
    /// Current time.
    pub time: f64,
    /// Steps done.
    pub step: u64,
    /// Step size of the last (or next) step.
    pub dt: f64,
    /// The tightest stability limit at the last step.
    pub limit: Limit,
    /// What chose Δt ("time.dt (fixed)" or the binding limit).
    pub dt_source: String,
    /// Stage timers.
    pub timers: Timers,
    /// Runtime services passed to plugins.
    pub host: HostV1,
    integrator: Integrator,
    scratch: Scratch,
    /// Smallest particle diameter (diameters do not change).
    d_min: f64,
}

/// Format a model-creation error with the case file's location.
fn creation_error(case: &Case, table: &ModelTable, e: CreateError) -> anyhow::Error {
    match e {
        CreateError::Unknown(msg) => anyhow!(CaseError(format!(
            "{}: {}.model: {msg}",
            case.locate(&[&table.section, "model"], Part::Value),
            table.section
        ))),
        CreateError::Plugin { plugin, file, error } => plugin_error(case, table, &plugin, &file, &error),
    }
}

fn plugin_error(
    case: &Case,
    table: &ModelTable,
    plugin: &str,
    file: &std::path::Path,
    e: &PluginError,
) -> anyhow::Error {
    let (loc, what) = match e.key.as_ref().into_option() {
        Some(k) => (
            case.locate(
                &[&table.section, k.as_str()],
                // An unknown key is about the key, anything else about its value.
                if e.message.starts_with("unknown field") {
                    Part::Key
                } else {
                    Part::Value
                },
            ),
            format!("{}.{}", table.section, k),
        ),
        None => (case.locate(&[&table.section], Part::Key), table.section.clone()),
    };
    anyhow!(CaseError(format!(
        "{loc}: {what}: {} (model '{}' of plugin '{plugin}', {})",
        e.message,
        table.model,
        file.display()
    )))
}

fn rerr<T>(r: RResult<T, PluginError>, what: &str) -> Result<T> {
    match r {
        RResult::ROk(v) => Ok(v),
        RResult::RErr(e) => Err(anyhow!("{what}: {}", e.message)),
    }
}

/// φ₁(z) = (1 − e^(−z))/z and φ₂(z) = (z − 1 + e^(−z))/z², accurate for
/// all z ≥ 0: a series below 1e-2, where the closed forms cancel.
#[inline]
pub fn phi12(z: f64) -> (f64, f64) {
    if z < 1e-2 {
        phi12_series(z)
    } else {
        phi12_closed(z)
    }
}

#[inline]
fn phi12_series(z: f64) -> (f64, f64) {
    // Truncation error below z⁶/7! ≈ 2e-16 at z = 1e-2.
    let phi1 = 1.0 - z / 2.0 * (1.0 - z / 3.0 * (1.0 - z / 4.0 * (1.0 - z / 5.0 * (1.0 - z / 6.0))));
    let phi2 = 0.5 * (1.0 - z / 3.0 * (1.0 - z / 4.0 * (1.0 - z / 5.0 * (1.0 - z / 6.0 * (1.0 - z / 7.0)))));
    (phi1, phi2)
}

#[inline]
fn phi12_closed(z: f64) -> (f64, f64) {
    let em = (-z).exp_m1(); // e^(−z) − 1, without cancellation
    (-em / z, (z + em) / (z * z))
}

/// The fluid's fields, each component empty or one value per cell.
fn validated_fields<'a>(fluid: &'a FluidV1Box, n: usize, model: &str) -> Result<FluidFieldsV1<'a>> {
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

/// Per-particle deposition weights Vp/Vcell.
fn deposition_weights(d: &[f64], vcell: f64) -> Vec<f64> {
    d.iter()
        .map(|d| std::f64::consts::PI * d * d * d / 6.0 / vcell)
        .collect()
}

/// A position put back into [o, o + l) (one period at most away).
#[inline]
pub(crate) fn wrap(x: f64, o: f64, l: f64) -> f64 {
    if x >= o && x < o + l {
        return x;
    }
    let mut r = o + (x - o).rem_euclid(l);
    // rem_euclid can round up to exactly l.
    if r >= o + l {
        r -= l;
    }
    r
}

/// Three arrays shared by parallel tasks that each own a chunk.
struct SharedMut {
    ptr: [*mut f64; 3],
    len: usize,
}

// SAFETY: tasks access disjoint chunks (see `chunk`).
unsafe impl Sync for SharedMut {}
unsafe impl Send for SharedMut {}

impl SharedMut {
    fn new3(v: &mut [Vec<f64>; 3]) -> SharedMut {
        let len = v[0].len().min(v[1].len()).min(v[2].len());
        let [a, b, c] = v;
        SharedMut {
            ptr: [a.as_mut_ptr(), b.as_mut_ptr(), c.as_mut_ptr()],
            len,
        }
    }

    /// The range `r` of the three arrays (empty if they are shorter).
    ///
    /// # Safety
    /// No two live chunks may overlap.
    #[allow(clippy::mut_from_ref)]
    unsafe fn chunk(&self, r: std::ops::Range<usize>) -> [&mut [f64]; 3] {
        if r.end > self.len {
            return Default::default();
        }
        self.ptr
            .map(|p| unsafe { std::slice::from_raw_parts_mut(p.add(r.start), r.end - r.start) })
    }
}

fn zeros3(n: usize) -> [Vec<f64>; 3] {
    [vec![0.0; n], vec![0.0; n], vec![0.0; n]]
}

impl Simulation {
    /// Build a simulation: create the models through `registry`, place the
    /// particles, evaluate the initial forces and choose Δt.
    pub fn new(case: Case, registry: &Registry, host: HostV1) -> Result<Simulation> {
        fn setup<'a>(case: &Case, t: &'a ModelTable, host: HostV1) -> ModelSetupV1<'a> {
            ModelSetupV1 {
                config: t.config_text.as_str().into(),
                scene: case.scene,
                host,
            }
        }
        let mut model_configs = Vec::new();
        // Create a model through the registry, with errors located in the
        // case, and record its resolved configuration.
        fn make<'r, T>(
            case: &Case,
            t: &ModelTable,
            host: HostV1,
            configs: &mut Vec<(String, String, String)>,
            create: impl FnOnce(&str, &ModelSetupV1<'_>) -> Result<(T, &'r Plugin), CreateError>,
            config: impl FnOnce(&T) -> RResult<abi_stable::std_types::RString, PluginError>,
        ) -> Result<T> {
            let (m, plugin) = create(&t.model, &setup(case, t, host)).map_err(|e| creation_error(case, t, e))?;
            let text = rerr(config(&m), &format!("plugin '{}'", plugin.name))?;
            configs.push((t.section.clone(), t.model.clone(), text.into_string()));
            Ok(m)
        }
        let fluid = make(
            &case,
            &case.fluid,
            host,
            &mut model_configs,
            |n, s| registry.new_fluid(n, s),
            |m| m.config(),
        )?;
        let accepts = rerr(fluid.accepts_exchange(), &format!("fluid model '{}'", case.fluid.model))?;
        if case.spec.coupling.mode == CouplingMode::TwoWay && !accepts {
            bail!(CaseError(format!(
                "{}: coupling.mode: \"two-way\" needs a fluid solver that takes the exchange source; fluid model \"{}\" does not (valid here: \"one-way\")",
                case.locate(&["coupling", "mode"], Part::Value),
                case.fluid.model
            )));
        }
        let drag = match &case.drag {
            Some(t) => Some(make(
                &case,
                t,
                host,
                &mut model_configs,
                |n, s| registry.new_drag(n, s),
                |m| m.config(),
            )?),
            None => None,
        };
        let filter = match &case.filter {
            Some(t) => Some(make(
                &case,
                t,
                host,
                &mut model_configs,
                |n, s| registry.new_filter(n, s),
                |m| m.config(),
            )?),
            None => None,
        };
        let statistics = match &case.statistics {
            Some(t) => Some(make(
                &case,
                t,
                host,
                &mut model_configs,
                |n, s| registry.new_statistics(n, s),
                |m| m.config(),
            )?),
            None => None,
        };
        let fluid_monitor_names: Vec<String> = rerr(fluid.monitor_names(), "fluid")?
            .into_iter()
            .map(|s| s.into_string())
            .collect();
        let collider = match &case.collisions {
            Some(t) => {
                let m = make(
                    &case,
                    t,
                    host,
                    &mut model_configs,
                    |n, s| registry.new_collision(n, s),
                    |m| m.config(),
                )?;
                Some(Collider::new(
                    m,
                    case.scene.mesh.origin,
                    case.scene.mesh.lengths(),
                    case.scene.d_p,
                )?)
            }
            None => None,
        };
        let mesh = case.scene.mesh;
        let mut particles = Particles::initial(&case, collider.is_some()).map_err(|e| {
            anyhow!(CaseError(format!(
                "{}: particles.arrangement: {e}",
                case.locate(&["particles", "arrangement"], Part::Value)
            )))
        })?;
        particles.wrap(&mesh);
        particles.sort_by_cell(&mesh);
        let mut collider = collider;
        if let Some(col) = &mut collider {
            let (count, worst) = col.overlaps(&particles, mesh.lengths());
            if count > 0 {
                bail!(CaseError(format!(
                    "{}: particles: {count} pairs of particles overlap initially (largest overlap {:.3} d_p); colliding particles must start apart",
                    case.locate(&["particles"], Part::Key),
                    worst
                )));
            }
        }
        let n = particles.len();
        let integrator = case.spec.particles.integrator;
        let two_way = case.spec.coupling.mode == CouplingMode::TwoWay;
        let nc = mesh.n_cells();
        let coupling = Coupling {
            two_way,
            alpha_p: vec![0.0; if two_way { nc } else { 0 }],
            alpha_f: vec![1.0; if two_way { nc } else { 0 }],
            alpha_f_prev: vec![1.0; if two_way { nc } else { 0 }],
            exchange: zeros3(if two_way { nc } else { 0 }),
            dep: vec![0.0; if two_way { 4 * nc } else { 0 }],
            guarded: 0,
            alpha_f_min_seen: 1.0,
            guarded_steps: 0,
            g_mean: [0.0; 3],
            body: [0.0; 3],
        };
        let weight = deposition_weights(&particles.d, mesh.spacing.iter().product());
        let d_min = particles.d.iter().cloned().fold(f64::INFINITY, f64::min);
        let mut sim = Simulation {
            mesh,
            particles,
            fluid,
            drag,
            filter,
            statistics,
            statistics_samples: 0,
            coupling,
            model_configs,
            // No fluid step has run yet: its monitors are not available.
            fluid_monitors: vec![f64::NAN; fluid_monitor_names.len()],
            fluid_monitor_names,
            time: 0.0,
            step: 0,
            dt: 0.0,
            limit: Limit {
                dt: f64::INFINITY,
                name: String::new(),
            },
            dt_source: String::new(),
            timers: Timers::default(),
            host,
            integrator,
            scratch: Scratch {
                uf: zeros3(n),
                alpha_f: vec![1.0; n],
                stress: zeros3(n),
                beta: vec![0.0; n],
                rest: zeros3(n),
                x0: zeros3(0),
                u0: zeros3(0),
                tmp: vec![0.0; n],
                u_start: zeros3(if two_way { n } else { 0 }),
                exch: zeros3(if two_way { n } else { 0 }),
                weight,
                stress_uniform: None,
                uf_nonzero: false,
                fc_imp: zeros3(if two_way { n } else { 0 }),
                mass: Vec::new(),
                inertia: Vec::new(),
                mass_at: 0,
                motion: (0.0, f64::INFINITY),
            },
            d_min,
            collider,
            n_sub: 1,
            dt_sub: 0.0,
            case,
        };
        // The initial volume fraction (no exchange yet), then the initial
        // forces: the limits (and a bad Δt) are known before step 1.
        if two_way {
            sim.project()?;
            sim.coupling.alpha_f_prev.clone_from(&sim.coupling.alpha_f);
            sim.initial_body_force()?;
        }
        sim.interpolate()?;
        sim.forces()?;
        sim.choose_dt(f64::INFINITY)?;
        Ok(sim)
    }

    /// Before the first step of a two-way run: with `mixture`, G = ρmix g
    /// is known now, so the particles feel −G/ρp from the first step as the
    /// fluid feels −G/ρf; with `fluid`, a gas that starts with a mean
    /// momentum (which the first step would remove) is refused.
    fn initial_body_force(&mut self) -> Result<()> {
        match self.case.body_force {
            BodyForce::Mixture => {
                self.body_force()?;
                let rf = self.case.scene.rho_f;
                self.coupling.g_mean = self.coupling.body.map(|b| -rf * b);
            }
            BodyForce::Fluid => {
                let f = self.fluid_fields()?;
                let m = if f.momentum.is_empty() { f.velocity } else { f.momentum };
                if m.is_empty() {
                    return Ok(());
                }
                let n = self.mesh.n_cells() as f64;
                let mean = m.slices().map(|v| det_sum(v) / n);
                let scale = m
                    .slices()
                    .iter()
                    .flat_map(|v| v.iter())
                    .fold(0.0f64, |a, v| a.max(v.abs()));
                if mean.iter().any(|v| v.abs() > 1e-12 * scale) {
                    bail!(CaseError(format!(
                        "{}: coupling.body_force: \"fluid\" holds the mean fluid momentum at zero, but the initial gas of fluid model '{}' has mean momentum [{:e}, {:e}, {:e}], which the first step would remove; start the gas with zero mean, or use body_force = \"mixture\" or \"none\"",
                        self.case.locate(&["coupling", "body_force"], Part::Value),
                        self.case.fluid.model,
                        mean[0],
                        mean[1],
                        mean[2]
                    )));
                }
            }
            BodyForce::None => {}
        }
        Ok(())
    }

    /// The stability limits that apply now (the fluid's, the explicit
    /// drag limit of `rk2`, the explicit two-way coupling limit), tightest
    /// first. A limit that is not a positive number (NaN, 0, negative) is an
    /// error naming its source.
    pub fn limits(&self) -> Result<Vec<Limit>> {
        Ok(self.limits_and_bound()?.0)
    }

    /// The limits and the coupling's no-overshoot bound, from one pass
    /// over β and one over the cells (`choose_dt` runs this every step).
    fn limits_and_bound(&self) -> Result<(Vec<Limit>, Option<Limit>)> {
        let f = rerr(self.fluid.time_step_limit(1.0), "fluid")?;
        let mut v = vec![Limit {
            dt: f.dt,
            name: f.name.into_string(),
        }];
        let bmax = self.scratch.beta.iter().cloned().fold(0.0, f64::max);
        if self.integrator == Integrator::Rk2 && self.drag.is_some() {
            v.push(Limit {
                dt: if bmax > 0.0 { 2.0 / bmax } else { f64::INFINITY },
                name: "explicit drag (rk2: beta dt <= 2)".to_string(),
            });
        }
        let coupling = self.coupling_limits_for(bmax);
        if let Some((stable, _)) = &coupling {
            v.push(stable.clone());
        }
        if self.coupling.two_way {
            // The particles are deposited at the end of the step only: none
            // may cross more than one cell per step in any direction.
            let h = self.mesh.spacing;
            let u = &self.particles.u;
            let rate = (0..self.particles.len().div_ceil(CHUNK))
                .into_par_iter()
                .map(|k| {
                    (k * CHUNK..((k + 1) * CHUNK).min(self.particles.len()))
                        .map(|i| (0..3).map(|c| u[c][i].abs() / h[c]).fold(0.0, f64::max))
                        .fold(0.0, f64::max)
                })
                .reduce(|| 0.0, f64::max);
            v.push(Limit {
                dt: if rate > 0.0 { 1.0 / rate } else { f64::INFINITY },
                name: "particle CFL (|up| dt/dx <= 1)".to_string(),
            });
        }
        if let Some(bad) = v.iter().find(|l| l.dt.is_nan() || l.dt <= 0.0) {
            bail!(
                "time-step limit of {} is {} (must be a positive number)",
                bad.name,
                bad.dt
            );
        }
        v.sort_by(|a, b| a.dt.total_cmp(&b.dt));
        Ok((v, coupling.map(|(_, bound)| bound)))
    }

    /// The explicit two-way coupling's two bounds on Δt, from the densest
    /// cell's mass loading φ_loc = ρp αp/(ρf αf) and the largest drag
    /// coefficient β. Over a step the particles relax toward the fluid
    /// exactly (exponential integrator) but the fluid takes the reaction
    /// explicitly, so the slip w = uf − up of a uniform suspension is
    /// multiplied per step by A = 1 − x, x = (1 + φ_loc)(1 − e^(−βΔt)),
    /// where the exact factor is e^(−(1+φ_loc)βΔt). Stable for x ≤ 2
    /// (|A| ≤ 1); without overshoot — the slip relaxing monotonically as it
    /// does physically — only for x ≤ 1 (A ≥ 0). At x near 2 the run is
    /// stable but the slip flips sign every step, decaying as |A|^n: not an
    /// answer. Returns (stability limit, accuracy bound); None without
    /// two-way coupling or drag.
    pub fn coupling_limits(&self) -> Option<(Limit, Limit)> {
        self.coupling_limits_for(self.scratch.beta.iter().cloned().fold(0.0, f64::max))
    }

    fn coupling_limits_for(&self, bmax: f64) -> Option<(Limit, Limit)> {
        if !self.coupling.two_way || bmax.is_nan() || bmax <= 0.0 {
            return None;
        }
        let s = &self.case.scene;
        let phi = self
            .coupling
            .alpha_f
            .iter()
            .map(|af| s.rho_p * (1.0 - af) / (s.rho_f * af))
            .fold(0.0, f64::max);
        if phi.is_nan() || phi <= 0.0 {
            return None;
        }
        // x(Δt) = c for Δt = −ln(1 − c/(1 + φ))/β; never reached when 1 + φ ≤ c.
        let at = |c: f64| {
            if 1.0 + phi <= c {
                f64::INFINITY
            } else {
                -(-c / (1.0 + phi)).ln_1p() / bmax
            }
        };
        Some((
            Limit {
                dt: at(2.0),
                name: "explicit two-way coupling ((1+phi_loc)(1-exp(-beta dt)) <= 2)".to_string(),
            },
            Limit {
                dt: at(1.0),
                name: "two-way coupling without overshoot ((1+phi_loc)(1-exp(-beta dt)) <= 1)".to_string(),
            },
        ))
    }

    /// Choose Δt for the next step: the fixed `time.dt` (checked against
    /// every limit) or `cfl` times the tightest limit; never more than `max_dt`.
    pub fn choose_dt(&mut self, max_dt: f64) -> Result<()> {
        let (limits, accuracy) = self.limits_and_bound()?;
        let tight = limits.first().cloned().unwrap_or(Limit {
            dt: f64::INFINITY,
            name: "none".into(),
        });
        match self.case.dt {
            Some(dt) => {
                if dt > tight.dt {
                    bail!(CaseError(format!(
                        "{}: time.dt: {dt} exceeds the stability limit {} set by {} at t = {}{}",
                        self.case.locate(&["time", "dt"], Part::Value),
                        tight.dt,
                        tight.name,
                        self.time,
                        if self.integrator == Integrator::Rk2 {
                            "; use integrator = \"exponential\" or a smaller dt"
                        } else {
                            ""
                        }
                    )));
                }
                if let Some(a) = accuracy.as_ref().filter(|a| dt > a.dt) {
                    // x = 1 at a.dt fixes 1 + φ_loc = 1/(1 − e^(−β a.dt)).
                    let bmax = self.scratch.beta.iter().cloned().fold(0.0, f64::max);
                    let one_plus_phi = 1.0 / -(-bmax * a.dt).exp_m1();
                    let x = one_plus_phi * -(-bmax * dt).exp_m1();
                    let exact = (-one_plus_phi * bmax * dt).exp();
                    bail!(CaseError(format!(
                        "{}: time.dt: {dt} exceeds {} set by {} at t = {}: the slip between gas and particles would overshoot, flipping sign every step (amplification {:.3} per step where the exact one is {:.3}); use dt <= {} or drop dt for the cfl rule",
                        self.case.locate(&["time", "dt"], Part::Value),
                        a.dt,
                        a.name,
                        self.time,
                        1.0 - x,
                        exact,
                        a.dt
                    )));
                }
                self.dt = dt;
                self.dt_source = "time.dt (fixed)".into();
            }
            None => {
                if !tight.dt.is_finite() {
                    bail!(CaseError(format!(
                        "{}: time: no stability limit bounds this scene (fluid: {}); give `dt`",
                        self.case.locate(&["time"], Part::Key),
                        limits.first().map_or("none", |l| l.name.as_str())
                    )));
                }
                self.dt = self.case.spec.time.cfl * tight.dt;
                self.dt_source = format!("cfl x {}", tight.name);
                if let Some(a) = accuracy.filter(|a| a.dt < self.dt) {
                    self.dt = a.dt;
                    self.dt_source = a.name;
                }
            }
        }
        self.dt = self.dt.min(max_dt);
        self.limit = tight;
        Ok(())
    }

    /// One coupled step. `max_dt` caps the step (to land on the end time).
    pub fn step(&mut self, max_dt: f64, sampler: &mut dyn Sampler) -> Result<()> {
        let t0 = Instant::now();
        let r = self.step_inner(max_dt, sampler);
        self.timers.stepping += t0.elapsed();
        r
    }

    fn step_inner(&mut self, max_dt: f64, sampler: &mut dyn Sampler) -> Result<()> {
        let stages = self.integrator.stages();
        // The fluid at the particles is already interpolated for the state
        // the step starts from (at the end of the last step, or by `new`
        // and `restore_checkpoint`).
        self.timed(Stage::Forces, Self::forces)?;
        self.choose_dt(max_dt)?;
        // Particle sub-steps when the collision limit is tighter than Δt.
        self.n_sub = self.substeps()?;
        self.dt_sub = self.dt / self.n_sub as f64;
        for sub in 0..self.n_sub {
            for stage in 0..stages {
                if sub > 0 || stage > 0 {
                    self.timed(Stage::Interpolate, Self::interpolate)?;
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
        self.timed(Stage::Fluid, Self::fluid_step)?;
        // The fluid at the particles for the state at the end of the step
        // (the particles' final positions and order, the new fluid, αf and
        // G): what the statistics and outputs see, and what the next step's
        // first forces stage uses.
        self.timed(Stage::Interpolate, Self::interpolate)?;
        self.step += 1;
        // With a fixed Δt, t = n Δt exactly (no drift from summing), except
        // for a last step shortened to land on the end time.
        self.time = match self.case.dt {
            Some(dt) if self.dt == dt => self.step as f64 * dt,
            _ => self.time + self.dt,
        };
        let o = &self.case.spec.output;
        if self.statistics.is_some()
            && self.time >= o.statistics_start * (1.0 - 1e-12)
            && self.step.is_multiple_of(o.statistics_every)
        {
            self.timed(Stage::Sample, Self::sample_statistics)?;
            self.statistics_samples += 1;
        }
        self.timed(Stage::Sample, |s| sampler.sample(s))
    }

    /// Number of particle sub-steps for the fluid step `self.dt`.
    pub fn substeps(&self) -> Result<u64> {
        let Some(col) = &self.collider else {
            return Ok(1);
        };
        let (lim, name) = col.limit(self.collision_scales())?;
        if lim.is_nan() || lim <= 0.0 {
            bail!("time-step limit of {name} is {lim} (must be a positive number)");
        }
        // Within a rounding error of a whole number of limits: that number.
        Ok(((self.dt / lim) * (1.0 - 1e-12)).ceil().max(1.0) as u64)
    }

    /// What the collision model's step limit may depend on.
    pub fn collision_scales(&self) -> CollisionScalesV1 {
        let p = &self.particles;
        let mean = self.up_mean();
        let fl2 = (0..p.len().div_ceil(CHUNK))
            .into_par_iter()
            .map(|k| {
                (k * CHUNK..((k + 1) * CHUNK).min(p.len()))
                    .map(|i| {
                        let v = [p.u[0][i] - mean[0], p.u[1][i] - mean[1], p.u[2][i] - mean[2]];
                        v[0] * v[0] + v[1] * v[1] + v[2] * v[2]
                    })
                    .fold(0.0, f64::max)
            })
            .reduce(|| 0.0, f64::max);
        let dmin = self.d_min;
        CollisionScalesV1 {
            min_diameter: dmin,
            min_mass: self.case.scene.rho_p * std::f64::consts::PI * dmin.powi(3) / 6.0,
            max_fluctuation: fl2.sqrt(),
            fluid_dt: self.dt,
        }
    }

    /// β may change within a step (nonlinear drag): re-check β Δt ≤ 2.
    fn check_rk2_stage(&self) -> Result<()> {
        let bmax = self.scratch.beta.iter().cloned().fold(0.0, f64::max);
        if self.integrator == Integrator::Rk2 && bmax * self.dt_sub > 2.0 {
            bail!(
                "stage forces: beta dt = {} > 2 at the midpoint of the step at t = {}: the rk2 integrator is unstable; use integrator = \"exponential\" or a smaller dt",
                bmax * self.dt_sub,
                self.time
            );
        }
        Ok(())
    }

    fn timed(&mut self, stage: Stage, f: impl FnOnce(&mut Self) -> Result<()>) -> Result<()> {
        let t0 = Instant::now();
        let r = f(self);
        let i = Stage::ALL.iter().position(|s| *s == stage).unwrap_or(0);
        self.timers.total[i] += t0.elapsed();
        r
    }

    /// The fluid's current fields.
    pub fn fluid_fields(&self) -> Result<FluidFieldsV1<'_>> {
        validated_fields(&self.fluid, self.mesh.n_cells(), &self.case.fluid.model)
    }

    fn interpolate(&mut self) -> Result<()> {
        let fields = validated_fields(&self.fluid, self.mesh.n_cells(), &self.case.fluid.model)?;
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
        for c in 0..3 {
            let vel = fields.velocity.slices()[c];
            if vel.is_empty() {
                // Kept at zero (filled once: a gas at rest costs nothing).
                if s.uf_nonzero {
                    s.uf[c].fill(0.0);
                }
            } else if !fields_stress {
                interpolate(&mesh, vel, Stagger::face(c), pos, &mut s.uf[c], 1.0);
            }
            if !fields_stress {
                continue;
            }
            if !vel.is_empty() {
                // The velocity and the stresses share the faces: one pass.
                crate::interp::interpolate_velocity_and_stress(
                    &mesh,
                    Stagger::face(c),
                    pos,
                    vel,
                    &mut s.uf[c],
                    g_mean[c],
                    [
                        (fields.grad_p.slices()[c], -1.0 / rho_p),
                        (fields.div_sigma.slices()[c], 1.0 / rho_p),
                    ],
                    &mut s.stress[c],
                );
                continue;
            }
            s.stress[c].fill(g_mean[c]);
            for (field, sign) in [(fields.grad_p, -1.0), (fields.div_sigma, 1.0)] {
                let f = field.slices()[c];
                if !f.is_empty() {
                    interpolate(&mesh, f, Stagger::face(c), pos, &mut s.tmp, sign / rho_p);
                    s.stress[c]
                        .par_iter_mut()
                        .zip(s.tmp.par_iter())
                        .for_each(|(a, b)| *a += b);
                }
            }
        }
        s.uf_nonzero = fields.velocity.slices().iter().any(|a| !a.is_empty());
        if self.coupling.two_way {
            // αf at the particles, for drag laws that depend on it.
            interpolate(
                &mesh,
                &self.coupling.alpha_f,
                Stagger::centre(),
                pos,
                &mut s.alpha_f,
                1.0,
            );
        }
        Ok(())
    }

    fn forces(&mut self) -> Result<()> {
        let Some(drag) = &self.drag else {
            // β and the rest stay at their initial zeros (sorting keeps them).
            return Ok(());
        };
        let p = &self.particles;
        let s = &mut self.scratch;
        let sc = &self.case.scene;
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
                    rho_p: sc.rho_p,
                    rho_f: sc.rho_f,
                    nu: sc.nu,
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
            let (id, t) = (p.id[i], self.time);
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

    /// Masses and moments of inertia, recomputed after a reorder.
    fn refresh_masses(&mut self) {
        let p = &self.particles;
        let s = &mut self.scratch;
        if s.mass.len() == p.len() && s.mass_at == p.reorders {
            return;
        }
        let rho = self.case.scene.rho_p;
        s.mass.clear();
        s.mass
            .extend(p.d.iter().map(|d| rho * std::f64::consts::PI * d * d * d / 6.0));
        s.inertia.clear();
        s.inertia.extend(s.mass.iter().zip(&p.d).map(|(m, d)| m * d * d / 10.0));
        s.mass_at = p.reorders;
    }

    fn collide(&mut self) -> Result<()> {
        if self.collider.is_none() {
            return Ok(());
        }
        self.refresh_masses();
        let (Some(col), p, s) = (&mut self.collider, &self.particles, &self.scratch) else {
            return Ok(());
        };
        col.compute(p, self.mesh.lengths(), &s.mass, self.dt_sub)?;
        col.commit_history(p);
        Ok(())
    }

    /// Apply the contacts of the sub-step and report the particles' motion
    /// to the neighbour list.
    fn kick(&mut self, first_sub: bool) -> Result<()> {
        let two_way = self.coupling.two_way;
        let (Some(col), p, s) = (&mut self.collider, &mut self.particles, &mut self.scratch) else {
            return Ok(());
        };
        if two_way && first_sub {
            for c in 0..3 {
                s.fc_imp[c].fill(0.0);
            }
        }
        let (kick, fastest) = col.apply(
            p,
            &s.mass,
            &s.inertia,
            self.dt_sub,
            self.mesh.origin,
            self.mesh.lengths(),
            two_way.then_some(&mut s.fc_imp),
        );
        col.note_motion(s.motion.0 + kick, s.motion.1.max(fastest));
        Ok(())
    }

    /// One integrator stage of one particle sub-step under the smooth
    /// forces (drag, fluid stresses, gravity): a single parallel pass over
    /// fixed chunks of particles, all components at once (update, periodic
    /// wrap, the finite check, and the motion bounds the neighbour list
    /// needs).
    fn advance(&mut self, sub: usize, stage: usize) -> Result<()> {
        let dt = self.dt_sub;
        let g = self.case.scene.gravity;
        let integ = self.integrator;
        let stages = integ.stages();
        let two_way = self.coupling.two_way;
        let lengths = self.mesh.lengths();
        let origin = self.mesh.origin;
        let no_drag = self.drag.is_none();
        let s = &mut self.scratch;
        let p = &mut self.particles;
        let n = p.len();
        let save_start = stages == 2 && stage == 0;
        if save_start {
            for v in [&mut s.x0, &mut s.u0] {
                for c in v.iter_mut() {
                    c.resize(n, 0.0);
                }
            }
        }
        let start_two_way = two_way && sub == 0 && stage == 0;
        let last_stage = stage + 1 == stages;
        // The step of this stage for the exponential factors.
        let h = match (integ, stage) {
            (Integrator::ExponentialMidpoint, 0) => 0.5 * dt,
            _ => dt,
        };
        let exp = matches!(integ, Integrator::Exponential | Integrator::ExponentialMidpoint);
        let mx = SharedMut::new3(&mut p.x);
        let mu = SharedMut::new3(&mut p.u);
        let mx0 = SharedMut::new3(&mut s.x0);
        let mu0 = SharedMut::new3(&mut s.u0);
        let mus = SharedMut::new3(&mut s.u_start);
        let (beta, uf, rest) = (&s.beta, &s.uf, &s.rest);
        let stress: [Option<&[f64]>; 3] = std::array::from_fn(|c| {
            if s.stress_uniform.is_some() {
                None
            } else {
                Some(s.stress[c].as_slice())
            }
        });
        let stress_u = s.stress_uniform.unwrap_or([0.0; 3]);
        // Without drag and with a uniform acceleration b, every particle's
        // speed changes by at most |b| Δt: the motion bounds follow from
        // the largest speed at the start, no per-particle tracking needed.
        let uniform = no_drag && s.stress_uniform.is_some();
        let b_uniform = (0..3).map(|c| (g[c] + stress_u[c]).powi(2)).sum::<f64>().sqrt();
        let v_start = self.collider.as_ref().map_or(f64::INFINITY, |c| c.speed_bound());
        let track = last_stage && !uniform;
        let chunks = (0..n.div_ceil(CHUNK))
            .into_par_iter()
            .map(|k| {
                let r = k * CHUNK..((k + 1) * CHUNK).min(n);
                // SAFETY: chunk k is this task's in every array.
                let (x, u) = unsafe { (mx.chunk(r.clone()), mu.chunk(r.clone())) };
                let (x0, u0) = if stages == 2 {
                    unsafe { (mx0.chunk(r.clone()), mu0.chunk(r.clone())) }
                } else {
                    Default::default()
                };
                let us = if two_way {
                    unsafe { mus.chunk(r.clone()) }
                } else {
                    Default::default()
                };
                // φ₁, φ₂ once per particle (one exp_m1, reused over runs of
                // equal β), then one component at a time: few memory
                // streams per loop, which the prefetchers can follow.
                let len = r.end - r.start;
                let mut phi = Vec::new();
                if exp && !no_drag {
                    phi.resize(len, (1.0, 0.5));
                    let mut last = (f64::NAN, 1.0, 0.5);
                    for (m, i) in r.clone().enumerate() {
                        let z = beta[i] * h;
                        if z != last.0 {
                            let (a, b) = phi12(z);
                            last = (z, a, b);
                        }
                        phi[m] = (last.1, last.2);
                    }
                }
                // Per particle: displacement² over the sub-step and speed²
                // at its end (last stage only); a NaN in `finite` flags a
                // non-finite value (0·inf and 0·NaN are NaN).
                let mut disp2 = vec![0.0f64; if track { len } else { 0 }];
                let mut speed2 = vec![0.0f64; if track { len } else { 0 }];
                let mut finite = 0.0f64;
                for c in 0..3 {
                    let (xc, uc) = (&mut *x[c], &mut *u[c]);
                    if save_start {
                        x0[c].copy_from_slice(xc);
                        u0[c].copy_from_slice(uc);
                    }
                    if start_two_way {
                        us[c].copy_from_slice(uc);
                    }
                    let sc = stress[c].map(|a| &a[r.clone()]);
                    let b0 = g[c] + stress_u[c];
                    if no_drag {
                        // Constant acceleration: exact for every integrator,
                        // a tight loop per case.
                        let t = if stages == 2 && stage == 0 { 0.5 * dt } else { dt };
                        let acc = |m: usize| b0 + sc.map_or(0.0, |a| a[m]);
                        if stages == 1 && sc.is_none() && !track {
                            // The common case (a gas-free or collision-only
                            // run): one tight loop.
                            let (o, l) = (origin[c], lengths[c]);
                            for m in 0..len {
                                let inc = uc[m] * t + 0.5 * b0 * t * t;
                                let xn = xc[m] + inc;
                                xc[m] = if xn < o || xn >= o + l { wrap(xn, o, l) } else { xn };
                                uc[m] += b0 * t;
                                finite += inc * 0.0 + uc[m] * 0.0;
                            }
                        } else if stages == 1 {
                            for m in 0..len {
                                let b = acc(m);
                                let inc = uc[m] * t + 0.5 * b * t * t;
                                xc[m] += inc;
                                uc[m] += b * t;
                                finite += inc * 0.0 + uc[m] * 0.0;
                                if track {
                                    disp2[m] += inc * inc;
                                    speed2[m] += uc[m] * uc[m];
                                }
                            }
                        } else {
                            let (xs, vs) = (&x0[c], &u0[c]);
                            for m in 0..len {
                                let b = acc(m);
                                let inc = vs[m] * t + 0.5 * b * t * t;
                                xc[m] = xs[m] + inc;
                                uc[m] = vs[m] + b * t;
                                finite += inc * 0.0 + uc[m] * 0.0;
                                if track {
                                    disp2[m] += inc * inc;
                                    speed2[m] += uc[m] * uc[m];
                                }
                            }
                        }
                    } else {
                        let (bc, ufc, rc) = (&beta[r.clone()], &uf[c][r.clone()], &rest[c][r.clone()]);
                        for m in 0..len {
                            let (p1, p2) = if exp { phi[m] } else { (1.0, 0.5) };
                            let b = b0 + sc.map_or(0.0, |a| a[m]) + rc[m];
                            let (xn, un) = match (integ, stage) {
                                (Integrator::Exponential, _) => {
                                    let a = bc[m] * (ufc[m] - uc[m]) + b;
                                    (xc[m] + uc[m] * dt + a * dt * dt * p2, uc[m] + a * dt * p1)
                                }
                                (Integrator::ExponentialMidpoint, 0) => {
                                    let a = bc[m] * (ufc[m] - u0[c][m]) + b;
                                    (x0[c][m] + u0[c][m] * h + a * h * h * p2, u0[c][m] + a * h * p1)
                                }
                                (Integrator::ExponentialMidpoint, _) => {
                                    // Drag exact from the start of the step,
                                    // the rest at the midpoint.
                                    let a = bc[m] * (ufc[m] - u0[c][m]) + b;
                                    (x0[c][m] + u0[c][m] * dt + a * dt * dt * p2, u0[c][m] + a * dt * p1)
                                }
                                (Integrator::Rk2, 0) => {
                                    let a = bc[m] * (ufc[m] - uc[m]) + b;
                                    (x0[c][m] + 0.5 * dt * u0[c][m], u0[c][m] + 0.5 * dt * a)
                                }
                                (Integrator::Rk2, _) => {
                                    let a = bc[m] * (ufc[m] - uc[m]) + b;
                                    (x0[c][m] + dt * uc[m], u0[c][m] + dt * a)
                                }
                            };
                            if track {
                                // From the start of the sub-step (the
                                // current state is the midpoint at a second
                                // stage).
                                let d = xn - if stages == 2 { x0[c][m] } else { xc[m] };
                                disp2[m] += d * d;
                                speed2[m] += un * un;
                            }
                            xc[m] = xn;
                            uc[m] = un;
                            finite += xn * 0.0 + un * 0.0;
                        }
                    }
                    let (o, l) = (origin[c], lengths[c]);
                    for v in xc.iter_mut() {
                        if *v < o || *v >= o + l {
                            *v = wrap(*v, o, l);
                        }
                    }
                }
                let first_bad = if finite.is_nan() {
                    (0..len).find_map(|m| {
                        (0..3).find_map(|c| {
                            let (xv, uv) = (x[c][m], u[c][m]);
                            (!(xv.is_finite() && uv.is_finite())).then_some((r.start + m, c, xv, uv))
                        })
                    })
                } else {
                    None
                };
                let dmax = disp2.iter().fold(0.0f64, |a, &b| a.max(b));
                let vmax = speed2.iter().fold(0.0f64, |a, &b| a.max(b));
                (first_bad, dmax, vmax)
            })
            .collect::<Vec<_>>();
        let bad = chunks.iter().find_map(|c| c.0);
        if let Some((i, c, x, u)) = bad {
            bail!(
                "stage advance: non-finite state for particle id {} at t = {}: x = {x}, u = {u} (component {c})",
                p.id[i],
                self.time
            );
        }
        if last_stage && uniform {
            s.motion = (v_start * dt + 0.5 * b_uniform * dt * dt, v_start + b_uniform * dt);
        } else if last_stage {
            // The largest displacement and speed of any particle.
            let (d2, v2) = chunks
                .iter()
                .fold((0.0f64, 0.0f64), |a, c| (a.0.max(c.1), a.1.max(c.2)));
            s.motion = (d2.sqrt(), v2.sqrt());
        }
        Ok(())
    }

    /// The end of the particles' part of a step: the exchange of two-way
    /// coupling and the sort by cell.
    fn finish_particles(&mut self) -> Result<()> {
        let fluid_dt = self.dt;
        let g = self.case.scene.gravity;
        let two_way = self.coupling.two_way;
        let s = &mut self.scratch;
        let p = &mut self.particles;
        // Two-way coupling deposits from particles sorted by cell every
        // step; otherwise the sort only keeps memory access local, and every
        // 20 steps is enough.
        if two_way {
            // What the fluid forces gave each particle over the step:
            // Δu − (g + collisions) Δt.
            for c in 0..3 {
                let (u, u0, gc, fi) = (&p.u[c], &s.u_start[c], g[c], &s.fc_imp[c]);
                s.exch[c]
                    .par_iter_mut()
                    .with_min_len(CHUNK)
                    .enumerate()
                    .for_each(|(i, e)| *e = (u[i] - u0[i] - fi[i]) / fluid_dt - gc);
            }
            let [e0, e1, e2] = &mut s.exch;
            p.sort_by_cell_with(&self.mesh, &mut [e0, e1, e2, &mut s.weight]);
        } else if self.step.is_multiple_of(20) {
            p.sort_by_cell_with(&self.mesh, &mut [&mut s.weight]);
        }
        Ok(())
    }

    fn project(&mut self) -> Result<()> {
        if !self.coupling.two_way {
            // One-way coupling: the fluid does not see the particles.
            return Ok(());
        }
        let s = &self.scratch;
        let c = &mut self.coupling;
        let [e0, e1, e2] = &s.exch;
        deposit(&self.mesh, &self.particles, &s.weight, &[e0, e1, e2], &mut c.dep)
            .map_err(|e| anyhow!("stage project: {e}"))?;
        if let Some(f) = &self.filter {
            rerr(f.apply(c.dep.as_mut_slice().into(), 4), "stage project: filter")?;
        }
        let nc = self.mesh.n_cells();
        let amin = self.case.spec.coupling.alpha_f_min;
        std::mem::swap(&mut c.alpha_f_prev, &mut c.alpha_f);
        c.alpha_p.copy_from_slice(&c.dep[..nc]);
        let mut guarded = 0;
        let mut seen = f64::INFINITY;
        let mut added = 0.0;
        for (af, ap) in c.alpha_f.iter_mut().zip(&c.alpha_p) {
            let v = 1.0 - ap;
            seen = seen.min(v);
            if v < amin {
                guarded += 1;
                added += amin - v;
                *af = amin;
            } else {
                *af = v;
            }
        }
        if guarded > 0 {
            // The volume the guard adds comes evenly out of the other
            // cells: Σαf is kept, so the target ∇·m = −∂αf/∂t has zero mean
            // (a periodic projection cannot impose a mean divergence).
            let others = c.alpha_f.iter().filter(|af| **af > amin).count();
            let share = added / others.max(1) as f64;
            for af in c.alpha_f.iter_mut().filter(|af| **af > amin) {
                *af -= share;
                if *af < amin {
                    bail!(
                        "stage project: the alpha_f guard at t = {} raised {guarded} cells to coupling.alpha_f_min = {amin} and cannot take the volume it added from the other cells without pushing one below the bound; lower coupling.alpha_f_min or refine the filter",
                        self.time
                    );
                }
            }
        }
        if guarded > 0 && c.guarded_steps == 0 {
            eprintln!(
                "warning: alpha_f fell to {seen:.4} at t = {}: {guarded} cells raised to coupling.alpha_f_min = {amin}, the volume added taken evenly from the other cells (counted every step in monitor column alpha_f_guarded)",
                self.time
            );
        }
        if guarded > 0 {
            c.guarded_steps += 1;
        }
        c.guarded = guarded;
        c.alpha_f_min_seen = seen;
        let ratio = -self.case.scene.rho_p / self.case.scene.rho_f;
        for k in 0..3 {
            let src = &c.dep[(k + 1) * nc..(k + 2) * nc];
            for (e, v) in c.exchange[k].iter_mut().zip(src) {
                *e = ratio * v;
            }
        }
        Ok(())
    }

    fn body_force(&mut self) -> Result<()> {
        let s = &self.case.scene;
        self.coupling.body = match self.case.body_force {
            BodyForce::None | BodyForce::Fluid => [0.0; 3],
            BodyForce::Mixture => {
                // ⟨αp⟩ of the particles present (the filter conserves it).
                let vol: f64 = self.mesh.lengths().iter().product();
                let ap = det_sum(&self.scratch.weight) * self.mesh.spacing.iter().product::<f64>() / vol;
                let rho_mix = s.rho_p * ap + s.rho_f * (1.0 - ap);
                s.gravity.map(|g| -rho_mix * g / s.rho_f)
            }
        };
        Ok(())
    }

    fn fluid_step(&mut self) -> Result<()> {
        let c = &self.coupling;
        let empty: &[f64] = &[];
        let step = if c.two_way {
            FluidStepV1 {
                time: self.time,
                dt: self.dt,
                alpha_f_old: c.alpha_f_prev.as_slice().into(),
                alpha_f_new: c.alpha_f.as_slice().into(),
                exchange: Vec3Ref::new(&c.exchange[0], &c.exchange[1], &c.exchange[2]),
                body_force: c.body,
                remove_mean_momentum: self.case.body_force == BodyForce::Fluid,
            }
        } else {
            FluidStepV1 {
                time: self.time,
                dt: self.dt,
                alpha_f_old: empty.into(),
                alpha_f_new: empty.into(),
                exchange: Vec3Ref::empty(),
                body_force: [0.0; 3],
                remove_mean_momentum: false,
            }
        };
        let report = rerr(self.fluid.advance(step), "stage fluid")?;
        if report.monitors.len() != self.fluid_monitor_names.len() {
            bail!(
                "stage fluid: the fluid solver reported {} monitor values for {} names",
                report.monitors.len(),
                self.fluid_monitor_names.len()
            );
        }
        self.fluid_monitors = report.monitors.into_vec();
        // A non-finite velocity stops the run here, naming the cell.
        let f = self.fluid_fields()?;
        for (c, v) in f.velocity.slices().iter().enumerate() {
            let bad = (0..v.len().div_ceil(CHUNK))
                .into_par_iter()
                .find_first(|&k| {
                    v[k * CHUNK..((k + 1) * CHUNK).min(v.len())]
                        .iter()
                        .any(|x| !x.is_finite())
                })
                .and_then(|k| (k * CHUNK..((k + 1) * CHUNK).min(v.len())).find(|&i| !v[i].is_finite()));
            if let Some(i) = bad {
                let [nx, ny, _] = self.mesh.cells;
                bail!(
                    "stage fluid: fluid model '{}' produced a non-finite velocity after the step to t = {}: {} = {} on the face of cell ({}, {}, {})",
                    self.case.fluid.model,
                    self.time + self.dt,
                    ["u_x", "u_y", "u_z"][c],
                    v[i],
                    i % nx,
                    (i / nx) % ny,
                    i / (nx * ny)
                );
            }
        }
        // The applied body acceleration −G/ρf gives G.
        let rf = self.case.scene.rho_f;
        self.coupling.g_mean = report.body_force.map(|b| -rf * b);
        Ok(())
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

    /// The complete state at a step boundary, for a checkpoint.
    pub fn checkpoint_state(&self) -> Result<crate::checkpoint::SimState> {
        let p = &self.particles;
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
            Some(st) => rerr(st.save_state(), "checkpoint: statistics")?.into_vec(),
            None => Vec::new(),
        };
        Ok(crate::checkpoint::SimState {
            step: self.step,
            time: self.time,
            dt: self.dt,
            dt_sub: self.dt_sub,
            n_sub: self.n_sub,
            statistics_samples: self.statistics_samples,
            limit_dt: self.limit.dt,
            limit_name: self.limit.name.clone(),
            dt_source: self.dt_source.clone(),
            motion: [self.scratch.motion.0, self.scratch.motion.1],
            id: p.id.clone(),
            x: p.x.clone(),
            u: p.u.clone(),
            w: p.w.clone(),
            d: p.d.clone(),
            alpha_p: c.alpha_p.clone(),
            alpha_f: c.alpha_f.clone(),
            alpha_f_prev: c.alpha_f_prev.clone(),
            g_mean: c.g_mean,
            alpha_f_min_seen: c.alpha_f_min_seen,
            guarded: c.guarded as u64,
            guarded_steps: c.guarded_steps,
            contacts,
            history_len: history_len as u64,
            history,
            fluid: rerr(self.fluid.save_state(), "checkpoint: fluid")?.into_vec(),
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
        if st.alpha_p.len() != self.coupling.alpha_p.len() {
            bail!(
                "the checkpoint's coupling fields have {} cells; this case has {}",
                st.alpha_p.len(),
                self.coupling.alpha_p.len()
            );
        }
        rerr(self.fluid.restore_state(st.fluid.as_slice().into()), "restart: fluid")?;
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
        self.scratch.motion = (st.motion[0], st.motion[1]);
        if self.coupling.two_way {
            // Sorted by cell at every step: this sort keeps the order (it is
            // stable) and rebuilds the cell ranges the deposition reads.
            let s = &mut self.scratch;
            p.sort_by_cell_with(&self.mesh, &mut [&mut s.weight]);
        }
        let c = &mut self.coupling;
        c.alpha_p = st.alpha_p;
        c.alpha_f = st.alpha_f;
        c.alpha_f_prev = st.alpha_f_prev;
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
        self.step = st.step;
        self.time = st.time;
        self.dt = st.dt;
        self.dt_sub = st.dt_sub;
        self.n_sub = st.n_sub;
        self.statistics_samples = st.statistics_samples;
        self.limit = Limit {
            dt: st.limit_dt,
            name: st.limit_name,
        };
        self.dt_source = st.dt_source;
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
        // stored): as the uninterrupted run has it after its step.
        self.interpolate()
    }

    /// The state as the statistics model sees it.
    fn snapshot(&self) -> Result<SnapshotV1<'_>> {
        let fluid = validated_fields(&self.fluid, self.mesh.n_cells(), &self.case.fluid.model)?;
        let p = &self.particles;
        Ok(SnapshotV1 {
            time: self.time,
            step: self.step,
            id: p.id.as_slice().into(),
            position: Vec3Ref::new(&p.x[0], &p.x[1], &p.x[2]),
            velocity: Vec3Ref::new(&p.u[0], &p.u[1], &p.u[2]),
            diameter: p.d.as_slice().into(),
            fluid_velocity_at_particles: {
                let u = &self.scratch.uf;
                Vec3Ref::new(&u[0], &u[1], &u[2])
            },
            alpha_p: self.coupling.alpha_p.as_slice().into(),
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
        let a = &self.coupling.alpha_p;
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

#[cfg(test)]
mod tests {
    use super::phi12;

    #[test]
    fn phi_functions_match_closed_forms_and_limits() {
        use super::{phi12_closed, phi12_series};
        // The two branches agree where they meet (the closed form of φ₂
        // loses ~2 eps/z to cancellation there: ~5e-14).
        let (a1, a2) = phi12_series(1e-2);
        let (b1, b2) = phi12_closed(1e-2);
        assert!(
            (a1 - b1).abs() < 1e-15 && (a2 - b2).abs() < 1e-13,
            "{a1} {b1} {a2} {b2}"
        );
        // Limits and large z.
        assert_eq!(phi12(0.0), (1.0, 0.5));
        let (p1, p2) = phi12(1e3);
        assert!((p1 - 1e-3).abs() < 1e-18 && (p2 - (1e3 - 1.0) / 1e6).abs() < 1e-18);
        // Against the closed forms evaluated in a well-conditioned range.
        for z in [0.5f64, 1.0, 10.0] {
            let e = (-z).exp();
            let (p1, p2) = phi12(z);
            assert!((p1 - (1.0 - e) / z).abs() < 1e-15 && (p2 - (z - 1.0 + e) / (z * z)).abs() < 1e-15);
        }
    }
}
