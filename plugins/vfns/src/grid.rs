//! The periodic mesh as the solver walks it: cells, spacing, neighbour
//! offsets, plane-parallel loops, and the projection's target divergence.

use mesoflow_abi::{HostV1, MeshV1, PluginError};
use mesoflow_fft::Shared;

pub(crate) type V3 = [Vec<f64>; 3];

pub(crate) fn zeros3(n: usize) -> V3 {
    [vec![0.0; n], vec![0.0; n], vec![0.0; n]]
}

/// The periodic mesh: cells and spacing; neighbours by index offsets.
#[derive(Clone)]
pub(crate) struct Grid {
    pub(crate) n: [usize; 3],
    pub(crate) h: [f64; 3],
}

impl Grid {
    pub(crate) fn new(m: &MeshV1) -> Grid {
        Grid {
            n: m.cells,
            h: m.spacing,
        }
    }

    #[inline]
    pub(crate) fn idx(&self, i: usize, j: usize, k: usize) -> usize {
        i + self.n[0] * (j + self.n[1] * k)
    }

    pub(crate) fn len(&self) -> usize {
        self.n[0] * self.n[1] * self.n[2]
    }

    /// Index offsets from cell (i, j, k) to its periodic neighbours along
    /// each axis, (up, down). Offsets along different axes add (the axes
    /// wrap independently): id + up[d] + down[c] is the cell one up along d
    /// and one down along c.
    #[inline]
    pub(crate) fn deltas(&self, i: usize, j: usize, k: usize) -> ([isize; 3], [isize; 3]) {
        let n = self.n;
        let s = [1, n[0] as isize, (n[0] * n[1]) as isize];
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
        let n0 = self.n[0] as isize;
        let (mut p, mut m) = row;
        p[0] = if i as isize + 1 == n0 { -(n0 - 1) } else { 1 };
        m[0] = if i == 0 { n0 - 1 } else { -1 };
        (p, m)
    }
}

/// Run `f(k, plane_range)` for every k-plane on the runtime's pool.
pub(crate) fn planes(host: &HostV1, g: &Grid, f: &(dyn Fn(usize) + Sync)) -> Result<(), PluginError> {
    host.par_for(g.n[2], f)
}

/// `out[id] = f(id, lo)` (or, with `add`, `out[id] += f(id, lo)`) for every
/// face `id` of component `c`, `lo` the cell below it along `c`, plane by
/// plane on the runtime's pool.
pub(crate) fn each_face<F: Fn(usize, usize) -> f64 + Sync>(
    host: &HostV1,
    g: &Grid,
    c: usize,
    out: &mut [f64],
    add: bool,
    f: F,
) -> Result<(), PluginError> {
    let o = Shared::new(out);
    planes(host, g, &|k| {
        for j in 0..g.n[1] {
            let row = g.deltas(0, j, k);
            for i in 0..g.n[0] {
                let id = g.idx(i, j, k);
                let lo = id.wrapping_add_signed(g.deltas_along(i, row).1[c]);
                let v = f(id, lo);
                // SAFETY: plane k is this task's.
                unsafe {
                    if add {
                        *o.at(id) += v;
                    } else {
                        *o.at(id) = v;
                    }
                }
            }
        }
    })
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

/// The viscous term at face `id` of component `c`, ∇²u_c + ⅓ ∂_c(∇·u)
/// (times ν it is the divergence of the viscous stress per unit mass),
/// from u_c and ∇·u at cell centres; `(dp, dm)` are the face's
/// [`Grid::deltas`].
#[inline]
pub(crate) fn viscous_at(
    g: &Grid,
    uc: &[f64],
    div: &[f64],
    id: usize,
    c: usize,
    dp: [isize; 3],
    dm: [isize; 3],
) -> f64 {
    let mut lap = 0.0;
    for d in 0..3 {
        let (p, m) = (id.wrapping_add_signed(dp[d]), id.wrapping_add_signed(dm[d]));
        lap += (uc[p] - 2.0 * uc[id] + uc[m]) / (g.h[d] * g.h[d]);
    }
    let lo = id.wrapping_add_signed(dm[c]);
    let grad_div = (div[id] - div[lo]) / g.h[c];
    lap + grad_div / 3.0
}
