//! `mesoflow compare A B`: which statistics of two runs really differ.
//!
//! A and B are case files (run here first, into `OUT/runs/`) or finished
//! run directories. Over the averaging window (t ≥ `from`; default the
//! later of the two runs' `statistics_start`) every statistic both runs
//! have — from `monitor.csv` (mean fall velocity and slip along gravity,
//! fluid kinetic energy, Var[αp], κp, ⟨Θ⟩, the mean pressure gradient,
//! contacts) and, with the `cit` statistics, from `stats/cit_samples.csv`
//! (Var[αp]/⟨αp⟩² on blocks, the KS distances, κp, kp, ⟨Θ⟩p) — is
//! time-averaged by the method of batch means: the window cut into (up
//! to) 10 batches of equal time, each batch's mean the time average of
//! its samples (trapezoidal: rows come every so many steps, so with a
//! changing Δt a mean of rows would be biased), the batch means treated
//! as independent, the 95% interval Student-t on them. A and B differ in a
//! statistic when Welch's t-test on the two sets of batch means rejects
//! equal means after Holm's correction for testing all the statistics at
//! once (family-wise error 5%). The batch-mean assumption is checked: a
//! lag-1 autocorrelation of the batch means above 0.5, or a window the
//! stationarity test rejects (`stats::stationarity_test` on the monitors:
//! a start-up left in, or a drift), is reported with the verdict.
//!
//! With `--seeds k1,k2,…` each case is run once per seed (its
//! `particles.seed`), and every statistic is the ensemble of the runs'
//! window time averages: independent draws, valid without stationarity, at the
//! cost of a run per seed.
//!
//! Outputs in OUT (default `runs/compare-<A>-vs-<B>/`): `compare.md` (the
//! verdict and the table), `compare.csv`, and overlay plots
//! `monitors.png` and, with the `cit` statistics, `pdf.png`, `slip.png`,
//! `theta.png`, `rdf.png`.

use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};
use plotters::prelude::*;

use crate::report::{self, Table};
use crate::rundir::RunData;
pub use crate::stats::{batch_means, holm, time_mean, welch_p, Estimate};
use crate::stats::{mean_ci, MIN_PER_BATCH};
use mesoflow::output::{prepare_output_dir, write_atomic};
use mesoflow::run::{run, RunOptions};

/// What `mesoflow compare` was asked to do.
#[derive(Debug, Clone, Default)]
pub struct CompareOptions {
    /// Case file or run directory A.
    pub a: PathBuf,
    /// Case file or run directory B.
    pub b: PathBuf,
    /// Output directory (default `runs/compare-<A>-vs-<B>`).
    pub out: Option<PathBuf>,
    /// Start of the averaging window (case time units).
    pub from: Option<f64>,
    /// End time of the runs made here (default: the cases' own).
    pub until: Option<f64>,
    /// Run each case once per seed (`particles.seed`) and compare the
    /// ensembles of the runs' time averages instead of batch means of one.
    pub seeds: Option<Vec<u64>>,
    /// Threads for runs made here.
    pub threads: Option<usize>,
    /// Replace an existing output directory.
    pub overwrite: bool,
    /// Continue an interrupted comparison in its output directory: runs
    /// already completed from the same case text and end are kept.
    pub resume: bool,
    /// No progress output from runs made here.
    pub quiet: bool,
    /// Where to find plugins.
    pub search: Option<mesoflow::loader::Search>,
}

/// One statistic of both runs.
#[derive(Debug, Clone)]
pub struct Quantity {
    /// Its name.
    pub name: String,
    /// Run A's estimate.
    pub a: Estimate,
    /// Run B's estimate.
    pub b: Estimate,
    /// Welch's two-sided p-value for equal means.
    pub p: f64,
    /// Holm-adjusted p-value.
    pub p_holm: f64,
    /// The means differ (Holm-adjusted p < 0.05).
    pub significant: bool,
}

