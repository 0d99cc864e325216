//! The ranks of a run and the messages between them.
//!
//! [`Comm`] is the world: one rank when mesoflow was not started by an MPI
//! launcher (MPI is then not initialised at all, so a serial run is the
//! serial code), else the launcher's ranks through the `mpi` crate.
//! [`Cart`] is the world arranged on a decomposition's periodic grid, with
//! the three exchanges everything distributed is built from: with the
//! neighbours along y or z ([`Cart::shift_exchange`]), all-to-all inside a
//! row or column of the grid ([`Cart::alltoallv`]), and gathers of the
//! whole world ([`Cart::all_gather`]). Where a group is one rank each is a
//! copy, so a run on one rank goes through the same packing as a
//! distributed one.
//!
//! Messages are counted in 8-byte words; elements are [`Plain`] data.

use anyhow::{bail, Result};

use super::decomp::{Block, Decomposition};

/// Data that may cross between ranks as its bytes: `Copy`, a whole number
/// of 8-byte words, aligned to 8, without padding or pointers.
///
/// # Safety
/// The type's size is a multiple of 8 and its alignment 8, and any words
/// — all zero, or taken from values of any `Plain` type — are a valid
/// value of it (plain numbers and arrays of them).
pub unsafe trait Plain: Copy + Send + Sync + 'static {}
// SAFETY: one word each, every bit pattern valid.
unsafe impl Plain for f64 {}
// SAFETY: as f64.
unsafe impl Plain for u64 {}
// SAFETY: as f64.
unsafe impl Plain for i64 {}
// SAFETY: arrays of words, no padding.
unsafe impl<const N: usize> Plain for [f64; N] {}

/// The words of a slice of plain data.
#[cfg(feature = "mpi")]
pub(crate) fn words<T: Plain>(s: &[T]) -> &[u64] {
    const { assert!(std::mem::size_of::<T>().is_multiple_of(8) && std::mem::align_of::<T>() == 8) };
    // SAFETY: `Plain` is whole aligned words (checked above).
    unsafe { std::slice::from_raw_parts(s.as_ptr().cast(), std::mem::size_of_val(s) / 8) }
}

/// The words of a mutable slice of plain data.
#[cfg(feature = "mpi")]
pub(crate) fn words_mut<T: Plain>(s: &mut [T]) -> &mut [u64] {
    const { assert!(std::mem::size_of::<T>().is_multiple_of(8) && std::mem::align_of::<T>() == 8) };
    // SAFETY: as `words`; any words written come from values of `T`.
    unsafe { std::slice::from_raw_parts_mut(s.as_mut_ptr().cast(), std::mem::size_of_val(s) / 8) }
}

/// `len` elements of `T` in the reused word buffer `w` (grown as needed;
/// what it holds is overwritten before it is read).
pub(crate) fn plain_mut<T: Plain>(w: &mut Vec<u64>, len: usize) -> &mut [T] {
    const { assert!(std::mem::size_of::<T>().is_multiple_of(8) && std::mem::align_of::<T>() == 8) };
    let n = len * width::<T>();
    if w.len() < n {
        w.resize(n, 0);
    }
    // SAFETY: whole aligned words; zero words and words of earlier values
    // of plain types are valid values (`Plain`).
    unsafe { std::slice::from_raw_parts_mut(w.as_mut_ptr().cast(), len) }
}

/// Words per element of `T`.
fn width<T: Plain>() -> usize {
    std::mem::size_of::<T>() / 8
}

/// How the process was started.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Launch {
    /// Without an MPI launcher: one rank, MPI not initialised.
    Alone,
    /// By an MPI launcher (`mpirun`, `srun`, `mpiexec`) that announced this
    /// many ranks in the environment (`None`: it did not say).
    Launcher(Option<usize>),
}

