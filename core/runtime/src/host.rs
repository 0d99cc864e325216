//! The services the runtime offers plugins ([`HostV2`]): logging, a
//! parallel-for on the runtime's own thread pool, so that `--threads N`
//! means N threads in total, plugins included, and the exchanges between
//! the blocks of a distributed run ([`mesoflow_abi::CommV1`]).

use std::cell::{Cell, RefCell};
use std::ffi::c_void;
use std::thread::ThreadId;

use abi_stable::prefix_type::PrefixTypeTrait;
use abi_stable::std_types::{RResult, RSlice, RSliceMut, RStr};
use mesoflow_abi::{
    ArrayV1, CommCtx, CommV1, ExtentV1, GhostedV1, HostV2, LogLevel, PencilV1, PluginError, ReduceV1, TaskFn,
};
use rayon::prelude::*;

use crate::parallel::{Cart, Ghosted, GhostedField, Pencil, Pencils};

extern "C" fn log(level: LogLevel, msg: RStr<'_>) {
    use std::io::Write;
    // Never panic here (eprintln! does on a closed stderr): this is called
    // from plugin code through extern "C".
    let _ = std::panic::catch_unwind(|| {
        let prefix = match level {
            LogLevel::Info => "mesoflow",
            LogLevel::Warn => "warning",
        };
        let _ = writeln!(std::io::stderr().lock(), "{prefix}: {msg}");
    });
}

struct SharedPtr(*const c_void);
// SAFETY: the plugin guarantees that `data` may be shared across the tasks
// of one parallel_for (each task writes disjoint outputs).
unsafe impl Sync for SharedPtr {}
unsafe impl Send for SharedPtr {}

impl SharedPtr {
    fn get(&self) -> *const c_void {
        self.0
    }
}

thread_local! {
    /// Whether this thread is running a task of `parallel_for` (the
    /// exchanges refuse to be called from one).
    static IN_TASK: Cell<bool> = const { Cell::new(false) };
}

extern "C" fn parallel_for(n_tasks: usize, task: TaskFn, data: *const c_void) {
    let data = SharedPtr(data);
    // Runs on the pool the caller is in: the runtime's (see run.rs).
    (0..n_tasks).into_par_iter().for_each(|i| {
        let outer = IN_TASK.replace(true);
        (task.func)(data.get(), i);
        IN_TASK.set(outer);
    });
}

/// The host services for a runtime running `n_threads` threads, its
/// models working on the whole box: the exchanges are those of one block
/// alone (local copies through the same packing).
pub fn host(n_threads: usize) -> HostV2 {
    with_comm(n_threads, Exchanges::Alone)
}

/// The host services of one rank of a distributed run, for models working
/// on `cart`'s block. The exchanges talk to the other ranks: they must be
/// called from the thread that calls this (the one that started MPI).
pub fn host_on(n_threads: usize, cart: &'static Cart<'static>) -> HostV2 {
    with_comm(
        n_threads,
        Exchanges::Rank {
            cart,
            thread: std::thread::current().id(),
            pencils: RefCell::new(Vec::new()),
            sent: Cell::new([0; 2]),
        },
    )
}

/// The one table of exchanges for models on the whole box (its handle
/// points at [`ALONE`]).
static ALONE_COMM: std::sync::OnceLock<mesoflow_abi::CommV1Ref> = std::sync::OnceLock::new();

/// What the handle of a whole box's exchanges points at.
static ALONE: u8 = 0;

fn table(
    ctx: *const c_void,
    rank: usize,
    ranks: usize,
    grid: [usize; 2],
    coords: [usize; 2],
) -> mesoflow_abi::CommV1Ref {
    CommV1 {
        // SAFETY: `ctx` is ALONE or a leaked `Exchanges`, which the
        // functions below tell apart (`exchanges`).
        ctx: unsafe { CommCtx::new(ctx) },
        rank,
        ranks,
        grid,
        coords,
        exchange_halo,
        sum_lines,
        reduce,
        pencil,
        transpose,
    }
    .leak_into_prefix()
}

