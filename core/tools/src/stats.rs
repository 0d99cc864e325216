//! The statistics the tools share: the median of repeated timings, the
//! mean with its 95% Student-t interval, the method of batch means,
//! Welch's test and Holm's step-down correction (`study`, `compare`,
//! `bench`).

use statrs::distribution::{ContinuousCDF, StudentsT};

/// The median (sorts `v`).
pub(crate) fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// A time average with its 95% interval, from batch means.
#[derive(Debug, Clone)]
pub struct Estimate {
    /// The mean.
    pub mean: f64,
    /// Half-width of the 95% interval.
    pub ci95: f64,
    /// The batch means.
    pub batches: Vec<f64>,
    /// Samples in the window.
    pub samples: usize,
    /// Lag-1 autocorrelation of the batch means (NaN for < 3 batches).
    pub lag1: f64,
}

/// Batches of the method of batch means.
pub(crate) const BATCHES: usize = 10;
/// Fewest samples per batch.
pub(crate) const MIN_PER_BATCH: usize = 2;

/// The time average over [a, b] of the piecewise-linear signal through the
/// samples `s` = (t, v), times increasing, [a, b] within their span.
fn interval_mean(s: &[(f64, f64)], a: f64, b: f64) -> f64 {
    let mut area = 0.0;
    for w in s.windows(2) {
        let ((t0, v0), (t1, v1)) = (w[0], w[1]);
        let (lo, hi) = (t0.max(a), t1.min(b));
        if hi > lo {
            let at = |t: f64| v0 + (v1 - v0) * (t - t0) / (t1 - t0);
            area += 0.5 * (at(lo) + at(hi)) * (hi - lo);
        }
    }
    area / (b - a)
}

/// The samples (t, v) of a column at t ≥ `from` with a finite value.
pub fn window(t: &[f64], v: &[f64], from: f64) -> Vec<(f64, f64)> {
    t.iter()
        .zip(v)
        .filter(|(t, v)| **t >= from && v.is_finite())
        .map(|(t, v)| (*t, *v))
        .collect()
}

/// The time average of the samples `s` = (t, v) over their span (the
/// trapezoidal rule; the mean of the values when they span no time). Runs
/// write their monitors and statistics every so many *steps*: with a Δt
/// that changes along a run, a plain mean of the rows would weight the
/// stretches of short steps more. None for no samples.
pub fn time_mean(s: &[(f64, f64)]) -> Option<f64> {
    let (first, last) = (s.first()?, s.last()?);
    Some(if last.0 > first.0 {
        interval_mean(s, first.0, last.0)
    } else {
        s.iter().map(|p| p.1).sum::<f64>() / s.len() as f64
    })
}

/// Mean and 95% interval of the samples `s` = (t, v) by batch means; None
/// when too short. The window is cut into (up to) 10 batches of equal
/// time, each batch mean the time average over its span (see
/// [`time_mean`]), so the mean of the batch means is the window's time
/// average whatever the spacing of the samples; at least 2 samples per
/// batch on average.
pub fn batch_means(s: &[(f64, f64)]) -> Option<Estimate> {
    let nb = BATCHES.min(s.len() / MIN_PER_BATCH);
    if nb < 3 {
        return None;
    }
    let (t0, t1) = (s[0].0, s[s.len() - 1].0);
    // No time spanned (or NaN times): no batches of equal time.
    if t1.partial_cmp(&t0) != Some(std::cmp::Ordering::Greater) {
        return None;
    }
    let edge = |k: usize| t0 + (t1 - t0) * k as f64 / nb as f64;
    let batches: Vec<f64> = (0..nb).map(|k| interval_mean(s, edge(k), edge(k + 1))).collect();
    let (m, ci95) = mean_ci(&batches);
    let var = batches.iter().map(|b| (b - m).powi(2)).sum::<f64>() / (nb - 1) as f64;
    let lag1 = if var > 0.0 {
        batches.windows(2).map(|w| (w[0] - m) * (w[1] - m)).sum::<f64>() / ((nb - 1) as f64 * var)
    } else {
        f64::NAN
    };
    Some(Estimate {
        mean: m,
        ci95,
        batches,
        samples: s.len(),
        lag1,
    })
}

