//! The adaptive filter of CDF 2014 eq. 3.4 on the Lagrangian data, with
//! three estimators of the filtered particle velocity ũp and of Θ.
//!
//! At each evaluation point x (a particle or a cell centre): αp is first
//! filtered with a Gaussian of FWHM δf0, then the width is set to
//! δf = (Np dp³/αp)^(1/3) (bounded to [dp, `max_width` δf0], a stated bound
//! that keeps the neighbour search finite in nearly empty regions; the
//! fraction held at it is reported) and αp recomputed with it — the single
//! iteration the paper found sufficient. The kernel k is that Gaussian,
//! truncated at 1.5 δf (where it has fallen to 2e-3 of its peak). Then:
//!
//! * **`eq33`, the paper's** (eqs. 2.5, 3.3): ũ(x) = Σ k u / Σ k, the
//!   zero-order kernel mean of eq. 2.5 (A = up); each particle's residual
//!   δu_j = u_j − ũ(x_j), with ũ(x_j) evaluated at the particle itself (its
//!   own width, itself included, as eq. 2.5 sums over every particle); and
//!   Θ(x) = ⅓ (δu·δu)~(x) = ⅓ Σ k |δu|² / Σ k, the filtered product.
//!   For uncorrelated velocities of variance s² per component its
//!   expectation is s² Σ_j k_xj c_j / Σ_j k_xj with
//!   c_j = 1 − 2 k_jj/K_j + Σ_m k_jm²/K_j², K_j = Σ_m k_jm (the particle's
//!   own weight biases ũ(x_j) toward u_j): below s².
//! * **`local`, the variance about ũ(x)**: the same ũ, and
//!   Θ(x) = ⅓ Σ k |u − ũ(x)|² / Σ k, the kernel variance at x about the
//!   mean at x (not at each x_j). Then (|u|²)~ = |ũ|² + 3Θ holds pointwise,
//!   so κp = kp + (3/2)⟨Θ⟩p closes up to how far the adaptive kernels
//!   differ from one normalised filter. Expectation s² (1 − Σ k²/(Σ k)²).
//! * **`fit`, the kernel-weighted linear fit**: ũ(x) = β₀ of the
//!   least-squares fit u ≈ β₀ + B r, r = x_j − x (exact for any linear field,
//!   e.g. a rigid-body motion), ∇·ũ = tr B, and Θ the fit's weighted
//!   residual made unbiased for uncorrelated velocities:
//!   E[Σ k e²] = σ² (Σ k − tr(M₁⁻¹M₂)) with M₁ = Σ k X Xᵀ, M₂ = Σ k² X Xᵀ,
//!   X = (1, r). Expectation s².
//!
//! ∇·ũ of the zero-order mean is that of the kernel sum at the point's
//! width: (Σ ∇k · (u − ũ)) / Σ k with ∇k = k r/σ² (the width's own
//! variation with x is not differentiated). A uniform velocity gives Θ = 0
//! for all three; a rigid rotation only for `fit` (the zero-order mean
//! sees the rotation about the kernel's centroid).

use mesoflow_abi::{HostV2, PluginError};

/// Results at one evaluation point.
#[derive(Debug, Clone, Copy, Default)]
pub struct Point {
    /// αp at the point (adaptive width).
    pub alpha: f64,
    /// The adaptive width used.
    pub width: f64,
    /// ũ of the linear fit (`fit`).
    pub u_fit: [f64; 3],
    /// ∇·ũ of the linear fit.
    pub div_fit: f64,
    /// Θ of the linear fit: its unbiased weighted residual per component
    /// (NaN where the fit is degenerate).
    pub theta_fit: f64,
    /// ũ of eq. 2.5 (the zero-order kernel mean; `eq33`, `local`).
    pub u_mean: [f64; 3],
    /// ∇·ũ of the zero-order mean, at the point's width.
    pub div_mean: f64,
    /// Θ of eq. 3.3 (`eq33`).
    pub theta_eq33: f64,
    /// Θ as the kernel variance about ũ(x) (`local`).
    pub theta_local: f64,
}

/// The filter's parameters.
#[derive(Debug, Clone, Copy)]
pub struct Params {
    /// Particle diameter.
    pub dp: f64,
    /// δf0.
    pub width0: f64,
    /// Np of eq. 3.4.
    pub n_p: f64,
    /// Bound on δf/δf0.
    pub max_width: f64,
    /// The periodic box.
    pub origin: [f64; 3],
    pub lengths: [f64; 3],
}

