//! Fluid solvers: `FluidV2` (interface version 2: the time-step limit
//! takes the fluid volume fraction, and the monitors of the current state
//! can be read before the first step).
//!
//! A fluid solver owns the Eulerian state on the mesh of the scene
//! ([`MeshV1`](crate::MeshV1)). The runtime calls [`FluidV2::advance`] once
//! per fluid step with the exchange source, and reads the fields it
//! interpolates to the particles through [`FluidV2::fields`]. Velocities
//! are staggered (MAC): `u` on x-faces, `v` on y-faces, `w` on z-faces; an
//! empty view means "identically zero", so a gas at rest costs no memory.

use abi_stable::{
    sabi_trait,
    std_types::{RResult, RSlice, RString, RVec},
    StableAbi,
};

use crate::guard::guard;
use crate::types::{FootprintV1, PluginError, TimeLimitV1, Vec3Ref};

/// What the runtime hands the fluid solver for one step.
#[repr(C)]
#[derive(StableAbi, Debug, Clone, Copy)]
pub struct FluidStepV1<'a> {
    /// Time at the start of the step.
    pub time: f64,
    /// Step size.
    pub dt: f64,
    /// Fluid volume fraction at cell centres, start of the step (empty in
    /// one-way coupling).
    pub alpha_f_old: RSlice<'a, f64>,
    /// Fluid volume fraction at cell centres, end of the step (empty in
    /// one-way coupling).
    pub alpha_f_new: RSlice<'a, f64>,
    /// Momentum exchange source −(ρp/ρf) αp Ã at cell centres, per unit
    /// fluid mass and volume (empty in one-way coupling).
    pub exchange: Vec3Ref<'a>,
    /// Uniform body acceleration on the fluid's momentum equation, −G/ρf
    /// for a mean pressure gradient G.
    pub body_force: [f64; 3],
    /// Hold the mean fluid momentum ⟨αf uf⟩ at zero: after the step,
    /// remove its mean (equivalent to an extra uniform body force, reported
    /// back in [`FluidReportV1::body_force`]).
    pub remove_mean_momentum: bool,
}

/// The fields the runtime reads from the fluid solver (all staggered,
/// component `c` on the faces normal to direction `c`).
#[repr(C)]
#[derive(StableAbi, Debug, Clone, Copy)]
pub struct FluidFieldsV1<'a> {
    /// Fluid velocity u_f (empty: zero).
    pub velocity: Vec3Ref<'a>,
    /// Fluid momentum per unit mass and volume, αf u_f, the solver's
    /// conserved variable (empty: equal to `velocity`, i.e. αf = 1).
    pub momentum: Vec3Ref<'a>,
    /// Modified pressure gradient ∇p* (force per volume; empty: zero).
    pub grad_p: Vec3Ref<'a>,
    /// Divergence of the viscous stress ∇·σ (force per volume; empty: zero).
    pub div_sigma: Vec3Ref<'a>,
}

/// What a fluid step reports back.
#[repr(C)]
#[derive(StableAbi, Debug, Clone)]
pub struct FluidReportV1 {
    /// Values of the solver's own monitors, in the order of
    /// [`FluidV2::monitor_names`].
    pub monitors: RVec<f64>,
    /// The uniform body acceleration actually applied over the step
    /// (`body_force` plus what holding the mean momentum added).
    pub body_force: [f64; 3],
}

/// The ABI-stable fluid-solver trait object, version 1.
#[sabi_trait]
pub trait FluidV2: Send + Sync {
    /// Whether the solver takes the exchange source (two-way coupling).
    fn accepts_exchange(&self) -> RResult<bool, PluginError>;

    /// Names of the solver's own monitor columns.
    fn monitor_names(&self) -> RResult<RVec<RString>, PluginError>;

