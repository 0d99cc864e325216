//! `mesoflow check`: validate a case and describe its scene — the
//! dimensionless groups, the time-step limits and which binds, a memory
//! and time estimate, and advice on the models it selects.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::Result;

use mesoflow::case::{CouplingMode, End, Integrator, Units};
use mesoflow::host::host;
use mesoflow::loader::Search;
use mesoflow::run::{load, thread_count};
use mesoflow::sim::Simulation;

/// Per-core throughput used for the time estimate, measured on this
/// project's 2-core machine with the main job, `cases/cit-smoke.toml`
/// (2026-12-18, session 21, two threads, the fastest of six runs in one
/// invocation; the others ran under the shared machine's load, up to
/// 1.4x slower; `summary.json` stages): the mesh stages (fluid, project)
/// at 136 ns per cell and step (136 in session 3), the particle stages
/// (interpolation, forces, colliding sub-steps, advance) at 259 ns per
/// particle sub-step (3 per step there; 220 in session 3, when the
/// collisions were cheaper and the case had 2). Statistics sampling is
/// not included (it depends on the model and its interval; `cit` at its
/// defaults adds ~20% to cit-smoke).
const CELL_STEPS_PER_S: f64 = 0.5 / 136e-9;
const PARTICLE_SUBSTEPS_PER_S: f64 = 0.5 / 259e-9;
/// What the estimate leaves out, measured: at Δt 0.005 (3 particle
/// sub-steps) the estimate for cases/cit-boxes/cit-16L.toml is 0.79 s a
/// step; its run (docs/cit-findings.md) took 1.3-1.7 s a step in the
/// developed flow and 1.68 s on average over 80 τp (`summary.json`
/// stages, sampling excluded).
const ESTIMATE_CAVEAT: &str = "a developed CIT flow costs more: 1.6-2.2x this per step in cit-16L's clusters";

/// Wall-time estimate of `steps` steps of `substeps` particle sub-steps
/// each on `threads` threads.
fn estimate(case: &mesoflow::case::Case, steps: f64, substeps: f64, threads: usize) -> f64 {
    let s = case.scene;
    let per_step = match case.spec.coupling.mode {
        CouplingMode::TwoWay => s.mesh.n_cells() as f64 / CELL_STEPS_PER_S,
        CouplingMode::OneWay => 0.0,
    } + substeps * s.n_particles as f64 / PARTICLE_SUBSTEPS_PER_S;
    steps * per_step / threads as f64
}

/// Build the report of `mesoflow check`.
/// What a running process holds beyond `check`'s own resident set before
/// any array: the rayon pool's threads, the HDF5 library's state, the
/// output files' buffers, the plugins' first calls. Measured on this
/// machine with 20 steps of the smallest mesh cases, whose arrays are a
/// few hundred kB (peak resident set of the run less the estimate without
/// it): cases/settling.toml 5.4 MiB, cases/taylor-green.toml 6.0 MiB;
/// cit-smoke with statistics off 8 MiB. Without it cit-smoke's estimate
/// stood at 0.85-0.90 of its resident set.
const RUN_OVERHEAD: u64 = 5 << 20;

