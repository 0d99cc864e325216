//! The periodic mesh as the solver walks it: cells, spacing, neighbour
//! offsets, plane-parallel loops, and the projection's target divergence.

use mesoflow_abi::{DomainV1, GhostedV1, HostV2, MeshV1, PluginError, ReduceV1};
use mesoflow_fft::Shared;

use crate::kernel::{Around, Face};

pub(crate) type V3 = [Vec<f64>; 3];

pub(crate) fn zeros3(n: usize) -> V3 {
    [vec![0.0; n], vec![0.0; n], vec![0.0; n]]
}

/// The mesh as the solver stores it: the whole periodic box, whose
/// neighbours wrap (`halo` 0), or a block of a distributed box in the
/// ghosted layout of [`GhostedV1`] (`halo` layers on every side, filled by
/// the host's halo exchange), whose neighbours are its ghosts. Cells
/// `(i, j, k)` count from the block's first interior cell.
#[derive(Clone)]
pub(crate) struct Grid {
    /// Interior cells per direction.
    pub(crate) n: [usize; 3],
    pub(crate) h: [f64; 3],
    /// Ghost layers on every side (0: the whole box).
    pub(crate) halo: usize,
    /// Cells of the whole box.
    pub(crate) global: [usize; 3],
    /// Global index of the first interior cell per direction.
    pub(crate) offset: [usize; 3],
}

impl Grid {
    pub(crate) fn new(m: &MeshV1) -> Grid {
        Grid {
            n: m.cells,
            h: m.spacing,
            halo: 0,
            global: m.cells,
            offset: [0; 3],
        }
    }

    /// The block `m` (its interior cells) of the box `domain`, stored with
    /// `domain.halo` ghost layers.
    pub(crate) fn block(m: &MeshV1, domain: &DomainV1) -> Grid {
        Grid {
            n: m.cells,
            h: m.spacing,
            halo: domain.halo,
            global: domain.cells,
            offset: domain.offset,
        }
    }

    /// Whether this is a block of a distributed box (ghosts, no wrap).
    #[inline]
    pub(crate) fn is_block(&self) -> bool {
        self.halo > 0
    }

    /// The ghosted layout of the host's halo exchange.
    pub(crate) fn layout(&self) -> GhostedV1 {
        GhostedV1 {
            cells: self.n,
            halo: self.halo,
        }
    }

    /// Stored cells per direction, ghosts included.
    #[inline]
    pub(crate) fn dims(&self) -> [usize; 3] {
        self.n.map(|n| n + 2 * self.halo)
    }

    #[inline]
    pub(crate) fn idx(&self, i: usize, j: usize, k: usize) -> usize {
        let (g, d) = (self.halo, self.dims());
        (i + g) + d[0] * ((j + g) + d[1] * (k + g))
    }

    /// Stored values per array (ghosts included).
    pub(crate) fn len(&self) -> usize {
        self.dims().iter().product()
    }

    /// Interior cells.
    pub(crate) fn cells(&self) -> usize {
        self.n.iter().product()
    }

