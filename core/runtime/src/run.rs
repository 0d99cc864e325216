//! `mesoflow run`: load the case and the plugins, build the simulation on
//! the runtime's thread pool, step it to the end with progress and
//! outputs.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{anyhow, Context, Result};

use crate::case::{Case, End};
use crate::checkpoint;
use crate::host::host;
use crate::loader::{Registry, Search};
use crate::output::{prepare_dir, Outputs};
use crate::progress::Progress;
use crate::sim::Simulation;

/// What `mesoflow run` was asked to do.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// The case file.
    pub case: PathBuf,
    /// The case's text instead of the file's, with the label its errors
    /// carry (relative paths in it still resolve against `case`'s
    /// directory). `mesoflow study` runs its variants this way.
    pub case_text: Option<(String, String)>,
    /// Run directory (default: `[output] dir` or `runs/<name>`).
    pub out: Option<PathBuf>,
    /// Stop after this many steps (overrides the case).
    pub steps: Option<u64>,
    /// Stop at this time (overrides the case).
    pub until: Option<f64>,
    /// Threads in total (default: all cores).
    pub threads: Option<usize>,
    /// Replace an existing run directory.
    pub overwrite: bool,
    /// No progress output.
    pub quiet: bool,
    /// Where to find plugins (default: [`Search::standard`]).
    pub search: Option<Search>,
    /// Continue from this checkpoint file or run directory (its latest
    /// checkpoint).
    pub restart: Option<PathBuf>,
    /// With `restart`: the case's `[time]` step (`dt`, `cfl`) differs from
    /// the run's; it continues with the new step from the checkpoint.
    pub new_time_step: bool,
    /// With `restart`: the statistics start again (the tables in `stats/`
    /// move to `stats-replaced-at-STEP/`).
    pub reset_statistics: bool,
}

/// What a finished run reports.
#[derive(Debug, Clone)]
pub struct RunReport {
    /// The run directory.
    pub dir: PathBuf,
    /// Steps done.
    pub steps: u64,
    /// Final time.
    pub time: f64,
    /// Wall time in seconds.
    pub wall_s: f64,
    /// The process's peak resident set (Linux `VmHWM`) at the end, if known.
    pub peak_resident_bytes: Option<u64>,
}

/// The number of threads to use.
pub fn thread_count(requested: Option<usize>) -> usize {
    requested.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
}

/// Load the case and its plugins.
pub fn load(case_path: &std::path::Path, search: Option<Search>) -> Result<(Case, Registry)> {
    load_case(case_path, None, search)
}

/// Load a case, from `text` (label, source) when given, and its plugins.
fn load_case(
    case_path: &std::path::Path,
    text: Option<&(String, String)>,
    search: Option<Search>,
) -> Result<(Case, Registry)> {
    let case = match text {
        None => Case::from_file(case_path)?,
        Some((label, src)) => {
            let dir = case_path.parent().map(std::path::Path::to_path_buf).unwrap_or_default();
            let stem = case_path
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_else(|| "case".into());
            Case::from_source(label, &dir, &stem, src)?
        }
    };
    // A case's own grid must fit its mesh wherever it runs (on one rank it
    // is not used, but a grid the mesh cannot take is an error now, not on
    // the cluster).
    if let Some(n) = crate::parallel::grid_ranks(&case)? {
        crate::parallel::decomposition(&case, n)?;
    }
    let files: Vec<PathBuf> = case.spec.plugins.iter().map(|p| case.dir.join(p)).collect();
    let search = match search {
        Some(mut s) => {
            s.files.extend(files);
            s
        }
        None => Search::standard(files),
    };
    let registry = Registry::load(search).map_err(|e| anyhow!(e))?;
    Ok((case, registry))
}

/// Run a case to its end.
pub fn run(opts: &RunOptions) -> Result<RunReport> {
    let (case, registry, threads, dir, stop) = prepare(opts)?;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .context("cannot start the thread pool")?;
    pool.install(|| run_in(opts, case, &registry, threads, &dir, &stop, None))
}

