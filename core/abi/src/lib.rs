//! # mesoflow-abi — the plugin interface of mesoflow
//!
//! Everything a model plugin needs, and nothing more: `abi_stable`, `serde`
//! and `toml`. A plugin is a `cdylib` that depends on this crate, implements
//! one or more of the plugin-side model traits ([`DragModel`],
//! [`FluidModel`], [`CollisionModel`], [`FilterModel`],
//! [`StatisticsModel`]) and exports them with [`export_plugin!`]:
//!
//! ```ignore
//! mesoflow_abi::export_plugin! {
//!     name = "my-drag",
//!     models = [mesoflow_abi::Registration::drag::<MyDrag>()],
//! }
//! ```
//!
//! ## How the interface stays stable
//!
//! * A tiny C-ABI symbol, [`Declaration`] (`MESOFLOW_PLUGIN_DECLARATION`),
//!   carries a magic tag, [`INTERFACE_VERSION`] and the plugin's name. The
//!   runtime reads it with `libloading` *before* anything else and refuses a
//!   library whose version differs, with a one-line message.
//! * The root module [`PluginMod`] is then checked by `abi_stable`'s layout
//!   checker. The root module is **frozen**: an interface version, the
//!   manifest and one factory per model trait. Model traits are versioned
//!   by name (`DragV1`, later `DragV2`); a new trait version comes with a new
//!   interface version rather than silently appended fields.
//! * Every call crosses the boundary **batched**: whole structure-of-arrays
//!   views ([`Vec3Ref`], [`RSlice`](abi_stable::std_types::RSlice)), never one
//!   call per particle.
//! * **No unwinding** crosses the boundary: the adapters generated for the
//!   plugin-side traits catch every panic and turn it into a
//!   [`PluginError`] naming the plugin and the model.
//! * **The runtime owns the threads**: plugins are called from the runtime's
//!   pool on chunks, and may parallelise internally only through
//!   [`HostV2::par_for`], which runs on the runtime's pool.
//!
//! ## Symbols
//!
//! | symbol | meaning | unit (SI case) |
//! |---|---|---|
//! | `tau_p` | particle response time ρp dp²/(18 ρf ν) | s |
//! | `d_p` | particle diameter | m |
//! | `rho_p`, `rho_f` | particle and fluid density | kg/m³ |
//! | `nu` | fluid kinematic viscosity | m²/s |
//! | `alpha_p`, `alpha_f` | particle and fluid volume fraction | – |
//! | `beta` | implicit drag coefficient in a = β (uf − up) + rest | 1/s |
#![warn(missing_docs)]
// `#[sabi_trait]` (abi_stable 0.11) generates impls inside a const block.
#![allow(non_local_definitions)]

pub mod cell_state;
mod collision;
mod comm;
mod drag;
pub mod export;
mod filter;
mod fluid;
mod guard;
pub mod periodic;
mod statistics;
mod types;

pub use abi_stable;
pub use cell_state::{encode_cells, CellState};
pub use collision::*;
pub use comm::*;
pub use drag::*;
pub use export::{Registration, Setup};
pub use filter::*;
pub use fluid::*;
pub use statistics::*;
pub use types::*;

use abi_stable::{
    declare_root_module_statics,
    library::RootModule,
    package_version_strings,
    sabi_types::VersionStrings,
    std_types::{ROption, RResult, RStr, RVec},
    StableAbi,
};

/// The version of the plugin interface. A plugin built against another
/// version is refused before its root module is touched.
pub const INTERFACE_VERSION: u32 = 3;

/// Name of the C-ABI symbol holding the plugin's [`Declaration`].
pub const DECLARATION_SYMBOL: &str = "MESOFLOW_PLUGIN_DECLARATION";

/// The magic tag that opens every [`Declaration`].
pub const DECLARATION_MAGIC: [u8; 8] = *b"MESOFLOW";

/// Longest plugin name a [`Declaration`] can carry (bytes, without the NUL).
pub const MAX_PLUGIN_NAME: usize = 63;

