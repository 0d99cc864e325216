//! The paper's findings (CDF 2014 §3–4) measured on a run's `cit`
//! statistics: one row per finding, the measure, this run's value with its
//! 95% interval where the tables carry one, and whether it holds by the
//! stated criterion.

use std::path::Path;

use super::Table;
use crate::cit_names;

/// One finding: the paper's claim, the measure, the value, the verdict.
pub(crate) struct Finding {
    pub(crate) claim: &'static str,
    pub(crate) measure: String,
    pub(crate) value: String,
    pub(crate) holds: &'static str,
}

/// Count-weighted mean of column `v` over the rows where `keep(x)` (x the
/// bin centre in αp/⟨αp⟩), with the interval of the weighted sum of the
/// bins' 95% half-widths in quadrature (bins taken as independent).
fn weighted(t: &Table, v: &str, count: &str, ci: &str, keep: impl Fn(f64) -> bool) -> Option<(f64, f64)> {
    let (x, y, n, c) = (t.col("alpha_over_mean")?, t.col(v)?, t.col(count)?, t.col(ci)?);
    let (mut s, mut w, mut e) = (0.0, 0.0, 0.0);
    for k in 0..x.len() {
        if keep(x[k]) && y[k].is_finite() && n[k] > 0.0 {
            s += n[k] * y[k];
            w += n[k];
            if c[k].is_finite() {
                e += (n[k] * c[k]).powi(2);
            }
        }
    }
    (w > 0.0).then(|| (s / w, e.sqrt() / w))
}

/// Linear interpolation of (x, y) at `at` (None outside).
fn interp(x: &[f64], y: &[f64], at: f64) -> Option<f64> {
    let k = x.windows(2).position(|w| w[0] <= at && at <= w[1])?;
    let f = (at - x[k]) / (x[k + 1] - x[k]);
    Some(y[k] + f * (y[k + 1] - y[k]))
}

/// The (r, value) of `col` along `axis` of a two-point table, r > 0.
fn along(t: &Table, axis: usize, col: &str) -> Option<(Vec<f64>, Vec<f64>)> {
    let (a, r, v) = (t.col("axis")?, t.col("r")?, t.col(col)?);
    Some(
        (0..a.len())
            .filter(|&k| a[k] as usize == axis && r[k] > 0.0 && v[k].is_finite())
            .map(|k| (r[k], v[k]))
            .unzip(),
    )
}

fn pm(m: f64, ci: f64) -> String {
    if ci.is_finite() {
        format!("{m:.3} ± {ci:.3}")
    } else {
        format!("{m:.3}")
    }
}

fn verdict(b: Option<bool>) -> &'static str {
    match b {
        Some(true) => "yes",
        Some(false) => "no",
        None => "undecided",
    }
}

