//! The stage's right-hand side per face, written once over a neighbour
//! accessor and compiled twice per component: for the faces inside a row
//! (neighbours at fixed offsets from the face, no wrap test, no bounds
//! check, the loop along x vectorisable) and for the row's two ends (the
//! periodic offsets of [`Grid::deltas`]). Both evaluate the same sums in
//! the same order, so the results do not depend on which path a face
//! takes.

use crate::grid::{Grid, V3};

/// A neighbour's value: `at(a, o)` is array `a` at the cell `o` cells
/// away along (x, y, z) from the face's own index, each of `o` in −1..=1.
pub(crate) trait Around {
    fn at(&self, a: &[f64], o: [isize; 3]) -> f64;
}

/// The face itself.
const O: [isize; 3] = [0; 3];

/// The unit offset along `d` times `s`.
#[inline(always)]
pub(crate) const fn unit(d: usize, s: isize) -> [isize; 3] {
    let mut o = [0; 3];
    o[d] = s;
    o
}

#[inline(always)]
const fn add(a: [isize; 3], b: [isize; 3]) -> [isize; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

/// αf on the faces at the fraction `w` of the step: the face means of
/// (1 − w) αf_old + w αf_new, the ends exactly (the face means of αf_old,
/// of αf_new), formed where they are read instead of stored (three arrays
/// per cell fewer).
#[derive(Clone, Copy)]
pub(crate) struct FaceAf<'a> {
    pub(crate) old: &'a [f64],
    pub(crate) new: &'a [f64],
    pub(crate) w: f64,
}

/// [`FaceAf::at_mode`]'s forms: at the step's start, at its end, between.
pub(crate) const AT_OLD: u8 = 0;
pub(crate) const AT_NEW: u8 = 1;
pub(crate) const BETWEEN: u8 = 2;

impl FaceAf<'_> {
    /// The value at the face of component `c` that `nb` is around.
    #[inline(always)]
    pub(crate) fn at<A: Around>(&self, nb: &A, c: usize) -> f64 {
        match self.mode() {
            AT_OLD => self.at_mode::<AT_OLD, A>(nb, c),
            AT_NEW => self.at_mode::<AT_NEW, A>(nb, c),
            _ => self.at_mode::<BETWEEN, A>(nb, c),
        }
    }

    /// Which form of [`FaceAf::at_mode`] this fraction takes.
    #[inline(always)]
    pub(crate) fn mode(&self) -> u8 {
        if self.w == 0.0 {
            AT_OLD
        } else if self.w == 1.0 {
            AT_NEW
        } else {
            BETWEEN
        }
    }

    /// [`FaceAf::at`] with its form `M` (= [`FaceAf::mode`]) fixed, for
    /// loops that branch once instead of at every face.
    #[inline(always)]
    pub(crate) fn at_mode<const M: u8, A: Around>(&self, nb: &A, c: usize) -> f64 {
        let lo = unit(c, -1);
        match M {
            AT_OLD => 0.5 * (nb.at(self.old, O) + nb.at(self.old, lo)),
            AT_NEW => 0.5 * (nb.at(self.new, O) + nb.at(self.new, lo)),
            _ => {
                let af = |o: [isize; 3]| (1.0 - self.w) * nb.at(self.old, o) + self.w * nb.at(self.new, o);
                0.5 * (af(O) + af(lo))
            }
        }
    }
}

/// What a stage reads besides the state: the fields at the state's time
/// and the step's constants.
pub(crate) struct StageIn<'a> {
    pub(crate) m: &'a V3,
    pub(crate) u: &'a V3,
    pub(crate) faf: FaceAf<'a>,
    pub(crate) div: &'a [f64],
    pub(crate) ex: [&'a [f64]; 3],
    pub(crate) grav: [f64; 3],
    pub(crate) body: [f64; 3],
    pub(crate) nu: f64,
    pub(crate) h: [f64; 3],
}

/// The right-hand side at the face `nb` is around, of component `C`, the
/// face αf in form `M` (see [`FaceAf::at_mode`]):
/// −∇·(m ⊗ u) + S + αf g + b + ν (∇²u + ⅓ ∇(∇·u)).
#[inline(always)]
pub(crate) fn rhs<const C: usize, const EX: bool, const M: u8, A: Around>(s: &StageIn<'_>, nb: &A) -> f64 {
    let (m, u, h) = (s.m, &s.u[C], s.h);
    let mut conv = 0.0;
    for d in 0..3 {
        if d == C {
            // Fluxes at the centres on either side of the face.
            let (up, lo) = (unit(C, 1), unit(C, -1));
            let f_hi = 0.25 * (nb.at(&m[C], O) + nb.at(&m[C], up)) * (nb.at(u, O) + nb.at(u, up));
            let f_lo = 0.25 * (nb.at(&m[C], lo) + nb.at(&m[C], O)) * (nb.at(u, lo) + nb.at(u, O));
            conv += (f_hi - f_lo) / h[C];
        } else {
            // Fluxes at the lower-d edges of this face and of the face one
            // up along d: 0.25 (m_d[e] + m_d[e − c]) (u_c[e] + u_c[e − d]).
            let e = unit(d, 1);
            let hi = 0.25 * (nb.at(&m[d], e) + nb.at(&m[d], add(e, unit(C, -1)))) * (nb.at(u, e) + nb.at(u, O));
            let lo = 0.25 * (nb.at(&m[d], O) + nb.at(&m[d], unit(C, -1))) * (nb.at(u, O) + nb.at(u, unit(d, -1)));
            conv += (hi - lo) / h[d];
        }
    }
    // The exchange source on the face: the mean of the cells on either
    // side (zero without one: `EX` false).
    let src = if !EX {
        0.0
    } else {
        0.5 * (nb.at(s.ex[C], O) + nb.at(s.ex[C], unit(C, -1)))
    };
    let mut r = -conv + src + s.faf.at_mode::<M, A>(nb, C) * s.grav[C] + s.body[C];
    r += 1.0 * s.nu * viscous(nb, u, s.div, C, h);
    r
}

