//! Cluster-induced turbulence, smoke scale (cases/cit-smoke.toml, issue 5):
//! from uniformly random particles, clusters form — the filtered αp's
//! variance grows at least threefold, and the block αp PDF ends closer
//! (Kolmogorov–Smirnov) to its log-normal reference than to Poisson.

use mesoflow_suite::{cli, column, TempCase};

#[test]
fn cit_smoke_clusters() {
    // The README's main job, to t = 10 τp (about a minute on 2 cores).
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/cases/cit-smoke.toml"))
        .unwrap()
        .replace("end = 40.0", "end = 10.0")
        .replace("statistics_start = 10.0", "statistics_start = 0.0")
        .replace("fields_every = 500", "fields_every = 0");
    let c = TempCase::new(&text);
    c.run(2).expect("run");
    let var = column(&c.out(), "alpha_p_var");
    let (v0, v1) = (var[0], var[var.len() - 1]);
    let up = column(&c.out(), "up_mean_x");
    eprintln!(
        "cit-smoke: Var[alpha_p] {v0:.3e} -> {v1:.3e} ({:.2}x), <u_p,x> = {:.3}",
        v1 / v0,
        up[up.len() - 1]
    );
    assert!(v1 > 3.0 * v0, "Var[alpha_p] grew only {:.2}x", v1 / v0);
    let rows = std::fs::read_to_string(c.out().join("stats/cit_samples.csv")).unwrap();
    let mut lines = rows.lines();
    let head: Vec<&str> = lines.next().unwrap().split(',').collect();
    let last: Vec<f64> = lines.last().unwrap().split(',').map(|v| v.parse().unwrap()).collect();
    let get = |name: &str| last[head.iter().position(|h| *h == name).unwrap()];
    let (ks_p, ks_l) = (get("ks_poisson"), get("ks_lognormal"));
    eprintln!(
        "cit-smoke: at t = {:.2}: KS to Poisson {ks_p:.4}, to log-normal {ks_l:.4}",
        get("time")
    );
    assert!(ks_l < ks_p, "KS log-normal {ks_l} vs Poisson {ks_p}");

    // The adaptive filter's energy split by estimator, printed for the
    // record: every kp and ⟨Θ⟩p positive and kp below κp (each estimator
    // splits κp into a correlated and an uncorrelated part; how well the
    // parts add up is cases/README.md's "The energy split is not a closure").
    let ad = std::fs::read_to_string(c.out().join("stats/cit_adaptive.csv")).unwrap();
    let mut lines = ad.lines();
    let head: Vec<&str> = lines.next().unwrap().split(',').collect();
    let last: Vec<f64> = lines.last().unwrap().split(',').map(|v| v.parse().unwrap()).collect();
    let get = |name: &str| {
        last[head
            .iter()
            .position(|h| *h == name)
            .unwrap_or_else(|| panic!("no column {name}"))]
    };
    let kappa = get("kappa_p_particles");
    for place in ["particles", "lattice"] {
        for (k, theta) in [("eq32", "eq33"), ("eq32", "local"), ("fit", "fit")] {
            let (kp, th) = (
                get(&format!("k_p_{k}_{place}")),
                get(&format!("theta_p_{theta}_{place}")),
            );
            eprintln!(
                "cit-smoke: adaptive filter at t = {:.2}, {theta} at the {place}: kappa_p {kappa:.3e} k_p {kp:.3e} Theta {th:.3e}, residual {:+.3}",
                get("time"),
                (kappa - kp - 1.5 * th) / kappa
            );
            assert!(kp > 0.0 && th > 0.0 && kp < kappa, "{theta} {place}: {kp} {th} {kappa}");
        }
    }

    // Its report: every figure a PNG, linked from the page.
    let out = cli(&["report", c.out().to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let page = std::fs::read_to_string(c.out().join("report/index.html")).unwrap();
    for f in [
        "monitors.png",
        "fig1_slice.png",
        "fig2a_slip.png",
        "fig2b_pdf.png",
        "fig3_two_point.png",
        "fig4_theta.png",
        "fig4_planes.png",
    ] {
        let bytes = std::fs::read(c.out().join("report").join(f)).unwrap();
        assert!(bytes.starts_with(b"\x89PNG\r\n\x1a\n") && bytes.len() > 10_000, "{f}");
        assert!(page.contains(f), "{f} not linked");
    }
    // The statistics figures and the table of time averages say which
    // window of samples they average and whether the run was stationary:
    // the window is that of stats/cit_samples.csv.
    let samples = std::fs::read_to_string(c.out().join("stats/cit_samples.csv")).unwrap();
    let times: Vec<f64> = samples
        .lines()
        .skip(1)
        .map(|l| l.split(',').next().unwrap().parse().unwrap())
        .collect();
    let window = format!(
        "averaged over the samples from t = {:.3} to {:.3} ({} samples); the run: ",
        times[0],
        times[times.len() - 1],
        times.len()
    );
    assert_eq!(page.matches(&window).count(), 4, "{window}");
    assert!(page.contains(&format!(
        "over the samples from t = {:.4} to {:.4} ({} samples)",
        times[0],
        times[times.len() - 1],
        times.len()
    )));
    // This window starts with the particles at random (t = 0): the test of
    // its stationarity finds the start-up left in, and says so.
    assert!(
        page.contains("the run: NOT stationary in this window") && page.contains("start-up left in"),
        "{page}"
    );
    // The paper's findings measured on the run, each with its verdict.
    let found = std::fs::read_to_string(c.out().join("report/findings.md")).unwrap();
    for claim in [
        "αp PDF log-normal, not Poisson",
        "slip decreases with αp",
        "Lagrangian = Eulerian two-point statistics",
        "R(r → 0) < κp",
        "Θ negligible within clusters",
        "Θ largest where ∇·ũp < 0",
    ] {
        let row = found
            .lines()
            .find(|l| l.starts_with(&format!("| {claim}")))
            .unwrap_or_else(|| panic!("no '{claim}' in:\n{found}"));
        assert!(
            row.ends_with("| yes |") || row.ends_with("| no |") || row.ends_with("| undecided |"),
            "{row}"
        );
    }
}

#[test]
fn report_of_a_directory_that_is_not_a_run_is_refused() {
    let d = tempfile::tempdir().unwrap();
    let out = cli(&["report", d.path().to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("not a run directory (no monitor.csv)"),
        "{err}"
    );
    assert_eq!(err.lines().count(), 1, "{err}");
}
