//! `mesoflow bench roofline`: every stage of the coupled step against the
//! memory-bandwidth bound, in one process.
//!
//! 1. The case runs `steps` steps (after one untimed step) on `threads`
//!    threads, statistics off; each stage's wall time comes from the
//!    step's own timers.
//! 2. The STREAM triad `a = b + s c` runs on the same number of threads
//!    over three arrays of 2^25 `f64` (256 MiB each, far beyond any cache),
//!    best of 10; its bandwidth counts 24 bytes per element, as STREAM does.
//! 3. Per stage, the bytes it must move per step ([`traffic`]) over the
//!    triad bandwidth is its bound; the table gives the time, the bytes, the
//!    achieved GB/s, its fraction of the triad and time over bound.
//! 4. The peak resident set of the run against `mesoflow check`'s memory
//!    model (measured before the triad's arrays exist).
//!
//! The traffic model (one f64 = 8 bytes, each array read or written once
//! per pass; "w" below is words per cell or per particle) is the
//! compulsory traffic of a fused implementation of what each stage
//! computes, not of the code as it stands:
//!
//! | stage | per particle | per cell |
//! |---|---|---|
//! | interpolate (per call: stages × sub-steps per step) | read x, write uf, αf, stress: 10 w | read u, αf, ∇p, ∇·σ at the cells the particles touch (min(cells, 8 particles)): 10 w |
//! | forces (per call, as interpolate) | read uf, up, αf, d; write β, rest: 12 w | – |
//! | collide (per sub-step) | list: x, u, ω, d, m (11 w); kick: x, u, ω read and written (18 w) | – |
//! | advance (per stage and sub-step; the sort once) | read x, u, uf, β, rest, stress; write x, u: 22 w; sort: 11 state words read and written, key and permutation: 24 w | – |
//! | project (two-way, once) | read x, weight, start and end velocity, β: 11 w | deposit 4 fields (4 w), filter them (3 sweeps × read + write × 4 fields: 24 w), αp, αf, αf_prev, exchange from them (read 4, write 6): 38 w |
//! | body force (two-way with `body_force = "mixture"`, once; nothing to move with `"fluid"`, where the fluid reports G) | – | read αp: 1 w |
//! | fluid (once) | – | in: m, αf old and new, source (8 w); Heun's intermediate written and read (6 w); two projections, each a divergence and an FFT Poisson solve (~8 w); out: m, u, ∇p, ∇·σ (12 w): 42 w |
//!
//! The total is the bound of the coupled step.

use std::fmt::Write as _;
use std::path::Path;
use std::time::Instant;

use anyhow::Result;
use rayon::prelude::*;

use mesoflow::case::{BodyForce, CouplingMode};
use mesoflow::host::host;
use mesoflow::loader::Search;
use mesoflow::run::load;
use mesoflow::sim::{Simulation, Stage};

/// Bytes a stage must move per step, given the calls the step made of it.
struct Traffic {
    stage: Stage,
    bytes: f64,
}

/// The STREAM triad's bandwidth in bytes/s on the current rayon pool:
/// best of `reps` over arrays of `n` elements (first touched in parallel,
/// so each thread's pages are its own).
pub fn triad(n: usize, reps: usize) -> f64 {
    const CH: usize = 1 << 14;
    let mut a = vec![0.0f64; n];
    let mut b = vec![0.0f64; n];
    let mut c = vec![0.0f64; n];
    a.par_chunks_mut(CH).for_each(|x| x.fill(1.0));
    b.par_chunks_mut(CH).for_each(|x| x.fill(2.0));
    c.par_chunks_mut(CH).for_each(|x| x.fill(0.5));
    let s = 3.0;
    let mut best = f64::INFINITY;
    for _ in 0..reps {
        let t0 = Instant::now();
        a.par_chunks_mut(CH)
            .zip(b.par_chunks(CH))
            .zip(c.par_chunks(CH))
            .for_each(|((a, b), c)| {
                for ((a, b), c) in a.iter_mut().zip(b).zip(c) {
                    *a = b + s * c;
                }
            });
        best = best.min(t0.elapsed().as_secs_f64());
    }
    // Keep the result observable.
    assert!(a[n / 2] == 3.5, "triad result");
    24.0 * n as f64 / best
}

/// The traffic of each stage per step, from the step's calls: `calls` is
/// the number of (stage, sub-step) particle passes per step, `subs` the
/// sub-steps per step (both averaged over the timed steps).
fn traffic(sim: &Simulation, calls: f64, subs: f64) -> Vec<Traffic> {
    let w = 8.0;
    let np = sim.particles.len() as f64;
    let nc = sim.mesh.n_cells() as f64;
    let two_way = sim.case.spec.coupling.mode == CouplingMode::TwoWay;
    let touched = nc.min(8.0 * np);
    let mut v = vec![
        Traffic {
            stage: Stage::Interpolate,
            bytes: calls * w * (10.0 * np + 10.0 * touched),
        },
        Traffic {
            stage: Stage::Forces,
            bytes: calls * w * 12.0 * np,
        },
    ];
    if sim.collider.is_some() {
        v.push(Traffic {
            stage: Stage::Collide,
            bytes: subs * w * 29.0 * np,
        });
    }
    v.push(Traffic {
        stage: Stage::Advance,
        bytes: calls * w * 22.0 * np + w * 24.0 * np,
    });
    if two_way {
        v.push(Traffic {
            stage: Stage::Project,
            bytes: w * (11.0 * np + 38.0 * nc),
        });
        if sim.case.body_force == BodyForce::Mixture {
            v.push(Traffic {
                stage: Stage::BodyForce,
                bytes: w * nc,
            });
        }
        v.push(Traffic {
            stage: Stage::Fluid,
            bytes: w * 42.0 * nc,
        });
    }
    v
}

