//! Trilinear interpolation of mesh fields to particle positions,
//! staggered-aware: component `c` of a staggered field lives on the faces
//! normal to `c` (shift 0 along `c`, ½ along the others); cell-centred
//! fields have shift ½ everywhere. Periodic in every direction.

use rayon::prelude::*;

use mesoflow_abi::MeshV1;

/// Where a field's samples sit in a cell, per direction (0 = lower face,
/// 0.5 = centre).
#[derive(Clone, Copy, Debug)]
pub struct Stagger(pub [f64; 3]);

impl Stagger {
    /// The faces normal to direction `c` (MAC component `c`).
    pub fn face(c: usize) -> Stagger {
        let mut s = [0.5; 3];
        s[c] = 0.0;
        Stagger(s)
    }

    /// Cell centres.
    pub fn centre() -> Stagger {
        Stagger([0.5; 3])
    }
}

/// Where a grid's samples are stored: the whole periodic box (x fastest)
/// or one block of it with ghost layers. The stencil's weights and its
/// samples' global indices come from the whole box either way, so a field
/// interpolated from a block's ghosted copy takes the whole box's bits.
pub trait Addressing: Sync {
    /// The stored indices, along axis `d`, of a stencil's samples `lo` and
    /// `hi` (the whole box's, periodic: `hi` follows `lo`), if
    /// [`Addressing::holds`] them.
    fn pair(&self, d: usize, lo: usize, hi: usize) -> (usize, usize);
    /// The strides of the stored y and z indices.
    fn strides(&self) -> [usize; 2];
    /// Whether the samples `lo` and the one after it along `d` are stored.
    fn holds(&self, d: usize, lo: usize) -> bool;
}

/// The samples of the whole box, x fastest.
#[derive(Clone, Copy, Debug)]
pub struct Whole {
    strides: [usize; 2],
}

impl Whole {
    /// The whole box of `mesh`.
    pub fn of(mesh: &MeshV1) -> Whole {
        let n = mesh.cells;
        Whole {
            strides: [n[0], n[0] * n[1]],
        }
    }
}

impl Addressing for Whole {
    #[inline(always)]
    fn pair(&self, _d: usize, lo: usize, hi: usize) -> (usize, usize) {
        (lo, hi)
    }

    #[inline(always)]
    fn strides(&self) -> [usize; 2] {
        self.strides
    }

    #[inline(always)]
    fn holds(&self, _d: usize, _lo: usize) -> bool {
        true
    }
}

/// The samples of one block of the periodic box, stored with `halo`
/// ghost layers on every side (the ghosted layout, x fastest): a sample
/// the whole box holds at global index `g` along an axis is stored at
/// `g − offset + halo`, or at its periodic image's place in the ghosts.
#[derive(Clone, Debug)]
pub struct BlockSamples {
    /// Per axis and global sample: its stored index, if it and the sample
    /// after it are both stored (`u32::MAX` if not).
    local: [Vec<u32>; 3],
    strides: [usize; 2],
}

impl BlockSamples {
    /// The block of `cells` at `offset` in a periodic box of `global`
    /// cells, with `halo` ghost layers.
    pub fn new(global: [usize; 3], offset: [usize; 3], cells: [usize; 3], halo: usize) -> BlockSamples {
        let local = std::array::from_fn(|d| {
            let (n, h, b) = (global[d] as isize, halo as isize, cells[d] as isize);
            (0..n)
                .map(|g| {
                    let mut t = g - offset[d] as isize;
                    if t < -h {
                        t += n;
                    } else if t >= b + h {
                        t -= n;
                    }
                    if t >= -h && t + 1 < b + h {
                        (t + h) as u32
                    } else {
                        u32::MAX
                    }
                })
                .collect()
        });
        let dx = cells[0] + 2 * halo;
        BlockSamples {
            local,
            strides: [dx, dx * (cells[1] + 2 * halo)],
        }
    }
}

impl Addressing for BlockSamples {
    #[inline(always)]
    fn pair(&self, d: usize, lo: usize, _hi: usize) -> (usize, usize) {
        let l = self.local[d][lo] as usize;
        (l, l + 1)
    }

