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

use mesoflow_abi::{HostV1, PluginError};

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
    host: Option<&HostV1>,
) -> Result<Vec<Point>, PluginError> {
    let mut out = Vec::with_capacity(at.len());
    filter_chunked(x, u, (at.len(), &|i| at[i]), at.len().max(1), prm, host, &mut |_, p| {
        out.extend(p);
        Ok(())
    })?;
    Ok(out)
}

/// [`filter`] at `points.0` points, the i-th at `points.1(i)`, evaluated
/// `chunk` at a time and handed to `sink(first, results)` in order (the
/// particles' cell list and eq. 3.3 residuals are made once), so that
/// the results need not all be held at once.
pub fn filter_chunked(
    x: [&[f64]; 3],
    u: [&[f64]; 3],
    points: (usize, &(dyn Fn(usize) -> [f64; 3] + Sync)),
    chunk: usize,
    prm: Params,
    host: Option<&HostV1>,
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
    let cut = 1.5 * wmax;
    // Cell list with cells about a third of the largest cut-off wide: a
    // query visits the cells its sphere overlaps (~27% of the visited
    // volume is inside it, against ~5% for cut-off-wide cells and a
    // 27-cell stencil). Particles are stored in cell order.
    let g = lengths.map(|l| ((3.0 * l / cut).floor() as usize).max(1));
    let h = [0, 1, 2].map(|d| lengths[d] / g[d] as f64);
    let cell_of = |p: [f64; 3]| {
        [0, 1, 2].map(|d| {
            let f = (p[d] - origin[d]) / lengths[d];
            ((f * g[d] as f64).floor().max(0.0) as usize).min(g[d] - 1)
        })
    };
    let nc = g[0] * g[1] * g[2];
    let cells: Vec<usize> = (0..n)
        .map(|i| {
            let c = cell_of([x[0][i], x[1][i], x[2][i]]);
            c[0] + g[0] * (c[1] + g[1] * c[2])
        })
        .collect();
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
    let xs: [Vec<f64>; 3] = std::array::from_fn(|d| order.iter().map(|&i| x[d][i as usize]).collect());
    let us: [Vec<f64>; 3] = std::array::from_fn(|d| order.iter().map(|&i| u[d][i as usize]).collect());
    let cells = Cells {
        g,
        h,
        origin,
        lengths,
        start: &start,
        xs: &xs,
    };
    // Gaussian of FWHM w, normalised in 3-D: (norm, −1/(2σ²)).
    let kernel = |w: f64| {
        let s2 = w * w / (8.0 * std::f64::consts::LN_2);
        ((2.0 * std::f64::consts::PI * s2).powf(-1.5), -0.5 / s2)
    };
    let (norm0, e0) = kernel(width0);
    // Eq. 3.4 at p, one iteration from δf0.
    let width_at = |p: [f64; 3]| -> f64 {
        let mut a0 = 0.0;
        cells.visit(p, 1.5 * width0, &mut |_, r| {
            a0 += (e0 * (r[0] * r[0] + r[1] * r[1] + r[2] * r[2])).exp()
        });
        a0 *= vp * norm0;
        if a0 > 0.0 {
            (n_p * dp * dp * dp / a0).cbrt().clamp(dp, wmax)
        } else {
            wmax
        }
    };
    // Eq. 3.3's residual |u_j − ũ(x_j)|² at every particle (cell order),
    // ũ(x_j) the zero-order mean at the particle's own width.
    let du2 = par_map(n, host, |k| {
        let p = [xs[0][k], xs[1][k], xs[2][k]];
        let w = width_at(p);
        let (norm, e) = kernel(w);
        let (mut s0, mut s1) = (0.0, [0.0; 3]);
        cells.visit(p, 1.5 * w, &mut |q, r| {
            let kq = norm * (e * (r[0] * r[0] + r[1] * r[1] + r[2] * r[2])).exp();
            s0 += kq;
            for c in 0..3 {
                s1[c] += kq * us[c][q];
            }
        });
        let d = [0, 1, 2].map(|c| us[c][k] - s1[c] / s0);
        d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
    })?;
    let eval = |p: [f64; 3]| -> Point {
        let w = width_at(p);
        // Weighted moments about p: M₁ = Σ k X Xᵀ and M₂ = Σ k² X Xᵀ with
        // X = (1, r); Σ k X uᵀ; Σ k |u|²; Σ k |δu|².
        let (mut m1, mut m2) = ([[0.0; 4]; 4], [[0.0; 4]; 4]);
        let (mut mxu, mut suu, mut sdu) = ([[0.0; 3]; 4], 0.0, 0.0);
        let (norm, e) = kernel(w);
        cells.visit(p, 1.5 * w, &mut |q, r| {
            let k = norm * (e * (r[0] * r[0] + r[1] * r[1] + r[2] * r[2])).exp();
            let xv = [1.0, r[0], r[1], r[2]];
            let uq = [us[0][q], us[1][q], us[2][q]];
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
            sdu += k * du2[q];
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
    host: Option<&HostV1>,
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

/// The cell list of the particles (in cell order) a query visits.
struct Cells<'a> {
    g: [usize; 3],
    h: [f64; 3],
    origin: [f64; 3],
    lengths: [f64; 3],
    start: &'a [usize],
    xs: &'a [Vec<f64>; 3],
}

impl Cells<'_> {
    /// Visit the particles within `radius` of p: f(k, r) with k the
    /// particle's place in cell order and r = x_k − p (generic, so that
    /// the caller's sums stay in registers).
    #[inline(always)]
    fn visit<F: FnMut(usize, [f64; 3]) + ?Sized>(&self, p: [f64; 3], radius: f64, f: &mut F) {
        let r2max = radius * radius;
        // Cell ranges along each axis, periodic, each cell once: the
        // unwrapped indices lo..=hi, or every cell when they cover the box.
        let span = |d: usize| -> (i64, i64, bool) {
            let lo = ((p[d] - radius - self.origin[d]) / self.h[d]).floor() as i64;
            let hi = ((p[d] + radius - self.origin[d]) / self.h[d]).floor() as i64;
            if hi - lo + 1 >= self.g[d] as i64 {
                (0, self.g[d] as i64 - 1, true)
            } else {
                (lo, hi, false)
            }
        };
        // The distance along d from p to the nearest image of cell slab
        // `c` (unwrapped), less a margin for the rounding of the cell
        // assignment: a cell farther than the radius holds no neighbour,
        // so skipping it changes neither the neighbours nor their order.
        let gap = |d: usize, c: i64, all: bool| -> f64 {
            if all {
                return 0.0;
            }
            let a = self.origin[d] + c as f64 * self.h[d] - p[d];
            let b = a + self.h[d];
            let slab = |s: f64| {
                if a + s > 0.0 {
                    a + s
                } else if b + s < 0.0 {
                    -(b + s)
                } else {
                    0.0
                }
            };
            let m = slab(0.0).min(slab(self.lengths[d])).min(slab(-self.lengths[d]));
            (m - 1e-9 * self.h[d]).max(0.0)
        };
        let wrap = |c: i64, d: usize| c.rem_euclid(self.g[d] as i64) as usize;
        let (sx, sy, sz) = (span(0), span(1), span(2));
        for cz in sz.0..=sz.1 {
            let gz = gap(2, cz, sz.2);
            if gz * gz >= r2max {
                continue;
            }
            for cy in sy.0..=sy.1 {
                let gy = gap(1, cy, sy.2);
                if gz * gz + gy * gy >= r2max {
                    continue;
                }
                for cx in sx.0..=sx.1 {
                    let gx = gap(0, cx, sx.2);
                    if gz * gz + gy * gy + gx * gx >= r2max {
                        continue;
                    }
                    let c = wrap(cx, 0) + self.g[0] * (wrap(cy, 1) + self.g[1] * wrap(cz, 2));
                    for k in self.start[c]..self.start[c + 1] {
                        let r = [0, 1, 2].map(|d| crate::min_image(self.xs[d][k] - p[d], self.lengths[d]));
                        if r[0] * r[0] + r[1] * r[1] + r[2] * r[2] < r2max {
                            f(k, r);
                        }
                    }
                }
            }
        }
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
