//! The `mesoflow` command line.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use mesoflow::loader::{Registry, Search};
use mesoflow::run::{run, RunOptions};

/// mesoflow: Euler–Lagrange simulation of gas–solid flows.
#[derive(Parser)]
#[command(name = "mesoflow", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run a case.
    Run {
        /// The case file (with --restart it may be omitted: the run
        /// directory's case.toml, the case as run, is used).
        #[arg(required_unless_present = "restart")]
        case: Option<PathBuf>,
        /// Run directory (default: runs/<case name>).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Stop after N steps.
        #[arg(long)]
        steps: Option<u64>,
        /// Stop at time T (case units).
        #[arg(long)]
        until: Option<f64>,
        /// Threads in total, plugins included (default: all cores).
        #[arg(long)]
        threads: Option<usize>,
        /// Replace an existing run directory.
        #[arg(long)]
        overwrite: bool,
        /// No progress output.
        #[arg(long, short)]
        quiet: bool,
        /// Continue from a checkpoint file, or from the latest checkpoint of
        /// a run directory (the case must be the one it was written by; only
        /// [output] and the end time may change).
        #[arg(long, value_name = "CHECKPOINT_OR_RUN_DIR")]
        restart: Option<PathBuf>,
        /// With --restart and CASE: continue from the checkpoint with the
        /// case's new [time] dt or cfl (the rest of the case must be the
        /// run's). The run is then no longer the bits of one without the
        /// restart, and says so.
        #[arg(long, requires_all = ["restart", "case"])]
        new_time_step: bool,
        /// With --restart: start the statistics again from the checkpoint
        /// (sampled from [output] statistics_start on, which may be moved
        /// later); the tables in RUN_DIR/stats/ move to
        /// RUN_DIR/stats-replaced-at-STEP/.
        #[arg(long, requires = "restart")]
        reset_statistics: bool,
    },
    /// Validate a case and describe its scene.
    Check {
        /// The case file.
        case: PathBuf,
        /// Threads (for the limits it evaluates).
        #[arg(long)]
        threads: Option<usize>,
        /// Describe the decomposition of a distributed run on N ranks: the
        /// grid, the blocks and the memory per rank.
        #[arg(long, value_name = "N")]
        ranks: Option<usize>,
    },
    /// Figures of a run (PNG) and a page linking them, in RUN_DIR/report/.
    Report {
        /// The run directory.
        run: PathBuf,
    },
    /// Speed against error: run a study's variants of one case, write the
    /// cost–error table (CSV, markdown) and the Pareto plot.
    Study {
        /// The study file.
        study: PathBuf,
        /// Output directory (default: runs/study-<name>).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Threads per run (default: the study's, else all cores).
        #[arg(long)]
        threads: Option<usize>,
        /// Replace an existing study directory.
        #[arg(long)]
        overwrite: bool,
        /// Reuse the completed runs of an earlier study in the output
        /// directory whose variant case is unchanged (their recorded cost);
        /// run the rest.
        #[arg(long, conflicts_with = "overwrite")]
        resume: bool,
    },
    /// A/B comparison: time-averaged statistics of two runs with 95%
    /// intervals, which differences are significant, overlay plots.
    Compare {
        /// Case file (run here first) or run directory A.
        a: PathBuf,
        /// Case file (run here first) or run directory B.
        b: PathBuf,
        /// Output directory (default: runs/compare-<A>-vs-<B>).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Start of the averaging window (default: the later
        /// statistics_start of the two).
        #[arg(long)]
        from: Option<f64>,
        /// End time of the runs made here (default: each case's).
        #[arg(long)]
        until: Option<f64>,
        /// Run each case once per seed and compare ensembles of the runs'
        /// time averages (case files only).
        #[arg(long, value_delimiter = ',')]
        seeds: Option<Vec<u64>>,
        /// Threads for the runs made here.
        #[arg(long)]
        threads: Option<usize>,
        /// Replace an existing comparison directory.
        #[arg(long)]
        overwrite: bool,
        /// Continue an interrupted comparison: runs it completed from the
        /// same case and end are kept, the rest made.
        #[arg(long, conflicts_with = "overwrite")]
        resume: bool,
        /// No progress output.
        #[arg(long, short)]
        quiet: bool,
    },
    /// List every plugin found, and every library refused.
    Plugins,
    /// Benchmarks that write a markdown table.
    Bench {
        #[command(subcommand)]
        what: Bench,
    },
}

