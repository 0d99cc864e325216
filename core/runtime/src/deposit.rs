//! Trilinear deposition of particle quantities to cell centres, parallel
//! and independent of the number of threads.
//!
//! Particles are sorted by cell (k slowest), so a slab of k-planes holds a
//! contiguous range of particles. A particle in slab s writes to the
//! k-planes of the slab and one on either side; slabs at least two planes
//! thick and an even number of them make the even slabs mutually disjoint,
//! and the odd slabs too. The even slabs deposit in parallel, then the odd
//! ones, each slab serially in particle order: every cell receives its
//! contributions in one fixed order, whatever the thread count.

use mesoflow_abi::MeshV1;
use rayon::prelude::*;

use crate::particles::Particles;

struct SharedF64(*mut f64, usize);
// SAFETY: slabs of one colour write disjoint k-planes (see module docs).
unsafe impl Sync for SharedF64 {}
unsafe impl Send for SharedF64 {}

impl SharedF64 {
    /// The address of element `i`, for a prefetch hint (never dereferenced).
    fn address(&self, i: usize) -> *const f64 {
        self.0.wrapping_add(i)
    }

    /// # Safety
    /// No other task may write element `i` concurrently.
    unsafe fn add(&self, i: usize, v: f64) {
        assert!(i < self.1);
        unsafe { *self.0.add(i) += v };
    }
}

/// The 8 cell centres around `x` and the trilinear weights along each
/// direction: (lower index, upper index, weight of the upper one), periodic.
#[inline]
pub fn centre_stencil(mesh: &MeshV1, x: [f64; 3]) -> ([usize; 3], [usize; 3], [f64; 3]) {
    let n = mesh.cells;
    let mut lo = [0usize; 3];
    let mut hi = [0usize; 3];
    let mut w = [0.0; 3];
    for c in 0..3 {
        let s = (x[c] - mesh.origin[c]) / mesh.spacing[c] - 0.5;
        let fl = crate::interp::floor(s);
        w[c] = s - fl;
        lo[c] = crate::interp::periodic_index(fl, n[c]);
        hi[c] = if lo[c] + 1 == n[c] { 0 } else { lo[c] + 1 };
    }
    (lo, hi, w)
}

/// Slab boundaries in k: an even number of slabs, each ≥ 2 planes thick,
/// or a single slab when the mesh is too thin.
pub(crate) fn slabs(nz: usize) -> Vec<usize> {
    let mut n = nz / 2;
    n -= n % 2;
    if n < 2 {
        return vec![0, nz];
    }
    (0..=n).map(|s| s * nz / n).collect()
}

/// Deposit `n_fields` fields at once into `out` (`n_fields × n_cells`,
/// zeroed here). Field 0 gets `weight[i]`, field f > 0 gets
/// `weight[i] · values[f−1][i]`. The particles must be sorted by cell at
/// their current positions (checked: the parallel slabs rely on it).
pub fn deposit(mesh: &MeshV1, p: &Particles, weight: &[f64], values: &[&[f64]], out: &mut [f64]) -> Result<(), String> {
    let nc = mesh.n_cells();
    assert_eq!(out.len(), (values.len() + 1) * nc);
    assert_eq!(p.cell_start.len(), nc + 1, "particles must be sorted by cell");
    let n = mesh.cells;
    let plane = n[0] * n[1];
    // Every particle must lie in the cell range `cell_start` gives it
    // (the ranges partition the particles: one test per particle).
    let start = &p.cell_start;
    let stale = (0..p.len()).into_par_iter().with_min_len(4096).any(|i| {
        let c = Particles::cell_of(mesh, [p.x[0][i], p.x[1][i], p.x[2][i]]);
        !(start[c] <= i && i < start[c + 1])
    });
    if stale || start[nc] != p.len() {
        return Err("deposition needs the particles sorted by cell at their current positions".into());
    }
    out.par_chunks_mut(1 << 14).for_each(|c| c.fill(0.0));
    let bounds = slabs(n[2]);
    let nslab = bounds.len() - 1;
    let dst = SharedF64(out.as_mut_ptr(), out.len());
    let fields = values.len() + 1;
    // Prefetch hints for the four rows a stencil adds to, in every field
    // (addresses only: nothing is read or written through them).
    let prefetch_rows = |(lo, hi, _): &([usize; 3], [usize; 3], [f64; 3])| {
        for (jj, kk) in [(lo[1], lo[2]), (hi[1], lo[2]), (lo[1], hi[2]), (hi[1], hi[2])] {
            let at = lo[0] + n[0] * (jj + n[1] * kk);
            for f in 0..fields {
                crate::interp::prefetch_address(dst.address(f * nc + at));
            }
        }
    };
    let stencil = |i: usize| centre_stencil(mesh, [p.x[0][i], p.x[1][i], p.x[2][i]]);
    let one_slab = |s: usize| {
        let (a, b) = (p.cell_start[bounds[s] * plane], p.cell_start[bounds[s + 1] * plane]);
        // The stencils of the next AHEAD particles, located early and the
        // rows they add to prefetched: the additions wait for the cache far
        // less than with one particle's cells in flight at a time. The same
        // additions in the same order.
        const AHEAD: usize = 8;
        // A particle whose rows and line of 8 cells along x are the last
        // prefetched one's (dense suspensions: most of them) issues none.
        let mut ring = [([0usize; 3], [0usize; 3], [0.0f64; 3]); AHEAD];
        let mut last = None;
        let mut ahead = |slot: &mut ([usize; 3], [usize; 3], [f64; 3]), i: usize| {
            *slot = stencil(i);
            let key = [slot.0[0] / 8, slot.0[1], slot.0[2]];
            if last != Some(key) {
                prefetch_rows(slot);
                last = Some(key);
            }
        };
        for (m, slot) in ring.iter_mut().enumerate().take(b - a) {
            ahead(slot, a + m);
        }
        for i in a..b {
            let (lo, hi, w) = ring[(i - a) % AHEAD];
            if i + AHEAD < b {
                ahead(&mut ring[(i - a) % AHEAD], i + AHEAD);
            }
            for (kk, wz) in [(lo[2], 1.0 - w[2]), (hi[2], w[2])] {
                for (jj, wy) in [(lo[1], 1.0 - w[1]), (hi[1], w[1])] {
                    for (ii, wx) in [(lo[0], 1.0 - w[0]), (hi[0], w[0])] {
                        let cell = ii + n[0] * (jj + n[1] * kk);
                        let wt = weight[i] * wx * wy * wz;
                        // SAFETY: slabs of one colour touch disjoint planes.
                        unsafe {
                            dst.add(cell, wt);
                            for (f, v) in values.iter().enumerate() {
                                dst.add((f + 1) * nc + cell, wt * v[i]);
                            }
                        }
                    }
                }
            }
        }
    };
    if nslab == 1 {
        one_slab(0);
    } else {
        (0..nslab).into_par_iter().filter(|s| s % 2 == 0).for_each(one_slab);
        (0..nslab).into_par_iter().filter(|s| s % 2 == 1).for_each(one_slab);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slabs_are_even_and_thick() {
        for nz in 1..40 {
            let b = slabs(nz);
            let n = b.len() - 1;
            assert_eq!((b[0], b[n]), (0, nz));
            if n > 1 {
                assert_eq!(n % 2, 0, "nz = {nz}");
                assert!(b.windows(2).all(|w| w[1] - w[0] >= 2), "nz = {nz}: {b:?}");
            }
        }
    }
}
