//! The statistics the tools share: the median of repeated timings, the
//! mean with its 95% Student-t interval, the method of batch means,
//! Welch's test and Holm's step-down correction (`study`, `compare`,
//! `bench`).

use statrs::distribution::{ContinuousCDF, Normal, StudentsT};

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

/// A stretch of a window: its time average and the standard error of
/// that average.
#[derive(Debug, Clone, Copy)]
pub struct Stretch {
    /// The time average.
    pub mean: f64,
    /// Its standard error (see [`stationarity_test`]).
    pub se: f64,
}

/// One quantity's stationarity over a window (see [`stationarity_test`]).
#[derive(Debug, Clone)]
pub struct Stationary {
    /// The quantity.
    pub name: String,
    /// The first tenth of the window and its last half (the start-up test).
    pub start: [Stretch; 2],
    /// The window's two halves (the drift test).
    pub halves: [Stretch; 2],
    /// Holm-adjusted p of the two tests (start, halves).
    pub p: [f64; 2],
    /// The statistical inefficiency g of the rows (1: uncorrelated).
    pub inefficiency: f64,
}

impl Stationary {
    /// The difference of the halves relative to the larger mean.
    pub fn relative(&self) -> f64 {
        let [a, b] = self.halves;
        (b.mean - a.mean).abs() / a.mean.abs().max(b.mean.abs())
    }
}

/// The statistical inefficiency g = 1 + 2 Σ ρ_k (1 − k/n) of a series of
/// rows, the sum stopped at the first ρ_k ≤ 0 (Chodera, J. Chem. Theory
/// Comput. 2016): the variance of its mean is g times that of n
/// independent rows.
pub fn inefficiency(v: &[f64]) -> f64 {
    let n = v.len();
    if n < 3 {
        return 1.0;
    }
    let m = v.iter().sum::<f64>() / n as f64;
    let d: Vec<f64> = v.iter().map(|x| x - m).collect();
    let c0 = d.iter().map(|x| x * x).sum::<f64>() / n as f64;
    if c0 <= 0.0 {
        return 1.0;
    }
    let mut g = 1.0;
    for k in 1..n - 1 {
        let c = d[..n - k].iter().zip(&d[k..]).map(|(a, b)| a * b).sum::<f64>() / ((n - k) as f64 * c0);
        if c <= 0.0 {
            break;
        }
        g += 2.0 * c * (1.0 - k as f64 / n as f64);
    }
    g.max(1.0)
}

/// Stationarity of the quantities (name, rows (t, v)) over [`from`,
/// `until`], two tests per quantity: the first tenth of the window against
/// its last half (Geweke's diagnostic: a start-up transient left in the
/// window) and its first half against its second (a drift). Each stretch's
/// time average has the standard error s √(g / n) of its n rows, with s
/// and the statistical inefficiency g of the rows' fluctuation about the
/// window's least-squares line — common to every stretch under the
/// hypothesis tested, that the window is stationary, and estimated far
/// better from all of it than from a tenth; about the line, so that a
/// trend does not pass for a slow fluctuation. Two-sided normal
/// p-values, Holm-adjusted over all the tests; the window is stationary
/// when none rejects at family-wise 5%. Identically zero quantities are
/// left out. None when a tenth of the window holds fewer than 3 rows.
pub fn stationarity_test(quantities: &[(&str, Vec<(f64, f64)>)], from: f64, until: f64) -> Option<Vec<Stationary>> {
    let span = until - from;
    let mut out = Vec::new();
    let mut p = Vec::new();
    for (name, s) in quantities {
        let s: Vec<(f64, f64)> = s.iter().copied().filter(|x| x.0 >= from && x.0 <= until).collect();
        if s.iter().all(|x| x.1 == 0.0) {
            continue;
        }
        // The fluctuation about the window's least-squares line: a trend
        // would otherwise pass for a slow fluctuation and hide itself.
        let n = s.len() as f64;
        let (tm, vm) = (
            s.iter().map(|x| x.0).sum::<f64>() / n,
            s.iter().map(|x| x.1).sum::<f64>() / n,
        );
        let stt: f64 = s.iter().map(|x| (x.0 - tm).powi(2)).sum();
        let slope = if stt > 0.0 {
            s.iter().map(|x| (x.0 - tm) * (x.1 - vm)).sum::<f64>() / stt
        } else {
            0.0
        };
        let v: Vec<f64> = s.iter().map(|x| x.1 - vm - slope * (x.0 - tm)).collect();
        let sd = (v.iter().map(|x| x * x).sum::<f64>() / (n - 2.0).max(1.0)).sqrt();
        let g = inefficiency(&v);
        let stretch = |a: f64, b: f64| -> Option<Stretch> {
            let part: Vec<(f64, f64)> = s.iter().copied().filter(|x| x.0 >= a && x.0 <= b).collect();
            (part.len() >= 3).then(|| Stretch {
                mean: time_mean(&part).unwrap_or(f64::NAN),
                se: sd * (g / part.len() as f64).sqrt(),
            })
        };
        let start = [stretch(from, from + 0.1 * span)?, stretch(from + 0.5 * span, until)?];
        let halves = [stretch(from, from + 0.5 * span)?, stretch(from + 0.5 * span, until)?];
        let pz = |[a, b]: [Stretch; 2]| {
            let z = (b.mean - a.mean).abs() / (a.se * a.se + b.se * b.se).sqrt();
            if z.is_finite() {
                2.0 * (1.0 - normal_cdf(z))
            } else if b.mean == a.mean {
                1.0
            } else {
                0.0
            }
        };
        p.extend([pz(start), pz(halves)]);
        out.push(Stationary {
            name: name.to_string(),
            start,
            halves,
            p: [f64::NAN; 2],
            inefficiency: g,
        });
    }
    let adjusted = holm(&p);
    for (k, q) in out.iter_mut().enumerate() {
        q.p = [adjusted[2 * k], adjusted[2 * k + 1]];
    }
    Some(out)
}