/// Filter the particles `x`, `u` at the evaluation points `at`, on the
/// runtime's pool when `host` is given.
pub fn filter(
    x: [&[f64]; 3],
    u: [&[f64]; 3],
    at: &[[f64; 3]],
    prm: Params,
    host: Option<&HostV2>,
) -> Result<Vec<Point>, PluginError> {
    let mut out = Vec::with_capacity(at.len());
    filter_chunked(
        x,
        u,
        (at.len(), &|i| at[i]),
        at.len().max(1),
        prm,
        true,
        host,
        &mut |_, p| {
            out.extend(p);
            Ok(())
        },
    )?;
    Ok(out)
}

/// [`filter`] at `points.0` points, the i-th at `points.1(i)`, evaluated
/// `chunk` at a time and handed to `sink(first, results)` in order (the
/// particles' cell list and eq. 3.3 residuals are made once), so that
/// the results need not all be held at once. Without `fit`, the linear
/// fit and the local variance are not formed (`u_fit`, `div_fit`,
/// `theta_fit` and `theta_local` are NaN; the other results have the bits
/// they have with it).
#[allow(clippy::too_many_arguments)]
pub fn filter_chunked(
    x: [&[f64]; 3],
    u: [&[f64]; 3],
    points: (usize, &(dyn Fn(usize) -> [f64; 3] + Sync)),
    chunk: usize,
    prm: Params,
    fit: bool,
    host: Option<&HostV2>,
    sink: &mut dyn FnMut(usize, Vec<Point>) -> Result<(), PluginError>,
) -> Result<(), PluginError> {
    let Params {
        dp,
        width0,
        n_p,
        max_width,
        origin,
        lengths,
    } = prm;
    let n = x[0].len();
    let vp = std::f64::consts::PI * dp * dp * dp / 6.0;
    let wmax = max_width * width0;
    // Cell list with cells δf0 wide (two thirds of the common cut-off
    // 1.5 δf0). Particles are stored in cell order, x fastest, so that a
    // row of cells along x is one contiguous run of particles: a query
    // visits, row by row, the cells its sphere reaches along each row.
    // (Cells of δf0/2 visit 40-45% fewer candidates but three times the
    // rows, and a row costs ~20 candidates: 1.3-2.2x slower.)
    let g = lengths.map(|l| ((l / width0).floor() as usize).max(1));
    let list = CellList::new(x, origin, lengths, g);
    let us: [Vec<f64>; 3] = std::array::from_fn(|d| list.order.iter().map(|&i| u[d][i as usize]).collect());
    let (cells, xs) = (list.cells(), &list.xs);
    // Gaussian of FWHM w, normalised in 3-D: (norm, −1/(2σ²)).
    let kernel = |w: f64| {
        let s2 = w * w / (8.0 * std::f64::consts::LN_2);
        ((2.0 * std::f64::consts::PI * s2).powf(-1.5), -0.5 / s2)
    };
    let (norm0, e0) = kernel(width0);
    let r0 = 1.5 * width0;
    // Eq. 3.4 at p, one iteration from δf0, from the Gaussian's values
    // exp(e0 r²) at the neighbours within 1.5 δf0.
    let width_of = |g0: &[f64]| -> f64 {
        let mut a0 = 0.0;
        for v in g0 {
            a0 += v;
        }
        a0 *= vp * norm0;
        if a0 > 0.0 {
            (n_p * dp * dp * dp / a0).cbrt().clamp(dp, wmax)
        } else {
            wmax
        }
    };
    // The width at p, its neighbours within 1.5 δf and their kernel
    // weights (scratch reused per thread): one gather when δf <= δf0 (a
    // gather's order does not depend on its radius, so those within
    // 1.5 δf are a subsequence of it, in the order a gather at 1.5 δf
    // gives), two otherwise.
    let neighbours = |p: [f64; 3], visit: &mut Visit<'_>| {
        SCRATCH.with(|s| {
            let (first, second, ks) = &mut *s.borrow_mut();
            let n = cells.gather(p, r0, first);
            gaussian(&first[..n], 1.0, e0, ks);
            let w = width_of(ks);
            let (norm, e) = kernel(w);
            let rw = 1.5 * w;
            let nb = if rw <= r0 {
                // Those within 1.5 δf, in order (kept without a branch).
                let mut m = 0;
                for j in 0..n {
                    first[m] = first[j];
                    m += usize::from(first[j].r2 < rw * rw);
                }
                &first[..m]
            } else {
                let n = cells.gather(p, rw, second);
                &second[..n]
            };
            gaussian(nb, norm, e, ks);
            visit(w, e, nb, ks);
        })
    };
    // Eq. 3.3's residual |u_j − ũ(x_j)|² at every particle (cell order),
    // ũ(x_j) the zero-order mean at the particle's own width.
    let du2 = par_map(n, host, |k| {
        let p = [xs[0][k], xs[1][k], xs[2][k]];
        let (mut s0, mut s1) = (0.0, [0.0; 3]);
        neighbours(p, &mut |_, _, nb, ks| {
            for (q, &kq) in nb.iter().zip(ks) {
                s0 += kq;
                for c in 0..3 {
                    s1[c] += kq * us[c][q.k];
                }
            }
        });
        let d = [0, 1, 2].map(|c| us[c][k] - s1[c] / s0);
        d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
    })?;
    let eval = |p: [f64; 3]| -> Point {
        // Weighted moments about p: M₁ = Σ k X Xᵀ and M₂ = Σ k² X Xᵀ with
        // X = (1, r); Σ k X uᵀ; Σ k |u|²; Σ k |δu|².
        let (mut m1, mut m2) = ([[0.0; 4]; 4], [[0.0; 4]; 4]);
        let (mut mxu, mut suu, mut sdu) = ([[0.0; 3]; 4], 0.0, 0.0);
        let (mut w, mut e) = (0.0, 0.0);
        neighbours(p, &mut |width, ew, nb, ks| {
            (w, e) = (width, ew);
            if !fit {
                // The zero-order mean's sums alone: Σ k, Σ k r, Σ k u,
                // Σ k r_d u_d and Σ k |δu|², each as the full pass below
                // forms it (k · 1 = k exactly).
                for (q, &k) in nb.iter().zip(ks) {
                    let r = cells.separation(q.k, p);
                    m1[0][0] += k;
                    for d in 0..3 {
                        let uq = us[d][q.k];
                        m1[0][d + 1] += k * r[d];
                        mxu[0][d] += k * uq;
                        mxu[d + 1][d] += k * r[d] * uq;
                    }
                    sdu += k * du2[q.k];
                }
                return;
            }
            for (q, &k) in nb.iter().zip(ks) {
                let r = cells.separation(q.k, p);
                let xv = [1.0, r[0], r[1], r[2]];
                let uq = [us[0][q.k], us[1][q.k], us[2][q.k]];
                for a in 0..4 {
                    // The upper triangle; mirrored below.
                    for b in a..4 {
                        m1[a][b] += k * xv[a] * xv[b];
                        m2[a][b] += k * k * xv[a] * xv[b];
                    }
                    for c in 0..3 {
                        mxu[a][c] += k * xv[a] * uq[c];
                    }
                }
                suu += k * (uq[0] * uq[0] + uq[1] * uq[1] + uq[2] * uq[2]);
                sdu += k * du2[q.k];
            }
        });
        for a in 0..4 {
            for b in 0..a {
                m1[a][b] = m1[b][a];
                m2[a][b] = m2[b][a];
            }
        }
        let sw = m1[0][0];
        let nan = [f64::NAN; 3];
        let mut out = Point {
            alpha: vp * sw,
            width: w,
            u_fit: nan,
            div_fit: f64::NAN,
            theta_fit: f64::NAN,
            u_mean: nan,
            div_mean: f64::NAN,
            theta_eq33: f64::NAN,
            theta_local: f64::NAN,
        };
        if sw <= 0.0 {
            out.alpha = 0.0;
            return out;
        }
        // The zero-order mean, its divergence and both of its Θ.
        let um = [0, 1, 2].map(|c| mxu[0][c] / sw);
        let ru: f64 = (0..3).map(|d| mxu[d + 1][d] - um[d] * m1[0][d + 1]).sum();
        out.u_mean = um;
        out.div_mean = -2.0 * e * ru / sw;
        out.theta_eq33 = sdu / (3.0 * sw);
        if !fit {
            return out;
        }
        // Rounding can leave the variance a few ulps below 0.
        out.theta_local = ((suu / sw - (um[0] * um[0] + um[1] * um[1] + um[2] * um[2])) / 3.0).max(0.0);
        match solve4(m1, &mxu) {
            Some(beta) => {
                // ũ(p) = β₀; ∇·ũ = Σ_d β_{d+1, d}; residual Σk|u|² − Σ βᵀ(Σ k X u).
                let explained: f64 = (0..4)
                    .map(|a| (0..3).map(|c| beta[a][c] * mxu[a][c]).sum::<f64>())
                    .sum();
                let dof = sw - trace_solve4(m1, m2).unwrap_or(f64::NAN);
                let res = (suu - explained).max(0.0);
                out.theta_fit = if dof > 0.0 { res / (3.0 * dof) } else { f64::NAN };
                out.u_fit = beta[0];
                out.div_fit = beta[1][0] + beta[2][1] + beta[3][2];
            }
            // Degenerate positions: the kernel-weighted mean alone.
            None => out.u_fit = um,
        }
        out
    };
    let (count, point) = points;
    let mut first = 0;
    while first < count {
        let len = chunk.min(count - first);
        sink(first, par_map(len, host, |i| eval(point(first + i)))?)?;
        first += len;
    }
    Ok(())
}

