//! The vfns fluid solver on the decaying Taylor–Green vortex
//! (docs/validation.md, "Taylor–Green vortex"): u = U sin x cos y F, v = −U cos x sin y F,
//! F = e^(−2νt), in a 2π-periodic box.

use std::f64::consts::PI;

use mesoflow_suite::{column, last_fields, TempCase};

const NU: f64 = 0.1;
const END: f64 = 1.0;

fn case(n: usize, time: &str) -> TempCase {
    case_with(n, time, NU, END, "")
}

/// The vortex with viscosity `nu` to `end`, `fluid` appended to the
/// `[fluid]` table.
fn case_with(n: usize, time: &str, nu: f64, end: f64, fluid: &str) -> TempCase {
    TempCase::new(&format!(
        r#"
[scene]
units = "si"
rho_p = 1000.0
rho_f = 1.0
d_p = 0.01
nu = {nu}
g = 0.0
n_particles = 0
domain = [{l}, {l}, {lz}]
[mesh]
cells = [{n}, {n}, 1]
[time]
{time}
end = {end}
[coupling]
mode = "two-way"
body_force = "none"
[fluid]
model = "vfns"
initial = "taylor-green"
amplitude = 1.0
{fluid}
[output]
fields_every = 0
"#,
        l = 2.0 * PI,
        lz = 2.0 * PI / n as f64,
    ))
}

/// Relative L2 error of the final cell-centred velocity against the
/// analytic vortex, and the field itself.
fn error(n: usize, time: &str) -> (f64, Vec<f64>) {
    error_with(n, time, NU, END, "", false)
}

/// [`error`] for [`case_with`]; against the semi-discrete vortex (decay
/// e^(−2ν k²_eff t), k²_eff = (4/h²) sin²(h/2), the mesh's own rate: what
/// is left is the time integration's error) if `semi_discrete`.
fn error_with(n: usize, time: &str, nu: f64, end: f64, fluid: &str, semi_discrete: bool) -> (f64, Vec<f64>) {
    let c = case_with(n, time, nu, end, fluid);
    c.run(2).expect("run");
    let (u, shape) = last_fields(&c.out(), "fluid_velocity");
    assert_eq!(shape, vec![1, n, n, 3]);
    let h = 2.0 * PI / n as f64;
    let k2 = if semi_discrete {
        4.0 / (h * h) * (h / 2.0).sin().powi(2)
    } else {
        1.0
    };
    let f = (-2.0 * nu * k2 * end).exp();
    let (mut e2, mut n2) = (0.0, 0.0);
    for j in 0..n {
        for i in 0..n {
            let (x, y) = ((i as f64 + 0.5) * h, (j as f64 + 0.5) * h);
            let exact = [x.sin() * y.cos() * f, -x.cos() * y.sin() * f];
            for c in 0..2 {
                let d = u[3 * (i + n * j) + c] - exact[c];
                e2 += d * d;
                n2 += exact[c] * exact[c];
            }
        }
    }
    ((e2 / n2).sqrt(), u)
}

#[test]
fn second_order_in_space() {
    // Δt ∝ Δx² (viscous limit): the time error is O(Δx⁴).
    let e: Vec<f64> = [16, 32, 64].iter().map(|&n| error(n, "cfl = 0.25").0).collect();
    eprintln!("taylor-green L2 errors at 16, 32, 64 cells: {e:?}");
    for k in 0..2 {
        let order = (e[k] / e[k + 1]).log2();
        assert!((order - 2.0).abs() < 0.1, "spatial order {order}: errors {e:?}");
    }
}

#[test]
fn second_order_in_time() {
    // Same mesh; errors against a run with a 16x smaller step.
    let (_, reference) = error(32, "dt = 0.0025");
    let diffs: Vec<f64> = [0.04, 0.02, 0.01]
        .iter()
        .map(|dt| {
            let (_, u) = error(32, &format!("dt = {dt}"));
            let num: f64 = u.iter().zip(&reference).map(|(a, b)| (a - b) * (a - b)).sum();
            let den: f64 = reference.iter().map(|a| a * a).sum();
            (num / den).sqrt()
        })
        .collect();
    eprintln!("taylor-green differences at dt = 0.04, 0.02, 0.01: {diffs:?}");
    for k in 0..2 {
        let order = (diffs[k] / diffs[k + 1]).log2();
        assert!(
            (order - 2.0).abs() < 0.15,
            "temporal order {order}: differences {diffs:?}"
        );
    }
}

