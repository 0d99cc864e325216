//! Stationarity detection of a run's monitors (the `stationary` and
//! `stationarity_drift` columns).

use crate::sim::Simulation;

/// Stationarity detection: the windowed means of Var[αp], the fluid
/// kinetic energy (the fluid solver's `ke` monitor), the mean particle
/// velocity and the mean pressure gradient along gravity. Over the last
/// `window` of time, the means of its two halves must differ by less than
/// `tolerance` relative to their size, for every quantity that is not
/// identically zero; the run is stationary from the first row where that
/// holds (and stays stationary while it keeps holding).
#[derive(Debug, Clone)]
pub struct Stationarity {
    window: f64,
    tolerance: f64,
    pub(super) rows: std::collections::VecDeque<(f64, [f64; 4])>,
    /// Start of the current stationary stretch (the end of the first
    /// window that passed), if stationary now.
    pub since: Option<f64>,
}

impl Stationarity {
    /// A detector over `window` with relative `tolerance`.
    pub fn new(window: f64, tolerance: f64) -> Stationarity {
        Stationarity {
            window,
            tolerance,
            rows: Default::default(),
            since: None,
        }
    }

    /// Add the current state; returns the largest drift (NaN until the
    /// window has filled) and whether the run is stationary.
    pub(super) fn update(&mut self, sim: &Simulation, var_alpha: f64, up_mean: [f64; 3]) -> (f64, bool) {
        let g = sim.case.gravity_direction;
        let along = |v: [f64; 3]| v[0] * g[0] + v[1] * g[1] + v[2] * g[2];
        let ke = sim
            .fluid_monitor_names
            .iter()
            .position(|n| n == "ke")
            .map_or(0.0, |k| sim.fluid_monitors.get(k).copied().unwrap_or(0.0));
        self.push(
            sim.clock.time,
            [var_alpha, ke, along(up_mean), along(sim.coupling.g_mean)],
        )
    }

    /// Add a row of the four monitored quantities at time `t` (non-finite
    /// values count as zero); returns the largest drift (NaN until the
    /// window has filled) and whether the run is stationary.
    pub fn push(&mut self, t: f64, q: [f64; 4]) -> (f64, bool) {
        let q = q.map(|v| if v.is_finite() { v } else { 0.0 });
        self.rows.push_back((t, q));
        // Keep one row at or before t − window, so that the rows span the
        // whole window once there are enough (times are sums of Δt:
        // compared within a rounding error).
        let eps = 1e-9 * self.window;
        while self.rows.len() >= 2 && self.rows[1].0 <= t - self.window + eps {
            self.rows.pop_front();
        }
        let t0 = self.rows.front().map_or(t, |r| r.0);
        if t - t0 < self.window - eps || self.rows.len() < 4 {
            self.since = None;
            return (f64::NAN, false);
        }
        let mid = t - 0.5 * self.window;
        let mut drift = 0.0f64;
        for k in 0..4 {
            let (mut s1, mut n1, mut s2, mut n2) = (0.0, 0.0f64, 0.0, 0.0f64);
            for (tt, v) in &self.rows {
                if *tt < mid - eps {
                    s1 += v[k];
                    n1 += 1.0;
                } else {
                    s2 += v[k];
                    n2 += 1.0;
                }
            }
            let (m1, m2) = (s1 / n1.max(1.0), s2 / n2.max(1.0));
            let size = m1.abs().max(m2.abs());
            if size > 0.0 {
                drift = drift.max((m2 - m1).abs() / size);
            }
        }
        let stationary = drift < self.tolerance;
        if !stationary {
            self.since = None;
        } else if self.since.is_none() {
            self.since = Some(t);
        }
        (drift, stationary)
    }
}

#[cfg(test)]
mod tests {
    use super::Stationarity;

    /// Rows at irregular times (as with an adaptive Δt) that never fall
    /// exactly on the window's start: a constant signal is declared
    /// stationary once the rows span the window, a linear ramp of slope
    /// s never is when its halves differ by more than the tolerance.
    #[test]
    fn irregular_rows_fill_the_window() {
        let mut st = Stationarity::new(10.0, 0.05);
        let mut t = 0.0;
        let mut first = None;
        for k in 0..400 {
            t += 0.1 + 0.037 * ((k * 7919) % 13) as f64 / 13.0;
            let (_, s) = st.push(t, [2.0, 1.0, -1.2, 0.0]);
            if s && first.is_none() {
                first = Some(t);
            }
        }
        let first = first.expect("a constant signal is stationary");
        assert!((10.0..10.2).contains(&first), "stationary from {first}");
        // A ramp 1 + 0.1 t: halves 5 apart in time differ by 0.5, relative
        // to ~1 + 0.1 t: above 5% until t ≈ 90 − 10.
        let mut st = Stationarity::new(10.0, 0.05);
        let mut t = 0.0;
        let mut since = None;
        while t < 200.0 {
            t += 0.13;
            st.push(t, [1.0 + 0.1 * t, 0.0, 0.0, 0.0]);
            since = since.or(st.since);
        }
        // Drift = 0.5/(1 + 0.1 (t − 2.5)) < 0.05 from t ≈ 92.5.
        let s = since.expect("the ramp flattens relatively");
        assert!((91.0..94.5).contains(&s), "since {s}");
    }
}