/// `f(i)` for i in 0..n, in chunks on the runtime's pool when `host` is
/// given (each point is independent: the result does not depend on the
/// thread count). Each chunk fills its own slice of the one output.
fn par_map<T: Send + Default + Clone>(
    n: usize,
    host: Option<&HostV2>,
    f: impl Fn(usize) -> T + Sync,
) -> Result<Vec<T>, PluginError> {
    const CHUNK: usize = 256;
    let mut out = vec![T::default(); n];
    {
        let slots: Vec<std::sync::Mutex<&mut [T]>> = out.chunks_mut(CHUNK).map(std::sync::Mutex::new).collect();
        let run = |k: usize| {
            if let Ok(mut slot) = slots[k].lock() {
                for (j, v) in slot.iter_mut().enumerate() {
                    *v = f(k * CHUNK + j);
                }
            }
        };
        match host {
            Some(h) => h.par_for(slots.len(), run)?,
            None => (0..slots.len()).for_each(run),
        }
        if slots.into_iter().any(|s| s.is_poisoned()) {
            return Err(PluginError::new("adaptive filter: a task failed"));
        }
    }
    Ok(out)
}

/// The particles' cell list: `g` cells per axis (x fastest), each cell's
/// first place in `start`, the particles in cell order (`order[k]` is
/// the particle at place k, `xs` its position).
struct CellList {
    g: [usize; 3],
    h: [f64; 3],
    origin: [f64; 3],
    lengths: [f64; 3],
    start: Vec<usize>,
    order: Vec<u32>,
    xs: [Vec<f64>; 3],
}