/// The comparison.
#[derive(Debug, Clone)]
pub struct Comparison {
    /// The output directory.
    pub dir: PathBuf,
    /// Every statistic compared.
    pub quantities: Vec<Quantity>,
    /// Warnings about the assumptions.
    pub notes: Vec<String>,
}

/// A run taking part: its label and directory.
struct Side {
    label: String,
    /// The run (with seeds: the first seed's), for plots and units.
    data: RunData,
    /// With seeds: every seed's run.
    replicas: Vec<RunData>,
}

fn is_run_dir(p: &Path) -> bool {
    p.is_dir() && p.join("monitor.csv").exists()
}

fn name_of(p: &Path) -> String {
    if is_run_dir(p) {
        // The case name the run recorded.
        std::fs::read_to_string(p.join("case.toml"))
            .ok()
            .and_then(|t| t.parse::<toml::Table>().ok())
            .and_then(|t| t.get("name").and_then(|n| n.as_str()).map(str::to_string))
            .unwrap_or_else(|| {
                p.file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_default()
            })
    } else {
        mesoflow::Case::from_file(p).map(|c| c.name).unwrap_or_else(|_| {
            p.file_stem()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default()
        })
    }
}

/// Gravity's unit vector from a run's [derived] table.
fn gravity(r: &RunData) -> Result<Vec<f64>> {
    r.derived_vec("gravity_direction")
}

/// The window's finite samples (t, v) of a monitor quantity (the fluid's
/// monitors are NaN before its first step).
fn monitor_series(r: &RunData, name: &str, from: f64) -> Option<Vec<(f64, f64)>> {
    let t = r.monitor.col("time")?;
    let v = monitor_values(r, name)?;
    let sel = crate::stats::window(&t, &v, from);
    (!sel.is_empty()).then_some(sel)
}

/// A monitor quantity at every row.
fn monitor_values(r: &RunData, name: &str) -> Option<Vec<f64>> {
    let t = r.monitor.col("time")?;
    let along = |prefix: &str| -> Option<Vec<f64>> {
        let g = gravity(r).ok()?;
        let c: Vec<Vec<f64>> = ["x", "y", "z"]
            .iter()
            .map(|x| r.monitor.col(&format!("{prefix}_{x}")))
            .collect::<Option<_>>()?;
        Some((0..t.len()).map(|i| (0..3).map(|k| c[k][i] * g[k]).sum()).collect())
    };
    let v: Vec<f64> = match name {
        "up_along_g" => along("up_mean")?,
        "slip_along_g" => {
            let up = along("up_mean")?;
            let uf = along("uf_at_p_mean")?;
            uf.iter().zip(&up).map(|(f, p)| p - f).collect()
        }
        "body_force_along_g" => along("body_force")?,
        c => r.monitor.col(c)?,
    };
    Some(v)
}

fn stats_series(dir: &Path, column: &str, from: f64) -> Option<Vec<(f64, f64)>> {
    let t = Table::read(&dir.join("stats").join(crate::cit_names::SAMPLES)).ok()?;
    let time = t.col("time")?;
    let v = t.col(column)?;
    let sel: Vec<(f64, f64)> = time
        .iter()
        .zip(&v)
        .filter(|(t, _)| **t >= from)
        .map(|(t, v)| (*t, *v))
        .collect();
    (sel.iter().all(|x| x.1.is_finite()) && !sel.is_empty()).then_some(sel)
}

/// The monitor statistics compared: (column, description); the `cit`
/// ones are [`crate::cit_names::SAMPLE_COLUMNS`].
const MONITOR_QUANTITIES: [(&str, &str); 8] = [
    ("up_along_g", "mean particle velocity along gravity"),
    ("slip_along_g", "mean slip up − uf@p along gravity"),
    ("fluid_ke", "fluid kinetic energy"),
    ("alpha_p_var", "Var[αp] (coupling filter)"),
    ("kappa_p", "particle velocity variance κp"),
    ("up_var", "particle velocity variance per component ⅔κp (monitor)"),
    ("body_force_along_g", "mean pressure gradient G along gravity"),
    ("n_contacts", "contacts"),
];

