//! `mesoflow study STUDY.toml`: speed against error for a set of variants
//! of one case.
//!
//! A study names a base case, the changes that make each variant (dotted
//! keys of the case file: `set = { "time.dt" = 0.1 }`, `unset = [...]`)
//! and how to measure a variant's error: against an analytic answer
//! (`settling`, `taylor-green`, `ke-ratio`, a `monitor` column's
//! `expected` value) or against a reference variant, normally the finest
//! (`field`, `monitor` with `reference`). Each variant is run `repeats`
//! times into `OUT/variants/NN-label/`; its cost is the median wall time
//! spent stepping per simulated τp, in total and per stage (`summary.json`
//! of each run). A variant is Pareto-optimal when no other one is both
//! cheaper and more accurate.
//!
//! Outputs in OUT (default `runs/study-<name>/`), rewritten after every
//! variant so that nothing is lost when the study dies: `study.csv`,
//! `study.md` (the same table, for BENCHMARKS.md) and `pareto.png`
//! (error against cost, log–log, the Pareto front joined).

use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};
use serde::Deserialize;

use crate::report;
use crate::rundir::RunData;
use crate::stats::median;
use errors::errors;
use mesoflow::output::{prepare_output_dir, write_atomic};
use mesoflow::run::{run, RunOptions};
use mesoflow::sim::Stage;
use mesoflow::spans::{line_col, locate, Part};

/// How a variant's error is measured.
#[derive(Debug, Clone, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum Metric {
    /// Particles settling from their initial velocity: the largest
    /// deviation over the monitor rows of the mean velocity along gravity
    /// from vt + (v0 − vt) e^(−t/τp), relative to vt.
    Settling,
    /// The decaying Taylor–Green vortex: |KE(T)/KE(t1) / e^(−2ν(kx²+ky²)(T−t1)) − 1|
    /// with t1 the first monitored time with a fluid kinetic energy and
    /// k = 2π/L per direction (one wavelength per box side).
    TaylorGreen,
    /// |ke_p(T)/ke_p(0) − expected| / expected: e² for a head-on binary
    /// collision of equal spheres, 1 for an elastic one.
    KeRatio {
        /// The exact ratio.
        expected: f64,
    },
    /// ‖a − a_ref‖₂ / ‖a_ref − ⟨a_ref⟩‖₂ of a field of the last snapshot
    /// against the reference variant's (same mesh).
    Field {
        /// Dataset name in `fields/*.h5` (e.g. `alpha_p`).
        field: String,
        /// Label of the reference variant.
        reference: String,
    },
    /// ‖u − u_ref‖₂ / ‖u_ref‖₂ of the particle velocities of the last
    /// particle snapshot, particle by particle (matched by id), against
    /// the reference variant's.
    Particles {
        /// Label of the reference variant.
        reference: String,
    },
    /// |m − m_ref| / |m_ref| of a monitor column's time average over t ≥ `from`,
    /// against the reference variant's or an exact value.
    Monitor {
        /// The column of `monitor.csv`.
        column: String,
        /// Start of the averaging window (case time units; default 0).
        #[serde(default)]
        from: f64,
        /// Label of the reference variant (or give `expected`).
        reference: Option<String>,
        /// The exact value (or give `reference`).
        expected: Option<f64>,
    },
}

impl Metric {
    fn reference(&self) -> Option<&str> {
        match self {
            Metric::Field { reference, .. } | Metric::Particles { reference } => Some(reference),
            Metric::Monitor { reference, .. } => reference.as_deref(),
            _ => None,
        }
    }

