//! Two-way coupling in a homogeneous suspension (docs/validation.md,
//! "Homogeneous suspension (two-way coupling)"):
//! particles on a lattice at the cell centres, gas at rest, gravity on at
//! t = 0. The analytic transients of both body-force modes, the exact
//! momentum bookkeeping, the gas at rest to round-off when its mean
//! momentum is held at zero, and thread-count independence.

use mesoflow_suite::{column, last_fields, TempCase};

const RHO: f64 = 1000.0; // ρp/ρf, ρf = τp = g = 1
const AP: f64 = 0.01;

fn suspension(body: &str, dt: f64, end: f64, extra: &str) -> TempCase {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/cases/suspension.toml"))
        .expect("cases/suspension.toml")
        .replace("body_force = \"mixture\"", &format!("body_force = \"{body}\""))
        .replace("dt = 2e-4", &format!("dt = {dt}"))
        .replace("end = 0.3", &format!("end = {end}"))
        .replace("monitor_every = 10", &format!("monitor_every = 1\n{extra}"));
    TempCase::new(&text)
}

#[test]
fn mixture_momentum_held_zero_slip_relaxes_with_tau_p_over_one_plus_phi() {
    let af = 1.0 - AP;
    let phi = RHO * AP / af;
    let rho_mix = RHO * AP + af;
    // w∞ = −τp G (1/ρf − 1/ρp)/(1 + φ), G = ρmix g, g = −1 along x.
    let w_inf = rho_mix * (1.0 - 1.0 / RHO) / (1.0 + phi);
    let t_rel = 1.0 / (1.0 + phi);
    let c = suspension("mixture", 2e-4, 3.0 * t_rel, "");
    c.run(2).expect("run");
    let (t, up, uf) = (
        column(&c.out(), "time"),
        column(&c.out(), "up_mean_x"),
        column(&c.out(), "uf_mean_x"),
    );
    let mut worst: f64 = 0.0;
    for i in 1..t.len() {
        let exact = w_inf * (1.0 - (-(1.0 + phi) * t[i]).exp());
        worst = worst.max(((uf[i] - up[i]) - exact).abs() / w_inf);
    }
    eprintln!("mixture mode: max |w - w_exact| / w_inf = {worst:e} over t < 3 tau_p/(1+phi)");
    assert!(worst < 5e-3, "{worst}");
    // Bookkeeping: the mixture momentum stays zero (scale ρp αp τp g = 10).
    let m = column(&c.out(), "mixture_momentum_x");
    let worst_m = m.iter().map(|v| v.abs()).fold(0.0, f64::max) / (RHO * AP);
    eprintln!("mixture mode: max |mixture momentum| / (rho_p alpha_p tau_p g) = {worst_m:e}");
    assert!(worst_m < 1e-10, "{worst_m:e}");
    // The mean pressure gradient is ρmix g.
    let g = column(&c.out(), "body_force_x");
    assert!(
        ((g[g.len() - 1] + rho_mix) / rho_mix).abs() < 1e-12,
        "{}",
        g[g.len() - 1]
    );
}