fn with_comm(n_threads: usize, ex: Exchanges) -> HostV2 {
    let comm = match ex {
        Exchanges::Alone => {
            *ALONE_COMM.get_or_init(|| table(&ALONE as *const u8 as *const c_void, 0, 1, [1, 1], [0, 0]))
        }
        Exchanges::Rank { cart, .. } => {
            let (rank, ranks, grid, coords) = (cart.rank, cart.decomp.ranks(), cart.decomp.grid, cart.coords);
            // Leaked: plugins keep copies of the host for as long as they live
            // (one per rank of a run).
            let ctx: &'static Exchanges = Box::leak(Box::new(ex));
            table(ctx as *const Exchanges as *const c_void, rank, ranks, grid, coords)
        }
    };
    HostV2 {
        n_threads,
        log,
        parallel_for,
        comm,
    }
}

/// What a host's exchanges run on.
enum Exchanges {
    /// A block that is the whole box.
    Alone,
    /// One rank of a distributed run: its block of `cart`, the thread that
    /// may talk to the other ranks, the pencils of the arrays transposed
    /// so far (their buffers are reused).
    Rank {
        cart: &'static Cart<'static>,
        thread: ThreadId,
        pencils: RefCell<Vec<Pencils>>,
        /// Bytes sent to other ranks so far: by halo exchanges, by
        /// transposes.
        sent: Cell<[u64; 2]>,
    },
}

/// The bytes `host`'s exchanges have sent to other ranks so far, `[halo
/// exchanges, transposes]` (what stays on the rank is not counted); none
/// for a host of a whole box. Call it from the thread that steps.
pub fn sent_away(host: &HostV2) -> Option<[u64; 2]> {
    match exchanges(host.comm.ctx(), "sent_away").ok()? {
        Exchanges::Rank { sent, .. } => Some(sent.get()),
        Exchanges::Alone => None,
    }
}

/// Add `bytes` to counter `which` of `sent`.
fn count(sent: &Cell<[u64; 2]>, which: usize, bytes: usize) {
    let mut v = sent.get();
    v[which] += bytes as u64;
    sent.set(v);
}

/// The exchanges behind `ctx`, if this thread may call them.
fn exchanges<'a>(ctx: CommCtx, what: &str) -> Result<&'a Exchanges, PluginError> {
    if IN_TASK.get() {
        return Err(PluginError::new(format!(
            "{what}: called from inside a parallel_for task; exchanges are called by every rank together, from the thread that called the model"
        )));
    }
    let ptr = ctx.as_ptr();
    if ptr.is_null() {
        return Err(PluginError::new(format!("{what}: a host without exchanges")));
    }
    if std::ptr::eq(ptr, &ALONE as *const u8 as *const c_void) {
        return Ok(&Exchanges::Alone);
    }
    // SAFETY: otherwise the runtime built `ctx` from a leaked `Exchanges`
    // (with_comm); plugins cannot make a handle (`CommCtx::new` is unsafe).
    let ex = unsafe { &*(ptr as *const Exchanges) };
    if let Exchanges::Rank { thread, .. } = ex {
        if *thread != std::thread::current().id() {
            return Err(PluginError::new(format!(
                "{what}: called from another thread than the one that talks to the other ranks (the one that called the model)"
            )));
        }
    }
    Ok(ex)
}

/// `f`'s result across the boundary, a panic caught (the exchanges assert
/// what the checks before them cannot see).
fn boundary<T>(what: &str, f: impl FnOnce() -> Result<T, PluginError>) -> RResult<T, PluginError> {
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)) {
        Ok(r) => r.into(),
        Err(_) => RResult::RErr(PluginError::new(format!("{what}: the runtime's exchange panicked"))),
    }
}

fn check_len(what: &str, name: &str, got: usize, want: usize) -> Result<(), PluginError> {
    if got == want {
        Ok(())
    } else {
        Err(PluginError::new(format!(
            "{what}: {name} has {got} values, the layout {want}"
        )))
    }
}