    fn describe(&self) -> String {
        match self {
            Metric::Settling => "max over t of |v(t) − vt − (v0 − vt) e^(−t/τp)| / vt (analytic)".into(),
            Metric::TaylorGreen => {
                "|KE(T)/KE(t1) − e^(−2ν k²(T − t1))| / e^(−2ν k²(T − t1)) (analytic, continuous)".into()
            }
            Metric::KeRatio { expected } => format!("|ke_p(T)/ke_p(0) − {expected}| / {expected} (analytic)"),
            Metric::Field { field, reference } => {
                format!(
                    "‖{field} − {field}_ref‖₂ / ‖{field}_ref − mean‖₂ at the last snapshot, reference '{reference}'"
                )
            }
            Metric::Particles { reference } => {
                format!(
                    "‖u − u_ref‖₂ / ‖u_ref‖₂ of the particle velocities at the last snapshot, reference '{reference}'"
                )
            }
            Metric::Monitor {
                column,
                from,
                reference,
                expected,
            } => match (reference, expected) {
                (Some(r), _) => format!("relative difference of mean({column}) over t ≥ {from}, reference '{r}'"),
                (None, Some(x)) => format!("relative difference of mean({column}) over t ≥ {from} from {x} (exact)"),
                (None, None) => unreachable!("checked on reading"),
            },
        }
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct VariantSpec {
    label: String,
    #[serde(default)]
    set: toml::Table,
    #[serde(default)]
    unset: Vec<String>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct StudySpec {
    name: Option<String>,
    description: Option<String>,
    base: String,
    threads: Option<usize>,
    #[serde(default = "one")]
    repeats: usize,
    steps: Option<u64>,
    until: Option<f64>,
    /// Run every variant once per seed (`particles.seed`): errors become
    /// means over the seeds with 95% intervals.
    seeds: Option<Vec<u64>>,
    /// Applied to every variant before its own changes.
    #[serde(default)]
    set: toml::Table,
    /// Removed from every variant before its own changes.
    #[serde(default)]
    unset: Vec<String>,
    metric: Metric,
    variant: Vec<VariantSpec>,
}

fn one() -> usize {
    1
}

/// What `mesoflow study` was asked to do.
#[derive(Debug, Clone, Default)]
pub struct StudyOptions {
    /// The study file.
    pub study: PathBuf,
    /// Output directory (default `runs/study-<name>`).
    pub out: Option<PathBuf>,
    /// Threads (overrides the study's `threads`).
    pub threads: Option<usize>,
    /// Replace an existing output directory.
    pub overwrite: bool,
    /// Reuse the completed runs of an earlier study in the output
    /// directory whose variant case is unchanged (their recorded cost).
    pub resume: bool,
    /// Where to find plugins.
    pub search: Option<mesoflow::loader::Search>,
}

/// One measured variant.
#[derive(Debug, Clone)]
pub struct Row {
    /// The variant's label.
    pub label: String,
    /// Its error (0 for the reference variant); with seeds, the mean.
    pub error: f64,
    /// Half-width of the error's 95% interval over the seeds (NaN with one
    /// seed).
    pub error_ci: f64,
    /// Whether it is the reference.
    pub reference: bool,
    /// Median wall time stepping per simulated τp.
    pub s_per_tau_p: f64,
    /// Per stage (in [`Stage::ALL`] order), seconds per simulated τp.
    pub stages: Vec<f64>,
    /// Steps taken.
    pub steps: u64,
    /// Wall time of all repeats (s).
    pub wall_s: f64,
    /// Not dominated by another variant in (cost, error).
    pub pareto: bool,
}

impl Row {
    /// With seeds, whether the error exceeds its 95% half-width.
    pub fn resolved(&self) -> Option<bool> {
        (!self.error_ci.is_nan() && !self.reference).then_some(self.error > self.error_ci)
    }
}

/// The result of a study.
#[derive(Debug, Clone)]
pub struct StudyReport {
    /// The output directory.
    pub dir: PathBuf,
    /// The rows, in the study's order.
    pub rows: Vec<Row>,
}

fn read_spec(path: &Path) -> Result<(StudySpec, String)> {
    let file = path.display().to_string();
    let src = std::fs::read_to_string(path).map_err(|e| anyhow!("{file}: cannot read study file: {e}"))?;
    let spec: StudySpec = toml::from_str(&src).map_err(|e| {
        let (l, c) = e.span().map_or((1, 1), |s| line_col(&src, s.start));
        anyhow!("{file}:{l}:{c}: {}", e.message().trim())
    })?;
    let at = |p: &[&str]| locate(&file, &src, p, Part::Value);
    if spec.variant.is_empty() {
        bail!("{file}: no [[variant]]: a study needs at least one");
    }
    if let Some(seeds) = &spec.seeds {
        if seeds.len() < 2 {
            bail!("{}: seeds: give at least two (or none)", at(&["seeds"]));
        }
        if seeds.iter().enumerate().any(|(i, x)| seeds[..i].contains(x)) {
            bail!("{}: seeds: a seed is repeated", at(&["seeds"]));
        }
    }
    if spec.repeats == 0 {
        bail!("{}: repeats: must be >= 1", at(&["repeats"]));
    }
    if let Some(t) = spec.until {
        if !(t.is_finite() && t > 0.0) {
            bail!("{}: until: must be a time > 0 (got {t})", at(&["until"]));
        }
    }
    for (i, v) in spec.variant.iter().enumerate() {
        let idx = i.to_string();
        if v.label.trim().is_empty() {
            bail!("{}: variant.label: must not be empty", at(&["variant", &idx, "label"]));
        }
        if spec.variant[..i].iter().any(|w| w.label == v.label) {
            bail!(
                "{}: variant.label: '{}' is used twice",
                at(&["variant", &idx, "label"]),
                v.label
            );
        }
    }
    match &spec.metric {
        Metric::Monitor {
            reference: Some(_),
            expected: Some(_),
            ..
        } => bail!(
            "{}: metric: give one of reference and expected, not both",
            at(&["metric"])
        ),
        Metric::Monitor {
            reference: None,
            expected: None,
            ..
        } => bail!(
            "{}: metric: a monitor metric needs reference (a variant's label) or expected (the exact value)",
            at(&["metric"])
        ),
        Metric::KeRatio { expected } if !(expected.is_finite() && *expected > 0.0) => {
            bail!(
                "{}: metric.expected: must be > 0 (got {expected})",
                at(&["metric", "expected"])
            )
        }
        _ => {}
    }
    if let Some(r) = spec.metric.reference() {
        if !spec.variant.iter().any(|v| v.label == r) {
            let labels: Vec<&str> = spec.variant.iter().map(|v| v.label.as_str()).collect();
            bail!(
                "{}: metric.reference: no variant is labelled '{r}' (labels: {})",
                at(&["metric", "reference"]),
                labels.join(", ")
            );
        }
    }
    Ok((spec, src))
}

/// Set `value` at the dotted `key` of `table`, creating tables on the way.
pub(crate) fn set_key(table: &mut toml::Table, key: &str, value: toml::Value) -> Result<()> {
    let parts: Vec<&str> = key.split('.').collect();
    let mut t = table;
    for (i, p) in parts.iter().enumerate() {
        if p.is_empty() {
            bail!("'{key}' is not a dotted key of the case");
        }
        if i + 1 == parts.len() {
            t.insert((*p).to_string(), value);
            return Ok(());
        }
        let next = t
            .entry((*p).to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        t = next
            .as_table_mut()
            .ok_or_else(|| anyhow!("'{key}': '{}' is not a table in the base case", parts[..=i].join(".")))?;
    }
    unreachable!("split yields at least one part")
}

fn unset_key(table: &mut toml::Table, key: &str) -> Result<()> {
    let parts: Vec<&str> = key.split('.').collect();
    let mut t = table;
    for (i, p) in parts.iter().enumerate() {
        if i + 1 == parts.len() {
            return match t.remove(*p) {
                Some(_) => Ok(()),
                None => Err(anyhow!("'{key}' is not in the base case")),
            };
        }
        t = t
            .get_mut(*p)
            .and_then(toml::Value::as_table_mut)
            .ok_or_else(|| anyhow!("'{key}' is not in the base case"))?;
    }
    unreachable!("split yields at least one part")
}

/// A label as a directory name.
fn slug(label: &str) -> String {
    let mut s: String = label
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() || c == '.' { c } else { '-' })
        .collect();
    while s.contains("--") {
        s = s.replace("--", "-");
    }
    s.trim_matches('-').to_string()
}

/// Mark the rows no other row beats in both cost and error (the
/// reference takes part with its error of 0).
fn mark_pareto(rows: &mut [Row]) {
    let pts: Vec<(f64, f64)> = rows.iter().map(|r| (r.s_per_tau_p, r.error)).collect();
    for (i, r) in rows.iter_mut().enumerate() {
        let (c, e) = pts[i];
        r.pareto = e.is_finite()
            && !pts
                .iter()
                .enumerate()
                .any(|(j, &(c2, e2))| j != i && c2 <= c && e2 <= e && (c2 < c || e2 < e));
    }
}

fn used_stages(rows: &[Row]) -> Vec<usize> {
    (0..Stage::ALL.len())
        .filter(|&s| rows.iter().any(|r| r.stages.get(s).is_some_and(|x| *x > 0.0)))
        .collect()
}

fn csv(rows: &[Row]) -> String {
    let stages = used_stages(rows);
    let mut s = String::from("variant,error,error_ci95,resolved,reference,pareto,s_per_tau_p,steps,wall_s");
    for &k in &stages {
        s += &format!(",{}_s_per_tau_p", Stage::ALL[k].name());
    }
    s.push('\n');
    for r in rows {
        s += &format!(
            "\"{}\",{:e},{:e},{},{},{},{:e},{},{:e}",
            r.label.replace('"', "'"),
            r.error,
            r.error_ci,
            match r.resolved() {
                Some(b) => (b as u8).to_string(),
                None => String::new(),
            },
            r.reference as u8,
            r.pareto as u8,
            r.s_per_tau_p,
            r.steps,
            r.wall_s
        );
        for &k in &stages {
            s += &format!(",{:e}", r.stages[k]);
        }
        s.push('\n');
    }
    s
}

fn markdown(name: &str, spec: &StudySpec, threads: usize, rows: &[Row]) -> String {
    let stages = used_stages(rows);
    let seeds = match &spec.seeds {
        Some(k) => format!(
            "; every variant run from {} random initial conditions (seeds {}), error = mean over them ± 95% interval, unresolved when the interval holds 0",
            k.len(),
            k.iter().map(u64::to_string).collect::<Vec<_>>().join(", ")
        ),
        None => String::new(),
    };
    let mut s = format!(
        "Study `{name}`: error = {}{seeds}; cost = median over {} run(s) of the wall time stepping, per simulated τp, {threads} thread(s); ★ = Pareto-optimal.\n\n",
        spec.metric.describe(),
        spec.repeats * spec.seeds.as_ref().map_or(1, Vec::len)
    );
    s += "| variant | error | s per τp | steps |";
    for &k in &stages {
        s += &format!(" {} |", Stage::ALL[k].name());
    }
    s += "\n|---|---:|---:|---:|";
    for _ in &stages {
        s += "---:|";
    }
    s.push('\n');
    for r in rows {
        let err = if r.reference {
            "reference".to_string()
        } else if r.error_ci.is_nan() {
            format!("{:.2e}", r.error)
        } else {
            format!(
                "{:.2e} ± {:.1e}{}",
                r.error,
                r.error_ci,
                if r.resolved() == Some(false) {
                    " (unresolved)"
                } else {
                    ""
                }
            )
        };
        s += &format!(
            "| {}{} | {} | {:.3e} | {} |",
            r.label,
            if r.pareto { " ★" } else { "" },
            err,
            r.s_per_tau_p,
            r.steps
        );
        for &k in &stages {
            s += &format!(" {:.2e} |", r.stages[k]);
        }
        s.push('\n');
    }
    s
}

fn write_outputs(dir: &Path, name: &str, spec: &StudySpec, threads: usize, rows: &[Row]) -> Result<()> {
    write_atomic(&dir.join("study.csv"), csv(rows).as_bytes())?;
    write_atomic(&dir.join("study.md"), markdown(name, spec, threads, rows).as_bytes())?;
    let pts: Vec<(String, f64, f64, f64, bool)> = rows
        .iter()
        .map(|r| {
            let label = if r.reference {
                format!("{} (reference)", r.label)
            } else {
                r.label.clone()
            };
            (label, r.s_per_tau_p, r.error, r.error_ci, r.pareto)
        })
        .collect();
    if !pts.is_empty() {
        report::pareto_figure(
            &dir.join("pareto.png"),
            &format!(
                "study {name}: error against cost{}",
                if spec.seeds.is_some() { ", 95% intervals" } else { "" }
            ),
            "wall s per simulated tau_p",
            "error",
            &pts,
        )?;
    }
    Ok(())
}

/// The rows from the runs so far (`runs[variant][seed]`).
fn table(
    spec: &StudySpec,
    runs: &[Vec<RunData>],
    stepping: &[Vec<f64>],
    stage_runs: &[Vec<Vec<f64>>],
    wall: &[f64],
) -> Result<Vec<Row>> {
    let ri = spec
        .metric
        .reference()
        .and_then(|r| spec.variant.iter().position(|v| v.label == r));
    let mut rows = Vec::new();
    for (i, v) in spec.variant.iter().enumerate() {
        let reference = ri == Some(i);
        let (error, error_ci) = if reference {
            (0.0, f64::NAN)
        } else {
            errors(&spec.metric, &runs[i], ri.map(|r| runs[r].as_slice()))?.unwrap_or((f64::NAN, f64::NAN))
        };
        let stages: Vec<f64> = (0..Stage::ALL.len())
            .map(|s| median(&mut stage_runs[i].iter().map(|r| r[s]).collect::<Vec<_>>()))
            .collect();
        rows.push(Row {
            label: v.label.clone(),
            error,
            error_ci,
            reference,
            s_per_tau_p: median(&mut stepping[i].clone()),
            stages,
            steps: runs[i][0].summary_f(&["steps"])? as u64,
            wall_s: wall[i],
            pareto: false,
        });
    }
    mark_pareto(&mut rows);
    Ok(rows)
}

/// Run a study; the table and the plot are in the returned directory.
pub fn study(opts: &StudyOptions) -> Result<StudyReport> {
    let (spec, study_src) = read_spec(&opts.study)?;
    let file = opts.study.display().to_string();
    let sdir = opts.study.parent().map(Path::to_path_buf).unwrap_or_default();
    let name = spec.name.clone().unwrap_or_else(|| {
        opts.study
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "study".into())
    });
    let base_path = sdir.join(&spec.base);
    let base_src = std::fs::read_to_string(&base_path)
        .map_err(|e| anyhow!("{file}: base: cannot read {}: {e}", base_path.display()))?;
    let base: toml::Table = base_src
        .parse()
        .map_err(|e: toml::de::Error| anyhow!("{}: {}", base_path.display(), e.message().trim()))?;
    let threads = mesoflow::run::thread_count(opts.threads.or(spec.threads));
    let dir = opts
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("runs").join(format!("study-{name}")));
    if !(opts.resume && dir.join(STUDY_MARKER).exists()) {
        prepare_output_dir(&dir, opts.overwrite, STUDY_MARKER, "study")?;
    }
    std::fs::create_dir_all(dir.join("variants")).with_context(|| format!("cannot create {}", dir.display()))?;
    write_atomic(&dir.join(STUDY_MARKER), study_src.as_bytes())?;
    if let Some(d) = &spec.description {
        write_atomic(&dir.join("description.txt"), format!("{d}\n").as_bytes())?;
    }

    let seeds: Vec<Option<u64>> = match &spec.seeds {
        Some(k) => k.iter().map(|x| Some(*x)).collect(),
        None => vec![None],
    };
    // Every variant's case, per seed: (place in the study file, text, run
    // directory).
    let mut plans: Vec<Vec<(String, String, PathBuf)>> = Vec::new();
    for (i, v) in spec.variant.iter().enumerate() {
        let here = locate(&file, &study_src, &["variant", &i.to_string()], Part::Key);
        let mut case = base.clone();
        for (k, val) in spec.set.iter().chain(v.set.iter()) {
            set_key(&mut case, k, val.clone()).map_err(|e| anyhow!("{here}: variant '{}': set {e}", v.label))?;
        }
        for k in spec.unset.iter().chain(&v.unset) {
            unset_key(&mut case, k).map_err(|e| anyhow!("{here}: variant '{}': unset {e}", v.label))?;
        }
        let vdir = dir.join("variants").join(format!("{i:02}-{}", slug(&v.label)));
        let mut per_seed = Vec::new();
        for seed in &seeds {
            let mut case = case.clone();
            let sdir = match seed {
                Some(k) => {
                    set_key(&mut case, "particles.seed", toml::Value::Integer(*k as i64))
                        .map_err(|e| anyhow!("{here}: variant '{}': seed: {e}", v.label))?;
                    vdir.join(format!("seed-{k}"))
                }
                None => vdir.clone(),
            };
            per_seed.push((here.clone(), toml::to_string(&case)?, sdir));
        }
        plans.push(per_seed);
    }

    // The runs interleave — every variant once, then again for the next
    // seed or repeat — so that the machine's slow spells spread over all
    // variants instead of falling on a few.
    let nv = spec.variant.len();
    let mut stepping: Vec<Vec<f64>> = vec![Vec::new(); nv];
    let mut stage_runs: Vec<Vec<Vec<f64>>> = vec![Vec::new(); nv];
    let mut wall = vec![0.0; nv];
    let mut runs: Vec<Vec<RunData>> = (0..nv).map(|_| Vec::new()).collect();
    let mut first_monitor: Vec<Vec<Option<Vec<u8>>>> = vec![vec![None; seeds.len()]; nv];
    let mut rows: Vec<Row> = Vec::new();
    let total = spec.repeats * seeds.len() * nv;
    let started = std::time::Instant::now();
    let mut done = 0;
    for rep in 0..spec.repeats {
        for si in 0..seeds.len() {
            for (i, v) in spec.variant.iter().enumerate() {
                let (here, text, sdir) = &plans[i][si];
                // Errors in the variant's case carry a line and column of
                // the generated text, which the user never sees: they are
                // named by the variant's place in the study file instead.
                let label = format!("{file} [variant '{}']", v.label);
                // What the run directory is a run of: with --resume a
                // completed run of the same variant case is reused.
                let stamp = format!("# steps = {:?}, until = {:?}\n{text}", spec.steps, spec.until);
                let reusable = opts.resume
                    && std::fs::read_to_string(sdir.join(VARIANT_STAMP)).is_ok_and(|t| t == stamp)
                    && RunData::read(sdir).is_ok_and(|d| d.summary["status"].as_str() == Some("completed"));
                let r = if reusable {
                    None
                } else {
                    Some(
                        run(&RunOptions {
                            case: base_path.clone(),
                            case_text: Some((label.clone(), text.clone())),
                            out: Some(sdir.clone()),
                            steps: spec.steps,
                            until: spec.until,
                            threads: Some(threads),
                            overwrite: true,
                            quiet: true,
                            search: opts.search.clone(),
                            restart: None,
                            new_time_step: false,
                            reset_statistics: false,
                        })
                        .map_err(|e| {
                            let msg = format!("{e:#}");
                            let msg = match msg.strip_prefix(label.as_str()) {
                                Some(rest) => rest
                                    .trim_start_matches(|c: char| c == ':' || c.is_ascii_digit())
                                    .trim_start()
                                    .to_string(),
                                None => msg,
                            };
                            // A signal stops the run, and with it the
                            // study: it continues with --resume, not with
                            // the run's own restart command.
                            if msg.starts_with("interrupted at step") {
                                return anyhow!(
                                    "study interrupted during variant '{}'; its completed runs are kept in {}; continue with `mesoflow study {file} --out {} --resume`",
                                    v.label,
                                    dir.join("variants").display(),
                                    dir.display()
                                );
                            }
                            anyhow!("{here}: variant '{}': {msg}", v.label)
                        })?,
                    )
                };
                if let Some(r) = &r {
                    wall[i] += r.wall_s;
                    write_atomic(&sdir.join(VARIANT_STAMP), stamp.as_bytes())?;
                }
                let data = RunData::read(sdir)?;
                if r.is_none() {
                    wall[i] += data.summary_f(&["wall_time_s"])?;
                }
                let tau = data.tau_p_simulated()?;
                stepping[i].push(data.summary_f(&["stepping_s"])? / tau);
                stage_runs[i].push(
                    Stage::ALL
                        .iter()
                        .map(|s| data.summary_f(&["stages", s.name(), "total_s"]).map(|x| x / tau))
                        .collect::<Result<_>>()?,
                );
                // Repeats must be the same computation: results do not
                // depend on timing or threads.
                let m = std::fs::read(sdir.join("monitor.csv"))?;
                match &first_monitor[i][si] {
                    None => first_monitor[i][si] = Some(m),
                    Some(f) if *f != m => bail!(
                        "variant '{}': repeat {} gave a different monitor.csv from the first: the run is not reproducible",
                        v.label,
                        rep + 1
                    ),
                    _ => {}
                }
                if rep == 0 {
                    runs[i].push(data);
                }
                done += 1;
                let el = started.elapsed().as_secs_f64();
                eprintln!(
                    "study {name}: [{done}/{total}] {}{}: {:.4} s per tau_p; {:.0} s so far, about {:.0} s to go",
                    v.label,
                    seeds[si].map_or(String::new(), |k| format!(", seed {k}")),
                    stepping[i].last().copied().unwrap_or(f64::NAN),
                    el,
                    el / done as f64 * (total - done) as f64
                );
            }
            // After every pass the table so far (nothing lost if the study
            // dies): errors over the seeds run, costs over the runs made.
            rows = table(&spec, &runs, &stepping, &stage_runs, &wall)?;
            write_outputs(&dir, &name, &spec, threads, &rows)?;
        }
    }
    Ok(StudyReport { dir, rows })
}

/// In each variant's run directory: the variant's case as run.
const VARIANT_STAMP: &str = "study-variant.toml";

/// Written first into a study directory: the study file as run.
const STUDY_MARKER: &str = "study.toml";

mod errors;
#[cfg(test)]
mod tests;