#[test]
fn fluid_momentum_held_zero_gas_stays_at_rest_and_particles_relax_with_alpha_f_tau_p() {
    let af = 1.0 - AP;
    let up_inf = -af * (1.0 - 1.0 / RHO);
    let c = suspension("fluid", 1e-3, 3.0 * af, "fields_every = 500");
    c.run(2).expect("run");
    let (t, up) = (column(&c.out(), "time"), column(&c.out(), "up_mean_x"));
    let mut worst: f64 = 0.0;
    for i in 1..t.len() {
        let exact = up_inf * (1.0 - (-t[i] / af).exp());
        worst = worst.max((up[i] - exact).abs() / up_inf.abs());
    }
    eprintln!("fluid mode: max |up - up_exact| / |up_inf| = {worst:e}; up_inf = {up_inf}");
    assert!(worst < 5e-3, "{worst}");
    assert!((up[up.len() - 1] - up_inf * (1.0 - (-3.0f64).exp())).abs() < 5e-3);
    // The gas at rest everywhere, to round-off, in every snapshot.
    let (u, _) = last_fields(&c.out(), "fluid_velocity");
    let umax = u.iter().map(|v| v.abs()).fold(0.0, f64::max);
    eprintln!("fluid mode: max |u_f| in the last snapshot = {umax:e}");
    assert!(umax < 1e-12, "{umax:e}");
    // Bookkeeping: d/dt (mixture momentum) = ρmix g − G, step by step.
    let m = column(&c.out(), "mixture_momentum_x");
    let g = column(&c.out(), "body_force_x");
    let rho_mix = RHO * AP + af;
    let mut worst_b: f64 = 0.0;
    for i in 1..t.len() {
        let rate = (m[i] - m[i - 1]) / (t[i] - t[i - 1]);
        let want = -rho_mix - g[i];
        worst_b = worst_b.max((rate - want).abs() / rho_mix);
    }
    eprintln!("fluid mode: momentum bookkeeping error / (rho_mix g) = {worst_b:e}");
    assert!(worst_b < 1e-10, "{worst_b:e}");
}

#[test]
fn coupled_runs_are_bitwise_identical_on_one_and_two_threads() {
    // Random particles with fluctuations: deposition, filter, exchange and
    // the fluid solver all carry structure.
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/cases/suspension.toml"))
        .unwrap()
        .replace("n_particles = 512", "n_particles = 3000")
        .replace("cells = [8, 8, 8]", "cells = [12, 12, 12]")
        .replace(
            "arrangement = \"lattice\"",
            "arrangement = \"random\"\nfluctuation = 0.5",
        )
        .replace("end = 0.3", "end = 0.02")
        .replace("dt = 2e-4", "dt = 1e-3")
        .replace(
            "monitor_every = 10",
            "monitor_every = 1\nfields_every = 10\nparticles_every = 10",
        );
    let c = TempCase::new(&text);
    let dirs = c.run_on_one_and_two_threads();
    assert_eq!(
        std::fs::read(dirs[0].join("monitor.csv")).unwrap(),
        std::fs::read(dirs[1].join("monitor.csv")).unwrap(),
        "monitor.csv differs between 1 and 2 threads"
    );
    for name in ["alpha_p", "alpha_f", "fluid_velocity"] {
        let (a, _) = last_fields(&dirs[0], name);
        let (b, _) = last_fields(&dirs[1], name);
        assert!(
            a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()),
            "{name} differs between 1 and 2 threads"
        );
        assert!(
            a.iter().any(|v| *v != a[0]),
            "{name} is uniform: the comparison says little"
        );
    }
}

/// The suspension with `[coupling] fluid_response = "local"` (the line
/// goes in after body_force's value).
fn suspension_local(body: &str, dt: f64, end: f64) -> TempCase {
    suspension(&format!("{body}\"\nfluid_response = \"local"), dt, end, "")
}

/// Time, slip uf − up and mean particle velocity along x, per monitor row.
fn slip_rows(c: &TempCase) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let (t, up, uf) = (
        column(&c.out(), "time"),
        column(&c.out(), "up_mean_x"),
        column(&c.out(), "uf_mean_x"),
    );
    let w = uf.iter().zip(&up).map(|(f, p)| f - p).collect();
    (t, w, up)
}