impl CellList {
    /// A counting sort of the positions `x` into `g` cells of the box.
    fn new(x: [&[f64]; 3], origin: [f64; 3], lengths: [f64; 3], g: [usize; 3]) -> CellList {
        let n = x[0].len();
        let cell = |i: usize| {
            let c = [0, 1, 2].map(|d| {
                let f = (x[d][i] - origin[d]) / lengths[d];
                ((f * g[d] as f64).floor().max(0.0) as usize).min(g[d] - 1)
            });
            c[0] + g[0] * (c[1] + g[1] * c[2])
        };
        let cells: Vec<usize> = (0..n).map(cell).collect();
        let nc = g[0] * g[1] * g[2];
        let mut start = vec![0usize; nc + 1];
        for &c in &cells {
            start[c + 1] += 1;
        }
        for c in 0..nc {
            start[c + 1] += start[c];
        }
        let mut next = start.clone();
        let mut order = vec![0u32; n];
        for (i, &c) in cells.iter().enumerate() {
            order[next[c]] = i as u32;
            next[c] += 1;
        }
        let xs = std::array::from_fn(|d| order.iter().map(|&i| x[d][i as usize]).collect());
        let h = [0, 1, 2].map(|d| lengths[d] / g[d] as f64);
        CellList {
            g,
            h,
            origin,
            lengths,
            start,
            order,
            xs,
        }
    }

