//! `mesoflow study` and `mesoflow compare` through the built binary:
//! errors against analytic answers, the table and the plot, the verdict of
//! a comparison whose answer is known, and bad study files.

use std::path::{Path, PathBuf};

use mesoflow_suite::{cli, no_hdf5_file_locks};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The rows of a CSV written by the runtime: header and fields (quotes
/// removed; labels hold no commas here).
fn csv(path: &Path) -> (Vec<String>, Vec<Vec<String>>) {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut lines = text.lines();
    let h = lines.next().unwrap().split(',').map(str::to_string).collect();
    let rows = lines
        .map(|l| l.split(',').map(|s| s.trim_matches('"').to_string()).collect())
        .collect();
    (h, rows)
}

fn get<'a>(h: &[String], row: &'a [String], name: &str) -> &'a str {
    &row[h
        .iter()
        .position(|c| c == name)
        .unwrap_or_else(|| panic!("no column {name}"))]
}

/// `mesoflow study STUDY --out OUT`, which must succeed.
fn study_into(study: &Path, out: &Path) {
    run_ok(&[
        "study",
        &study.display().to_string(),
        "--out",
        &out.display().to_string(),
    ]);
}

fn run_ok(args: &[&str]) -> String {
    let o = cli(args);
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(o.status.success(), "mesoflow {args:?}: {err}");
    err
}