extern "C" fn exchange_halo(
    ctx: CommCtx,
    layout: GhostedV1,
    mut field: RSliceMut<'_, f64>,
) -> RResult<(), PluginError> {
    const WHAT: &str = "exchange_halo";
    boundary(WHAT, || {
        let ex = exchanges(ctx, WHAT)?;
        check_len(WHAT, "the field", field.len(), layout.len())?;
        let g: Ghosted = layout;
        match ex {
            Exchanges::Alone => {
                if let Some(d) = (0..3).find(|&d| layout.cells[d] < layout.halo) {
                    return Err(PluginError::new(format!(
                        "{WHAT}: {} ghost layers around {} cells along direction {d}",
                        layout.halo, layout.cells[d]
                    )));
                }
                let (comm, decomp) = alone(layout.cells, WHAT)?;
                let cart = comm
                    .cart(decomp)
                    .map_err(|e| PluginError::new(format!("{WHAT}: {e}")))?;
                g.exchange(&cart, field.as_mut_slice());
            }
            Exchanges::Rank { cart, .. } => {
                if layout.cells != cart.block.cells {
                    return Err(PluginError::new(format!(
                        "{WHAT}: a block of {:?} cells; this rank's is {:?}",
                        layout.cells, cart.block.cells
                    )));
                }
                // Against the thinnest block of the grid, so that every
                // rank refuses alike (none waits in the exchange).
                let thinnest = |d: usize| match d {
                    0 => cart.decomp.global[0],
                    _ => (0..cart.decomp.grid[d - 1])
                        .map(|c| cart.decomp.part(d, c).1)
                        .min()
                        .unwrap_or(0),
                };
                if let Some(d) = (0..3).find(|&d| thinnest(d) < layout.halo) {
                    return Err(PluginError::new(format!(
                        "{WHAT}: {} ghost layers around blocks of {} cells along direction {d} (the thinnest of the grid)",
                        layout.halo,
                        thinnest(d)
                    )));
                }
                g.exchange(cart, field.as_mut_slice());
                if let Exchanges::Rank { sent, .. } = ex {
                    // Ghosted::exchange's slabs: h layers of whole x rows
                    // each way along y, then h whole planes each way along z.
                    let [dx, dy, _] = g.dims();
                    let h = layout.halo;
                    let [p1, p2] = cart.decomp.grid;
                    let y = if p1 > 1 { 2 * h * layout.cells[2] * dx } else { 0 };
                    let z = if p2 > 1 { 2 * h * dx * dy } else { 0 };
                    count(sent, 0, 8 * (y + z));
                }
            }
        }
        Ok(())
    })
}

extern "C" fn sum_lines(ctx: CommCtx, lines: RSlice<'_, f64>) -> RResult<f64, PluginError> {
    const WHAT: &str = "sum_lines";
    boundary(WHAT, || match exchanges(ctx, WHAT)? {
        // The one-rank order of Cart::sum_lines: the lines as given.
        Exchanges::Alone => Ok(lines.iter().sum()),
        Exchanges::Rank { cart, .. } => {
            let b = cart.block.cells;
            check_len(WHAT, "the line sums", lines.len(), b[1] * b[2])?;
            Ok(cart.sum_lines(lines.as_slice()))
        }
    })
}

extern "C" fn reduce(ctx: CommCtx, op: ReduceV1, mut values: RSliceMut<'_, f64>) -> RResult<(), PluginError> {
    const WHAT: &str = "reduce";
    boundary(WHAT, || {
        let Exchanges::Rank { cart, .. } = exchanges(ctx, WHAT)? else {
            return Ok(());
        };
        let all = cart.all_gather(values.as_slice());
        if let Some(r) = all.iter().position(|v| v.len() != values.len()) {
            return Err(PluginError::new(format!(
                "{WHAT}: rank {r} gave {} values, this rank {}",
                all[r].len(),
                values.len()
            )));
        }
        for (i, v) in values.iter_mut().enumerate() {
            *v = all.iter().map(|a| a[i]).fold(all[0][i], |acc, x| pick(op, acc, x));
        }
        Ok(())
    })
}

/// The larger (or smaller) of `a` and `b`, whatever their order: NaN if
/// either is (`f64::max` would drop it), +0 over −0 for the largest and −0
/// for the smallest (`f64::max` may return either).
fn pick(op: ReduceV1, a: f64, b: f64) -> f64 {
    if a.is_nan() || b.is_nan() {
        return f64::NAN;
    }
    if a == b {
        if a != 0.0 {
            return a;
        }
        let (pos, neg) = (
            a.is_sign_positive() || b.is_sign_positive(),
            a.is_sign_negative() || b.is_sign_negative(),
        );
        return match op {
            ReduceV1::Max if pos => 0.0,
            ReduceV1::Min if neg => -0.0,
            _ => a,
        };
    }
    match op {
        ReduceV1::Max => a.max(b),
        ReduceV1::Min => a.min(b),
    }
}

