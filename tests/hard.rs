//! The hard cases of `cases/hard/` (docs/validation.md, "Hard cases"): each is
//! stable and accurate, or refused with a message naming the limit.

use std::path::PathBuf;

use mesoflow_suite::{cli, column, last_fields, monitor, snapshots, TempCase};

const RHO: f64 = 1000.0; // ρp/ρf; τp = g = ρf = 1

/// A case of `cases/hard/` in a temporary directory, beside its CSV files.
fn hard(name: &str) -> TempCase {
    hard_with(name, |t| t.to_string())
}

fn hard_with(name: &str, edit: impl Fn(&str) -> String) -> TempCase {
    let dir = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/cases/hard"));
    let text = std::fs::read_to_string(dir.join(format!("{name}.toml"))).expect("case");
    let c = TempCase::new(&edit(&text));
    for e in std::fs::read_dir(&dir).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "csv") {
            std::fs::copy(&p, c.dir.path().join(p.file_name().unwrap())).unwrap();
        }
    }
    c
}

fn text_column(dir: &std::path::Path, name: &str) -> Vec<String> {
    let (h, rows) = monitor(dir);
    let i = h.iter().position(|c| c == name).unwrap();
    rows.iter().map(|r| r[i].clone()).collect()
}

fn max_abs(v: &[f64]) -> f64 {
    v.iter().map(|x| x.abs()).fold(0.0, f64::max)
}

#[test]
fn zero_particles_with_every_model_selected() {
    let c = hard("zero-particles");
    c.run(2).expect("run");
    let (u, _) = last_fields(&c.out(), "fluid_velocity");
    let umax = max_abs(&u);
    eprintln!("zero particles: max |u_f| = {umax:e}");
    assert!(umax < 1e-12, "{umax:e}");
    assert!(column(&c.out(), "n_particles").iter().all(|n| *n == 0.0));
    assert!(c.out().join("stats/cit_summary.csv").exists());
}

/// Fluid velocity at its own centre per unit force, for a Gaussian force
/// blob of per-direction variance `s2` in a periodic cube of side `l`,
/// steady Stokes flow, the mean flow removed: (1/V) Σ_k≠0 (1 − kx²/k²)
/// e^(−s2 k²/2)/(μ k²).
fn blob_mobility(l: f64, mu: f64, s2: f64) -> f64 {
    let n = 40i32;
    let dk = 2.0 * std::f64::consts::PI / l;
    let mut sum = 0.0;
    for i in -n..=n {
        for j in -n..=n {
            for k in -n..=n {
                if (i, j, k) == (0, 0, 0) {
                    continue;
                }
                let (kx, ky, kz) = (i as f64 * dk, j as f64 * dk, k as f64 * dk);
                let k2 = kx * kx + ky * ky + kz * kz;
                sum += (1.0 - kx * kx / k2) * (-0.5 * s2 * k2).exp() / (mu * k2);
            }
        }
    }
    sum / l.powi(3)
}

#[test]
fn single_particle_with_every_model_selected() {
    let c = hard("single-particle");
    c.run(2).expect("run");
    let out = c.out();
    let (t, m, g) = (
        column(&out, "time"),
        column(&out, "mixture_momentum_x"),
        column(&out, "body_force_x"),
    );
    // Bookkeeping: d/dt (mixture momentum) = ρmix g − G, step by step.
    let dp: f64 = 18.0 / RHO;
    let ap = std::f64::consts::PI / 6.0 * dp.powi(3); // V = 1
    let rho_mix = RHO * ap + (1.0 - ap);
    let mut worst: f64 = 0.0;
    for i in 1..t.len() {
        let rate = (m[i] - m[i - 1]) / (t[i] - t[i - 1]);
        worst = worst.max((rate - (-rho_mix - g[i])).abs() / rho_mix);
    }
    eprintln!("single particle: momentum bookkeeping error / (rho_mix g) = {worst:e}");
    assert!(worst < 1e-10, "{worst:e}");
    // The particle's own wake: the fluid it sees moves with it, a fraction
    // s = uf@p/(up − uf@p) of its slip (the self-induced velocity of
    // point-particle methods). Independent estimate: steady Stokes flow of
    // the force spread by the coupling kernel (variance σ² of the 8 d_p
    // Gaussian, trilinear deposition included, plus Δx²/6 of the trilinear
    // interpolation) in the periodic box, the mean removed, times the
    // drag per unit slip m/τp. It neglects the inertia of the wake
    // (Re = 1 on d_p, ~3 on σ), the implicit filter's non-Gaussian kernel
    // (N = 1) and the discrete operators, and the wake is still growing
    // at t = 3 τp: 15% covers these (measured: 10% below).
    let (up, uf) = (column(&out, "up_mean_x"), column(&out, "uf_at_p_mean_x"));
    let n = up.len() - 1;
    let s = uf[n] / (up[n] - uf[n]);
    let dx = 1.0 / 24.0;
    let sigma2 = (8.0 * dp / (8.0f64 * 2f64.ln()).sqrt()).powi(2) + dx * dx / 6.0;
    let mass = RHO * ap;
    let s_est = mass * blob_mobility(1.0, dp /* ν = d_p/Re, ρf = 1 */, sigma2);
    eprintln!(
        "single particle: self-induced slip fraction s = {s:.4} at t = {:.1}, Stokes-blob estimate {s_est:.4}; up = {:.4} (vt = {:.4})",
        t[n],
        up[n],
        -(1.0 - 1.0 / RHO)
    );
    assert!((s / s_est - 1.0).abs() < 0.15, "s = {s}, estimate {s_est}");
}