/// The standard normal CDF.
fn normal_cdf(z: f64) -> f64 {
    Normal::new(0.0, 1.0).map_or(f64::NAN, |d| d.cdf(z))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_stationarity_test_tells_a_fluctuating_steady_signal_from_a_trend_and_a_transient() {
        // An AR(1) signal of correlation time 2 (rows every 0.1) about 1,
        // sd 0.1: g = (1 + φ)/(1 − φ) ≈ 40, so a half's mean is uncertain
        // by ±0.016 and a tenth's by ±0.033 (one sd); it passes. Added to
        // it, a ramp of 0.3 over the window (halves 0.15 apart) or a
        // start-up transient −e^(−t/10) (first tenth 0.32 low) fail.
        let mut rng = 12345u64;
        let mut gauss = || {
            let mut u = || {
                rng ^= rng << 13;
                rng ^= rng >> 7;
                rng ^= rng << 17;
                (rng >> 11) as f64 / (1u64 << 53) as f64
            };
            let (a, b) = (u().max(1e-300), u());
            (-2.0 * a.ln()).sqrt() * (2.0 * std::f64::consts::PI * b).cos()
        };
        let (dt, tau): (f64, f64) = (0.1, 2.0);
        let phi = (-dt / tau).exp();
        let mut x = 0.0;
        let steady: Vec<(f64, f64)> = (0..=3000)
            .map(|k| {
                x = phi * x + 0.1 * (1.0 - phi * phi).sqrt() * gauss();
                (k as f64 * dt, 1.0 + x)
            })
            .collect();
        let with = |f: &dyn Fn(f64) -> f64| -> Vec<(f64, f64)> { steady.iter().map(|&(t, v)| (t, v + f(t))).collect() };
        let ramp = with(&|t| 0.3 * t / 300.0);
        let transient = with(&|t| -(-t / 10.0).exp());
        let zero: Vec<(f64, f64)> = steady.iter().map(|&(t, _)| (t, 0.0)).collect();
        let v = stationarity_test(&[("steady", steady.clone()), ("zero", zero)], 0.0, 300.0).unwrap();
        assert_eq!(v.len(), 1, "the zero signal is left out");
        let want_g = (1.0 + phi) / (1.0 - phi);
        assert!(
            (v[0].inefficiency / want_g - 1.0).abs() < 0.3,
            "g {} vs {want_g}",
            v[0].inefficiency
        );
        assert!(v[0].p.iter().all(|p| *p > 0.05), "steady: {:?}", v[0].p);
        let v = stationarity_test(&[("ramp", ramp), ("transient", transient)], 0.0, 300.0).unwrap();
        assert!(v[0].p[1] < 0.05, "ramp: {:?}", v[0].p);
        assert!((v[0].relative() - 0.15 / 1.225).abs() < 0.05, "{}", v[0].relative());
        assert!(v[1].p[0] < 0.05, "transient: {:?}", v[1].p);
        assert!(stationarity_test(&[("short", vec![(0.0, 1.0), (1.0, 2.0)])], 0.0, 1.0).is_none());
    }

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
