//! The exchanges between the blocks of a distributed run (`CommV1`),
//! offered to plugins by the runtime through [`HostV2::comm`].
//!
//! The runtime alone links MPI; a plugin that works on a block of the box
//! (see [`DomainV1`](crate::DomainV1)) reaches the other blocks only
//! through these calls. Every rank calls each of them together, in the
//! same order, from the thread the runtime called the model on — never
//! from inside [`HostV2::par_for`]'s tasks (such a call is refused). On one
//! process (or a block that is the whole box) they run the same packing
//! and give the same bits: a halo is a periodic copy, a transpose a local
//! reordering.
//!
//! Every operation gives the same bits on any number of ranks and grid of
//! them: halos and transposes only copy, and the sums add in an order
//! fixed by the global index.
//!
//! `CommV1` is an `abi_stable` prefix type: operations may be appended
//! to it without a new interface version (the layout check accepts a
//! longer prefix), and a plugin then sees the ones it was built with.

use std::ffi::c_void;

use abi_stable::{
    std_types::{RResult, RSlice, RSliceMut},
    StableAbi,
};

use crate::types::{HostV2, PluginError};

/// A pencil orientation of an array of `n[0] × n[1] × n[2]` elements on
/// the ranks' `p1 × p2` grid (`n[1]`, `n[2]` are the box's cells along y
/// and z; `n[0]` may differ, e.g. a real FFT's `nx/2 + 1`):
///
/// | pencil | x | y | z | layout (fastest first) |
/// |---|---|---|---|---|
/// | `X` | whole | the block's | the block's | x, y, z |
/// | `Y` | part `c1` of `p1` | whole | the block's | y, x, z |
/// | `Z` | part `c1` of `p1` | part `c2` of `p2` | whole | z, x, y |
///
/// Lines along the whole direction are contiguous, so a line kernel runs
/// on them unchanged.
#[repr(u8)]
#[derive(StableAbi, Debug, Clone, Copy, PartialEq, Eq)]
pub enum PencilV1 {
    /// x whole: the block's own layout.
    X,
    /// y whole.
    Y,
    /// z whole.
    Z,
}

/// An element-wise reduction over the ranks.
#[repr(u8)]
#[derive(StableAbi, Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReduceV1 {
    /// The largest value.
    Max,
    /// The smallest value.
    Min,
}

/// Cells per direction of a block and the ghost layers around it.
#[repr(C)]
#[derive(StableAbi, Debug, Clone, Copy, PartialEq, Eq)]
pub struct GhostedV1 {
    /// Interior cells per direction.
    pub cells: [usize; 3],
    /// Ghost layers on each side of every direction.
    pub halo: usize,
}

impl GhostedV1 {
    /// Cells per direction, ghosts included.
    pub fn dims(&self) -> [usize; 3] {
        self.cells.map(|n| n + 2 * self.halo)
    }

    /// The length of a ghosted field.
    pub fn len(&self) -> usize {
        self.dims().iter().product()
    }

    /// Whether a ghosted field is empty (a block without cells).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Index of cell `(i, j, k)`, each from `−halo` to `n + halo − 1`.
    pub fn at(&self, i: isize, j: isize, k: isize) -> usize {
        let h = self.halo as isize;
        let [dx, dy, _] = self.dims();
        (i + h) as usize + dx * ((j + h) as usize + dy * (k + h) as usize)
    }
}

/// The elements of one pencil this rank holds: per direction, the first
/// global index and the count.
#[repr(C)]
#[derive(StableAbi, Debug, Clone, Copy, PartialEq, Eq)]
pub struct ExtentV1 {
    /// Global index of the first element per direction.
    pub offset: [usize; 3],
    /// Elements per direction.
    pub len: [usize; 3],
}

impl ExtentV1 {
    /// Elements in the pencil.
    pub fn count(&self) -> usize {
        self.len.iter().product()
    }
}

/// The size of an array, for [`CommV1::pencil`] and
/// [`CommV1::transpose`].
#[repr(C)]
#[derive(StableAbi, Debug, Clone, Copy, PartialEq, Eq)]
pub struct ArrayV1 {
    /// Elements per direction of the whole array.
    pub n: [usize; 3],
    /// Words (`f64`s) per element: 1 for a real field, 2 for a complex
    /// one stored as (re, im) pairs.
    pub width: usize,
}

/// The runtime's handle behind [`CommV1`]: opaque to plugins, which can
/// copy it but not make one.
#[repr(transparent)]
#[derive(StableAbi, Debug, Clone, Copy)]
pub struct CommCtx(*const c_void);

impl CommCtx {
    /// The handle of `ptr`.
    ///
    /// # Safety
    ///
    /// `ptr` must be what the functions of the [`CommV1`] it goes into
    /// expect, for as long as that table is used (the runtime's own
    /// hosts; null for exchanges that refuse every call).
    pub unsafe fn new(ptr: *const c_void) -> Self {
        CommCtx(ptr)
    }

    /// The pointer, for the runtime's functions.
    pub fn as_ptr(self) -> *const c_void {
        self.0
    }
}

// SAFETY: the handle is only dereferenced by the runtime's own functions,
// which check that they run on the thread that may talk to other ranks.
unsafe impl Send for CommCtx {}
unsafe impl Sync for CommCtx {}

