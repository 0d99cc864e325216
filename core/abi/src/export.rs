//! The plugin side of the boundary: model registrations and the
//! [`export_plugin!`](crate::export_plugin) macro that builds the root
//! module. The panic guard and the strict configuration parser live in
//! the leaf module `guard`, which the trait files use too (re-exported
//! here under their old paths).

use abi_stable::{
    sabi_trait::TD_Opaque,
    std_types::{ROption, RResult, RStr, RVec},
};

pub use crate::guard::{guard, parse_config};

use crate::collision::{CollisionAdapter, CollisionModel, CollisionV2Box, CollisionV2_TO};
use crate::drag::{DragAdapter, DragModel, DragV1Box, DragV1_TO};
use crate::filter::{FilterAdapter, FilterModel, FilterV1Box, FilterV1_TO};
use crate::fluid::{FluidAdapter, FluidModel, FluidV2Box, FluidV2_TO};
use crate::statistics::{StatisticsAdapter, StatisticsModel, StatisticsV1Box, StatisticsV1_TO};
use crate::types::{FootprintV1, ModelInfo, ModelKind, ModelSetupV3, PluginError};
use crate::{PluginMod, PluginModRef, INTERFACE_VERSION};

/// What a model's constructor receives (an alias of [`ModelSetupV3`]).
pub type Setup<'a> = ModelSetupV3<'a>;