    /// The view a query visits.
    fn cells(&self) -> Cells<'_> {
        Cells {
            g: self.g,
            h: self.h,
            inv_h: self.h.map(|v| 1.0 / v),
            origin: self.origin,
            lengths: self.lengths,
            start: &self.start,
            xs: &self.xs,
        }
    }
}

/// The cell list of the particles (in cell order) a query visits.
struct Cells<'a> {
    g: [usize; 3],
    h: [f64; 3],
    inv_h: [f64; 3],
    origin: [f64; 3],
    lengths: [f64; 3],
    start: &'a [usize],
    xs: &'a [Vec<f64>; 3],
}

/// What a query does with its width δf, the kernel's exponent
/// −1/(2σ²) at it, its neighbours within 1.5 δf and their weights.
type Visit<'v> = dyn FnMut(f64, f64, &[Nb], &[f64]) + 'v;

thread_local! {
    /// Each thread's gather buffers (the neighbours within 1.5 δf0, and
    /// within 1.5 δf when that is wider) and the kernel's values at them.
    static SCRATCH: std::cell::RefCell<(Vec<Nb>, Vec<Nb>, Vec<f64>)> = const { std::cell::RefCell::new((Vec::new(), Vec::new(), Vec::new())) };
}

/// A neighbour of a query point: its place in cell order and |r|², r =
/// x − p (nearest image). r itself is not kept: 40 bytes a candidate
/// instead of 16 made the gather ~10% slower, and the fit recomputes it
/// ([`Cells::separation`]) with the same bits.
#[derive(Clone, Copy, Default)]
struct Nb {
    k: usize,
    r2: f64,
}

/// `out[j]` = norm · e^(e r²) at the neighbours `nb` (e < 0), in a loop
/// the compiler evaluates several at a time.
fn gaussian(nb: &[Nb], norm: f64, e: f64, out: &mut Vec<f64>) {
    out.clear();
    out.extend(nb.iter().map(|q| norm * exp_neg(e * q.r2)));
}

/// e^a for a in [−700, 0] within one unit in the last place (tested
/// against the library's exp), in plain arithmetic: no branch and no
/// table, so that a loop of them runs several lanes at a time (the
/// library's exp is one call per value, and the kernel sums' largest
/// cost after the gather). The kernel's arguments lie in (−9 ln 2, 0]:
/// r² < (1.5 δf)² and e = −4 ln 2 / δf². a = k ln 2 + r with k the
/// nearest integer (the 1.5·2⁵² shift rounds to it) and |r| ≤ ln 2 / 2
/// (ln 2 split in two, so that k ln2_hi is exact), e^r by its Taylor
/// series to r¹³/13! (the remainder is below 5e-18 of it), and 2^k
/// added to the exponent. No fused multiply-add: the same bits on every
/// x86-64.
#[inline(always)]
fn exp_neg(a: f64) -> f64 {
    const SHIFT: f64 = 6755399441055744.0;
    const LN2_HI: f64 = 0.6931471803691238; // 0x3fe62e42fee00000: 32 trailing zero bits
    const LN2_LO: f64 = 1.9082149292705877e-10; // ln 2 − LN2_HI
                                                // 1/n! for n = 2..=13.
    const C: [f64; 12] = [
        0.5,
        0.16666666666666666,
        0.041666666666666664,
        0.008333333333333333,
        0.001388888888888889,
        0.0001984126984126984,
        2.48015873015873e-05,
        2.7557319223985893e-06,
        2.755731922398589e-07,
        2.505210838544172e-08,
        2.08767569878681e-09,
        1.6059043836821613e-10,
    ];
    debug_assert!((-700.0..=0.0).contains(&a), "exp_neg({a}) out of its range");
    let t = a * std::f64::consts::LOG2_E + SHIFT;
    let kf = t - SHIFT;
    let r = (a - kf * LN2_HI) - kf * LN2_LO;
    // q = Σ_{n=2}^{13} r^(n−2)/n! by Estrin's scheme (pairs, then pairs
    // of pairs: a dependence chain of 4 steps instead of Horner's 12,
    // which bounded the loop), then e^r = 1 + (r + r² q), which keeps
    // the rounding of the small terms away from the leading ones.
    let r2 = r * r;
    let r4 = r2 * r2;
    let r8 = r4 * r4;
    let pair = |i: usize| C[i] + C[i + 1] * r;
    let q = (pair(0) + pair(2) * r2) + (pair(4) + pair(6) * r2) * r4 + (pair(8) + pair(10) * r2) * r8;
    let p = 1.0 + (r + r2 * q);
    let k = (t.to_bits() as i64).wrapping_sub(SHIFT.to_bits() as i64);
    f64::from_bits((p.to_bits() as i64).wrapping_add(k << 52) as u64)
}

