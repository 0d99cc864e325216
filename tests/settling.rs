//! Stokes settling, one way, in a gas at rest (docs/validation.md, "Stokes settling"):
//! v(t) = τp g (1 − e^(−t/τp)). With τp = g = 1 every particle follows it.

use mesoflow_suite::{column, TempCase};

fn case(dt: f64, end: f64, integrator: &str, extra_fluid: &str, velocity: f64) -> TempCase {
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
integrator = "{integrator}"
velocity = [{velocity}, 0.0, 0.0]
[fluid]
model = "prescribed"
flow = "rest"
{extra_fluid}
[drag]
model = "stokes"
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
