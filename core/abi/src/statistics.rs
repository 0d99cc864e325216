//! Statistics: `StatisticsV1`.
//!
//! A statistics model is sampled by the runtime at its interval with a
//! read-only snapshot of the particles and fields, accumulates what it
//! needs, and returns tables that the runtime writes as CSV under
//! `stats/` (one file per table, header row).

use abi_stable::{
    sabi_trait,
    std_types::{RResult, RSlice, RString, RVec},
    StableAbi,
};

use crate::export::guard;
use crate::fluid::FluidFieldsV1;
use crate::types::{PluginError, Vec3Ref};

/// A read-only view of the simulation state at one sampling time.
#[repr(C)]
#[derive(StableAbi, Debug, Clone, Copy)]
pub struct SnapshotV1<'a> {
    /// Simulation time.
    pub time: f64,
    /// Step number.
    pub step: u64,
    /// Particle ids.
    pub id: RSlice<'a, u64>,
    /// Particle positions.
    pub position: Vec3Ref<'a>,
    /// Particle velocities.
    pub velocity: Vec3Ref<'a>,
    /// Particle diameters.
    pub diameter: RSlice<'a, f64>,
    /// The fluid velocity interpolated at the particles (the one their
    /// drag sees; empty when the fluid has no velocity field).
    pub fluid_velocity_at_particles: Vec3Ref<'a>,
    /// Particle volume fraction at cell centres (filtered; may be empty).
    pub alpha_p: RSlice<'a, f64>,
    /// The fluid's fields.
    pub fluid: FluidFieldsV1<'a>,
}

/// One statistic as a table: `values` holds the rows one after the other.
#[repr(C)]
#[derive(StableAbi, Debug, Clone)]
pub struct TableV1 {
    /// File stem under `stats/`.
    pub name: RString,
    /// Column names.
    pub columns: RVec<RString>,
    /// Row-major values, `columns.len()` per row.
    pub values: RVec<f64>,
}

/// The ABI-stable statistics trait object, version 1.
#[sabi_trait]
pub trait StatisticsV1: Send + Sync {
    /// Accumulate one snapshot.
    fn sample(&mut self, snapshot: SnapshotV1<'_>) -> RResult<(), PluginError>;

    /// The statistics accumulated so far.
    fn tables(&self) -> RResult<RVec<TableV1>, PluginError>;

    /// The model's configuration with every default filled in, as TOML.
    #[sabi(last_prefix_field)]
    fn config(&self) -> RResult<RString, PluginError>;
}

/// An owned statistics model behind the interface.
pub type StatisticsV1Box = StatisticsV1_TO<'static, abi_stable::std_types::RBox<()>>;

/// Implement this in a plugin to provide statistics; export it with
/// [`Registration::statistics`](crate::Registration::statistics).
pub trait StatisticsModel: Sized + Send + Sync + 'static {
    /// The name case files select it by.
    const NAME: &'static str;
    /// The model's own version.
    const VERSION: &'static str;
    /// One line: what it measures and its reference.
    const DESCRIPTION: &'static str;
    /// Build the model from its setup.
    fn new(setup: &crate::Setup<'_>) -> Result<Self, PluginError>;
    /// The configuration with defaults filled in, as TOML text.
    fn config(&self) -> String;
    /// See [`StatisticsV1::sample`].
    fn sample(&mut self, snapshot: &SnapshotV1<'_>) -> Result<(), PluginError>;
    /// See [`StatisticsV1::tables`].
    fn tables(&self) -> Result<Vec<TableV1>, PluginError>;
}

/// Wraps a [`StatisticsModel`] as a [`StatisticsV1`], catching panics.
pub struct StatisticsAdapter<M> {
    pub(crate) model: M,
    pub(crate) who: String,
}

impl<M: StatisticsModel> StatisticsV1 for StatisticsAdapter<M> {
    fn sample(&mut self, snapshot: SnapshotV1<'_>) -> RResult<(), PluginError> {
        let model = &mut self.model;
        guard(&self.who, || model.sample(&snapshot))
    }

    fn tables(&self) -> RResult<RVec<TableV1>, PluginError> {
        guard(&self.who, || Ok(self.model.tables()?.into()))
    }

    fn config(&self) -> RResult<RString, PluginError> {
        guard(&self.who, || Ok(RString::from(self.model.config())))
    }
}