    /// The index ranges of plane k's interior cells, in order: the plane
    /// on the whole box, its rows on a block.
    #[inline]
    pub(crate) fn runs(&self, k: usize) -> impl Iterator<Item = std::ops::Range<usize>> + '_ {
        let (count, len) = if self.is_block() {
            (self.n[1], self.n[0])
        } else {
            (1, self.n[0] * self.n[1])
        };
        (0..count).map(move |j| {
            let s = self.idx(0, j, k);
            s..s + len
        })
    }

    /// Index offsets from cell (i, j, k) to its periodic neighbours along
    /// each axis, (up, down). Offsets along different axes add (the axes
    /// wrap independently): id + up[d] + down[c] is the cell one up along d
    /// and one down along c. On a block the neighbours of interior cells
    /// are stored (ghosts at the edges): no wrap.
    #[inline]
    pub(crate) fn deltas(&self, i: usize, j: usize, k: usize) -> ([isize; 3], [isize; 3]) {
        let d = self.dims();
        let s = [1, d[0] as isize, (d[0] * d[1]) as isize];
        if self.is_block() {
            return (s, s.map(|v| -v));
        }
        let n = self.n;
        let v = [i, j, k];
        let up = |d: usize| {
            if v[d] + 1 == n[d] {
                -(s[d] * (n[d] as isize - 1))
            } else {
                s[d]
            }
        };
        let dn = |d: usize| if v[d] == 0 { s[d] * (n[d] as isize - 1) } else { -s[d] };
        ([up(0), up(1), up(2)], [dn(0), dn(1), dn(2)])
    }

    /// [`Grid::deltas`] of cell (i, j, k) from `row`, those of the row's
    /// first cell (0, j, k): along a row only the x offsets change.
    #[inline]
    pub(crate) fn deltas_along(&self, i: usize, row: ([isize; 3], [isize; 3])) -> ([isize; 3], [isize; 3]) {
        if self.is_block() {
            return row;
        }
        let n0 = self.n[0] as isize;
        let (mut p, mut m) = row;
        p[0] = if i as isize + 1 == n0 { -(n0 - 1) } else { 1 };
        m[0] = if i == 0 { n0 - 1 } else { -1 };
        (p, m)
    }

    /// Fill the ghosts of `a` on a block (nothing on the whole box).
    pub(crate) fn exchange(&self, host: &HostV2, a: &mut [f64]) -> Result<(), PluginError> {
        if self.is_block() {
            host.exchange_halo(self.layout(), a)?;
        }
        Ok(())
    }

    /// The interior of `a` into `out` (the block's cells, x fastest).
    pub(crate) fn interior_of(&self, a: &[f64], out: &mut [f64]) {
        let mut o = 0;
        for k in 0..self.n[2] {
            for r in self.runs(k) {
                out[o..o + r.len()].copy_from_slice(&a[r.clone()]);
                o += r.len();
            }
        }
    }

    /// `a`'s interior from `src` (the block's cells, x fastest).
    pub(crate) fn set_interior(&self, src: &[f64], a: &mut [f64]) {
        let mut o = 0;
        for k in 0..self.n[2] {
            for r in self.runs(k) {
                let l = r.len();
                a[r].copy_from_slice(&src[o..o + l]);
                o += l;
            }
        }
    }
}

/// Run `f(k, plane_range)` for every k-plane on the runtime's pool.
pub(crate) fn planes(host: &HostV2, g: &Grid, f: &(dyn Fn(usize) + Sync)) -> Result<(), PluginError> {
    host.par_for(g.n[2], f)
}

/// Visit every face plane by plane on the runtime's pool, with the
/// visitor `make(k)` builds for plane k, writing `out`.
pub(crate) fn by_plane<V: Face, M: Fn(usize) -> V + Sync>(
    host: &HostV2,
    g: &Grid,
    out: &mut [f64],
    make: M,
) -> Result<(), PluginError> {
    let o = Shared::new(out);
    let n0 = g.n[0];
    planes(host, g, &|k| {
        let mut v = make(k);
        let wide = wide_simd();
        for j in 0..g.n[1] {
            // SAFETY: the rows of plane k are this task's.
            let r = unsafe { o.slice(g.idx(0, j, k), n0) };
            if wide {
                // SAFETY: the CPU has AVX2 (checked at run time).
                unsafe { row_avx2(g, j, k, &mut v, r) };
            } else {
                crate::kernel::row(g, j, k, &mut v, r);
            }
        }
    })
}

