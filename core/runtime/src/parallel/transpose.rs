//! Transposes between the three pencil orientations of a box, for whole-
//! line kernels (FFTs, tridiagonal line solves) along y and z.
//!
//! On the grid `(c1, c2)` of `p1 × p2` ranks, for an array of `n`
//! elements per direction (for a spectrum, `n[0]` = nx/2 + 1):
//!
//! | pencil | x | y | z | layout (fastest first) |
//! |---|---|---|---|---|
//! | x | whole | part `c1` of `p1` | part `c2` of `p2` | x, y, z |
//! | y | part `c1` of `p1` | whole | part `c2` of `p2` | y, x, z |
//! | z | part `c1` of `p1` | part `c2` of `p2` | whole | z, x, y |
//!
//! x ↔ y happen inside a grid row (the `p1` ranks of one z part), y ↔ z
//! inside a column (the `p2` ranks of one x part). Lines are contiguous in
//! their own pencil, so a line kernel runs on them unchanged; the
//! transposes only copy, so a distributed line pass gives the serial bits.
//! The y and z layouts are those of `mesoflow-fft`'s serial line passes
//! (`buf[i ny + j]` per plane, `buf[i nz + k]` per row).

use super::comm::{plain_mut, Cart, Group, Plain};
use super::decomp::{split, Decomposition};
use std::cell::RefCell;

/// The pencils of an `n[0] × n[1] × n[2]` array on a grid.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Pencils {
    /// Elements per direction of the whole array.
    pub n: [usize; 3],
    /// Ranks along y and z.
    pub grid: [usize; 2],
    /// This rank's grid coordinates.
    pub coords: [usize; 2],
    /// The decomposition whose blocks the x pencils are.
    decomp: Decomposition,
    /// Send and receive buffers, reused from call to call (words).
    bufs: RefCell<(Vec<u64>, Vec<u64>)>,
}

/// Which pencil.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pencil {
    /// x whole.
    X,
    /// y whole.
    Y,
    /// z whole.
    Z,
}

impl Pencils {
    /// The pencils of `n` on `cart`'s grid: `n[1]` and `n[2]` are the
    /// box's cells along y and z (`n[0]` may differ: a spectrum's), and
    /// the x pencils are the decomposition's blocks.
    pub fn new(cart: &Cart<'_>, n: [usize; 3]) -> Pencils {
        assert_eq!(n[1..], cart.decomp.global[1..], "pencils of the box's y and z");
        Pencils {
            n,
            grid: cart.decomp.grid,
            coords: cart.coords,
            decomp: cart.decomp.clone(),
            bufs: RefCell::default(),
        }
    }

    /// The parts: x split over p1, y over p1 (x pencil) or p2 (z pencil),
    /// z over p2; by direction and grid coordinate.
    fn part(&self, p: Pencil, d: usize, c: usize) -> (usize, usize) {
        let [p1, p2] = self.grid;
        let n = self.n[d];
        match (p, d) {
            (Pencil::X, 0) | (Pencil::Y, 1) | (Pencil::Z, 2) => (0, n),
            (Pencil::X, 1) => self.decomp.part(1, c),
            (Pencil::X, 2) | (Pencil::Y, 2) => self.decomp.part(2, c),
            (Pencil::Y, 0) | (Pencil::Z, 0) => split(n, p1, c),
            (Pencil::Z, 1) => split(n, p2, c),
            _ => unreachable!(),
        }
    }

    /// The grid coordinate that sets direction `d`'s part in pencil `p`.
    fn coord_of(p: Pencil, d: usize) -> usize {
        match (p, d) {
            (Pencil::X, 1) | (Pencil::Y, 0) | (Pencil::Z, 0) => 0,
            _ => 1,
        }
    }

    /// This rank's (offset, length) per direction in pencil `p`.
    pub fn extent(&self, p: Pencil) -> [(usize, usize); 3] {
        [0, 1, 2].map(|d| self.part(p, d, self.coords[Self::coord_of(p, d)]))
    }

    /// Elements this rank holds in pencil `p`.
    pub fn len(&self, p: Pencil) -> usize {
        self.extent(p).iter().map(|e| e.1).product()
    }

    /// Whether this rank holds nothing in pencil `p` (more ranks than
    /// lines along a direction).
    pub fn is_empty(&self, p: Pencil) -> bool {
        self.len(p) == 0
    }

    /// x pencil → y pencil, inside the grid row.
    pub fn x_to_y<T: Plain + Default>(&self, cart: &Cart<'_>, src: &[T], dst: &mut [T]) {
        self.row_transpose(cart, src, dst, true);
    }

    /// y pencil → x pencil, inside the grid row.
    pub fn y_to_x<T: Plain + Default>(&self, cart: &Cart<'_>, src: &[T], dst: &mut [T]) {
        self.row_transpose(cart, src, dst, false);
    }