fn pencil_of(p: PencilV1) -> Pencil {
    match p {
        PencilV1::X => Pencil::X,
        PencilV1::Y => Pencil::Y,
        PencilV1::Z => Pencil::Z,
    }
}

/// The index of `array`'s pencils in `cache`, built on first use.
fn pencils_for(cart: &Cart<'_>, cache: &mut Vec<Pencils>, array: ArrayV1, what: &str) -> Result<usize, PluginError> {
    let g = cart.decomp.global;
    if array.n[1..] != g[1..] || array.n[0] == 0 {
        return Err(PluginError::new(format!(
            "{what}: an array of {:?} elements; pencils span the box's y and z ({} x {}) and at least one x",
            array.n, g[1], g[2]
        )));
    }
    Ok(match cache.iter().position(|p| p.n == array.n) {
        Some(i) => i,
        None => {
            cache.push(Pencils::new(cart, array.n));
            cache.len() - 1
        }
    })
}

extern "C" fn pencil(ctx: CommCtx, array: ArrayV1, p: PencilV1) -> RResult<ExtentV1, PluginError> {
    const WHAT: &str = "pencil";
    boundary(WHAT, || match exchanges(ctx, WHAT)? {
        Exchanges::Alone => Ok(ExtentV1 {
            offset: [0; 3],
            len: array.n,
        }),
        Exchanges::Rank { cart, pencils, .. } => {
            let mut cache = pencils.borrow_mut();
            let i = pencils_for(cart, &mut cache, array, WHAT)?;
            let e = cache[i].extent(pencil_of(p));
            Ok(ExtentV1 {
                offset: e.map(|e| e.0),
                len: e.map(|e| e.1),
            })
        }
    })
}

extern "C" fn transpose(
    ctx: CommCtx,
    array: ArrayV1,
    from: PencilV1,
    to: PencilV1,
    src: RSlice<'_, f64>,
    mut dst: RSliceMut<'_, f64>,
) -> RResult<(), PluginError> {
    const WHAT: &str = "transpose";
    boundary(WHAT, || {
        let ex = exchanges(ctx, WHAT)?;
        use PencilV1::{X, Y, Z};
        if !matches!((from, to), (X, Y) | (Y, X) | (Y, Z) | (Z, Y)) {
            return Err(PluginError::new(format!(
                "{WHAT}: {from:?} to {to:?}; the transposes are X to Y, Y to X, Y to Z and Z to Y"
            )));
        }
        if !(array.width == 1 || array.width == 2) {
            return Err(PluginError::new(format!(
                "{WHAT}: {} words per element; 1 (real) or 2 (complex)",
                array.width
            )));
        }
        match ex {
            // One block: a grid of one rank over the array, the same packing.
            Exchanges::Alone => {
                let (comm, decomp) = alone(array.n, WHAT)?;
                let cart = comm
                    .cart(decomp)
                    .map_err(|e| PluginError::new(format!("{WHAT}: {e}")))?;
                let p = Pencils::new(&cart, array.n);
                run_transpose(
                    &p,
                    &cart,
                    array.width,
                    from,
                    to,
                    src.as_slice(),
                    dst.as_mut_slice(),
                    WHAT,
                )
            }
            Exchanges::Rank {
                cart, pencils, sent, ..
            } => {
                let mut cache = pencils.borrow_mut();
                let i = pencils_for(cart, &mut cache, array, WHAT)?;
                let p = &cache[i];
                let (s, d) = (src.as_slice(), dst.as_mut_slice());
                run_transpose(p, cart, array.width, from, to, s, d, WHAT)?;
                // What leaves: all but the elements in both this rank's
                // parts (the piece for itself).
                let (a, b) = (p.extent(pencil_of(from)), p.extent(pencil_of(to)));
                let overlap = |d: usize| {
                    let (lo, hi) = (a[d].0.max(b[d].0), (a[d].0 + a[d].1).min(b[d].0 + b[d].1));
                    hi.saturating_sub(lo)
                };
                let kept: usize = (0..3).map(overlap).product();
                count(sent, 1, 8 * array.width * (p.len(pencil_of(from)) - kept));
                Ok(())
            }
        }
    })
}

