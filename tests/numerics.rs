//! The coupled step's numerics against independent answers
//! (docs/validation.md, "Time-step limits and stability", "Coupling order
//! in Δt", "Binary collision", "Simultaneous contacts"): the fluid velocity
//! each particle is handed, the contact-start root, the fluid solver's
//! stability limit with αf and with convection, the first-order coupling,
//! the αf guard, the three-sphere cradle, the first step's mean pressure
//! gradient and a moving gas held at zero momentum. (The tangential
//! spring's stability bound is tested in plugins/soft-sphere.)

use abi_stable::std_types::RResult;
use mesoflow::sim::{Sampler, Simulation};
use mesoflow::Case;
use mesoflow_abi::{FluidStepV1, FluidV2Box, MeshV1, ModelSetupV3, Vec3Ref};
use mesoflow_suite::{column, pair_case, registry, scene, track, TempCase};

fn case(text: &str) -> Case {
    Case::from_source("test.toml", std::path::Path::new("."), "test", text).expect("case")
}

/// Trilinear interpolation of a staggered component written for this test
/// alone (sample (i, j, k) of component c sits at (i + s) h with s = 0
/// along c and ½ across, periodic).
fn interp_independent(mesh: &MeshV1, field: &[f64], c: usize, x: [f64; 3]) -> f64 {
    let n = mesh.cells;
    let mut lo = [0usize; 3];
    let mut w = [0.0; 3];
    for d in 0..3 {
        let shift = if d == c { 0.0 } else { 0.5 };
        let s = (x[d] - mesh.origin[d]) / mesh.spacing[d] - shift;
        let f = s.floor();
        w[d] = s - f;
        lo[d] = (f as i64).rem_euclid(n[d] as i64) as usize;
    }
    let mut v = 0.0;
    for corner in 0..8 {
        let mut id = 0;
        let mut weight = 1.0;
        let mut stride = 1;
        for d in 0..3 {
            let up = (corner >> d) & 1 == 1;
            let i = if up { (lo[d] + 1) % n[d] } else { lo[d] };
            id += i * stride;
            stride *= n[d];
            weight *= if up { w[d] } else { 1.0 - w[d] };
        }
        v += weight * field[id];
    }
    v
}

/// After every step: the fluid velocity at each particle (what the
/// statistics are handed) against an independent interpolation of the
/// fluid's current velocity at that particle's current position.
struct UfCheck {
    worst: f64,
    checked: usize,
}

impl Sampler for UfCheck {
    fn sample(&mut self, sim: &Simulation) -> anyhow::Result<()> {
        let f = sim.fluid_fields()?;
        let uf = sim.uf_at_particles();
        let p = &sim.particles;
        for c in 0..3 {
            let v = f.velocity.slices()[c];
            if v.is_empty() {
                continue;
            }
            for i in 0..p.len() {
                let want = interp_independent(&sim.mesh, v, c, [p.x[0][i], p.x[1][i], p.x[2][i]]);
                self.worst = self.worst.max((uf[c][i] - want).abs());
                self.checked += 1;
            }
        }
        Ok(())
    }
}

fn uf_worst(text: &str, steps: usize) -> (f64, usize) {
    let reg = registry();
    let mut sim = Simulation::new(case(text), &reg, mesoflow::host::host(2)).expect("simulation");
    let mut check = UfCheck { worst: 0.0, checked: 0 };
    for _ in 0..steps {
        sim.step(f64::INFINITY, &mut check).expect("step");
    }
    (check.worst, check.checked)
}

