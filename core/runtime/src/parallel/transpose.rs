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

use super::comm::{Cart, Group, Plain};
use super::decomp::{split, Decomposition};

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
        assert_eq!(
            src.len(),
            if forward { nx * by * bz } else { bx * ny * bz },
            "source pencil length"
        );
        assert_eq!(
            dst.len(),
            if forward { bx * ny * bz } else { nx * by * bz },
            "destination pencil length"
        );
        let x_at = |i: usize, j: usize, k: usize| i + nx * (j + by * k);
        let y_at = |i: usize, j: usize, k: usize| j + ny * (i + bx * k);
        if forward {
            let mut send = Vec::with_capacity(src.len());
            for &(o, l) in &xs {
                for k in 0..bz {
                    for j in 0..by {
                        send.extend_from_slice(&src[x_at(o, j, k)..][..l]);
                    }
                }
            }
            let mut recv = vec![T::default(); dst.len()];
            cart.alltoallv(Group::Row, &send, &x_side, &mut recv, &y_side);
            let mut it = recv.iter();
            for &(o, l) in &ys {
                for k in 0..bz {
                    for j in o..o + l {
                        for i in 0..bx {
                            dst[y_at(i, j, k)] = *it.next().unwrap();
                        }
                    }
                }
            }
        } else {
            let mut send = Vec::with_capacity(src.len());
            for &(o, l) in &ys {
                for k in 0..bz {
                    for j in o..o + l {
                        for i in 0..bx {
                            send.push(src[y_at(i, j, k)]);
                        }
                    }
                }
            }
            let mut recv = vec![T::default(); dst.len()];
            cart.alltoallv(Group::Row, &send, &y_side, &mut recv, &x_side);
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
        assert_eq!(
            src.len(),
            if forward { bx * ny * bz } else { bx * bjz * nz },
            "source pencil length"
        );
        assert_eq!(
            dst.len(),
            if forward { bx * bjz * nz } else { bx * ny * bz },
            "destination pencil length"
        );
        let y_at = |i: usize, j: usize, k: usize| j + ny * (i + bx * k);
        let z_at = |i: usize, j: usize, k: usize| k + nz * (i + bx * j);
        if forward {
            let mut send = Vec::with_capacity(src.len());
            for &(o, l) in &ys {
                for k in 0..bz {
                    for i in 0..bx {
                        send.extend_from_slice(&src[y_at(i, o, k)..][..l]);
                    }
                }
            }
            let mut recv = vec![T::default(); dst.len()];
            cart.alltoallv(Group::Col, &send, &y_side, &mut recv, &z_side);
            let mut it = recv.iter();
            for &(o, l) in &zs {
                for k in o..o + l {
                    for i in 0..bx {
                        for j in 0..bjz {
                            dst[z_at(i, j, k)] = *it.next().unwrap();
                        }
                    }
                }
            }
        } else {
            let mut send = Vec::with_capacity(src.len());
            for &(o, l) in &zs {
                for k in o..o + l {
                    for i in 0..bx {
                        for j in 0..bjz {
                            send.push(src[z_at(i, j, k)]);
                        }
                    }
                }
            }
            let mut recv = vec![T::default(); dst.len()];
            cart.alltoallv(Group::Col, &send, &z_side, &mut recv, &y_side);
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
