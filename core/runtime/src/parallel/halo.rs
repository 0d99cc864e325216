//! A block's cell field with ghost layers, and the exchange that fills the
//! ghosts from the neighbouring blocks of the periodic box.
//!
//! The layout is the serial one with `h` extra layers on both sides of
//! every direction: cell `(i, j, k)`, each from `−h` to `n + h − 1`, at
//! `(i + h) + (nx + 2h) ((j + h) + (ny + 2h) (k + h))`. x is whole on
//! every rank, so its ghosts are a periodic copy within the block; y's come
//! from the ranks above and below, then z's — the y ghosts included, so
//! that edges and corners hold the diagonal neighbours' cells. After the
//! exchange every ghost holds, bit for bit, the value of the periodic
//! image cell of the whole box.

use super::comm::{Cart, Plain};

/// The ghosted layout of a block: the interface's [`GhostedV1`](mesoflow_abi::GhostedV1) (its
/// `dims`, `len` and `at`), which plugins hand to the host's halo exchange.
pub use mesoflow_abi::GhostedV1 as Ghosted;

/// What the runtime does with a ghosted layout beyond indexing it.
pub trait GhostedField {
    /// Copy an interior block field (x fastest, no ghosts) in.
    fn ghosted_copy<T: Plain + Default>(&self, interior: &[T]) -> Vec<T>;
    /// The interior of a ghosted field (x fastest, no ghosts): the inverse
    /// of [`GhostedField::ghosted_copy`].
    fn interior_of<T: Plain + Default>(&self, field: &[T]) -> Vec<T>;
    /// Fill the ghosts of `field` from the neighbouring blocks (every rank
    /// of `cart` calls this together, with the same layout).
    fn exchange<T: Plain + Default>(&self, cart: &Cart<'_>, field: &mut [T]);
}

impl GhostedField for Ghosted {
    fn ghosted_copy<T: Plain + Default>(&self, interior: &[T]) -> Vec<T> {
        let [nx, ny, nz] = self.cells;
        assert_eq!(interior.len(), nx * ny * nz, "interior length");
        let mut out = vec![T::default(); self.len()];
        for k in 0..nz {
            for j in 0..ny {
                let at = self.at(0, j as isize, k as isize);
                out[at..at + nx].copy_from_slice(&interior[nx * (j + ny * k)..][..nx]);
            }
        }
        out
    }

    fn interior_of<T: Plain + Default>(&self, field: &[T]) -> Vec<T> {
        let [nx, ny, nz] = self.cells;
        assert_eq!(field.len(), self.len(), "ghosted field length");
        let mut out = Vec::with_capacity(nx * ny * nz);
        for k in 0..nz {
            for j in 0..ny {
                let at = self.at(0, j as isize, k as isize);
                out.extend_from_slice(&field[at..at + nx]);
            }
        }
        out
    }

    fn exchange<T: Plain + Default>(&self, cart: &Cart<'_>, field: &mut [T]) {
        assert_eq!(field.len(), self.len(), "ghosted field length");
        let h = self.halo;
        if h == 0 {
            return;
        }
        for n in self.cells {
            assert!(n >= h, "a block {n} cells thick cannot fill {h} ghost layers");
        }
        let [nx, ny, nz] = self.cells;
        let [dx, dy, dz] = self.dims();
        // x: periodic within the block, interior rows only.
        for k in 0..nz {
            for j in 0..ny {
                let row = self.at(-(h as isize), j as isize, k as isize);
                let r = &mut field[row..row + dx];
                for g in 0..h {
                    r[g] = r[nx + g];
                    r[h + nx + g] = r[h + g];
                }
            }
        }
        // y: slabs of h layers of whole x rows (ghosts included), interior z.
        let slab_y = |j0: usize| (j0..j0 + h).flat_map(move |j| (h..h + nz).map(move |k| (j, k)));
        let (lo, hi) = (slab_y(h), slab_y(ny)); // first and last h interior layers
        let pack = |field: &[T], rows: &mut dyn Iterator<Item = (usize, usize)>| {
            let mut out = Vec::with_capacity(h * nz * dx);
            for (j, k) in rows {
                let at = dx * (j + dy * k);
                out.extend_from_slice(&field[at..at + dx]);
            }
            out
        };
        let (to_lo, to_hi) = (pack(field, &mut lo.clone()), pack(field, &mut hi.clone()));
        let mut from_lo = vec![T::default(); to_hi.len()];
        let mut from_hi = vec![T::default(); to_lo.len()];
        cart.shift_exchange(1, &to_lo, &to_hi, &mut from_lo, &mut from_hi);
        let unpack = |field: &mut [T], rows: &mut dyn Iterator<Item = (usize, usize)>, data: &[T]| {
            for ((j, k), src) in rows.zip(data.chunks_exact(dx)) {
                let at = dx * (j + dy * k);
                field[at..at + dx].copy_from_slice(src);
            }
        };
        unpack(field, &mut slab_y(0), &from_lo);
        unpack(field, &mut slab_y(h + ny), &from_hi);
        // z: slabs of h whole planes (x and y ghosts included).
        let plane = dx * dy;
        let to_lo = field[plane * h..plane * 2 * h].to_vec();
        let to_hi = field[plane * nz..plane * (nz + h)].to_vec();
        let mut from_lo = vec![T::default(); to_hi.len()];
        let mut from_hi = vec![T::default(); to_lo.len()];
        cart.shift_exchange(2, &to_lo, &to_hi, &mut from_lo, &mut from_hi);
        field[..plane * h].copy_from_slice(&from_lo);
        field[plane * (h + nz)..plane * dz].copy_from_slice(&from_hi);
    }
}
