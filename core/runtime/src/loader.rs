//! Finding and loading plugins.
//!
//! Where plugins come from, in order:
//! 1. the default plugins, `libmesoflow_*` shared libraries in the
//!    directory of the `mesoflow` binary;
//! 2. every shared library in the files and directories of
//!    `MESOFLOW_PLUGIN_PATH` (`:`-separated);
//! 3. the case file's `plugins = [...]` (paths relative to the case).
//!
//! Each library is opened with `libloading` and its C-ABI
//! [`Declaration`] is read first: a library without one is "not a
//! plugin", one with another interface version is refused before its
//! root module is touched. Only then does `abi_stable` check the full
//! layout of the root module (through the library-header API, which —
//! unlike `RootModule::load_from_file` — keeps one root module per
//! library, so several plugins load side by side). Libraries are never
//! unloaded.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use abi_stable::library::lib_header_from_path;
use abi_stable::std_types::RResult;
use mesoflow_abi::{
    CollisionV2Box, Declaration, DragV1Box, FilterV1Box, FluidV2Box, ModelKind, ModelSetupV3, PluginError,
    PluginModRef, StatisticsV1Box, DECLARATION_MAGIC, DECLARATION_SYMBOL, INTERFACE_VERSION,
};

/// A loaded plugin library.
pub struct Plugin {
    /// The plugin's name.
    pub name: String,
    /// The file it was loaded from.
    pub file: PathBuf,
    /// Its root module.
    pub module: PluginModRef,
    /// Its models.
    pub models: Vec<Model>,
}

impl std::fmt::Debug for Plugin {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Plugin")
            .field("name", &self.name)
            .field("file", &self.file)
            .field("models", &self.models)
            .finish_non_exhaustive()
    }
}

/// One model of a loaded plugin.
#[derive(Debug, Clone)]
pub struct Model {
    /// Name.
    pub name: String,
    /// Kind.
    pub kind: ModelKind,
    /// Version.
    pub version: String,
    /// One-line description.
    pub description: String,
}

/// Where to look for plugins.
#[derive(Debug, Clone, Default)]
pub struct Search {
    /// Directories scanned for `libmesoflow_*` libraries.
    pub default_dirs: Vec<PathBuf>,
    /// Value of `MESOFLOW_PLUGIN_PATH`.
    pub plugin_path: Option<String>,
    /// Explicit library files (from a case).
    pub files: Vec<PathBuf>,
}

impl Search {
    /// The standard search: beside the running binary, plus
    /// `MESOFLOW_PLUGIN_PATH`, plus `files`.
    pub fn standard(files: Vec<PathBuf>) -> Search {
        let default_dirs = std::env::current_exe()
            .ok()
            .and_then(|p| p.parent().map(Path::to_path_buf))
            .into_iter()
            .collect();
        Search {
            default_dirs,
            plugin_path: std::env::var_os("MESOFLOW_PLUGIN_PATH").map(|v| v.to_string_lossy().into_owned()),
            files,
        }
    }

    /// A one-line account of where the loader looked.
    pub fn describe(&self) -> String {
        let dirs: Vec<String> = self.default_dirs.iter().map(|d| d.display().to_string()).collect();
        let files: Vec<String> = self.files.iter().map(|d| d.display().to_string()).collect();
        format!(
            "searched {} (beside the binary), MESOFLOW_PLUGIN_PATH={}, case plugins: {}",
            if dirs.is_empty() {
                "nothing".to_string()
            } else {
                dirs.join(", ")
            },
            self.plugin_path.as_deref().unwrap_or("(unset)"),
            if files.is_empty() {
                "none".to_string()
            } else {
                files.join(", ")
            }
        )
    }
}

/// The models of all loaded plugins. Immutable once built.
#[derive(Debug)]
pub struct Registry {
    /// Loaded plugins, in load order.
    pub plugins: Vec<Plugin>,
    /// Where the loader looked.
    pub search: Search,
}

fn is_shared_library(p: &Path) -> bool {
    p.is_file()
        && p.file_name()
            .and_then(|n| n.to_str())
            .is_some_and(|n| n.ends_with(std::env::consts::DLL_SUFFIX))
}