#[derive(Subcommand)]
enum Bench {
    /// Batched Stokes drag through the plugin interface against the inlined loop.
    Drag {
        /// Number of particles.
        #[arg(long, default_value_t = 1_000_000)]
        particles: usize,
        /// Timed repetitions (medians are reported).
        #[arg(long, default_value_t = 21)]
        repeats: usize,
        /// Thread counts to measure.
        #[arg(long, value_delimiter = ',', default_values_t = vec![1, 2])]
        threads: Vec<usize>,
    },
    /// Every stage of the coupled step against the memory-bandwidth bound:
    /// the STREAM triad measured in the same process, a traffic model per
    /// stage, and the peak resident set against the memory model.
    Roofline {
        /// The case file.
        case: PathBuf,
        /// Timed steps (after one untimed step).
        #[arg(long, default_value_t = 20)]
        steps: u64,
        /// Threads.
        #[arg(long, default_value_t = 2)]
        threads: usize,
    },
    /// The distributed primitives (halo exchange, pencil transposes, the
    /// distributed FFT, fixed-order sums) against the STREAM triad, one
    /// thread per rank: `mpirun -np N mesoflow bench exchange NX,NY,NZ`.
    Exchange {
        /// Cells of the box, `NX,NY,NZ`.
        #[arg(value_delimiter = ',', required = true)]
        cells: Vec<usize>,
        /// Timed repeats (after one untimed).
        #[arg(long, default_value_t = 20)]
        repeats: usize,
    },
}

/// `mpirun -np N mesoflow run …`: this process is one of the ranks (one
/// thread each unless `--threads` says otherwise). Rank 0 reports; a
/// rank that fails while stepping prints its error and ends every rank;
/// a run that cannot start is explained once, by rank 0.
fn run_distributed(opts: &RunOptions) -> ExitCode {
    use mesoflow::run::{FailedElsewhere, StepFailure};
    let comm: &'static mesoflow::parallel::Comm = match mesoflow::parallel::Comm::from_launch() {
        Ok(c) => Box::leak(Box::new(c)),
        Err(e) => {
            eprintln!("error: {e:#}");
            return ExitCode::from(2);
        }
    };
    let opts = RunOptions {
        threads: opts.threads.or(Some(1)),
        ..opts.clone()
    };
    set_thread_env(opts.threads);
    let code = match mesoflow::run::run_distributed(&opts, comm) {
        Ok(r) => {
            if comm.is_root() {
                eprintln!(
                    "mesoflow: {} steps to t = {} in {:.2} s on {} ranks; outputs in {}",
                    r.steps,
                    r.time,
                    r.wall_s,
                    comm.size(),
                    r.dir.display()
                );
            }
            ExitCode::SUCCESS
        }
        Err(e) if e.is::<FailedElsewhere>() => ExitCode::from(2),
        Err(e) if e.is::<StepFailure>() => {
            // The cause, from the rank that knows it; then every rank ends.
            let cause: Vec<String> = e.chain().skip(1).map(|c| c.to_string()).collect();
            // One write, so that mpirun relays the line whole (its abort
            // banner can come between the pieces of a formatted line).
            let line = format!("error: rank {}: {}\n", comm.rank(), cause.join(": "));
            let _ = std::io::Write::write_all(&mut std::io::stderr(), line.as_bytes());
            comm.abort(1)
        }
        Err(e) => {
            // The same on every rank (the case, the plugins), or rank 0's.
            if comm.is_root() {
                eprintln!("error: {e:#}");
            }
            ExitCode::from(2)
        }
    };
    comm.finish();
    code
}

fn set_thread_env(threads: Option<usize>) {
    // Each plugin links its own rayon; should one use its global pool,
    // this caps it too. Set before any plugin is loaded, single-threaded.
    if let Some(n) = threads {
        std::env::set_var("RAYON_NUM_THREADS", n.to_string());
    }
}