/// The findings from the tables in `stats` (gravity along `g_axis`); empty
/// without the `cit` summary.
pub(crate) fn findings(stats: &Path, g_axis: usize) -> Vec<Finding> {
    let read = |f: &str| Table::read(&stats.join(f)).ok();
    let Some(sum) = read(cit_names::SUMMARY) else {
        return Vec::new();
    };
    let mut out = Vec::new();
    let s = |k: &str| sum.first(&format!("{k}_mean"));
    let c = |k: &str| sum.first(&format!("{k}_ci95"));
    // §3.1: the αp PDF is close to log-normal, far from Poisson.
    let (kl, kp) = (
        (s("ks_lognormal"), c("ks_lognormal")),
        (s("ks_poisson"), c("ks_poisson")),
    );
    out.push(Finding {
        claim: "αp PDF log-normal, not Poisson (§3.1, Fig. 2b)",
        measure: "KS distance of the block counts to log-normal vs to Poisson".into(),
        value: format!("{} vs {}", pm(kl.0, kl.1), pm(kp.0, kp.1)),
        holds: verdict((kl.0.is_finite() && kp.0.is_finite()).then(|| kl.0 + kl.1.max(0.0) < kp.0 - kp.1.max(0.0))),
    });
    // §3.1 (Fig. 2a's description): the slip decreases with αp; §4 (the
    // conclusions): it is significantly greater than unity in dense regions.
    if let Some(slip) = read(cit_names::SLIP) {
        let w = |keep: &dyn Fn(f64) -> bool| weighted(&slip, "slip", "blocks", "slip_ci95", keep);
        if let (Some((dense, cd)), Some((dilute, cl))) = (w(&|x| x >= 3.0), w(&|x| x < 1.0)) {
            out.push(Finding {
                claim: "slip decreases with αp (§3.1, of Fig. 2a)",
                measure: "slip along gravity / (τp g) over blocks at αp ≥ 3⟨αp⟩ vs at αp < ⟨αp⟩".into(),
                value: format!("{} vs {}", pm(dense, cd), pm(dilute, cl)),
                holds: verdict(Some(dense + cd < dilute - cl)),
            });
            out.push(Finding {
                claim: "slip significantly > 1 in dense regions (§4)",
                measure: "slip along gravity / (τp g) over blocks at αp ≥ 3⟨αp⟩".into(),
                value: pm(dense, cd),
                holds: verdict(Some(dense - cd > 1.0)),
            });
        }
    }
    let kappa = s("kappa_p");
    if let (Some(lag), Some(eul)) = (read(cit_names::RDF), read(cit_names::RDF_FIELD)) {
        // §3.3: Lagrangian and Eulerian two-point statistics agree.
        for (axis, name) in [(g_axis, "streamwise"), ((g_axis + 1) % 3, "spanwise")] {
            let pair = |col: &str| -> Option<(f64, f64, f64)> {
                let (re, ve) = along(&eul, axis, col)?;
                let (rl, vl) = along(&lag, axis, col)?;
                let (r, e) = (*re.first()?, *ve.first()?);
                Some((r, interp(&rl, &vl, r)?, e))
            };
            if let (Some((r, gl, ge)), Some((_, rl, re))) = (pair("g0"), pair("R")) {
                let worst = ((gl - ge) / gl).abs().max(((rl - re) / rl).abs());
                out.push(Finding {
                    claim: "Lagrangian = Eulerian two-point statistics (§3.3, Fig. 3)",
                    measure: format!(
                        "{name}, at the Eulerian lattice's first lag r: g0 Lagrangian vs Eulerian; R Lagrangian vs Eulerian (criterion: within 10%)"
                    ),
                    value: format!("{gl:.3} vs {ge:.3}; {rl:.4} vs {re:.4} (r = {r:.3})"),
                    holds: verdict(Some(worst < 0.1)),
                });
            }
        }
        // §3.3: R(r → 0) < κp, a finite granular temperature.
        for (axis, name) in [(g_axis, "streamwise"), ((g_axis + 1) % 3, "spanwise")] {
            if let Some((r, v)) = along(&lag, axis, "R") {
                if let (Some(r0), Some(v0), true) = (r.first(), v.first(), kappa.is_finite()) {
                    out.push(Finding {
                        claim: "R(r → 0) < κp: a finite granular temperature (§3.3)",
                        measure: format!("Lagrangian R at its smallest separation r, {name}, over κp (blocks)"),
                        value: format!("{:.3} (r = {r0:.3})", v0 / kappa),
                        holds: verdict(Some(*v0 < kappa)),
                    });
                }
            }
        }
    }
    if let Some(th) = read(cit_names::ADAPTIVE_THETA) {
        let w = |col: &str, ci: &str, keep: &dyn Fn(f64) -> bool| weighted(&th, col, "particles_eq33", ci, keep);
        // §3.4: Θ negligible within clusters.
        if let (Some((dense, cd)), Some((dilute, cl))) = (
            w("theta_eq33", "theta_eq33_ci95", &|x| x >= 3.0),
            w("theta_eq33", "theta_eq33_ci95", &|x| x < 1.0),
        ) {
            out.push(Finding {
                claim: "Θ negligible within clusters (§3.4, Fig. 4a)",
                measure: "Θ (eq. 3.3) at αp ≥ 3⟨αp⟩ over Θ at αp < ⟨αp⟩ (criterion: below 0.5)".into(),
                value: format!("{:.2} ({} over {})", dense / dilute, pm(dense, cd), pm(dilute, cl)),
                holds: verdict(Some(dense / dilute < 0.5)),
            });
        }
        // §3.4: Θ largest where the filtered particle velocity compresses.
        if let (Some((cm, cc)), Some((em, ec))) = (
            w("theta_eq33_compressing", "theta_eq33_compressing_ci95", &|_| true),
            w("theta_eq33_expanding", "theta_eq33_expanding_ci95", &|_| true),
        ) {
            out.push(Finding {
                claim: "Θ largest where ∇·ũp < 0, upstream of clusters (§3.4, Fig. 4)",
                measure: "Θ (eq. 3.3) where ∇·ũp < 0 vs where ∇·ũp > 0 (all αp)".into(),
                value: format!("{} vs {} (ratio {:.2})", pm(cm, cc), pm(em, ec), cm / em),
                holds: verdict(Some(cm - cc > em + ec)),
            });
        }
    }
    // §3.2: the split of κp (the paper gives no values; for the record).
    let (k, t) = (s("k_p_eq32_particles"), s("theta_p_eq33_particles"));
    if k.is_finite() && t.is_finite() {
        out.push(Finding {
            claim: "κp = kp + (3/2)⟨Θ⟩p, kp and ⟨Θ⟩p (§3.2; no values given)",
            measure: "kp (eq. 3.2); ⟨Θ⟩p (eq. 3.3) at the particles; (3/2)⟨Θ⟩p/κp".into(),
            value: format!(
                "{}; {}; {:.2}",
                pm(k, c("k_p_eq32_particles")),
                pm(t, c("theta_p_eq33_particles")),
                1.5 * t / s("kappa_p_particles")
            ),
            holds: "—",
        });
    }
    out
}