fn list_dir(dir: &Path, prefix: &str) -> Vec<PathBuf> {
    let mut out: Vec<PathBuf> = std::fs::read_dir(dir)
        .map(|rd| {
            rd.filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| is_shared_library(p))
                .filter(|p| {
                    p.file_name()
                        .and_then(|n| n.to_str())
                        .is_some_and(|n| n.starts_with(prefix))
                })
                .collect()
        })
        .unwrap_or_default();
    out.sort();
    out
}

/// Why a library was not loaded.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Refusal {
    /// Not a mesoflow plugin (no declaration symbol); `detail` says why.
    NotAPlugin(String),
    /// Any other refusal; the message is complete.
    Other(String),
}

impl std::fmt::Display for Refusal {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Refusal::NotAPlugin(s) | Refusal::Other(s) => f.write_str(s),
        }
    }
}

/// abi_stable's layout report runs to hundreds of lines: keep the type
/// and the first mismatch with its expected and found values.
fn condense_layout_error(raw: &str) -> String {
    let lines: Vec<&str> = raw.lines().map(str::trim).filter(|l| !l.is_empty()).collect();
    let value_after = |label: &str, from: usize| -> Option<String> {
        let i = lines[from..].iter().position(|l| l.starts_with(label))? + from;
        let inline = lines[i][label.len()..].trim();
        Some(if inline.is_empty() {
            lines.get(i + 1).copied().unwrap_or("").to_string()
        } else {
            inline.to_string()
        })
    };
    let ty = lines
        .iter()
        .position(|l| l.starts_with("Layout of expected type"))
        .and_then(|i| value_after("type:", i));
    let Some(e) = lines.iter().position(|l| l.starts_with("Error:")) else {
        return lines.first().map_or(String::new(), |l| l.to_string());
    };
    let mut s = lines[e]["Error:".len()..].trim().to_string();
    if let Some(t) = ty {
        s = format!("type {t}: {s}");
    }
    if let (Some(x), Some(f)) = (value_after("Expected:", e), value_after("Found:", e)) {
        s.push_str(&format!("; expected {x}, found {f}"));
    }
    let s: String = s.split_whitespace().collect::<Vec<_>>().join(" ");
    if s.chars().count() > 300 {
        s.chars().take(300).chain(std::iter::once('…')).collect()
    } else {
        s
    }
}

/// Load one library file. The library is never unloaded.
pub fn load_plugin(path: &Path) -> Result<Plugin, Refusal> {
    let file = path.display();
    if !path.exists() {
        return Err(Refusal::Other(format!("plugin {file}: no such file")));
    }
    // SAFETY: loading a shared library runs its initialisers; plugins are
    // trusted code chosen by the user.
    let lib = unsafe { libloading::Library::new(path) }.map_err(|e| {
        let detail = std::error::Error::source(&e).map_or_else(|| e.to_string(), |s| s.to_string());
        Refusal::NotAPlugin(format!("plugin {file}: not a loadable shared library ({detail})"))
    })?;
    let decl: Declaration = {
        // SAFETY: the symbol, if present, is a `Declaration` static.
        let sym = unsafe { lib.get::<*const Declaration>(DECLARATION_SYMBOL.as_bytes()) }.map_err(|_| {
            Refusal::NotAPlugin(format!(
                "plugin {file}: not a mesoflow plugin (no {DECLARATION_SYMBOL} symbol; export it with mesoflow_abi::export_plugin!)"
            ))
        })?;
        // SAFETY: as above; `*sym` is the address of the static.
        unsafe { **sym }
    };
    // Never unload: thread-local destructors make unloading unsound.
    std::mem::forget(lib);
    if decl.magic != DECLARATION_MAGIC {
        return Err(Refusal::Other(format!(
            "plugin {file}: not a mesoflow plugin ({DECLARATION_SYMBOL} has the wrong magic tag)"
        )));
    }
    let name = decl.name();
    if decl.interface_version != INTERFACE_VERSION {
        return Err(Refusal::Other(format!(
            "plugin {file}: plugin '{name}' was built against plugin interface version {}, this mesoflow has version {INTERFACE_VERSION}; rebuild it against this mesoflow-abi",
            decl.interface_version
        )));
    }
    let header = lib_header_from_path(path).map_err(|e| {
        Refusal::Other(format!(
            "plugin {file}: plugin '{name}': {}",
            condense_layout_error(&e.to_string())
        ))
    })?;
    let module = header.init_root_module::<PluginModRef>().map_err(|e| {
        Refusal::Other(format!(
            "plugin {file}: plugin '{name}' has an incompatible interface layout: {}",
            condense_layout_error(&e.to_string())
        ))
    })?;
    if module.interface_version() != INTERFACE_VERSION {
        return Err(Refusal::Other(format!(
            "plugin {file}: plugin '{name}' root module reports interface version {}, expected {INTERFACE_VERSION}",
            module.interface_version()
        )));
    }
    let manifest = match (module.manifest())() {
        RResult::ROk(m) => m,
        RResult::RErr(e) => return Err(Refusal::Other(format!("plugin {file}: plugin '{name}': {}", e.message))),
    };
    let models = manifest
        .into_iter()
        .map(|m| Model {
            name: m.name.into_string(),
            kind: m.kind,
            version: m.version.into_string(),
            description: m.description.into_string(),
        })
        .collect();
    Ok(Plugin {
        name,
        file: path.to_path_buf(),
        module,
        models,
    })
}