    #[inline(always)]
    fn strides(&self) -> [usize; 2] {
        self.strides
    }

    #[inline(always)]
    fn holds(&self, d: usize, lo: usize) -> bool {
        self.local[d][lo] != u32::MAX
    }
}

/// Per axis, the faces' stencil (shift 0) and the centres' (½) of point
/// `i`.
#[inline(always)]
fn axes_at(mesh: &MeshV1, pos: [&[f64]; 3], i: usize) -> [[Axis; 2]; 3] {
    std::array::from_fn(|d| {
        let s = (pos[d][i] - mesh.origin[d]) / mesh.spacing[d];
        [Axis::at(s, mesh.cells[d]), Axis::at(s - 0.5, mesh.cells[d])]
    })
}

/// Whether `addr` stores every sample of the stencils `axes`.
#[inline(always)]
fn held<A: Addressing>(addr: &A, axes: &[[Axis; 2]; 3]) -> bool {
    (0..3).all(|d| addr.holds(d, axes[d][0].lo) && addr.holds(d, axes[d][1].lo))
}

/// Interpolate `field` (on `mesh`, sampled at `stagger`) at the points
/// `(x, y, z)` into `out`, scaled by `scale`.
pub fn interpolate(mesh: &MeshV1, field: &[f64], stagger: Stagger, pos: [&[f64]; 3], out: &mut [f64], scale: f64) {
    let whole = Whole::of(mesh);
    out.par_chunks_mut(FLUID_CHUNK).enumerate().for_each(|(k, chunk)| {
        let base = k * FLUID_CHUNK;
        for (m, o) in chunk.iter_mut().enumerate() {
            let st = Stencil::at(mesh, stagger, pos, base + m);
            *o = scale * st.apply_at(&st.offsets(&whole), field);
        }
    });
}

/// Interpolate each of `fields` (on `mesh`, sampled at its stagger) at
/// the points into the matching `outs`, in one pass: consecutive fields
/// of the same stagger share one stencil per point. The same values as
/// one [`interpolate`] call per field (unscaled).
pub fn interpolate_many(mesh: &MeshV1, pos: [&[f64]; 3], fields: &[(&[f64], Stagger)], outs: &mut [&mut [f64]]) {
    assert_eq!(fields.len(), outs.len(), "one output per field");
    let n = pos[0].len();
    let tasks = split_outputs(outs.iter_mut().map(|o| Some(&mut **o)), n);
    let whole = Whole::of(mesh);
    tasks.into_par_iter().enumerate().for_each(|(k, mut o)| {
        let b = k * FLUID_CHUNK;
        for m in 0..(n - b).min(FLUID_CHUNK) {
            // The stagger the current stencil is for (NaN: none yet).
            let mut key = [f64::NAN; 3];
            let (mut st, mut off) = (Stencil::of([Axis { lo: 0, hi: 0, w: 0.0 }; 3]), [0; 8]);
            for (j, (field, stagger)) in fields.iter().enumerate() {
                if stagger.0 != key {
                    st = Stencil::at(mesh, *stagger, pos, b + m);
                    off = st.offsets(&whole);
                    key = stagger.0;
                }
                if let Some(o) = o[j].as_deref_mut() {
                    o[m] = st.apply_at(&off, field);
                }
            }
        }
    });
}

/// ⌊s⌋, the same value as `f64::floor` (signed zeros, integers, NaN and
/// infinities included) without its library call on CPUs the baseline
/// build cannot assume SSE4.1 of: by truncation for |s| < 2⁵², where every
/// f64 of that size is exactly an i64.
#[inline(always)]
pub fn floor(s: f64) -> f64 {
    if s.abs() < 4_503_599_627_370_496.0 {
        let t = s as i64 as f64;
        if t == s {
            s
        } else if t > s {
            t - 1.0
        } else {
            t
        }
    } else {
        // Already an integer, an infinity or NaN.
        s.floor()
    }
}

/// The periodic index of sample `f` (an integer-valued float) on `n`
/// samples: a comparison for the indices of points in the box (−1 to n),
/// the integer remainder, a division, only for points outside it.
#[inline]
pub fn periodic_index(f: f64, n: usize) -> usize {
    let i = f as i64;
    let n = n as i64;
    if i >= 0 && i < n {
        i as usize
    } else if i == -1 {
        (n - 1) as usize
    } else {
        i.rem_euclid(n) as usize
    }
}