/// The file in a run directory made by `compare` that records the case
/// text and end it ran (what `--resume` checks before reusing it).
const RUN_STAMP: &str = ".compare-run";

fn side(input: &Path, label: String, dir: &Path, opts: &CompareOptions) -> Result<Side> {
    let completed = |d: &Path| -> Result<RunData> {
        let data = RunData::read(d)?;
        if let Some(s) = data.summary.get("status").and_then(|s| s.as_str()) {
            if s != "completed" {
                bail!("{}: the run did not complete (status: {s})", d.display());
            }
        }
        Ok(data)
    };
    if is_run_dir(input) {
        if opts.seeds.is_some() {
            bail!(
                "{}: --seeds runs cases from several initial conditions; give case files, not run directories",
                input.display()
            );
        }
        return Ok(Side {
            label,
            data: completed(input)?,
            replicas: Vec::new(),
        });
    }
    let one = |out: &Path, text: Option<(String, String)>| -> Result<RunData> {
        // What the run directory is a run of, recorded once it completes.
        let source = match &text {
            Some((_, t)) => t.clone(),
            None => std::fs::read_to_string(input).with_context(|| format!("cannot read {}", input.display()))?,
        };
        let stamp = format!("# until = {:?}\n{source}", opts.until);
        if opts.resume && std::fs::read_to_string(out.join(RUN_STAMP)).is_ok_and(|t| t == stamp) {
            if let Ok(d) = completed(out) {
                return Ok(d);
            }
        }
        run(&RunOptions {
            case: input.to_path_buf(),
            case_text: text,
            out: Some(out.to_path_buf()),
            until: opts.until,
            threads: opts.threads,
            overwrite: true,
            quiet: opts.quiet,
            search: opts.search.clone(),
            ..Default::default()
        })
        .with_context(|| format!("run {}", input.display()))?;
        let d = completed(out)?;
        write_atomic(&out.join(RUN_STAMP), stamp.as_bytes())?;
        Ok(d)
    };
    let out = dir.join("runs").join(&label);
    match &opts.seeds {
        None => Ok(Side {
            label,
            data: one(&out, None)?,
            replicas: Vec::new(),
        }),
        Some(seeds) => {
            let src = std::fs::read_to_string(input).with_context(|| format!("cannot read {}", input.display()))?;
            let base: toml::Table = src
                .parse()
                .map_err(|e: toml::de::Error| anyhow!("{}: {}", input.display(), e.message().trim()))?;
            let mut replicas = Vec::new();
            for k in seeds {
                let mut case = base.clone();
                crate::study::set_key(&mut case, "particles.seed", toml::Value::Integer(*k as i64))?;
                let text = toml::to_string(&case)?;
                replicas.push(one(
                    &out.join(format!("seed-{k}")),
                    Some((format!("{} [seed {k}]", input.display()), text)),
                )?);
            }
            Ok(Side {
                label,
                data: RunData::read(&replicas[0].dir)?,
                replicas,
            })
        }
    }
}

/// A statistic of one side: batch means of its run's window, or with
/// seeds the ensemble of the runs' window means.
enum Est {
    Missing,
    TooShort,
    Ok(Estimate),
}

fn estimate(side: &Side, series: impl Fn(&RunData) -> Option<Vec<(f64, f64)>>) -> Est {
    if side.replicas.is_empty() {
        return match series(&side.data) {
            None => Est::Missing,
            Some(x) => batch_means(&x).map_or(Est::TooShort, Est::Ok),
        };
    }
    let means: Option<Vec<f64>> = side
        .replicas
        .iter()
        .map(|r| series(r).and_then(|x| time_mean(&x)))
        .collect();
    match means {
        None => Est::Missing,
        Some(m) => {
            let (mean, ci95) = mean_ci(&m);
            Est::Ok(Estimate {
                mean,
                ci95,
                samples: m.len(),
                batches: m,
                lag1: f64::NAN,
            })
        }
    }
}