/// ⌊v⌋ for |v| < 2⁶³ (`f64::floor` is a library call on baseline x86-64).
#[inline(always)]
fn floor_i64(v: f64) -> i64 {
    let t = v as i64;
    if (t as f64) > v {
        t - 1
    } else {
        t
    }
}

impl Cells<'_> {
    /// r = x_k − p (nearest image), the same bits as the gather computes.
    #[inline(always)]
    fn separation(&self, k: usize, p: [f64; 3]) -> [f64; 3] {
        let [lx, ly, lz] = self.lengths;
        [
            crate::min_image(self.xs[0][k] - p[0], lx),
            crate::min_image(self.xs[1][k] - p[1], ly),
            crate::min_image(self.xs[2][k] - p[2], lz),
        ]
    }

    /// The slabs of axis d within `reach` of p[d], in increasing wrapped
    /// index, as pieces (offset, first, last): the slabs first..=last,
    /// at unwrapped index offset + w; one or two pieces, or every slab
    /// once (offset None: nearest images) when the reach spans the box. A
    /// margin of 1e-9 of a slab covers the rounding of the cell
    /// assignment; a slab too many changes nothing, as every particle is
    /// tested. No integer division: it is slow and the offsets are small.
    #[inline(always)]
    fn pieces(&self, d: usize, p: f64, reach: f64) -> [Option<(Option<i64>, usize, usize)>; 2] {
        let g = self.g[d] as i64;
        let eps = 1e-9 * self.h[d];
        let lo = floor_i64((p - reach - eps - self.origin[d]) * self.inv_h[d]);
        let hi = floor_i64((p + reach + eps - self.origin[d]) * self.inv_h[d]);
        if 2.0 * reach >= self.lengths[d] || hi - lo + 1 >= g {
            return [Some((None, 0, g as usize - 1)), None];
        }
        let wrap = |c: i64| {
            let mut m = 0;
            while c < m {
                m -= g;
            }
            while c >= m + g {
                m += g;
            }
            m
        };
        let (ml, mh) = (wrap(lo), wrap(hi));
        if ml == mh {
            [Some((Some(ml), (lo - ml) as usize, (hi - ml) as usize)), None]
        } else {
            [
                Some((Some(mh), 0, (hi - mh) as usize)),
                Some((Some(ml), (lo - ml) as usize, g as usize - 1)),
            ]
        }
    }

    /// The distance along d from p to slab w at unwrapped index offset + w
    /// (0 when the slabs span the box), less the rounding margin.
    #[inline(always)]
    fn gap(&self, d: usize, p: f64, offset: Option<i64>, w: usize) -> f64 {
        let Some(m) = offset else { return 0.0 };
        let a = self.origin[d] + (m + w as i64) as f64 * self.h[d] - p;
        let b = a + self.h[d];
        let m = if a > 0.0 {
            a
        } else if b < 0.0 {
            -b
        } else {
            0.0
        };
        (m - 1e-9 * self.h[d]).max(0.0)
    }

    /// The particles within `radius` of p, into `out[..n]` (n returned;
    /// `out` only grows), in a fixed order: z slabs, then y slabs, then x
    /// cells, each in increasing wrapped index. The order does not depend
    /// on the radius, so the neighbours within a smaller radius are a
    /// subsequence. Every candidate is written and kept only when within
    /// the radius (no branch on the test).
    fn gather(&self, p: [f64; 3], radius: f64, out: &mut Vec<Nb>) -> usize {
        let mut n = 0;
        let r2max = radius * radius;
        let [lx, ly, lz] = self.lengths;
        let slabs = |d: usize| {
            self.pieces(d, p[d], radius)
                .into_iter()
                .flatten()
                .flat_map(move |(m, a, b)| (a..=b).map(move |w| (m, w)))
        };
        let ys = slabs(1);
        for (mz, wz) in slabs(2) {
            let gz = self.gap(2, p[2], mz, wz);
            if gz * gz >= r2max {
                continue;
            }
            for (my, wy) in ys.clone() {
                let gy = self.gap(1, p[1], my, wy);
                let rest = r2max - gz * gz - gy * gy;
                if rest <= 0.0 {
                    continue;
                }
                let row = self.g[0] * (wy + self.g[1] * wz);
                for (mx, a, b) in self.pieces(0, p[0], rest.sqrt()).into_iter().flatten() {
                    let (k0, k1) = (self.start[row + a], self.start[row + b + 1]);
                    if out.len() < n + (k1 - k0) {
                        out.resize(2 * (n + k1 - k0), Nb::default());
                    }
                    let (xs, ys, zs) = (&self.xs[0][k0..k1], &self.xs[1][k0..k1], &self.xs[2][k0..k1]);
                    // The image of the row's particles, when no axis spans
                    // the box: one shift per axis, (x − p) + shift
                    // (min_image's bits wherever the candidate is within
                    // the radius, where it is the nearest image; those
                    // beyond it are not kept).
                    let shift = |m: Option<i64>, d: usize| m.map(|m| (m / self.g[d] as i64) as f64 * self.lengths[d]);
                    let shifts = [shift(mx, 0), shift(my, 1), shift(mz, 2)];
                    // The row's slots: at most one per candidate.
                    let dst = &mut out[n..n + (k1 - k0)];
                    let mut m = 0;
                    // In pieces of up to 64: first every |r|² (a loop
                    // without dependences between candidates), then those
                    // within the radius kept in order.
                    let mut j0 = 0;
                    while j0 < xs.len() {
                        let c = (xs.len() - j0).min(64);
                        let mut r2s = [0.0f64; 64];
                        let (xs, ys, zs) = (&xs[j0..j0 + c], &ys[j0..j0 + c], &zs[j0..j0 + c]);
                        if let [Some(sx), Some(sy), Some(sz)] = shifts {
                            for (t, slot) in r2s[..c].iter_mut().enumerate() {
                                let r = [(xs[t] - p[0]) + sx, (ys[t] - p[1]) + sy, (zs[t] - p[2]) + sz];
                                *slot = r[0] * r[0] + r[1] * r[1] + r[2] * r[2];
                            }
                        } else {
                            for (t, slot) in r2s[..c].iter_mut().enumerate() {
                                let r = [
                                    crate::min_image(xs[t] - p[0], lx),
                                    crate::min_image(ys[t] - p[1], ly),
                                    crate::min_image(zs[t] - p[2], lz),
                                ];
                                *slot = r[0] * r[0] + r[1] * r[1] + r[2] * r[2];
                            }
                        }
                        for (t, &r2) in r2s[..c].iter().enumerate() {
                            if let Some(slot) = dst.get_mut(m) {
                                *slot = Nb { k: k0 + j0 + t, r2 };
                            }
                            m += usize::from(r2 < r2max);
                        }
                        j0 += c;
                    }
                    n += m;
                }
            }
        }
        n
    }
}