/// Mean and 95% half-width of independent samples (Student t; NaN for
/// one sample).
pub(crate) fn mean_ci(x: &[f64]) -> (f64, f64) {
    let n = x.len();
    let m = x.iter().sum::<f64>() / n as f64;
    if n < 2 {
        return (m, f64::NAN);
    }
    let sd = (x.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt();
    let t = StudentsT::new(0.0, 1.0, (n - 1) as f64)
        .map(|d| d.inverse_cdf(0.975))
        .unwrap_or(f64::NAN);
    (m, t * sd / (n as f64).sqrt())
}

/// Welch's two-sided p-value for equal means of two sets of batch means.
pub fn welch_p(a: &Estimate, b: &Estimate) -> f64 {
    let (na, nb) = (a.batches.len() as f64, b.batches.len() as f64);
    let var = |e: &Estimate| {
        let n = e.batches.len() as f64;
        e.batches.iter().map(|x| (x - e.mean).powi(2)).sum::<f64>() / (n - 1.0)
    };
    let (va, vb) = (var(a) / na, var(b) / nb);
    let d = a.mean - b.mean;
    if va + vb == 0.0 {
        return if d == 0.0 { 1.0 } else { 0.0 };
    }
    let t = d.abs() / (va + vb).sqrt();
    let dof = (va + vb).powi(2) / (va * va / (na - 1.0) + vb * vb / (nb - 1.0));
    match StudentsT::new(0.0, 1.0, dof) {
        Ok(dist) => (2.0 * (1.0 - dist.cdf(t))).clamp(0.0, 1.0),
        Err(_) => f64::NAN,
    }
}

/// Holm's step-down adjustment of `p` (same order).
pub fn holm(p: &[f64]) -> Vec<f64> {
    let m = p.len();
    let mut idx: Vec<usize> = (0..m).collect();
    idx.sort_by(|&i, &j| p[i].total_cmp(&p[j]));
    let mut out = vec![0.0; m];
    let mut running: f64 = 0.0;
    for (rank, &i) in idx.iter().enumerate() {
        running = running.max(((m - rank) as f64 * p[i]).min(1.0));
        out[i] = running;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn holm_is_step_down_and_monotone() {
        // m = 4: sorted p 0.01, 0.02, 0.03, 0.5 → 0.04, 0.06, 0.06, 0.5.
        let h = holm(&[0.03, 0.5, 0.01, 0.02]);
        let want = [0.06, 0.5, 0.04, 0.06];
        for (x, y) in h.iter().zip(want) {
            assert!((x - y).abs() < 1e-15, "{h:?}");
        }
    }

    #[test]
    fn batch_means_of_a_constant_and_of_a_line() {
        let at = |v: Vec<f64>| -> Vec<(f64, f64)> { v.into_iter().enumerate().map(|(i, x)| (i as f64, x)).collect() };
        let e = batch_means(&at(vec![2.0; 41])).unwrap();
        assert_eq!((e.mean, e.ci95, e.batches.len()), (2.0, 0.0, 10));
        // v = t on 0..=40: ten batches of 4 time units, means 2, 6, ..., 38;
        // their sd is 4 sqrt(55/6) (4 × the sd of 0..9), t(9, 0.975) = 2.2622.
        let x: Vec<f64> = (0..=40).map(f64::from).collect();
        let e = batch_means(&at(x)).unwrap();
        assert!((e.mean - 20.0).abs() < 1e-12, "{}", e.mean);
        for (k, b) in e.batches.iter().enumerate() {
            assert!((b - (4.0 * k as f64 + 2.0)).abs() < 1e-12, "{:?}", e.batches);
        }
        let sd = 4.0 * (55.0f64 / 6.0).sqrt();
        assert!((e.ci95 - 2.262_157_163 * sd / 10f64.sqrt()).abs() < 1e-6, "{}", e.ci95);
        assert!(batch_means(&at(vec![1.0; 5])).is_none());
    }

    /// A signal v = t sampled ten times as densely over its second half as
    /// over its first (a Δt that falls along the run): the time average is
    /// the midpoint 5 exactly, where the mean of the rows is 7.01.
    #[test]
    fn time_averages_do_not_weight_the_densely_sampled_stretch() {
        let mut s: Vec<(f64, f64)> = (0..5).map(|i| (i as f64, i as f64)).collect();
        s.extend((0..=50).map(|i| (5.0 + 0.1 * i as f64, 5.0 + 0.1 * i as f64)));
        let rows = s.iter().map(|p| p.1).sum::<f64>() / s.len() as f64;
        assert!((rows - 7.0089).abs() < 1e-4, "{rows}");
        assert!((time_mean(&s).unwrap() - 5.0).abs() < 1e-12);
        assert!((batch_means(&s).unwrap().mean - 5.0).abs() < 1e-12);
        assert_eq!(time_mean(&[(3.0, 7.0)]), Some(7.0));
    }

    #[test]
    fn welch_matches_a_hand_computation() {
        // Batches a = 1..=5 (mean 3, s² 2.5), b = 3..=7 (mean 5, s² 2.5):
        // t = 2/√(2.5/5 + 2.5/5) = 2, dof 8, two-sided p = 0.080516.
        let est = |v: Vec<f64>| Estimate {
            mean: v.iter().sum::<f64>() / v.len() as f64,
            ci95: 0.0,
            samples: v.len(),
            lag1: 0.0,
            batches: v,
        };
        let p = welch_p(&est(vec![1.0, 2.0, 3.0, 4.0, 5.0]), &est(vec![3.0, 4.0, 5.0, 6.0, 7.0]));
        assert!((p - 0.080516).abs() < 1e-5, "{p}");
    }

    #[test]
    fn intervals_over_seeds() {
        // n = 4: s = √(5/3), t(3, 0.975) = 3.182446.
        let (m, ci) = mean_ci(&[1.0, 2.0, 3.0, 4.0]);
        assert_eq!(m, 2.5);
        assert!((ci - 3.182446 * (5.0f64 / 3.0).sqrt() / 2.0).abs() < 1e-5, "{ci}");
        assert!(mean_ci(&[1.0]).1.is_nan());
    }
}