fn statistics_start(r: &RunData) -> f64 {
    r.case
        .get("output")
        .and_then(|o| o.get("statistics_start"))
        .and_then(|v| v.as_float().or(v.as_integer().map(|i| i as f64)))
        .unwrap_or(0.0)
}

/// Compare two runs (running the cases given as files first).
pub fn compare(opts: &CompareOptions) -> Result<Comparison> {
    if let Some(k) = &opts.seeds {
        if k.len() < 2 || k.iter().enumerate().any(|(i, x)| k[..i].contains(x)) {
            bail!("--seeds: give at least two different seeds");
        }
    }
    for p in [&opts.a, &opts.b] {
        if opts.seeds.is_some() && is_run_dir(p) {
            bail!(
                "{}: --seeds runs cases from several initial conditions; give case files, not run directories",
                p.display()
            );
        }
        if !is_run_dir(p) && !p.is_file() {
            bail!(
                "{}: neither a case file nor a run directory (one with monitor.csv)",
                p.display()
            );
        }
    }
    let (na, nb) = (name_of(&opts.a), name_of(&opts.b));
    let (la, lb) = if na == nb {
        (format!("A-{na}"), format!("B-{nb}"))
    } else {
        (na, nb)
    };
    let dir = opts
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("runs").join(format!("compare-{la}-vs-{lb}")));
    if !(opts.resume && dir.join("runs").is_dir()) {
        prepare_output_dir(&dir, opts.overwrite, "compare.md", "comparison")?;
    }
    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let a = side(&opts.a, la, &dir, opts)?;
    let b = side(&opts.b, lb, &dir, opts)?;
    let unit = |s: &Side| {
        s.data
            .derived("time_unit")
            .ok()
            .and_then(|v| v.as_str().map(str::to_string))
    };
    if unit(&a) != unit(&b) {
        bail!(
            "{} is in {:?} and {} in {:?}: compare runs in the same units",
            a.label,
            unit(&a),
            b.label,
            unit(&b)
        );
    }
    let from = opts
        .from
        .unwrap_or_else(|| statistics_start(&a.data).max(statistics_start(&b.data)));
    let mut notes = Vec::new();
    let mut quantities = Vec::new();
    let mut skipped = Vec::new();
    let mut add = |name: &str, ea: Est, eb: Est| match (ea, eb) {
        (Est::Ok(ea), Est::Ok(eb)) => {
            // A statistic that is exactly zero in both runs (no contacts,
            // no fluid) says nothing.
            if ea.batches.iter().chain(&eb.batches).all(|v| *v == 0.0) {
                return;
            }
            let p = welch_p(&ea, &eb);
            quantities.push(Quantity {
                name: name.to_string(),
                a: ea,
                b: eb,
                p,
                p_holm: f64::NAN,
                significant: false,
            });
        }
        (Est::Missing, Est::Missing) => {}
        (Est::Missing, _) | (_, Est::Missing) => skipped.push(format!("{name} (only one run has it)")),
        _ => skipped.push(format!(
            "{name} (fewer than {} samples in the window)",
            3 * MIN_PER_BATCH
        )),
    };
    for (q, desc) in MONITOR_QUANTITIES {
        add(
            &format!("{desc} [{q}]"),
            estimate(&a, |r| monitor_series(r, q, from)),
            estimate(&b, |r| monitor_series(r, q, from)),
        );
    }
    for (q, desc) in crate::cit_names::SAMPLE_COLUMNS {
        add(
            &format!("{desc} [{q}]"),
            estimate(&a, |r| stats_series(&r.dir, &q[4..], from)),
            estimate(&b, |r| stats_series(&r.dir, &q[4..], from)),
        );
    }
    if quantities.is_empty() {
        bail!(
            "no statistic to compare over t >= {from} (each needs at least {} samples in both runs)",
            3 * MIN_PER_BATCH
        );
    }
    let ps: Vec<f64> = quantities.iter().map(|q| q.p).collect();
    for (q, ph) in quantities.iter_mut().zip(holm(&ps)) {
        q.p_holm = ph;
        q.significant = ph < 0.05;
    }
    // An ensemble of independent runs needs no stationarity: each seed's
    // window mean is one draw of the same random variable.
    for s in [&a, &b].into_iter().filter(|s| s.replicas.is_empty()) {
        let quantities: Vec<(&str, Vec<(f64, f64)>)> = [
            ("alpha_p_var", "Var[alpha_p]"),
            ("fluid_ke", "fluid kinetic energy"),
            ("up_along_g", "mean particle velocity along gravity"),
            ("body_force_along_g", "mean pressure gradient along gravity"),
        ]
        .into_iter()
        .filter_map(|(c, n)| monitor_series(&s.data, c, from).map(|v| (n, v)))
        .collect();
        let until = quantities
            .iter()
            .filter_map(|q| q.1.last())
            .map(|x| x.0)
            .fold(from, f64::max);
        match crate::stats::stationarity_test(&quantities, from, until) {
            None => notes.push(format!(
                "{}: the window t = {from}..{until} is too short to test its stationarity; batch means assume a stationary series",
                s.label
            )),
            Some(h) => {
                let failed: Vec<String> = h
                    .iter()
                    .filter(|q| q.p.iter().any(|p| *p < 0.05))
                    .map(|q| {
                        format!(
                            "{} ({})",
                            q.name,
                            if q.p[0] < 0.05 { "start-up left in" } else { "a drift" }
                        )
                    })
                    .collect();
                if !failed.is_empty() {
                    notes.push(format!(
                        "{}: the window t = {from:.4}..{until:.4} is not stationary ({}; first tenth against last half and half against half, Holm 5%, as `mesoflow report` tests it): the averages mix in what changed, and batch means assume a stationary series",
                        s.label,
                        failed.join(", ")
                    ));
                }
            }
        }
    }
    for (k, l) in [&a.label, &b.label].into_iter().enumerate() {
        let corr: Vec<String> = quantities
            .iter()
            .map(|q| (q, if k == 0 { &q.a } else { &q.b }))
            .filter(|(_, e)| e.lag1 > 0.5)
            .map(|(q, e)| format!("{} ({:.2})", short(&q.name), e.lag1))
            .collect();
        if !corr.is_empty() {
            notes.push(format!(
                "{l}: batch means correlated (lag-1 autocorrelation > 0.5), so these intervals are too narrow and their p-values too small; a longer window helps: {}",
                corr.join(", ")
            ));
        }
    }
    if !skipped.is_empty() {
        notes.push(format!("not compared: {}", skipped.join("; ")));
    }
    let cmp = Comparison {
        dir: dir.clone(),
        quantities,
        notes,
    };
    write_atomic(&dir.join("compare.csv"), csv(&cmp, &a, &b).as_bytes())?;
    plots(&dir, &a, &b, from)?;
    write_atomic(&dir.join("compare.md"), markdown(&cmp, &a, &b, from).as_bytes())?;
    Ok(cmp)
}