/// The world of one rank and its grid over a box of `cells`.
fn alone(
    cells: [usize; 3],
    what: &str,
) -> Result<(crate::parallel::Comm, crate::parallel::Decomposition), PluginError> {
    let limits = crate::parallel::Limits { halo: 0, quantum: 1 };
    let decomp = crate::parallel::Decomposition::new(cells, [1, 1], limits)
        .map_err(|e| PluginError::new(format!("{what}: {e}")))?;
    Ok((crate::parallel::Comm::alone(), decomp))
}

#[allow(clippy::too_many_arguments)]
fn run_transpose(
    p: &Pencils,
    cart: &Cart<'_>,
    w: usize,
    from: PencilV1,
    to: PencilV1,
    s: &[f64],
    d: &mut [f64],
    what: &str,
) -> Result<(), PluginError> {
    check_len(what, "the source", s.len(), w * p.len(pencil_of(from)))?;
    check_len(what, "the destination", d.len(), w * p.len(pencil_of(to)))?;
    if w == 1 {
        move_pencil(p, cart, from, to, s, d);
    } else {
        // SAFETY: [f64; 2] is two f64s with f64's alignment.
        let s2 = unsafe { std::slice::from_raw_parts(s.as_ptr().cast::<[f64; 2]>(), s.len() / 2) };
        let d2 = unsafe { std::slice::from_raw_parts_mut(d.as_mut_ptr().cast::<[f64; 2]>(), d.len() / 2) };
        move_pencil(p, cart, from, to, s2, d2);
    }
    Ok(())
}

fn move_pencil<T: crate::parallel::Plain + Default>(
    p: &Pencils,
    cart: &Cart<'_>,
    from: PencilV1,
    to: PencilV1,
    src: &[T],
    dst: &mut [T],
) {
    match (from, to) {
        (PencilV1::X, PencilV1::Y) => p.x_to_y(cart, src, dst),
        (PencilV1::Y, PencilV1::X) => p.y_to_x(cart, src, dst),
        (PencilV1::Y, PencilV1::Z) => p.y_to_z(cart, src, dst),
        _ => p.z_to_y(cart, src, dst),
    }
}

/// Minor page faults of this process so far (`/proc/self/stat` field 10):
/// each is a fresh page the kernel maps and zeroes, the cost of memory
/// allocated and returned within a step.
pub fn minor_faults() -> Option<u64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the command name, which is in parentheses.
    let rest = &stat[stat.rfind(')')? + 2..];
    rest.split_whitespace().nth(7)?.parse().ok()
}

/// A size line of this process's `/proc/self/status` (`VmRSS`: resident
/// now, `VmHWM`: the peak resident set), in bytes; `None` where the file
/// or the line is missing (not Linux).
pub fn resident_bytes(key: &str) -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.split(':').next() == Some(key))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The reduction's pick is the same bits in either order, keeps NaN,
    /// and gives +0 as the largest and −0 as the smallest of the zeros:
    /// so every rank, folding in rank order, has the serial answer.
    #[test]
    fn pick_is_order_independent_to_the_bit() {
        let v = [-0.0, 0.0, 1.0, -1.0, f64::NAN, 2.5, f64::INFINITY];
        for op in [ReduceV1::Max, ReduceV1::Min] {
            for &a in &v {
                for &b in &v {
                    let (x, y) = (pick(op, a, b), pick(op, b, a));
                    assert!(
                        x.to_bits() == y.to_bits() || (x.is_nan() && y.is_nan()),
                        "{op:?} {a} {b}"
                    );
                    if a.is_nan() || b.is_nan() {
                        assert!(x.is_nan());
                    }
                }
            }
        }
        assert_eq!(pick(ReduceV1::Max, -0.0, 0.0).to_bits(), 0.0f64.to_bits());
        assert_eq!(pick(ReduceV1::Min, 0.0, -0.0).to_bits(), (-0.0f64).to_bits());
        assert_eq!(pick(ReduceV1::Max, -1.0, 2.5), 2.5);
        assert_eq!(pick(ReduceV1::Min, -1.0, 2.5), -1.0);
    }
}
