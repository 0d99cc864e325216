//! Deposition into a rank's block, the serial bits: each cell of the block
//! receives the same contributions in the same order as in the serial
//! [`crate::deposit::deposit`].
//!
//! The serial deposition runs in k-slabs: the even slabs (in parallel, each
//! in particle order), then the odd ones. Slabs of one colour touch
//! disjoint planes, so a cell receives, in order, the contributions of the
//! particles of one even slab in the serial particle order, then those of
//! one odd slab. A rank holding its particles and the ghosts around its
//! block in the serial order (their key, [`super::particles::Columns`])
//! adds, colour by colour, the contributions that fall in its block: the
//! same additions in the same order. No ghost cell is summed back to its
//! owner, so no sum depends on the decomposition.

use mesoflow_abi::MeshV1;

use super::decomp::Block;
use super::particles::Columns;

/// Deposit `values.len() + 1` fields into this rank's `block` of the whole
/// box's `mesh`: `out` is `(values.len() + 1) × block cells` (x fastest,
/// no ghosts, zeroed here); field 0 gets `weight[i]`, field f > 0
/// `weight[i] · values[f − 1][i]`, as the serial deposition. `p` holds the
/// rank's particles and the ghosts within one cell layer of its block, in
/// the serial order (sorted by their key: [`Columns::sort_serial`] after
/// the ghosts are appended).
pub fn deposit_block(mesh: &MeshV1, block: &Block, p: &Columns, weight: &[f64], values: &[&[f64]], out: &mut [f64]) {
    let nb = block.len();
    assert_eq!(out.len(), (values.len() + 1) * nb, "one block per field");
    assert_eq!(weight.len(), p.len(), "one weight per particle");
    assert!(values.iter().all(|v| v.len() == p.len()), "one value per particle");
    assert!(
        (1..p.len()).all(|i| (p.prev_cell[i - 1], p.prev_place[i - 1]) < (p.prev_cell[i], p.prev_place[i])),
        "the particles in the serial order"
    );
    out.fill(0.0);
    let n = mesh.cells;
    let bounds = crate::deposit::slabs(n[2]);
    let nslab = bounds.len() - 1;
    let slab = |k: usize| bounds.partition_point(|&b| b <= k) - 1;
    // Local index along d of global index v, if inside the block.
    let local = |v: usize, d: usize| {
        let l = (v + n[d] - block.offset[d]) % n[d];
        (l < block.cells[d]).then_some(l)
    };
    let [bx, by, _] = block.cells;
    let colours: &[usize] = if nslab == 1 { &[0] } else { &[0, 1] };
    for &colour in colours {
        for i in 0..p.len() {
            let k = p.cell(mesh, i) / (n[0] * n[1]);
            if nslab > 1 && slab(k) % 2 != colour {
                continue;
            }
            let (lo, hi, w) = crate::deposit::centre_stencil(mesh, [p.val[0][i], p.val[1][i], p.val[2][i]]);
            for (kk, wz) in [(lo[2], 1.0 - w[2]), (hi[2], w[2])] {
                let Some(lk) = local(kk, 2) else { continue };
                for (jj, wy) in [(lo[1], 1.0 - w[1]), (hi[1], w[1])] {
                    let Some(lj) = local(jj, 1) else { continue };
                    for (ii, wx) in [(lo[0], 1.0 - w[0]), (hi[0], w[0])] {
                        let cell = ii + bx * (lj + by * lk);
                        let wt = weight[i] * wx * wy * wz;
                        out[cell] += wt;
                        for (f, v) in values.iter().enumerate() {
                            out[(f + 1) * nb + cell] += wt * v[i];
                        }
                    }
                }
            }
        }
    }
}
