//! Soft-sphere collisions (docs/validation.md, "Binary collision"
//! and "Cooling granular gas (Haff's law)"): the
//! restitution and contact duration of a head-on collision resolved by 15
//! steps, energy at e = 1, Coulomb friction in the sliding and sticking
//! regimes, pairs across the periodic boundary, refusals.

use mesoflow_suite::{column, pair_case, track, TempCase};

/// Head-on: e measured, the contact duration from the interpolated zero
/// crossings of the overlap (linear interpolation between snapshots: its
/// error is second order in Δt/τcol), and |ΔKE|/KE.
fn head_on(e: f64, integrator: &str) -> (f64, f64, f64) {
    let tau = 0.1;
    let dt = tau / 15.0;
    // Approach at relative speed 2 from a gap of 0.2613: a generic contact
    // phase (a gap of 0.26 starts the contact exactly at a midpoint
    // evaluation, where the force is still zero: a measure-zero worst case).
    let c = pair_case(
        "4.36935,5.0,5.0,1.0,0.0,0.0\n5.63065,5.0,5.0,-1.0,0.0,0.0\n",
        integrator,
        &format!("restitution = {e}\ntau_col = {tau}\nsteps_per_collision = 15"),
        40,
        dt,
    );
    c.run(1).expect("run");
    let (a, b) = (track(&c, 0), track(&c, 1));
    let v_before = a[0].1[0] - b[0].1[0];
    let last = a.len() - 1;
    let v_after = b[last].1[0] - a[last].1[0];
    // Overlap δ = d − |x_b − x_a| per step; contact where δ > 0.
    let delta: Vec<f64> = a.iter().zip(&b).map(|(p, q)| 1.0 - (q.0[0] - p.0[0])).collect();
    let first = delta.iter().position(|&d| d > 0.0).unwrap();
    let end = first + delta[first..].iter().position(|&d| d <= 0.0).unwrap();
    let t_in = (first as f64 - 1.0 + -delta[first - 1] / (delta[first] - delta[first - 1])) * dt;
    let t_out = (end as f64 - 1.0 + delta[end - 1] / (delta[end - 1] - delta[end])) * dt;
    let ke0 = 0.5 * (a[0].1[0].powi(2) + b[0].1[0].powi(2));
    let ke1 = 0.5 * (a[last].1[0].powi(2) + b[last].1[0].powi(2));
    (v_after / v_before, (t_out - t_in) / tau, (ke1 - ke0).abs() / ke0)
}

#[test]
fn head_on_restitution_duration_and_energy_at_15_steps_per_collision() {
    // |e_measured − e| < 0.5%, the duration within 2% of τcol and, at e = 1,
    // the kinetic energy kept to 1e-6 — with every integrator: the model
    // integrates the contact over the step in closed form.
    for integrator in ["exponential", "exponential-midpoint", "rk2"] {
        for e in [0.5, 0.9, 1.0] {
            let (em, dur, dke) = head_on(e, integrator);
            eprintln!("{integrator}: e = {e}: measured {em:.12}, duration {dur:.6} tau_col, |dKE|/KE = {dke:.2e}");
            assert!((em - e).abs() / e < 5e-3, "{integrator}, e = {e}: measured {em}");
            assert!(
                (dur - 1.0).abs() < 0.02,
                "{integrator}, e = {e}: duration {dur} tau_col"
            );
            if e == 1.0 {
                assert!(dke < 1e-6, "{integrator}: energy change {dke:e} at e = 1");
            }
        }
    }
}

