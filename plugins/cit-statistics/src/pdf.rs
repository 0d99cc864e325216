//! Reference distributions and interval estimates: the Poisson and
//! log-normal CDFs, their Kolmogorov–Smirnov distances to the αp histogram,
//! batch means.

use super::*;

/// Poisson CDF P(K ≤ k) for mean λ.
pub(crate) fn poisson_cdf(k: usize, lam: f64) -> f64 {
    if lam <= 0.0 {
        return 1.0;
    }
    let mut p = (-lam).exp();
    let mut sum = p;
    for i in 1..=k {
        p *= lam / i as f64;
        sum += p;
    }
    sum.min(1.0)
}

/// CDF at `x` of the log-normal with mean `mu` and variance `var`.
pub(crate) fn lognormal_cdf(x: f64, mu: f64, var: f64) -> f64 {
    if x <= 0.0 || mu <= 0.0 {
        return 0.0;
    }
    let s2 = (1.0 + var / (mu * mu)).ln();
    if s2 <= 0.0 {
        return if x >= mu { 1.0 } else { 0.0 };
    }
    let m = mu.ln() - 0.5 * s2;
    0.5 * libm::erfc(-(x.ln() - m) / (2.0 * s2).sqrt())
}

/// Kolmogorov–Smirnov distances of a count histogram to Poisson(λ) and
/// to the log-normal of mean λ and variance `var`, on the integers (the
/// log-normal's CDF taken at k + ½).
pub(crate) fn ks_distances(hist: &[u64], lam: f64, var: f64) -> (f64, f64) {
    let total: u64 = hist.iter().sum();
    let (mut f, mut dp, mut dl) = (0.0, 0.0f64, 0.0f64);
    for (k, &h) in hist.iter().enumerate() {
        f += h as f64 / total as f64;
        dp = dp.max((f - poisson_cdf(k, lam)).abs());
        dl = dl.max((f - lognormal_cdf(k as f64 + 0.5, lam, var)).abs());
    }
    (dp, dl)
}

/// Mean and 95% half-interval from `b` batch means (Student t, b − 1
/// degrees of freedom); NaN interval when there are fewer samples.
pub(crate) fn batch_means(x: &[f64], b: usize) -> (f64, f64) {
    let n = x.len();
    if n == 0 {
        return (f64::NAN, f64::NAN);
    }
    let mean = x.iter().sum::<f64>() / n as f64;
    if n < b || b < 2 {
        return (mean, f64::NAN);
    }
    let len = n / b;
    let means: Vec<f64> = (0..b)
        .map(|k| x[k * len..(k + 1) * len].iter().sum::<f64>() / len as f64)
        .collect();
    let mb = means.iter().sum::<f64>() / b as f64;
    let sd = (means.iter().map(|m| (m - mb).powi(2)).sum::<f64>() / (b - 1) as f64).sqrt();
    // t(0.975) for 1..=9 degrees of freedom.
    const T: [f64; 9] = [12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262];
    let t = T[(b - 2).min(8)];
    (mean, t * sd / (b as f64).sqrt())
}

mesoflow_abi::export_plugin! {
    name = "cit-statistics",
    models = [Registration::statistics::<CitStatistics>()],
}
