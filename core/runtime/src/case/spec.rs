//! The case file as written: the serde types of its tables, with their
//! defaults (what `Case` resolves), and the located error type.

use std::fmt;

use serde::{Deserialize, Serialize};

/// An error about a case file, already located (`file:line:col: …`).
#[derive(Debug, Clone)]
pub struct CaseError(pub String);

impl fmt::Display for CaseError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for CaseError {}

/// How the scene's numbers are given.
#[derive(Deserialize, Serialize, Debug, Clone, Copy, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum Units {
    /// τp = g = ρf = 1; lengths in L = τp² g.
    Dimensionless,
    /// SI units.
    Si,
}

/// `[scene]` as written.
#[derive(Deserialize, Serialize, Debug, Clone)]
#[serde(deny_unknown_fields)]
pub struct SceneSpec {
    /// `"dimensionless"` or `"si"`.
    pub units: Units,
    /// ρp/ρf (dimensionless).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub density_ratio: Option<f64>,
    /// Re = τp g dp/ν (dimensionless).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reynolds: Option<f64>,
    /// ρp in kg/m³ (SI).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rho_p: Option<f64>,
    /// ρf in kg/m³ (SI).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rho_f: Option<f64>,
    /// dp in m (SI).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub d_p: Option<f64>,
    /// ν in m²/s (SI).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub nu: Option<f64>,
    /// |g| in m/s² (SI).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub g: Option<f64>,
    /// ⟨αp⟩ (give this or `n_particles`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub volume_fraction: Option<f64>,
    /// Number of particles (give this or `volume_fraction`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub n_particles: Option<u64>,
    /// Box size: in L (dimensionless) or m (SI).
    pub domain: [f64; 3],
    /// Direction of gravity (normalised; `[0, 0, 0]` switches it off).
    #[serde(default = "default_gravity_direction")]
    pub gravity_direction: [f64; 3],
}

fn default_gravity_direction() -> [f64; 3] {
    [-1.0, 0.0, 0.0]
}

/// `[mesh]` as written.
#[derive(Deserialize, Serialize, Debug, Clone, Default)]
#[serde(deny_unknown_fields)]
pub struct MeshSpec {
    /// Cells per direction.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cells: Option<[u64; 3]>,
    /// Target Δx/dp; cells = round(length/(Δx/dp · dp)).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub dx_over_dp: Option<f64>,
}

/// `[time]` as written.
#[derive(Deserialize, Serialize, Debug, Clone)]
#[serde(deny_unknown_fields)]
pub struct TimeSpec {
    /// Fixed step size (case time units). Without it, Δt = cfl · (the
    /// tightest stability limit).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub dt: Option<f64>,
    /// Safety factor on the stability limits when `dt` is not given.
    #[serde(default = "default_cfl")]
    pub cfl: f64,
    /// End time (give this or `steps`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub end: Option<f64>,
    /// Number of steps (give this or `end`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub steps: Option<u64>,
}

fn default_cfl() -> f64 {
    0.5
}

/// Initial particle arrangement.
#[derive(Deserialize, Serialize, Debug, Clone, Copy, PartialEq, Eq, Default)]
#[serde(rename_all = "lowercase")]
pub enum Arrangement {
    /// Uniformly random positions (seeded).
    #[default]
    Random,
    /// A lattice as close to cubic as the particle count allows.
    Lattice,
    /// Positions and velocities from a CSV file (`file`).
    File,
}

/// The particle time integrator.
#[derive(Deserialize, Serialize, Debug, Clone, Copy, PartialEq, Eq, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Integrator {
    /// Exact for linear drag over a step at any Δt/τp (uses β).
    #[default]
    Exponential,
    /// Explicit midpoint (second order), forces recomputed at the midpoint.
    Rk2,
    /// Exponential midpoint: exact for linear drag like `exponential`, with
    /// the other forces (fluid stresses, nonlinear drag) recomputed at the
    /// half step: second order for them.
    ExponentialMidpoint,
}

impl Integrator {
    /// Number of force evaluations per step.
    pub fn stages(self) -> usize {
        match self {
            Integrator::Exponential => 1,
            Integrator::Rk2 | Integrator::ExponentialMidpoint => 2,
        }
    }
}

/// `[particles]` as written, defaults filled.
#[derive(Deserialize, Serialize, Debug, Clone)]
#[serde(deny_unknown_fields)]
pub struct ParticlesSpec {
    /// `"random"` or `"lattice"`.
    #[serde(default)]
    pub arrangement: Arrangement,
    /// Seed of the random generator.
    #[serde(default = "default_seed")]
    pub seed: u64,
    /// With `arrangement = "file"`: a CSV file (relative to the case) with
    /// the header `x,y,z,u,v,w` and one particle per row.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub file: Option<String>,
    /// Initial velocity of every particle (case units).
    #[serde(default)]
    pub velocity: [f64; 3],
    /// Standard deviation of Gaussian velocity fluctuations per component.
    #[serde(default)]
    pub fluctuation: f64,
    /// `"exponential"` or `"rk2"`.
    #[serde(default)]
    pub integrator: Integrator,
    /// The contact search's Verlet skin in particle diameters (default:
    /// `collide::skin_for` of the volume fraction). A cost setting only:
    /// the contacts found, and so the results, do not depend on it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub neighbour_skin: Option<f64>,
    /// A list build's skin is at least this many times the largest speed
    /// × the particle step (default `collide::SPEED_SKIN`; at least 3). A
    /// cost setting only, like `neighbour_skin`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub neighbour_speed_skin: Option<f64>,
    /// `"sub-step"` or `"step"`: when the particles sample the fluid
    /// within a fluid step.
    #[serde(default, skip_serializing_if = "FluidSampling::is_default")]
    pub fluid_sampling: FluidSampling,
}

