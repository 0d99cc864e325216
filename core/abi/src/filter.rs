//! Filter kernels: `FilterV1`.
//!
//! A filter smooths cell-centred fields on the scene's mesh in place (the
//! particle volume fraction and the exchange source after trilinear
//! deposition). It must conserve the sum of each field exactly (to
//! round-off) and report the per-direction variance it applies. The
//! runtime does not read that variance today: a filter that wants to count
//! the variance trilinear deposition already adds (Δx²/6 per direction, as
//! `gaussian` does) accounts for it itself; the report is for tools and
//! tests that check the kernel's width.

use abi_stable::{
    sabi_trait,
    std_types::{RResult, RSliceMut, RString},
};

use crate::guard::guard;
use crate::types::PluginError;

/// The ABI-stable filter trait object, version 1.
#[sabi_trait]
pub trait FilterV1: Send + Sync {
    /// Filter `n_fields` cell-centred fields stored one after the other in
    /// `fields` (each `mesh.n_cells()` long), in place.
    fn apply(&self, fields: RSliceMut<'_, f64>, n_fields: usize) -> RResult<(), PluginError>;

    /// The per-direction variance σ² of the kernel applied (length²).
    fn variance(&self) -> RResult<[f64; 3], PluginError>;

    /// The model's configuration with every default filled in, as TOML.
    #[sabi(last_prefix_field)]
    fn config(&self) -> RResult<RString, PluginError>;
}

/// An owned filter behind the interface.
pub type FilterV1Box = FilterV1_TO<'static, abi_stable::std_types::RBox<()>>;

/// Implement this in a plugin to provide a filter kernel; export it with
/// [`Registration::filter`](crate::Registration::filter).
pub trait FilterModel: Sized + Send + Sync + 'static {
    /// The name case files select it by.
    const NAME: &'static str;
    /// The model's own version.
    const VERSION: &'static str;
    /// One line: the kernel and its reference.
    const DESCRIPTION: &'static str;
    /// Build the filter from its setup.
    fn new(setup: &crate::Setup<'_>) -> Result<Self, PluginError>;
    /// The configuration with defaults filled in, as TOML text.
    fn config(&self) -> String;
    /// See [`FilterV1::apply`] (the length is checked before).
    fn apply(&self, fields: &mut [f64], n_fields: usize) -> Result<(), PluginError>;
    /// See [`FilterV1::variance`].
    fn variance(&self) -> [f64; 3];
    /// The memory the model will hold for `setup`, computed without
    /// building it (see [`FootprintV1`](crate::FootprintV1)); `None` (the
    /// default) when the model does not say, which `mesoflow check` reports.
    fn footprint(_setup: &crate::Setup<'_>) -> Result<Option<crate::FootprintV1>, PluginError> {
        Ok(None)
    }
}

/// Wraps a [`FilterModel`] as a [`FilterV1`], catching panics.
pub struct FilterAdapter<M> {
    pub(crate) model: M,
    pub(crate) who: String,
    pub(crate) n_cells: usize,
}

impl<M: FilterModel> FilterV1 for FilterAdapter<M> {
    fn apply(&self, mut fields: RSliceMut<'_, f64>, n_fields: usize) -> RResult<(), PluginError> {
        guard(&self.who, || {
            crate::guard::check_len("fields", Some(fields.len()), n_fields * self.n_cells)?;
            self.model.apply(fields.as_mut_slice(), n_fields)
        })
    }

    fn variance(&self) -> RResult<[f64; 3], PluginError> {
        guard(&self.who, || Ok(self.model.variance()))
    }

    fn config(&self) -> RResult<RString, PluginError> {
        guard(&self.who, || Ok(RString::from(self.model.config())))
    }
}