#[test]
fn local_fluid_response_relaxes_a_suspension_exactly_after_its_first_step() {
    // docs/coupling.md: with the mixture momentum held at zero the slip
    // relaxes at (1 + φ)/τp. The first step has no gas history and is
    // frozen; every later step takes the homogeneous suspension exactly, so
    // the first step's error then decays as the slip itself does.
    let af = 1.0 - AP;
    let phi = RHO * AP / af;
    let rho_mix = RHO * AP + af;
    let w_inf = rho_mix * (1.0 - 1.0 / RHO) / (1.0 + phi);
    let kappa = 1.0 + phi;
    // (1 + φ) β Δt = 0.33: the frozen gas errs by ~6% of w∞ here.
    let dt = 0.03;
    let c = suspension_local("mixture", dt, 0.6);
    c.run(2).expect("run");
    let (t, w, _) = slip_rows(&c);
    let mut worst: f64 = 0.0;
    for i in 2..t.len() {
        let exact = w_inf + (w[1] - w_inf) * (-kappa * (t[i] - t[1])).exp();
        worst = worst.max((w[i] - exact).abs() / w_inf);
    }
    eprintln!("local response, dt = {dt}: max |w - w_exact from step 1| / w_inf = {worst:e}");
    assert!(worst < 1e-9, "{worst:e}");
    // Momentum is still exchanged exactly.
    let m = column(&c.out(), "mixture_momentum_x");
    let worst_m = m.iter().map(|v| v.abs()).fold(0.0, f64::max) / (RHO * AP);
    assert!(worst_m < 1e-10, "{worst_m:e}");
    // The frozen gas at the same step, for contrast: its error grows over
    // the first steps to several percent.
    let f = suspension("mixture", dt, 0.6, "");
    f.run(2).expect("run");
    let (tf, wf, _) = slip_rows(&f);
    let frozen = (1..tf.len())
        .map(|i| (wf[i] - w_inf * (1.0 - (-kappa * tf[i]).exp())).abs() / w_inf)
        .fold(0.0, f64::max);
    let local = (1..t.len())
        .map(|i| (w[i] - w_inf * (1.0 - (-kappa * t[i]).exp())).abs() / w_inf)
        .fold(0.0, f64::max);
    eprintln!("dt = {dt}: max slip error / w_inf: frozen {frozen:e}, local {local:e}");
    assert!(
        frozen > 0.03 && local < 0.75 * frozen,
        "frozen {frozen:e}, local {local:e}"
    );
    // What remains is the first step's error, second order in Δt.
    let error = |dt: f64| {
        let c = suspension_local("mixture", dt, 3.0 / kappa);
        c.run(2).expect("run");
        let (t, w, _) = slip_rows(&c);
        (1..t.len())
            .map(|i| (w[i] - w_inf * (1.0 - (-kappa * t[i]).exp())).abs() / w_inf)
            .fold(0.0, f64::max)
    };
    let e: Vec<f64> = [4e-3, 2e-3, 1e-3].into_iter().map(error).collect();
    let orders = [(e[0] / e[1]).log2(), (e[1] / e[2]).log2()];
    eprintln!("local response: max slip error / w_inf at dt = 4e-3, 2e-3, 1e-3: {e:?}; orders {orders:.3?}");
    for p in orders {
        assert!((p - 2.0).abs() < 0.1, "measured order {p} (errors {e:?})");
    }
}

#[test]
fn local_fluid_response_with_the_gas_momentum_held_gives_the_frozen_answer() {
    // With the mean gas momentum held at zero the homogeneous gas cannot
    // move: only deviations from the mean state respond (docs/coupling.md),
    // and a lattice suspension has none. The local model then takes the
    // steps the frozen gas takes, to round-off, at a step where the
    // response would otherwise matter ((1 + φ) β Δt = 0.22).
    let dt = 0.02;
    let local = suspension_local("fluid", dt, 1.0);
    local.run(2).expect("run");
    let frozen = suspension("fluid", dt, 1.0, "");
    frozen.run(2).expect("run");
    let (_, _, ul) = slip_rows(&local);
    let (_, _, uz) = slip_rows(&frozen);
    assert_eq!(ul.len(), uz.len());
    let worst = ul.iter().zip(&uz).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
    eprintln!("gas held, dt = {dt}: max |up(local) - up(frozen)| = {worst:e} (up_inf ~ 0.99)");
    assert!(worst < 1e-12, "{worst:e}");
}