/// Particles falling through a Taylor–Green vortex cross cells and are
/// re-sorted (one-way: every 20th step; two-way: every step); the fluid
/// velocity each carries is the fluid's at its own position, to rounding.
#[test]
fn each_particle_carries_the_fluid_velocity_at_its_own_position() {
    let one_way = r#"
[scene]
units = "dimensionless"
density_ratio = 1000.0
reynolds = 1.0
n_particles = 300
domain = [1.0, 1.0, 1.0]
gravity_direction = [-1.0, 0.0, 0.0]
[mesh]
cells = [8, 8, 8]
[time]
dt = 0.01
steps = 45
[particles]
arrangement = "random"
seed = 3
fluctuation = 1.0
[fluid]
model = "prescribed"
flow = "taylor-green"
amplitude = 0.5
[drag]
model = "stokes"
"#;
    let (worst, n) = uf_worst(one_way, 45);
    assert!(
        n > 0 && worst < 1e-13,
        "one-way: largest |uf - interp(uf, x)| = {worst:e} over {n}"
    );
    let two_way = r#"
[scene]
units = "dimensionless"
density_ratio = 1000.0
reynolds = 1.0
volume_fraction = 0.01
domain = [1.0, 1.0, 1.0]
gravity_direction = [-1.0, 0.0, 0.0]
[mesh]
cells = [12, 12, 12]
[time]
cfl = 0.5
steps = 12
[particles]
arrangement = "random"
seed = 5
fluctuation = 0.5
[coupling]
mode = "two-way"
body_force = "fluid"
[fluid]
model = "vfns"
initial = "taylor-green"
amplitude = 0.3
[drag]
model = "stokes"
"#;
    let (worst, n) = uf_worst(two_way, 12);
    assert!(
        n > 0 && worst < 1e-13,
        "two-way: largest |uf - interp(uf, x)| = {worst:e} over {n}"
    );
}

