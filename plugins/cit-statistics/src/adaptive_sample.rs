//! The adaptive filter's sample (eq. 3.4): κp, kp, ⟨Θ⟩p and the width at
//! a subset of the particles, Θ conditioned on αp and the sign of ∇·ũp,
//! and the Eulerian fields on the cell lattice.

use mesoflow_abi::PluginError;

use crate::{adaptive, twopoint, CitStatistics};

impl CitStatistics {
    /// The adaptive filter at every k-th particle (k = ⌈N / adaptive_particles⌉;
    /// their neighbours are all particles), and on the cell lattice of
    /// stride `euler_stride`.
    pub(crate) fn sample_adaptive(
        &mut self,
        x: [&[f64]; 3],
        u: [&[f64]; 3],
        mean: [f64; 3],
        time: f64,
    ) -> Result<(), PluginError> {
        let n = x[0].len();
        let stride = n.div_ceil(self.c.adaptive_particles).max(1);
        let at: Vec<[f64; 3]> = (0..n).step_by(stride).map(|p| [x[0][p], x[1][p], x[2][p]]).collect();
        // One evaluation (one neighbour structure) for the particle subset
        // and the lattice of the Eulerian fields.
        let lattice = (self.c.euler_stride > 0).then(|| self.lattice(self.c.euler_stride));
        let mut points = at.clone();
        if let Some((_, pts)) = &lattice {
            points.extend_from_slice(pts);
        }
        let mut f = adaptive::filter(x, u, &points, self.adaptive_params(), Some(&self.host))?;
        let g = f.split_off(at.len());
        let alpha_mean = self.alpha_mean(n);
        let (mut kappa, mut kp, mut theta, mut width, mut m) = (0.0, 0.0, 0.0, 0.0, 0.0);
        // As the filter forms it (the same product, the same bits).
        let wmax = self.c.adaptive_max * (self.c.adaptive_width0 * self.dp);
        for b in self.acc.ad_theta_b.iter_mut().chain(self.acc.field_theta_b.iter_mut()) {
            b.begin();
        }
        let mut clamped = 0.0;
        for (k, p) in (0..n).step_by(stride).enumerate() {
            let ut = f.u[k];
            let d: [f64; 3] = [0, 1, 2].map(|c| u[c][p] - ut[c]);
            let th = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]) / 3.0;
            let e: [f64; 3] = [0, 1, 2].map(|c| ut[c] - mean[c]);
            let a: [f64; 3] = [0, 1, 2].map(|c| u[c][p] - mean[c]);
            kappa += 0.5 * (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]);
            kp += 0.5 * (e[0] * e[0] + e[1] * e[1] + e[2] * e[2]);
            theta += th;
            width += f.width[k] / self.dp;
            if f.width[k] >= wmax {
                clamped += 1.0;
            }
            m += 1.0;
            if let Some(bin) = self.ratio_bin(f.alpha[k] / alpha_mean) {
                let side = if f.div[k] < 0.0 { 1 } else { 2 };
                for s in [0, side] {
                    self.acc.ad_theta_sum[s][bin] += th;
                    self.acc.ad_theta_n[s][bin] += 1;
                    self.acc.ad_theta_b[s].add(bin, th);
                }
            }
        }
        let (mut kp_field, mut theta_field) = (f64::NAN, f64::NAN);
        if let Some((dims, pts)) = lattice {
            // Phase averages ⟨αp ·⟩/⟨αp⟩ of the fields: kp (eq. 3.2) and ⟨Θ⟩p.
            let (mut sa, mut ske, mut sat, mut st) = (0.0, 0.0, 0.0, 0.0);
            for c in 0..pts.len() {
                let (al, ut, th) = (g.alpha[c], g.u[c], g.theta[c]);
                if ut[0].is_finite() {
                    let e: [f64; 3] = [0, 1, 2].map(|d| ut[d] - mean[d]);
                    sa += al;
                    ske += 0.5 * al * (e[0] * e[0] + e[1] * e[1] + e[2] * e[2]);
                }
                if th.is_finite() {
                    sat += al * th;
                    st += al;
                    if let Some(bin) = self.ratio_bin(al / alpha_mean) {
                        let side = if g.div[c] < 0.0 { 1 } else { 2 };
                        for s in [0, side] {
                            self.acc.field_theta_sum[s][bin] += th;
                            self.acc.field_theta_n[s][bin] += 1;
                            self.acc.field_theta_b[s].add(bin, th);
                        }
                    }
                }
            }
            if sa > 0.0 {
                kp_field = ske / sa;
            }
            if st > 0.0 {
                theta_field = sat / st;
            }
            let uf: Vec<[f64; 3]> = g.u.iter().map(|v| [0, 1, 2].map(|d| v[d] - mean[d])).collect();
            let spacing = self.spacing.map(|h| h * self.c.euler_stride as f64);
            self.acc
                .field_two
                .get_or_insert_with(|| twopoint::FieldCorrelation::new(dims, spacing))
                .sample(&g.alpha, &uf);
        }
        if m > 0.0 {
            self.acc.ad_rows.push([
                time,
                kappa / m,
                kp / m,
                theta / m,
                width / m,
                kp_field,
                theta_field,
                clamped / m,
            ]);
        }
        Ok(())
    }
}
