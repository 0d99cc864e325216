//! The report's verdicts in words: the statistics window's stationarity
//! and the adaptive filter's energy split by estimator.

use super::Table;

/// Whether the window [`from`, `until`] of the monitors (`t`, the columns
/// `cols` named `names`) is stationary, in a sentence (the tests of
/// `stats::stationarity_test`).
pub(super) fn window(t: &[f64], names: &[String], cols: &[Option<Vec<f64>>], from: f64, until: f64) -> String {
    let quantities: Vec<(&str, Vec<(f64, f64)>)> = names
        .iter()
        .zip(cols)
        .map(|(n, c)| {
            let v = c.clone().unwrap_or_default();
            (
                n.as_str(),
                crate::stats::window(t, &v, from)
                    .into_iter()
                    .filter(|x| x.0 <= until)
                    .collect(),
            )
        })
        .collect();
    match crate::stats::stationarity_test(&quantities, from, until) {
        None => "too short to test its stationarity (a tenth of it holds fewer than 3 monitor rows)".into(),
        Some(h) => {
            let mut failed = Vec::new();
            for q in &h {
                let ([a, b], [c, d]) = (q.start, q.halves);
                if q.p[0] < 0.05 {
                    failed.push(format!(
                            "{}: its first tenth {:.4e} +- {:.1e} against its last half {:.4e} +- {:.1e} (start-up left in, Holm p {:.1e})",
                            q.name, a.mean, 2.0 * a.se, b.mean, 2.0 * b.se, q.p[0]
                        ));
                }
                if q.p[1] < 0.05 {
                    failed.push(format!(
                        "{}: its halves {:.4e} +- {:.1e} and {:.4e} +- {:.1e} (a drift, Holm p {:.1e})",
                        q.name,
                        c.mean,
                        2.0 * c.se,
                        d.mean,
                        2.0 * d.se,
                        q.p[1]
                    ));
                }
            }
            let widest = h.iter().max_by(|a, b| a.relative().total_cmp(&b.relative()));
            let how = format!(
                    "first tenth against last half, and half against half, of {} monitored quantities; standard errors from the window's own fluctuation and autocorrelation; Holm, family-wise 5%",
                    h.len()
                );
            if failed.is_empty() {
                format!(
                    "stationary in this window ({how}; largest difference of the halves {})",
                    widest.map_or("none".into(), |q| format!("{:.1}% in {}", 100.0 * q.relative(), q.name))
                )
            } else {
                format!("NOT stationary in this window: {} ({how})", failed.join("; "))
            }
        }
    }
}

/// The adaptive filter's energy split by estimator from `cit_summary`
/// (empty without adaptive samples): kp, ⟨Θ⟩p and the residual of
/// κp = kp + (3/2)⟨Θ⟩p relative to κp, at the particles and on the lattice.
pub(super) fn adaptive_split(s: &Table) -> String {
    let kappa = s.first("kappa_p_particles_mean");
    if !kappa.is_finite() || s.first("k_p_eq32_particles_mean").is_nan() {
        return String::new();
    }
    let mut h = String::from(
        "<h2>The energy split by estimator (adaptive filter, eq. 3.4)</h2><p>kappa_p (eq. 3.1) over the evaluated particles = ",
    );
    h.push_str(&format!(
        "{kappa:.4e} +- {:.2e}. eq33: the paper's Theta (eq. 3.3) with u_p filtered by eq. 2.5 (k_p by eq. 3.2); local: the variance about the filtered velocity at x, which closes the split; fit: the kernel-weighted linear fit's unbiased residual.</p><table border=1><tr><th>estimator<th>where<th>k_p<th>+-<th>&lt;Theta&gt;_p<th>+-<th>(kappa_p - k_p - 3/2 &lt;Theta&gt;_p) / kappa_p</tr>\n",
        s.first("kappa_p_particles_ci95")
    ));
    for place in ["particles", "lattice"] {
        for (est, k) in [("eq33", "eq32"), ("local", "eq32"), ("fit", "fit")] {
            let kp = s.first(&format!("k_p_{k}_{place}_mean"));
            let th = s.first(&format!("theta_p_{est}_{place}_mean"));
            h.push_str(&format!(
                "<tr><td>{est}<td>{place}<td>{kp:.4e}<td>{:.2e}<td>{th:.4e}<td>{:.2e}<td>{:+.3}</tr>\n",
                s.first(&format!("k_p_{k}_{place}_ci95")),
                s.first(&format!("theta_p_{est}_{place}_ci95")),
                (kappa - kp - 1.5 * th) / kappa
            ));
        }
    }
    h.push_str("</table>\n");
    h
}