#[test]
fn settling_study_errors_are_exact_for_the_exponential_integrator_and_second_order_for_rk2() {
    no_hdf5_file_locks();
    let tmp = tempfile::tempdir().unwrap();
    let study = tmp.path().join("s.toml");
    let base = root().join("cases/settling.toml");
    let mut text = format!(
        "name = \"t\"\nbase = \"{}\"\n[set]\n\"output.fields_every\" = 0\n[metric]\nkind = \"settling\"\n",
        base.display()
    );
    for (label, integ, dt) in [
        ("exp 0.5", "exponential", 0.5),
        ("rk2 0.2", "rk2", 0.2),
        ("rk2 0.1", "rk2", 0.1),
        ("rk2 0.05", "rk2", 0.05),
    ] {
        text += &format!(
            "[[variant]]\nlabel = \"{label}\"\nset = {{ \"time.dt\" = {dt}, \"particles.integrator\" = \"{integ}\" }}\n"
        );
    }
    std::fs::write(&study, text).unwrap();
    let out = tmp.path().join("out");
    run_ok(&[
        "study",
        &study.display().to_string(),
        "--out",
        &out.display().to_string(),
        "--threads",
        "1",
    ]);
    let (h, rows) = csv(&out.join("study.csv"));
    assert_eq!(rows.len(), 4);
    let err: Vec<f64> = rows.iter().map(|r| get(&h, r, "error").parse().unwrap()).collect();
    let cost: Vec<f64> = rows
        .iter()
        .map(|r| get(&h, r, "s_per_tau_p").parse().unwrap())
        .collect();
    eprintln!("settling study errors: {err:?}");
    assert!(err[0] < 1e-12, "exponential: {}", err[0]);
    // rk2: global error O(dt²); the step halvings give ratios near 4.
    for k in 2..4 {
        let ratio = err[k - 1] / err[k];
        assert!((3.5..4.5).contains(&ratio), "rk2 error ratio {ratio}");
    }
    // The Pareto column is the non-dominated set of (cost, error).
    for i in 0..4 {
        let dominated =
            (0..4).any(|j| j != i && cost[j] <= cost[i] && err[j] <= err[i] && (cost[j] < cost[i] || err[j] < err[i]));
        assert_eq!(get(&h, &rows[i], "pareto") == "1", !dominated, "row {i}");
    }
    let md = std::fs::read_to_string(out.join("study.md")).unwrap();
    for l in ["exp 0.5", "rk2 0.2", "rk2 0.1", "rk2 0.05"] {
        assert!(md.contains(&format!("| {l}")), "{md}");
    }
    let png = std::fs::read(out.join("pareto.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    // A second study into the same directory needs --overwrite.
    let o = cli(&[
        "study",
        &study.display().to_string(),
        "--out",
        &out.display().to_string(),
    ]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("pass --overwrite"));
    // ... or --resume, which reuses the completed runs of unchanged
    // variants and runs the changed one.
    let monitor = out.join("variants/01-rk2-0.2/monitor.csv");
    let before = std::fs::metadata(&monitor).unwrap().modified().unwrap();
    let text = std::fs::read_to_string(&study)
        .unwrap()
        .replace("\"time.dt\" = 0.05", "\"time.dt\" = 0.025");
    std::fs::write(&study, text).unwrap();
    run_ok(&[
        "study",
        &study.display().to_string(),
        "--out",
        &out.display().to_string(),
        "--resume",
    ]);
    assert_eq!(
        std::fs::metadata(&monitor).unwrap().modified().unwrap(),
        before,
        "an unchanged variant ran again"
    );
    let (h2, rows2) = csv(&out.join("study.csv"));
    assert_eq!(get(&h2, &rows2[1], "error"), get(&h, &rows[1], "error"));
    let e3: f64 = get(&h2, &rows2[3], "error").parse().unwrap();
    assert!(
        (3.5..4.5).contains(&(err[3] / e3)),
        "the changed variant (dt 0.05 -> 0.025) ran: {e3}"
    );
}

#[test]
fn seeds_run_every_variant_per_seed_and_pair_the_differences() {
    no_hdf5_file_locks();
    let tmp = tempfile::tempdir().unwrap();
    let study = tmp.path().join("s.toml");
    // Random positions differ by seed, the one-way velocities do not: the
    // paired differences are equal, so their interval is exactly 0.
    std::fs::write(
        &study,
        format!(
            r#"base = "{}"
seeds = [1, 2, 3]
[set]
"output.fields_every" = 0
[metric]
kind = "monitor"
column = "up_mean_x"
from = 1.0
reference = "exp"
[[variant]]
label = "rk2"
set = {{ "particles.integrator" = "rk2", "time.dt" = 0.25 }}
[[variant]]
label = "exp"
set = {{ "time.dt" = 0.25 }}
"#,
            root().join("cases/settling.toml").display()
        ),
    )
    .unwrap();
    let out = tmp.path().join("out");
    study_into(&study, &out);
    for k in [1, 2, 3] {
        assert!(out.join(format!("variants/00-rk2/seed-{k}/monitor.csv")).exists());
    }
    let (h, rows) = csv(&out.join("study.csv"));
    let e: f64 = get(&h, &rows[0], "error").parse().unwrap();
    let ci: f64 = get(&h, &rows[0], "error_ci95").parse().unwrap();
    eprintln!("seeds: rk2 against exponential: {e:e} ± {ci:e}");
    assert!(e > 1e-4 && ci == 0.0, "{e} {ci}");
    assert_eq!(get(&h, &rows[0], "resolved"), "1");
    let md = std::fs::read_to_string(out.join("study.md")).unwrap();
    assert!(md.contains("3 random initial conditions (seeds 1, 2, 3)"), "{md}");
}

#[test]
fn filter_study_against_the_spectral_reference_orders_the_realizations() {
    no_hdf5_file_locks();
    let tmp = tempfile::tempdir().unwrap();
    let study = tmp.path().join("f.toml");
    let base = root().join("cases/studies/filter-suspension.toml");
    std::fs::write(
        &study,
        format!(
            r#"base = "{}"
steps = 2
[metric]
kind = "field"
field = "alpha_p"
reference = "exact"
[[variant]]
label = "none"
unset = ["filter"]
[[variant]]
label = "N1"
[[variant]]
label = "N4"
set = {{ "filter.pseudo_steps" = 4 }}
[[variant]]
label = "exact"
set = {{ "filter.realization" = "spectral" }}
"#,
            base.display()
        ),
    )
    .unwrap();
    let out = tmp.path().join("out");
    study_into(&study, &out);
    let (h, rows) = csv(&out.join("study.csv"));
    let err: Vec<f64> = rows.iter().map(|r| get(&h, r, "error").parse().unwrap()).collect();
    eprintln!("filter study errors: {err:?}");
    assert!(err[0] > err[1] && err[1] > err[2] && err[2] > 0.0, "{err:?}");
    assert_eq!((err[3], get(&h, &rows[3], "reference")), (0.0, "1"));
}

/// The `particles` metric on a known answer: three spheres of the
/// three-sphere case moving together (no relative motion: no contact, no
/// gas) at 1.1 against 1.0 along x: ‖u − u_ref‖/‖u_ref‖ = 0.1.
#[test]
fn the_particles_metric_measures_a_known_velocity_difference() {
    no_hdf5_file_locks();
    let tmp = tempfile::tempdir().unwrap();
    std::fs::copy(
        root().join("cases/studies/three-spheres.toml"),
        tmp.path().join("base.toml"),
    )
    .unwrap();
    for (file, u) in [("three-spheres.csv", 1.0), ("fast.csv", 1.1)] {
        let rows: String = [0.03, 0.09, 0.15]
            .iter()
            .map(|x| format!("{x},0.1,0.1,{u},0,0\n"))
            .collect();
        std::fs::write(tmp.path().join(file), format!("x,y,z,u,v,w\n{rows}")).unwrap();
    }
    let study = tmp.path().join("p.toml");
    std::fs::write(
        &study,
        r#"base = "base.toml"
[metric]
kind = "particles"
reference = "slow"
[[variant]]
label = "fast"
set = { "particles.file" = "fast.csv" }
[[variant]]
label = "slow"
"#,
    )
    .unwrap();
    let out = tmp.path().join("out");
    study_into(&study, &out);
    let (h, rows) = csv(&out.join("study.csv"));
    let err: f64 = get(&h, &rows[0], "error").parse().unwrap();
    assert!((err - 0.1).abs() < 1e-12, "particles metric {err} against 0.1");
}

#[test]
fn bad_study_files_are_one_line_errors_naming_the_place() {
    let tmp = tempfile::tempdir().unwrap();
    let base = root().join("cases/settling.toml");
    let cases = [
        (
            format!("base = \"{}\"\nmetrc = 1\n", base.display()),
            "s.toml:2:1: unknown field `metrc`",
        ),
        (
            format!(
                "base = \"{}\"\n[metric]\nkind = \"field\"\nfield = \"alpha_p\"\nreference = \"fine\"\n[[variant]]\nlabel = \"a\"\n",
                base.display()
            ),
            "s.toml:5:13: metric.reference: no variant is labelled 'fine' (labels: a)",
        ),
        (
            format!(
                "base = \"{}\"\n[metric]\nkind = \"settling\"\n[[variant]]\nlabel = \"a\"\nset = {{ \"time.dt.x\" = 1 }}\n",
                base.display()
            ),
            "variant 'a': set 'time.dt.x': 'time.dt' is not a table in the base case",
        ),
        (
            format!(
                "base = \"{}\"\n[metric]\nkind = \"settling\"\n[[variant]]\nlabel = \"a\"\nset = {{ \"time.dt\" = -1 }}\n",
                base.display()
            ),
            "variant 'a'",
        ),
        (
            "base = \"nowhere.toml\"\n[metric]\nkind = \"settling\"\n[[variant]]\nlabel = \"a\"\n".to_string(),
            "base: cannot read",
        ),
    ];
    for (text, want) in cases {
        let f = tmp.path().join("s.toml");
        std::fs::write(&f, &text).unwrap();
        let out = tmp.path().join("o");
        let o = cli(&[
            "study",
            &f.display().to_string(),
            "--out",
            &out.display().to_string(),
            "--overwrite",
        ]);
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{text}");
        assert_eq!(e.trim().lines().count(), 1, "{e}");
        assert!(e.contains(want), "want {want:?}, got {e}");
    }
}

#[test]
fn compare_finds_the_buoyancy_difference_and_nothing_between_a_run_and_itself() {
    no_hdf5_file_locks();
    let tmp = tempfile::tempdir().unwrap();
    let settling = std::fs::read_to_string(root().join("cases/settling.toml")).unwrap();
    // 40 τp at dt = 0.5: stationary (e^(−20)) from t = 20 on.
    let a_text = settling
        .replace("dt = 0.05", "dt = 0.5")
        .replace("end = 5.0", "end = 40.0")
        .replace("fields_every = 50", "fields_every = 0");
    let b_text = a_text
        .replace("name = \"settling\"", "name = \"buoyant\"")
        .replace("flow = \"rest\"", "flow = \"rest\"\nhydrostatic = true");
    let (a, b) = (tmp.path().join("a.toml"), tmp.path().join("b.toml"));
    std::fs::write(&a, a_text).unwrap();
    std::fs::write(&b, b_text).unwrap();
    let compare = |a: &Path, b: &Path, out: &Path, extra: &[&str]| {
        let (a, b, out) = (
            a.display().to_string(),
            b.display().to_string(),
            out.display().to_string(),
        );
        let mut args = vec!["compare", &a, &b, "--from", "20", "--out", &out, "-q"];
        args.extend_from_slice(extra);
        run_ok(&args)
    };
    let out = tmp.path().join("cmp");
    compare(&a, &b, &out, &[]);
    let (h, rows) = csv(&out.join("compare.csv"));
    let row = |q: &str| {
        rows.iter()
            .find(|r| r[0].contains(q))
            .unwrap_or_else(|| panic!("no {q}: {rows:?}"))
    };
    let up = row("[up_along_g]");
    let (ma, mb): (f64, f64) = (
        get(&h, up, "mean_settling").parse().unwrap(),
        get(&h, up, "mean_buoyant").parse().unwrap(),
    );
    // Terminal velocities τp g and τp g (1 − ρf/ρp).
    eprintln!("compare: up along g {ma} vs {mb}");
    assert!((ma - 1.0).abs() < 1e-8 && (mb - 0.999).abs() < 1e-8, "{ma} {mb}");
    assert_eq!(get(&h, up, "significant"), "1");
    let md = std::fs::read_to_string(out.join("compare.md")).unwrap();
    // Velocity and slip differ; κp and Θ are rounding noise (~1e-31) in
    // both, and are not called different.
    assert!(md.contains("**Verdict: 2 of "), "{md}");
    for r in &rows {
        let differs = r[0].contains("[up_along_g]") || r[0].contains("[slip_along_g]");
        assert_eq!(get(&h, r, "significant") == "1", differs, "{r:?}");
    }
    // A run against itself (two run directories): nothing differs, p = 1.
    let run_a = out.join("runs/settling");
    let out2 = tmp.path().join("self");
    compare(&run_a, &run_a, &out2, &[]);
    let (h2, rows2) = csv(&out2.join("compare.csv"));
    for r in &rows2 {
        assert_eq!(get(&h2, r, "significant"), "0", "{r:?}");
        assert_eq!(get(&h2, r, "p").parse::<f64>().unwrap(), 1.0);
    }
    assert!(out.join("monitors.png").exists());
    // --seeds: each case from three initial conditions, compared as
    // ensembles of the runs' window means (the positions differ by seed,
    // the one-way velocities do not: the same verdict, 3 samples a side).
    let out3 = tmp.path().join("seeds");
    compare(&a, &b, &out3, &["--seeds", "1,2,3"]);
    for k in [1, 2, 3] {
        assert!(out3.join(format!("runs/buoyant/seed-{k}/monitor.csv")).exists());
    }
    let (h3, rows3) = csv(&out3.join("compare.csv"));
    let up3 = rows3.iter().find(|r| r[0].contains("[up_along_g]")).unwrap();
    assert_eq!(get(&h3, up3, "batches_settling"), "3");
    assert_eq!(get(&h3, up3, "significant"), "1");
    let md3 = std::fs::read_to_string(out3.join("compare.md")).unwrap();
    assert!(md3.contains("of each of 3 runs per case"), "{md3}");
    // Interrupted after some seeds (here: one run and the tables lost):
    // --resume keeps the completed runs (their summaries, wall times
    // included, untouched), makes the missing one, and gives the same table.
    let kept = std::fs::read_to_string(out3.join("runs/settling/seed-3/summary.json")).unwrap();
    let table = std::fs::read_to_string(out3.join("compare.csv")).unwrap();
    std::fs::remove_dir_all(out3.join("runs/buoyant/seed-2")).unwrap();
    std::fs::remove_file(out3.join("compare.csv")).unwrap();
    std::fs::remove_file(out3.join("compare.md")).unwrap();
    compare(&a, &b, &out3, &["--seeds", "1,2,3", "--resume"]);
    assert_eq!(
        std::fs::read_to_string(out3.join("runs/settling/seed-3/summary.json")).unwrap(),
        kept
    );
    assert!(out3.join("runs/buoyant/seed-2/monitor.csv").exists());
    assert_eq!(std::fs::read_to_string(out3.join("compare.csv")).unwrap(), table);
    // Seeds need case files.
    let o = cli(&[
        "compare",
        &run_a.display().to_string(),
        &run_a.display().to_string(),
        "--seeds",
        "1,2",
    ]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("give case files, not run directories"));
    // Neither a case nor a run directory.
    let o = cli(&["compare", "nothing-here", &a.display().to_string()]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("nothing-here: neither a case file nor a run directory"));
}
