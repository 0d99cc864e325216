//! Collision models: `CollisionV2`.
//!
//! The runtime does the broad phase (cell list over particles sorted by
//! cell) and hands the model the **pair list** of one batch in one call. It
//! also owns the per-contact history (e.g. the tangential spring of a
//! Cundall–Strack model): a model declares how many `f64` it keeps per
//! contact, the runtime keys them by the pair of particle ids, carries them
//! across steps and checkpoints them. The runtime sums the model's results
//! into the particles in a fixed order, so results do not depend on the
//! number of threads.
//!
//! ## The contract: a model integrates its contacts over the step
//!
//! The model is called **once per particle step** with the state at its
//! start, and returns for each pair what the contact does to the pair
//! *over the step* `[t, t + Δt]`:
//!
//! * `force` — the mean force, F̄ = (1/Δt) ∫ F dt: the velocity of i
//!   changes by F̄ Δt / mᵢ;
//! * `displacement_force` — the constant force that would move i as the
//!   contact does, F̂ = (2/Δt²) ∫ (Δt − s) F(s) ds: the position of i
//!   changes by F̂ Δt² / (2 mᵢ);
//! * the mean torques, and the history at the end of the step.
//!
//! The runtime adds F̄ and F̂ to the other forces of its integrator. A model
//! that knows its contact law integrates the pair's relative motion over the
//! step as exactly as it can (the `soft-sphere` model solves the linear
//! spring–dashpot in closed form, so a binary collision gets the exact
//! restitution and duration at any Δt below τcol); a model that only knows
//! a force at an instant may return that force in both and is then first
//! order. Pairs handed in include those that are apart but close enough to
//! touch within the step (the runtime predicts the contact start from the
//! relative velocity along the line of centres).

use abi_stable::{
    sabi_trait,
    std_types::{RResult, RSlice, RSliceMut, RString, RVec},
    StableAbi,
};

use crate::guard::{check_len, guard};
use crate::types::{FootprintV1, PluginError, TimeLimitV1, Vec3Mut, Vec3Ref};

/// Inputs of one batched collision call.
#[repr(C)]
#[derive(StableAbi, Debug, Clone, Copy)]
pub struct CollisionInputV1<'a> {
    /// Index of the first particle of each pair into the particle arrays.
    pub pair_i: RSlice<'a, u32>,
    /// Index of the second particle of each pair.
    pub pair_j: RSlice<'a, u32>,
    /// Separation x_j − x_i per pair (minimum periodic image).
    pub separation: Vec3Ref<'a>,
    /// Particle velocities (all particles).
    pub velocity: Vec3Ref<'a>,
    /// Particle angular velocities (all particles).
    pub angular_velocity: Vec3Ref<'a>,
    /// Particle diameters (all particles).
    pub diameter: RSlice<'a, f64>,
    /// Particle masses (all particles).
    pub mass: RSlice<'a, f64>,
    /// The particle step size: the model integrates each contact over it.
    pub dt: f64,
}

/// Outputs of one batched collision call, one entry per pair.
#[repr(C)]
#[derive(StableAbi, Debug)]
pub struct CollisionOutputV1<'a> {
    /// Mean contact force on particle i from j over the step (j receives
    /// the opposite): the velocity change of i is `force` Δt / mᵢ.
    pub force: Vec3Mut<'a>,
    /// The constant force that displaces i as the contact does over the
    /// step: the position change of i is `displacement_force` Δt² / (2 mᵢ)
    /// (j receives the opposite).
    pub displacement_force: Vec3Mut<'a>,
    /// Mean torque on particle i over the step.
    pub torque_i: Vec3Mut<'a>,
    /// Mean torque on particle j over the step.
    pub torque_j: Vec3Mut<'a>,
    /// Contact history, `history_len` values per pair: on input its value
    /// at the start of the step (zero for a new contact), on output its
    /// value at the end of the step (all zero: the contact has ended).
    /// Pairs are oriented so that id(i) < id(j) always.
    pub history: RSliceMut<'a, f64>,
}

/// What the collision model's time-step limit may depend on.
#[repr(C)]
#[derive(StableAbi, Debug, Clone, Copy)]
pub struct CollisionScalesV1 {
    /// Smallest particle diameter.
    pub min_diameter: f64,
    /// Smallest particle mass.
    pub min_mass: f64,
    /// Largest particle velocity fluctuation (about the mean).
    pub max_fluctuation: f64,
    /// The fluid step size.
    pub fluid_dt: f64,
}

/// The ABI-stable collision-model trait object, version 1.
#[sabi_trait]
pub trait CollisionV2: Send + Sync {
    /// Number of history values kept per contact.
    fn history_len(&self) -> RResult<usize, PluginError>;

    /// The model's stable particle step.
    fn time_step_limit(&self, scales: CollisionScalesV1) -> RResult<TimeLimitV1, PluginError>;