    /// y pencil → z pencil, inside the grid column.
    pub fn y_to_z<T: Plain + Default>(&self, cart: &Cart<'_>, src: &[T], dst: &mut [T]) {
        self.col_transpose(cart, src, dst, true);
    }

    /// z pencil → y pencil, inside the grid column.
    pub fn z_to_y<T: Plain + Default>(&self, cart: &Cart<'_>, src: &[T], dst: &mut [T]) {
        self.col_transpose(cart, src, dst, false);
    }

    /// x ↔ y. The piece for row member `m` is x ∈ part m of nx, y ∈ this
    /// rank's y part, z ∈ this rank's z part, packed z, y, x (x fastest).
    fn row_transpose<T: Plain + Default>(&self, cart: &Cart<'_>, src: &[T], dst: &mut [T], forward: bool) {
        let [nx, ny, _] = self.n;
        let p1 = self.grid[0];
        let me = self.coords[0];
        let (_, by) = self.part(Pencil::X, 1, me);
        let (_, bx) = self.part(Pencil::Y, 0, me);
        let (_, bz) = self.part(Pencil::X, 2, self.coords[1]);
        let xs: Vec<(usize, usize)> = (0..p1).map(|m| self.part(Pencil::Y, 0, m)).collect();
        let ys: Vec<(usize, usize)> = (0..p1).map(|m| self.part(Pencil::X, 1, m)).collect();
        // The x-pencil side's pieces (x part m, own y) and the y-pencil
        // side's (own x part, y part m).
        let x_side: Vec<usize> = xs.iter().map(|&(_, l)| l * by * bz).collect();
        let y_side: Vec<usize> = ys.iter().map(|&(_, l)| bx * l * bz).collect();
        let (x_len, y_len) = (nx * by * bz, bx * ny * bz);
        assert_eq!(src.len(), if forward { x_len } else { y_len }, "source pencil length");
        assert_eq!(
            dst.len(),
            if forward { y_len } else { x_len },
            "destination pencil length"
        );
        let x_at = |i: usize, j: usize, k: usize| i + nx * (j + by * k);
        let mut bufs = self.bufs.borrow_mut();
        let (sb, rb) = &mut *bufs;
        let send: &mut [T] = plain_mut(sb, src.len());
        if forward {
            let mut at = 0;
            for &(o, l) in &xs {
                for k in 0..bz {
                    for j in 0..by {
                        send[at..at + l].copy_from_slice(&src[x_at(o, j, k)..][..l]);
                        at += l;
                    }
                }
            }
            let recv = exchange(cart, Group::Row, send, &x_side, rb, &y_side);
            // From member m, plane k: rows j of its y part, bx long; into
            // the plane's lines along y.
            let mut at = 0;
            for &(o, l) in &ys {
                for k in 0..bz {
                    tile_t(recv, at, bx, dst, ny * bx * k + o, ny, l, bx);
                    at += l * bx;
                }
            }
        } else {
            let mut at = 0;
            for &(o, l) in &ys {
                for k in 0..bz {
                    tile_t(src, ny * bx * k + o, ny, send, at, bx, bx, l);
                    at += l * bx;
                }
            }
            let recv = exchange(cart, Group::Row, send, &y_side, rb, &x_side);
            let mut at = 0;
            for &(o, l) in &xs {
                for k in 0..bz {
                    for j in 0..by {
                        dst[x_at(o, j, k)..][..l].copy_from_slice(&recv[at..at + l]);
                        at += l;
                    }
                }
            }
        }
    }

