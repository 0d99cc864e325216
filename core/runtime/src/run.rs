//! `mesoflow run`: load the case and the plugins, build the simulation on
//! the runtime's thread pool, step it to the end with progress and
//! outputs.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{anyhow, Context, Result};

use crate::case::{Case, End};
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
}

/// The number of threads to use.
pub fn thread_count(requested: Option<usize>) -> usize {
    requested.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
}

/// Load the case and its plugins.
pub fn load(case_path: &std::path::Path, search: Option<Search>) -> Result<(Case, Registry)> {
    let case = Case::from_file(case_path)?;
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
    let (mut case, registry) = load(&opts.case, opts.search.clone())?;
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
    pool.install(|| {
        let start = Instant::now();
        let mut sim = Simulation::new(case, &registry, host(threads))?;
        prepare_dir(&dir, opts.overwrite, &opts.case)?;
        let mut out = Outputs::create(&dir, &sim)?;
        let end = sim.case.end;
        let mut progress = Progress::new(end, sim.case.spec.output.progress_seconds, opts.quiet);
        let unit = sim.case.time_unit();
        let result = (|| -> Result<()> {
            loop {
                let max_dt = match end {
                    End::Steps(n) if sim.step >= n => break,
                    End::Steps(_) => f64::INFINITY,
                    // Stop when within a rounding error of the end time.
                    End::Time(t) if sim.time >= t * (1.0 - 1e-12) => break,
                    End::Time(t) => t - sim.time,
                };
                sim.step(max_dt, &mut out)?;
                progress.update(sim.step, sim.time, unit);
            }
            Ok(())
        })();
        progress.finish();
        let wall = start.elapsed();
        match result {
            Ok(()) => {
                out.finish(&sim, wall, threads, "completed")?;
                Ok(RunReport {
                    dir: dir.clone(),
                    steps: sim.step,
                    time: sim.time,
                    wall_s: wall.as_secs_f64(),
                })
            }
            Err(e) => {
                let status = format!("failed: {e}");
                // The run's outputs up to the failure stay; say where.
                let e = match out.finish(&sim, wall, threads, &status) {
                    Ok(()) => e,
                    Err(e2) => e.context(format!("(and summary.json could not be written: {e2:#})")),
                };
                Err(e.context(format!(
                    "run stopped at step {} (t = {}); outputs so far in {}",
                    sim.step,
                    sim.time,
                    dir.display()
                )))
            }
        }
    })
}
