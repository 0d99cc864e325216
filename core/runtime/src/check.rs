//! `mesoflow check`: validate a case and describe its scene — the
//! dimensionless groups, the time-step limits and which binds, a memory
//! and time estimate, and advice on the models it selects.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::Result;

use crate::case::{CouplingMode, End, Integrator, Units};
use crate::host::host;
use crate::loader::Search;
use crate::run::{load, thread_count};
use crate::sim::Simulation;

/// Bytes per particle held by the runtime (state, per-stage work arrays,
/// the sort's buffers).
pub const BYTES_PER_PARTICLE: usize = 256;

/// Per-core throughput used for the time estimate, measured on this
/// project's 2-core machine with `cases/cit-smoke.toml` (2026-12-13,
/// session 3, two threads, `scripts/bench-cit`, BENCHMARKS.md): a two-way
/// fluid step (vfns, filter, deposition) at 136 ns per cell, the particle
/// stages (interpolation, drag, colliding sub-steps) at 441 ns per particle
/// and fluid step of 2 sub-steps, i.e. 220 ns per particle sub-step.
/// Statistics sampling is not included (it depends on the model and its
/// interval; `cit` at its defaults adds ~25% to cit-smoke).
const CELL_STEPS_PER_S: f64 = 0.5 / 136e-9;
const PARTICLE_SUBSTEPS_PER_S: f64 = 0.5 / 220e-9;

/// Wall-time estimate of `steps` steps of `substeps` particle sub-steps
/// each on `threads` threads.
fn estimate(case: &crate::case::Case, steps: f64, substeps: f64, threads: usize) -> f64 {
    let s = case.scene;
    let per_step = match case.spec.coupling.mode {
        CouplingMode::TwoWay => s.mesh.n_cells() as f64 / CELL_STEPS_PER_S,
        CouplingMode::OneWay => 0.0,
    } + substeps * s.n_particles as f64 / PARTICLE_SUBSTEPS_PER_S;
    steps * per_step / threads as f64
}

