//! Stokes settling, one way, in a gas at rest (docs/validation.md, "Stokes settling"):
//! v(t) = τp g (1 − e^(−t/τp)). With τp = g = 1 every particle follows it.

use mesoflow_suite::{column, TempCase};

fn case(dt: f64, end: f64, integrator: &str, extra_fluid: &str, velocity: f64) -> TempCase {
    settling(
        dt,
        end,
        &format!("integrator = \"{integrator}\"\nvelocity = [{velocity}, 0.0, 0.0]"),
        &format!("flow = \"rest\"\n{extra_fluid}"),
        "",
    )
}

/// Eight particles (τp = g = 1, gravity along −x) in a prescribed gas with
/// Stokes drag: the `[particles]` and `[fluid]` entries and any further
/// tables as given.
fn settling(dt: f64, end: f64, particles: &str, fluid: &str, tables: &str) -> TempCase {
    TempCase::new(&format!(
        r#"
[scene]
units = "dimensionless"
density_ratio = 1000.0
reynolds = 1.0
n_particles = 8
domain = [1.0, 1.0, 1.0]
gravity_direction = [-1.0, 0.0, 0.0]
[mesh]
cells = [4, 4, 4]
[time]
dt = {dt}
end = {end}
[particles]
{particles}
[fluid]
model = "prescribed"
{fluid}
[drag]
model = "stokes"
{tables}
[output]
particles_every = 0
"#
    ))
}

/// Largest |v_num(t) − v_exact(t)| / (τp g) over the monitor, and the
/// monitor's length.
fn max_error(c: &TempCase, vt: f64, v0: f64) -> (f64, usize) {
    c.run(1).expect("run");
    let t = column(&c.out(), "time");
    let v = column(&c.out(), "up_mean_x");
    let err = t
        .iter()
        .zip(&v)
        .map(|(t, v)| {
            // Gravity points along −x.
            let exact = -vt + (v0 + vt) * (-t).exp();
            (v - exact).abs() / vt
        })
        .fold(0.0, f64::max);
    (err, t.len())
}

#[test]
fn exponential_integrator_is_exact_at_any_dt() {
    for dt in [0.01, 0.1, 1.0, 10.0] {
        let c = case(dt, 40.0, "exponential", "", 0.0);
        let (err, rows) = max_error(&c, 1.0, 0.0);
        assert!(rows >= 5, "dt = {dt}: {rows} monitor rows");
        assert!(err < 1e-12, "dt = {dt}: max relative error {err:e}");
    }
}

#[test]
fn rk2_is_second_order_and_accurate_at_tau_p_over_20() {
    let mut errs = Vec::new();
    for dt in [0.1, 0.05, 0.025] {
        let (err, _) = max_error(&case(dt, 5.0, "rk2", "", 0.0), 1.0, 0.0);
        errs.push(err);
    }
    assert!(errs[1] < 1e-3, "rk2 error at dt = tau_p/20: {:e}", errs[1]);
    for k in 0..2 {
        let order = (errs[k] / errs[k + 1]).log2();
        assert!((order - 2.0).abs() < 0.1, "observed order {order} from {errs:?}");
    }
}

#[test]
fn rk2_steady_state_is_exact() {
    // Start at the terminal velocity: drag and gravity balance exactly.
    let (err, _) = max_error(&case(0.05, 5.0, "rk2", "", -1.0), 1.0, -1.0);
    assert!(err < 1e-12, "{err:e}");
}

#[test]
fn hydrostatic_pressure_gives_buoyant_terminal_velocity() {
    // ∇p = ρf g: terminal velocity τp g (1 − ρf/ρp).
    let c = case(0.5, 40.0, "exponential", "hydrostatic = true", 0.0);
    let (err, _) = max_error(&c, 1.0 - 1e-3, 0.0);
    assert!(err < 1e-12, "{err:e}");
}

#[test]
fn rk2_beyond_its_drag_limit_is_refused_with_the_limit() {
    let c = case(2.5, 10.0, "rk2", "", 0.0);
    let e = format!("{:#}", c.run(1).unwrap_err());
    assert!(
        e.contains("time.dt: 2.5 exceeds the stability limit 2 set by explicit drag"),
        "{e}"
    );
    assert!(e.contains("case.toml:12:6"), "{e}");
}

/// `fluid_sampling = "step"` holds the fluid sampled at the start of each
/// fluid step over its particle sub-steps (here 10, from the collision
/// limit). In a uniform gas that is the gas at every position, so the
/// relaxation toward it stays exact, v(t) = U − τp g + (v0 − U + τp g) e^(−t/τp),
/// and the run is the same to the bit as sampling at every sub-step.
#[test]
fn fluid_sampled_once_per_step_is_exact_in_a_uniform_gas() {
    let run = |sampling: &str| {
        let c = settling(
            0.1,
            8.0,
            &format!("arrangement = \"lattice\"\nfluid_sampling = \"{sampling}\""),
            "flow = \"uniform\"\nvelocity = [0.5, 0.2, 0.0]",
            "[collisions]\nmodel = \"soft-sphere\"\nrestitution = 0.9\ntau_col = 0.05\nsteps_per_collision = 5",
        );
        c.run(1).expect("run");
        c
    };
    let (each, once) = (run("sub-step"), run("step"));
    let n_sub = column(&once.out(), "n_substeps");
    assert!(n_sub.iter().skip(1).all(|&n| n == 10.0), "sub-steps {n_sub:?}");
    let t = column(&once.out(), "time");
    for (name, gas, g) in [("up_mean_x", 0.5, -1.0), ("up_mean_y", 0.2, 0.0)] {
        let v = column(&once.out(), name);
        let err = t
            .iter()
            .zip(&v)
            .map(|(t, v)| (v - (gas + g + (-gas - g) * (-t).exp())).abs())
            .fold(0.0, f64::max);
        assert!(err < 1e-12, "{name}: max error {err:e} against the exact relaxation");
    }
    let read = |c: &TempCase| std::fs::read(c.out().join("monitor.csv")).expect("monitor");
    assert_eq!(read(&each), read(&once), "the two samplings differ in a uniform gas");
}