/// `out[i] = f(out[i], [ins[0][i], …])` for every stored cell (or face)
/// of the mesh, ghosts included (consistent ghosts stay consistent), plane
/// by plane on the runtime's pool: an element-wise pass, so the same bits
/// as the serial loop.
pub(crate) fn cellwise<const N: usize, F: Fn(f64, [f64; N]) -> f64 + Sync>(
    host: &HostV2,
    g: &Grid,
    out: &mut [f64],
    ins: [&[f64]; N],
    f: F,
) -> Result<(), PluginError> {
    let d = g.dims();
    let plane = d[0] * d[1];
    assert!(out.len() == plane * d[2] && ins.iter().all(|a| a.len() == out.len()));
    let o = Shared::new(out);
    host.par_for(d[2], |k| {
        let r = k * plane..(k + 1) * plane;
        // SAFETY: plane k is this task's.
        let out = unsafe { o.slice(r.start, plane) };
        let ins = ins.map(|a| &a[r.clone()]);
        for (i, v) in out.iter_mut().enumerate() {
            *v = f(*v, ins.map(|a| a[i]));
        }
    })
}

/// Whether the CPU runs [`row_avx2`]: AVX2 on x86-64.
#[inline]
fn wide_simd() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx2")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// [`crate::kernel::row`] compiled for AVX2: four faces per instruction
/// where the loop along x vectorises. The same operations in the same
/// order (no fused multiply-add: Rust does not contract), so the same bits
/// as the baseline build.
///
/// # Safety
/// The CPU must have AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn row_avx2<V: Face>(g: &Grid, j: usize, k: usize, v: &mut V, out: &mut [f64]) {
    crate::kernel::row(g, j, k, v, out)
}

#[cfg(not(target_arch = "x86_64"))]
unsafe fn row_avx2<V: Face>(g: &Grid, j: usize, k: usize, v: &mut V, out: &mut [f64]) {
    crate::kernel::row(g, j, k, v, out)
}

/// `out[id] = f(v(id), v(lo))` (or, with `add`, `out[id] += …`) for every
/// face `id` of component `c`, `lo` the cell below it along `c` and v(i)
/// the values of the arrays `input` at cell i, plane by plane on the
/// runtime's pool.
pub(crate) fn each_face<const N: usize, F: Fn([f64; N], [f64; N]) -> f64 + Sync>(
    host: &HostV2,
    g: &Grid,
    c: usize,
    out: &mut [f64],
    add: bool,
    input: [&[f64]; N],
    f: F,
) -> Result<(), PluginError> {
    /// The component and `add` as constants: the neighbour below along
    /// `C` at a fixed offset and no branch per face, so that the row's
    /// inside loop vectorises.
    struct Op<'a, const N: usize, const C: usize, const ADD: bool, F> {
        input: [&'a [f64]; N],
        f: &'a F,
    }
    impl<const N: usize, const C: usize, const ADD: bool, F: Fn([f64; N], [f64; N]) -> f64> Face for Op<'_, N, C, ADD, F> {
        #[inline(always)]
        fn face<A: Around>(&mut self, w: &mut f64, nb: &A) {
            let at = self.input.map(|a| nb.at(a, [0; 3]));
            let lo = self.input.map(|a| nb.at(a, crate::kernel::unit(C, -1)));
            let v = (self.f)(at, lo);
            if ADD {
                *w += v;
            } else {
                *w = v;
            }
        }
    }
    if input.iter().any(|a| a.len() != g.len()) || out.len() != g.len() {
        return Err(PluginError::new("a face field does not match the mesh"));
    }
    let f = &f;
    match (c, add) {
        (0, false) => by_plane(host, g, out, |_| Op::<N, 0, false, F> { input, f }),
        (1, false) => by_plane(host, g, out, |_| Op::<N, 1, false, F> { input, f }),
        (2, false) => by_plane(host, g, out, |_| Op::<N, 2, false, F> { input, f }),
        (0, true) => by_plane(host, g, out, |_| Op::<N, 0, true, F> { input, f }),
        (1, true) => by_plane(host, g, out, |_| Op::<N, 1, true, F> { input, f }),
        (2, true) => by_plane(host, g, out, |_| Op::<N, 2, true, F> { input, f }),
        _ => Err(PluginError::new(format!("no face component {c}"))),
    }
}