#[test]
fn a_collision_across_the_periodic_boundary_equals_one_inside_the_box() {
    // The head-on pair of the test above, shifted so that it collides
    // across x = 0 (and then across x = 10 in y as well).
    let (em_in, _, _) = head_on(0.9, "exponential");
    for rows in [
        "0.63065,5.0,5.0,-1.0,0.0,0.0\n9.36935,5.0,5.0,1.0,0.0,0.0\n",
        "0.63065,0.0,5.0,-1.0,0.0,0.0\n9.36935,0.0,5.0,1.0,0.0,0.0\n",
    ] {
        let c = pair_case(
            rows,
            "exponential",
            "restitution = 0.9\ntau_col = 0.1\nsteps_per_collision = 15",
            40,
            0.1 / 15.0,
        );
        c.run(1).expect("run");
        let (a, b) = (track(&c, 0), track(&c, 1));
        let last = a.len() - 1;
        let em = (a[last].1[0] - b[last].1[0]) / (b[0].1[0] - a[0].1[0]);
        assert!((em - em_in).abs() < 1e-9, "{em} across the boundary vs {em_in} inside");
        assert!(column(&c.out(), "n_contacts").contains(&1.0));
    }
}

#[test]
fn oblique_collision_slides_or_sticks() {
    // Relative normal speed 2, relative tangential speed vt, μ = 0.1,
    // e = 0.9, m = 1 (m12 = 1/2). Spheres slide throughout when
    // vt > (7/2) μ (1 + e) vn = 1.33; then the tangential impulse is
    // μ (1 + e) m12 vn = 0.19. The contact is short (τcol = 2.5e-4) so that
    // the sliding barely tilts the normal during it (~0.4%).
    let (e, mu, m12, vn) = (0.9, 0.1, 0.5, 2.0);
    let cap = mu * (1.0 + e) * m12 * vn;
    let mut res = Vec::new();
    for vt in [3.0, 0.1] {
        let c = pair_case(
            &format!(
                "4.49995,5.0,5.0,1.0,{},0.0\n5.50005,5.0,5.0,-1.0,{},0.0\n",
                vt / 2.0,
                -vt / 2.0
            ),
            "exponential",
            &format!("restitution = {e}\ntau_col = 2.5e-4\nsteps_per_collision = 50\nfriction = {mu}"),
            100,
            5e-6,
        );
        c.run(1).expect("run");
        let a = track(&c, 0);
        let last = a.len() - 1;
        let jn = (a[last].1[0] - a[0].1[0]).abs();
        let jt = (a[last].1[1] - a[0].1[1]).abs();
        res.push((vt, jn, jt));
    }
    eprintln!("oblique: (vt, normal impulse, tangential impulse) = {res:?}; mu (1+e) m12 vn = {cap}");
    let (_, jn, jt) = res[0];
    assert!((jn - (1.0 + e) * m12 * vn).abs() / jn < 0.01, "normal impulse {jn}");
    assert!(
        (jt - cap).abs() / cap < 0.01,
        "sliding: tangential impulse {jt} vs {cap}"
    );
    let (_, _, jt) = res[1];
    assert!(
        jt > 0.0 && jt < 0.5 * cap,
        "sticking: tangential impulse {jt} should stay well below {cap}"
    );
}

#[test]
fn overlapping_initial_particles_are_refused() {
    let c = pair_case(
        "4.8,5.0,5.0,0.0,0.0,0.0\n5.3,5.0,5.0,0.0,0.0,0.0\n",
        "exponential",
        "tau_col = 0.1",
        1,
        0.01,
    );
    let e = format!("{:#}", c.run(1).unwrap_err());
    assert!(
        e.contains("1 pairs of particles overlap initially (largest overlap 0.500 d_p)"),
        "{e}"
    );
}

#[test]
fn bad_collision_settings_are_refused() {
    for (cfg, integrator, want) in [
        (
            "restitution = 1.2\ntau_col = 0.1",
            "rk2",
            "collisions.restitution: must be in (0, 1] (got 1.2)",
        ),
        (
            "restitution = 0.9",
            "rk2",
            "missing key: give `tau_col` or `tau_col_over_dt`",
        ),
    ] {
        let c = pair_case(
            "2.0,5.0,5.0,0.0,0.0,0.0\n7.0,5.0,5.0,0.0,0.0,0.0\n",
            integrator,
            cfg,
            1,
            0.01,
        );
        let e = format!("{:#}", c.run(1).unwrap_err());
        assert!(e.contains(want), "{cfg}: {e}");
    }
}