/// The outgoing relative velocity of a spring–dashpot pair (unit masses,
/// no friction) from an RK4 integration of the contact alone: free flight
/// to the exact touching time, RK4 at τcol/20000 while they overlap, the
/// exit located by bisection. Returns the final velocities of both.
fn rk4_pair(e: f64, tau: f64, x: [[f64; 3]; 2], u: [[f64; 3]; 2]) -> [[f64; 3]; 2] {
    let m12 = 0.5;
    let ln = e.ln();
    let kn = m12 * (std::f64::consts::PI.powi(2) + ln * ln) / (tau * tau);
    let eta = -2.0 * m12 * ln / tau;
    let mut r: [f64; 3] = std::array::from_fn(|c| x[1][c] - x[0][c]);
    let mut v: [f64; 3] = std::array::from_fn(|c| u[1][c] - u[0][c]);
    let dot = |a: [f64; 3], b: [f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    // Straight-line approach: |r + v t| = 1.
    let (a, b, c) = (dot(v, v), 2.0 * dot(r, v), dot(r, r) - 1.0);
    let disc = b * b - 4.0 * a * c;
    if disc <= 0.0 || b >= 0.0 {
        return u; // no contact
    }
    let t = (-b - disc.sqrt()) / (2.0 * a);
    r = std::array::from_fn(|k| r[k] + v[k] * t);
    // Relative acceleration of j from i while overlapping: +(kn δ + η vn) n / m12.
    let acc = |r: [f64; 3], v: [f64; 3]| -> [f64; 3] {
        let d = dot(r, r).sqrt();
        let n = r.map(|q| q / d);
        let f = kn * (1.0 - d) - eta * dot(v, n);
        n.map(|q| f * q / m12)
    };
    let rk4 = |r: [f64; 3], v: [f64; 3], h: f64| {
        let add = |a: [f64; 3], b: [f64; 3], s: f64| -> [f64; 3] { std::array::from_fn(|k| a[k] + s * b[k]) };
        let (k1r, k1v) = (v, acc(r, v));
        let (k2r, k2v) = (add(v, k1v, h / 2.0), acc(add(r, k1r, h / 2.0), add(v, k1v, h / 2.0)));
        let (k3r, k3v) = (add(v, k2v, h / 2.0), acc(add(r, k2r, h / 2.0), add(v, k2v, h / 2.0)));
        let (k4r, k4v) = (add(v, k3v, h), acc(add(r, k3r, h), add(v, k3v, h)));
        let r1 = std::array::from_fn(|k| r[k] + h / 6.0 * (k1r[k] + 2.0 * k2r[k] + 2.0 * k3r[k] + k4r[k]));
        let v1 = std::array::from_fn(|k| v[k] + h / 6.0 * (k1v[k] + 2.0 * k2v[k] + 2.0 * k3v[k] + k4v[k]));
        (r1, v1)
    };
    let h = tau / 20000.0;
    loop {
        let (r1, v1) = rk4(r, v, h);
        if dot(r1, r1) >= 1.0 {
            // The exit lies within this step: bisect its length.
            let (mut lo, mut hi) = (0.0, h);
            for _ in 0..60 {
                let mid = 0.5 * (lo + hi);
                let (rm, _) = rk4(r, v, mid);
                if dot(rm, rm) >= 1.0 {
                    hi = mid;
                } else {
                    lo = mid;
                }
            }
            v = rk4(r, v, hi).1;
            break;
        }
        (r, v) = (r1, v1);
    }
    // Equal masses: the centre of mass moves on unchanged.
    let cm: [f64; 3] = std::array::from_fn(|k| 0.5 * (u[0][k] + u[1][k]));
    [
        std::array::from_fn(|k| cm[k] - 0.5 * v[k]),
        std::array::from_fn(|k| cm[k] + 0.5 * v[k]),
    ]
}

/// Grazing impacts and near misses of two unit spheres (e = 0.9,
/// τcol = 0.02, 5 steps per collision) through the runtime, at relative
/// displacements of 0.075 d and 0.15 d per step: the outgoing velocities,
/// per component, against RK4 of the same contact law.
#[test]
fn grazing_impacts_and_near_misses_match_rk4_of_the_contact_law() {
    let (e, tau) = (0.9, 0.02);
    let dt = tau / 5.0;
    let mut report = Vec::new();
    let mut worst: f64 = 0.0;
    for per_step in [0.075, 0.15] {
        let speed = per_step / dt;
        for b in [0.9, 0.99, 0.999, 1.0005, 1.004, 1.01] {
            // j approaches i along −x with impact parameter b along y, from
            // a gap that starts the contact at a generic phase of a step.
            let x = [[4.0, 5.0, 5.0], [6.0 + 0.37 * per_step, 5.0 + b, 5.0]];
            let u = [[0.5 * speed, 0.0, 0.0], [-0.5 * speed, 0.0, 0.0]];
            let rows = format!(
                "{},{},{},{},0,0\n{},{},{},{},0,0\n",
                x[0][0], x[0][1], x[0][2], u[0][0], x[1][0], x[1][1], x[1][2], u[1][0]
            );
            let steps = (4.0 / per_step) as u64;
            let c = pair_case(
                &rows,
                "exponential",
                &format!("restitution = {e}\ntau_col = {tau}\nsteps_per_collision = 5"),
                steps,
                dt,
            );
            c.run(1).expect("run");
            let want = rk4_pair(e, tau, x, u);
            for (id, w) in want.iter().enumerate() {
                let got = track(&c, id as u64).last().expect("snapshots").1;
                for k in 0..3 {
                    let err = (got[k] - w[k]).abs() / speed;
                    worst = worst.max(err);
                    report.push(format!(
                        "{per_step} d/step b = {b}: particle {id} u[{k}] {} vs {} ({err:.2e})",
                        got[k], w[k]
                    ));
                }
            }
        }
    }
    // With the contact start from the correct root the error is the
    // model's free-flight curvature held over a step: below 1e-3 of the
    // relative speed here (the wrong sign gave 0.3-1.4 %).
    eprintln!("grazing impacts and near misses: largest error {worst:.3e} of the relative speed");
    assert!(
        worst < 1e-3,
        "largest error {worst:.3e} of the relative speed:\n{}",
        report.join("\n")
    );
}

/// A vfns solver on a 16³ periodic mesh of unit cells with ν = 1.
fn vfns(initial: &str) -> FluidV2Box {
    let reg = registry();
    let setup = ModelSetupV3::new(initial, scene([16, 16, 16], [1.0; 3], 1.0), mesoflow::host::host(2));
    match reg.new_fluid("vfns", &setup) {
        Ok((f, _)) => f,
        Err(e) => panic!("vfns: {e:?}"),
    }
}

/// Fluctuation energy of the solver's velocity about its mean.
fn fluctuation(f: &FluidV2Box) -> f64 {
    let RResult::ROk(fields) = f.fields() else {
        panic!("fields")
    };
    fields
        .velocity
        .slices()
        .iter()
        .map(|v| {
            let m = v.iter().sum::<f64>() / v.len() as f64;
            v.iter().map(|x| (x - m) * (x - m)).sum::<f64>()
        })
        .sum()
}

fn advance(f: &mut FluidV2Box, dt: f64, af: &[f64], exchange: Option<&[Vec<f64>; 3]>) {
    advance_with(f, dt, af, exchange, false)
}

/// One fluid step at αf, with the exchange source if given, the mean
/// momentum held at zero if `hold`.
fn advance_with(f: &mut FluidV2Box, dt: f64, af: &[f64], exchange: Option<&[Vec<f64>; 3]>, hold: bool) {
    let empty: &[f64] = &[];
    let ex = match exchange {
        Some(e) => Vec3Ref::new(&e[0], &e[1], &e[2]),
        None => Vec3Ref::new(empty, empty, empty),
    };
    let step = FluidStepV1 {
        time: 0.0,
        dt,
        alpha_f_old: af.into(),
        alpha_f_new: af.into(),
        exchange: ex,
        body_force: [0.0; 3],
        remove_mean_momentum: hold,
    };
    if let RResult::RErr(e) = f.advance(step) {
        panic!("advance: {}", e.message);
    }
}

/// The viscous limit at rest is 1/Σ(2ν/(αf h²)): halved when the solver is
/// told αf = 1/2, before any step has shown it αf (interface version 2);
/// an empty αf (one-way coupling) is αf = 1.
#[test]
fn the_fluid_limit_takes_the_alpha_f_it_is_given() {
    let f = vfns("");
    let n = 16 * 16 * 16;
    let limit = |af: &[f64]| {
        let RResult::ROk(l) = f.time_step_limit(1.0, af.into()) else {
            panic!("limit")
        };
        l.dt
    };
    let (one, empty, half) = (limit(&vec![1.0; n]), limit(&[]), limit(&vec![0.5; n]));
    let exact = 1.0 / (3.0 * 2.0 * 1.0 / 1.0);
    assert!((one - exact).abs() < 1e-14 * exact, "{one} vs {exact}");
    assert_eq!(one.to_bits(), empty.to_bits());
    assert!((half - 0.5 * exact).abs() < 1e-14 * exact, "{half} vs {}", 0.5 * exact);
}

/// Three arrays of n uniform random values in ±5e-4 (a fixed LCG from `seed`).
fn random_kick(seed: u64, n: usize) -> [Vec<f64>; 3] {
    let mut s = seed;
    let mut rnd = || {
        s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (s >> 11) as f64 / (1u64 << 53) as f64 - 0.5
    };
    std::array::from_fn(|_| (0..n).map(|_| 1e-3 * rnd()).collect())
}

/// A random field put in by one step of a random exchange source, then
/// `steps` steps at `cfl` times the solver's own limit: the fluctuation
/// energy at the end over the one after the kick.
fn growth(initial: &str, af: f64, cfl: f64, steps: usize) -> (f64, f64, String) {
    let mut f = vfns(initial);
    let n = 16 * 16 * 16;
    let a = vec![af; n];
    let kick = random_kick(12345, n);
    advance(&mut f, 1e-3, &a, Some(&kick));
    let e0 = fluctuation(&f);
    let RResult::ROk(lim) = f.time_step_limit(1.0, a.as_slice().into()) else {
        panic!("limit")
    };
    for _ in 0..steps {
        advance(&mut f, cfl * lim.dt, &a, None);
    }
    (fluctuation(&f) / e0, lim.dt, lim.name.into_string())
}

/// ν∇²(m/αf) diffuses m at ν/αf: at αf = 0.4 the solver's own limit must
/// account for it (at half the limit that ignored αf, Heun amplifies the
/// grid-scale mode 1.6× per step).
#[test]
fn the_viscous_limit_holds_at_low_fluid_volume_fraction() {
    let (g, dt, name) = growth("", 0.4, 0.5, 200);
    assert!(
        g <= 1.0,
        "fluctuation energy grew {g:.3e}x over 200 steps at dt = {dt} ({name})"
    );
    // Without αf: the limit is 1/(2 ν Σ 1/h²) = 1/6 here.
    let (_, dt1, _) = growth("", 1.0, 0.5, 1);
    assert!(
        (dt / dt1 - 0.4).abs() < 1e-12,
        "limit {dt} at alpha_f 0.4 against {dt1} at 1"
    );
}

/// Uniform flow with a small random perturbation, stepped at the solver's
/// accepted limit (cfl = 1): no mode may grow — along one axis at the
/// issue's Courant 1 with νΔt/h² = 0.0216, and along the diagonal.
#[test]
fn uniform_flow_at_the_accepted_limit_does_not_grow() {
    for (u, what) in [("[46.3, 0.0, 0.0]", "along x"), ("[10.0, 10.0, 10.0]", "diagonal")] {
        let (g, dt, name) = growth(&format!("initial = \"uniform\"\nvelocity = {u}"), 1.0, 1.0, 300);
        assert!(
            g <= 1.0,
            "{what}: fluctuation energy grew {g:.3e}x over 300 steps at dt = {dt} ({name})"
        );
    }
}

/// The implicit viscous term at αf = 0.4, where the explicit viscous
/// limit is 0.4/6: a random field decays in every step at 30 times that
/// step, to below 1e-3 of its energy in 50 steps, for both integrators;
/// and the solver reports no limit for a fluid at rest.
#[test]
fn the_implicit_viscous_term_is_stable_far_above_the_explicit_limit() {
    for int in ["heun", "rk3"] {
        let mut f = vfns(&format!("integrator = \"{int}\"\nviscous = \"implicit\""));
        let n = 16 * 16 * 16;
        let a = vec![0.4; n];
        let RResult::ROk(lim) = f.time_step_limit(1.0, a.as_slice().into()) else {
            panic!("limit")
        };
        assert_eq!(lim.dt, f64::INFINITY, "{int}: {} at rest", lim.name);
        let kick = random_kick(777, n);
        advance(&mut f, 1e-3, &a, Some(&kick));
        let e0 = fluctuation(&f);
        let dt = 30.0 * 0.4 / 6.0;
        let mut prev = e0;
        for step in 0..50 {
            // The mean momentum held at zero: the scene's gravity would
            // otherwise accelerate the whole gas, and the growing mean flow
            // would bring convection's limit down to this step.
            advance_with(&mut f, dt, &a, None, true);
            let e = fluctuation(&f);
            // Every step decays the field until it reaches a round-off
            // floor: measured, the energy settles near 3.1e-20 of the
            // kick's after ~38 steps, where it moves by parts in 1e4 from
            // step to step with the order the held mean is summed in.
            // Once below FLOOR (far above that floor, far below the 1e-3
            // asked for) it must stay there.
            const FLOOR: f64 = 1e-15;
            if prev > FLOOR * e0 {
                assert!(
                    e <= prev,
                    "{int}: fluctuation energy grew {:.3e}x in step {step} at dt = {dt}",
                    e / prev
                );
            } else {
                assert!(
                    e <= FLOOR * e0,
                    "{int}: fluctuation energy rose from the round-off floor to {:.3e} of the kick's in step {step}",
                    e / e0
                );
            }
            prev = e;
        }
        assert!(
            prev < 1e-3 * e0,
            "{int}: fluctuation energy fell only to {:.3e} of the kick's",
            prev / e0
        );
    }
}

/// Uniform flow with a small random perturbation, stepped at the implicit
/// schemes' accepted limit (cfl = 1): no mode may grow, along one axis and
/// along the diagonal.
#[test]
fn uniform_flow_at_the_implicit_schemes_limit_does_not_grow() {
    for int in ["heun", "rk3"] {
        for (u, what) in [("[46.3, 0.0, 0.0]", "along x"), ("[10.0, 10.0, 10.0]", "diagonal")] {
            let init = format!("initial = \"uniform\"\nvelocity = {u}\nintegrator = \"{int}\"\nviscous = \"implicit\"");
            let (g, dt, name) = growth(&init, 1.0, 1.0, 300);
            assert!(
                g <= 1.0,
                "{int} {what}: fluctuation energy grew {g:.3e}x over 300 steps at dt = {dt} ({name})"
            );
        }
    }
}

/// `mixture`: G = ρmix g is known at t = 0, so the particles feel −G/ρp
/// from the first step (as the fluid feels −G/ρf): a particle at rest in
/// a gas at rest gains exactly Δt (g − G/ρp) in the first step.
#[test]
fn the_mixture_body_force_acts_on_the_particles_from_the_first_step() {
    let c = TempCase::new(
        r#"
[scene]
units = "dimensionless"
density_ratio = 1000.0
reynolds = 1.0
n_particles = 1
domain = [1.0, 1.0, 1.0]
gravity_direction = [-1.0, 0.0, 0.0]
[mesh]
cells = [4, 4, 4]
[time]
dt = 1e-3
steps = 1
[particles]
arrangement = "lattice"
[coupling]
mode = "two-way"
body_force = "mixture"
[fluid]
model = "vfns"
[output]
monitor_every = 1
"#,
    );
    c.run(1).expect("run");
    let up = column(&c.out(), "up_mean_x");
    let s = case(&std::fs::read_to_string(&c.file).unwrap()).scene;
    let vol: f64 = s.mesh.lengths().iter().product();
    let ap = std::f64::consts::PI * s.d_p.powi(3) / 6.0 / vol;
    let rho_mix = s.rho_p * ap + s.rho_f * (1.0 - ap);
    let want = 1e-3 * s.gravity[0] * (1.0 - rho_mix / s.rho_p);
    assert!(
        ((up[1] - want) / want).abs() < 1e-12,
        "first-step velocity {} against {want}",
        up[1]
    );
}

/// `fluid` holds the mean fluid momentum at zero; a gas that starts with
/// a mean velocity would lose it silently in the first step: refused.
#[test]
fn a_moving_gas_under_fluid_body_force_is_refused() {
    let text = r#"
[scene]
units = "dimensionless"
density_ratio = 1000.0
reynolds = 1.0
n_particles = 8
domain = [1.0, 1.0, 1.0]
[mesh]
cells = [4, 4, 4]
[time]
dt = 1e-3
steps = 1
[coupling]
mode = "two-way"
body_force = "fluid"
[fluid]
model = "vfns"
initial = "uniform"
velocity = [0.5, 0.0, 0.0]
"#;
    let reg = registry();
    let err = match Simulation::new(case(text), &reg, mesoflow::host::host(1)) {
        Ok(_) => panic!("a moving gas under body_force = \"fluid\" was accepted"),
        Err(e) => e.to_string(),
    };
    assert!(err.contains("coupling.body_force") && err.contains("mean"), "{err}");
}

/// The αf guard raises dense cells to `alpha_f_min`; the volume it adds is
/// taken from the other cells (in proportion to their headroom), so that Σαf is kept and the
/// projection's target ∇·m = −∂αf/∂t has zero mean (the periodic Poisson
/// solve cannot impose a mean): the fluid's divergence error stays at
/// rounding while the guard acts.
#[test]
fn the_alpha_f_guard_keeps_the_fluid_volume_and_the_projection_exact() {
    let src = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/cases/hard/dense-cluster.toml")).unwrap();
    let text = src
        .replace(
            "body_force = \"mixture\"",
            "body_force = \"mixture\"\nalpha_f_min = 0.6",
        )
        .replace("end = 0.2", "end = 0.02")
        .replace("monitor_every = 5", "monitor_every = 1");
    let c = TempCase::new(&text);
    std::fs::copy(
        concat!(env!("CARGO_MANIFEST_DIR"), "/cases/hard/dense-cluster.csv"),
        c.dir.path().join("dense-cluster.csv"),
    )
    .unwrap();
    c.run(2).expect("run");
    let guarded = column(&c.out(), "alpha_f_guarded");
    assert!(
        guarded.iter().skip(1).all(|g| *g > 0.0),
        "the guard must act in every step: {guarded:?}"
    );
    let div = column(&c.out(), "fluid_max_div_error");
    let worst = div.iter().skip(1).cloned().fold(0.0, f64::max);
    assert!(worst < 1e-9, "divergence error {worst:e} while the guard acts: {div:?}");
}

/// The suspension's slip relaxation (mixture momentum held at zero)
/// against the exact w∞ (1 − e^(−(1+φ) t/τp)) at three Δt: the explicit
/// coupling is first order in Δt (stated in cases/README.md), and this
/// measures it.
#[test]
fn the_coupling_is_first_order_in_dt() {
    let (rho, ap) = (1000.0, 0.01);
    let af = 1.0 - ap;
    let phi = rho * ap / af;
    let w_inf = (rho * ap + af) * (1.0 - 1.0 / rho) / (1.0 + phi);
    let end = 3.0 / (1.0 + phi);
    let error = |dt: f64| {
        let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/cases/suspension.toml"))
            .unwrap()
            .replace("dt = 2e-4", &format!("dt = {dt}"))
            .replace("end = 0.3", &format!("end = {end}"))
            .replace("monitor_every = 10", "monitor_every = 1");
        let c = TempCase::new(&text);
        c.run(2).expect("run");
        let (t, up, uf) = (
            column(&c.out(), "time"),
            column(&c.out(), "up_mean_x"),
            column(&c.out(), "uf_mean_x"),
        );
        (1..t.len())
            .map(|i| ((uf[i] - up[i]) - w_inf * (1.0 - (-(1.0 + phi) * t[i]).exp())).abs() / w_inf)
            .fold(0.0, f64::max)
    };
    let e: Vec<f64> = [4e-3, 2e-3, 1e-3].into_iter().map(error).collect();
    let orders = [(e[0] / e[1]).log2(), (e[1] / e[2]).log2()];
    eprintln!("coupling: max slip error / w_inf at dt = 4e-3, 2e-3, 1e-3: {e:?}; measured orders {orders:.3?}");
    for p in orders {
        assert!((p - 1.0).abs() < 0.1, "measured order {p} (errors {e:?})");
    }
}

/// The multi-contact study's reference: the three-sphere cradle of
/// cases/studies/three-spheres.toml (e = 1) at 200 steps per collision
/// against RK4 of the three-body linear-spring system along the line; and
/// at 5 steps per collision the pairwise splitting's error, as the study
/// tabulates it.
#[test]
fn the_three_sphere_cradle_converges_to_rk4_of_the_three_body_springs() {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/cases/studies");
    let base = std::fs::read_to_string(format!("{dir}/three-spheres.toml")).unwrap();
    let csv = std::fs::read_to_string(format!("{dir}/three-spheres.csv")).unwrap();
    let x0: Vec<f64> = csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').next().unwrap().parse().unwrap())
        .collect();
    // RK4 in 1-D: equal masses m = 1, kn = m12 π²/τcol² with m12 = 1/2.
    let (tau, d, end) = (0.005, 0.018, 0.05);
    let k = 0.5 * std::f64::consts::PI.powi(2) / (tau * tau);
    let acc = |x: &[f64; 3]| {
        let mut a = [0.0; 3];
        for (i, j) in [(0, 1), (1, 2)] {
            let overlap = d - (x[j] - x[i]);
            if overlap > 0.0 {
                a[i] -= k * overlap;
                a[j] += k * overlap;
            }
        }
        a
    };
    let (mut x, mut v) = ([x0[0], x0[1], x0[2]], [1.0, 0.0, 0.0]);
    let h = tau / 20000.0;
    for _ in 0..(end / h).round() as usize {
        let add = |a: [f64; 3], b: [f64; 3], s: f64| -> [f64; 3] { std::array::from_fn(|i| a[i] + s * b[i]) };
        let (k1x, k1v) = (v, acc(&x));
        let (k2x, k2v) = (add(v, k1v, h / 2.0), acc(&add(x, k1x, h / 2.0)));
        let (k3x, k3v) = (add(v, k2v, h / 2.0), acc(&add(x, k2x, h / 2.0)));
        let (k4x, k4v) = (add(v, k3v, h), acc(&add(x, k3x, h)));
        x = std::array::from_fn(|i| x[i] + h / 6.0 * (k1x[i] + 2.0 * k2x[i] + 2.0 * k3x[i] + k4x[i]));
        v = std::array::from_fn(|i| v[i] + h / 6.0 * (k1v[i] + 2.0 * k2v[i] + 2.0 * k3v[i] + k4v[i]));
    }
    let run = |steps: u32| {
        let c = TempCase::new(&base.replace("steps_per_collision = 20", &format!("steps_per_collision = {steps}")));
        std::fs::write(c.dir.path().join("three-spheres.csv"), &csv).unwrap();
        c.run(1).expect("run");
        (0..3u64).map(|id| track(&c, id).last().unwrap().1).collect::<Vec<_>>()
    };
    let error = |u: &[[f64; 3]]| {
        let num: f64 = (0..3)
            .map(|i| (u[i][0] - v[i]).powi(2) + u[i][1].powi(2) + u[i][2].powi(2))
            .sum();
        (num / v.iter().map(|x| x * x).sum::<f64>()).sqrt()
    };
    let (fine, five) = (run(200), run(5));
    eprintln!(
        "three-sphere cradle: RK4 {v:.4?}; 200 steps per collision {:.4?} (error {:.2e}); 5 steps {:.4?} (error {:.2e})",
        fine.iter().map(|u| u[0]).collect::<Vec<_>>(),
        error(&fine),
        five.iter().map(|u| u[0]).collect::<Vec<_>>(),
        error(&five)
    );
    assert!(error(&fine) < 1e-4, "200 steps per collision: {:.3e}", error(&fine));
    // The pairwise splitting's error at 5 steps per collision, as
    // cases/README.md and `mesoflow check` state it (3.8%).
    assert!(
        (error(&five) - 0.038).abs() < 0.002,
        "5 steps per collision: {:.3e}",
        error(&five)
    );
}