/// The exchanges a runtime offers (see the module docs). Call them
/// through [`HostV2`]'s methods.
#[repr(C)]
#[derive(StableAbi)]
#[sabi(kind(Prefix(prefix_ref = CommV1Ref)))]
#[sabi(missing_field(panic))]
pub struct CommV1 {
    /// The runtime's handle, passed back to every function.
    pub ctx: CommCtx,
    /// This rank, from 0.
    pub rank: usize,
    /// Ranks in the run.
    pub ranks: usize,
    /// The ranks' grid over y and z, `[p1, p2]`.
    pub grid: [usize; 2],
    /// This rank's place on the grid, `[c1, c2]`.
    pub coords: [usize; 2],
    /// Fill the ghost layers of a block field in the ghosted layout
    /// ([`GhostedV1`]; `cells` the block's): every ghost then holds the
    /// value of its periodic image cell of the whole box.
    pub exchange_halo: extern "C" fn(CommCtx, GhostedV1, RSliceMut<'_, f64>) -> RResult<(), PluginError>,
    /// The sum of a field over the box from each block's x-line sums
    /// (`j + ny_block k`), added in the global line order `j + ny k`.
    pub sum_lines: extern "C" fn(CommCtx, RSlice<'_, f64>) -> RResult<f64, PluginError>,
    /// Replace every value by its reduction over the ranks (each rank
    /// gives as many).
    pub reduce: extern "C" fn(CommCtx, ReduceV1, RSliceMut<'_, f64>) -> RResult<(), PluginError>,
    /// This rank's part of an array in a pencil.
    pub pencil: extern "C" fn(CommCtx, ArrayV1, PencilV1) -> RResult<ExtentV1, PluginError>,
    /// Move an array from one pencil to another: X ↔ Y inside a grid row,
    /// Y ↔ Z inside a grid column.
    #[sabi(last_prefix_field)]
    pub transpose: extern "C" fn(
        CommCtx,
        ArrayV1,
        PencilV1,
        PencilV1,
        RSlice<'_, f64>,
        RSliceMut<'_, f64>,
    ) -> RResult<(), PluginError>,
}

extern "C" fn no_exchange(_: CommCtx, _: GhostedV1, _: RSliceMut<'_, f64>) -> RResult<(), PluginError> {
    RResult::RErr(unavailable())
}
extern "C" fn no_sum(_: CommCtx, _: RSlice<'_, f64>) -> RResult<f64, PluginError> {
    RResult::RErr(unavailable())
}
extern "C" fn no_reduce(_: CommCtx, _: ReduceV1, _: RSliceMut<'_, f64>) -> RResult<(), PluginError> {
    RResult::RErr(unavailable())
}
extern "C" fn no_pencil(_: CommCtx, _: ArrayV1, _: PencilV1) -> RResult<ExtentV1, PluginError> {
    RResult::RErr(unavailable())
}
extern "C" fn no_transpose(
    _: CommCtx,
    _: ArrayV1,
    _: PencilV1,
    _: PencilV1,
    _: RSlice<'_, f64>,
    _: RSliceMut<'_, f64>,
) -> RResult<(), PluginError> {
    RResult::RErr(unavailable())
}

fn unavailable() -> PluginError {
    PluginError::new("this host offers no exchanges (a host built by hand, e.g. a unit test's: use the runtime's)")
}

impl CommV1 {
    /// Exchanges that refuse every call, for hosts built by hand (a
    /// plugin's unit tests of whole-box code); the runtime's hosts
    /// (`mesoflow::host::host`) have working ones.
    pub fn unavailable() -> CommV1Ref {
        use abi_stable::prefix_type::PrefixTypeTrait;
        CommV1 {
            ctx: CommCtx(std::ptr::null()),
            rank: 0,
            ranks: 1,
            grid: [1, 1],
            coords: [0, 0],
            exchange_halo: no_exchange,
            sum_lines: no_sum,
            reduce: no_reduce,
            pencil: no_pencil,
            transpose: no_transpose,
        }
        .leak_into_prefix()
    }
}

impl HostV2 {
    /// This rank and the number of ranks.
    pub fn rank(&self) -> (usize, usize) {
        (self.comm.rank(), self.comm.ranks())
    }

    /// Fill the ghost layers of `field`, a block field in the layout of
    /// `layout` (see [`CommV1::exchange_halo`]).
    pub fn exchange_halo(&self, layout: GhostedV1, field: &mut [f64]) -> Result<(), PluginError> {
        (self.comm.exchange_halo())(self.comm.ctx(), layout, field.into()).into_result()
    }

    /// The box's sum from this block's x-line sums (see
    /// [`CommV1::sum_lines`]).
    pub fn sum_lines(&self, lines: &[f64]) -> Result<f64, PluginError> {
        (self.comm.sum_lines())(self.comm.ctx(), lines.into()).into_result()
    }

    /// Replace each of `values` by its largest or smallest value over the
    /// ranks.
    pub fn reduce(&self, op: ReduceV1, values: &mut [f64]) -> Result<(), PluginError> {
        (self.comm.reduce())(self.comm.ctx(), op, values.into()).into_result()
    }

    /// This rank's part of `array` in pencil `p`.
    pub fn pencil(&self, array: ArrayV1, p: PencilV1) -> Result<ExtentV1, PluginError> {
        (self.comm.pencil())(self.comm.ctx(), array, p).into_result()
    }

    /// Move `src` (this rank's part of `array` in pencil `from`) to `dst`
    /// (its part in pencil `to`).
    pub fn transpose(
        &self,
        array: ArrayV1,
        from: PencilV1,
        to: PencilV1,
        src: &[f64],
        dst: &mut [f64],
    ) -> Result<(), PluginError> {
        (self.comm.transpose())(self.comm.ctx(), array, from, to, src.into(), dst.into()).into_result()
    }
}