impl Launch {
    /// Read off the environment the launchers set: Open MPI's
    /// `OMPI_COMM_WORLD_SIZE`, PMI's `PMI_SIZE`, Slurm's
    /// `SLURM_STEP_NUM_TASKS` under `srun`; `PMIX_RANK` alone (a PMIx
    /// launcher that gives no size) is a launch of unknown size.
    pub fn detect() -> Launch {
        let size = |k: &str| std::env::var(k).ok().and_then(|v| v.trim().parse::<usize>().ok());
        if let Some(n) = size("OMPI_COMM_WORLD_SIZE").or_else(|| size("PMI_SIZE")) {
            return Launch::Launcher(Some(n));
        }
        if std::env::var_os("PMIX_RANK").is_some() || std::env::var_os("SLURM_STEP_ID").is_some() {
            return Launch::Launcher(size("SLURM_STEP_NUM_TASKS"));
        }
        Launch::Alone
    }

    /// Whether this may be one of several ranks (a launch of several, or
    /// of a size the launcher did not give).
    pub fn several(self) -> bool {
        matches!(self, Launch::Launcher(n) if n != Some(1))
    }

    /// The variables [`Launch::detect`] and [`Launch::rank`] read: a
    /// harness that starts mesoflow from inside a launched process removes
    /// them, so that the child is not taken for a rank.
    pub const VARIABLES: [&'static str; 9] = [
        "OMPI_COMM_WORLD_SIZE",
        "OMPI_COMM_WORLD_RANK",
        "PMI_SIZE",
        "PMI_RANK",
        "PMIX_RANK",
        "SLURM_STEP_ID",
        "SLURM_STEP_NUM_TASKS",
        "SLURM_NTASKS",
        "SLURM_PROCID",
    ];

    /// This process's rank as the launcher announced it (0 alone), read
    /// before MPI starts: for a message only rank 0 should print.
    pub fn rank() -> usize {
        ["OMPI_COMM_WORLD_RANK", "PMI_RANK", "PMIX_RANK", "SLURM_PROCID"]
            .iter()
            .find_map(|k| std::env::var(k).ok().and_then(|v| v.trim().parse().ok()))
            .unwrap_or(0)
    }
}

#[cfg(feature = "mpi")]
mod engine {
    //! The `mpi` crate's side: the world, its Cartesian grid and its two
    //! kinds of sub-communicator.
    use mpi::datatype::{Partition, PartitionMut};
    use mpi::topology::{CartesianCommunicator, Communicator, SimpleCommunicator};
    use mpi::traits::*;

    pub struct World {
        pub world: SimpleCommunicator,
        // Last: MPI is finalised when the universe drops, after the
        // communicators above.
        pub _universe: mpi::environment::Universe,
    }

    pub struct Grid {
        pub cart: CartesianCommunicator,
        /// Ranks that share a z coordinate (vary along y): size p1.
        pub row: CartesianCommunicator,
        /// Ranks that share a y coordinate (vary along z): size p2.
        pub col: CartesianCommunicator,
    }

    pub fn init() -> Result<World, String> {
        let (universe, provided) = mpi::initialize_with_threading(mpi::Threading::Funneled)
            .ok_or("MPI could not be initialised (it was already, or the launcher's environment is incomplete)")?;
        if provided < mpi::Threading::Funneled {
            return Err(format!("this MPI offers threading {provided:?}; mesoflow needs Funneled (one thread talks, the others compute)"));
        }
        let world = universe.world();
        // A panic on one rank would otherwise unwind into MPI_Finalize,
        // which waits for ranks that wait for this one: abort them all.
        if world.size() > 1 {
            let previous = std::panic::take_hook();
            std::panic::set_hook(Box::new(move |info| {
                previous(info);
                // SAFETY: MPI is initialised; MPI_Abort ends every rank.
                unsafe {
                    mpi::ffi::MPI_Abort(mpi::ffi::RSMPI_COMM_WORLD, 101);
                }
            }));
        }
        Ok(World {
            world,
            _universe: universe,
        })
    }

    pub fn grid(w: &World, p: [usize; 2]) -> Option<Grid> {
        let cart = w
            .world
            .create_cartesian_communicator(&[p[0] as i32, p[1] as i32], &[true, true], false)?;
        let row = cart.subgroup(&[true, false]);
        let col = cart.subgroup(&[false, true]);
        Some(Grid { cart, row, col })
    }

    pub fn sendrecv(c: &CartesianCommunicator, send: &[u64], to: usize, recv: &mut [u64], from: usize) {
        let (to, from) = (c.process_at_rank(to as i32), c.process_at_rank(from as i32));
        mpi::point_to_point::send_receive_into(send, &to, recv, &from);
    }