/// The bracketed column name of a quantity's label.
fn short(name: &str) -> &str {
    name.rsplit_once('[').map_or(name, |(_, r)| r.trim_end_matches(']'))
}

fn csv(c: &Comparison, a: &Side, b: &Side) -> String {
    let mut s = format!(
        "quantity,mean_{0},ci95_{0},batches_{0},mean_{1},ci95_{1},batches_{1},difference,p,p_holm,significant\n",
        a.label, b.label
    );
    for q in &c.quantities {
        s += &format!(
            "\"{}\",{:e},{:e},{},{:e},{:e},{},{:e},{:e},{:e},{}\n",
            q.name,
            q.a.mean,
            q.a.ci95,
            q.a.batches.len(),
            q.b.mean,
            q.b.ci95,
            q.b.batches.len(),
            q.b.mean - q.a.mean,
            q.p,
            q.p_holm,
            q.significant as u8
        );
    }
    s
}

fn markdown(c: &Comparison, a: &Side, b: &Side, from: f64) -> String {
    let differ: Vec<&str> = c
        .quantities
        .iter()
        .filter(|q| q.significant)
        .map(|q| q.name.as_str())
        .collect();
    let method = match a.replicas.len() {
        0 => "by batch means, 95% intervals; Welch's t-test on the batch means".to_string(),
        n => format!(
            "of each of {n} runs per case from other random initial conditions (seeds), the {n} run means treated as independent, 95% intervals; Welch's t-test on the run means"
        ),
    };
    let dirs = |s: &Side| match s.replicas.len() {
        0 => format!("`{}`", s.data.dir.display()),
        n => format!(
            "`{}` ({n} seeds)",
            s.data
                .dir
                .parent()
                .map_or(s.data.dir.clone(), Path::to_path_buf)
                .display()
        ),
    };
    let mut s = format!(
        "# {} (A) against {} (B)\n\nA: {}; B: {}. Time averages over t ≥ {from} {method}, Holm-adjusted over the {} statistics (family-wise 5%).\n\n",
        a.label,
        b.label,
        dirs(a),
        dirs(b),
        c.quantities.len()
    );
    s += &format!(
        "**Verdict: {} of {} statistics differ**{}\n\n",
        differ.len(),
        c.quantities.len(),
        if differ.is_empty() {
            ": no difference is resolved by these runs.".to_string()
        } else {
            format!(": {}.", differ.join("; "))
        }
    );
    s += &format!(
        "| statistic | {} (A) | {} (B) | B − A | (B − A)/A | p | Holm p | differ |\n|---|---:|---:|---:|---:|---:|---:|:---:|\n",
        a.label, b.label
    );
    for q in &c.quantities {
        let rel = if q.a.mean != 0.0 {
            format!("{:+.1}%", 100.0 * (q.b.mean - q.a.mean) / q.a.mean.abs())
        } else {
            "—".into()
        };
        s += &format!(
            "| {} | {:.4e} ± {:.2e} | {:.4e} ± {:.2e} | {:+.3e} | {} | {:.2e} | {:.2e} | {} |\n",
            q.name,
            q.a.mean,
            q.a.ci95,
            q.b.mean,
            q.b.ci95,
            q.b.mean - q.a.mean,
            rel,
            q.p,
            q.p_holm,
            if q.significant { "**yes**" } else { "no" }
        );
    }
    if !c.notes.is_empty() {
        s += "\nNotes:\n\n";
        for n in &c.notes {
            s += &format!("- {n}\n");
        }
    }
    s += "\nFigures: `monitors.png` (the monitor time series of A and B)";
    for f in ["pdf.png", "slip.png", "theta.png", "rdf.png"] {
        if c.dir.join(f).exists() {
            s += &format!(", `{f}`");
        }
    }
    s += ".\n";
    s
}