/// Solve the symmetric 4×4 system A Y = B (3 right-hand sides) by Gaussian
/// elimination with partial pivoting; None when (nearly) singular.
fn solve4(a: [[f64; 4]; 4], b: &[[f64; 3]; 4]) -> Option<[[f64; 3]; 4]> {
    let mut m = [[0.0; 7]; 4];
    for i in 0..4 {
        m[i][..4].copy_from_slice(&a[i]);
        m[i][4..].copy_from_slice(&b[i]);
    }
    eliminate(&mut m)?;
    Some(std::array::from_fn(|i| [m[i][4], m[i][5], m[i][6]]))
}

/// tr(A⁻¹ B) for 4×4 A and B.
fn trace_solve4(a: [[f64; 4]; 4], b: [[f64; 4]; 4]) -> Option<f64> {
    let mut m = [[0.0; 8]; 4];
    for i in 0..4 {
        m[i][..4].copy_from_slice(&a[i]);
        m[i][4..].copy_from_slice(&b[i]);
    }
    eliminate(&mut m)?;
    Some((0..4).map(|i| m[i][4 + i]).sum())
}

/// Gauss–Jordan elimination of the augmented rows [A | B] to [I | A⁻¹B].
fn eliminate<const W: usize>(m: &mut [[f64; W]; 4]) -> Option<()> {
    let scale = (0..4).map(|i| m[i][i].abs()).fold(0.0, f64::max);
    for col in 0..4 {
        let piv = (col..4).max_by(|&i, &j| m[i][col].abs().total_cmp(&m[j][col].abs()))?;
        let p = m[piv][col].abs();
        if p.is_nan() || p <= 1e-12 * scale {
            return None;
        }
        m.swap(col, piv);
        let d = m[col][col];
        for v in m[col].iter_mut() {
            *v /= d;
        }
        for i in 0..4 {
            if i != col {
                let f = m[i][col];
                if f != 0.0 {
                    for k in 0..W {
                        m[i][k] -= f * m[col][k];
                    }
                }
            }
        }
    }
    Some(())
}