    pub fn alltoallv(
        c: &CartesianCommunicator,
        send: &[u64],
        sc: &[i32],
        sd: &[i32],
        recv: &mut [u64],
        rc: &[i32],
        rd: &[i32],
    ) {
        let s = Partition::new(send, sc, sd);
        let mut r = PartitionMut::new(recv, rc, rd);
        c.all_to_all_varcount_into(&s, &mut r);
    }

    pub fn allgatherv(c: &CartesianCommunicator, send: &[u64], recv: &mut [u64], rc: &[i32], rd: &[i32]) {
        let mut r = PartitionMut::new(recv, rc, rd);
        c.all_gather_varcount_into(send, &mut r);
    }

    /// Every rank's `send` into rank 0's `recv` (partitioned by `rc`,
    /// `rd`; empty elsewhere).
    pub fn gatherv(c: &CartesianCommunicator, send: &[u64], recv: &mut [u64], rc: &[i32], rd: &[i32]) {
        let root = c.process_at_rank(0);
        if c.rank() == 0 {
            let mut r = PartitionMut::new(recv, rc, rd);
            root.gather_varcount_into_root(send, &mut r);
        } else {
            root.gather_varcount_into(send);
        }
    }

    /// Every rank's `n` on rank 0 (elsewhere: empty).
    pub fn gather_count(c: &CartesianCommunicator, n: u64) -> Vec<u64> {
        let root = c.process_at_rank(0);
        if c.rank() == 0 {
            let mut all = vec![0u64; c.size() as usize];
            root.gather_into_root(&n, &mut all[..]);
            all
        } else {
            root.gather_into(&n);
            Vec::new()
        }
    }

    pub fn allgather_count(c: &CartesianCommunicator, n: u64) -> Vec<u64> {
        let mut all = vec![0u64; c.size() as usize];
        c.all_gather_into(&n, &mut all[..]);
        all
    }

    pub fn rank(w: &World) -> (usize, usize) {
        (w.world.rank() as usize, w.world.size() as usize)
    }
}

/// The world of a run.
pub struct Comm {
    rank: usize,
    size: usize,
    #[cfg(feature = "mpi")]
    mpi: Option<engine::World>,
    /// Neither `Send` nor `Sync`, whatever the MPI's handle types: MPI is
    /// funnelled through the thread that started it.
    _funnelled: std::marker::PhantomData<*const ()>,
}

impl Comm {
    /// One rank, without MPI.
    pub fn alone() -> Comm {
        Comm {
            rank: 0,
            size: 1,
            #[cfg(feature = "mpi")]
            mpi: None,
            _funnelled: std::marker::PhantomData,
        }
    }

    /// The world as the process was started: MPI initialised (once per
    /// process; funnelled: only the thread that called this talks to other
    /// ranks, the rayon pools compute) when a launcher started it, one rank
    /// without MPI otherwise. Refused if a launcher started this build
    /// without MPI on several ranks, or MPI cannot start.
    pub fn from_launch() -> Result<Comm> {
        match Launch::detect() {
            Launch::Alone => Ok(Comm::alone()),
            #[cfg(feature = "mpi")]
            Launch::Launcher(_) => {
                let w = engine::init().map_err(anyhow::Error::msg)?;
                let (rank, size) = engine::rank(&w);
                Ok(Comm {
                    rank,
                    size,
                    mpi: Some(w),
                    _funnelled: std::marker::PhantomData,
                })
            }
            #[cfg(not(feature = "mpi"))]
            Launch::Launcher(Some(1)) => Ok(Comm::alone()),
            #[cfg(not(feature = "mpi"))]
            Launch::Launcher(_) => bail!(
                "started by an MPI launcher, but this mesoflow was built without MPI (cargo feature `mpi` of the `mesoflow` crate)"
            ),
        }
    }

    /// This rank.
    pub fn rank(&self) -> usize {
        self.rank
    }

    /// Ranks in the world.
    pub fn size(&self) -> usize {
        self.size
    }

    /// Whether this is rank 0 (the one that prints and writes run files).
    pub fn is_root(&self) -> bool {
        self.rank == 0
    }

