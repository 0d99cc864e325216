//! Plain data shared by every model kind.

use std::ffi::c_void;
use std::fmt;

use abi_stable::{
    std_types::{ROption, RSlice, RSliceMut, RStr, RString},
    StableAbi,
};

/// An error returned by a plugin. `key` names the configuration key the
/// error is about (when there is one) so that the runtime can point at its
/// line in the case file.
#[repr(C)]
#[derive(StableAbi, Debug, Clone, PartialEq)]
pub struct PluginError {
    /// One-line description.
    pub message: RString,
    /// The key of the model's configuration table this error concerns.
    pub key: ROption<RString>,
}

impl PluginError {
    /// An error with a message and no key.
    pub fn new(message: impl Into<String>) -> Self {
        PluginError {
            message: RString::from(message.into()),
            key: ROption::RNone,
        }
    }

    /// An error about configuration key `key`.
    pub fn at_key(key: impl Into<String>, message: impl Into<String>) -> Self {
        PluginError {
            message: RString::from(message.into()),
            key: ROption::RSome(RString::from(key.into())),
        }
    }
}

impl fmt::Display for PluginError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.message)
    }
}

impl std::error::Error for PluginError {}

/// The five kinds of model.
#[repr(u8)]
#[derive(StableAbi, Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum ModelKind {
    /// Fluid solver ([`FluidV2`](crate::FluidV2)).
    Fluid,
    /// Drag law ([`DragV1`](crate::DragV1)).
    Drag,
    /// Collision model ([`CollisionV2`](crate::CollisionV2)).
    Collision,
    /// Filter kernel ([`FilterV1`](crate::FilterV1)).
    Filter,
    /// Statistics ([`StatisticsV1`](crate::StatisticsV1)).
    Statistics,
}

impl ModelKind {
    /// Every kind, in a fixed order.
    pub const ALL: [ModelKind; 5] = [
        ModelKind::Fluid,
        ModelKind::Drag,
        ModelKind::Collision,
        ModelKind::Filter,
        ModelKind::Statistics,
    ];

    /// The kind's name as used in case files and listings.
    pub fn as_str(self) -> &'static str {
        match self {
            ModelKind::Fluid => "fluid",
            ModelKind::Drag => "drag",
            ModelKind::Collision => "collision",
            ModelKind::Filter => "filter",
            ModelKind::Statistics => "statistics",
        }
    }
}

impl fmt::Display for ModelKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// What a plugin says about one of its models.
#[repr(C)]
#[derive(StableAbi, Debug, Clone)]
pub struct ModelInfo {
    /// The name a case file selects it by (`model = "…"`).
    pub name: RString,
    /// Its kind.
    pub kind: ModelKind,
    /// Its own version (semver text).
    pub version: RString,
    /// One line: the equation or method and its reference.
    pub description: RString,
}

/// Read-only structure-of-arrays view of a 3-vector per item.
#[repr(C)]
#[derive(StableAbi, Debug, Clone, Copy)]
pub struct Vec3Ref<'a> {
    /// x components.
    pub x: RSlice<'a, f64>,
    /// y components.
    pub y: RSlice<'a, f64>,
    /// z components.
    pub z: RSlice<'a, f64>,
}

impl<'a> Vec3Ref<'a> {
    /// A view of three slices of equal length.
    pub fn new(x: &'a [f64], y: &'a [f64], z: &'a [f64]) -> Self {
        Vec3Ref {
            x: x.into(),
            y: y.into(),
            z: z.into(),
        }
    }

    /// An empty view (used for "this field is identically zero").
    pub fn empty() -> Self {
        Vec3Ref::new(&[], &[], &[])
    }

    /// Number of items, if the three components agree.
    pub fn len(&self) -> Option<usize> {
        let n = self.x.len();
        (self.y.len() == n && self.z.len() == n).then_some(n)
    }

    /// True when the view holds no items.
    pub fn is_empty(&self) -> bool {
        self.x.is_empty()
    }

    /// The components as plain slices.
    pub fn slices(&self) -> [&'a [f64]; 3] {
        [self.x.as_slice(), self.y.as_slice(), self.z.as_slice()]
    }
}

/// Mutable structure-of-arrays view of a 3-vector per item.
#[repr(C)]
#[derive(StableAbi, Debug)]
pub struct Vec3Mut<'a> {
    /// x components.
    pub x: RSliceMut<'a, f64>,
    /// y components.
    pub y: RSliceMut<'a, f64>,
    /// z components.
    pub z: RSliceMut<'a, f64>,
}

impl<'a> Vec3Mut<'a> {
    /// A view of three mutable slices of equal length.
    pub fn new(x: &'a mut [f64], y: &'a mut [f64], z: &'a mut [f64]) -> Self {
        Vec3Mut {
            x: x.into(),
            y: y.into(),
            z: z.into(),
        }
    }

    /// Number of items, if the three components agree.
    pub fn len(&self) -> Option<usize> {
        let n = self.x.len();
        (self.y.len() == n && self.z.len() == n).then_some(n)
    }