fn plots(dir: &Path, a: &Side, b: &Side, from: f64) -> Result<()> {
    report::load_font()?;
    let (ca, cb) = (RGBColor(30, 90, 200), RGBColor(210, 60, 30));
    let la = format!("A: {}", a.label);
    let lb = format!("B: {}", b.label);
    let series = |s: &Side, q: &str| -> (Vec<f64>, Vec<f64>) {
        let t = s.data.monitor.col("time").unwrap_or_default();
        let v = monitor_values(&s.data, q).unwrap_or_else(|| vec![f64::NAN; t.len()]);
        (t, v)
    };
    let panels = [
        ("mean velocity along gravity", "up_along_g"),
        ("fluid kinetic energy", "fluid_ke"),
        ("Var[alpha_p]", "alpha_p_var"),
        ("kappa_p", "kappa_p"),
    ];
    report::png(&dir.join("monitors.png"), (1200, 900), |root| {
        let areas = root.split_evenly((2, 2));
        for ((title, q), area) in panels.iter().zip(areas.iter()) {
            let (ta, va) = series(a, q);
            let (tb, vb) = series(b, q);
            report::line_chart(
                area,
                &format!("{title} (averaged from t = {from})"),
                "t",
                &[
                    (la.as_str(), ta.as_slice(), va.as_slice(), ca),
                    (lb.as_str(), tb.as_slice(), vb.as_slice(), cb),
                ],
                false,
            )?;
        }
        Ok(())
    })?;
    let tables = [
        (
            "pdf.png",
            crate::cit_names::ALPHA_PDF,
            "alpha_over_mean",
            "pdf",
            "PDF of alpha_p/<alpha_p>",
            true,
        ),
        (
            "slip.png",
            crate::cit_names::SLIP,
            "alpha_over_mean",
            "slip",
            "slip along gravity | alpha_p",
            false,
        ),
        (
            "theta.png",
            crate::cit_names::THETA,
            "alpha_over_mean",
            "theta",
            "Theta | alpha_p",
            false,
        ),
    ];
    for (png, file, x, y, title, log_y) in tables {
        let (Ok(ta), Ok(tb)) = (
            Table::read(&a.data.dir.join("stats").join(file)),
            Table::read(&b.data.dir.join("stats").join(file)),
        ) else {
            continue;
        };
        let (xa, ya, xb, yb) = (
            ta.col(x).unwrap_or_default(),
            ta.col(y).unwrap_or_default(),
            tb.col(x).unwrap_or_default(),
            tb.col(y).unwrap_or_default(),
        );
        report::png(&dir.join(png), (800, 600), |root| {
            report::line_chart(
                &root,
                title,
                x,
                &[
                    (la.as_str(), xa.as_slice(), ya.as_slice(), ca),
                    (lb.as_str(), xb.as_slice(), yb.as_slice(), cb),
                ],
                log_y,
            )
        })?;
    }
    let (Ok(ra), Ok(rb)) = (
        Table::read(&a.data.dir.join("stats").join(crate::cit_names::RDF)),
        Table::read(&b.data.dir.join("stats").join(crate::cit_names::RDF)),
    ) else {
        return Ok(());
    };
    report::png(&dir.join("rdf.png"), (1200, 500), |root| {
        let areas = root.split_evenly((1, 2));
        for (k, (area, title)) in areas
            .iter()
            .zip(["velocity correlation R, streamwise", "velocity correlation R, spanwise"])
            .enumerate()
        {
            let pick = |t: &Table| -> (Vec<f64>, Vec<f64>) {
                let axis = t.col("axis").unwrap_or_default();
                let r = t.col("r").unwrap_or_default();
                let v = t.col("R").unwrap_or_default();
                let want = if k == 0 { 0.0 } else { 1.0 };
                axis.iter()
                    .zip(r.iter().zip(&v))
                    .filter(|(ax, _)| **ax == want)
                    .map(|(_, (r, v))| (*r, *v))
                    .unzip()
            };
            let (xa, ya) = pick(&ra);
            let (xb, yb) = pick(&rb);
            report::line_chart(
                area,
                title,
                "r",
                &[
                    (la.as_str(), xa.as_slice(), ya.as_slice(), ca),
                    (lb.as_str(), xb.as_slice(), yb.as_slice(), cb),
                ],
                false,
            )?;
        }
        Ok(())
    })?;
    Ok(())
}