    /// What each contact of a batch of pairs does over the step (see the
    /// module documentation).
    fn compute(&self, input: CollisionInputV1<'_>, output: CollisionOutputV1<'_>) -> RResult<(), PluginError>;

    /// Advice on the model's settings for a scene, one line each (e.g.
    /// how far contacts at `approach_speed` overlap): what `mesoflow
    /// check` prints, so that the runtime never reads the model's keys.
    fn advice(&self, scales: CollisionScalesV1, approach_speed: f64) -> RResult<RVec<RString>, PluginError>;

    /// The model's configuration with every default filled in, as TOML.
    #[sabi(last_prefix_field)]
    fn config(&self) -> RResult<RString, PluginError>;
}

/// An owned collision model behind the interface.
pub type CollisionV2Box = CollisionV2_TO<'static, abi_stable::std_types::RBox<()>>;

/// Implement this in a plugin to provide a collision model; export it with
/// [`Registration::collision`](crate::Registration::collision).
pub trait CollisionModel: Sized + Send + Sync + 'static {
    /// The name case files select it by.
    const NAME: &'static str;
    /// The model's own version.
    const VERSION: &'static str;
    /// One line: the model and its reference.
    const DESCRIPTION: &'static str;
    /// Build the model from its setup.
    fn new(setup: &crate::Setup<'_>) -> Result<Self, PluginError>;
    /// The configuration with defaults filled in, as TOML text.
    fn config(&self) -> String;
    /// See [`CollisionV2::history_len`].
    fn history_len(&self) -> usize;
    /// See [`CollisionV2::time_step_limit`]: (Δt, name).
    fn time_step_limit(&self, scales: &CollisionScalesV1) -> (f64, String);
    /// See [`CollisionV2::compute`] (lengths are checked before).
    fn compute(&self, input: &CollisionInputV1<'_>, output: &mut CollisionOutputV1<'_>) -> Result<(), PluginError>;
    /// See [`CollisionV2::advice`] (none by default).
    fn advice(&self, _scales: &CollisionScalesV1, _approach_speed: f64) -> Vec<String> {
        Vec::new()
    }
    /// The memory the model will hold for `setup`, computed without
    /// building it. By default none: the runtime keeps the pair list and
    /// the contact history; a model that keeps arrays of its own must say.
    fn footprint(_setup: &crate::Setup<'_>) -> Result<Option<FootprintV1>, PluginError> {
        Ok(Some(FootprintV1::default()))
    }
}

/// Wraps a [`CollisionModel`] as a [`CollisionV2`], catching panics.
pub struct CollisionAdapter<M> {
    pub(crate) model: M,
    pub(crate) who: String,
}

impl<M: CollisionModel> CollisionV2 for CollisionAdapter<M> {
    fn history_len(&self) -> RResult<usize, PluginError> {
        guard(&self.who, || Ok(self.model.history_len()))
    }

    fn time_step_limit(&self, scales: CollisionScalesV1) -> RResult<TimeLimitV1, PluginError> {
        guard(&self.who, || {
            let (dt, name) = self.model.time_step_limit(&scales);
            Ok(TimeLimitV1 { dt, name: name.into() })
        })
    }

    fn compute(&self, input: CollisionInputV1<'_>, mut output: CollisionOutputV1<'_>) -> RResult<(), PluginError> {
        guard(&self.who, || {
            let n = input.pair_i.len();
            check_len("pair_j", Some(input.pair_j.len()), n)?;
            check_len("separation", input.separation.len(), n)?;
            check_len("force", output.force.len(), n)?;
            check_len("displacement_force", output.displacement_force.len(), n)?;
            check_len("torque_i", output.torque_i.len(), n)?;
            check_len("torque_j", output.torque_j.len(), n)?;
            check_len("history", Some(output.history.len()), n * self.model.history_len())?;
            let np = input.diameter.len();
            check_len("mass", Some(input.mass.len()), np)?;
            check_len("velocity", input.velocity.len(), np)?;
            check_len("angular_velocity", input.angular_velocity.len(), np)?;
            if let Some(bad) = input
                .pair_i
                .iter()
                .chain(input.pair_j.iter())
                .find(|&&p| p as usize >= np)
            {
                return Err(PluginError::new(format!(
                    "pair index {bad} out of range for {np} particles"
                )));
            }
            self.model.compute(&input, &mut output)
        })
    }

    fn advice(&self, scales: CollisionScalesV1, approach_speed: f64) -> RResult<RVec<RString>, PluginError> {
        guard(&self.who, || {
            Ok(self
                .model
                .advice(&scales, approach_speed)
                .into_iter()
                .map(RString::from)
                .collect())
        })
    }

    fn config(&self) -> RResult<RString, PluginError> {
        guard(&self.who, || Ok(RString::from(self.model.config())))
    }
}