type Maker<T> = fn(&ModelSetupV3<'_>, String) -> Result<T, PluginError>;

enum Make {
    Fluid(Maker<FluidV2Box>),
    Drag(Maker<DragV1Box>),
    Collision(Maker<CollisionV2Box>),
    Filter(Maker<FilterV1Box>),
    Statistics(Maker<StatisticsV1Box>),
}

type Footprint = fn(&ModelSetupV3<'_>) -> Result<Option<FootprintV1>, PluginError>;

/// One model a plugin exports: its metadata, its constructor and its
/// memory footprint.
pub struct Registration {
    name: &'static str,
    version: &'static str,
    description: &'static str,
    make: Make,
    footprint: Footprint,
}

impl Registration {
    /// Register a [`FluidModel`].
    pub fn fluid<M: FluidModel>() -> Self {
        Registration {
            name: M::NAME,
            version: M::VERSION,
            description: M::DESCRIPTION,
            footprint: M::footprint,
            make: Make::Fluid(|setup, who| {
                let model = M::new(setup)?;
                Ok(FluidV2_TO::from_value(FluidAdapter { model, who }, TD_Opaque))
            }),
        }
    }

    /// Register a [`DragModel`].
    pub fn drag<M: DragModel>() -> Self {
        Registration {
            name: M::NAME,
            version: M::VERSION,
            description: M::DESCRIPTION,
            footprint: M::footprint,
            make: Make::Drag(|setup, who| {
                let model = M::new(setup)?;
                Ok(DragV1_TO::from_value(DragAdapter { model, who }, TD_Opaque))
            }),
        }
    }

    /// Register a [`CollisionModel`].
    pub fn collision<M: CollisionModel>() -> Self {
        Registration {
            name: M::NAME,
            version: M::VERSION,
            description: M::DESCRIPTION,
            footprint: M::footprint,
            make: Make::Collision(|setup, who| {
                let model = M::new(setup)?;
                Ok(CollisionV2_TO::from_value(CollisionAdapter { model, who }, TD_Opaque))
            }),
        }
    }

    /// Register a [`FilterModel`].
    pub fn filter<M: FilterModel>() -> Self {
        Registration {
            name: M::NAME,
            version: M::VERSION,
            description: M::DESCRIPTION,
            footprint: M::footprint,
            make: Make::Filter(|setup, who| {
                let model = M::new(setup)?;
                let n_cells = setup.scene.mesh.n_cells();
                Ok(FilterV1_TO::from_value(
                    FilterAdapter { model, who, n_cells },
                    TD_Opaque,
                ))
            }),
        }
    }

    /// Register a [`StatisticsModel`].
    pub fn statistics<M: StatisticsModel>() -> Self {
        Registration {
            name: M::NAME,
            version: M::VERSION,
            description: M::DESCRIPTION,
            footprint: M::footprint,
            make: Make::Statistics(|setup, who| {
                let model = M::new(setup)?;
                Ok(StatisticsV1_TO::from_value(StatisticsAdapter { model, who }, TD_Opaque))
            }),
        }
    }

    fn kind(&self) -> ModelKind {
        match self.make {
            Make::Fluid(_) => ModelKind::Fluid,
            Make::Drag(_) => ModelKind::Drag,
            Make::Collision(_) => ModelKind::Collision,
            Make::Filter(_) => ModelKind::Filter,
            Make::Statistics(_) => ModelKind::Statistics,
        }
    }
}

/// Implemented by [`export_plugin!`](crate::export_plugin) for the plugin.
pub trait PluginDef {
    /// The plugin's name.
    const NAME: &'static str;
    /// Its models.
    fn models() -> Vec<Registration>;
}

extern "C" fn manifest<P: PluginDef>() -> RResult<RVec<ModelInfo>, PluginError> {
    guard(&format!("plugin '{}'", P::NAME), || {
        Ok(P::models()
            .iter()
            .map(|r| ModelInfo {
                name: r.name.into(),
                kind: r.kind(),
                version: r.version.into(),
                description: r.description.into(),
            })
            .collect())
    })
}

fn create<P: PluginDef, T>(
    kind: ModelKind,
    name: RStr<'_>,
    setup: &ModelSetupV3<'_>,
    pick: fn(&Make) -> Option<Maker<T>>,
) -> RResult<T, PluginError> {
    let who = format!("plugin '{}', {} model '{}'", P::NAME, kind, name.as_str());
    guard(&who.clone(), || {
        let models = P::models();
        let maker = models
            .iter()
            .filter(|r| r.name == name.as_str())
            .find_map(|r| pick(&r.make))
            .ok_or_else(|| PluginError::new(format!("{who}: no such model in this plugin")))?;
        maker(setup, who.clone())
    })
}

extern "C" fn new_fluid<P: PluginDef>(name: RStr<'_>, setup: &ModelSetupV3<'_>) -> RResult<FluidV2Box, PluginError> {
    create::<P, _>(ModelKind::Fluid, name, setup, |m| match m {
        Make::Fluid(f) => Some(*f),
        _ => None,
    })
}

extern "C" fn new_drag<P: PluginDef>(name: RStr<'_>, setup: &ModelSetupV3<'_>) -> RResult<DragV1Box, PluginError> {
    create::<P, _>(ModelKind::Drag, name, setup, |m| match m {
        Make::Drag(f) => Some(*f),
        _ => None,
    })
}

extern "C" fn new_collision<P: PluginDef>(
    name: RStr<'_>,
    setup: &ModelSetupV3<'_>,
) -> RResult<CollisionV2Box, PluginError> {
    create::<P, _>(ModelKind::Collision, name, setup, |m| match m {
        Make::Collision(f) => Some(*f),
        _ => None,
    })
}

extern "C" fn new_filter<P: PluginDef>(name: RStr<'_>, setup: &ModelSetupV3<'_>) -> RResult<FilterV1Box, PluginError> {
    create::<P, _>(ModelKind::Filter, name, setup, |m| match m {
        Make::Filter(f) => Some(*f),
        _ => None,
    })
}

extern "C" fn new_statistics<P: PluginDef>(
    name: RStr<'_>,
    setup: &ModelSetupV3<'_>,
) -> RResult<StatisticsV1Box, PluginError> {
    create::<P, _>(ModelKind::Statistics, name, setup, |m| match m {
        Make::Statistics(f) => Some(*f),
        _ => None,
    })
}

extern "C" fn footprint<P: PluginDef>(
    kind: ModelKind,
    name: RStr<'_>,
    setup: &ModelSetupV3<'_>,
) -> RResult<ROption<FootprintV1>, PluginError> {
    let who = format!("plugin '{}', {} model '{}'", P::NAME, kind, name.as_str());
    guard(&who.clone(), || {
        let models = P::models();
        let r = models
            .iter()
            .find(|r| r.name == name.as_str() && r.kind() == kind)
            .ok_or_else(|| PluginError::new(format!("{who}: no such model in this plugin")))?;
        Ok((r.footprint)(setup)?.into())
    })
}

/// The root module for plugin `P` (called by the code
/// [`export_plugin!`](crate::export_plugin) generates).
pub fn root_module<P: PluginDef>() -> PluginModRef {
    use abi_stable::prefix_type::PrefixTypeTrait;
    PluginMod {
        interface_version: INTERFACE_VERSION,
        plugin_name: RStr::from_str(P::NAME),
        manifest: manifest::<P>,
        new_fluid_v2: new_fluid::<P>,
        new_drag_v1: new_drag::<P>,
        new_collision_v2: new_collision::<P>,
        new_filter_v1: new_filter::<P>,
        new_statistics_v1: new_statistics::<P>,
        footprint_v2: footprint::<P>,
    }
    .leak_into_prefix()
}

/// Export a plugin: its name and the models it provides. Generates the
/// C-ABI [`Declaration`](crate::Declaration) and the `abi_stable` root
/// module. The plugin crate must be a `cdylib` and depend on `abi_stable`
/// (the root-module attribute refers to it by name).
///
/// ```ignore
/// mesoflow_abi::export_plugin! {
///     name = "stokes-drag",
///     models = [mesoflow_abi::Registration::drag::<Stokes>()],
/// }
/// ```
#[macro_export]
macro_rules! export_plugin {
    (name = $name:literal, models = [$($reg:expr),* $(,)?] $(,)?) => {
        /// The plugin's C-ABI declaration, read by the loader first.
        #[no_mangle]
        pub static MESOFLOW_PLUGIN_DECLARATION: $crate::Declaration = $crate::Declaration::new($name);

        #[doc(hidden)]
        pub struct __MesoflowPlugin;

        impl $crate::export::PluginDef for __MesoflowPlugin {
            const NAME: &'static str = $name;
            fn models() -> ::std::vec::Vec<$crate::Registration> {
                ::std::vec![$($reg),*]
            }
        }

        /// The plugin's root module.
        #[::abi_stable::export_root_module]
        pub fn __mesoflow_root_module() -> $crate::PluginModRef {
            $crate::export::root_module::<__MesoflowPlugin>()
        }
    };
}