/// Run a case to its end as one of the ranks of `comm` (`mpirun -np N
/// mesoflow run`; see [`Simulation::distribute`]). The stepping thread is
/// the one that started MPI (funnelled) and the first of the global rayon
/// pool's `--threads` threads per rank. Rank 0 writes the outputs.
/// A failure inside a step is [`StepFailure`]: that rank alone knows
/// it, and the caller must end every rank (the others wait for it).
pub fn run_distributed(opts: &RunOptions, comm: &'static crate::parallel::Comm) -> Result<RunReport> {
    let (case, registry, threads, dir, stop) = prepare(opts)?;
    Simulation::distributable(&case).map_err(anyhow::Error::msg)?;
    let decomp = crate::parallel::decomposition(&case, comm.size())?;
    let cart = comm.cart(decomp)?;
    // The stepping thread is one of the pool's (the others are started
    // beside it): parallel loops run on it without a hand-over, and one
    // thread per rank is one thread.
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .use_current_thread()
        .build_global()
        .context("cannot start the thread pool")?;
    run_in(opts, case, &registry, threads, &dir, &stop, Some(cart))
}

/// A distributed run that failed while stepping on this rank: the other
/// ranks wait for it in their next exchange, so the caller ends them all
/// (`Comm::abort`) after printing the cause (the error's source).
#[derive(Debug)]
pub struct StepFailure;

impl std::fmt::Display for StepFailure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("failed while stepping")
    }
}

/// A distributed run that another rank could not set up (rank 0 says
/// why): this rank stops without a word.
#[derive(Debug)]
pub struct FailedElsewhere;

impl std::fmt::Display for FailedElsewhere {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("another rank could not set the run up")
    }
}

/// `r`, unless another rank of `cart` failed too (every rank calls this
/// together): then all stop here, the failing ones with their errors.
fn agree<T>(cart: Option<&crate::parallel::Cart<'static>>, r: Result<T>) -> Result<T> {
    let Some(c) = cart else { return r };
    let failed = c.all_gather(&[u64::from(r.is_err())]).iter().any(|f| f[0] != 0);
    match r {
        Ok(_) if failed => Err(anyhow!(FailedElsewhere)),
        r => r,
    }
}

type Prepared = (Case, Registry, usize, PathBuf, Arc<AtomicBool>);

/// The case with the command line's end, the plugins, the thread count,
/// the run directory and the stop flag of SIGINT / SIGTERM.
fn prepare(opts: &RunOptions) -> Result<Prepared> {
    let (mut case, registry) = load_case(&opts.case, opts.case_text.as_ref(), opts.search.clone())?;
    if let Some(n) = opts.steps {
        case.end = End::Steps(n);
    }
    if let Some(t) = opts.until {
        if !(t.is_finite() && t > 0.0) {
            return Err(anyhow!("--until must be a time > 0 (got {t})"));
        }
        case.end = End::Time(t);
    }
    let threads = thread_count(opts.threads);
    if threads == 0 {
        return Err(anyhow!("--threads must be >= 1"));
    }
    let dir = opts
        .out
        .clone()
        .or_else(|| case.spec.output.dir.as_ref().map(PathBuf::from))
        .unwrap_or_else(|| PathBuf::from("runs").join(&case.name));
    // SIGINT / SIGTERM: finish the step, write a checkpoint, stop.
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, Arc::clone(&stop)).context("cannot install the signal handlers")?;
    }
    Ok((case, registry, threads, dir, stop))
}