    /// True when the view holds no items.
    pub fn is_empty(&self) -> bool {
        self.x.is_empty()
    }

    /// The components as plain mutable slices.
    pub fn slices_mut(&mut self) -> [&mut [f64]; 3] {
        [self.x.as_mut_slice(), self.y.as_mut_slice(), self.z.as_mut_slice()]
    }
}

/// A uniform Cartesian, triply periodic mesh (or one block of it).
///
/// Cell `(i, j, k)` has its centre at
/// `origin + ((i + ½) dx, (j + ½) dy, (k + ½) dz)`; cell-centred arrays are
/// stored with `i` fastest: `index = i + nx (j + ny k)`. Staggered (MAC)
/// components live on the lower face of the cell with the same index:
/// `u[i,j,k]` at `x = origin_x + i dx`, `v` at `y = origin_y + j dy`,
/// `w` at `z = origin_z + k dz`.
#[repr(C)]
#[derive(StableAbi, Debug, Clone, Copy, PartialEq)]
pub struct MeshV1 {
    /// Number of cells per direction.
    pub cells: [usize; 3],
    /// Cell size per direction.
    pub spacing: [f64; 3],
    /// Lower corner of the box.
    pub origin: [f64; 3],
}

impl MeshV1 {
    /// Total number of cells.
    pub fn n_cells(&self) -> usize {
        self.cells[0] * self.cells[1] * self.cells[2]
    }

    /// Box lengths per direction.
    pub fn lengths(&self) -> [f64; 3] {
        [
            self.cells[0] as f64 * self.spacing[0],
            self.cells[1] as f64 * self.spacing[1],
            self.cells[2] as f64 * self.spacing[2],
        ]
    }

    /// Linear index of cell `(i, j, k)`.
    #[inline]
    pub fn index(&self, i: usize, j: usize, k: usize) -> usize {
        i + self.cells[0] * (j + self.cells[1] * k)
    }
}

/// The resolved physical scene, in the case's units.
#[repr(C)]
#[derive(StableAbi, Debug, Clone, Copy, PartialEq)]
pub struct SceneV1 {
    /// Particle density ρp.
    pub rho_p: f64,
    /// Fluid density ρf.
    pub rho_f: f64,
    /// Fluid kinematic viscosity ν.
    pub nu: f64,
    /// Particle diameter dp.
    pub d_p: f64,
    /// Particle response time τp = ρp dp²/(18 ρf ν).
    pub tau_p: f64,
    /// Gravity vector g.
    pub gravity: [f64; 3],
    /// Mean particle volume fraction ⟨αp⟩.
    pub volume_fraction: f64,
    /// Number of particles.
    pub n_particles: usize,
    /// The case's fixed step size (`time.dt`), or 0 when Δt is adaptive.
    pub time_step: f64,
    /// The mesh.
    pub mesh: MeshV1,
}

/// Severity of a log message sent through [`HostV2::log`].
#[repr(u8)]
#[derive(StableAbi, Debug, Clone, Copy, PartialEq, Eq)]
pub enum LogLevel {
    /// Progress information.
    Info,
    /// Something the user should know about.
    Warn,
}

/// A task for [`HostV2::parallel_for`]: called once per task index with
/// the opaque `data` pointer. Must not unwind.
#[repr(transparent)]
#[derive(StableAbi, Clone, Copy)]
pub struct TaskFn {
    /// The task body.
    pub func: extern "C" fn(data: *const c_void, task: usize),
}

/// Services the runtime offers to a plugin.
#[repr(C)]
#[derive(StableAbi, Clone, Copy)]
pub struct HostV2 {
    /// The number of threads the runtime runs (`--threads N`).
    pub n_threads: usize,
    /// Log a message through the runtime.
    pub log: extern "C" fn(LogLevel, RStr<'_>),
    /// Run `task(data, i)` for every `i` in `0..n_tasks` on the runtime's
    /// thread pool and return when all are done. The order of execution is
    /// unspecified: tasks must write disjoint outputs.
    pub parallel_for: extern "C" fn(n_tasks: usize, task: TaskFn, data: *const c_void),
    /// The exchanges with the other blocks of a distributed run (see
    /// [`CommV1`](crate::CommV1); one block alone: the same calls, local).
    pub comm: crate::CommV1Ref,
}

impl fmt::Debug for HostV2 {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("HostV2")
            .field("n_threads", &self.n_threads)
            .field("rank", &self.comm.rank())
            .field("ranks", &self.comm.ranks())
            .finish_non_exhaustive()
    }
}

impl HostV2 {
    /// Log an informational message.
    pub fn info(&self, msg: &str) {
        (self.log)(LogLevel::Info, msg.into());
    }

    /// Log a warning.
    pub fn warn(&self, msg: &str) {
        (self.log)(LogLevel::Warn, msg.into());
    }