/// When the particles sample the fluid (its velocity, its stresses and
/// αf, by interpolation) within a fluid step. The drag law is evaluated
/// at every particle stage either way, with the particles' current
/// velocities.
#[derive(Deserialize, Serialize, Debug, Clone, Copy, PartialEq, Eq, Default)]
#[serde(rename_all = "kebab-case")]
pub enum FluidSampling {
    /// At every particle sub-step and integrator stage, at the particles'
    /// current positions.
    #[default]
    SubStep,
    /// Once per fluid step, at the particles' positions at its start, held
    /// over its sub-steps and stages: a modelling choice (the fluid moves
    /// little over a fluid step, the particles a fraction of a cell) that
    /// saves the re-interpolation; `cases/studies/cit-smoke-sampling.toml`
    /// measures its error.
    Step,
}

impl FluidSampling {
    fn is_default(&self) -> bool {
        *self == FluidSampling::default()
    }
}

fn default_seed() -> u64 {
    1
}

impl Default for ParticlesSpec {
    fn default() -> Self {
        ParticlesSpec {
            arrangement: Arrangement::default(),
            seed: default_seed(),
            file: None,
            velocity: [0.0; 3],
            fluctuation: 0.0,
            integrator: Integrator::default(),
            neighbour_skin: None,
            neighbour_speed_skin: None,
            fluid_sampling: FluidSampling::default(),
        }
    }
}

/// Coupling between the phases.
#[derive(Deserialize, Serialize, Debug, Clone, Copy, PartialEq, Eq, Default)]
#[serde(rename_all = "kebab-case")]
pub enum CouplingMode {
    /// Particles feel the fluid; the fluid does not feel them.
    #[default]
    OneWay,
    /// Momentum exchanged both ways (needs a fluid solver that takes it).
    TwoWay,
}

/// How the mean pressure gradient (the body force in ∇p*) is chosen.
#[derive(Deserialize, Serialize, Debug, Clone, Copy, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum BodyForce {
    /// None (one-way coupling, or a fluid without gravity).
    None,
    /// The mixture does not accelerate: G = ρmix g.
    Mixture,
    /// The mean fluid momentum is held at zero (the paper's authors' code).
    Fluid,
}

/// What the particles see of the fluid over a fluid step (two-way).
#[derive(Deserialize, Serialize, Debug, Clone, Copy, PartialEq, Eq, Default)]
#[serde(rename_all = "kebab-case")]
pub enum FluidResponse {
    /// The fluid as the last fluid step left it, held over the step (first
    /// order in Δt; the fluid's response to the particles' drag arrives
    /// one step late).
    #[default]
    Frozen,
    /// The fluid as it responds locally over the step: the particle phase
    /// and the gas of each neighbourhood relax toward each other at the
    /// rate (1 + φ) β, with φ = ρp αp/(ρf αf) the local mass loading and
    /// the gas's other forces those of its last step (`docs/coupling.md`).
    /// Exact for a homogeneous suspension at any Δt; `exponential`
    /// particle integrator only.
    Local,
}

/// `[coupling]` as written.
#[derive(Deserialize, Serialize, Debug, Clone)]
#[serde(deny_unknown_fields)]
pub struct CouplingSpec {
    /// `"one-way"` or `"two-way"`.
    #[serde(default)]
    pub mode: CouplingMode,
    /// `"none"`, `"mixture"` or `"fluid"` (default: `"mixture"` in two-way
    /// coupling, `"none"` in one-way).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub body_force: Option<BodyForce>,
    /// Lower bound on αf; cells below it are raised to it and counted in the
    /// monitor (`alpha_f_guarded`).
    #[serde(default = "default_alpha_f_min")]
    pub alpha_f_min: f64,
    /// `"frozen"` or `"local"`: what the particles see of the fluid over
    /// a step.
    #[serde(default)]
    pub fluid_response: FluidResponse,
}

fn default_alpha_f_min() -> f64 {
    0.3
}

impl Default for CouplingSpec {
    fn default() -> Self {
        CouplingSpec {
            mode: CouplingMode::default(),
            body_force: None,
            alpha_f_min: default_alpha_f_min(),
            fluid_response: FluidResponse::default(),
        }
    }
}