/// `f(k)` for every k-plane on the runtime's pool, in plane order: the
/// parts of a reduction whose result does not depend on how its terms are
/// grouped (a minimum, a maximum), combined by the caller.
pub(crate) fn per_plane<T: Send + Copy + Default, F: Fn(usize) -> T + Sync>(
    host: &HostV2,
    g: &Grid,
    f: F,
) -> Result<Vec<T>, PluginError> {
    let mut out = vec![T::default(); g.n[2]];
    let o = Shared::new(&mut out);
    planes(host, g, &|k| {
        // SAFETY: element k is this task's.
        let slot = unsafe { o.slice(k, 1) };
        slot[0] = f(k);
    })?;
    Ok(out)
}

/// The largest |a| over every cell, on the runtime's pool
/// (the same values as a serial pass: neither depends on the order).
pub(crate) fn abs_max(host: &HostV2, g: &Grid, a: &[f64]) -> Result<f64, PluginError> {
    let parts = per_plane(host, g, |k| {
        g.runs(k)
            .fold(0.0f64, |m, r| a[r].iter().fold(m, |m, v| m.max(v.abs())))
    })?;
    Ok(parts.into_iter().fold(0.0f64, f64::max))
}

/// `v` reduced over the ranks on a block (as it is on the whole box).
pub(crate) fn over_ranks(host: &HostV2, g: &Grid, op: ReduceV1, v: f64) -> Result<f64, PluginError> {
    if !g.is_block() {
        return Ok(v);
    }
    let mut a = [v];
    host.reduce(op, &mut a)?;
    Ok(a[0])
}

/// The box's sum of `f(i)` over the interior cells: each x line's sum,
/// then the lines' sums in the global line order `j + ny k` (on a block,
/// the host's `sum_lines`): the same bits on the whole box and on any
/// grid of blocks.
pub(crate) fn box_sum(host: &HostV2, g: &Grid, f: impl Fn(usize) -> f64 + Sync) -> Result<f64, PluginError> {
    let [n0, n1, n2] = g.n;
    let mut lines = vec![0.0; n1 * n2];
    {
        let out = Shared::new(&mut lines);
        // Each line's sum in its order; four lines at a time, so that four
        // independent chains of additions overlap (the same sums).
        host.par_for(n2, |k| {
            // SAFETY: plane k's line sums are this task's.
            let own = unsafe { out.slice(k * n1, n1) };
            let mut j = 0;
            while j + 4 <= n1 {
                let r = [0, 1, 2, 3].map(|q| g.idx(0, j + q, k));
                let mut acc = [0.0f64; 4];
                for i in 0..n0 {
                    for q in 0..4 {
                        acc[q] += f(r[q] + i);
                    }
                }
                own[j..j + 4].copy_from_slice(&acc);
                j += 4;
            }
            for (j, o) in own.iter_mut().enumerate().skip(j) {
                let r = g.idx(0, j, k);
                let mut acc = 0.0;
                for i in r..r + n0 {
                    acc += f(i);
                }
                *o = acc;
            }
        })?;
    }
    if g.is_block() {
        host.sum_lines(&lines)
    } else {
        Ok(lines.iter().sum())
    }
}

