//! The adaptive filter's sample (eq. 3.4): κp, and kp and ⟨Θ⟩p by each
//! estimator (module `adaptive`: `eq33`, `local`, `fit`) at a subset of the
//! particles and as phase averages over the cell lattice, the width, Θ
//! conditioned on αp and the sign of ∇·ũp, and the Eulerian two-point
//! statistics on the lattice.

use mesoflow_abi::PluginError;

use crate::{adaptive, twopoint, CitStatistics};

/// The estimators in the order of the tables' columns.
pub(crate) const ESTIMATORS: [&str; 3] = ["eq33", "local", "fit"];

/// The columns of `cit_adaptive`, one row per adaptive sample.
pub(crate) const ADAPTIVE_COLUMNS: [&str; 14] = [
    "time",
    "kappa_p_particles",
    "width_over_dp",
    "width_clamped_fraction",
    "k_p_eq32_particles",
    "theta_p_eq33_particles",
    "theta_p_local_particles",
    "k_p_fit_particles",
    "theta_p_fit_particles",
    "k_p_eq32_lattice",
    "theta_p_eq33_lattice",
    "theta_p_local_lattice",
    "k_p_fit_lattice",
    "theta_p_fit_lattice",
];

/// One point's Θ by estimator, with the divergence its side is taken from.
fn thetas(p: &adaptive::Point) -> [(f64, f64); 3] {
    [
        (p.theta_eq33, p.div_mean),
        (p.theta_local, p.div_mean),
        (p.theta_fit, p.div_fit),
    ]
}

/// ½ |v − mean|².
fn half_sq(v: [f64; 3], mean: [f64; 3]) -> f64 {
    let e: [f64; 3] = [0, 1, 2].map(|c| v[c] - mean[c]);
    0.5 * (e[0] * e[0] + e[1] * e[1] + e[2] * e[2])
}

/// Sums of a value over the points where it is finite, with weights.
#[derive(Default, Clone, Copy)]
struct Mean {
    s: f64,
    w: f64,
}

impl Mean {
    fn add(&mut self, v: f64, w: f64) {
        if v.is_finite() {
            self.s += w * v;
            self.w += w;
        }
    }
    fn get(&self) -> f64 {
        if self.w > 0.0 {
            self.s / self.w
        } else {
            f64::NAN
        }
    }
}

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
        let wmax = self.c.adaptive_max * (self.c.adaptive_width0 * self.dp);
        for c in self.acc.ad_theta.iter_mut().chain(self.acc.field_theta.iter_mut()) {
            c.begin();
        }
        // Particles: plain averages over the subset (a particle average of
        // a field is its phase average).
        let (mut kappa, mut width, mut clamped) = (Mean::default(), Mean::default(), Mean::default());
        let (mut kp_mean, mut kp_fit) = (Mean::default(), Mean::default());
        let mut theta = [Mean::default(); 3];
        for (k, p) in (0..n).step_by(stride).enumerate() {
            let q = &f[k];
            kappa.add(half_sq([u[0][p], u[1][p], u[2][p]], mean), 1.0);
            kp_mean.add(half_sq(q.u_mean, mean), 1.0);
            kp_fit.add(half_sq(q.u_fit, mean), 1.0);
            width.add(q.width / self.dp, 1.0);
            clamped.add(if q.width >= wmax { 1.0 } else { 0.0 }, 1.0);
            let bin = self.ratio_bin(q.alpha / alpha_mean);
            for (e, (th, div)) in thetas(q).into_iter().enumerate() {
                theta[e].add(th, 1.0);
                if let (Some(bin), true) = (bin, th.is_finite()) {
                    self.acc.ad_theta[e].add(bin, div, th);
                }
            }
        }
        // The lattice: phase averages ⟨αp ·⟩/⟨αp⟩ of the fields.
        let (mut lkp_mean, mut lkp_fit) = (Mean::default(), Mean::default());
        let mut ltheta = [Mean::default(); 3];
        if let Some((dims, pts)) = lattice {
            for q in &g {
                lkp_mean.add(half_sq(q.u_mean, mean), q.alpha);
                lkp_fit.add(half_sq(q.u_fit, mean), q.alpha);
                let bin = self.ratio_bin(q.alpha / alpha_mean);
                for (e, (th, div)) in thetas(q).into_iter().enumerate() {
                    ltheta[e].add(th, q.alpha);
                    if let (Some(bin), true) = (bin, th.is_finite()) {
                        self.acc.field_theta[e].add(bin, div, th);
                    }
                }
            }
            debug_assert_eq!(g.len(), pts.len());
            // Eqs. 3.7–3.8 with the paper's ũp (eq. 2.5).
            let uf: Vec<[f64; 3]> = g.iter().map(|q| [0, 1, 2].map(|d| q.u_mean[d] - mean[d])).collect();
            let alpha: Vec<f64> = g.iter().map(|q| q.alpha).collect();
            let spacing = self.spacing.map(|h| h * self.c.euler_stride as f64);
            self.acc
                .field_two
                .get_or_insert_with(|| twopoint::FieldCorrelation::new(dims, spacing))
                .sample(&alpha, &uf);
        }
        if kappa.w > 0.0 {
            self.acc.ad_rows.push([
                time,
                kappa.get(),
                width.get(),
                clamped.get(),
                kp_mean.get(),
                theta[0].get(),
                theta[1].get(),
                kp_fit.get(),
                theta[2].get(),
                lkp_mean.get(),
                ltheta[0].get(),
                ltheta[1].get(),
                lkp_fit.get(),
                ltheta[2].get(),
            ]);
        }
        Ok(())
    }
}