/// `[output]` as written, defaults filled.
#[derive(Deserialize, Serialize, Debug, Clone)]
#[serde(deny_unknown_fields)]
pub struct OutputSpec {
    /// Run directory (default `runs/<name>`; `--out` overrides).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub dir: Option<String>,
    /// Write a monitor row every this many steps.
    #[serde(default = "one")]
    pub monitor_every: u64,
    /// Write mesh fields every this many steps (0: first and last only).
    #[serde(default)]
    pub fields_every: u64,
    /// Write particle snapshots every this many steps (0: first and last only).
    #[serde(default)]
    pub particles_every: u64,
    /// Seconds between plain progress lines when not on a terminal.
    #[serde(default = "ten")]
    pub progress_seconds: f64,
    /// Sample the statistics model every this many steps.
    #[serde(default = "ten_steps")]
    pub statistics_every: u64,
    /// Sample the statistics model only from this time on (e.g. once the
    /// flow is stationary).
    #[serde(default)]
    pub statistics_start: f64,
    /// Stationarity: the window (case time units) over which the monitored
    /// means must not drift.
    #[serde(default = "ten")]
    pub stationarity_window: f64,
    /// Stationarity: the largest relative drift between the two halves of
    /// the window.
    #[serde(default = "five_percent")]
    pub stationarity_tolerance: f64,
    /// Write a checkpoint every this many steps (0: not by step count).
    #[serde(default)]
    pub checkpoint_every: u64,
    /// Write a checkpoint when this much wall time has passed since the
    /// last one (0: not by wall time). SIGINT and SIGTERM always write one.
    #[serde(default = "checkpoint_seconds")]
    pub checkpoint_seconds: f64,
    /// Checkpoints kept (the oldest are removed).
    #[serde(default = "three")]
    pub checkpoint_keep: u64,
}

fn checkpoint_seconds() -> f64 {
    600.0
}

fn three() -> u64 {
    3
}

fn five_percent() -> f64 {
    0.05
}

fn ten_steps() -> u64 {
    10
}

fn one() -> u64 {
    1
}

fn ten() -> f64 {
    10.0
}

impl Default for OutputSpec {
    fn default() -> Self {
        OutputSpec {
            dir: None,
            monitor_every: 1,
            statistics_every: 10,
            statistics_start: 0.0,
            stationarity_window: 10.0,
            stationarity_tolerance: 0.05,
            fields_every: 0,
            particles_every: 0,
            progress_seconds: 10.0,
            checkpoint_every: 0,
            checkpoint_seconds: checkpoint_seconds(),
            checkpoint_keep: 3,
        }
    }
}

/// `[parallel]`: how a distributed run splits the box (issue 14).
#[derive(Deserialize, Debug, Clone, Default)]
#[serde(deny_unknown_fields)]
pub struct ParallelSpec {
    /// Ranks along y and z (`[p1, p2]`; x, the gravity direction, is whole
    /// on every rank). Absent: chosen for the number of ranks (the least
    /// ghost volume).
    pub grid: Option<[u64; 2]>,
    /// Where the gas is advanced: `"whole"` (the default: every rank
    /// advances the whole box) or `"blocks"` (each rank its block, when
    /// the fluid model takes one; its fields assembled on every rank after
    /// each step). The same results either way, bit for bit.
    pub fluid: Option<FluidPlacement>,
}

/// `[parallel] fluid`: where a distributed run advances the gas.
#[derive(Deserialize, Debug, Clone, Copy, PartialEq, Eq, Default)]
#[serde(rename_all = "kebab-case")]
pub enum FluidPlacement {
    /// Every rank advances the whole box.
    #[default]
    Whole,
    /// Each rank advances its block.
    Blocks,
}

/// The whole case file as written.
#[derive(Deserialize, Debug, Clone)]
#[serde(deny_unknown_fields)]
pub struct CaseSpec {
    /// Case name (default: the file stem).
    pub name: Option<String>,
    /// Extra plugin libraries, relative to the case file.
    #[serde(default)]
    pub plugins: Vec<String>,
    /// The physical scene.
    pub scene: SceneSpec,
    /// The mesh.
    pub mesh: MeshSpec,
    /// Time stepping.
    pub time: TimeSpec,
    /// Particles.
    #[serde(default)]
    pub particles: ParticlesSpec,
    /// Coupling.
    #[serde(default)]
    pub coupling: CouplingSpec,
    /// The fluid solver's table (`model = "…"` and its parameters).
    pub fluid: toml::Table,
    /// The drag law's table (absent: no drag).
    pub drag: Option<toml::Table>,
    /// The projection filter's table (absent: trilinear deposition only).
    pub filter: Option<toml::Table>,
    /// The statistics model's table (absent: no statistics).
    pub statistics: Option<toml::Table>,
    /// The collision model's table (absent: particles do not collide).
    pub collisions: Option<toml::Table>,
    /// Outputs.
    #[serde(default)]
    pub output: OutputSpec,
    /// The decomposition of a distributed run.
    #[serde(default)]
    pub parallel: ParallelSpec,
    /// Written by mesoflow into a run directory's `case.toml`; recomputed,
    /// never read.
    #[serde(default, rename = "derived")]
    pub _derived: Option<toml::Table>,
}