#[cfg(test)]
mod tests {
    use super::{exp_neg, CellList, Nb};

    /// The kernel's exp within one unit in the last place of the
    /// library's over the kernel's range (−9 ln 2, 0], uniformly and near
    /// the points where k changes, and down to −700.
    #[test]
    fn the_kernel_exp_is_within_an_ulp_of_the_library_exp() {
        let mut rng = crate::tests::Rng(11);
        let lo = -9.0 * std::f64::consts::LN_2;
        let mut worst = 0u64;
        let mut check = |a: f64| {
            let (got, want) = (exp_neg(a), a.exp());
            let ulps = got.to_bits().abs_diff(want.to_bits());
            assert!(ulps <= 1, "exp_neg({a:e}) = {got:e}, library {want:e}: {ulps} ulp");
            worst = worst.max(ulps);
        };
        for _ in 0..1_000_000 {
            check(lo * rng.next());
        }
        for k in 0..=10 {
            let c = -(k as f64 + 0.5) * std::f64::consts::LN_2;
            for i in -50..=50 {
                check((c + i as f64 * 1e-12).min(0.0));
            }
        }
        for _ in 0..100_000 {
            check(-700.0 * rng.next());
        }
        check(0.0);
        check(-0.0);
        assert_eq!(exp_neg(0.0), 1.0);
        eprintln!("exp_neg: at most {worst} ulp from the library's exp");
    }

    /// The gather finds exactly the particles within the radius (against
    /// a pass over all of them, nearest images), and the neighbours within
    /// a smaller radius are a subsequence of it, in the order a gather at
    /// that radius gives (the filter relies on it for one gather instead
    /// of two). Radii from a fraction of a cell to beyond half the box.
    #[test]
    fn a_gather_finds_the_particles_within_its_radius_in_an_order_independent_of_it() {
        let mut rng = crate::tests::Rng(0x9e3779b97f4a7c15);
        let (origin, lengths, g) = ([-1.0, 0.5, 2.0], [12.0, 5.0, 3.0], [6, 3, 2]);
        let x: [Vec<f64>; 3] = std::array::from_fn(|d| (0..600).map(|_| origin[d] + lengths[d] * rng.next()).collect());
        let list = CellList::new([&x[0], &x[1], &x[2]], origin, lengths, g);
        let (cells, xs) = (list.cells(), &list.xs);
        let mut rnd = || rng.next();
        let (mut big, mut small) = (Vec::new(), Vec::new());
        for trial in 0..200 {
            let p = [0, 1, 2].map(|d| origin[d] + lengths[d] * rnd());
            let radius = 0.2 + 4.0 * rnd();
            let n = cells.gather(p, radius, &mut big);
            let mut want: Vec<usize> = (0..x[0].len())
                .filter(|&k| {
                    let r = [0, 1, 2].map(|d| crate::min_image(xs[d][k] - p[d], lengths[d]));
                    r[0] * r[0] + r[1] * r[1] + r[2] * r[2] < radius * radius
                })
                .collect();
            let mut got: Vec<usize> = big[..n].iter().map(|q| q.k).collect();
            got.sort_unstable();
            want.sort_unstable();
            assert_eq!(got, want, "trial {trial}: radius {radius} at {p:?}");
            let smaller = radius * rnd();
            let m = cells.gather(p, smaller, &mut small);
            let sub: Vec<Nb> = big[..n].iter().copied().filter(|q| q.r2 < smaller * smaller).collect();
            assert_eq!(sub.len(), m, "trial {trial}");
            for (a, b) in sub.iter().zip(&small[..m]) {
                assert!(a.k == b.k && a.r2 == b.r2, "trial {trial}: order or bits differ");
            }
        }
    }
}
