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
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .context("cannot start the thread pool")?;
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
    pool.install(|| {
        let start = Instant::now();
        let mut sim = Simulation::new(case, &registry, host(threads))?;
        let case_text = crate::output::case_toml(&sim)?;
        let digest = checkpoint::case_digest(&case_text)?;
        let mut out = match &opts.restart {
            Some(from) => {
                let path = checkpoint::resolve(from)?;
                let ck = checkpoint::read(&path, Some((digest, sim.particles.len())))?;
                sim.restore_checkpoint(ck.sim).map_err(|e| anyhow!("{}: {e:#}", path.display()))?;
                if !dir.join("monitor.csv").exists() {
                    return Err(anyhow!(
                        "{}: no run directory to continue (restart writes into the run directory of the case, here {}; give --out)",
                        path.display(),
                        dir.display()
                    ));
                }
                if !opts.quiet {
                    eprintln!(
                        "mesoflow: restarting from {} at step {} (t = {})",
                        path.display(),
                        sim.clock.step,
                        sim.clock.time
                    );
                }
                Outputs::resume(&dir, &sim, &ck.outputs)?
            }
            None => {
                prepare_dir(&dir, opts.overwrite, &opts.case)?;
                Outputs::create(&dir, &sim)?
            }
        };
        let end = sim.case.end;
        let mut progress = Progress::new(end, sim.case.spec.output.progress_seconds, opts.quiet);
        if opts.restart.is_some() {
            progress.resume(sim.clock.step, sim.clock.time);
        }
        let unit = sim.case.time_unit();
        let o = sim.case.spec.output.clone();
        let mut last_checkpoint = Instant::now();
        let write_checkpoint = |sim: &Simulation, out: &Outputs| -> Result<PathBuf> {
            let path = checkpoint::file_name(&dir, sim.clock.step);
            checkpoint::write(
                &path,
                &sim.checkpoint_state()?,
                &sim.checkpoint_arrays(),
                &out.save_state(),
                digest,
                &sim.case.name,
            )?;
            checkpoint::prune(&dir, o.checkpoint_keep as usize)?;
            Ok(path)
        };
        let mut interrupted = None;
        let mut checkpointed_at = None;
        let result = (|| -> Result<()> {
            loop {
                let max_dt = match end {
                    End::Steps(n) if sim.clock.step >= n => break,
                    End::Steps(_) => f64::INFINITY,
                    // Stop when within a rounding error of the end time.
                    End::Time(t) if sim.clock.time >= t * (1.0 - 1e-12) => break,
                    End::Time(t) => t - sim.clock.time,
                };
                sim.step(max_dt, &mut out)?;
                progress.update(sim.clock.step, sim.clock.time, unit);
                let signalled = stop.load(Ordering::Relaxed);
                let due = (o.checkpoint_every > 0 && sim.clock.step.is_multiple_of(o.checkpoint_every))
                    || (o.checkpoint_seconds > 0.0 && last_checkpoint.elapsed().as_secs_f64() >= o.checkpoint_seconds);
                if due || signalled {
                    let t0 = Instant::now();
                    let path = write_checkpoint(&sim, &out)?;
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
            // The end state too, so that the run can be extended later.
            if interrupted.is_none() && checkpointed_at != Some(sim.clock.step) {
                let t0 = Instant::now();
                write_checkpoint(&sim, &out)?;
                sim.timers.checkpoint += t0.elapsed();
                sim.timers.checkpoints += 1;
            }
            Ok(())
        })();
        progress.finish();
        let wall = start.elapsed();
        match (result, interrupted) {
            (Ok(()), None) => {
                out.finish(&sim, wall, threads, "completed")?;
                Ok(RunReport {
                    dir: dir.clone(),
                    steps: sim.clock.step,
                    time: sim.clock.time,
                    wall_s: wall.as_secs_f64(),
                    peak_resident_bytes: crate::host::resident_bytes("VmHWM"),
                })
            }
            (Ok(()), Some(path)) => {
                out.finish(&sim, wall, threads, "interrupted")?;
                Err(anyhow!(
                    "interrupted at step {} (t = {}): checkpoint {}; continue with `mesoflow run {} --restart {}`",
                    sim.clock.step,
                    sim.clock.time,
                    path.display(),
                    opts.case.display(),
                    dir.display()
                ))
            }
            (Err(e), _) => {
                let status = format!("failed: {e}");
                // The run's outputs up to the failure stay; say where.
                let e = match out.finish(&sim, wall, threads, &status) {
                    Ok(()) => e,
                    Err(e2) => e.context(format!("(and summary.json could not be written: {e2:#})")),
                };
                Err(e.context(format!(
                    "run stopped at step {} (t = {}); outputs so far in {}",
                    sim.clock.step,
                    sim.clock.time,
                    dir.display()
                )))
            }
        }
    })
}