#[test]
fn energy_decays_at_the_semi_discrete_rate_and_the_flux_stays_solenoidal() {
    let n = 32;
    let c = case(n, "cfl = 0.5");
    c.run(1).expect("run");
    let t = column(&c.out(), "time");
    let ke = column(&c.out(), "fluid_ke");
    let div = column(&c.out(), "fluid_max_div_error");
    let h = 2.0 * PI / n as f64;
    let k2_eff = 4.0 / (h * h) * (h / 2.0).sin().powi(2);
    let predicted = 4.0 * NU * k2_eff;
    let last = t.len() - 1;
    let measured = -(ke[last] / ke[1]).ln() / (t[last] - t[1]);
    eprintln!(
        "taylor-green energy decay rate {measured} vs semi-discrete {predicted} (rel {:e}); max div error {:e}",
        (measured - predicted) / predicted,
        div[1..].iter().cloned().fold(0.0, f64::max)
    );
    assert!(
        ((measured - predicted) / predicted).abs() < 0.01,
        "decay rate {measured} vs semi-discrete {predicted}"
    );
    // After each projection: |∇·m − D| < 1e-12 U/Δx (U = 1).
    let worst = div[1..].iter().cloned().fold(0.0, f64::max);
    assert!(worst < 1e-12 / h, "max divergence error {worst:e}");
}

/// The implicit viscous term (`viscous = "implicit"`) of both integrators
/// at ν = 1 on 32² cells, where the explicit viscous limit is
/// h²/(6ν) = 6.4e-3: stable at Δt = 0.1 (15.6 times it), within 2% of
/// the semi-discrete vortex there (Heun 1.5e-2, RK3 1.4e-2), and second
/// order in time at Δt = 0.05, 0.025, 0.0125 (7.8, 3.9 and 2 times the
/// explicit limit; differences from a run at Δt = 0.1/32 of the same
/// scheme): measured orders 2.02, 1.92 (Heun) and 2.16, 2.17 (RK3, whose
/// own third-order error mixes with the filter's second-order one).
#[test]
fn implicit_viscous_taylor_green_far_above_the_explicit_limit() {
    let (nu, end) = (1.0, 0.5);
    for int in ["heun", "rk3"] {
        let fluid = format!("integrator = \"{int}\"\nviscous = \"implicit\"");
        let (_, reference) = error_with(32, "dt = 0.003125", nu, end, &fluid, true);
        let runs: Vec<(f64, Vec<f64>)> = [0.1, 0.05, 0.025, 0.0125]
            .iter()
            .map(|dt| error_with(32, &format!("dt = {dt}"), nu, end, &fluid, true))
            .collect();
        let diffs: Vec<f64> = runs
            .iter()
            .map(|(_, u)| {
                let num: f64 = u.iter().zip(&reference).map(|(a, b)| (a - b) * (a - b)).sum();
                let den: f64 = reference.iter().map(|a| a * a).sum();
                (num / den).sqrt()
            })
            .collect();
        eprintln!(
            "{int}, implicit viscous: error against the semi-discrete vortex at dt = 0.1: {:.3e}; differences from dt = 0.003125 at dt = 0.1, 0.05, 0.025, 0.0125: {diffs:?}",
            runs[0].0
        );
        // The vortex has decayed by e⁻¹ over the run.
        assert!(runs[0].0 < 2e-2, "{int}: error {} at dt = 0.1", runs[0].0);
        for k in 1..3 {
            let order = (diffs[k] / diffs[k + 1]).log2();
            assert!(
                (1.85..2.3).contains(&order),
                "{int}: temporal order {order}: differences {diffs:?}"
            );
        }
    }
}
