//! Third-party plugins (issue 6): the templates in `templates/` — the
//! Tenneti, Garg & Subramaniam (2011) drag law and a Hertz–Mindlin contact
//! model — are copied to a temporary directory outside the workspace, built
//! there against the interface crate alone, and loaded by path from cases
//! run by the already built runtime, which is not rebuilt. Physics checks:
//! one particle settling through gas at rest, where αf = 1 and the Tenneti
//! law is Schiller & Naumann's, reaches the terminal velocity w with
//! w (1 + 0.15 (w dp/ν)^0.687) = τp g; an elastic Hertzian head-on
//! collision keeps the relative speed and lasts
//! t_c = 2 (δmax/v) ∫₀¹ dx/√(1 − x^{5/2}), δmax = (15 m* v²/(16 E* √R*))^{2/5}.

use std::path::{Path, PathBuf};
use std::process::Command;

use mesoflow_suite::{bin, cli, column, snapshots};

/// Copy `templates/NAME` to `tmp/NAME` with its interface dependency made
/// absolute and the workspace's lock file (same versions, already
/// downloaded), build it into `target`, and return the library.
fn build_template(name: &str, lib_stem: &str, tmp: &Path, target: &Path) -> PathBuf {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let dir = tmp.join(name);
    std::fs::create_dir_all(dir.join("src")).unwrap();
    let manifest = std::fs::read_to_string(root.join(format!("templates/{name}/Cargo.toml"))).unwrap();
    assert!(manifest.contains("path = \"../../core/abi\""));
    let abi = root.join("core/abi").display().to_string();
    std::fs::write(
        dir.join("Cargo.toml"),
        manifest.replace("path = \"../../core/abi\"", &format!("path = \"{abi}\"")),
    )
    .unwrap();
    std::fs::copy(
        root.join(format!("templates/{name}/src/lib.rs")),
        dir.join("src/lib.rs"),
    )
    .unwrap();
    std::fs::copy(root.join("Cargo.lock"), dir.join("Cargo.lock")).unwrap();
    let o = Command::new(env!("CARGO"))
        .args(["build", "--release", "--offline", "--manifest-path"])
        .arg(dir.join("Cargo.toml"))
        .env("CARGO_TARGET_DIR", target)
        .output()
        .expect("cargo");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let lib = target.join(format!(
        "release/{}{lib_stem}{}",
        std::env::consts::DLL_PREFIX,
        std::env::consts::DLL_SUFFIX
    ));
    assert!(lib.exists(), "{}", lib.display());
    lib
}