/// Run the roofline benchmark of `case_path` and return its report
/// (markdown).
pub fn roofline(case_path: &Path, steps: u64, threads: usize, search: Option<Search>) -> Result<String> {
    let (mut case, registry) = load(case_path, search)?;
    case.statistics = None;
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build()?;
    let mut o = String::new();
    // This process before the run (binary, libraries, plugins loaded).
    let base = mesoflow::host::resident_bytes("VmRSS").unwrap_or(0) as f64;
    let (sim, calls, subs, stepping, faults) = pool.install(|| -> Result<_> {
        let mut sim = Simulation::new(case.clone(), &registry, host(threads))?;
        // One untimed step: the first step's allocations and page faults.
        sim.step(f64::INFINITY, &mut ())?;
        sim.timers = Default::default();
        let faults0 = mesoflow::host::minor_faults();
        let (mut calls, mut subs) = (0u64, 0u64);
        for _ in 0..steps {
            sim.step(f64::INFINITY, &mut ())?;
            subs += sim.clock.n_sub;
            calls += sim.clock.n_sub * case.spec.particles.integrator.stages() as u64;
        }
        let stepping = sim.timers.stepping.as_secs_f64();
        let faults = faults0
            .zip(mesoflow::host::minor_faults())
            .map(|(a, b)| (b - a) as f64 / steps as f64);
        Ok((
            sim,
            calls as f64 / steps as f64,
            subs as f64 / steps as f64,
            stepping,
            faults,
        ))
    })?;
    let resident = mesoflow::host::resident_bytes("VmHWM");
    let model = mesoflow::sim::footprint::footprint(&case, &registry, host(threads))?;
    let bw = pool.install(|| triad(1 << 25, 10));
    let per_step = |s: f64| s / steps as f64;
    writeln!(
        o,
        "case {} ({}): {} cells, {} particles, {steps} steps after one untimed, {threads} thread(s), statistics off; {:.2} particle passes and {:.2} sub-steps per step",
        case.name,
        case.file,
        sim.mesh.n_cells(),
        sim.particles.len(),
        calls,
        subs
    )?;
    writeln!(
        o,
        "STREAM triad on {threads} thread(s), same process: {:.2} GB/s\n",
        bw / 1e9
    )?;
    writeln!(
        o,
        "| stage | ms per step | model MB per step | achieved GB/s | of triad | bound ms | time / bound |"
    )?;
    writeln!(o, "|---|---:|---:|---:|---:|---:|---:|")?;
    let (mut t_sum, mut b_sum) = (0.0, 0.0);
    for t in traffic(&sim, calls, subs) {
        let secs = per_step(sim.timers.total[t.stage as usize].as_secs_f64());
        t_sum += secs;
        b_sum += t.bytes;
        let bound = t.bytes / bw;
        writeln!(
            o,
            "| {} | {:.2} | {:.1} | {:.2} | {:.0}% | {:.2} | {:.1}x |",
            t.stage.name(),
            1e3 * secs,
            t.bytes / 1e6,
            t.bytes / secs / 1e9,
            100.0 * t.bytes / secs / bw,
            1e3 * bound,
            secs / bound
        )?;
    }
    let whole = per_step(stepping);
    writeln!(
        o,
        "| **coupled step** (stages above: {:.2} ms) | {:.2} | {:.1} | {:.2} | {:.0}% | {:.2} | {:.1}x |",
        1e3 * t_sum,
        1e3 * whole,
        b_sum / 1e6,
        b_sum / whole / 1e9,
        100.0 * b_sum / whole / bw,
        1e3 * b_sum / bw,
        whole * bw / b_sum
    )?;
    let nc = sim.mesh.n_cells() as f64;
    let np = sim.particles.len() as f64;
    writeln!(
        o,
        "\nper cell: fluid {:.1} ns, project {:.1} ns; per particle pass: interpolate {:.1} ns, forces {:.1} ns, advance {:.1} ns; per particle sub-step: collide {:.1} ns",
        1e9 * per_step(sim.timers.total[Stage::Fluid as usize].as_secs_f64()) / nc,
        1e9 * per_step(sim.timers.total[Stage::Project as usize].as_secs_f64()) / nc,
        1e9 * per_step(sim.timers.total[Stage::Interpolate as usize].as_secs_f64()) / (np * calls),
        1e9 * per_step(sim.timers.total[Stage::Forces as usize].as_secs_f64()) / (np * calls),
        1e9 * per_step(sim.timers.total[Stage::Advance as usize].as_secs_f64()) / (np * calls),
        1e9 * per_step(sim.timers.total[Stage::Collide as usize].as_secs_f64()) / (np * subs),
    )?;
    if let Some(f) = faults {
        writeln!(
            o,
            "minor page faults per step: {f:.0} ({:.1} MiB of pages the kernel maps and zeroes: memory allocated and returned within a step)",
            f * 4096.0 / (1u64 << 20) as f64
        )?;
    }
    let mib = |b: f64| b / (1u64 << 20) as f64;
    let modelled = base + model.shares.iter().map(|s| s.bytes).sum::<u64>() as f64;
    match resident {
        Some(r) => writeln!(
            o,
            "peak resident set of the run: {:.1} MiB ({:.1} MiB before it); (peak − 150 B per particle)/cells = {:.0} B per cell; the memory model without a checkpoint (none is written here), this process included: {:.1} MiB, measured/model {:.2}",
            mib(r as f64),
            mib(base),
            (r as f64 - np * 150.0) / nc,
            mib(modelled),
            r as f64 / modelled
        )?,
        None => writeln!(o, "peak resident set: not available (no /proc/self/status)")?,
    }
    Ok(o)
}