/// ∇²u_c + ⅓ ∂_c(∇·u) at the face `nb` is around, of component `c`, from u_c and ∇·u at
/// the faces' and cells' centres (times ν: the divergence of the viscous
/// stress per unit mass).
#[inline(always)]
pub(crate) fn viscous<A: Around>(nb: &A, uc: &[f64], div: &[f64], c: usize, h: [f64; 3]) -> f64 {
    let mut lap = 0.0;
    for d in 0..3 {
        lap += (nb.at(uc, unit(d, 1)) - 2.0 * nb.at(uc, O) + nb.at(uc, unit(d, -1))) / (h[d] * h[d]);
    }
    let grad_div = (nb.at(div, O) - nb.at(div, unit(c, -1))) / h[c];
    lap + grad_div / 3.0
}

/// Neighbours of a face inside a row: fixed offsets from its index (the
/// row bases of the rows around it, y and z wrapped once per row).
pub(crate) struct Inside {
    /// `base[oy + 1][oz + 1]` − the face row's own base.
    shift: [[isize; 3]; 3],
    id: usize,
}

impl Around for Inside {
    #[inline(always)]
    fn at(&self, a: &[f64], o: [isize; 3]) -> f64 {
        let i = self.id as isize + self.shift[(o[1] + 1) as usize][(o[2] + 1) as usize] + o[0];
        debug_assert!(i >= 0 && (i as usize) < a.len());
        // SAFETY: `Inside` is only built for faces with 1 ≤ i ≤ n0 − 2
        // (so i + o[0] stays in the row) and row shifts that land on rows
        // of the mesh; every array read has the mesh's length.
        unsafe { *a.get_unchecked(i as usize) }
    }
}

/// Neighbours of any face by the periodic offsets of [`Grid::deltas`].
pub(crate) struct Wrapped {
    dp: [isize; 3],
    dm: [isize; 3],
    id: usize,
}

impl Around for Wrapped {
    #[inline(always)]
    fn at(&self, a: &[f64], o: [isize; 3]) -> f64 {
        let mut i = self.id;
        for d in 0..3 {
            match o[d] {
                1 => i = i.wrapping_add_signed(self.dp[d]),
                -1 => i = i.wrapping_add_signed(self.dm[d]),
                _ => {}
            }
        }
        a[i]
    }
}

/// Faces per run of [`Face::inside`]'s buffer.
pub(crate) const RUN: usize = 64;

/// What is done at each face of a row, generic over how its neighbours
/// are found: `w` is the face's value in the array written.
pub(crate) trait Face {
    fn face<A: Around>(&mut self, w: &mut f64, nb: &A);

    /// The faces of `w` inside a row, the first at index `from`, with the
    /// row's `shift`s: one [`Face::face`] each unless a visitor does better,
    /// on runs of the row copied into a local buffer, which nothing the
    /// visitor reads can alias, so that the loop along x vectorises (the
    /// same operations per face).
    #[inline(always)]
    fn inside(&mut self, w: &mut [f64], from: usize, shift: [[isize; 3]; 3]) {
        let mut r = [0.0f64; RUN];
        for (chunk, w) in w.chunks_mut(RUN).enumerate() {
            let start = from + chunk * RUN;
            let r = &mut r[..w.len()];
            r.copy_from_slice(w);
            for (t, r) in r.iter_mut().enumerate() {
                self.face(r, &Inside { shift, id: start + t });
            }
            w.copy_from_slice(r);
        }
    }
}

/// [`Inside`] for a face with the row's shifts.
#[inline(always)]
pub(crate) fn inside(shift: [[isize; 3]; 3], id: usize) -> Inside {
    Inside { shift, id }
}

/// Visit every face of row (j, k), whose values in the array written are
/// `out` (the row's `n[0]`): the row's inside faces with [`Inside`], its
/// ends with [`Wrapped`].
#[inline(always)]
pub(crate) fn row<V: Face>(g: &Grid, j: usize, k: usize, v: &mut V, out: &mut [f64]) {
    let n0 = g.n[0];
    let (dp, dm) = g.deltas(0, j, k);
    let mut shift = [[0isize; 3]; 3];
    for (a, sy) in [dm[1], 0, dp[1]].into_iter().enumerate() {
        for (b, sz) in [dm[2], 0, dp[2]].into_iter().enumerate() {
            shift[a][b] = sy + sz;
        }
    }
    let base = g.idx(0, j, k);
    let wrapped = |i: usize| {
        let (dp, dm) = g.deltas_along(i, (dp, dm));
        Wrapped { dp, dm, id: base + i }
    };
    let out = &mut out[..n0];
    v.face(&mut out[0], &wrapped(0));
    if n0 > 2 {
        v.inside(&mut out[1..n0 - 1], base + 1, shift);
    }
    if n0 > 1 {
        v.face(&mut out[n0 - 1], &wrapped(n0 - 1));
    }
}