    /// End MPI on this rank (`MPI_Finalize`) at the end of a process that
    /// keeps its `Comm` for good (a leaked one, which is never dropped):
    /// call it last, after everything that exchanges is gone.
    pub fn finish(&self) {
        #[cfg(feature = "mpi")]
        if self.mpi.is_some() {
            // SAFETY: MPI is initialised and, the caller says, unused from
            // here on; the world is never dropped (no second finalize).
            unsafe {
                mpi::ffi::MPI_Finalize();
            }
        }
    }

    /// End every rank now with exit code `code` (`MPI_Abort`; alone, the
    /// process exits): for a failure on one rank, which the others would
    /// wait for in their next exchange.
    pub fn abort(&self, code: i32) -> ! {
        #[cfg(feature = "mpi")]
        if self.mpi.is_some() {
            // SAFETY: MPI is initialised; MPI_Abort ends every rank.
            unsafe {
                mpi::ffi::MPI_Abort(mpi::ffi::RSMPI_COMM_WORLD, code);
            }
        }
        std::process::exit(code)
    }

    /// The world on `decomp`'s grid, which must have as many ranks as the
    /// world.
    pub fn cart(&self, decomp: Decomposition) -> Result<Cart<'_>> {
        if decomp.ranks() != self.size {
            bail!(
                "a {} x {} grid has {} ranks; the run has {}",
                decomp.grid[0],
                decomp.grid[1],
                decomp.ranks(),
                self.size
            );
        }
        #[cfg(feature = "mpi")]
        let grid = match &self.mpi {
            Some(w) => Some(
                engine::grid(w, decomp.grid)
                    .ok_or_else(|| anyhow::anyhow!("MPI could not build the {:?} grid", decomp.grid))?,
            ),
            None => None,
        };
        let coords = decomp.coords(self.rank);
        let block = decomp.block(self.rank);
        Ok(Cart {
            decomp,
            rank: self.rank,
            coords,
            block,
            #[cfg(feature = "mpi")]
            grid,
            _world: std::marker::PhantomData,
        })
    }
}

/// Which ranks of the grid take part in an all-to-all.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Group {
    /// The ranks that share this rank's z coordinate, ordered along y
    /// (`p1` of them; member index = y coordinate).
    Row,
    /// The ranks that share this rank's y coordinate, ordered along z
    /// (`p2` of them; member index = z coordinate).
    Col,
}

/// The world arranged on a decomposition's grid.
pub struct Cart<'w> {
    /// The decomposition.
    pub decomp: Decomposition,
    /// This rank.
    pub rank: usize,
    /// This rank's grid coordinates.
    pub coords: [usize; 2],
    /// This rank's block.
    pub block: Block,
    #[cfg(feature = "mpi")]
    grid: Option<engine::Grid>,
    _world: std::marker::PhantomData<&'w Comm>,
}

/// An MPI count or displacement of `n` words, refused beyond `i32` (a
/// panic, which aborts every rank).
#[cfg(feature = "mpi")]
fn count(n: usize) -> i32 {
    i32::try_from(n).expect("a message or buffer of more than 2^31 words (16 GiB) in one MPI call")
}

/// Counts and displacements (in words) of parts of `lens` elements of `w` words.
#[cfg(feature = "mpi")]
fn layout(lens: &[usize], w: usize) -> (Vec<i32>, Vec<i32>) {
    let c: Vec<i32> = lens.iter().map(|&n| count(n * w)).collect();
    let mut d = Vec::with_capacity(c.len());
    let mut at = 0usize;
    for &n in lens {
        d.push(count(at));
        at += n * w;
    }
    (c, d)
}