    /// Advance the fluid by one step.
    fn advance(&mut self, step: FluidStepV1<'_>) -> RResult<FluidReportV1, PluginError>;

    /// The current fields.
    fn fields(&self) -> RResult<FluidFieldsV1<'_>, PluginError>;

    /// The solver's stable step (CFL and viscous limits) for the given CFL
    /// number, at the fluid volume fraction `alpha_f` the next step starts
    /// from (cell centres; empty in one-way coupling: αf = 1).
    fn time_step_limit(&self, cfl: f64, alpha_f: RSlice<'_, f64>) -> RResult<TimeLimitV1, PluginError>;

    /// The solver's monitors (the columns of [`FluidV2::monitor_names`])
    /// of the current state, as if a step of size `dt` were about to be
    /// taken: what the monitor's row of step 0 shows.
    fn monitors(&self, dt: f64) -> RResult<RVec<f64>, PluginError>;

    /// The solver's complete state (everything the next step and
    /// [`FluidV2::fields`] depend on) as bytes, for a checkpoint.
    fn save_state(&self) -> RResult<RVec<u8>, PluginError>;

    /// Restore the state from [`FluidV2::save_state`]'s bytes; afterwards the
    /// solver must behave bitwise as the one that saved it.
    fn restore_state(&mut self, state: RSlice<'_, u8>) -> RResult<(), PluginError>;

    /// The model's configuration with every default filled in, as TOML.
    #[sabi(last_prefix_field)]
    fn config(&self) -> RResult<RString, PluginError>;
}

/// An owned fluid solver behind the interface.
pub type FluidV2Box = FluidV2_TO<'static, abi_stable::std_types::RBox<()>>;

/// Implement this in a plugin to provide a fluid solver; export it with
/// [`Registration::fluid`](crate::Registration::fluid).
pub trait FluidModel: Sized + Send + Sync + 'static {
    /// The name case files select it by.
    const NAME: &'static str;
    /// The model's own version.
    const VERSION: &'static str;
    /// One line: the method and its reference.
    const DESCRIPTION: &'static str;
    /// Build the solver from its setup.
    fn new(setup: &crate::Setup<'_>) -> Result<Self, PluginError>;
    /// The configuration with defaults filled in, as TOML text.
    fn config(&self) -> String;
    /// See [`FluidV2::accepts_exchange`].
    fn accepts_exchange(&self) -> bool;
    /// See [`FluidV2::monitor_names`].
    fn monitor_names(&self) -> Vec<String> {
        Vec::new()
    }
    /// See [`FluidV2::advance`]: the monitor values and the body force applied.
    fn advance(&mut self, step: &FluidStepV1<'_>) -> Result<(Vec<f64>, [f64; 3]), PluginError>;
    /// See [`FluidV2::fields`].
    fn fields(&self) -> FluidFieldsV1<'_>;
    /// See [`FluidV2::time_step_limit`]: (Δt, name).
    fn time_step_limit(&self, cfl: f64, alpha_f: &[f64]) -> (f64, String);
    /// See [`FluidV2::monitors`]; one value per name of
    /// [`FluidModel::monitor_names`] (none by default).
    fn monitors(&self, _dt: f64) -> Vec<f64> {
        Vec::new()
    }
    /// The memory the solver will hold for `setup`, computed without
    /// building it (see [`FootprintV1`]); `None` (the default) when the
    /// model does not say, which `mesoflow check` reports.
    fn footprint(_setup: &crate::Setup<'_>) -> Result<Option<FootprintV1>, PluginError> {
        Ok(None)
    }
    /// See [`FluidV2::save_state`]; by default the solver cannot be
    /// checkpointed.
    fn save_state(&self) -> Result<Vec<u8>, PluginError> {
        Err(PluginError::new(format!(
            "fluid model '{}' cannot be checkpointed (no save_state)",
            Self::NAME
        )))
    }
    /// See [`FluidV2::restore_state`].
    fn restore_state(&mut self, _state: &[u8]) -> Result<(), PluginError> {
        Err(PluginError::new(format!(
            "fluid model '{}' cannot be restored (no restore_state)",
            Self::NAME
        )))
    }
}

/// Wraps a [`FluidModel`] as a [`FluidV2`], catching panics.
pub struct FluidAdapter<M> {
    pub(crate) model: M,
    pub(crate) who: String,
}

impl<M: FluidModel> FluidV2 for FluidAdapter<M> {
    fn accepts_exchange(&self) -> RResult<bool, PluginError> {
        guard(&self.who, || Ok(self.model.accepts_exchange()))
    }

    fn monitor_names(&self) -> RResult<RVec<RString>, PluginError> {
        guard(&self.who, || {
            Ok(self.model.monitor_names().into_iter().map(RString::from).collect())
        })
    }

    fn advance(&mut self, step: FluidStepV1<'_>) -> RResult<FluidReportV1, PluginError> {
        let model = &mut self.model;
        guard(&self.who, || {
            let (monitors, body_force) = model.advance(&step)?;
            Ok(FluidReportV1 {
                monitors: monitors.into(),
                body_force,
            })
        })
    }

    fn fields(&self) -> RResult<FluidFieldsV1<'_>, PluginError> {
        guard(&self.who, || Ok(self.model.fields()))
    }

    fn time_step_limit(&self, cfl: f64, alpha_f: RSlice<'_, f64>) -> RResult<TimeLimitV1, PluginError> {
        guard(&self.who, || {
            let (dt, name) = self.model.time_step_limit(cfl, alpha_f.as_slice());
            Ok(TimeLimitV1 { dt, name: name.into() })
        })
    }

    fn monitors(&self, dt: f64) -> RResult<RVec<f64>, PluginError> {
        guard(&self.who, || {
            let m = self.model.monitors(dt);
            let names = self.model.monitor_names().len();
            if m.len() != names {
                return Err(PluginError::new(format!(
                    "monitors: {} values for {names} monitor names",
                    m.len()
                )));
            }
            Ok(m.into())
        })
    }

    fn save_state(&self) -> RResult<RVec<u8>, PluginError> {
        guard(&self.who, || Ok(self.model.save_state()?.into()))
    }

    fn restore_state(&mut self, state: RSlice<'_, u8>) -> RResult<(), PluginError> {
        let model = &mut self.model;
        guard(&self.who, || model.restore_state(state.as_slice()))
    }

    fn config(&self) -> RResult<RString, PluginError> {
        guard(&self.who, || Ok(RString::from(self.model.config())))
    }
}