    /// y ↔ z. The piece for column member `m` is this rank's x part,
    /// y ∈ part m of ny over p2 (z-pencil side) and z ∈ this rank's z part
    /// (y-pencil side), packed z, x, y (y fastest) from the y side.
    fn col_transpose<T: Plain + Default>(&self, cart: &Cart<'_>, src: &[T], dst: &mut [T], forward: bool) {
        let [_, ny, nz] = self.n;
        let p2 = self.grid[1];
        let me = self.coords[1];
        let (_, bx) = self.part(Pencil::Y, 0, self.coords[0]);
        let (_, bz) = self.part(Pencil::Y, 2, me);
        let (_, bjz) = self.part(Pencil::Z, 1, me);
        let ys: Vec<(usize, usize)> = (0..p2).map(|m| self.part(Pencil::Z, 1, m)).collect();
        let zs: Vec<(usize, usize)> = (0..p2).map(|m| self.part(Pencil::Y, 2, m)).collect();
        let y_side: Vec<usize> = ys.iter().map(|&(_, l)| bx * l * bz).collect();
        let z_side: Vec<usize> = zs.iter().map(|&(_, l)| bx * bjz * l).collect();
        let (y_len, z_len) = (bx * ny * bz, bx * bjz * nz);
        assert_eq!(src.len(), if forward { y_len } else { z_len }, "source pencil length");
        assert_eq!(
            dst.len(),
            if forward { z_len } else { y_len },
            "destination pencil length"
        );
        let y_at = |i: usize, j: usize, k: usize| j + ny * (i + bx * k);
        let mut bufs = self.bufs.borrow_mut();
        let (sb, rb) = &mut *bufs;
        let send: &mut [T] = plain_mut(sb, src.len());
        if forward {
            let mut at = 0;
            for &(o, l) in &ys {
                for k in 0..bz {
                    for i in 0..bx {
                        send[at..at + l].copy_from_slice(&src[y_at(i, o, k)..][..l]);
                        at += l;
                    }
                }
            }
            let recv = exchange(cart, Group::Col, send, &y_side, rb, &z_side);
            // From member m: planes k of its z part, each bx rows of bjz;
            // for each i, a (k, j) matrix into lines along z.
            let mut at = 0;
            for &(o, l) in &zs {
                for i in 0..bx {
                    tile_t(recv, at + i * bjz, bx * bjz, dst, nz * i + o, bx * nz, l, bjz);
                }
                at += l * bx * bjz;
            }
        } else {
            let mut at = 0;
            for &(o, l) in &zs {
                for i in 0..bx {
                    tile_t(src, nz * i + o, bx * nz, send, at + i * bjz, bx * bjz, bjz, l);
                }
                at += l * bx * bjz;
            }
            let recv = exchange(cart, Group::Col, send, &z_side, rb, &y_side);
            let mut at = 0;
            for &(o, l) in &ys {
                for k in 0..bz {
                    for i in 0..bx {
                        dst[y_at(i, o, k)..][..l].copy_from_slice(&recv[at..at + l]);
                        at += l;
                    }
                }
            }
        }
    }
}

/// The all-to-all of a transpose: what this rank receives, in `rb`; with
/// one member, the packed pieces themselves (no copy).
fn exchange<'a, T: Plain + Default>(
    cart: &Cart<'_>,
    g: Group,
    send: &'a [T],
    send_lens: &[usize],
    rb: &'a mut Vec<u64>,
    recv_lens: &[usize],
) -> &'a [T] {
    if cart.group(g).0 == 1 {
        return send;
    }
    let recv: &mut [T] = plain_mut(rb, recv_lens.iter().sum());
    cart.alltoallv(g, send, send_lens, recv, recv_lens);
    recv
}

/// `dst[d0 + c ds + r] = src[s0 + r ss + c]` for `r < rows`, `c < cols`:
/// a strided matrix transposed, in tiles that stay in cache.
#[allow(clippy::too_many_arguments)]
fn tile_t<T: Copy>(src: &[T], s0: usize, ss: usize, dst: &mut [T], d0: usize, ds: usize, rows: usize, cols: usize) {
    const B: usize = 16;
    for r0 in (0..rows).step_by(B) {
        let r1 = (r0 + B).min(rows);
        for c0 in (0..cols).step_by(B) {
            let c1 = (c0 + B).min(cols);
            for r in r0..r1 {
                let s = &src[s0 + r * ss..];
                for c in c0..c1 {
                    dst[d0 + c * ds + r] = s[c];
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::comm::Comm;
    use super::super::decomp::{Decomposition, Limits};
    use super::*;

    /// On one rank every pencil is the whole array in its own layout.
    #[test]
    fn one_rank_transposes_reorder_the_whole_array() {
        let comm = Comm::alone();
        let n = [5, 4, 3];
        let d = Decomposition::new(n, [1, 1], Limits { halo: 1, quantum: 1 }).unwrap();
        let cart = comm.cart(d).unwrap();
        let p = Pencils::new(&cart, n);
        let x: Vec<f64> = (0..60).map(|v| v as f64).collect();
        let mut y = vec![0.0; 60];
        let mut z = vec![0.0; 60];
        p.x_to_y(&cart, &x, &mut y);
        p.y_to_z(&cart, &y, &mut z);
        for k in 0..3 {
            for j in 0..4 {
                for i in 0..5 {
                    let v = x[i + 5 * (j + 4 * k)];
                    assert_eq!(y[j + 4 * (i + 5 * k)], v);
                    assert_eq!(z[k + 3 * (i + 5 * j)], v);
                }
            }
        }
        let mut y2 = vec![0.0; 60];
        let mut x2 = vec![0.0; 60];
        p.z_to_y(&cart, &z, &mut y2);
        p.y_to_x(&cart, &y2, &mut x2);
        assert_eq!(x2, x);
    }
}
