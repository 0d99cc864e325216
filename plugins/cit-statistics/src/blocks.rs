//! Sums over blocks of cells and particles: the least-squares linear fit
//! of the particle velocity on a block.

/// Sums over one block's particles.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct BlockSums {
    n: f64,
    x: [f64; 3],
    xx: [[f64; 3]; 3],
    u: [f64; 3],
    xu: [[f64; 3]; 3],
    uu: f64,
}

/// A block's velocity decomposition: Σ|u − ū|² = explained + residual,
/// and the divergence of the fitted field, ∇·ũ = tr B.
pub(crate) struct Fit {
    pub(crate) mean: [f64; 3],
    pub(crate) explained: f64,
    pub(crate) residual: f64,
    pub(crate) divergence: f64,
}

impl BlockSums {
    pub(crate) fn add(&mut self, x: [f64; 3], u: [f64; 3]) {
        self.n += 1.0;
        for i in 0..3 {
            self.x[i] += x[i];
            self.u[i] += u[i];
            self.uu += u[i] * u[i];
            for j in 0..3 {
                self.xx[i][j] += x[i] * x[j];
                self.xu[i][j] += x[i] * u[j];
            }
        }
    }

    /// The least-squares linear fit (or the mean alone when `linear` is
    /// false or the positions are degenerate).
    pub(crate) fn fit(&self, linear: bool) -> Fit {
        let m = self.n;
        let xb = self.x.map(|v| v / m);
        let ub = self.u.map(|v| v / m);
        let total = (self.uu - m * (ub[0] * ub[0] + ub[1] * ub[1] + ub[2] * ub[2])).max(0.0);
        let mut explained = 0.0;
        let mut divergence = 0.0;
        if linear {
            let mut sxx = [[0.0; 3]; 3];
            let mut sxu = [[0.0; 3]; 3];
            for i in 0..3 {
                for j in 0..3 {
                    sxx[i][j] = self.xx[i][j] - m * xb[i] * xb[j];
                    sxu[i][j] = self.xu[i][j] - m * xb[i] * ub[j];
                }
            }
            if let Some(inv) = inverse3(sxx) {
                // B = Sxx⁻¹ Sxu; explained = tr(Sxuᵀ B).
                for j in 0..3 {
                    for i in 0..3 {
                        let bij: f64 = (0..3).map(|k| inv[i][k] * sxu[k][j]).sum();
                        explained += sxu[i][j] * bij;
                        if i == j {
                            divergence += bij;
                        }
                    }
                }
                explained = explained.clamp(0.0, total);
            }
        }
        Fit {
            mean: ub,
            explained,
            residual: total - explained,
            divergence,
        }
    }
}

/// Inverse of a symmetric 3×3 matrix, None when (nearly) singular.
pub(crate) fn inverse3(a: [[f64; 3]; 3]) -> Option<[[f64; 3]; 3]> {
    let c = |i: usize, j: usize| {
        let (i1, i2, j1, j2) = ((i + 1) % 3, (i + 2) % 3, (j + 1) % 3, (j + 2) % 3);
        a[i1][j1] * a[i2][j2] - a[i1][j2] * a[i2][j1]
    };
    let det = a[0][0] * c(0, 0) + a[0][1] * c(0, 1) + a[0][2] * c(0, 2);
    let scale = a[0][0] * a[1][1] * a[2][2];
    if !(det.is_finite() && det.abs() > 1e-12 * scale.abs() && scale != 0.0) {
        return None;
    }
    let mut inv = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            inv[i][j] = c(j, i) / det;
        }
    }
    Some(inv)
}