/// An unknown model name: lists the valid names and where the loader looked.
pub fn unknown_model(reg: &Registry, kind: ModelKind, name: &str) -> String {
    let valid: Vec<String> = reg.models(kind).map(|(_, m)| format!("\"{}\"", m.name)).collect();
    format!(
        "unknown {kind} model \"{name}\"; valid: {} ({})",
        if valid.is_empty() {
            "none loaded".to_string()
        } else {
            valid.join(", ")
        },
        reg.search.describe()
    )
}

impl Registry {
    /// Load every plugin of `search`. Any refusal of a library that was
    /// asked for (default plugins, explicit files, plugins on
    /// `MESOFLOW_PLUGIN_PATH`) is an error; a shared library on the path
    /// that is not a plugin at all is skipped.
    pub fn load(search: Search) -> Result<Registry, String> {
        let (reg, refused) = Registry::load_lenient(search);
        match refused.into_iter().next() {
            Some(r) => Err(r),
            None => Ok(reg),
        }
    }

    /// Like [`Registry::load`] but returns the refusals instead of failing
    /// (for `mesoflow plugins`).
    pub fn load_lenient(search: Search) -> (Registry, Vec<String>) {
        let mut candidates: Vec<(PathBuf, bool)> = Vec::new(); // (path, required)
        let prefix = format!("{}mesoflow_", std::env::consts::DLL_PREFIX);
        for d in &search.default_dirs {
            candidates.extend(list_dir(d, &prefix).into_iter().map(|p| (p, true)));
        }
        if let Some(pp) = &search.plugin_path {
            for entry in std::env::split_paths(pp).filter(|p| !p.as_os_str().is_empty()) {
                if entry.is_dir() {
                    candidates.extend(list_dir(&entry, "").into_iter().map(|p| (p, false)));
                } else {
                    candidates.push((entry, true));
                }
            }
        }
        candidates.extend(search.files.iter().cloned().map(|p| (p, true)));

        let mut reg = Registry {
            plugins: Vec::new(),
            search,
        };
        let mut refused = Vec::new();
        let mut seen = std::collections::BTreeSet::new();
        for (path, required) in candidates {
            let canon = path.canonicalize().unwrap_or_else(|_| path.clone());
            if !seen.insert(canon) {
                continue;
            }
            match load_plugin(&path) {
                Ok(p) => {
                    if let Err(e) = reg.add(p) {
                        refused.push(e);
                    }
                }
                Err(Refusal::NotAPlugin(_)) if !required => {}
                Err(r) => refused.push(r.to_string()),
            }
        }
        (reg, refused)
    }