/// Build the report of `mesoflow check`.
pub fn check(case_path: &Path, threads: Option<usize>, search: Option<Search>) -> Result<String> {
    let (case, registry) = load(case_path, search)?;
    let s = case.scene;
    let mut o = String::new();
    let unit = case.time_unit();
    writeln!(o, "case {} ({})", case.name, case.file)?;
    writeln!(
        o,
        "scene ({}):",
        match case.spec.scene.units {
            Units::Dimensionless => "dimensionless: tau_p = g = rho_f = 1",
            Units::Si => "SI",
        }
    )?;
    writeln!(
        o,
        "  rho_p/rho_f = {:.6}, Re = tau_p g d_p/nu = {:.6}, <alpha_p> = {:.4e}, mass loading phi = {:.4}",
        s.rho_p / s.rho_f,
        s.tau_p * case.g * s.d_p / s.nu,
        s.volume_fraction,
        case.mass_loading()
    )?;
    writeln!(
        o,
        "  tau_p = {:.6e} {unit}, d_p = {:.6e}, L = tau_p^2 g = {:.6e} (L/d_p = {:.3}), tau_p g = {:.6e}",
        s.tau_p,
        s.d_p,
        case.length_scale,
        case.length_scale / s.d_p,
        s.tau_p * case.g
    )?;
    let l = s.mesh.lengths();
    writeln!(
        o,
        "  domain {:.4} x {:.4} x {:.4} ({:.3} x {:.3} x {:.3} L), {} particles",
        l[0],
        l[1],
        l[2],
        l[0] / case.length_scale,
        l[1] / case.length_scale,
        l[2] / case.length_scale,
        s.n_particles
    )?;
    let c = s.mesh.cells;
    writeln!(
        o,
        "mesh {} x {} x {} = {} cells, dx/d_p = {:.4} x {:.4} x {:.4}",
        c[0],
        c[1],
        c[2],
        s.mesh.n_cells(),
        s.mesh.spacing[0] / s.d_p,
        s.mesh.spacing[1] / s.d_p,
        s.mesh.spacing[2] / s.d_p
    )?;
    use mesoflow_abi::ModelKind;
    let mut models = vec![(ModelKind::Fluid, &case.fluid)];
    for (kind, t) in [
        (ModelKind::Drag, &case.drag),
        (ModelKind::Filter, &case.filter),
        (ModelKind::Collision, &case.collisions),
    ] {
        if let Some(t) = t {
            models.push((kind, t));
        }
    }
    for (kind, t) in models {
        let (section, name) = (&t.section, &t.model);
        match registry.find(kind, name) {
            Some((p, m)) => writeln!(
                o,
                "{section}: \"{name}\" {} — {} (plugin '{}', {})",
                m.version,
                m.description,
                p.name,
                p.file.display()
            )?,
            None => writeln!(o, "{section}: \"{name}\" (not found)")?,
        }
    }
    let particle_bytes = s.n_particles * BYTES_PER_PARTICLE;
    let per_cell = match case.spec.coupling.mode {
        CouplingMode::OneWay => 9 * 8,
        CouplingMode::TwoWay => 40 * 8,
    };
    let cell_bytes = s.mesh.n_cells() * per_cell;
    let total = (particle_bytes + cell_bytes) as f64;
    writeln!(
        o,
        "memory estimate: {:.3} GiB ({} B/particle, ~{per_cell} B/cell for {} coupling)",
        total / (1u64 << 30) as f64,
        BYTES_PER_PARTICLE,
        match case.spec.coupling.mode {
            CouplingMode::OneWay => "one-way",
            CouplingMode::TwoWay => "two-way",
        }
    )?;
    let available = 24.0 * (1u64 << 30) as f64;
    let threads = thread_count(threads);
    if total > 0.5 * available {
        writeln!(
            o,
            "  exceeds half of this machine's 24 GiB: it needs a distributed run; models were not instantiated"
        )?;
        // Δt from the explicit viscous limit, 1/(2ν Σ 1/Δx²), times the CFL factor.
        let inv: f64 = s.mesh.spacing.iter().map(|h| 1.0 / (h * h)).sum();
        let dt = case.dt.unwrap_or(case.spec.time.cfl / (2.0 * s.nu * inv));
        let steps = match case.end {
            End::Steps(n) => n as f64,
            End::Time(t) => (t / dt).ceil(),
        };
        // Sub-steps as the collision model would ask, if it is the default
        // soft-sphere (tau_col / steps_per_collision); else one.
        let sub = case
            .collisions
            .as_ref()
            .and_then(|c| toml::from_str::<toml::Table>(&c.config_text).ok())
            .and_then(|t| {
                let tau = t.get("tau_col")?.as_float()? * s.tau_p;
                let n = t
                    .get("steps_per_collision")
                    .and_then(|v| v.as_float().or(v.as_integer().map(|i| i as f64)))?;
                Some((dt / (tau / n)).ceil().max(1.0))
            })
            .unwrap_or(1.0);
        let wall = estimate(&case, steps, sub, threads);
        writeln!(
            o,
            "time estimate: {steps} steps (dt = {dt:.3e} {unit} from the viscous limit, {sub} particle sub-steps each), about {wall:.3e} s ({:.1} days) of wall time on {threads} thread(s) at this machine's measured throughput, if it fitted",
            wall / 86400.0
        )?;
        return Ok(o);
    }
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build()?;
    let sim = pool.install(|| Simulation::new(case.clone(), &registry, host(threads)))?;
    writeln!(o, "time-step limits:")?;
    for lim in sim.limits()? {
        writeln!(o, "  {:.6e} {unit}: {}", lim.dt, lim.name)?;
    }
    if let Some((_, a)) = sim.coupling_limits() {
        writeln!(
            o,
            "  {:.6e} {unit}: {} (a bound on dt itself, not scaled by cfl)",
            a.dt, a.name
        )?;
    }
    writeln!(o, "  dt = {:.6e} {unit} ({})", sim.dt, sim.dt_source)?;
    if let Some(col) = &sim.collider {
        let (lim, name) = col.limit(sim.collision_scales())?;
        writeln!(
            o,
            "  particle sub-steps: {lim:.6e} {unit} ({name}): {} per fluid step",
            ((sim.dt / lim) * (1.0 - 1e-12)).ceil().max(1.0)
        )?;
    }
    let steps = match case.end {
        End::Steps(n) => n as f64,
        End::Time(t) => (t / sim.dt).ceil(),
    };
    writeln!(
        o,
        "time estimate: {steps} steps, about {:.3e} s of wall time on {threads} thread(s) (at this machine's measured throughput for CIT)",
        estimate(&case, steps, sim.substeps()? as f64, threads)
    )?;
    writeln!(o, "advice:")?;
    let phi = case.mass_loading();
    let mut advised = false;
    match case.spec.coupling.mode {
        CouplingMode::OneWay if phi > 0.1 => {
            advised = true;
            writeln!(
                o,
                "  - mass loading phi = {phi:.3}: the particles change the fluid; one-way coupling ignores that"
            )?
        }
        CouplingMode::TwoWay if phi < 1e-3 => {
            advised = true;
            writeln!(
                o,
                "  - mass loading phi = {phi:.2e}: the fluid barely feels the particles; one-way coupling would do"
            )?
        }
        _ => {}
    }
    if case.spec.particles.integrator == Integrator::Rk2 {
        let z = sim.dt / s.tau_p;
        advised = true;
        writeln!(
            o,
            "  - integrator rk2 at dt/tau_p = {z:.3}: relative drag-response error ~ (dt/tau_p)^2/6 = {:.2e}; \"exponential\" is exact for linear drag",
            z * z / 6.0
        )?;
    }
    // Soft contacts: a head-on contact at relative speed v overlaps by up
    // to ~v τcol/π; with gravity, relative speeds of the settling speed τp g
    // are common (falling clusters meet slower particles).
    let tau_col = case
        .collisions
        .as_ref()
        .and_then(|c| toml::from_str::<toml::Table>(&c.config_text).ok())
        .and_then(|t| t.get("tau_col").and_then(|v| v.as_float()));
    if let Some(tc) = tau_col.filter(|_| case.g > 0.0) {
        let v = s.tau_p * case.g;
        let ov = v * tc / (std::f64::consts::PI * s.d_p);
        if ov > 0.1 {
            advised = true;
            writeln!(
                o,
                "  - collisions.tau_col = {tc}: contacts at the settling speed tau_p g overlap by ~{ov:.2} d_p (the run stops at {} d_p); tau_col <= {:.2e} keeps that under 0.1 d_p",
                crate::collide::MAX_OVERLAP,
                0.1 * std::f64::consts::PI * s.d_p / v
            )?;
        }
    }
    if !advised {
        writeln!(o, "  - nothing to add")?;
    }
    Ok(o)
}