/// The run itself, alone (`cart` none) or as one rank.
fn run_in(
    opts: &RunOptions,
    case: Case,
    registry: &Registry,
    threads: usize,
    dir: &std::path::Path,
    stop: &AtomicBool,
    cart: Option<crate::parallel::Cart<'static>>,
) -> Result<RunReport> {
    let dir = dir.to_path_buf();
    let start = Instant::now();
    // Kept for the run: the hosts' exchanges hold it.
    let cart: Option<&'static crate::parallel::Cart<'static>> = cart.map(|c| &*Box::leak(Box::new(c)));
    let mut sim = Simulation::new_on(case, registry, host(threads), cart)?;
    let root = cart.is_none_or(|c| c.rank == 0);
    let quiet = opts.quiet || !root;
    let case_text = crate::output::case_toml(&sim)?;
    let digest = checkpoint::case_digest(&case_text)?;
    let restored = (|| -> Result<Option<Vec<u8>>> {
        Ok(match &opts.restart {
            Some(from) => {
                let path = checkpoint::resolve(from)?;
                let expect = match opts.new_time_step {
                    true => checkpoint::digest_before_step_change(&dir, &case_text)?,
                    false => digest,
                };
                let expect = (expect, sim.particles.len());
                // On several ranks each reads its part (format 3).
                let restored = match cart.filter(|c| c.decomp.ranks() > 1) {
                    Some(c) => checkpoint::read_ranks(&path, expect, c, sim.gas_on_blocks())?,
                    None => checkpoint::Restored::Whole(checkpoint::read(&path, Some(expect))?),
                };
                let reset = |st: &mut checkpoint::SimState| {
                    if opts.reset_statistics {
                        // The statistics model then stays as `new` made it.
                        st.statistics = Default::default();
                        st.statistics_samples = 0;
                    }
                };
                let outputs = match restored {
                    checkpoint::Restored::Whole(mut ck) => {
                        reset(&mut ck.sim);
                        sim.restore_checkpoint(ck.sim)
                            .map_err(|e| anyhow!("{}: {e:#}", path.display()))?;
                        ck.outputs
                    }
                    checkpoint::Restored::Part(mut part) => {
                        reset(&mut part.sim);
                        let outputs = std::mem::take(&mut part.outputs);
                        let c = cart.ok_or_else(|| anyhow!("a checkpoint's part without ranks (a defect)"))?;
                        sim.restore_part(part, c)
                            .map_err(|e| anyhow!("{}: {e:#}", path.display()))?;
                        outputs
                    }
                };
                if !dir.join("monitor.csv").exists() {
                    return Err(anyhow!(
                    "{}: no run directory to continue (restart writes into the run directory of the case, here {}; give --out)",
                    path.display(),
                    dir.display()
                ));
                }
                if !quiet {
                    eprintln!(
                        "mesoflow: restarting from {} at step {} (t = {})",
                        path.display(),
                        sim.clock.step,
                        sim.clock.time
                    );
                }
                if opts.new_time_step {
                    let before = sim.clock.dt;
                    sim.clock.epoch = (sim.clock.step, sim.clock.time);
                    if root {
                        // Said even with --quiet: the run is no longer the
                        // bits of one without the restart.
                        eprintln!(
                            "mesoflow: the step changes at step {} (t = {}): the last was {before}, now {}; from here the run is not the one the old step would have given",
                            sim.clock.step,
                            sim.clock.time,
                            match sim.case.dt {
                                Some(dt) => format!("time.dt = {dt}"),
                                None => format!("cfl = {} of the limits", sim.case.spec.time.cfl),
                            }
                        );
                    }
                }
                Some(outputs)
            }
            None => {
                // Checked now, written once the run is set up (with the gas
                // on the ranks' blocks its initial state is formed then,
                // and can still be refused).
                if root {
                    crate::output::dir_takes_a_run(&dir, opts.overwrite, &opts.case)?;
                }
                None
            }
        })
    })();
    // Rank 0 alone prepares the run directory.
    let restored = agree(cart, restored)?;
    if let Some(cart) = cart {
        sim.distribute(cart, registry)?;
    }
    if opts.restart.is_none() {
        let prepared = match root {
            true => prepare_dir(&dir, opts.overwrite, &opts.case),
            false => Ok(()),
        };
        agree(cart, prepared)?;
    }
    // A distributed run's ranks write their parts of the snapshots: those
    // of the initial state now, together.
    sim.write_snapshots_into(&dir);
    let written = match (sim.distributed().is_some(), &restored) {
        (true, None) => sim
            .prepare_monitors()
            .and_then(|_| crate::output::write_snapshots(&mut sim, &dir, true, true)),
        _ => Ok(Default::default()),
    };
    // Rank 0's outputs (alone: the run's), from its own part of the state:
    // what they read of the whole run the ranks reduced or wrote above.
    let out = written.and_then(|written| -> Result<Option<Outputs>> {
        if !root {
            return Ok(None);
        }
        match &restored {
            Some(state) => {
                let mut out = Outputs::resume(&dir, &sim, state)?;
                if opts.reset_statistics {
                    out.restart_statistics(&sim)?;
                }
                Ok(Some(out))
            }
            None => Outputs::create(&dir, &sim, written).map(Some),
        }
    });
    let failed = sim.any_rank(out.is_err());
    let mut out = match out {
        Ok(_) if failed => return Err(anyhow!(FailedElsewhere)),
        out => out?,
    };
    let end = sim.case.end;
    let mut progress = Progress::new(end, sim.case.spec.output.progress_seconds, quiet);
    if opts.restart.is_some() {
        progress.resume(sim.clock.step, sim.clock.time);
    }
    let unit = sim.case.time_unit();
    let o = sim.case.spec.output.clone();
    let mut last_checkpoint = Instant::now();
    let write_checkpoint = |sim: &mut Simulation, out: &mut Option<Outputs>| -> Result<PathBuf> {
        let path = checkpoint::file_name(&dir, sim.clock.step);
        // Rank 0 flushes its statistics tables and gives its outputs'
        // state; every rank gives its part (the ranks then agree, so that
        // none waits in the write for one that failed).
        let outputs = match out {
            Some(o) => o.flush_statistics(sim).map(|_| o.save_state()),
            None => Ok(Vec::new()),
        };
        let part = sim.checkpoint_part();
        let state = sim.checkpoint_state();
        let failed = sim.any_rank(outputs.is_err() || part.is_err() || state.is_err());
        let (outputs, part, state) = (outputs?, part?, state?);
        if failed {
            return Err(anyhow!(FailedElsewhere));
        }
        checkpoint::write(&path, &state, part, &outputs, digest, &sim.case.name)?;
        let pruned = match out {
            Some(_) => checkpoint::prune(&dir, o.checkpoint_keep as usize),
            None => Ok(()),
        };
        agree(cart, pruned)?;
        Ok(path)
    };
    let mut interrupted = None;
    let mut checkpointed_at = None;
    // A fixed step the limits refused: the state it would have started
    // from, kept.
    let mut refused_kept = None;
    let result = (|| -> Result<()> {
        loop {
            let max_dt = match end {
                End::Steps(n) if sim.clock.step >= n => break,
                End::Steps(_) => f64::INFINITY,
                // Within rounding of the end time: done.
                End::Time(t) if sim.clock.time >= t * (1.0 - 1e-12) => break,
                End::Time(t) => t - sim.clock.time,
            };
            let stepped = match &mut out {
                Some(o) => sim.step(max_dt, o),
                None => sim.step(max_dt, &mut ()),
            };
            if let Err(e) = stepped {
                // Refused before anything moved: the last step's end is
                // still the state. The limits are reduced over the ranks,
                // so every rank refuses the same step and all of them
                // write the (collective) checkpoint here.
                if e.is::<crate::sim::StepRefused>() {
                    refused_kept = Some(match checkpointed_at == Some(sim.clock.step) {
                        true => checkpoint::file_name(&dir, sim.clock.step),
                        false => write_checkpoint(&mut sim, &mut out)?,
                    });
                }
                return Err(e);
            }
            progress.update(sim.clock.step, sim.clock.time, unit);
            // Every rank stops, and checkpoints, at the same step.
            let signalled = sim.any_rank(stop.load(Ordering::Relaxed));
            let due = (o.checkpoint_every > 0 && sim.clock.step.is_multiple_of(o.checkpoint_every))
                || sim.any_rank(
                    o.checkpoint_seconds > 0.0 && last_checkpoint.elapsed().as_secs_f64() >= o.checkpoint_seconds,
                );
            if due || signalled {
                let t0 = Instant::now();
                let path = write_checkpoint(&mut sim, &mut out)?;
                sim.timers.checkpoint += t0.elapsed();
                sim.timers.checkpoints += 1;
                last_checkpoint = Instant::now();
                checkpointed_at = Some(sim.clock.step);
                if signalled {
                    interrupted = Some(path);
                    break;
                }
            }
        }
        // The final state, unless the last step just wrote it.
        if interrupted.is_none() && checkpointed_at != Some(sim.clock.step) {
            let t0 = Instant::now();
            write_checkpoint(&mut sim, &mut out)?;
            sim.timers.checkpoint += t0.elapsed();
            sim.timers.checkpoints += 1;
        }
        Ok(())
    })();
    // A distributed rank that failed here may be alone in failing; a
    // refused step is refused by every rank (the limits are reduced over
    // them), which end together with its state kept and the hint, as one
    // rank does.
    let result = match result {
        Err(e) if sim.distributed().is_some() && refused_kept.is_none() => Err(e.context(StepFailure)),
        r => r,
    };
    progress.finish();
    let wall = start.elapsed();
    let mut finish = |sim: &mut Simulation, status: &str| -> Result<()> {
        // The final state's snapshots, if the last step wrote none, and
        // the sums of its monitor row: by every rank of a distributed run,
        // as rank 0's outputs say.
        if sim.distributed().is_some() {
            sim.prepare_monitors()?;
            let [f, p] = out.as_ref().map_or([false; 2], |o| o.final_snapshots(sim));
            let (f, p) = (sim.any_rank(f), sim.any_rank(p));
            if f || p {
                let written = crate::output::write_snapshots(sim, &dir, f, p)?;
                if let Some(o) = &mut out {
                    o.snapshots_written(written);
                }
            }
        }
        // Rank 0's summary, from its own part of the state (the particle
        // count summed over the ranks).
        let total = sim.particles_total();
        match &mut out {
            Some(out) => out.finish(
                sim,
                crate::output::RunEnd {
                    n_particles: total,
                    wall,
                    threads,
                    status,
                },
            ),
            None => Ok(()),
        }
    };
    match (result, interrupted) {
        (Ok(()), None) => {
            finish(&mut sim, "completed")?;
            Ok(RunReport {
                dir: dir.clone(),
                steps: sim.clock.step,
                time: sim.clock.time,
                wall_s: wall.as_secs_f64(),
                peak_resident_bytes: crate::host::resident_bytes("VmHWM"),
            })
        }
        (Ok(()), Some(path)) => {
            finish(&mut sim, "interrupted")?;
            Err(anyhow!(
                "interrupted at step {} (t = {}): checkpoint {}; continue with `mesoflow run {} --restart {}`",
                sim.clock.step,
                sim.clock.time,
                path.display(),
                opts.case.display(),
                dir.display()
            ))
        }
        // A rank that failed inside a step stops here: the summary would
        // need the other ranks, which wait for this one.
        (Err(e), _) if e.is::<StepFailure>() => Err(e),
        (Err(e), _) => {
            let status = format!("failed: {e}");
            // The run's outputs up to the failure stay; say where.
            let e = match finish(&mut sim, &status) {
                Ok(()) => e,
                Err(e2) => e.context(format!("(and summary.json could not be written: {e2:#})")),
            };
            let kept = match &refused_kept {
                Some(p) => format!(
                    "; its state is in {}: continue with a smaller step by `mesoflow run CASE --restart {} --new-time-step`",
                    p.display(),
                    dir.display()
                ),
                None => String::new(),
            };
            Err(e.context(format!(
                "run stopped at step {} (t = {}); outputs so far in {}{kept}",
                sim.clock.step,
                sim.clock.time,
                dir.display()
            )))
        }
    }
}