/// A granular gas of `n` unit spheres (d = 1, m = 1) at volume fraction
/// `phi`, Θ0 = 1, with friction, for `steps` steps.
fn gas(n: usize, phi: f64, arrangement: &str, steps: u64) -> TempCase {
    let l = (n as f64 * std::f64::consts::PI / 6.0 / phi).cbrt();
    TempCase::new(&format!(
        r#"
[scene]
units = "si"
rho_p = 1.909859317102744
rho_f = 1.0
d_p = 1.0
nu = 1.0
g = 0.0
n_particles = {n}
domain = [{l}, {l}, {l}]
gravity_direction = [0.0, 0.0, 0.0]
[mesh]
cells = [6, 6, 6]
[time]
dt = 0.001
steps = {steps}
[particles]
arrangement = "{arrangement}"
fluctuation = 1.0
integrator = "exponential"
[fluid]
model = "prescribed"
[collisions]
model = "soft-sphere"
restitution = 0.9
tau_col = 0.02
steps_per_collision = 20
friction = 0.3
[output]
monitor_every = 1
particles_every = 50
"#
    ))
}

#[test]
fn colliding_runs_are_bitwise_identical_on_one_and_two_threads() {
    let c = gas(3000, 0.2, "random", 150);
    let dirs = c.run_on_one_and_two_threads();
    let m0 = std::fs::read(dirs[0].join("monitor.csv")).unwrap();
    assert_eq!(
        m0,
        std::fs::read(dirs[1].join("monitor.csv")).unwrap(),
        "monitor.csv differs"
    );
    // Contacts (and their history) did happen.
    assert!(column(&dirs[0], "n_contacts").iter().sum::<f64>() > 100.0);
}

#[test]
fn a_dense_packing_relaxes_without_blow_up() {
    // A lattice at αp = 0.5 (spacing 1.015 d) with Θ0 = 1: every particle
    // collides at once, repeatedly.
    let c = gas(1000, 0.5, "lattice", 400);
    c.run(2).expect("run");
    let ov = column(&c.out(), "max_overlap");
    let theta = column(&c.out(), "up_var");
    let worst = ov.iter().cloned().fold(0.0, f64::max);
    eprintln!(
        "dense packing: largest overlap {worst:.4} d_p, Theta {} -> {}",
        theta[0],
        theta[theta.len() - 1]
    );
    assert!(worst > 0.0 && worst < 0.05, "largest overlap {worst} d_p");
    assert!(
        theta.iter().all(|t| t.is_finite()) && theta[theta.len() - 1] < theta[0],
        "the gas must cool"
    );
    assert!(column(&c.out(), "n_contacts").iter().any(|&n| n > 100.0));
}

/// cases/hcs.toml with `tau_col`, `dt` (5 steps per collision), the seed,
/// the volume fraction `phi` (N = 1e4) and the end time replaced; returns
/// (t/t0, Θ/Θ_Haff − 1) per monitor row, with the Enskog
/// t0 = √π d/(4 (1 − e²) αp g0 √Θ0), g0 = (1 − αp/2)/(1 − αp)³.
fn cooling_run(phi: f64, tau_col: f64, seed: u64, t0_multiple: f64, threads: usize) -> Vec<(f64, f64)> {
    let n = 1e4;
    let l = (n * std::f64::consts::PI / 6.0 / phi).cbrt();
    let g0 = (1.0 - phi / 2.0) / (1.0 - phi).powi(3);
    let t0_nominal = std::f64::consts::PI.sqrt() / (4.0 * (1.0 - 0.81) * phi * g0);
    let dt = tau_col / 5.0;
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/cases/hcs.toml"))
        .unwrap()
        .replace("37.41101, 37.41101, 37.41101", &format!("{l}, {l}, {l}"))
        .replace("tau_col = 0.02", &format!("tau_col = {tau_col}"))
        .replace("steps_per_collision = 20", "steps_per_collision = 5")
        .replace("dt = 0.001", &format!("dt = {dt}"))
        .replace("seed = 12345", &format!("seed = {seed}"))
        .replace("end = 35.8 ", &format!("end = {} ", 1.01 * t0_multiple * t0_nominal))
        .replace(
            "monitor_every = 100",
            &format!("monitor_every = {}", (0.01 * t0_nominal / dt).round()),
        );
    let c = TempCase::new(&text);
    c.run(threads).expect("run");
    let (t, theta) = (column(&c.out(), "time"), column(&c.out(), "up_var"));
    let t0 = t0_nominal / theta[0].sqrt();
    t.iter()
        .zip(&theta)
        .map(|(tt, th)| (tt / t0, th / (theta[0] / (1.0 + tt / t0).powi(2)) - 1.0))
        .collect()
}