/// The findings as a markdown table.
pub(crate) fn markdown(f: &[Finding], window: &str) -> String {
    let mut m = format!(
        "# The paper's findings on this run\n\n{window}\n\n| finding (CDF 2014) | measure | this run (95% interval) | holds |\n|---|---|---|---|\n"
    );
    for x in f {
        m.push_str(&format!(
            "| {} | {} | {} | {} |\n",
            x.claim, x.measure, x.value, x.holds
        ));
    }
    m
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn findings_follow_from_the_tables_by_their_stated_criteria() {
        // A summary, a slip table (two dense bins, two dilute), a Θ table:
        // the weighted means and their quadrature intervals by hand.
        let dir = tempfile::tempdir().unwrap();
        let put = |f: &str, text: &str| std::fs::write(dir.path().join(f), text).unwrap();
        put(
            cit_names::SUMMARY,
            "ks_lognormal_mean,ks_lognormal_ci95,ks_poisson_mean,ks_poisson_ci95,kappa_p_mean\n0.05,0.01,0.2,0.03,0.15\n",
        );
        put(
            cit_names::SLIP,
            "alpha_over_mean,slip,blocks,slip_ci95\n0.25,1.3,100,0.1\n0.75,1.1,300,0.1\n3.25,0.8,30,0.2\n3.75,0.6,10,0.2\n",
        );
        put(
            cit_names::ADAPTIVE_THETA,
            "alpha_over_mean,theta_eq33,theta_eq33_compressing,theta_eq33_expanding,particles_eq33,theta_eq33_ci95,theta_eq33_compressing_ci95,theta_eq33_expanding_ci95\n0.5,0.02,0.03,0.01,100,0.001,0.001,0.001\n3.5,0.005,0.006,0.004,100,0.001,0.001,0.001\n",
        );
        let f = findings(dir.path(), 0);
        let get = |claim: &str| {
            f.iter()
                .find(|x| x.claim.starts_with(claim))
                .unwrap_or_else(|| panic!("{claim}"))
        };
        assert_eq!(get("αp PDF").holds, "yes");
        // Dense: (30·0.8 + 10·0.6)/40 = 0.75 ± √((30·0.2)² + (10·0.2)²)/40 = 0.158;
        // dilute: (100·1.3 + 300·1.1)/400 = 1.15 ± √(10² + 30²)/400 = 0.079.
        let s = get("slip decreases");
        assert_eq!(s.value, "0.750 ± 0.158 vs 1.150 ± 0.079");
        assert_eq!(s.holds, "yes");
        assert_eq!(get("slip significantly").holds, "no");
        // Θ: 0.005/0.02 = 0.25 < 0.5; compressing 0.018 ± 0.0007 against
        // expanding 0.007 ± 0.0007.
        assert!(
            get("Θ negligible").value.starts_with("0.25 "),
            "{}",
            get("Θ negligible").value
        );
        assert_eq!(get("Θ negligible").holds, "yes");
        assert_eq!(get("Θ largest").holds, "yes");
    }
}