/// One axis of a stencil: the point at `s` samples from the grid's origin
/// (periodic on `n` samples) lies between samples `lo` and `hi`, at
/// weight `w` of the upper one.
#[derive(Clone, Copy)]
struct Axis {
    lo: usize,
    hi: usize,
    w: f64,
}

impl Axis {
    #[inline(always)]
    fn at(s: f64, n: usize) -> Axis {
        let f = floor(s);
        let lo = periodic_index(f, n);
        Axis {
            lo,
            hi: if lo + 1 == n { 0 } else { lo + 1 },
            w: s - f,
        }
    }
}

/// The trilinear stencil of one point: lower and upper sample indices
/// (periodic) and the weights of the upper ones.
struct Stencil {
    lo: [usize; 3],
    hi: [usize; 3],
    w: [f64; 3],
}

impl Stencil {
    #[inline]
    fn at(mesh: &MeshV1, stagger: Stagger, pos: [&[f64]; 3], i: usize) -> Stencil {
        Stencil::of(std::array::from_fn(|c| {
            Axis::at(
                (pos[c][i] - mesh.origin[c]) / mesh.spacing[c] - stagger.0[c],
                mesh.cells[c],
            )
        }))
    }

    #[inline]
    fn of(axes: [Axis; 3]) -> Stencil {
        Stencil {
            lo: axes.map(|a| a.lo),
            hi: axes.map(|a| a.hi),
            w: axes.map(|a| a.w),
        }
    }

    /// The linear indices of the 8 samples, in the order [`Stencil::apply`]
    /// reads them.
    #[inline]
    fn offsets<A: Addressing>(&self, addr: &A) -> [usize; 8] {
        let [s1, s2] = addr.strides();
        let ax = |d: usize| addr.pair(d, self.lo[d], self.hi[d]);
        let ((lx, hx), (ly, hy), (lz, hz)) = (ax(0), ax(1), ax(2));
        let at = |a: usize, b: usize, c: usize| a + s1 * b + s2 * c;
        [
            at(lx, ly, lz),
            at(hx, ly, lz),
            at(lx, hy, lz),
            at(hx, hy, lz),
            at(lx, ly, hz),
            at(hx, ly, hz),
            at(lx, hy, hz),
            at(hx, hy, hz),
        ]
    }

    /// The trilinear sum at the samples `o` (from [`Stencil::offsets`]).
    #[inline]
    fn apply_at(&self, o: &[usize; 8], field: &[f64]) -> f64 {
        let f = |k: usize| field[o[k]];
        let [wx, wy, wz] = self.w;
        (1.0 - wz) * ((1.0 - wy) * ((1.0 - wx) * f(0) + wx * f(1)) + wy * ((1.0 - wx) * f(2) + wx * f(3)))
            + wz * ((1.0 - wy) * ((1.0 - wx) * f(4) + wx * f(5)) + wy * ((1.0 - wx) * f(6) + wx * f(7)))
    }
}

/// Per component, the stress terms (field, scale) of [`FluidFields`].
pub type StressTerms<'a> = [[(&'a [f64], f64); 2]; 3];