/// The ensemble mean over `runs` of the deviation from Haff's law; the
/// largest |mean| up to `upto` t0, and the standard deviation of one run
/// there.
fn ensemble(runs: &[Vec<(f64, f64)>], upto: f64) -> (f64, f64) {
    let rows = runs.iter().map(Vec::len).min().unwrap();
    let (mut worst, mut sd) = (0.0f64, 0.0);
    for k in 0..rows {
        if runs[0][k].0 > upto + 1e-9 {
            break;
        }
        let m = runs.iter().map(|r| r[k].1).sum::<f64>() / runs.len() as f64;
        if m.abs() > worst {
            worst = m.abs();
            sd = (runs.iter().map(|r| (r[k].1 - m).powi(2)).sum::<f64>() / (runs.len() - 1) as f64).sqrt();
        }
    }
    assert!(
        runs[0][rows - 1].0 >= upto * 0.999,
        "runs end at {} t0",
        runs[0][rows - 1].0
    );
    (worst, sd)
}

#[test]
fn cooling_gas_follows_haffs_law_at_alpha_0_1() {
    // N = 1e4, αp = 0.1, e = 0.9, to 2 t0, at τcol = 0.005 (softer
    // contacts cool measurably more slowly: +5.0% at 2 t0 at the LAMMPS
    // case's τcol = 0.02, against +4.4% in LAMMPS) and 5 steps per
    // collision. One run of 1e4 particles scatters by ±0.6% about the
    // mean at 2 t0 (six seeds: 1.8–3.4% worst deviation, ensemble mean
    // 2.6%): the target, 3%, applies to the mean of three seeds.
    let runs: Vec<_> = [11, 22, 33]
        .iter()
        .map(|&s| cooling_run(0.1, 0.005, s, 2.0, 2))
        .collect();
    let (worst, sd) = ensemble(&runs, 2.0);
    eprintln!(
        "Haff, alpha_p = 0.1: ensemble of 3, max |<Theta>/Theta_Haff - 1| to 2 t0 = {worst:.4} (one run: sd {sd:.4})"
    );
    assert!(worst < 0.03, "{worst}");
}

#[test]
fn cooling_gas_follows_haffs_law_at_alpha_0_01() {
    // N = 1e4, αp = 0.01, to 3 t0 (t0 = 227; 341,000 steps per run, about
    // 45 s each): the mean of three seeds within 2%. Single runs scatter by
    // about ±0.5% (1.1% and 2.06% for two placements of seed 12345).
    let runs: Vec<_> = [11, 22, 33]
        .iter()
        .map(|&s| cooling_run(0.01, 0.01, s, 3.0, 2))
        .collect();
    let (worst, sd) = ensemble(&runs, 3.0);
    eprintln!(
        "Haff, alpha_p = 0.01: ensemble of 3, max |<Theta>/Theta_Haff - 1| to 3 t0 = {worst:.4} (one run: sd {sd:.4})"
    );
    assert!(worst < 0.02, "{worst}");
}

