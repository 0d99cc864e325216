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

use crate::output::write_atomic;
use crate::report;
use crate::run::{run, RunOptions};
use crate::rundir::RunData;
use crate::sim::Stage;
use crate::spans::{line_col, locate, Part};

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
    /// |m − m_ref| / |m_ref| of a monitor column's mean over t ≥ `from`,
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
            Metric::Field { reference, .. } => Some(reference),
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
    /// Where to find plugins.
    pub search: Option<crate::loader::Search>,
}

/// One measured variant.
#[derive(Debug, Clone)]
pub struct Row {
    /// The variant's label.
    pub label: String,
    /// Its error (0 for the reference variant).
    pub error: f64,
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
fn set_key(table: &mut toml::Table, key: &str, value: toml::Value) -> Result<()> {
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

fn last_finite(v: &[f64]) -> Option<(usize, f64)> {
    v.iter()
        .enumerate()
        .rev()
        .find(|(_, x)| x.is_finite())
        .map(|(i, x)| (i, *x))
}

fn window_mean(r: &RunData, column: &str, from: f64) -> Result<f64> {
    let t = r.col("time")?;
    let v = r.col(column)?;
    let sel: Vec<f64> = t
        .iter()
        .zip(&v)
        .filter(|(t, v)| **t >= from && v.is_finite())
        .map(|(_, v)| *v)
        .collect();
    if sel.is_empty() {
        bail!(
            "{}: no finite '{column}' at t >= {from}",
            r.dir.join("monitor.csv").display()
        );
    }
    Ok(sel.iter().sum::<f64>() / sel.len() as f64)
}

/// The analytic error of a run, or None for reference-based metrics.
fn analytic_error(metric: &Metric, r: &RunData) -> Result<Option<f64>> {
    Ok(Some(match metric {
        Metric::Settling => {
            let g = r.derived_vec("gravity_direction")?;
            let vt = r.derived_f("terminal_velocity")?;
            let tau = r.derived_f("tau_p")?;
            let t = r.col("time")?;
            let u: Vec<Vec<f64>> = ["up_mean_x", "up_mean_y", "up_mean_z"]
                .iter()
                .map(|c| r.col(c))
                .collect::<Result<_>>()?;
            let along = |i: usize| (0..3).map(|c| u[c][i] * g[c]).sum::<f64>();
            let v0 = along(0);
            (0..t.len())
                .map(|i| (along(i) - vt - (v0 - vt) * (-t[i] / tau).exp()).abs() / vt.abs())
                .fold(0.0, f64::max)
        }
        Metric::TaylorGreen => {
            let t = r.col("time")?;
            let ke = r.col("fluid_ke")?;
            let i1 = ke
                .iter()
                .position(|x| x.is_finite())
                .ok_or_else(|| anyhow!("{}: no fluid_ke", r.dir.display()))?;
            let (i2, ke2) = last_finite(&ke).expect("a finite value exists");
            let nu = r.derived_f("nu")?;
            let l = r.derived_vec("domain")?;
            let k2 = (2.0 * std::f64::consts::PI / l[0]).powi(2) + (2.0 * std::f64::consts::PI / l[1]).powi(2);
            let exact = (-2.0 * nu * k2 * (t[i2] - t[i1])).exp();
            (ke2 / ke[i1] / exact - 1.0).abs()
        }
        Metric::KeRatio { expected } => {
            let ke = r.col("ke_p")?;
            let (_, end) = last_finite(&ke).ok_or_else(|| anyhow!("{}: no ke_p", r.dir.display()))?;
            if ke[0].is_nan() || ke[0] <= 0.0 {
                bail!(
                    "{}: ke_p(0) = {}: the particles must move at t = 0",
                    r.dir.display(),
                    ke[0]
                );
            }
            (end / ke[0] - expected).abs() / expected
        }
        Metric::Monitor {
            column,
            from,
            expected: Some(x),
            ..
        } => (window_mean(r, column, *from)? - x).abs() / x.abs(),
        Metric::Field { .. } | Metric::Monitor { .. } => return Ok(None),
    }))
}

fn relative_error(metric: &Metric, r: &RunData, reference: &RunData) -> Result<f64> {
    match metric {
        Metric::Field { field, .. } => {
            let a = r.last_field(field)?;
            let b = reference.last_field(field)?;
            if a.len() != b.len() {
                bail!(
                    "field '{field}': {} has {} values, the reference {} has {}: a field metric needs the same mesh",
                    r.dir.display(),
                    a.len(),
                    reference.dir.display(),
                    b.len()
                );
            }
            let mean = b.iter().sum::<f64>() / b.len() as f64;
            let num: f64 = a.iter().zip(&b).map(|(x, y)| (x - y).powi(2)).sum();
            let den: f64 = b.iter().map(|y| (y - mean).powi(2)).sum();
            if den.is_nan() || den <= 0.0 {
                bail!(
                    "field '{field}' of the reference {} is uniform",
                    reference.dir.display()
                );
            }
            Ok((num / den).sqrt())
        }
        Metric::Monitor { column, from, .. } => {
            let a = window_mean(r, column, *from)?;
            let b = window_mean(reference, column, *from)?;
            Ok((a - b).abs() / b.abs())
        }
        _ => unreachable!("analytic metrics have no reference"),
    }
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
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
    let mut s = String::from("variant,error,reference,pareto,s_per_tau_p,steps,wall_s");
    for &k in &stages {
        s += &format!(",{}_s_per_tau_p", Stage::ALL[k].name());
    }
    s.push('\n');
    for r in rows {
        s += &format!(
            "\"{}\",{:e},{},{},{:e},{},{:e}",
            r.label.replace('"', "'"),
            r.error,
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

fn markdown(name: &str, metric: &Metric, threads: usize, repeats: usize, rows: &[Row]) -> String {
    let stages = used_stages(rows);
    let mut s = format!(
        "Study `{name}`: error = {}; cost = median over {repeats} run(s) of the wall time stepping, per simulated τp, {threads} thread(s); ★ = Pareto-optimal.\n\n",
        metric.describe()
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
        } else {
            format!("{:.2e}", r.error)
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
    write_atomic(
        &dir.join("study.md"),
        markdown(name, &spec.metric, threads, spec.repeats, rows).as_bytes(),
    )?;
    let pts: Vec<(String, f64, f64, bool)> = rows
        .iter()
        .map(|r| {
            let label = if r.reference {
                format!("{} (reference)", r.label)
            } else {
                r.label.clone()
            };
            (label, r.s_per_tau_p, r.error, r.pareto)
        })
        .collect();
    if !pts.is_empty() {
        report::pareto_figure(
            &dir.join("pareto.png"),
            &format!("study {name}: error against cost"),
            "wall s per simulated tau_p",
            "error",
            &pts,
        )?;
    }
    Ok(())
}

/// Run a study; the table and the plot are in the returned directory.
pub fn study(opts: &StudyOptions) -> Result<StudyReport> {
    let (spec, _) = read_spec(&opts.study)?;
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
    let threads = crate::run::thread_count(opts.threads.or(spec.threads));
    let dir = opts
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("runs").join(format!("study-{name}")));
    prepare_study_dir(&dir, opts.overwrite)?;
    std::fs::create_dir_all(dir.join("variants")).with_context(|| format!("cannot create {}", dir.display()))?;
    write_atomic(&dir.join(STUDY_MARKER), std::fs::read(&opts.study)?.as_slice())?;
    if let Some(d) = &spec.description {
        write_atomic(&dir.join("description.txt"), format!("{d}\n").as_bytes())?;
    }

    let mut rows: Vec<Row> = Vec::new();
    let mut runs: Vec<RunData> = Vec::new();
    let n = spec.variant.len();
    for (i, v) in spec.variant.iter().enumerate() {
        let idx = i.to_string();
        let here = locate(
            &file,
            &std::fs::read_to_string(&opts.study)?,
            &["variant", &idx],
            Part::Key,
        );
        let mut case = base.clone();
        for (k, val) in spec.set.iter().chain(v.set.iter()) {
            set_key(&mut case, k, val.clone()).map_err(|e| anyhow!("{here}: variant '{}': set {e}", v.label))?;
        }
        for k in spec.unset.iter().chain(&v.unset) {
            unset_key(&mut case, k).map_err(|e| anyhow!("{here}: variant '{}': unset {e}", v.label))?;
        }
        let text = toml::to_string(&case)?;
        let vdir = dir.join("variants").join(format!("{i:02}-{}", slug(&v.label)));
        let mut stepping = Vec::new();
        let mut stage_runs: Vec<Vec<f64>> = Vec::new();
        let mut wall = 0.0;
        let mut first_monitor: Option<Vec<u8>> = None;
        for rep in 0..spec.repeats {
            // Errors in the variant's case carry a line and column of the
            // generated text, which the user never sees: they are named by
            // the variant's place in the study file instead.
            let label = format!("{file} [variant '{}']", v.label);
            let r = run(&RunOptions {
                case: base_path.clone(),
                case_text: Some((label.clone(), text.clone())),
                out: Some(vdir.clone()),
                steps: spec.steps,
                until: spec.until,
                threads: Some(threads),
                overwrite: true,
                quiet: true,
                search: opts.search.clone(),
                restart: None,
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
                anyhow!("{here}: variant '{}': {msg}", v.label)
            })?;
            wall += r.wall_s;
            let data = RunData::read(&vdir)?;
            let tau = data.tau_p_simulated()?;
            stepping.push(data.summary_f(&["stepping_s"])? / tau);
            stage_runs.push(
                Stage::ALL
                    .iter()
                    .map(|s| data.summary_f(&["stages", s.name(), "total_s"]).map(|x| x / tau))
                    .collect::<Result<_>>()?,
            );
            // Repeats must be the same computation: results do not depend
            // on timing or threads.
            let m = std::fs::read(vdir.join("monitor.csv"))?;
            match &first_monitor {
                None => first_monitor = Some(m),
                Some(f) if *f != m => bail!(
                    "variant '{}': repeat {} gave a different monitor.csv from the first: the run is not reproducible",
                    v.label,
                    rep + 1
                ),
                _ => {}
            }
        }
        let data = RunData::read(&vdir)?;
        let stages: Vec<f64> = (0..Stage::ALL.len())
            .map(|s| median(&mut stage_runs.iter().map(|r| r[s]).collect::<Vec<_>>()))
            .collect();
        let error = analytic_error(&spec.metric, &data)?.unwrap_or(f64::NAN);
        let reference = spec.metric.reference() == Some(v.label.as_str());
        rows.push(Row {
            label: v.label.clone(),
            error: if reference { 0.0 } else { error },
            reference,
            s_per_tau_p: median(&mut stepping),
            stages,
            steps: data.summary_f(&["steps"])? as u64,
            wall_s: wall,
            pareto: false,
        });
        runs.push(data);
        // Errors against the reference once it has run.
        if let Some(rl) = spec.metric.reference() {
            if let Some(ri) = rows.iter().position(|r| r.label == rl) {
                for j in 0..rows.len() {
                    if j != ri && rows[j].error.is_nan() {
                        rows[j].error = relative_error(&spec.metric, &runs[j], &runs[ri])?;
                    }
                }
            }
        }
        mark_pareto(&mut rows);
        write_outputs(&dir, &name, &spec, threads, &rows)?;
        let r = rows.last().expect("pushed");
        eprintln!(
            "study {name}: [{}/{n}] {}: error {}, {:.4} s per tau_p",
            i + 1,
            r.label,
            if r.reference {
                "(reference)".to_string()
            } else if r.error.is_nan() {
                "(after the reference)".to_string()
            } else {
                format!("{:.3e}", r.error)
            },
            r.s_per_tau_p
        );
    }
    Ok(StudyReport { dir, rows })
}

/// Written first into a study directory: the study file as run.
const STUDY_MARKER: &str = "study.toml";

fn prepare_study_dir(dir: &Path, overwrite: bool) -> Result<()> {
    if !dir.exists() {
        return Ok(());
    }
    let empty = std::fs::read_dir(dir).map(|mut d| d.next().is_none()).unwrap_or(false);
    if empty {
        return Ok(());
    }
    if !dir.join(STUDY_MARKER).exists() {
        bail!(
            "output directory {} exists and is not a study directory; choose another with --out",
            dir.display()
        );
    }
    if !overwrite {
        bail!(
            "study directory {} exists; pass --overwrite to replace it, or --out DIR",
            dir.display()
        );
    }
    std::fs::remove_dir_all(dir).with_context(|| format!("cannot remove {}", dir.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dotted_keys_create_and_replace() {
        let mut t: toml::Table = "[time]\ndt = 1.0\n".parse().unwrap();
        set_key(&mut t, "time.dt", toml::Value::Float(0.5)).unwrap();
        set_key(&mut t, "filter.pseudo_steps", toml::Value::Integer(4)).unwrap();
        assert_eq!(t["time"]["dt"].as_float(), Some(0.5));
        assert_eq!(t["filter"]["pseudo_steps"].as_integer(), Some(4));
        assert!(set_key(&mut t, "time.dt.x", toml::Value::Integer(1)).is_err());
        unset_key(&mut t, "time.dt").unwrap();
        assert!(unset_key(&mut t, "time.dt").is_err());
    }

    #[test]
    fn pareto_front() {
        let row = |c: f64, e: f64| Row {
            label: String::new(),
            error: e,
            reference: false,
            s_per_tau_p: c,
            stages: vec![],
            steps: 0,
            wall_s: 0.0,
            pareto: false,
        };
        let mut rows = vec![
            row(1.0, 1.0),
            row(2.0, 0.5),
            row(3.0, 0.7),
            row(0.5, 2.0),
            row(2.0, 0.5),
        ];
        mark_pareto(&mut rows);
        let p: Vec<bool> = rows.iter().map(|r| r.pareto).collect();
        // (3, 0.7) is beaten by (2, 0.5); two equal points both stay.
        assert_eq!(p, vec![true, true, false, true, true]);
    }

    #[test]
    fn slugs() {
        assert_eq!(slug("dt = 0.5, rk2"), "dt-0.5-rk2");
        assert_eq!(slug("N=4"), "N-4");
    }
}