impl Cart<'_> {
    /// Ranks in `group`, and this rank's index in it.
    pub fn group(&self, g: Group) -> (usize, usize) {
        match g {
            Group::Row => (self.decomp.grid[0], self.coords[0]),
            Group::Col => (self.decomp.grid[1], self.coords[1]),
        }
    }

    /// Exchange with the neighbours along direction `d` (1: y, 2: z):
    /// `to_lo` goes to the rank below (which receives it as its
    /// `from_hi`), `to_hi` to the rank above; this rank receives the
    /// lower neighbour's `to_hi` into `from_lo` and the upper's `to_lo`
    /// into `from_hi`, each receive as long as what the neighbour sends
    /// (messages of varying length exchange their counts first). The box
    /// is periodic: with one rank along `d`, both neighbours are this rank
    /// and the exchange is two copies.
    pub fn shift_exchange<T: Plain>(&self, d: usize, to_lo: &[T], to_hi: &[T], from_lo: &mut [T], from_hi: &mut [T]) {
        assert!(d == 1 || d == 2, "direction {d}");
        if self.decomp.grid[d - 1] == 1 {
            assert!(
                to_lo.len() == from_hi.len() && to_hi.len() == from_lo.len(),
                "exchange lengths"
            );
            from_hi.copy_from_slice(to_lo);
            from_lo.copy_from_slice(to_hi);
            return;
        }
        #[cfg(feature = "mpi")]
        if let Some(g) = &self.grid {
            let c = self.coords.map(|c| c as isize);
            let step = |s: isize| {
                let mut n = c;
                n[d - 1] += s;
                self.decomp.rank_at(n)
            };
            let (lo, hi) = (step(-1), step(1));
            engine::sendrecv(&g.cart, words(to_lo), lo, words_mut(from_hi), hi);
            engine::sendrecv(&g.cart, words(to_hi), hi, words_mut(from_lo), lo);
            return;
        }
        unreachable!("a grid of several ranks without MPI");
    }

    /// All-to-all inside `group`: `send` holds, member after member, the
    /// `send_lens[m]` elements for member `m`; `recv` receives, member
    /// after member, `recv_lens[m]` elements from member `m`.
    pub fn alltoallv<T: Plain>(&self, g: Group, send: &[T], send_lens: &[usize], recv: &mut [T], recv_lens: &[usize]) {
        let (n, _me) = self.group(g);
        assert!(send_lens.len() == n && recv_lens.len() == n, "one length per member");
        assert_eq!(send.len(), send_lens.iter().sum::<usize>(), "send length");
        assert_eq!(recv.len(), recv_lens.iter().sum::<usize>(), "receive length");
        if n == 1 {
            recv.copy_from_slice(send);
            return;
        }
        #[cfg(feature = "mpi")]
        if let Some(grid) = &self.grid {
            let w = width::<T>();
            let (sc, sd) = layout(send_lens, w);
            let (rc, rd) = layout(recv_lens, w);
            let c = match g {
                Group::Row => &grid.row,
                Group::Col => &grid.col,
            };
            engine::alltoallv(c, words(send), &sc, &sd, words_mut(recv), &rc, &rd);
            return;
        }
        unreachable!("a group of several ranks without MPI");
    }

    /// Records of `w` words to the members of `group`: `send` holds,
    /// member after member, `counts[m]` records for member `m`; the
    /// counts travel first, then the records. What this rank receives,
    /// member after member.
    pub fn exchange_records(&self, g: Group, w: usize, send: &[u64], counts: &[usize]) -> Vec<u64> {
        let (members, _) = self.group(g);
        let ones = vec![1usize; members];
        let sc: Vec<u64> = counts.iter().map(|&c| c as u64).collect();
        let mut rc = vec![0u64; members];
        self.alltoallv(g, &sc, &ones, &mut rc, &ones);
        let recv_lens: Vec<usize> = rc.iter().map(|&c| c as usize * w).collect();
        let send_lens: Vec<usize> = counts.iter().map(|&c| c * w).collect();
        let mut recv = vec![0u64; recv_lens.iter().sum()];
        self.alltoallv(g, send, &send_lens, &mut recv, &recv_lens);
        recv
    }

    /// Every rank's `local`, rank after rank, on every rank.
    pub fn all_gather<T: Plain + Default>(&self, local: &[T]) -> Vec<Vec<T>> {
        self.gather_parts(local, true)
    }

    /// Every rank's `local`, rank after rank, on rank 0 (the others get
    /// none): [`Cart::all_gather`] for what rank 0 alone needs.
    pub fn gather<T: Plain + Default>(&self, local: &[T]) -> Vec<Vec<T>> {
        self.gather_parts(local, false)
    }

    /// The grid's communicator as MPI's own handle, for a library that
    /// takes one (parallel HDF5); none for a single rank.
    #[cfg(feature = "mpi")]
    pub fn raw_comm(&self) -> Option<mpi::ffi::MPI_Comm> {
        use mpi::raw::AsRaw;
        match self.decomp.ranks() {
            1 => None,
            _ => self.grid.as_ref().map(|g| g.cart.as_raw()),
        }
    }

    /// Every rank's `local`, rank after rank, on every rank (`everywhere`)
    /// or on rank 0 alone.
    fn gather_parts<T: Plain + Default>(&self, local: &[T], everywhere: bool) -> Vec<Vec<T>> {
        if self.decomp.ranks() == 1 {
            return vec![local.to_vec()];
        }
        #[cfg(feature = "mpi")]
        if let Some(grid) = &self.grid {
            let w = width::<T>();
            let n = local.len() as u64;
            let counts = if everywhere {
                engine::allgather_count(&grid.cart, n)
            } else {
                engine::gather_count(&grid.cart, n)
            };
            let lens: Vec<usize> = counts.into_iter().map(|n| n as usize).collect();
            let (rc, rd) = layout(&lens, w);
            let mut all = vec![T::default(); lens.iter().sum()];
            if everywhere {
                engine::allgatherv(&grid.cart, words(local), words_mut(&mut all), &rc, &rd);
            } else {
                engine::gatherv(&grid.cart, words(local), words_mut(&mut all), &rc, &rd);
            }
            let mut out = Vec::with_capacity(lens.len());
            let mut at = 0;
            for n in lens {
                out.push(all[at..at + n].to_vec());
                at += n;
            }
            return out;
        }
        let _ = everywhere;
        unreachable!("a grid of several ranks without MPI");
    }

    /// The sum of a field's x-line sums in global line order: `lines`
    /// holds this block's line sums, `y` fastest (`j + ny_block k`); the
    /// result, on every rank, adds the lines of the whole box in the order
    /// `j + ny k` — the same bits for every grid and rank count, equal to
    /// a serial loop that sums each x line and then the lines in that
    /// order.
    pub fn sum_lines(&self, lines: &[f64]) -> f64 {
        let g = self.decomp.global;
        assert_eq!(
            lines.len(),
            self.block.cells[1] * self.block.cells[2],
            "one sum per x line of the block"
        );
        let all = self.all_gather(lines);
        let mut global = vec![0.0; g[1] * g[2]];
        for (r, part) in all.iter().enumerate() {
            let b = self.decomp.block(r);
            for k in 0..b.cells[2] {
                for j in 0..b.cells[1] {
                    global[(b.offset[1] + j) + g[1] * (b.offset[2] + k)] = part[j + b.cells[1] * k];
                }
            }
        }
        global.iter().sum()
    }

    /// The whole box's field, cell `i + nx (j + ny k)`, assembled on
    /// every rank from each rank's block (`block_field`, x fastest, no
    /// ghosts) — for outputs and tests, not for stepping.
    pub fn assemble<T: Plain + Default>(&self, block_field: &[T]) -> Vec<T> {
        assert_eq!(block_field.len(), self.block.len(), "one value per cell of the block");
        self.place(&self.all_gather(block_field))
    }

    /// [`Cart::assemble`] on rank 0 alone (every rank calls it together;
    /// the others get `None`): for a checkpoint.
    pub fn assemble_on_root<T: Plain + Default>(&self, block_field: &[T]) -> Option<Vec<T>> {
        assert_eq!(block_field.len(), self.block.len(), "one value per cell of the block");
        let parts = self.gather(block_field);
        (self.rank == 0).then(|| self.place(&parts))
    }

    /// The whole box's field from every rank's block, rank after rank.
    fn place<T: Plain + Default>(&self, all: &[Vec<T>]) -> Vec<T> {
        let g = self.decomp.global;
        let mut out = vec![T::default(); g.iter().product()];
        for (r, part) in all.iter().enumerate() {
            let b = self.decomp.block(r);
            for k in 0..b.cells[2] {
                for j in 0..b.cells[1] {
                    let src = &part[g[0] * (j + b.cells[1] * k)..][..g[0]];
                    let at = g[0] * ((b.offset[1] + j) + g[1] * (b.offset[2] + k));
                    out[at..at + g[0]].copy_from_slice(src);
                }
            }
        }
        out
    }
}