#[test]
fn dense_cluster_is_stable_and_the_coupling_limit_binds() {
    let c = hard("dense-cluster");
    c.run(2).expect("run");
    let out = c.out();
    let af_min = column(&out, "alpha_f_min");
    let amin = af_min.iter().cloned().fold(1.0, f64::min);
    eprintln!(
        "dense cluster: smallest alpha_f {amin:.3} (local alpha_p {:.3})",
        1.0 - amin
    );
    assert!(amin < 0.55, "the cluster is not resolved: alpha_f >= {amin}");
    let src = text_column(&out, "dt_source");
    assert!(src.iter().skip(1).all(|s| s.contains("two-way coupling")), "{src:?}");
    let m = max_abs(&column(&out, "mixture_momentum_x"));
    // Scale: ρp N Vp/V τp g = 0.0242 × 1000 ≈ 24.
    eprintln!("dense cluster: max |mixture momentum| = {m:e}");
    assert!(m < 1e-12 * 24.0, "{m:e}");
    let ov = column(&out, "max_overlap").iter().cloned().fold(0.0, f64::max);
    eprintln!("dense cluster: largest overlap {ov:.2e} d_p");
    assert!(ov < 0.05, "{ov}");
    // A fixed step above the explicit coupling's stability limit is refused.
    let c = hard_with("dense-cluster", |t| t.replace("cfl = 0.5", "dt = 4e-3"));
    let e = format!("{:#}", c.run(1).unwrap_err());
    eprintln!("dense cluster, dt = 4e-3: {e}");
    assert!(
        e.contains("time.dt: 0.004 exceeds the stability limit") && e.contains("explicit two-way coupling"),
        "{e}"
    );
}

#[test]
fn stiff_springs_collide_inside_one_step_with_the_exact_restitution() {
    let c = hard("stiff-springs");
    c.run(1).expect("run");
    let ke = column(&c.out(), "ke_p");
    let e = (ke[ke.len() - 1] / ke[0]).sqrt();
    eprintln!(
        "stiff springs: e = {e:.15} (0.9), particle sub-steps {:?}",
        column(&c.out(), "n_substeps")
    );
    assert!((e - 0.9).abs() < 1e-12, "{e}");
    assert!(column(&c.out(), "n_substeps").iter().all(|n| *n == 1.0));
}

#[test]
fn dt_at_the_coupling_limit_is_refused_and_the_cfl_rule_is_exact_in_the_steady_state() {
    let c = hard("coupling-limit");
    let e = format!("{:#}", c.run(1).unwrap_err());
    eprintln!("coupling limit: {e}");
    assert!(
        e.contains("time.dt: 0.0198 exceeds")
            && e.contains("two-way coupling without overshoot")
            && e.contains("amplification -0.980"),
        "{e}"
    );
    // Without dt the cfl rule picks the bound itself (x = 1: the
    // homogeneous part of the slip is gone after one step).
    let c = hard_with("coupling-limit", |t| t.replace("dt = 0.0198", ""));
    c.run(1).expect("run");
    let out = c.out();
    let (up, uf) = (column(&out, "up_mean_x"), column(&out, "uf_mean_x"));
    let ap = 1.0 - column(&out, "alpha_f_min")[0];
    let af = 1.0 - ap;
    let phi = RHO * ap / af;
    let w_inf = (RHO * ap + af) * (1.0 - 1.0 / RHO) / (1.0 + phi);
    let w: Vec<f64> = uf.iter().zip(&up).map(|(f, p)| f - p).collect();
    let after: f64 = w[2..].iter().map(|w| (w - w_inf).abs()).fold(0.0, f64::max) / w_inf;
    eprintln!(
        "coupling limit, cfl rule: dt = {:.4e}, w/w_inf after step 1: {:.4}, from step 2 on within {after:.1e}",
        column(&out, "dt")[1],
        w[1] / w_inf
    );
    assert!(after < 1e-12, "{after:e}");
    assert!(text_column(&out, "dt_source")[1].contains("without overshoot"));
}

/// Of a mass-loading-100 run: φ, the final slip at the particles over the
/// uniform suspension's w∞, the largest |mixture momentum| over
/// ρp αp τp g, and the largest overlap.
fn suspension_slip(out: &std::path::Path) -> (f64, f64, f64, f64) {
    let ap = 1.0 / 11.0;
    let af = 1.0 - ap;
    let phi = RHO * ap / af;
    let w_inf = (RHO * ap + af) * (1.0 - 1.0 / RHO) / (1.0 + phi);
    let (up, ufp) = (column(out, "up_mean_x"), column(out, "uf_at_p_mean_x"));
    let n = up.len() - 1;
    let m = max_abs(&column(out, "mixture_momentum_x")) / (RHO * ap);
    let ov = column(out, "max_overlap").iter().cloned().fold(0.0, f64::max);
    (phi, (ufp[n] - up[n]) / w_inf, m, ov)
}