pub fn check(case_path: &Path, threads: Option<usize>, ranks: Option<usize>, search: Option<Search>) -> Result<String> {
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
    // The memory: the runtime's arrays and each model's, as the models
    // report them (nothing is allocated yet), and this process as it
    // stands (the binary, its libraries and the plugins loaded).
    let threads = thread_count(threads);
    let fp = mesoflow::sim::footprint::footprint(&case, &registry, host(threads))?;
    let base = mesoflow::host::resident_bytes("VmRSS").unwrap_or(0) + RUN_OVERHEAD;
    let total = (fp.peak() + base) as f64;
    let gib = |b: u64| b as f64 / (1u64 << 30) as f64;
    writeln!(
        o,
        "memory estimate: {:.3} GiB at its peak (a checkpoint), {:.3} GiB while stepping, of which:",
        gib(fp.peak() + base),
        gib(fp.stepping() + base)
    )?;
    for sh in &fp.shares {
        writeln!(
            o,
            "  {:.3} GiB (+{:.3} GiB at a checkpoint): {}{}",
            gib(sh.bytes),
            gib(sh.checkpoint_bytes),
            sh.what,
            if sh.transient {
                " (inside its samples and field output only, not at a checkpoint)"
            } else {
                ""
            }
        )?;
    }
    writeln!(
        o,
        "  {:.3} GiB: this process (binary, libraries, plugins) and a run's own {:.0} MiB (thread pool, HDF5, outputs)",
        gib(base),
        RUN_OVERHEAD as f64 / (1u64 << 20) as f64
    )?;
    if !fp.unreported.is_empty() {
        writeln!(
            o,
            "  not included: {} (the model does not report its memory)",
            fp.unreported.join(", ")
        )?;
    }
    // A case's own grid is checked without --ranks too.
    if let Some(n) = ranks.or(mesoflow::parallel::grid_ranks(&case)?) {
        distributed(&mut o, &case, n, &fp, base)?;
    }
    let available = 24.0 * (1u64 << 30) as f64;
    if total > 0.5 * available {
        writeln!(
            o,
            "  exceeds half of this machine's 24 GiB: it needs a distributed run; the mesh, particles and fluid were not allocated (only the collision model is created, for its step limit)"
        )?;
        // Δt from the explicit viscous limit, 1/(2ν Σ 1/Δx²), times the CFL factor.
        let inv: f64 = s.mesh.spacing.iter().map(|h| 1.0 / (h * h)).sum();
        let dt = case.dt.unwrap_or(case.spec.time.cfl / (2.0 * s.nu * inv));
        let steps = match case.end {
            End::Steps(n) => n as f64,
            End::Time(t) => (t / dt).ceil(),
        };
        // Sub-steps as the collision model asks for them: the model alone
        // is created (no particles or mesh are allocated) and asked for its
        // step limit, at the scales the run would start from (the initial
        // fluctuation's 5σ, or the settling speed τp g if larger).
        let sub = match &case.collisions {
            Some(t) => {
                let setup = mesoflow::sim::model_setup(&case, t, host(threads));
                let (model, _) = registry.new_collision(&t.model, &setup).map_err(|e| match e {
                    mesoflow::loader::CreateError::Unknown(m) => anyhow::anyhow!("[collisions] model: {m}"),
                    mesoflow::loader::CreateError::Plugin { plugin, error, .. } => {
                        anyhow::anyhow!("[collisions] \"{}\" (plugin '{plugin}'): {}", t.model, error.message)
                    }
                })?;
                let min_mass = s.rho_p * std::f64::consts::PI * s.d_p.powi(3) / 6.0;
                let scales = mesoflow_abi::CollisionScalesV1 {
                    min_diameter: s.d_p,
                    min_mass,
                    max_fluctuation: (5.0 * case.spec.particles.fluctuation).max(s.tau_p * case.g),
                    fluid_dt: dt,
                };
                match model.time_step_limit(scales) {
                    abi_stable::std_types::RResult::ROk(l) if l.dt > 0.0 => {
                        ((dt / l.dt) * (1.0 - 1e-12)).ceil().max(1.0)
                    }
                    abi_stable::std_types::RResult::ROk(l) => {
                        anyhow::bail!("[collisions] \"{}\": step limit {} (must be > 0)", t.model, l.dt)
                    }
                    abi_stable::std_types::RResult::RErr(e) => {
                        anyhow::bail!("[collisions] \"{}\": {}", t.model, e.message)
                    }
                }
            }
            None => 1.0,
        };
        let wall = estimate(&case, steps, sub, threads);
        writeln!(
            o,
            "time estimate: {steps} steps (dt = {dt:.3e} {unit} {}, {sub} particle sub-steps each as the collision model asks), about {wall:.3e} s ({:.1} days) of wall time on {threads} thread(s) at this machine's measured throughput, if it fitted",
            if case.dt.is_some() {
                "fixed by time.dt"
            } else {
                "from the viscous limit at alpha_f = 1"
            },
            wall / 86400.0
        )?;
        if let Some(n) = ranks.or(mesoflow::parallel::grid_ranks(&case)?) {
            ranks_time(&mut o, &case, n, steps, sub)?;
        }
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
    writeln!(o, "  dt = {:.6e} {unit} ({})", sim.clock.dt, sim.clock.dt_source)?;
    if let Some(col) = &sim.collider {
        let (lim, name) = col.limit(sim.collision_scales())?;
        writeln!(
            o,
            "  particle sub-steps: {lim:.6e} {unit} ({name}): {} per fluid step",
            sim.substeps()?
        )?;
    }
    let steps = match case.end {
        End::Steps(n) => n as f64,
        End::Time(t) => (t / sim.clock.dt).ceil(),
    };
    writeln!(
        o,
        "time estimate: {steps} steps, about {:.3e} s of wall time on {threads} thread(s) (at this machine's measured throughput for CIT at its start, statistics sampling not included; {ESTIMATE_CAVEAT})",
        estimate(&case, steps, sim.substeps()? as f64, threads)
    )?;
    if let Some(n) = ranks.or(mesoflow::parallel::grid_ranks(&case)?) {
        ranks_time(&mut o, &case, n, steps, sim.substeps()? as f64)?;
    }
    writeln!(o, "advice:")?;
    let phi = case.mass_loading();
    let mut advised = false;
    match case.spec.coupling.mode {
        _ if s.n_particles == 0 || case.drag.is_none() => {}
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
        let z = sim.clock.dt / s.tau_p;
        advised = true;
        writeln!(
            o,
            "  - integrator rk2 at dt/tau_p = {z:.3}: relative drag-response error ~ (dt/tau_p)^2/6 = {:.2e}; \"exponential\" is exact for linear drag",
            z * z / 6.0
        )?;
    }
    // The collision model's own advice, at the settling speed τp g with
    // gravity (falling clusters meet slower particles at about that
    // speed), else at the largest initial fluctuation.
    if let (Some(col), true) = (&sim.collider, s.n_particles > 1) {
        let scales = sim.collision_scales();
        let (speed, which) = if case.g > 0.0 {
            (s.tau_p * case.g, "the settling speed tau_p g")
        } else {
            (scales.max_fluctuation, "the largest initial fluctuation")
        };
        let lines = col.advice(scales, speed)?;
        if !lines.is_empty() {
            advised = true;
            writeln!(
                o,
                "  - [collisions] \"{}\" advises (asked at approach speed {speed:.3e}, {which}; a run stops at an overlap of {} d_p):",
                case.collisions.as_ref().map_or("", |c| c.model.as_str()),
                mesoflow::collide::MAX_OVERLAP
            )?;
            for line in lines {
                writeln!(o, "    - {line}")?;
            }
        }
    }
    for line in scene_advice(&case, &sim)? {
        advised = true;
        writeln!(o, "  - {line}")?;
    }
    if !advised {
        writeln!(o, "  - nothing to add")?;
    }
    Ok(o)
}

/// Carnahan–Starling contact value of the pair distribution.
/// The decomposition of a distributed run on `n` ranks, and its memory per
/// rank: once every stage is distributed, the whole run's arrays (`fp`) in
/// proportion to the largest block's cells with their ghost layers (the
/// particles go with the volume), and the process (`base`) once per rank;
/// today, the particles' arrays in that proportion and the rest whole.
fn distributed(
    o: &mut String,
    case: &mesoflow::Case,
    n: usize,
    fp: &mesoflow::sim::footprint::Footprint,
    base: u64,
) -> Result<()> {
    use mesoflow::parallel::{decomposition, HALO, PARTICLE_VALUES};
    let (peak, stepping) = (fp.peak(), fp.stepping());
    let d = decomposition(case, n)?;
    let cells = d.global;
    let parts = |dir: usize| {
        let (lo, hi) = (0..d.grid[dir - 1])
            .map(|c| d.part(dir, c).1)
            .fold((usize::MAX, 0), |(a, b), l| (a.min(l), b.max(l)));
        if lo == hi {
            lo.to_string()
        } else {
            format!("{lo}-{hi}")
        }
    };
    let largest = (0..n)
        .map(|r| {
            let c = d.block(r).cells;
            c[0] * (c[1] + 2 * HALO) * (c[2] + 2 * HALO)
        })
        .max()
        .unwrap_or(0);
    let share = largest as f64 / cells.iter().product::<usize>() as f64;
    // The transposes keep a send and a receive buffer of the largest array
    // they move: a spectrum, (nx/2 + 1) complex values per x line of the
    // block, 16 B each.
    let block = largest_block(&d, n);
    let buffers = 2.0 * 16.0 * ((cells[0] / 2 + 1) * block[1] * block[2]) as f64;
    let gib = |b: u64| (b as f64 * share + buffers + base as f64) / (1u64 << 30) as f64;
    writeln!(
        o,
        "distributed on {n} ranks: x-pencils on a {} x {} grid ({}), blocks of {} x {} x {} cells with {HALO} ghost layers{}; once every stage is distributed (docs/distributed.md), about {:.3} GiB per rank at its peak, {:.3} GiB while stepping (the run's arrays in proportion to the largest block with its ghosts, and the transposes' two buffers of a spectrum)",
        d.grid[0],
        d.grid[1],
        if case.spec.parallel.grid.is_some() { "[parallel] grid" } else { "the least ghost volume" },
        cells[0],
        parts(1),
        parts(2),
        if d.limits.quantum > 1 {
            format!(", whole statistics blocks of {} cells", d.limits.quantum)
        } else {
            String::new()
        },
        gib(peak),
        gib(stepping)
    )?;
    // Today every rank holds the whole gas and coupling fields; at each
    // output and statistics sample it sends its particles' records (id,
    // key, 14 values) to rank 0, which receives everyone's and builds the
    // whole particle arrays (14 values) and their order (2 words).
    // The gas on the ranks' blocks (a fluid model that takes a block, as
    // vfns does): the fluid's arrays in proportion to the block, its 12
    // field arrays assembled whole on rank 0 for its outputs (on every
    // rank with the gas's local response; the other ranks' particles read
    // the block's), and the block's coupling: αf at a step's start and
    // end and the exchange source with ghosts (5), αp (1). The coupling's
    // 6 whole-box arrays are formed on rank 0 only at an output or
    // statistics sample. Rank 0, the largest, is the one counted.
    let per_particle: u64 = fp.shares.iter().map(|s| s.particle_bytes).sum();
    let bytes_of = |what: &str| -> u64 {
        fp.shares
            .iter()
            .filter(|s| s.what.starts_with(what))
            .map(|s| s.bytes)
            .sum()
    };
    let (fluid, coupling) = (bytes_of("[fluid]"), bytes_of("runtime: coupling fields"));
    let n_cells = cells.iter().product::<usize>() as f64;
    let gas = fluid as f64 * share + 8.0 * n_cells * (12.0 + 6.0 * share);
    let whole = |b: u64| {
        b.saturating_sub(per_particle + fluid + coupling) as f64 + per_particle as f64 * share + gas + base as f64
    };
    let record = (3 + PARTICLE_VALUES + 4) as f64;
    let gathered = case.scene.n_particles as f64 * 8.0 * (record * (1.0 + share) + 14.0 + 2.0) + coupling as f64;
    let g = |b: f64| b / (1u64 << 30) as f64;
    writeln!(
        o,
        "  today (the gas on blocks, its fields assembled whole): about {:.3} GiB per rank while stepping (the particles', the fluid model's and the coupling's arrays divided; the fluid's 12 fields, assembled whole on rank 0 for its outputs and on every rank with the gas's local response), {:.3} GiB on rank 0 at an output or statistics sample (every particle and the coupling's fields gathered, the statistics model's scratch)",
        g(whole(stepping)),
        g(whole(peak) + gathered)
    )?;
    match mesoflow::Simulation::distributable(case) {
        Ok(()) => writeln!(
            o,
            "  runs distributed: `mpirun -np {n} mesoflow run {}` (the same results as on one rank, bit for bit; so far every rank holds the whole gas unless the case sets `[parallel] fluid = \"blocks\"`, builds the whole particle set and the whole coupling fields when the run starts, and rank 0 gathers the particles and the fields at each output and statistics sample)",
            case.file
        )?,
        Err(e) => writeln!(o, "  not runnable on several ranks yet: {e}")?,
    }
    Ok(())
}

/// The network a distributed time estimate assumes, printed with it: a
/// latency per message, an injection bandwidth per node, and the ranks
/// that share a node (one per core).
const LATENCY_S: f64 = 2e-6;
const NODE_BANDWIDTH: f64 = 25e9;
const RANKS_PER_NODE: usize = 64;

/// Halo field layers exchanged per step once every stage is distributed
/// (docs/distributed.md, "Time on N ranks"): per Heun stage the momentum,
/// the velocity and the exchange source (3 each) and the divergence; after
/// the step the velocity for the viscous stress and the potential for the
/// pressure gradient; αf; the 10 fields the particles sample; the 4
/// deposited fields returned to their owners.
const FIELD_LAYERS: f64 = 2.0 * 10.0 + 4.0 + 1.0 + 10.0 + 4.0;
/// The batched halo exchanges those layers travel in, and the messages of
/// each (four faces and four edges of an x-pencil block).
const HALO_EXCHANGES: f64 = 12.0;
const HALO_MESSAGES: f64 = 8.0;
/// Particle records exchanged per step: the deposit's and the contacts'
/// ghosts and the migration, each about one cell layer of the block's
/// particles, of 3 + 14 + 4 values.
const PARTICLE_EXCHANGES: f64 = 3.0;
const PARTICLE_RECORD: f64 = 8.0 * 21.0;
/// Global reductions per step (body force, Δt limits, monitors), each a
/// tree of log2 N messages there and back.
const REDUCTIONS: f64 = 6.0;

/// A distributed run's traffic and time per step on `n` ranks.
#[derive(Debug, Clone, Copy, PartialEq)]
struct RankTraffic {
    /// Bytes a rank sends per step: halo, transposes, particle records.
    halo: f64,
    transpose: f64,
    particles: f64,
    /// Messages a rank sends per step.
    messages: f64,
}

/// The cells of the largest block (in y × z) of `d` over `n` ranks.
fn largest_block(d: &mesoflow::parallel::Decomposition, n: usize) -> [usize; 3] {
    (0..n)
        .map(|r| d.block(r).cells)
        .max_by_key(|c| c[1] * c[2])
        .unwrap_or([0; 3])
}

/// A rank's traffic per step, for its block of `block` cells on a
/// `grid` of ranks: `ffts` the FFT convolutions (4 transposes of a half spectrum each),
/// `filtered` the fields the coupling filter's line solves move through
/// y and z pencils (4 transposes of a real field each), `particles` a
/// rank's particles.
fn rank_traffic(
    block: [usize; 3],
    grid: [usize; 2],
    ffts: f64,
    filtered: f64,
    particles: f64,
    n: usize,
) -> RankTraffic {
    let [bx, by, bz] = block.map(|c| c as f64);
    let layer = bx * ((by + 2.0) * (bz + 2.0) - by * bz);
    // A transpose inside a group of p ranks keeps 1/p of the array.
    let away = |p: usize| (p as f64 - 1.0) / p as f64;
    let [p1, p2] = grid;
    let round = 2.0 * (away(p1) + away(p2));
    let spectrum = 16.0 * (bx / 2.0 + 1.0) * by * bz;
    let real = 8.0 * bx * by * bz;
    let round_messages = 2.0 * ((p1 - 1) + (p2 - 1)) as f64;
    RankTraffic {
        halo: 8.0 * layer * FIELD_LAYERS,
        transpose: round * (ffts * spectrum + filtered * real),
        particles: PARTICLE_EXCHANGES * particles * layer / (bx * by * bz) * PARTICLE_RECORD,
        messages: HALO_EXCHANGES * HALO_MESSAGES
            + (ffts + filtered) * round_messages
            + PARTICLE_EXCHANGES * HALO_MESSAGES
            + REDUCTIONS * 2.0 * (n as f64).log2().ceil(),
    }
}

/// The time estimate on `n` ranks of one thread each: this machine's
/// per-core throughput divided over the ranks, plus the traffic of the
/// largest block at the assumed network.
fn ranks_time(o: &mut String, case: &mesoflow::Case, n: usize, steps: f64, sub: f64) -> Result<()> {
    let d = mesoflow::parallel::decomposition(case, n)?;
    let block = largest_block(&d, n);
    let implicit = case.fluid.config_text.lines().any(|l| {
        let l = l.replace(' ', "");
        l.starts_with("viscous=\"implicit\"")
    });
    // Two projections per step; the implicit viscous filter adds three
    // convolutions per stage.
    let ffts = 2.0 + if implicit { 6.0 } else { 0.0 };
    let two_way = case.spec.coupling.mode == CouplingMode::TwoWay;
    let filtered = if two_way && case.filter.is_some() { 4.0 } else { 0.0 };
    let share = (block[1] * block[2]) as f64 / (d.global[1] * d.global[2]) as f64;
    let t = rank_traffic(block, d.grid, ffts, filtered, case.scene.n_particles as f64 * share, n);
    let bandwidth = NODE_BANDWIDTH / n.min(RANKS_PER_NODE) as f64;
    let compute = estimate(case, 1.0, sub, 1) * share;
    let comm = t.messages * LATENCY_S + (t.halo + t.transpose + t.particles) / bandwidth;
    let per_step = compute + comm;
    let mb = |b: f64| b / 1e6;
    writeln!(
        o,
        "  on {n} ranks of one thread, per step and rank (the largest block, once every stage is distributed; docs/distributed.md): halo {:.1} MB, transposes {:.1} MB ({ffts} FFT convolutions, {filtered} filtered fields), particle records {:.1} MB, {:.0} messages; assumed network: {:.0} us per message, {:.0} GB/s per node shared by {} ranks: compute {compute:.3e} s (this machine's per-core throughput, as above, over the ranks) + communication {comm:.3e} s = {per_step:.3e} s per step, about {:.3e} s ({:.1} days) for {steps} steps",
        mb(t.halo),
        mb(t.transpose),
        mb(t.particles),
        t.messages,
        LATENCY_S * 1e6,
        NODE_BANDWIDTH / 1e9,
        n.min(RANKS_PER_NODE),
        per_step * steps,
        per_step * steps / 86400.0
    )?;
    Ok(())
}

fn g0(alpha: f64) -> f64 {
    (1.0 - alpha / 2.0) / (1.0 - alpha).powi(3)
}

/// Advice from the scene's dimensionless groups and the initial state:
/// models that will do nothing, the Δt limit that binds and the one that
/// will once clusters form.
fn scene_advice(case: &mesoflow::case::Case, sim: &Simulation) -> Result<Vec<String>> {
    let s = case.scene;
    let n = s.n_particles;
    let mut out = Vec::new();
    let run_time = match case.end {
        End::Time(t) => t,
        End::Steps(k) => k as f64 * sim.clock.dt,
    };
    // Models with nothing to act on.
    if n == 0 {
        let idle: Vec<&str> = [
            case.drag.as_ref().map(|_| "[drag]"),
            case.collisions.as_ref().map(|_| "[collisions]"),
            case.statistics.as_ref().map(|_| "[statistics]"),
            case.filter.as_ref().map(|_| "[filter]"),
        ]
        .into_iter()
        .flatten()
        .collect();
        if !idle.is_empty() {
            out.push(format!("no particles: {} act on nothing", idle.join(", ")));
        }
    }
    if let Some(c) = &case.collisions {
        let sub = sim.substeps()?;
        let cost = if sub > 1 {
            format!(" (it costs {sub} particle sub-steps per fluid step)")
        } else {
            String::new()
        };
        // Can particles ever approach each other? Not when they all start
        // with one velocity and feel one and the same force: one-way
        // coupling in a uniform prescribed flow.
        let fl = sim.collision_scales().max_fluctuation;
        // A fluid whose velocity is uniform and that the particles do not
        // act on stays uniform in a periodic box: read from its fields,
        // not from its keys.
        let uniform_flow = sim.fluid_is_uniform()?;
        let one_way = case.spec.coupling.mode == CouplingMode::OneWay;
        if n == 1 {
            out.push(format!(
                "[collisions] \"{}\": one particle has nobody to collide with{cost}",
                c.model
            ));
        } else if n > 1 && one_way && uniform_flow && fl == 0.0 {
            out.push(format!(
                "[collisions] \"{}\": every particle starts with the same velocity in a uniform flow without two-way coupling, so no two ever approach: the model is unnecessary{cost}",
                c.model
            ));
        } else if n > 1 && one_way && uniform_flow && fl > 0.0 {
            // Every particle feels the same forces, so each pair moves
            // apart or together on a straight line at its initial relative
            // velocity — decaying as e^(−t/τp) with drag, over a path of
            // |Δu| τp (1 − e^(−T/τp)), or |Δu| T without.
            let reach = |du: f64| {
                if case.drag.is_some() {
                    du * s.tau_p * (1.0 - (-run_time / s.tau_p).exp())
                } else {
                    du * run_time
                }
            };
            let p = &sim.particles;
            let l = s.mesh.lengths();
            let verdict = if n <= 2000 {
                // Closest approach of every pair (nearest periodic image).
                let mut meet = false;
                let mut far = false;
                'pairs: for i in 0..n {
                    for j in i + 1..n {
                        let mut r = [0.0; 3];
                        let mut v = [0.0; 3];
                        for k in 0..3 {
                            let d = p.x[k][j] - p.x[k][i];
                            r[k] = d - l[k] * (d / l[k]).round();
                            v[k] = p.u[k][j] - p.u[k][i];
                        }
                        let vn = v.iter().map(|x| x * x).sum::<f64>().sqrt();
                        let path = reach(vn);
                        if path > 0.5 * l.iter().cloned().fold(f64::INFINITY, f64::min) {
                            far = true;
                            break 'pairs;
                        }
                        let rv: f64 = (0..3).map(|k| r[k] * v[k]).sum();
                        // Along the unit direction of v, the approach over
                        // [0, path].
                        let t = if vn > 0.0 { (-rv / vn).clamp(0.0, path) } else { 0.0 };
                        let dmin = (0..3)
                            .map(|k| (r[k] + if vn > 0.0 { v[k] / vn * t } else { 0.0 }).powi(2))
                            .sum::<f64>()
                            .sqrt();
                        if dmin <= 0.5 * (p.d[i] + p.d[j]) {
                            meet = true;
                            break 'pairs;
                        }
                    }
                }
                (!meet && !far).then(|| "no pair's straight path brings it into contact".to_string())
            } else {
                // Kinetic theory: collision frequency per particle
                // f = (24/√π) αp g0 √Θ/dp, integrated over the decaying
                // fluctuations.
                let m = sim.up_mean();
                let theta = (0..n)
                    .map(|i| (0..3).map(|k| (p.u[k][i] - m[k]).powi(2)).sum::<f64>())
                    .sum::<f64>()
                    / (3.0 * n as f64);
                let a = s.volume_fraction;
                let f0 = 24.0 / std::f64::consts::PI.sqrt() * a * g0(a) * theta.sqrt() / s.d_p;
                let per = reach(f0);
                (per < 0.01).then(|| {
                    format!("by kinetic theory (Theta = {theta:.3e}, alpha_p = {a:.3e}) a particle collides {per:.2e} times in the run")
                })
            };
            if let Some(why) = verdict {
                out.push(format!(
                    "[collisions] \"{}\": one-way coupling in a uniform flow, so particles move apart or together in straight lines, and {why}: the model is unnecessary{cost}",
                    c.model
                ));
            }
        }
    }
    // The Δt limit that binds, and the next one.
    let limits = sim.limits()?;
    if limits.len() > 1 && limits[1].dt.is_finite() {
        out.push(format!(
            "dt is set by {}; the next limit, {}, is {:.2}x larger",
            sim.clock.dt_source,
            limits[1].name,
            limits[1].dt / limits[0].dt
        ));
    } else if let Some(l) = limits.first().filter(|l| l.dt.is_finite()) {
        out.push(format!(
            "dt is set by {} (the only limit: {})",
            sim.clock.dt_source, l.name
        ));
    }
    // The explicit coupling is first order: the per-step slip factor
    // 1 − (1 + φ)(1 − e^(−z)) against the exact e^(−(1+φ)z), z = βΔt, as a
    // relative error of the relaxation rate.
    let bmax = sim.beta().iter().cloned().fold(0.0, f64::max);
    let local = sim.coupling.response.is_some();
    if local && bmax > 0.0 && n > 0 {
        out.push(
            "the gas responds locally over a step (coupling.fluid_response = \"local\", docs/coupling.md): a homogeneous suspension relaxes exactly at any dt after the first step, and from the second step on the explicit coupling's limits do not apply (the first, with no gas history yet, is frozen and keeps them, as listed)"
                .to_string(),
        );
    } else if sim.coupling.two_way && bmax > 0.0 && n > 0 {
        let z = bmax * sim.clock.dt;
        // The fraction of the slip a particle gives up over a step: exact
        // (1 − e^(−z)) for the exponential integrators, z − z²/2 for rk2.
        let given = if case.spec.particles.integrator == Integrator::Rk2 {
            z - 0.5 * z * z
        } else {
            -(-z).exp_m1()
        };
        let rate_error = |phi: f64| {
            let a = 1.0 - (1.0 + phi) * given;
            (a > 0.0).then(|| a.ln() / (-(1.0 + phi) * z) - 1.0)
        };
        let phi_now = sim.local_mass_loading_max();
        let a5 = (5.0 * s.volume_fraction).min(0.5);
        let phi5 = s.rho_p * a5 / (s.rho_f * (1.0 - a5));
        if let Some(now) = rate_error(phi_now) {
            let later = rate_error(phi5).map_or(String::new(), |e| {
                format!("; at 5 <alpha_p> (phi_loc = {phi5:.1}) {:.1}%", 100.0 * e)
            });
            out.push(format!(
                "two-way coupling is first order in dt (cases/README.md, \"Order in Δt\"): at dt = {:.3e} the slip in the densest cell now (phi_loc = {phi_now:.2}) relaxes {:.1}% too fast per step{later}",
                sim.clock.dt,
                100.0 * now
            ));
        }
    }
    // Clusters raise the local mass loading: CIT's densest cells reach
    // ~5⟨αp⟩ after the coupling filter (cit-smoke: 0.045 at ⟨αp⟩ = 0.01).
    if sim.coupling.two_way && !local && case.g > 0.0 && n > 1 && case.drag.is_some() {
        let a5 = (5.0 * s.volume_fraction).min(0.5);
        let phi5 = s.rho_p * a5 / (s.rho_f * (1.0 - a5));
        let beta = 1.0 / s.tau_p;
        let bound = -(-1.0 / (1.0 + phi5)).ln_1p() / beta;
        let fluid = limits
            .iter()
            .filter(|l| l.name.starts_with("fluid"))
            .map(|l| l.dt * case.spec.time.cfl)
            .fold(f64::INFINITY, f64::min);
        if case.dt.is_none() && bound < fluid {
            let theirs = if fluid.is_finite() {
                format!("below the fluid's {fluid:.3e}")
            } else {
                "(the fluid's own limit comes from its flow: none at rest)".to_string()
            };
            out.push(format!(
                "once clusters reach alpha_p = {a5:.3} (5 <alpha_p>, as in CIT) the two-way coupling bound, {bound:.3e} {}, binds {theirs}: expect smaller steps then",
                case.time_unit()
            ));
        } else if let Some(dt) = case.dt.filter(|dt| *dt > bound) {
            out.push(format!(
                "time.dt = {dt} will be refused once clusters reach alpha_p = {a5:.3} (5 <alpha_p>, as in CIT): the two-way coupling bound is then {bound:.3e}"
            ));
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The paper's case on 256 ranks (blocks of 2048 x 32 x 32 on a 16 x 16
    /// grid), counted by hand: a ghost layer is 2048 (34² − 32²) = 270,336
    /// cells; a transpose round sends 2 (15/16 + 15/16) = 3.75 arrays, of a
    /// spectrum (16 B × 1025 × 32 × 32) or a real field (8 B × 2048 × 32 × 32).
    #[test]
    fn the_traffic_of_the_papers_case_on_256_ranks() {
        let particles = 53_654_210.0 / 256.0;
        let t = rank_traffic([2048, 32, 32], [16, 16], 2.0, 4.0, particles, 256);
        assert_eq!(t.halo, 8.0 * 270_336.0 * 39.0);
        assert_eq!(
            t.transpose,
            3.75 * (2.0 * 16.0 * 1025.0 * 1024.0 + 4.0 * 8.0 * 2048.0 * 1024.0)
        );
        let ghosts = particles * 132.0 / 1024.0;
        assert!((t.particles - 3.0 * ghosts * 168.0).abs() < 1e-6 * t.particles);
        // 12 halo exchanges of 8 messages; 6 transpose rounds of 2 (15 + 15);
        // 3 particle exchanges of 8; 6 reductions of 2 log2(256).
        assert_eq!(t.messages, 96.0 + 360.0 + 24.0 + 96.0);
    }
}
