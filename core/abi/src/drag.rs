//! Drag laws: `DragV1`.
//!
//! A drag law returns, for every particle, the **implicit coefficient** β
//! and an **explicit remainder** so that the drag acceleration is
//!
//! ```text
//! a_drag = β (u_f − u_p) + rest
//! ```
//!
//! (OpenFOAM's `forceSuSp`, CFDEM's implicit force). With β the particle
//! integrator can treat drag exactly or implicitly and stay stable when
//! Δt ≫ 1/β. Linear (Stokes) drag is `β = 1/τp`, `rest = 0`.

use abi_stable::{
    sabi_trait,
    std_types::{RResult, RSlice, RSliceMut, RString},
    StableAbi,
};

use crate::guard::{check_len, guard};
use crate::types::{PluginError, Vec3Mut, Vec3Ref};

/// Inputs of one batched drag call (all arrays have one entry per
/// particle of the batch).
#[repr(C)]
#[derive(StableAbi, Debug, Clone, Copy)]
pub struct DragInputV1<'a> {
    /// Particle positions.
    pub position: Vec3Ref<'a>,
    /// Particle velocities u_p.
    pub velocity: Vec3Ref<'a>,
    /// Fluid velocity at the particle positions u_f[x_p].
    pub fluid_velocity: Vec3Ref<'a>,
    /// Fluid volume fraction at the particle positions α_f[x_p].
    pub alpha_f: RSlice<'a, f64>,
    /// Particle diameters.
    pub diameter: RSlice<'a, f64>,
    /// Particle density ρp.
    pub rho_p: f64,
    /// Fluid density ρf.
    pub rho_f: f64,
    /// Fluid kinematic viscosity ν.
    pub nu: f64,
}

/// Outputs of one batched drag call.
#[repr(C)]
#[derive(StableAbi, Debug)]
pub struct DragOutputV1<'a> {
    /// Implicit coefficient β per particle (1/time).
    pub beta: RSliceMut<'a, f64>,
    /// Explicit remainder of the drag acceleration per particle.
    pub rest: Vec3Mut<'a>,
}

/// The ABI-stable drag-law trait object, version 1.
#[sabi_trait]
pub trait DragV1: Send + Sync {
    /// Compute β and the explicit remainder for a batch of particles.
    fn compute(&self, input: DragInputV1<'_>, output: DragOutputV1<'_>) -> RResult<(), PluginError>;

    /// The model's configuration with every default filled in, as TOML.
    #[sabi(last_prefix_field)]
    fn config(&self) -> RResult<RString, PluginError>;
}

/// An owned drag model behind the interface.
pub type DragV1Box = DragV1_TO<'static, abi_stable::std_types::RBox<()>>;

/// Implement this in a plugin to provide a drag law; export it with
/// [`Registration::drag`](crate::Registration::drag).
pub trait DragModel: Sized + Send + Sync + 'static {
    /// The name case files select it by.
    const NAME: &'static str;
    /// The model's own version.
    const VERSION: &'static str;
    /// One line: the law and its reference.
    const DESCRIPTION: &'static str;

    /// Build the model from its setup (parse the configuration with
    /// [`ModelSetupV3::parse_config`](crate::ModelSetupV3::parse_config)).
    fn new(setup: &crate::Setup<'_>) -> Result<Self, PluginError>;

    /// The configuration with defaults filled in, as TOML text.
    fn config(&self) -> String;

    /// Fill `output` for the batch in `input` (equal lengths are checked
    /// before this is called).
    fn compute(&self, input: &DragInputV1<'_>, output: &mut DragOutputV1<'_>) -> Result<(), PluginError>;

    /// The memory the law will hold for `setup`, computed without building
    /// it. By default none: a drag law is called on batches whose arrays
    /// the runtime owns; one that keeps arrays of its own must say.
    fn footprint(_setup: &crate::Setup<'_>) -> Result<Option<crate::FootprintV1>, PluginError> {
        Ok(Some(crate::FootprintV1::default()))
    }
}

/// Wraps a [`DragModel`] as a [`DragV1`], catching panics.
pub struct DragAdapter<M> {
    pub(crate) model: M,
    pub(crate) who: String,
}

impl<M: DragModel> DragV1 for DragAdapter<M> {
    fn compute(&self, input: DragInputV1<'_>, mut output: DragOutputV1<'_>) -> RResult<(), PluginError> {
        guard(&self.who, || {
            let n = input.diameter.len();
            check_len("position", input.position.len(), n)?;
            check_len("velocity", input.velocity.len(), n)?;
            check_len("fluid_velocity", input.fluid_velocity.len(), n)?;
            check_len("alpha_f", Some(input.alpha_f.len()), n)?;
            check_len("beta", Some(output.beta.len()), n)?;
            check_len("rest", output.rest.len(), n)?;
            self.model.compute(&input, &mut output)
        })
    }

    fn config(&self) -> RResult<RString, PluginError> {
        guard(&self.who, || Ok(RString::from(self.model.config())))
    }
}