#[test]
fn mass_loading_100_is_stable_and_reaches_the_suspension_slip() {
    let c = hard("mass-loading-100");
    c.run(2).expect("run");
    let (phi, w, m, ov) = suspension_slip(&c.out());
    eprintln!("mass loading {phi:.1}: slip at the particles / w_inf = {w:.5}; max |mixture momentum| / (rho_p alpha_p tau_p g) = {m:e}");
    // Random, colliding particles are not the uniform suspension: the
    // slip differs from w_inf by what the particles' arrangement does
    // (measured 0.1%), not by the coupling.
    assert!((w - 1.0).abs() < 0.01, "{w}");
    assert!(m < 1e-12, "{m:e}");
    assert!(ov < 0.05, "{ov}");
}

/// The same suspension with the gas responding over each step
/// (`fluid_response = "local"`, docs/coupling.md), the viscous term
/// implicit and cfl 0.9: after its first (frozen) step nothing but the
/// particle CFL bounds Δt, and the run takes steps 8.5 times the frozen
/// gas's stability limit at the mean loading, where the frozen gas would
/// diverge.
#[test]
fn mass_loading_100_with_the_local_response_is_stable_far_beyond_the_frozen_limit() {
    let c = hard_with("mass-loading-100", |t| {
        t.replace("cfl = 0.5", "cfl = 0.9")
            .replace(
                "body_force = \"mixture\"",
                "body_force = \"mixture\"\nfluid_response = \"local\"",
            )
            .replace("model = \"vfns\"", "model = \"vfns\"\nviscous = \"implicit\"")
            .replace("monitor_every = 2", "monitor_every = 1")
    });
    c.run(2).expect("run");
    let out = c.out();
    let (phi, w, m, ov) = suspension_slip(&out);
    // The frozen gas's stability limit, (1 + φ)(1 − e^(−βΔt)) ≤ 2 (β = 1/τp).
    let frozen = -(-2.0 / (1.0 + phi)).ln_1p();
    let dt_max = column(&out, "dt").iter().cloned().fold(0.0, f64::max);
    eprintln!(
        "local response, mass loading {phi:.1}: largest dt {dt_max:.4} = {:.1} x the frozen limit {frozen:.4}; slip / w_inf = {w:.4}; max |mixture momentum| = {m:e}",
        dt_max / frozen
    );
    assert!(dt_max > 5.0 * frozen, "{dt_max} against {frozen}");
    // Stable, and within 3% of the uniform suspension's slip (measured
    // 2.3% after steps of 0.17 τp; the frozen gas at cfl 0.5 gives 0.02%).
    assert!((w - 1.0).abs() < 0.03, "{w}");
    assert!(m < 1e-12, "{m:e}");
    assert!(ov < 0.05, "{ov}");
}

#[test]
fn particles_on_faces_on_the_boundary_and_at_one_point() {
    let c = hard("faces-and-boundary");
    let dirs = c.run_on_one_and_two_threads();
    assert_eq!(
        std::fs::read(dirs[0].join("monitor.csv")).unwrap(),
        std::fs::read(dirs[1].join("monitor.csv")).unwrap(),
        "monitor.csv differs between 1 and 2 threads"
    );
    let out = &dirs[0];
    // Deposition and filter conserve the particle volume, every snapshot.
    let dp: f64 = 18.0 / RHO;
    let (l, n) = (0.5f64, 9.0);
    let want = n * std::f64::consts::PI / 6.0 * dp.powi(3);
    let files = snapshots(out, "fields");
    assert!(files.len() >= 3);
    for f in &files {
        let h = hdf5::File::open(f).unwrap();
        let a = h.dataset("alpha_p").unwrap().read_raw::<f64>().unwrap();
        let got = a.iter().sum::<f64>() * l.powi(3) / a.len() as f64;
        assert!(((got - want) / want).abs() < 1e-12, "{}: {got} vs {want}", f.display());
    }
    let pfiles = snapshots(out, "particles");
    for f in &pfiles {
        let h = hdf5::File::open(f).unwrap();
        let x = h.dataset("position").unwrap().read_raw::<f64>().unwrap();
        assert!(
            x.iter().all(|v| (0.0..l).contains(v)),
            "{}: a position outside [0, L)",
            f.display()
        );
    }
    // The row on the far face (x = L) is the image of x = 0; a row
    // beyond it is refused, naming the file and line.
    let bad = hard("faces-and-boundary");
    let csv = bad.dir.path().join("faces.csv");
    let text = std::fs::read_to_string(&csv)
        .unwrap()
        .replace("0.5,0.5,0.1", "0.5000001,0.5,0.1");
    std::fs::write(&csv, text).unwrap();
    let o = cli(&["check", &bad.file.display().to_string()]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(
        e.contains("faces.csv:10: x = 0.5000001 is outside the domain [0, 0.5]"),
        "{e}"
    );
}