/// The neighbour list's skins are a cost setting only: a thin skin rebuilt
/// often and a thick one rebuilt seldom find the same contacts in the same
/// order, so every output is the same to the bit.
#[test]
fn the_neighbour_skins_change_the_list_builds_and_nothing_else() {
    let base = gas(3000, 0.2, "random", 150);
    let text = std::fs::read_to_string(&base.file)
        .unwrap()
        .replace("dt = 0.001", "dt = 0.004")
        .replace("steps_per_collision = 20", "steps_per_collision = 5");
    let with = |skin: f64, speed: f64| {
        TempCase::new(&text.replace(
            "integrator = \"exponential\"",
            &format!("integrator = \"exponential\"\nneighbour_skin = {skin}\nneighbour_speed_skin = {speed}"),
        ))
    };
    let (thin, thick) = (with(0.3, 3.0), with(1.2, 40.0));
    thin.run(2).expect("thin skin");
    thick.run(2).expect("thick skin");
    let (a, b) = (thin.out(), thick.out());
    let read = |d: &std::path::Path, f: &str| std::fs::read(d.join(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
    assert_eq!(read(&a, "monitor.csv"), read(&b, "monitor.csv"), "monitor.csv");
    let mut compared = 0;
    for e in std::fs::read_dir(a.join("particles")).unwrap() {
        let name = e.unwrap().file_name();
        let f = format!("particles/{}", name.to_string_lossy());
        if f.ends_with(".h5") {
            assert_eq!(read(&a, &f), read(&b, &f), "{f}");
            compared += 1;
        }
    }
    assert!(compared >= 3, "{compared} particle snapshots compared");
    assert!(
        column(&a, "n_contacts").iter().sum::<f64>() > 100.0,
        "contacts happened"
    );
    let builds = |d: &std::path::Path| -> f64 {
        let s: serde_json::Value = serde_json::from_slice(&read(d, "summary.json")).unwrap();
        s["neighbour_list_builds"].as_f64().unwrap()
    };
    let (ba, bb) = (builds(&a), builds(&b));
    eprintln!("neighbour list builds over 150 steps: {ba} with the thin skins, {bb} with the thick");
    assert!(ba > 2.0 * bb, "the skins must change the builds: {ba} against {bb}");
}

/// A common drift of every particle changes no pair's separation: the
/// granular gas with a uniform velocity of 40 √Θ0 added has the same
/// contacts, row by row, and the same granular temperature to round-off
/// as the gas at rest, and its neighbour list (whose motion bounds are
/// taken relative to the particles' mean velocity) is rebuilt as seldom.
#[test]
fn a_common_drift_changes_neither_the_contacts_nor_the_list_builds() {
    let at_rest = gas(3000, 0.2, "random", 150);
    let text = std::fs::read_to_string(&at_rest.file).unwrap();
    let drifting = TempCase::new(&text.replace("fluctuation = 1.0", "fluctuation = 1.0\nvelocity = [40.0, 0.0, 0.0]"));
    at_rest.run(2).expect("run at rest");
    drifting.run(2).expect("drifting run");
    let (a, b) = (at_rest.out(), drifting.out());
    assert_eq!(column(&a, "n_contacts"), column(&b, "n_contacts"), "contacts per row");
    assert!(
        column(&a, "n_contacts").iter().sum::<f64>() > 100.0,
        "contacts happened"
    );
    for (x, y) in column(&a, "up_var").iter().zip(column(&b, "up_var")) {
        assert!((x - y).abs() <= 1e-9 * x.abs(), "Theta {x} at rest, {y} drifting");
    }
    let builds = |d: &std::path::Path| -> f64 {
        let s: serde_json::Value = serde_json::from_slice(&std::fs::read(d.join("summary.json")).unwrap()).unwrap();
        s["neighbour_list_builds"].as_f64().unwrap()
    };
    let (ba, bb) = (builds(&a), builds(&b));
    eprintln!("neighbour list builds over 150 steps: {ba} at rest, {bb} drifting");
    // Bounded by the absolute speed (40 over a skin of 0.3 d) the drifting
    // list would be rebuilt at least every 4th step.
    assert!(bb <= ba + 2.0 && bb < 150.0 / 4.0, "{bb} builds drifting, {ba} at rest");
}
