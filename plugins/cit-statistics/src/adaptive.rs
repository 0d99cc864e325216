//! The adaptive filter of CDF 2014 eq. 3.4 on the Lagrangian data.
//!
//! At each particle p: αp is first filtered with a Gaussian of FWHM δf0,
//! then the width is set to δf = (Np dp³/αp)^(1/3) (bounded to
//! [dp, `max_width` δf0], a stated bound that keeps the neighbour search
//! finite in nearly empty regions) and αp recomputed with it — the single
//! iteration the paper found sufficient. With that width, the filtered
//! particle velocity ũ(x_p) is the kernel-weighted least-squares linear fit
//! of the neighbours' velocities evaluated at x_p (so ũ is exact for any
//! linear field, e.g. a rigid-body motion), and ∇·ũ its trace. Then
//! Θ_p = |u_p − ũ(x_p)|²/3. The kernel is truncated at 1.5 δf (where it
//! has fallen to 2e-3 of its peak).

/// Per-particle results.
pub struct Filtered {
    /// αp at the particle (adaptive width).
    pub alpha: Vec<f64>,
    /// ũ at the particle.
    pub u: Vec<[f64; 3]>,
    /// ∇·ũ at the particle.
    pub div: Vec<f64>,
    /// The adaptive width used.
    pub width: Vec<f64>,
}

/// Filter `x`, `u` (particles of diameter `dp` in the periodic box at
/// `origin` of `lengths`) at every `stride`-th particle (results in that
/// order); every particle is a neighbour.
#[allow(clippy::too_many_arguments)]
pub fn filter(
    x: [&[f64]; 3],
    u: [&[f64]; 3],
    dp: f64,
    width0: f64,
    n_p: f64,
    max_width: f64,
    origin: [f64; 3],
    lengths: [f64; 3],
    stride: usize,
) -> Filtered {
    let n = x[0].len();
    let vp = std::f64::consts::PI * dp * dp * dp / 6.0;
    let wmax = max_width * width0;
    let cut = 1.5 * wmax;
    // Cell list with cells at least the largest cut-off wide.
    let g = lengths.map(|l| ((l / cut).floor() as usize).max(1));
    let cell = |i: usize| {
        let c = [0, 1, 2].map(|d| {
            let f = (x[d][i] - origin[d]) / lengths[d];
            ((f * g[d] as f64).floor().max(0.0) as usize).min(g[d] - 1)
        });
        c[0] + g[0] * (c[1] + g[1] * c[2])
    };
    let mut members: Vec<Vec<u32>> = vec![Vec::new(); g[0] * g[1] * g[2]];
    for i in 0..n {
        members[cell(i)].push(i as u32);
    }
    let offs: Vec<Vec<usize>> = (0..3).map(|d| crate::stencil(g[d])).collect();
    // Visit the neighbours of p within `radius`: f(q, r) with r = x_q − x_p.
    let neighbours = |p: usize, radius: f64, f: &mut dyn FnMut(usize, [f64; 3])| {
        let c = cell(p);
        let ci = [c % g[0], (c / g[0]) % g[1], c / (g[0] * g[1])];
        let r2max = radius * radius;
        for &oz in &offs[2] {
            for &oy in &offs[1] {
                for &ox in &offs[0] {
                    let q = [(ci[0] + ox) % g[0], (ci[1] + oy) % g[1], (ci[2] + oz) % g[2]];
                    for &j in &members[q[0] + g[0] * (q[1] + g[1] * q[2])] {
                        let j = j as usize;
                        let r = [0, 1, 2].map(|d| crate::min_image(x[d][j] - x[d][p], lengths[d]));
                        if r[0] * r[0] + r[1] * r[1] + r[2] * r[2] < r2max {
                            f(j, r);
                        }
                    }
                }
            }
        }
    };
    // Gaussian of FWHM w, normalised in 3-D.
    let kernel = |r2: f64, w: f64| {
        let s2 = w * w / (8.0 * std::f64::consts::LN_2);
        (-0.5 * r2 / s2).exp() / (2.0 * std::f64::consts::PI * s2).powf(1.5)
    };
    let m = n.div_ceil(stride.max(1));
    let mut out = Filtered {
        alpha: vec![0.0; m],
        u: vec![[0.0; 3]; m],
        div: vec![0.0; m],
        width: vec![0.0; m],
    };
    for (slot, p) in (0..n).step_by(stride.max(1)).enumerate() {
        let mut a0 = 0.0;
        neighbours(p, 1.5 * width0, &mut |_, r| {
            a0 += vp * kernel(r[0] * r[0] + r[1] * r[1] + r[2] * r[2], width0)
        });
        let w = (n_p * dp * dp * dp / a0).cbrt().clamp(dp, wmax);
        // Weighted sums about x_p.
        let (mut sw, mut sx, mut sxx, mut su, mut sxu) = (0.0, [0.0; 3], [[0.0; 3]; 3], [0.0; 3], [[0.0; 3]; 3]);
        neighbours(p, 1.5 * w, &mut |q, r| {
            let k = kernel(r[0] * r[0] + r[1] * r[1] + r[2] * r[2], w);
            sw += k;
            for i in 0..3 {
                sx[i] += k * r[i];
                su[i] += k * u[i][q];
                for j in 0..3 {
                    sxx[i][j] += k * r[i] * r[j];
                    sxu[i][j] += k * r[i] * u[j][q];
                }
            }
        });
        let xb = sx.map(|v| v / sw);
        let ub = su.map(|v| v / sw);
        let mut cxx = [[0.0; 3]; 3];
        let mut cxu = [[0.0; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                cxx[i][j] = sxx[i][j] / sw - xb[i] * xb[j];
                cxu[i][j] = sxu[i][j] / sw - xb[i] * ub[j];
            }
        }
        let mut ut = ub;
        let mut div = 0.0;
        if let Some(inv) = crate::inverse3(cxx) {
            // B = Cxx⁻¹ Cxu; ũ(x_p) = ū − Bᵀ x̄ (x measured from x_p).
            let mut b = [[0.0; 3]; 3];
            for i in 0..3 {
                for j in 0..3 {
                    b[i][j] = (0..3).map(|k| inv[i][k] * cxu[k][j]).sum();
                }
            }
            for j in 0..3 {
                ut[j] = ub[j] - (0..3).map(|i| b[i][j] * xb[i]).sum::<f64>();
            }
            div = b[0][0] + b[1][1] + b[2][2];
        }
        out.alpha[slot] = vp * sw;
        out.u[slot] = ut;
        out.div[slot] = div;
        out.width[slot] = w;
    }
    out
}