/// The fluid's fields a particle needs, as [`interpolate_fluid`] reads
/// them: every slice empty (skipped) or one value per cell.
pub struct FluidFields<'a> {
    /// The velocity's MAC components (on the faces normal to each).
    pub velocity: [&'a [f64]; 3],
    /// The particle-stress terms per component, on the same faces:
    /// `stress[c] = base[c] + Σ scale · interp(field)` over the terms in
    /// order. `None`: no stress is interpolated.
    pub stress: Option<([f64; 3], StressTerms<'a>)>,
    /// A cell-centred field (the fluid volume fraction).
    pub centre: &'a [f64],
}

/// How many particles ahead [`interpolate_fluid`] locates stencils and
/// prefetches their samples.
const AHEAD: usize = 8;

/// Prefetch, for each stencil of one particle (`axes`: faces and centres
/// per axis), the lower x sample of each of its four (y, z) rows in every
/// field it reads (empty fields skipped). A hint only: no value changes.
#[inline(always)]
fn prefetch_rows<A: Addressing>(addr: &A, axes: &[[Axis; 2]; 3], read: &[[&[f64]; 3]; 4]) {
    let [s1, s2] = addr.strides();
    for (c, fields) in read.iter().enumerate() {
        // Stencil c: faces along c (c < 3), centres elsewhere.
        let ax = |d: usize| {
            let a = axes[d][usize::from(d != c)];
            addr.pair(d, a.lo, a.hi)
        };
        let (x, y, z) = (ax(0), ax(1), ax(2));
        for (j, kk) in [(y.0, z.0), (y.1, z.0), (y.0, z.1), (y.1, z.1)] {
            let at = x.0 + s1 * j + s2 * kk;
            for field in fields.iter().filter(|f| !f.is_empty()) {
                prefetch(field, at);
            }
        }
    }
}

/// What decides the cache lines [`prefetch_rows`] hints at: the rows of
/// the face and centre stencils and their lower x samples' lines of 8.
#[inline(always)]
fn lines_of(axes: &[[Axis; 2]; 3]) -> [usize; 6] {
    [
        axes[0][0].lo / 8,
        axes[0][1].lo / 8,
        axes[1][0].lo,
        axes[1][1].lo,
        axes[2][0].lo,
        axes[2][1].lo,
    ]
}

/// A prefetch hint for `field[at]` (out of range: none).
#[inline(always)]
fn prefetch(field: &[f64], at: usize) {
    if let Some(v) = field.get(at) {
        prefetch_address(v);
    }
}

/// A prefetch hint for the cache line holding `p`: no value is read or
/// written, and no address faults.
#[inline(always)]
pub(crate) fn prefetch_address(p: *const f64) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: a prefetch reads nothing the program sees and cannot fault,
    // whatever the address.
    unsafe {
        std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>(p.cast::<i8>());
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = p;
}

/// Particles per task of [`interpolate_fluid`]: each particle's values
/// depend on nothing else, so the split changes no result; small enough
/// that both threads get equal shares of a small suspension.
const FLUID_CHUNK: usize = 512;

/// The first `n` values of each output (`None`: not written) cut into
/// tasks of [`FLUID_CHUNK`] points: `tasks[k][j]` is output j's chunk k.
fn split_outputs<'a>(
    outs: impl IntoIterator<Item = Option<&'a mut [f64]>>,
    n: usize,
) -> Vec<Vec<Option<&'a mut [f64]>>> {
    let chunks = n.div_ceil(FLUID_CHUNK);
    let mut tasks: Vec<Vec<Option<&mut [f64]>>> = (0..chunks).map(|_| Vec::new()).collect();
    for out in outs {
        match out {
            Some(o) => tasks
                .iter_mut()
                .zip(o[..n].chunks_mut(FLUID_CHUNK))
                .for_each(|(t, c)| t.push(Some(c))),
            None => tasks.iter_mut().for_each(|t| t.push(None)),
        }
    }
    tasks
}