/// The tiny C-ABI record every plugin exports as
/// `MESOFLOW_PLUGIN_DECLARATION`, read by the loader before the full
/// `abi_stable` layout check.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct Declaration {
    /// Always [`DECLARATION_MAGIC`].
    pub magic: [u8; 8],
    /// The [`INTERFACE_VERSION`] the plugin was built against.
    pub interface_version: u32,
    /// The plugin's name, NUL-padded UTF-8.
    pub name: [u8; MAX_PLUGIN_NAME + 1],
}

impl Declaration {
    /// The declaration of a plugin called `name`, built against this
    /// interface version. Names longer than [`MAX_PLUGIN_NAME`] bytes fail
    /// to compile (the declaration is built in a `static`).
    pub const fn new(name: &str) -> Self {
        let bytes = name.as_bytes();
        assert!(bytes.len() <= MAX_PLUGIN_NAME, "plugin name too long");
        let mut out = [0u8; MAX_PLUGIN_NAME + 1];
        let mut i = 0;
        while i < bytes.len() {
            out[i] = bytes[i];
            i += 1;
        }
        Declaration {
            magic: DECLARATION_MAGIC,
            interface_version: INTERFACE_VERSION,
            name: out,
        }
    }

    /// The plugin's name, up to the first NUL (lossy on invalid UTF-8).
    pub fn name(&self) -> String {
        let end = self.name.iter().position(|&b| b == 0).unwrap_or(self.name.len());
        String::from_utf8_lossy(&self.name[..end]).into_owned()
    }
}

/// Factory signature shared by every model kind: the model's name and its
/// setup (configuration text, scene, host services).
pub type Factory<T> = extern "C" fn(RStr<'_>, &ModelSetupV3<'_>) -> RResult<T, PluginError>;

/// The root module of a plugin library. Frozen: see the crate docs.
#[repr(C)]
#[derive(StableAbi)]
#[sabi(kind(Prefix(prefix_ref = PluginModRef)))]
#[sabi(missing_field(panic))]
pub struct PluginMod {
    /// The [`INTERFACE_VERSION`] the plugin was built against.
    pub interface_version: u32,
    /// The plugin's name (the same as in its [`Declaration`]).
    pub plugin_name: RStr<'static>,
    /// Every model the plugin provides.
    pub manifest: extern "C" fn() -> RResult<RVec<ModelInfo>, PluginError>,
    /// Creates a fluid solver by name.
    pub new_fluid_v2: extern "C" fn(RStr<'_>, &ModelSetupV3<'_>) -> RResult<FluidV2Box, PluginError>,
    /// Creates a drag law by name.
    pub new_drag_v1: extern "C" fn(RStr<'_>, &ModelSetupV3<'_>) -> RResult<DragV1Box, PluginError>,
    /// Creates a collision model by name.
    pub new_collision_v2: extern "C" fn(RStr<'_>, &ModelSetupV3<'_>) -> RResult<CollisionV2Box, PluginError>,
    /// Creates a filter kernel by name.
    pub new_filter_v1: extern "C" fn(RStr<'_>, &ModelSetupV3<'_>) -> RResult<FilterV1Box, PluginError>,
    /// Creates a statistics model by name.
    pub new_statistics_v1: extern "C" fn(RStr<'_>, &ModelSetupV3<'_>) -> RResult<StatisticsV1Box, PluginError>,
    /// The memory a model of this kind and name would hold for a setup,
    /// computed without building it (`RNone`: the model does not say).
    #[sabi(last_prefix_field)]
    pub footprint_v2:
        extern "C" fn(ModelKind, RStr<'_>, &ModelSetupV3<'_>) -> RResult<ROption<FootprintV1>, PluginError>,
}

impl RootModule for PluginModRef {
    declare_root_module_statics! {PluginModRef}
    const BASE_NAME: &'static str = "mesoflow_plugin";
    const NAME: &'static str = "mesoflow_plugin";
    const VERSION_STRINGS: VersionStrings = package_version_strings!();
}