    fn add(&mut self, p: Plugin) -> Result<(), String> {
        let mut own = BTreeMap::new();
        for m in &p.models {
            if own.insert((m.kind, m.name.clone()), ()).is_some() {
                return Err(format!(
                    "plugin {}: plugin '{}' declares {} model '{}' twice",
                    p.file.display(),
                    p.name,
                    m.kind,
                    m.name
                ));
            }
            if let Some((other, _)) = self.find(m.kind, &m.name) {
                return Err(format!(
                    "plugin {}: {} model '{}' is also provided by plugin '{}' ({}); model names must be unique",
                    p.file.display(),
                    m.kind,
                    m.name,
                    other.name,
                    other.file.display()
                ));
            }
        }
        self.plugins.push(p);
        Ok(())
    }

    /// Every model of `kind`, with its plugin.
    pub fn models(&self, kind: ModelKind) -> impl Iterator<Item = (&Plugin, &Model)> {
        self.plugins
            .iter()
            .flat_map(move |p| p.models.iter().filter(move |m| m.kind == kind).map(move |m| (p, m)))
    }

    /// The plugin and model of `kind` called `name`.
    pub fn find(&self, kind: ModelKind, name: &str) -> Option<(&Plugin, &Model)> {
        self.models(kind).find(|(_, m)| m.name == name)
    }

    fn create<T>(
        &self,
        kind: ModelKind,
        name: &str,
        factory: impl Fn(&Plugin) -> RResult<T, PluginError>,
    ) -> Result<(T, &Plugin), CreateError> {
        let (plugin, _) = self
            .find(kind, name)
            .ok_or_else(|| CreateError::Unknown(unknown_model(self, kind, name)))?;
        match factory(plugin) {
            RResult::ROk(m) => Ok((m, plugin)),
            RResult::RErr(e) => Err(CreateError::Plugin {
                plugin: plugin.name.clone(),
                file: plugin.file.clone(),
                error: e,
            }),
        }
    }

    /// Create a fluid solver.
    pub fn new_fluid(&self, name: &str, setup: &ModelSetupV3<'_>) -> Result<(FluidV2Box, &Plugin), CreateError> {
        self.create(ModelKind::Fluid, name, |p| {
            (p.module.new_fluid_v2())(name.into(), setup)
        })
    }

    /// Create a drag law.
    pub fn new_drag(&self, name: &str, setup: &ModelSetupV3<'_>) -> Result<(DragV1Box, &Plugin), CreateError> {
        self.create(ModelKind::Drag, name, |p| (p.module.new_drag_v1())(name.into(), setup))
    }

    /// Create a collision model.
    pub fn new_collision(
        &self,
        name: &str,
        setup: &ModelSetupV3<'_>,
    ) -> Result<(CollisionV2Box, &Plugin), CreateError> {
        self.create(ModelKind::Collision, name, |p| {
            (p.module.new_collision_v2())(name.into(), setup)
        })
    }

    /// Create a filter.
    pub fn new_filter(&self, name: &str, setup: &ModelSetupV3<'_>) -> Result<(FilterV1Box, &Plugin), CreateError> {
        self.create(ModelKind::Filter, name, |p| {
            (p.module.new_filter_v1())(name.into(), setup)
        })
    }

    /// The memory model `name` of `kind` would hold for `setup`, without
    /// building it (`None`: the model does not say).
    pub fn footprint(
        &self,
        kind: ModelKind,
        name: &str,
        setup: &ModelSetupV3<'_>,
    ) -> Result<(Option<mesoflow_abi::FootprintV1>, &Plugin), CreateError> {
        self.create(kind, name, |p| {
            (p.module.footprint_v2())(kind, name.into(), setup).map(|o| o.into_option())
        })
    }

    /// Create a statistics model.
    pub fn new_statistics(
        &self,
        name: &str,
        setup: &ModelSetupV3<'_>,
    ) -> Result<(StatisticsV1Box, &Plugin), CreateError> {
        self.create(ModelKind::Statistics, name, |p| {
            (p.module.new_statistics_v1())(name.into(), setup)
        })
    }
}

/// Why a model could not be created.
#[derive(Debug, Clone)]
pub enum CreateError {
    /// No such model; the message lists the valid ones.
    Unknown(String),
    /// The plugin refused (bad configuration, panic, …).
    Plugin {
        /// Plugin name.
        plugin: String,
        /// Plugin file.
        file: PathBuf,
        /// Its error.
        error: PluginError,
    },
}