/// Every field of `f` at every particle in one pass, one task per chunk
/// of particles: per axis the two sample grids (faces and centres) are
/// located once and shared by the velocity components, their stresses
/// and the centred field. The same sums, in the same order, as one
/// [`interpolate`] call per field (for the stresses, `base` plus each
/// term in order). Outputs for an empty field are left untouched.
/// `addr` says where the fields' samples are stored: the whole box or a
/// block, with the same bits. False if the block does not hold every
/// stencil: the particles whose stencils it does not hold are skipped (a
/// task may stop at the first), and the outputs are to be made again from
/// the whole box.
#[must_use]
pub fn interpolate_fluid<A: Addressing>(
    mesh: &MeshV1,
    addr: &A,
    pos: [&[f64]; 3],
    f: &FluidFields<'_>,
    uf: &mut [Vec<f64>; 3],
    stress: &mut [Vec<f64>; 3],
    centre: &mut [f64],
) -> bool {
    let n = pos[0].len();
    let has_stress = f.stress.is_some();
    if !has_stress && f.centre.is_empty() && f.velocity.iter().all(|v| v.is_empty()) {
        // Nothing to interpolate (a gas at rest, no coupling): no pass.
        return true;
    }
    let [u0, u1, u2] = uf;
    let [s0, s1, s2] = stress;
    let outs = split_outputs(
        [
            (!f.velocity[0].is_empty()).then_some(&mut u0[..]),
            (!f.velocity[1].is_empty()).then_some(&mut u1[..]),
            (!f.velocity[2].is_empty()).then_some(&mut u2[..]),
            has_stress.then_some(&mut s0[..]),
            has_stress.then_some(&mut s1[..]),
            has_stress.then_some(&mut s2[..]),
            (!f.centre.is_empty()).then_some(centre),
        ],
        n,
    );
    // Per axis: the faces' stencil (shift 0) and the centres' (½).
    let axes_of = |i: usize| axes_at(mesh, pos, i);
    // The fields each stencil reads: per face direction its velocity
    // component and stress terms, then the centred field.
    let read: [[&[f64]; 3]; 4] = std::array::from_fn(|c| {
        if c == 3 {
            [f.centre, &[], &[]]
        } else {
            let terms = f.stress.as_ref().map(|(_, t)| t[c]);
            [
                f.velocity[c],
                terms.map_or(&[][..], |t| t[0].0),
                terms.map_or(&[][..], |t| t[1].0),
            ]
        }
    });
    outs.into_par_iter().enumerate().all(|(k, mut o)| {
        let b = k * FLUID_CHUNK;
        let len = (n - b).min(FLUID_CHUNK);
        // The stencils of the next AHEAD particles, located early and
        // their samples' rows prefetched: the sums wait for the cache far
        // less than with one particle's loads in flight at a time.
        // A particle whose stencils lie on the cache lines of the last one
        // prefetched (dense suspensions: most of them) issues none.
        let mut ring = [[[Axis { lo: 0, hi: 0, w: 0.0 }; 2]; 3]; AHEAD];
        let mut last = None;
        let mut ahead = |slot: &mut [[Axis; 2]; 3], i: usize| {
            *slot = axes_of(i);
            let key = lines_of(slot);
            if last != Some(key) {
                prefetch_rows(addr, slot, &read);
                last = Some(key);
            }
        };
        for (m, slot) in ring.iter_mut().enumerate().take(len) {
            ahead(slot, b + m);
        }
        for m in 0..len {
            let axes = ring[m % AHEAD];
            if m + AHEAD < len {
                ahead(&mut ring[m % AHEAD], b + m + AHEAD);
            }
            if !held(addr, &axes) {
                return false;
            }
            for c in 0..3 {
                let want_u = !f.velocity[c].is_empty();
                if !want_u && !has_stress {
                    continue;
                }
                let st = Stencil::of(std::array::from_fn(|d| axes[d][usize::from(d != c)]));
                let off = st.offsets(addr);
                if let Some(u) = o[c].as_deref_mut() {
                    u[m] = st.apply_at(&off, f.velocity[c]);
                }
                if let (Some((base, terms)), Some(s)) = (&f.stress, o[3 + c].as_deref_mut()) {
                    let mut v = base[c];
                    for (field, scale) in terms[c] {
                        if !field.is_empty() {
                            v += scale * st.apply_at(&off, field);
                        }
                    }
                    s[m] = v;
                }
            }
            if let Some(a) = o[6].as_deref_mut() {
                let st = Stencil::of(std::array::from_fn(|d| axes[d][1]));
                a[m] = st.apply_at(&st.offsets(addr), f.centre);
            }
        }
        true
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Trilinear interpolation reproduces any field linear in each
    /// coordinate between samples exactly; check with a periodic-safe
    /// sample away from the wrap.
    #[test]
    fn floor_is_f64_floor() {
        let mut v = vec![
            0.0,
            -0.0,
            0.5,
            -0.5,
            1.0,
            -1.0,
            2.999_999_999,
            -2.000_000_001,
            4.5e15,
            -4.5e15,
        ];
        v.extend([
            4_503_599_627_370_495.5,
            -4_503_599_627_370_495.5,
            1e300,
            -1e300,
            f64::INFINITY,
            f64::NEG_INFINITY,
        ]);
        v.extend((0..2000).map(|k| (k as f64 * 0.37 - 370.0) * 1.000_000_1));
        v.extend([f64::MIN_POSITIVE, -f64::MIN_POSITIVE, 1e-320, -1e-320]);
        for s in v {
            assert_eq!(floor(s).to_bits(), s.floor().to_bits(), "{s}");
        }
        assert!(floor(f64::NAN).is_nan());
    }

    #[test]
    fn exact_for_linear_fields_on_faces_and_centres() {
        let mesh = MeshV1 {
            cells: [8, 6, 4],
            spacing: [0.5, 1.0, 2.0],
            origin: [1.0, -2.0, 0.0],
        };
        let f = |x: f64, y: f64, z: f64| 2.0 * x - 3.0 * y + 0.5 * z + 1.0;
        for (st, name) in [
            (Stagger::face(0), "u"),
            (Stagger::face(1), "v"),
            (Stagger::centre(), "c"),
        ] {
            let mut field = vec![0.0; 8 * 6 * 4];
            for k in 0..4 {
                for j in 0..6 {
                    for i in 0..8 {
                        let p = [i as f64, j as f64, k as f64];
                        let x: Vec<f64> = (0..3)
                            .map(|c| mesh.origin[c] + (p[c] + st.0[c]) * mesh.spacing[c])
                            .collect();
                        field[mesh.index(i, j, k)] = f(x[0], x[1], x[2]);
                    }
                }
            }
            let (px, py, pz) = ([2.3, 3.1], [-0.7, 0.2], [2.2, 4.9]);
            let mut out = vec![0.0; 2];
            interpolate(&mesh, &field, st, [&px, &py, &pz], &mut out, 1.0);
            for m in 0..2 {
                let want = f(px[m], py[m], pz[m]);
                assert!((out[m] - want).abs() < 1e-12, "{name}: {} vs {want}", out[m]);
            }
        }
    }

    #[test]
    fn periodic_wrap_between_last_and_first_sample() {
        let mesh = MeshV1 {
            cells: [4, 1, 1],
            spacing: [1.0; 3],
            origin: [0.0; 3],
        };
        let field = vec![0.0, 1.0, 2.0, 3.0];
        let mut out = vec![0.0; 2];
        // Centres at 0.5..3.5: x = 3.75 lies a quarter of the way from the
        // last sample (3, at 3.5) to the first (0, at 4.5 ≡ 0.5); x = 0.25
        // three quarters of the way from the last (at −0.5) to the first.
        interpolate(
            &mesh,
            &field,
            Stagger::centre(),
            [&[3.75, 0.25], &[0.5, 0.5], &[0.5, 0.5]],
            &mut out,
            1.0,
        );
        assert!((out[0] - 2.25).abs() < 1e-15, "{}", out[0]);
        assert!((out[1] - 0.75).abs() < 1e-15, "{}", out[1]);
    }

    /// The one-pass forms give the bits of one [`interpolate`] call per
    /// field, for points inside the box, on its faces and outside it.
    #[test]
    fn one_pass_forms_equal_separate_calls_bitwise() {
        let mesh = MeshV1 {
            cells: [7, 5, 3],
            spacing: [0.5, 0.8, 1.3],
            origin: [-1.0, 0.5, 2.0],
        };
        let nc = 7 * 5 * 3;
        let field = |k: usize| -> Vec<f64> { (0..nc).map(|i| ((i * 7 + k * 13) % 17) as f64 * 0.37 - 2.0).collect() };
        let n = 1500; // three tasks, the last one short
        let pos: [Vec<f64>; 3] = std::array::from_fn(|d| {
            (0..n)
                .map(|i| {
                    let l = mesh.cells[d] as f64 * mesh.spacing[d];
                    mesh.origin[d] + ((i * (3 + d) * 7919) % 1000) as f64 / 1000.0 * 1.4 * l - 0.2 * l
                })
                .collect()
        });
        let pos = [pos[0].as_slice(), pos[1].as_slice(), pos[2].as_slice()];
        let one = |f: &[f64], st: Stagger, scale: f64| {
            let mut o = vec![0.0; n];
            interpolate(&mesh, f, st, pos, &mut o, scale);
            o
        };
        let vel: Vec<Vec<f64>> = (0..3).map(field).collect();
        let gp: Vec<Vec<f64>> = (3..6).map(field).collect();
        let ds: Vec<Vec<f64>> = (6..9).map(field).collect();
        let centre = field(9);
        let (base, a, b) = ([0.1, -0.2, 0.3], -0.7, 1.3);
        let wanted = FluidFields {
            velocity: [&vel[0], &vel[1], &vel[2]],
            stress: Some((base, std::array::from_fn(|c| [(&gp[c][..], a), (&ds[c][..], b)]))),
            centre: &centre,
        };
        let (mut uf, mut stress, mut alpha) = (
            std::array::from_fn(|_| vec![0.0; n]),
            std::array::from_fn(|_| vec![0.0; n]),
            vec![0.0; n],
        );
        assert!(interpolate_fluid(
            &mesh,
            &Whole::of(&mesh),
            pos,
            &wanted,
            &mut uf,
            &mut stress,
            &mut alpha
        ));
        let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        for c in 0..3 {
            assert_eq!(bits(&uf[c]), bits(&one(&vel[c], Stagger::face(c), 1.0)), "velocity {c}");
            let (g, d) = (one(&gp[c], Stagger::face(c), a), one(&ds[c], Stagger::face(c), b));
            let want: Vec<f64> = (0..n).map(|i| base[c] + g[i] + d[i]).collect();
            assert_eq!(bits(&stress[c]), bits(&want), "stress {c}");
        }
        assert_eq!(bits(&alpha), bits(&one(&centre, Stagger::centre(), 1.0)), "centre");
        let fields = [
            (&vel[0][..], Stagger::centre()),
            (&vel[1][..], Stagger::centre()),
            (&vel[2][..], Stagger::face(2)),
            (&centre[..], Stagger::centre()),
        ];
        let mut outs: Vec<Vec<f64>> = (0..4).map(|_| vec![0.0; n]).collect();
        let mut refs: Vec<&mut [f64]> = outs.iter_mut().map(|o| o.as_mut_slice()).collect();
        interpolate_many(&mesh, pos, &fields, &mut refs);
        for (j, (f, st)) in fields.iter().enumerate() {
            assert_eq!(bits(&outs[j]), bits(&one(f, *st, 1.0)), "field {j}");
        }
    }

    /// One interpolation of the fields into the outputs (uf, stress, αf).
    type Interpolator<'a> = dyn Fn(&FluidFields<'_>, &mut [Vec<f64>; 3], &mut [Vec<f64>; 3], &mut [f64]) -> bool + 'a;

    /// A block's ghosted copy gives the whole box's bits at every point
    /// whose stencils it holds — points in the block, on its faces, in its
    /// ghosts and across the box's periodic faces — and `holds` refuses
    /// the points beyond the ghosts.
    #[test]
    fn a_block_s_ghosted_copy_interpolates_as_the_whole_box() {
        let mesh = MeshV1 {
            cells: [6, 8, 5],
            spacing: [0.5, 0.8, 1.3],
            origin: [-1.0, 0.5, 2.0],
        };
        let n = mesh.cells;
        let nc = n.iter().product::<usize>();
        let field = |k: usize| -> Vec<f64> { (0..nc).map(|i| ((i * 7 + k * 13) % 17) as f64 * 0.37 - 2.0).collect() };
        let whole: Vec<Vec<f64>> = (0..10).map(field).collect();
        let l: Vec<f64> = (0..3).map(|d| n[d] as f64 * mesh.spacing[d]).collect();
        // Blocks split along y and z, the first at the box's corner, the
        // second straddling nothing, with 1 and 2 ghost layers.
        for (offset, cells, halo) in [
            ([0, 0, 0], [6, 3, 2], 1),
            ([0, 5, 2], [6, 3, 3], 2),
            ([0, 2, 0], [6, 4, 5], 1),
        ] {
            let b = BlockSamples::new(n, offset, cells, halo);
            let [s1, s2] = b.strides();
            assert_eq!(
                [s1, s2],
                [cells[0] + 2 * halo, (cells[0] + 2 * halo) * (cells[1] + 2 * halo)]
            );
            let dims = [cells[0] + 2 * halo, cells[1] + 2 * halo, cells[2] + 2 * halo];
            let ghosted = |f: &[f64]| -> Vec<f64> {
                let mut out = vec![f64::NAN; dims[0] * dims[1] * dims[2]];
                for k in 0..dims[2] {
                    for j in 0..dims[1] {
                        for i in 0..dims[0] {
                            let g = |v: usize, d: usize| {
                                (v as isize - halo as isize + offset[d] as isize).rem_euclid(n[d] as isize) as usize
                            };
                            out[i + s1 * j + s2 * k] = f[g(i, 0) + n[0] * (g(j, 1) + n[1] * g(k, 2))];
                        }
                    }
                }
                out
            };
            let local: Vec<Vec<f64>> = whole.iter().map(|f| ghosted(f)).collect();
            // Points over the block and up to 1.5 cells beyond it, each
            // coordinate also shifted by a whole period.
            let m = 900;
            let pos: [Vec<f64>; 3] = std::array::from_fn(|d| {
                (0..m)
                    .map(|i| {
                        let h = mesh.spacing[d];
                        let lo = mesh.origin[d] + offset[d] as f64 * h - 1.5 * h;
                        let w = (cells[d] as f64 + 3.0) * h;
                        let t = ((i * (3 + d) * 7919) % 1000) as f64 / 1000.0;
                        lo + t * w + [0.0, l[d], -l[d]][(i / (5 + d)) % 3]
                    })
                    .collect()
            });
            let (mut inside, mut beyond) = (0, 0);
            // Held: along every axis, each stencil's lower sample and the
            // next lie in the block or its ghosts, periodically.
            let expect_held = |i: usize| {
                (0..3).all(|d| {
                    [0.0, 0.5].iter().all(|shift| {
                        let f = ((pos[d][i] - mesh.origin[d]) / mesh.spacing[d] - shift).floor() as i64;
                        let (n, o, h, c) = (n[d] as i64, offset[d] as i64, halo as i64, cells[d] as i64);
                        let t = (f - o).rem_euclid(n);
                        [t, t - n].iter().any(|&t| t >= -h && t + 1 < c + h)
                    })
                })
            };
            for i in 0..m {
                let p = [&pos[0][i..=i], &pos[1][i..=i], &pos[2][i..=i]];
                let run = |fields: &[Vec<f64>], addr: &Interpolator<'_>| {
                    let wanted = FluidFields {
                        velocity: [&fields[0], &fields[1], &fields[2]],
                        stress: Some((
                            [0.1, -0.2, 0.3],
                            std::array::from_fn(|c| [(&fields[3 + c][..], -0.7), (&fields[6 + c][..], 1.3)]),
                        )),
                        centre: &fields[9],
                    };
                    let (mut uf, mut st, mut a) = (
                        std::array::from_fn(|_| vec![0.0; 1]),
                        std::array::from_fn(|_| vec![0.0; 1]),
                        vec![0.0; 1],
                    );
                    let held = addr(&wanted, &mut uf, &mut st, &mut a);
                    let mut bits: Vec<u64> = uf.iter().chain(st.iter()).map(|v| v[0].to_bits()).collect();
                    bits.push(a[0].to_bits());
                    (held, bits)
                };
                let (all, w) = run(&whole, &|f, uf, st, a| {
                    interpolate_fluid(&mesh, &Whole::of(&mesh), p, f, uf, st, a)
                });
                let (held, g) = run(&local, &|f, uf, st, a| interpolate_fluid(&mesh, &b, p, f, uf, st, a));
                assert!(all, "the whole box holds every point");
                assert_eq!(held, expect_held(i), "block at {offset:?}, point {i}: held");
                if !held {
                    beyond += 1;
                    continue;
                }
                inside += 1;
                assert_eq!(w, g, "block at {offset:?}, point {i}");
                assert!(f64::from_bits(g[0]).is_finite());
            }
            assert!(inside > 100 && beyond > 50, "{inside} held, {beyond} beyond");
        }
    }
}