    /// Run `f(i)` for `i` in `0..n` on the runtime's pool. A panic inside
    /// `f` is caught on this side of the boundary and returned as an error;
    /// the remaining tasks still run.
    pub fn par_for<F>(&self, n: usize, f: F) -> Result<(), PluginError>
    where
        F: Fn(usize) + Sync,
    {
        struct Ctx<'f, F> {
            f: &'f F,
            panicked: std::sync::atomic::AtomicBool,
        }
        extern "C" fn trampoline<F: Fn(usize) + Sync>(data: *const c_void, task: usize) {
            // SAFETY: `data` is the `Ctx<F>` below, alive until parallel_for returns.
            let ctx = unsafe { &*(data as *const Ctx<'_, F>) };
            let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| (ctx.f)(task)));
            if r.is_err() {
                ctx.panicked.store(true, std::sync::atomic::Ordering::Relaxed);
            }
        }
        let ctx = Ctx {
            f: &f,
            panicked: std::sync::atomic::AtomicBool::new(false),
        };
        (self.parallel_for)(
            n,
            TaskFn { func: trampoline::<F> },
            &ctx as *const Ctx<'_, F> as *const c_void,
        );
        if ctx.panicked.into_inner() {
            Err(PluginError::new("a parallel task panicked"))
        } else {
            Ok(())
        }
    }
}

/// The periodic box and the block of it this process holds.
///
/// `SceneV1::mesh` is the block: its cells, spacing and lower corner; the
/// arrays a model is handed or keeps are the block's. With one process
/// the block is the whole box (`offset` zero, `cells` equal to the
/// mesh's, `halo` zero). A model that needs the whole box in memory (an
/// FFT pressure solver, a spectral filter) checks [`DomainV1::is_whole`]
/// and refuses otherwise; drag and contact laws need not look.
#[repr(C)]
#[derive(StableAbi, Debug, Clone, Copy, PartialEq)]
pub struct DomainV1 {
    /// Cells of the whole periodic box per direction.
    pub cells: [usize; 3],
    /// Lower corner of the whole box.
    pub origin: [f64; 3],
    /// Global index of the block's first cell per direction.
    pub offset: [usize; 3],
    /// Layers of ghost cells the runtime keeps around the block (0 with
    /// one process).
    pub halo: usize,
}

impl DomainV1 {
    /// The domain of one process: the block is the whole box `mesh`.
    pub fn whole(mesh: &MeshV1) -> Self {
        DomainV1 {
            cells: mesh.cells,
            origin: mesh.origin,
            offset: [0; 3],
            halo: 0,
        }
    }

    /// Whether `block` (the scene's mesh) is the whole box.
    pub fn is_whole(&self, block: &MeshV1) -> bool {
        self.offset == [0; 3] && self.cells == block.cells && self.origin == block.origin
    }

    /// The box lengths per direction, for cells of size `spacing`.
    pub fn lengths(&self, spacing: [f64; 3]) -> [f64; 3] {
        [0, 1, 2].map(|k| self.cells[k] as f64 * spacing[k])
    }
}

/// The memory a model will hold for a run, reported before the model is
/// built (so that `mesoflow check` can estimate a case too large to
/// allocate).
#[repr(C)]
#[derive(StableAbi, Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct FootprintV1 {
    /// Bytes the model keeps allocated from construction on (its state
    /// and work arrays).
    pub bytes: u64,
    /// Bytes it allocates for the moment of a checkpoint on top (the
    /// buffer `save_state` returns).
    pub checkpoint_bytes: u64,
}

impl FootprintV1 {
    /// `n` arrays of `len` `f64`s, kept.
    pub fn f64_arrays(n: usize, len: usize) -> Self {
        FootprintV1 {
            bytes: (n * len * 8) as u64,
            checkpoint_bytes: 0,
        }
    }
}

/// Everything a factory receives to build a model.
#[repr(C)]
#[derive(StableAbi, Debug, Clone, Copy)]
pub struct ModelSetupV3<'a> {
    /// The model's table from the case file as TOML text, without the
    /// `model` key. Parse it with [`ModelSetupV3::parse_config`].
    pub config: RStr<'a>,
    /// The resolved scene (its mesh is this process's block).
    pub scene: SceneV1,
    /// The periodic box and where the block sits in it.
    pub domain: DomainV1,
    /// Runtime services.
    pub host: HostV2,
}

impl<'a> ModelSetupV3<'a> {
    /// The setup of a model on one process: the block is the whole box.
    pub fn new(config: &'a str, scene: SceneV1, host: HostV2) -> Self {
        ModelSetupV3 {
            config: config.into(),
            scene,
            domain: DomainV1::whole(&scene.mesh),
            host,
        }
    }
}

/// A time-step limit reported by a model.
#[repr(C)]
#[derive(StableAbi, Debug, Clone, PartialEq)]
pub struct TimeLimitV1 {
    /// Largest stable Δt (`f64::INFINITY` when unbounded).
    pub dt: f64,
    /// What sets it, e.g. `"fluid CFL"`.
    pub name: RString,
}
