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

use crate::fluid::FluidFieldsV1;
use crate::guard::guard;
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
    /// The fluid velocity interpolated at each particle's position, both
    /// at the snapshot's time (the fluid after the step at the particles'
    /// final positions, in the order of the other particle arrays; the one
    /// the next step's first drag evaluation sees; zero when the fluid has
    /// no velocity field).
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

/// An Eulerian field a statistics model derives from a snapshot, written
/// by the runtime beside the fluid's fields (HDF5 + XDMF).
#[repr(C)]
#[derive(StableAbi, Debug, Clone)]
pub struct FieldV1 {
    /// Dataset name.
    pub name: RString,
    /// Components per cell: 1 (scalar) or 3 (vector).
    pub components: u32,
    /// Values at the cell centres, x fastest, components innermost:
    /// `components × cells` of them.
    pub values: RVec<f64>,
}

/// The ABI-stable statistics trait object, version 1.
#[sabi_trait]
pub trait StatisticsV1: Send + Sync {
    /// Accumulate one snapshot.
    fn sample(&mut self, snapshot: SnapshotV1<'_>) -> RResult<(), PluginError>;

    /// The statistics accumulated so far.
    fn tables(&self) -> RResult<RVec<TableV1>, PluginError>;

    /// Eulerian fields derived from this snapshot (none: empty), written
    /// with the field output.
    fn fields(&self, snapshot: SnapshotV1<'_>) -> RResult<RVec<FieldV1>, PluginError>;

    /// The accumulators as bytes, for a checkpoint.
    fn save_state(&self) -> RResult<RVec<u8>, PluginError>;

    /// Restore the accumulators from [`StatisticsV1::save_state`]'s bytes.
    fn restore_state(&mut self, state: RSlice<'_, u8>) -> RResult<(), PluginError>;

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
    /// See [`StatisticsV1::fields`]; by default none.
    fn fields(&self, _snapshot: &SnapshotV1<'_>) -> Result<Vec<FieldV1>, PluginError> {
        Ok(Vec::new())
    }
    /// See [`StatisticsV1::save_state`]; by default the model cannot be
    /// checkpointed.
    fn save_state(&self) -> Result<Vec<u8>, PluginError> {
        Err(PluginError::new(format!(
            "statistics model '{}' cannot be checkpointed (no save_state)",
            Self::NAME
        )))
    }
    /// See [`StatisticsV1::restore_state`].
    fn restore_state(&mut self, _state: &[u8]) -> Result<(), PluginError> {
        Err(PluginError::new(format!(
            "statistics model '{}' cannot be restored (no restore_state)",
            Self::NAME
        )))
    }
    /// The memory the model will hold at most (work arrays of a sample included) for `setup`, computed without
    /// building it (see [`FootprintV1`](crate::FootprintV1)); `None` (the
    /// default) when the model does not say, which `mesoflow check` reports.
    fn footprint(_setup: &crate::Setup<'_>) -> Result<Option<crate::FootprintV1>, PluginError> {
        Ok(None)
    }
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

    fn fields(&self, snapshot: SnapshotV1<'_>) -> RResult<RVec<FieldV1>, PluginError> {
        guard(&self.who, || Ok(self.model.fields(&snapshot)?.into()))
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