/// Write to stdout, as an error rather than a panic when it is closed.
fn print_out(s: &str) -> anyhow::Result<()> {
    use std::io::Write;
    std::io::stdout().lock().write_all(s.as_bytes())?;
    Ok(())
}

fn main() -> ExitCode {
    // Outputs are written under a temporary name and renamed, so readers
    // never see a file being written; HDF5's own file locks only get in
    // the way (they fail on some file systems and between threads).
    if std::env::var_os("HDF5_USE_FILE_LOCKING").is_none() {
        std::env::set_var("HDF5_USE_FILE_LOCKING", "FALSE");
    }
    let cli = match Cli::try_parse() {
        Ok(c) => c,
        Err(e) => {
            use clap::error::ErrorKind;
            if matches!(
                e.kind(),
                ErrorKind::DisplayHelp
                    | ErrorKind::DisplayVersion
                    | ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand
            ) {
                let _ = e.print();
                return ExitCode::SUCCESS;
            }
            let text = e.to_string();
            let mut lines = text.lines().map(str::trim).filter(|l| !l.is_empty());
            let mut first = lines
                .next()
                .unwrap_or("invalid arguments")
                .trim_start_matches("error: ")
                .to_string();
            // "the following required arguments were not provided:" names
            // them on the next line.
            if first.ends_with(':') {
                if let Some(next) = lines.next() {
                    first = format!("{first} {next}");
                }
            }
            eprintln!("error: {first} (see mesoflow --help)");
            return ExitCode::from(2);
        }
    };
    // Under an MPI launcher with several ranks every command would run
    // once per rank, each writing the same outputs: refused until the
    // coupled step is distributed (rank 0 says why; every rank exits),
    // but for the benchmark of the distributed primitives.
    let distributed = matches!(
        cli.command,
        Command::Bench {
            what: Bench::Exchange { .. }
        } | Command::Run { .. }
    );
    let launch = mesoflow::parallel::Launch::detect();
    if launch.several() && !distributed {
        if mesoflow::parallel::Launch::rank() == 0 {
            let (ranks, arg) = match launch {
                mesoflow::parallel::Launch::Launcher(Some(n)) => (format!("{n} ranks"), n.to_string()),
                _ => ("several ranks".to_string(), "N".to_string()),
            };
            // One write: mpirun forwards each rank's output in the pieces
            // it was written in, between its own.
            use std::io::Write;
            let line = format!(
                "error: started on {ranks}: of the commands, `run` (of cases whose particles do not act on the gas) and `bench exchange` run distributed; run this one on one rank (`mesoflow check CASE --ranks {arg}` describes the decomposition)\n"
            );
            let _ = std::io::stderr().write_all(line.as_bytes());
        }
        return ExitCode::from(2);
    }
    let result: anyhow::Result<()> = match cli.command {
        Command::Run {
            case,
            out,
            steps,
            until,
            threads,
            overwrite,
            quiet,
            restart,
            new_time_step,
            reset_statistics,
        } => {
            set_thread_env(threads);
            let (case, out) = match (case, &restart) {
                (Some(c), _) => (c, out),
                (None, Some(r)) => {
                    // The run directory: the given one, or the one holding
                    // the checkpoint (RUN/checkpoints/FILE).
                    let dir = if r.is_dir() {
                        r.clone()
                    } else {
                        r.parent()
                            .and_then(|p| p.parent())
                            .map(PathBuf::from)
                            .unwrap_or_default()
                    };
                    (dir.join("case.toml"), out.or(Some(dir)))
                }
                (None, None) => unreachable!("clap requires CASE without --restart"),
            };
            let opts = RunOptions {
                case,
                case_text: None,
                out,
                steps,
                until,
                threads,
                overwrite,
                quiet,
                search: None,
                restart,
                new_time_step,
                reset_statistics,
            };
            if launch.several() {
                return run_distributed(&opts);
            }
            run(&opts).map(|r| {
                eprintln!(
                    "mesoflow: {} steps to t = {} in {:.2} s{}; outputs in {}",
                    r.steps,
                    r.time,
                    r.wall_s,
                    r.peak_resident_bytes.map_or(String::new(), |b| format!(
                        ", peak resident memory {:.1} MiB",
                        b as f64 / (1u64 << 20) as f64
                    )),
                    r.dir.display()
                );
            })
        }
        Command::Check { case, threads, ranks } => {
            set_thread_env(threads);
            mesoflow_tools::check::check(&case, threads, ranks, None).and_then(|s| print_out(&s))
        }
        Command::Study {
            study,
            out,
            threads,
            overwrite,
            resume,
        } => {
            set_thread_env(threads);
            mesoflow_tools::study::study(&mesoflow_tools::study::StudyOptions {
                study,
                out,
                threads,
                overwrite,
                resume,
                search: None,
            })
            .map(|r| {
                eprintln!(
                    "mesoflow: {} variants; table in {}, plot {}",
                    r.rows.len(),
                    r.dir.join("study.md").display(),
                    r.dir.join("pareto.png").display()
                );
            })
        }
        Command::Compare {
            a,
            b,
            out,
            from,
            until,
            seeds,
            threads,
            overwrite,
            resume,
            quiet,
        } => {
            set_thread_env(threads);
            mesoflow_tools::compare::compare(&mesoflow_tools::compare::CompareOptions {
                a,
                b,
                out,
                from,
                until,
                seeds,
                threads,
                overwrite,
                resume,
                quiet,
                search: None,
            })
            .map(|c| {
                let n = c.quantities.iter().filter(|q| q.significant).count();
                eprintln!(
                    "mesoflow: {n} of {} statistics differ; {}",
                    c.quantities.len(),
                    c.dir.join("compare.md").display()
                );
            })
        }
        Command::Report { run } => mesoflow_tools::report::report(&run).map(|dir| {
            eprintln!("mesoflow: report in {}", dir.join("index.html").display());
        }),
        Command::Plugins => (|| -> anyhow::Result<()> {
            use std::io::Write;
            let mut out = std::io::stdout().lock();
            let search = Search::standard(Vec::new());
            let (reg, refused) = Registry::load_lenient(search);
            writeln!(
                out,
                "{:<14} {:<11} {:<8} {:<9} {:<16} file",
                "model", "kind", "version", "interface", "plugin"
            )?;
            for p in &reg.plugins {
                for m in &p.models {
                    writeln!(
                        out,
                        "{:<14} {:<11} {:<8} {:<9} {:<16} {}",
                        m.name,
                        m.kind.as_str(),
                        m.version,
                        mesoflow_abi::INTERFACE_VERSION,
                        p.name,
                        p.file.display()
                    )?;
                }
            }
            for r in &refused {
                writeln!(out, "refused: {r}")?;
            }
            writeln!(out, "({})", reg.search.describe())?;
            Ok(())
        })(),
        Command::Bench {
            what:
                Bench::Drag {
                    particles,
                    repeats,
                    threads,
                },
        } => Registry::load(Search::standard(Vec::new()))
            .map_err(anyhow::Error::msg)
            .and_then(|reg| mesoflow_tools::bench::bench_drag(&reg, particles, repeats, &threads))
            .and_then(|t| print_out(&t)),
        Command::Bench {
            what: Bench::Exchange { cells, repeats },
        } => match <[usize; 3]>::try_from(cells) {
            Ok(n) if !n.contains(&0) => {
                mesoflow_tools::exchange::bench_exchange(n, repeats.max(1)).and_then(|t| print_out(&t))
            }
            _ => Err(anyhow::anyhow!(
                "bench exchange: CELLS is three positive numbers, NX,NY,NZ"
            )),
        },
        Command::Bench {
            what: Bench::Roofline { case, steps, threads },
        } => {
            set_thread_env(Some(threads));
            mesoflow_tools::roofline::roofline(&case, steps, threads, None).and_then(|t| print_out(&t))
        }
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        // `mesoflow plugins | head`: a closed stdout is not an error.
        Err(e)
            if e.downcast_ref::<std::io::Error>()
                .is_some_and(|e| e.kind() == std::io::ErrorKind::BrokenPipe) =>
        {
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