/// The smallest and largest face mean ½ (a[id] + a[lo]) over the faces of
/// component `c`, plane by plane on the runtime's pool (min and max do not
/// depend on the order they are taken in).
pub(crate) fn face_extrema(host: &HostV2, g: &Grid, c: usize, a: &[f64]) -> Result<(f64, f64), PluginError> {
    if g.is_block() {
        // Each face and the cell below it (a ghost at the block's lower
        // edges, which must be filled).
        let below = g.deltas(0, 0, 0).1[c];
        let parts = per_plane(host, g, |k| {
            let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
            for r in g.runs(k) {
                for i in r {
                    let v = 0.5 * (a[i] + a[i.wrapping_add_signed(below)]);
                    lo = lo.min(v);
                    hi = hi.max(v);
                }
            }
            (lo, hi)
        })?;
        return Ok(parts
            .into_iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), (l, h)| {
                (lo.min(l), hi.max(h))
            }));
    }
    let (n0, plane) = (g.n[0], g.n[0] * g.n[1]);
    let parts = per_plane(host, g, |k| {
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        let mut pairs = |x: &[f64], y: &[f64]| {
            for (x, y) in x.iter().zip(y) {
                let v = 0.5 * (x + y);
                lo = lo.min(v);
                hi = hi.max(v);
            }
        };
        let own = &a[k * plane..(k + 1) * plane];
        match c {
            // Cells `stride` apart along c within the plane, in blocks of
            // `block` cells whose last `stride` wrap to their first.
            0 | 1 => {
                let stride = [1, n0][c];
                let block = stride * g.n[c];
                for b in own.chunks_exact(block) {
                    pairs(&b[stride..], &b[..block - stride]);
                    pairs(&b[..stride], &b[block - stride..]);
                }
            }
            // The faces between this plane and the one below (periodic).
            _ => {
                let below = (k + g.n[2] - 1) % g.n[2];
                pairs(own, &a[below * plane..(below + 1) * plane]);
            }
        }
        (lo, hi)
    })?;
    Ok(parts
        .into_iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), (l, h)| {
            (lo.min(l), hi.max(h))
        }))
}

/// The divergence the projection aims at, −∂αf/∂t = −(αf_new − αf_old)/Δt
/// per cell, computed where it is used (no array of its own); empty
/// slices: zero.
#[derive(Clone, Copy)]
pub(crate) struct Target<'a> {
    pub(crate) new: &'a [f64],
    pub(crate) old: &'a [f64],
    pub(crate) dt: f64,
}

impl Target<'_> {
    pub(crate) const ZERO: Target<'static> = Target {
        new: &[],
        old: &[],
        dt: 1.0,
    };

    #[inline]
    pub(crate) fn at(&self, i: usize) -> f64 {
        if self.new.is_empty() {
            0.0
        } else {
            -(self.new[i] - self.old[i]) / self.dt
        }
    }
}

pub(crate) fn r3(v: &V3) -> [&[f64]; 3] {
    [&v[0], &v[1], &v[2]]
}

#[cfg(test)]
mod tests {
    use super::*;
    use mesoflow_abi::abi_stable::std_types::RStr;
    use mesoflow_abi::{LogLevel, TaskFn};
    use std::ffi::c_void;

    extern "C" fn quiet(_: LogLevel, _: RStr<'_>) {}

    /// The tasks one after another, last first: a reduction that depended
    /// on the order of its planes would show it.
    extern "C" fn backwards(n: usize, task: TaskFn, data: *const c_void) {
        for i in (0..n).rev() {
            (task.func)(data, i);
        }
    }

    /// The plane-by-plane extrema equal one pass over every face of each
    /// component (its cell and the one below along c, periodic), and the
    /// largest |a| one pass over the cells, on a mesh of odd sizes.
    #[test]
    fn face_extrema_and_abs_max_equal_a_pass_over_every_face() {
        let host = HostV2 {
            n_threads: 1,
            log: quiet,
            parallel_for: backwards,
            comm: mesoflow_abi::CommV1::unavailable(),
        };
        let g = Grid {
            n: [5, 3, 7],
            h: [1.0; 3],
            halo: 0,
            global: [5, 3, 7],
            offset: [0; 3],
        };
        let a: Vec<f64> = (0..g.len()).map(|i| ((i * 37) % 101) as f64 * 0.01 - 0.3).collect();
        for c in 0..3 {
            let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
            for k in 0..g.n[2] {
                for j in 0..g.n[1] {
                    for i in 0..g.n[0] {
                        let mut below = [i, j, k];
                        below[c] = (below[c] + g.n[c] - 1) % g.n[c];
                        let v = 0.5 * (a[g.idx(i, j, k)] + a[g.idx(below[0], below[1], below[2])]);
                        lo = lo.min(v);
                        hi = hi.max(v);
                    }
                }
            }
            assert_eq!(face_extrema(&host, &g, c, &a).unwrap(), (lo, hi), "component {c}");
        }
        let m = a.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        assert_eq!(abs_max(&host, &g, &a).unwrap(), m);
    }
}
