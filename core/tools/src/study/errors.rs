//! A variant's error: against an analytic answer, or against the
//! reference variant's runs paired by seed (mean and 95% interval).

use anyhow::{anyhow, bail, Result};

use super::Metric;
use crate::rundir::RunData;
use crate::stats::mean_ci;

fn last_finite(v: &[f64]) -> Option<(usize, f64)> {
    v.iter()
        .enumerate()
        .rev()
        .find(|(_, x)| x.is_finite())
        .map(|(i, x)| (i, *x))
}

/// The time average of a monitor column over t ≥ `from`
/// ([`crate::stats::time_mean`]: monitor rows come every so many steps, so
/// with a Δt that changes along the run a plain mean of the rows would
/// weight the stretches of short steps more).
fn window_mean(r: &RunData, column: &str, from: f64) -> Result<f64> {
    let t = r.col("time")?;
    let v = r.col(column)?;
    crate::stats::time_mean(&crate::stats::window(&t, &v, from)).ok_or_else(|| {
        anyhow!(
            "{}: no finite '{column}' at t >= {from}",
            r.dir.join("monitor.csv").display()
        )
    })
}

/// The analytic error of a run, or None for reference-based metrics.
fn analytic_error(metric: &Metric, r: &RunData) -> Result<Option<f64>> {
    Ok(Some(match metric {
        Metric::Settling => {
            let g = r.derived_vec("gravity_direction")?;
            let vt = r.derived_f("terminal_velocity")?;
            let tau = r.derived_f("tau_p")?;
            let t = r.col("time")?;
            let u: Vec<Vec<f64>> = ["up_mean_x", "up_mean_y", "up_mean_z"]
                .iter()
                .map(|c| r.col(c))
                .collect::<Result<_>>()?;
            let along = |i: usize| (0..3).map(|c| u[c][i] * g[c]).sum::<f64>();
            let v0 = along(0);
            (0..t.len())
                .map(|i| (along(i) - vt - (v0 - vt) * (-t[i] / tau).exp()).abs() / vt.abs())
                .fold(0.0, f64::max)
        }
        Metric::TaylorGreen => {
            let t = r.col("time")?;
            let ke = r.col("fluid_ke")?;
            let i1 = ke
                .iter()
                .position(|x| x.is_finite())
                .ok_or_else(|| anyhow!("{}: no fluid_ke", r.dir.display()))?;
            let (i2, ke2) = last_finite(&ke).expect("a finite value exists");
            let nu = r.derived_f("nu")?;
            let l = r.derived_vec("domain")?;
            let k2 = (2.0 * std::f64::consts::PI / l[0]).powi(2) + (2.0 * std::f64::consts::PI / l[1]).powi(2);
            let exact = (-2.0 * nu * k2 * (t[i2] - t[i1])).exp();
            (ke2 / ke[i1] / exact - 1.0).abs()
        }
        Metric::KeRatio { expected } => {
            let ke = r.col("ke_p")?;
            let (_, end) = last_finite(&ke).ok_or_else(|| anyhow!("{}: no ke_p", r.dir.display()))?;
            if ke[0].is_nan() || ke[0] <= 0.0 {
                bail!(
                    "{}: ke_p(0) = {}: the particles must move at t = 0",
                    r.dir.display(),
                    ke[0]
                );
            }
            (end / ke[0] - expected).abs() / expected
        }
        Metric::Monitor {
            column,
            from,
            expected: Some(x),
            ..
        } => (window_mean(r, column, *from)? - x).abs() / x.abs(),
        Metric::Field { .. } | Metric::Particles { .. } | Metric::Monitor { .. } => return Ok(None),
    }))
}

fn relative_error(metric: &Metric, r: &RunData, reference: &RunData) -> Result<f64> {
    match metric {
        Metric::Field { field, .. } => {
            let a = r.last_field(field)?;
            let b = reference.last_field(field)?;
            if a.len() != b.len() {
                bail!(
                    "field '{field}': {} has {} values, the reference {} has {}: a field metric needs the same mesh",
                    r.dir.display(),
                    a.len(),
                    reference.dir.display(),
                    b.len()
                );
            }
            let mean = b.iter().sum::<f64>() / b.len() as f64;
            let num: f64 = a.iter().zip(&b).map(|(x, y)| (x - y).powi(2)).sum();
            let den: f64 = b.iter().map(|y| (y - mean).powi(2)).sum();
            if den.is_nan() || den <= 0.0 {
                bail!(
                    "field '{field}' of the reference {} is uniform",
                    reference.dir.display()
                );
            }
            Ok((num / den).sqrt())
        }
        Metric::Particles { .. } => {
            let ((ta, a), (tb, b)) = (r.last_velocities()?, reference.last_velocities()?);
            if (ta - tb).abs() > 1e-9 * ta.abs().max(tb.abs()) {
                bail!(
                    "the last particle snapshots of {} (t = {ta}) and the reference {} (t = {tb}) are not at the same time: a particles metric compares runs that end together",
                    r.dir.display(),
                    reference.dir.display()
                );
            }
            let (mut num, mut den) = (0.0, 0.0);
            for (id, u) in &a {
                let Some(v) = b.get(id) else {
                    bail!(
                        "particle id {id} of {} is not in the reference {}: a particles metric needs the same particles",
                        r.dir.display(),
                        reference.dir.display()
                    );
                };
                num += (0..3).map(|c| (u[c] - v[c]).powi(2)).sum::<f64>();
                den += (0..3).map(|c| v[c] * v[c]).sum::<f64>();
            }
            if a.len() != b.len() || den.is_nan() || den <= 0.0 {
                bail!(
                    "the last particle snapshots of {} and the reference {} hold {} and {} particles (or the reference's are at rest)",
                    r.dir.display(),
                    reference.dir.display(),
                    a.len(),
                    b.len()
                );
            }
            Ok((num / den).sqrt())
        }
        Metric::Monitor { column, from, .. } => {
            let a = window_mean(r, column, *from)?;
            let b = window_mean(reference, column, *from)?;
            Ok((a - b).abs() / b.abs())
        }
        _ => unreachable!("analytic metrics have no reference"),
    }
}

/// A variant's error over its seeds' runs, and the 95% half-width: the
/// mean of the per-seed analytic errors, or against the reference's runs
/// of the same seeds — the mean of the paired field errors, or for a
/// monitor the mean paired difference relative to the reference's mean.
/// None when the metric needs a reference and none is given.
pub(super) fn errors(metric: &Metric, runs: &[RunData], reference: Option<&[RunData]>) -> Result<Option<(f64, f64)>> {
    if let Some(e) = runs
        .iter()
        .map(|r| analytic_error(metric, r))
        .collect::<Result<Option<Vec<f64>>>>()?
    {
        return Ok(Some(mean_ci(&e)));
    }
    let Some(refs) = reference else {
        return Ok(None);
    };
    Ok(Some(match metric {
        Metric::Monitor { column, from, .. } => {
            let mut d = Vec::new();
            let mut r = Vec::new();
            for (a, b) in runs.iter().zip(refs) {
                let (x, y) = (window_mean(a, column, *from)?, window_mean(b, column, *from)?);
                d.push(x - y);
                r.push(y);
            }
            let (md, ci) = mean_ci(&d);
            let mr = (r.iter().sum::<f64>() / r.len() as f64).abs();
            (md.abs() / mr, ci / mr)
        }
        _ => {
            let e: Vec<f64> = runs
                .iter()
                .zip(refs)
                .map(|(a, b)| relative_error(metric, a, b))
                .collect::<Result<_>>()?;
            mean_ci(&e)
        }
    }))
}