#[test]
fn the_template_plugins_build_outside_the_workspace_and_run_in_the_built_runtime() {
    let tmp = tempfile::tempdir().unwrap();
    let runtime = bin();
    let built_at = std::fs::metadata(&runtime).unwrap().modified().unwrap();
    let target = tmp.path().join("target");
    let lib = build_template("drag-plugin", "tenneti_drag", tmp.path(), &target);
    let hertz = build_template("hertz-mindlin", "hertz_mindlin", tmp.path(), &target);

    // One particle, dimensionless: τp = g = 1, Re = τp g dp/ν = 1, so
    // Re_m = w (in units of τp g) and w (1 + 0.15 w^0.687) = 1.
    let case = tmp.path().join("case.toml");
    std::fs::write(
        &case,
        format!(
            r#"plugins = ["{}"]
[scene]
units = "dimensionless"
density_ratio = 1000.0
reynolds = 1.0
n_particles = 1
domain = [1.0, 1.0, 1.0]
[mesh]
cells = [4, 4, 4]
[time]
dt = 0.05
end = 25.0
[particles]
integrator = "exponential"
[fluid]
model = "prescribed"
[drag]
model = "tenneti"
[output]
monitor_every = 10
"#,
            lib.display()
        ),
    )
    .unwrap();
    let out = tmp.path().join("run");
    let o = cli(&[
        "run",
        &case.display().to_string(),
        "--out",
        &out.display().to_string(),
        "-q",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (mut lo, mut hi) = (0.0f64, 1.0f64);
    for _ in 0..200 {
        let w = 0.5 * (lo + hi);
        if w * (1.0 + 0.15 * w.powf(0.687)) > 1.0 {
            hi = w;
        } else {
            lo = w;
        }
    }
    let want = 0.5 * (lo + hi);
    let up = column(&out, "up_mean_x");
    let got = -up[up.len() - 1];
    eprintln!("tenneti (out of tree): terminal velocity {got:.12} vs {want:.12} (Stokes: 1)");
    assert!((got / want - 1.0).abs() < 1e-9, "{got} vs {want}");
    hertz_head_on(tmp.path(), &hertz);
    hertz_damped_and_sliding(tmp.path(), &hertz);
    // The runtime was not rebuilt.
    assert_eq!(std::fs::metadata(&runtime).unwrap().modified().unwrap(), built_at);
}

/// Two unit spheres (d = 1, m = 1) closing at v = 2, elastic Hertz contact
/// (E = 5668, ν = 0.3: t_c ≈ 0.1), Δt = t_c/50: the relative speed after
/// the contact and its duration against the closed form.
fn hertz_head_on(tmp: &Path, lib: &Path) {
    let snaps = hertz_pair(
        tmp,
        lib,
        "hertz-case",
        "x,y,z,u,v,w\n4.3,5.0,5.0,1.0,0.0,0.0\n5.7,5.0,5.0,-1.0,0.0,0.0\n",
        "youngs_modulus = 5668.0\nrestitution = 1.0\nimpact_velocity = 2.0\nsteps_per_collision = 15\n[output]\nparticles_every = 1\n",
        0.002,
    );
    // Gap d − |x_j − x_i| per snapshot (overlap > 0 in contact).
    let ts: Vec<f64> = snaps.iter().map(|s| s.t).collect();
    let ov: Vec<f64> = snaps.iter().map(|s| 1.0 - (s.x[1][0] - s.x[0][0]).abs()).collect();
    let vrel: Vec<f64> = snaps.iter().map(|s| s.v[1][0] - s.v[0][0]).collect();
    let crossing = |k: usize| ts[k] + (ts[k + 1] - ts[k]) * (0.0 - ov[k]) / (ov[k + 1] - ov[k]);
    let start = (0..ov.len() - 1)
        .find(|&k| ov[k] <= 0.0 && ov[k + 1] > 0.0)
        .expect("contact starts");
    let end = (start + 1..ov.len() - 1)
        .find(|&k| ov[k] > 0.0 && ov[k + 1] <= 0.0)
        .expect("contact ends");
    let duration = crossing(end) - crossing(start);
    // Closed form: E* = E/(2(1 − ν²)), m* = 1/2, R* = 1/4, v = 2.
    let e_star = 5668.0 / (2.0 * (1.0 - 0.09));
    let (m, r, v) = (0.5f64, 0.25f64, 2.0f64);
    let dmax = (15.0 * m * v * v / (16.0 * e_star * r.sqrt())).powf(0.4);
    // ∫₀¹ dx/√(1 − x^{5/2}): substitute x = 1 − u² to remove the endpoint
    // singularity, then the midpoint rule.
    let nq = 200_000;
    let integral: f64 = (0..nq)
        .map(|k| {
            let u = (k as f64 + 0.5) / nq as f64;
            let x: f64 = 1.0 - u * u;
            2.0 * u / (1.0 - x.powf(2.5)).sqrt() / nq as f64
        })
        .sum();
    let want = 2.0 * dmax / v * integral;
    // Approaching at v_j − v_i = −2, receding at +2 e.
    let e = vrel[vrel.len() - 1] / v;
    eprintln!(
        "hertz-mindlin (out of tree): duration {duration:.6} vs {want:.6} ({:+.2e}), restitution at e = 1: {e:.8}",
        duration / want - 1.0
    );
    assert!((duration / want - 1.0).abs() < 2e-3, "duration {duration} vs {want}");
    assert!((e - 1.0).abs() < 1e-4, "elastic restitution {e}");
}

/// A particle snapshot of the unit pair: time and, per particle id,
/// position, velocity and angular velocity.
struct PairSnap {
    t: f64,
    x: [[f64; 3]; 2],
    v: [[f64; 3]; 2],
    w: [[f64; 3]; 2],
}

/// Run the unit pair from `pair` (CSV rows) with the Hertz–Mindlin plugin,
/// `keys` appended to its `[collisions]` table (and any table after it),
/// 200 steps of `dt`; returns every particle snapshot.
fn hertz_pair(tmp: &Path, lib: &Path, name: &str, pair: &str, keys: &str, dt: f64) -> Vec<PairSnap> {
    let dir = tmp.join(name);
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("pair.csv"), pair).unwrap();
    std::fs::write(
        dir.join("case.toml"),
        format!(
            "plugins = [\"{}\"]\n{}[time]\ndt = {dt}\nsteps = 200\n[particles]\narrangement = \"file\"\nfile = \"pair.csv\"\n[fluid]\nmodel = \"prescribed\"\n[collisions]\nmodel = \"hertz-mindlin\"\npoisson_ratio = 0.3\n{keys}",
            lib.display(),
            mesoflow_suite::UNIT_PAIR_SCENE
        ),
    )
    .unwrap();
    let out = dir.join("run");
    let o = cli(&[
        "run",
        &dir.join("case.toml").display().to_string(),
        "--out",
        &out.display().to_string(),
        "-q",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    snapshots(&out, "particles")
        .iter()
        .map(|f| {
            let h = hdf5::File::open(f).unwrap();
            let ids = h.dataset("id").unwrap().read_raw::<u64>().unwrap();
            let read = |name: &str| {
                let raw = h.dataset(name).unwrap().read_raw::<f64>().unwrap();
                let mut by_id = [[0.0; 3]; 2];
                for (row, id) in ids.iter().enumerate() {
                    by_id[*id as usize].copy_from_slice(&raw[3 * row..3 * row + 3]);
                }
                by_id
            };
            PairSnap {
                t: h.attr("time").unwrap().read_scalar().unwrap(),
                x: read("position"),
                v: read("velocity"),
                w: read("angular_velocity"),
            }
        })
        .collect()
}

/// Damping and friction of the Hertz–Mindlin template, against
/// computations of our own: (1) a head-on contact at e = 0.7 against the
/// same force law — F = (4/3) E* √R* δ^{3/2} + 2√(5/6) |β| √(S_n m*) δ̇,
/// never attractive — integrated by RK4 at 10⁵ steps per contact (the
/// Tsuji form's actual restitution is not the e it is given, which is why
/// it is computed, not assumed); (2) an impact sliding throughout
/// (tangential speed 3 against 2 normal, μ = 0.1): Coulomb's law makes the
/// tangential impulse μ times the normal one, and each sphere's spin
/// R J_t / I.
fn hertz_damped_and_sliding(tmp: &Path, lib: &Path) {
    // (1) Unit spheres closing at 2, E = 5668 (t_c ≈ 0.1), e = 0.7.
    let end = hertz_pair(
        tmp,
        lib,
        "hertz-damped",
        "x,y,z,u,v,w\n4.3,5.0,5.0,1.0,0.0,0.0\n5.7,5.0,5.0,-1.0,0.0,0.0\n",
        "youngs_modulus = 5668.0\nrestitution = 0.7\nimpact_velocity = 2.0\nsteps_per_collision = 15\n",
        0.002,
    )
    .pop()
    .unwrap();
    let v = end.v;
    let e_run = (v[1][0] - v[0][0]) / 2.0;
    let e_star = 5668.0 / (2.0 * (1.0 - 0.09));
    let (m, r) = (0.5f64, 0.25f64);
    let ln_e = 0.7f64.ln();
    let beta = ln_e / (ln_e * ln_e + std::f64::consts::PI.powi(2)).sqrt();
    let damp = -2.0 * (5.0f64 / 6.0).sqrt() * beta;
    let acc = |d: f64, dd: f64| -> f64 {
        if d <= 0.0 {
            return 0.0;
        }
        let sn = 2.0 * e_star * (r * d).sqrt();
        -((4.0 / 3.0) * e_star * r.sqrt() * d.powf(1.5) + damp * (sn * m).sqrt() * dd).max(0.0) / m
    };
    let (mut d, mut dd, h) = (0.0f64, 2.0f64, 1e-6);
    loop {
        let k1 = (dd, acc(d, dd));
        let k2 = (dd + 0.5 * h * k1.1, acc(d + 0.5 * h * k1.0, dd + 0.5 * h * k1.1));
        let k3 = (dd + 0.5 * h * k2.1, acc(d + 0.5 * h * k2.0, dd + 0.5 * h * k2.1));
        let k4 = (dd + h * k3.1, acc(d + h * k3.0, dd + h * k3.1));
        d += h / 6.0 * (k1.0 + 2.0 * k2.0 + 2.0 * k3.0 + k4.0);
        dd += h / 6.0 * (k1.1 + 2.0 * k2.1 + 2.0 * k3.1 + k4.1);
        if d <= 0.0 && dd < 0.0 {
            break;
        }
    }
    let e_ode = -dd / 2.0;
    eprintln!("hertz-mindlin (out of tree): restitution at e = 0.7: run {e_run:.6}, same force law by RK4 {e_ode:.6}");
    assert!((e_run - e_ode).abs() < 1e-3, "{e_run} vs {e_ode}");
    // (2) Stiff (E × 10⁶: t_c ≈ 4e-4, so the line of centres turns by
    // ~1e-3 rad while they touch), placed so that it is along x at the
    // middle of the contact (t ≈ 0.0102), sliding throughout:
    // v_t = 3 > (7/2) μ (1 + e) v_n = 1.4.
    let end = hertz_pair(
        tmp,
        lib,
        "hertz-sliding",
        "x,y,z,u,v,w\n4.49,5.0153,5.0,1.0,-1.5,0.0\n5.51,4.9847,5.0,-1.0,1.5,0.0\n",
        "youngs_modulus = 5668000000.0\nrestitution = 1.0\nfriction = 0.1\nimpact_velocity = 2.0\nsteps_per_collision = 20\n",
        0.0002,
    )
    .pop()
    .unwrap();
    let (v, w) = (end.v, end.w);
    // Impulses on particle 1 (m = 1): normal −Δu, tangential −Δv.
    let (jn, jt) = (v[1][0] - (-1.0), 1.5 - v[1][1]);
    let spin = (w[1][0].powi(2) + w[1][1].powi(2) + w[1][2].powi(2)).sqrt();
    eprintln!(
        "hertz-mindlin (out of tree): sliding impact: J_t/J_n = {:.6} (mu = 0.1), spin {spin:.6} vs R J_t/I = {:.6}",
        jt / jn,
        0.5 * jt / 0.1
    );
    assert!((jt / jn - 0.1).abs() < 1e-3, "J_t/J_n = {}", jt / jn);
    assert!((spin / (0.5 * jt / 0.1) - 1.0).abs() < 1e-3, "spin {spin}");
}
