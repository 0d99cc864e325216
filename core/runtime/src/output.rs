//! The run directory: `case.toml`, `monitor.csv`, HDF5 snapshots with their
//! XDMF index (opens in ParaView), `summary.json`.
//!
//! Every file except the append-only monitor is written to a temporary
//! name and renamed, so a run that dies leaves no half-written output; the
//! monitor is flushed after every row.

use std::fs::{self, File};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{anyhow, bail, Context, Result};

use crate::sim::{Sampler, Simulation, Stage};

/// Write `bytes` to `path` through a temporary file and a rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = tmp_name(path);
    fs::write(&tmp, bytes).with_context(|| format!("cannot write {}", tmp.display()))?;
    fs::rename(&tmp, path).with_context(|| format!("cannot rename {} to {}", tmp.display(), path.display()))
}

fn tmp_name(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    path.with_file_name(format!(".{name}.tmp"))
}

/// Prepare the run directory. An existing run directory is replaced only
/// with `overwrite`; a non-empty directory that is not a run directory is
/// never removed.
/// The marker file that makes a directory a run directory (and so one
/// `--overwrite` may remove).
pub const MARKER: &str = ".mesoflow-run";

/// Make way for a `what` (a study, a comparison) in `dir`: a missing or
/// empty directory is fine; one holding `marker` is replaced only with
/// `overwrite`; any other is refused.
pub fn prepare_output_dir(dir: &Path, overwrite: bool, marker: &str, what: &str) -> Result<()> {
    if !dir.exists() || fs::read_dir(dir).map(|mut d| d.next().is_none()).unwrap_or(false) {
        return Ok(());
    }
    if !dir.join(marker).exists() {
        bail!(
            "output directory {} exists and is not a {what} directory; choose another with --out",
            dir.display()
        );
    }
    if !overwrite {
        bail!(
            "{what} directory {} exists; pass --overwrite to replace it, or --out DIR",
            dir.display()
        );
    }
    fs::remove_dir_all(dir).with_context(|| format!("cannot remove {}", dir.display()))
}

/// Prepare a run directory: refuse one holding the case file or one that
/// is not a run; replace an existing run only with `overwrite`.
pub fn prepare_dir(dir: &Path, overwrite: bool, case_file: &Path) -> Result<()> {
    if dir_takes_a_run(dir, overwrite, case_file)? {
        fs::remove_dir_all(dir).with_context(|| format!("cannot remove {}", dir.display()))?;
    }
    for sub in ["", "fields", "particles"] {
        fs::create_dir_all(dir.join(sub)).with_context(|| format!("cannot create {}", dir.join(sub).display()))?;
    }
    fs::write(dir.join(MARKER), "written by mesoflow run\n")
        .with_context(|| format!("cannot write in {}", dir.display()))?;
    Ok(())
}

/// Whether a new run can be written in `dir` (an error naming why not),
/// nothing changed yet: true if a run there is to be replaced first
/// (`overwrite`).
pub fn dir_takes_a_run(dir: &Path, overwrite: bool, case_file: &Path) -> Result<bool> {
    if dir.exists() {
        if let (Ok(d), Ok(c)) = (dir.canonicalize(), case_file.canonicalize()) {
            if c.starts_with(&d) {
                bail!(
                    "output directory {} contains the case file {}; choose another with --out",
                    dir.display(),
                    case_file.display()
                );
            }
        }
        let is_run = dir.join(MARKER).exists();
        let empty = fs::read_dir(dir).map(|mut d| d.next().is_none()).unwrap_or(false);
        if !empty {
            if !is_run {
                bail!(
                    "output directory {} exists and is not a mesoflow run directory; choose another with --out",
                    dir.display()
                );
            }
            if !overwrite {
                bail!(
                    "run directory {} exists; pass --overwrite to replace it, --restart {} to continue it from its latest checkpoint, or --out DIR",
                    dir.display(),
                    dir.display()
                );
            }
            return Ok(true);
        }
    }
    Ok(false)
}

/// The monitor columns (before the fluid solver's own).
pub const MONITOR_COLUMNS: [&str; 32] = [
    "step",
    "time",
    "dt",
    "dt_limit",
    "up_mean_x",
    "up_mean_y",
    "up_mean_z",
    "uf_mean_x",
    "uf_mean_y",
    "uf_mean_z",
    "ke_p",
    "n_particles",
    "uf_at_p_mean_x",
    "uf_at_p_mean_y",
    "uf_at_p_mean_z",
    "body_force_x",
    "body_force_y",
    "body_force_z",
    "mixture_momentum_x",
    "mixture_momentum_y",
    "mixture_momentum_z",
    "alpha_f_min",
    "alpha_f_guarded",
    "alpha_p_var",
    "stationarity_drift",
    "stationary",
    "up_var",
    "kappa_p",
    "n_contacts",
    "max_overlap",
    "n_substeps",
    "dt_source",
];

mod hdf5_files;
mod stationarity;

pub use hdf5_files::deposit_volume_fraction;
pub use hdf5_files::RootFields;
pub(crate) use hdf5_files::SnapFile;
use hdf5_files::{fields_xdmf, particles_xdmf, write_fields_h5, write_particles_h5};
pub use stationarity::Stationarity;

/// One snapshot written: (step, time, file name relative to the run dir).
#[derive(Debug, Clone)]
struct Snap {
    time: f64,
    file: String,
    /// The statistics model's fields in the file: name and components.
    extra: Vec<(String, u32)>,
}

/// Outputs of one run.
pub struct Outputs {
    /// The run directory.
    pub dir: PathBuf,
    monitor: BufWriter<File>,
    /// Bytes written to monitor.csv (a restart truncates it to this).
    monitor_len: u64,
    fields: Vec<Snap>,
    particles: Vec<Snap>,
    last_row: Vec<(String, String)>,
    /// `Simulation::statistics_samples` at the last tables written.
    statistics_written: u64,
    /// When the tables were last written (None: not yet by this process).
    tables_written_at: Option<std::time::Instant>,
    /// Stationarity detection over the monitor rows.
    pub stationarity: Stationarity,
    monitor_every: u64,
    fields_every: u64,
    particles_every: u64,
    /// The ranks of a distributed run write the snapshots together
    /// ([`write_snapshots`]); these outputs list them.
    ranks_write: bool,
    /// The snapshots the ranks wrote last.
    written: Written,
}

/// The snapshots every rank of a distributed run wrote together at one
/// step, for rank 0's outputs to list.
#[derive(Debug, Clone, Default)]
pub struct Written {
    step: u64,
    fields: Option<Snap>,
    /// The particle snapshot and the run's particle count.
    particles: Option<(Snap, usize)>,
}

/// Write `sim`'s field and particle snapshots (as `fields` and `particles`
/// say) into the run directory `dir`, every rank of a distributed run
/// together, each its part into one file. Rank 0 adds what the whole state
/// gives (the statistics model's fields; αp of a one-way coupling), the
/// state gathered for it only when there is some.
pub fn write_snapshots(sim: &mut Simulation, dir: &Path, fields: bool, particles: bool) -> Result<Written> {
    let mut w = Written {
        step: sim.clock.step,
        ..Default::default()
    };
    if fields {
        let root = match sim.case.statistics.is_some() || !sim.coupling.two_way {
            true => sim.global(|g| RootFields::of(g))?.unwrap_or_default(),
            false => RootFields::default(),
        };
        w.fields = Some(fields_snapshot(dir, sim, &root)?);
    }
    if particles {
        let total = sim.particles_total();
        w.particles = Some((particles_snapshot(dir, sim, total)?, total));
    }
    Ok(w)
}

/// Write a snapshot file `rel` of run directory `dir` by `write` into a
/// temporary name, every rank together, then (once every rank has
/// written) rename it.
fn snapshot_file(dir: &Path, rel: &str, sim: &Simulation, write: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    let path = dir.join(rel);
    let tmp = tmp_name(&path);
    let r = write(&tmp).with_context(|| format!("cannot write {}", path.display()));
    if sim.any_rank(r.is_err()) {
        r?;
        bail!("cannot write {}: another rank failed to write its part", path.display());
    }
    if sim.is_root() {
        fs::rename(&tmp, &path).with_context(|| format!("cannot rename {} to {}", tmp.display(), path.display()))?;
    }
    Ok(())
}

fn fields_snapshot(dir: &Path, sim: &Simulation, root: &RootFields) -> Result<Snap> {
    let rel = Outputs::snap_name("fields", sim.clock.step);
    // The names of rank 0's fields, for every rank to create them.
    let names: Vec<(String, u32)> = root.extra.iter().map(|(n, c, _)| (n.clone(), *c)).collect();
    let extra: Vec<(String, u32)> = serde_json::from_slice(&sim.from_root(&serde_json::to_vec(&names)?))?;
    snapshot_file(dir, &rel, sim, |tmp| write_fields_h5(tmp, sim, &extra, root))?;
    Ok(Snap {
        time: sim.clock.time,
        file: rel,
        extra,
    })
}

fn particles_snapshot(dir: &Path, sim: &Simulation, total: usize) -> Result<Snap> {
    let rel = Outputs::snap_name("particles", sim.clock.step);
    snapshot_file(dir, &rel, sim, |tmp| write_particles_h5(tmp, sim, total))?;
    Ok(Snap {
        time: sim.clock.time,
        file: rel,
        extra: Vec::new(),
    })
}

/// [`Outputs`] as checkpointed.
#[derive(serde::Serialize, serde::Deserialize)]
struct OutputsState {
    monitor_len: u64,
    fields: Vec<SnapState>,
    particles: Vec<SnapState>,
    statistics_written: u64,
    stationarity_rows: Vec<(u64, [u64; 4])>,
    stationary_since: Option<u64>,
    last_row: Vec<(String, String)>,
}

/// A [`Snap`] with its time as bits.
#[derive(serde::Serialize, serde::Deserialize)]
struct SnapState {
    time: u64,
    file: String,
    extra: Vec<(String, u32)>,
}

impl SnapState {
    fn of(s: &Snap) -> SnapState {
        SnapState {
            time: s.time.to_bits(),
            file: s.file.clone(),
            extra: s.extra.clone(),
        }
    }

    fn into_snap(self) -> Snap {
        Snap {
            time: f64::from_bits(self.time),
            file: self.file,
            extra: self.extra,
        }
    }
}

fn fmt_f(v: f64) -> String {
    // Shortest representation that round-trips.
    format!("{v:e}")
}

/// A statistics table's value: whole numbers below 1e15 (counts, axis
/// indices, bin indices) as integers (`135`, `0`), everything else as
/// [`fmt_f`] writes it; both parse back to the same bits.
fn fmt_table(v: f64) -> String {
    if v.is_finite() && v.fract() == 0.0 && v.abs() < 1e15 {
        format!("{v}")
    } else {
        fmt_f(v)
    }
}

impl Outputs {
    /// Create the outputs in `dir` (already prepared): `case.toml`, the
    /// monitor header, and the snapshots of the initial state (those
    /// `written` by the ranks of a distributed run).
    pub fn create(dir: &Path, sim: &Simulation, written: Written) -> Result<Outputs> {
        write_atomic(&dir.join("case.toml"), case_toml(sim)?.as_bytes())?;
        let f = File::create(dir.join("monitor.csv"))
            .with_context(|| format!("cannot create {}/monitor.csv", dir.display()))?;
        let mut monitor = BufWriter::new(f);
        let mut header: Vec<String> = MONITOR_COLUMNS.iter().map(|s| s.to_string()).collect();
        header.extend(sim.fluid_monitor_names.iter().map(|n| format!("fluid_{n}")));
        let head = format!("{}\n", header.join(","));
        monitor.write_all(head.as_bytes())?;
        let o = &sim.case.spec.output;
        let mut out = Outputs {
            dir: dir.to_path_buf(),
            monitor,
            monitor_len: head.len() as u64,
            fields: Vec::new(),
            particles: Vec::new(),
            last_row: Vec::new(),
            statistics_written: 0,
            tables_written_at: None,
            stationarity: Stationarity::new(
                sim.case.spec.output.stationarity_window,
                sim.case.spec.output.stationarity_tolerance,
            ),
            monitor_every: o.monitor_every,
            fields_every: o.fields_every,
            particles_every: o.particles_every,
            ranks_write: sim.distributed().is_some(),
            written,
        };
        out.sample(sim)?;
        Ok(out)
    }

    /// The outputs' state for a checkpoint (JSON; floats as their bits, so
    /// that a restart continues them exactly).
    pub fn save_state(&self) -> Vec<u8> {
        let st = OutputsState {
            monitor_len: self.monitor_len,
            fields: self.fields.iter().map(SnapState::of).collect(),
            particles: self.particles.iter().map(SnapState::of).collect(),
            statistics_written: self.statistics_written,
            stationarity_rows: self
                .stationarity
                .rows
                .iter()
                .map(|(t, q)| (t.to_bits(), q.map(f64::to_bits)))
                .collect(),
            stationary_since: self.stationarity.since.map(f64::to_bits),
            last_row: self.last_row.clone(),
        };
        serde_json::to_vec(&st).unwrap_or_default()
    }

    /// Continue the outputs of the run in `dir` from a checkpoint's state:
    /// monitor.csv is cut back to its length at the checkpoint (rows after
    /// it are written again, identically), the snapshot lists and the
    /// stationarity detector are restored.
    pub fn resume(dir: &Path, sim: &Simulation, state: &[u8]) -> Result<Outputs> {
        let st: OutputsState =
            serde_json::from_slice(state).map_err(|e| anyhow!("checkpoint: outputs state unreadable: {e}"))?;
        let path = dir.join("monitor.csv");
        let f = fs::OpenOptions::new()
            .write(true)
            .open(&path)
            .with_context(|| format!("cannot reopen {} to continue the run", path.display()))?;
        let len = f.metadata()?.len();
        if len < st.monitor_len {
            bail!(
                "{}: {len} bytes, shorter than the {} it had at the checkpoint (the run directory does not belong to this checkpoint)",
                path.display(),
                st.monitor_len
            );
        }
        f.set_len(st.monitor_len)?;
        // Snapshots the stopped run wrote after the checkpoint (and a final
        // one at its step) are not in the restored lists: remove them, so
        // the continued run directory is the uninterrupted one.
        for kind in ["fields", "particles"] {
            let Ok(entries) = fs::read_dir(dir.join(kind)) else {
                continue;
            };
            for e in entries.flatten() {
                let path = e.path();
                let step = path
                    .file_stem()
                    .and_then(|s| s.to_str())
                    .and_then(|s| s.parse::<u64>().ok());
                let rel = format!("{kind}/{}", e.file_name().to_string_lossy());
                let listed = st.fields.iter().chain(&st.particles).any(|s| s.file == rel);
                if path.extension().is_some_and(|x| x == "h5")
                    && step.is_some_and(|k| k > sim.clock.step || (k == sim.clock.step && !listed))
                {
                    fs::remove_file(&path).with_context(|| format!("cannot remove {}", path.display()))?;
                }
            }
        }
        let mut f = f;
        use std::io::Seek;
        f.seek(std::io::SeekFrom::End(0))?;
        write_atomic(&dir.join("case.toml"), case_toml(sim)?.as_bytes())?;
        let o = &sim.case.spec.output;
        let mut stationarity = Stationarity::new(o.stationarity_window, o.stationarity_tolerance);
        stationarity.rows = st
            .stationarity_rows
            .iter()
            .map(|(t, q)| (f64::from_bits(*t), q.map(f64::from_bits)))
            .collect();
        stationarity.since = st.stationary_since.map(f64::from_bits);
        Ok(Outputs {
            dir: dir.to_path_buf(),
            monitor: BufWriter::new(f),
            monitor_len: st.monitor_len,
            fields: st.fields.into_iter().map(SnapState::into_snap).collect(),
            particles: st.particles.into_iter().map(SnapState::into_snap).collect(),
            last_row: st.last_row,
            statistics_written: st.statistics_written,
            tables_written_at: None,
            stationarity,
            monitor_every: o.monitor_every,
            fields_every: o.fields_every,
            particles_every: o.particles_every,
            ranks_write: sim.distributed().is_some(),
            written: Written::default(),
        })
    }

    /// List the snapshots the ranks of a distributed run wrote together
    /// ([`write_snapshots`]) at the step sampled next.
    pub fn snapshots_written(&mut self, written: Written) {
        self.written = written;
    }

    /// Whether [`Outputs::finish`] writes the final state's field and
    /// particle snapshots (the last step did not).
    pub fn final_snapshots(&self, sim: &Simulation) -> [bool; 2] {
        [&self.fields, &self.particles].map(|v| v.last().map(|s| s.time) != Some(sim.clock.time))
    }

    fn monitor_row(&mut self, sim: &Simulation) -> Result<()> {
        // The sums, exact and rounded once (reduced over the ranks).
        let m = sim.monitors_now()?;
        let (up, uf) = (m.up_mean, m.uf_mean);
        let mut row: Vec<(String, String)> = vec![
            ("step".into(), sim.clock.step.to_string()),
            ("time".into(), fmt_f(sim.clock.time)),
            ("dt".into(), fmt_f(sim.clock.dt)),
            ("dt_limit".into(), fmt_f(sim.clock.limit.dt)),
        ];
        for (c, v) in ["x", "y", "z"].iter().zip(up) {
            row.push((format!("up_mean_{c}"), fmt_f(v)));
        }
        for (c, v) in ["x", "y", "z"].iter().zip(uf) {
            row.push((format!("uf_mean_{c}"), fmt_f(v)));
        }
        row.push(("ke_p".into(), fmt_f(m.ke_p)));
        row.push(("n_particles".into(), m.n_particles.to_string()));
        for (c, v) in ["x", "y", "z"].iter().zip(m.uf_at_p_mean) {
            row.push((format!("uf_at_p_mean_{c}"), fmt_f(v)));
        }
        for (c, v) in ["x", "y", "z"].iter().zip(sim.coupling.g_mean) {
            row.push((format!("body_force_{c}"), fmt_f(v)));
        }
        for (c, v) in ["x", "y", "z"].iter().zip(m.mixture_momentum) {
            row.push((format!("mixture_momentum_{c}"), fmt_f(v)));
        }
        let cp = &sim.coupling;
        row.push((
            "alpha_f_min".into(),
            fmt_f(if cp.two_way { cp.alpha_f_min_seen } else { 1.0 }),
        ));
        row.push(("alpha_f_guarded".into(), cp.guarded.to_string()));
        let var = m.alpha_p_var;
        row.push(("alpha_p_var".into(), fmt_f(var)));
        let (drift, stationary) = self.stationarity.update(sim, var, m.up_mean);
        row.push(("stationarity_drift".into(), fmt_f(drift)));
        row.push(("stationary".into(), u8::from(stationary).to_string()));
        let var = m.up_var;
        row.push(("up_var".into(), fmt_f(var)));
        // κp = ½⟨|u_p − ⟨u_p⟩|²⟩ (CDF 2014 eq. 3.1) = (3/2) of the above.
        row.push(("kappa_p".into(), fmt_f(1.5 * var)));
        row.push(("n_contacts".into(), m.n_contacts.to_string()));
        row.push(("max_overlap".into(), fmt_f(m.max_overlap)));
        row.push(("n_substeps".into(), sim.clock.n_sub.to_string()));
        row.push((
            "dt_source".into(),
            format!("\"{}\"", sim.clock.dt_source.replace('"', "'")),
        ));
        for (n, v) in sim.fluid_monitor_names.iter().zip(&sim.fluid_monitors) {
            row.push((format!("fluid_{n}"), fmt_f(*v)));
        }
        let line: Vec<&str> = row.iter().map(|(_, v)| v.as_str()).collect();
        let line = format!("{}\n", line.join(","));
        self.monitor.write_all(line.as_bytes())?;
        self.monitor.flush()?;
        self.monitor_len += line.len() as u64;
        self.last_row = row;
        Ok(())
    }

    /// Start the statistics again at a restart from step STEP: the tables
    /// in `stats/` move to `stats-replaced-at-STEP/` (nothing is lost), and
    /// the next sample writes new ones.
    pub fn restart_statistics(&mut self, sim: &Simulation) -> Result<()> {
        let (from, to) = (
            self.dir.join("stats"),
            self.dir.join(format!("stats-replaced-at-{:09}", sim.clock.step)),
        );
        if to.exists() {
            bail!(
                "--reset-statistics: {} exists (the statistics were already restarted at this step)",
                to.display()
            );
        }
        if from.exists() {
            std::fs::rename(&from, &to)
                .with_context(|| format!("cannot rename {} to {}", from.display(), to.display()))?;
        }
        self.statistics_written = 0;
        Ok(())
    }

    /// The statistics model's tables as `stats/NAME.csv` (each written to a
    /// temporary name, then renamed).
    fn write_statistics(&mut self, sim: &Simulation) -> Result<()> {
        let dir = self.dir.join("stats");
        std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
        for t in sim.statistics_tables()? {
            let cols = t.columns.len();
            if cols == 0 || t.values.len() % cols != 0 || t.name.is_empty() || t.name.contains(['/', '\\', '.']) {
                bail!(
                    "statistics: table '{}' is malformed ({} columns, {} values; names must be plain file stems)",
                    t.name,
                    cols,
                    t.values.len()
                );
            }
            let mut text = t.columns.iter().map(|c| c.as_str()).collect::<Vec<_>>().join(",");
            text.push('\n');
            for row in t.values.chunks(cols) {
                let line: Vec<String> = row.iter().map(|v| fmt_table(*v)).collect();
                text.push_str(&line.join(","));
                text.push('\n');
            }
            write_atomic(&dir.join(format!("{}.csv", t.name)), text.as_bytes())?;
        }
        self.statistics_written = sim.statistics_samples;
        self.tables_written_at = Some(std::time::Instant::now());
        Ok(())
    }

    /// Write the statistics tables if samples were taken since they were
    /// last written: at every checkpoint (so that a checkpoint's record
    /// of them does not depend on the wall clock) and when the run ends.
    pub fn flush_statistics(&mut self, sim: &Simulation) -> Result<()> {
        if sim.statistics_samples > self.statistics_written {
            self.write_statistics(sim)?;
        }
        Ok(())
    }

    /// Whether an output every `every` steps (0: the first alone) is due
    /// after `step`.
    pub fn due(every: u64, step: u64) -> bool {
        step == 0 || (every > 0 && step.is_multiple_of(every))
    }
}

/// Whether the outputs of `o` sample the state after `step` (a monitor
/// row or a snapshot): the steps a distributed run gathers its state at.
pub fn sampled_at(o: &crate::case::OutputSpec, step: u64) -> bool {
    [o.monitor_every, o.fields_every, o.particles_every]
        .into_iter()
        .any(|e| Outputs::due(e, step))
}

/// How a run ended, for its `summary.json`.
#[derive(Debug, Clone, Copy)]
pub struct RunEnd<'a> {
    /// The run's particles, over every rank.
    pub n_particles: usize,
    /// Wall time of the whole run.
    pub wall: Duration,
    /// Threads per process.
    pub threads: usize,
    /// "completed", "interrupted", or why it failed.
    pub status: &'a str,
}

impl Outputs {
    /// Write the final state's snapshots if the last step did not, and
    /// `summary.json`.
    pub fn finish(&mut self, sim: &Simulation, end: RunEnd<'_>) -> Result<()> {
        self.flush_statistics(sim)?;
        if self.last_row.first().map(|(_, v)| v.as_str()) != Some(sim.clock.step.to_string().as_str()) {
            self.monitor_row(sim)?;
        }
        let [fields, particles] = self.final_snapshots(sim);
        if fields {
            self.write_fields(sim)?;
        }
        if particles {
            self.write_particles(sim)?;
        }
        write_summary(self, sim, end)
    }

    fn snap_name(kind: &str, step: u64) -> String {
        format!("{kind}/{step:06}.h5")
    }

    /// The snapshot the ranks wrote at this step (`what` of [`Written`]).
    fn written_at<T>(&self, sim: &Simulation, what: Option<T>, kind: &str) -> Result<T> {
        what.filter(|_| self.written.step == sim.clock.step).ok_or_else(|| {
            anyhow!(
                "the {kind} snapshot of step {} was not written by the ranks (a defect of the runtime)",
                sim.clock.step
            )
        })
    }

    fn write_fields(&mut self, sim: &Simulation) -> Result<()> {
        let snap = match self.ranks_write {
            true => self.written_at(sim, self.written.fields.clone(), "field")?,
            false => fields_snapshot(&self.dir, sim, &RootFields::of(sim)?)?,
        };
        self.fields.push(snap);
        write_atomic(&self.dir.join("fields.xdmf"), fields_xdmf(sim, &self.fields).as_bytes())
    }

    fn write_particles(&mut self, sim: &Simulation) -> Result<()> {
        let (snap, total) = match self.ranks_write {
            true => self.written_at(sim, self.written.particles.clone(), "particle")?,
            false => (
                particles_snapshot(&self.dir, sim, sim.particles.len())?,
                sim.particles.len(),
            ),
        };
        self.particles.push(snap);
        write_atomic(
            &self.dir.join("particles.xdmf"),
            particles_xdmf(total, &self.particles).as_bytes(),
        )
    }
}

impl Sampler for Outputs {
    fn snapshots_written(&mut self, written: Written) {
        Outputs::snapshots_written(self, written);
    }

    fn sample(&mut self, sim: &Simulation) -> Result<()> {
        if Self::due(self.monitor_every, sim.clock.step) {
            self.monitor_row(sim)?;
        }
        if Self::due(self.fields_every, sim.clock.step) {
            self.write_fields(sim)?;
        }
        if Self::due(self.particles_every, sim.clock.step) {
            self.write_particles(sim)?;
        }
        // The tables hold every sample so far, so rewriting them after
        // each sample costs the run the square of the samples: they are
        // written at the first sample, then at most every
        // TABLES_SECONDS of wall time, at checkpoints and at the end.
        let due = self
            .tables_written_at
            .is_none_or(|t| t.elapsed().as_secs_f64() >= TABLES_SECONDS);
        if sim.statistics_samples > self.statistics_written && due {
            self.write_statistics(sim)?;
        }
        Ok(())
    }
}

/// The longest wall time the statistics tables on disk lag the samples
/// while a run goes on (a run that dies keeps its last checkpoint, which
/// holds every sample up to it).
const TABLES_SECONDS: f64 = 10.0;

/// The case as run: every section with defaults filled, the models'
/// resolved configurations, and `[derived]`.
pub fn case_toml(sim: &Simulation) -> Result<String> {
    let case = &sim.case;
    let spec = &case.spec;
    let mut t = toml::Table::new();
    t.insert("name".into(), case.name.clone().into());
    t.insert(
        "plugins".into(),
        toml::Value::Array(spec.plugins.iter().map(|p| p.clone().into()).collect()),
    );
    t.insert("scene".into(), val(&spec.scene)?);
    let mut mesh = toml::Table::new();
    mesh.insert(
        "cells".into(),
        toml::Value::Array(case.scene.mesh.cells.iter().map(|&c| (c as i64).into()).collect()),
    );
    t.insert("mesh".into(), mesh.into());
    t.insert("time".into(), val(&spec.time)?);
    t.insert("particles".into(), val(&spec.particles)?);
    t.insert("coupling".into(), val(&spec.coupling)?);
    t.insert("output".into(), val(&spec.output)?);
    for crate::sim::ModelConfig { section, model, config } in &sim.model_configs {
        let resolved: toml::Table = toml::from_str(config).map_err(|e| {
            anyhow!(
                "the {section} model's resolved configuration is not TOML: {}",
                e.message()
            )
        })?;
        let mut m = toml::Table::new();
        m.insert("model".into(), model.clone().into());
        m.extend(resolved);
        t.insert(section.clone(), m.into());
    }
    let mut derived = case.derived();
    if sim.clock.step == 0 {
        derived.insert("dt_initial".into(), sim.clock.dt.into());
        derived.insert("dt_source".into(), sim.clock.dt_source.clone().into());
    } else {
        // Written at a restart: the clock holds the last step's, not the
        // first's (which the run's first case.toml had).
        derived.insert("restarted_at_step".into(), (sim.clock.step as i64).into());
        derived.insert("dt_before_restart".into(), sim.clock.dt.into());
        derived.insert("dt_source_before_restart".into(), sim.clock.dt_source.clone().into());
    }
    t.insert("derived".into(), derived.into());
    let head = format!(
        "# The case as run by mesoflow {} from {}: every default filled in.\n# [derived] is written for reference and ignored on input.\n",
        env!("CARGO_PKG_VERSION"),
        case.file
    );
    Ok(head + &toml::to_string(&t)?)
}

fn val<T: serde::Serialize>(v: &T) -> Result<toml::Value> {
    Ok(toml::Value::try_from(v)?)
}

/// `summary.json` of `out`'s run of `sim` (`n_particles` over every rank).
fn write_summary(out: &Outputs, sim: &Simulation, end: RunEnd<'_>) -> Result<()> {
    let RunEnd {
        n_particles,
        wall,
        threads,
        status,
    } = end;
    let (dir, last_row, stationary_since) = (&out.dir, &out.last_row, out.stationarity.since);
    let steps = sim.clock.step.max(1) as f64;
    let total: f64 = sim.timers.total.iter().map(Duration::as_secs_f64).sum();
    let stages: serde_json::Map<String, serde_json::Value> = Stage::ALL
        .iter()
        .zip(sim.timers.total.iter())
        .map(|(s, d)| {
            (
                s.name().to_string(),
                serde_json::json!({
                    "total_s": d.as_secs_f64(),
                    "per_step_ms": 1e3 * d.as_secs_f64() / steps,
                    "share": if total > 0.0 { d.as_secs_f64() / total } else { 0.0 },
                }),
            )
        })
        .collect();
    let final_monitors: serde_json::Map<String, serde_json::Value> = last_row
        .iter()
        .map(|(k, v)| {
            let v = v.trim_matches('"');
            let jv = if let Ok(i) = v.parse::<i64>() {
                serde_json::Value::from(i)
            } else {
                v.parse::<f64>()
                    .ok()
                    .and_then(serde_json::Number::from_f64)
                    .map_or_else(|| serde_json::Value::String(v.to_string()), serde_json::Value::Number)
            };
            (k.clone(), jv)
        })
        .collect();
    let summary = serde_json::json!({
        "status": status,
        "case": sim.case.name,
        "case_file": sim.case.file,
        "mesoflow_version": env!("CARGO_PKG_VERSION"),
        "threads": threads,
        "steps": sim.clock.step,
        "time": sim.clock.time,
        "time_unit": sim.case.time_unit(),
        "n_particles": n_particles,
        "cells": sim.mesh.cells,
        "wall_time_s": wall.as_secs_f64(),
        "wall_per_step_ms": 1e3 * wall.as_secs_f64() / steps,
        "stepping_s": sim.timers.stepping.as_secs_f64(),
        "stepping_per_step_ms": 1e3 * sim.timers.stepping.as_secs_f64() / steps,
        "stationary": stationary_since.is_some(),
        "stationary_since": stationary_since,
        "stationarity_window": sim.case.spec.output.stationarity_window,
        "stationarity_tolerance": sim.case.spec.output.stationarity_tolerance,
        "neighbour_list_builds": sim.collider.as_ref().map(|c| c.builds),
        "neighbour_list_carries": sim.collider.as_ref().map(|c| c.carries),
        "neighbour_list_build_s": sim.collider.as_ref().map(|c| c.build_time.as_secs_f64()),
        // Rank 0's: the bytes its block models' exchanges (the filter's
        // transposes) sent to other ranks, over this process's steps (a
        // restarted run counts from its restart).
        "plugin_exchange_bytes": sim.plugin_traffic().map(|[halo, transposes]| serde_json::json!({
            "halo": halo,
            "transposes": transposes,
        })),
        // The same for the fluid on rank 0's block (its halo exchanges and
        // its transforms' transposes), when the gas runs on blocks.
        "fluid_exchange_bytes": sim.fluid_traffic().map(|[halo, transposes]| serde_json::json!({
            "halo": halo,
            "transposes": transposes,
        })),
        // Rank 0's gas on its block: how often its fields and its coupling
        // (αf, αp, the exchange source) were assembled whole, and how the particles took the fluid (from the block, or
        // from the assembled box when a stencil reached beyond the ghosts).
        "fluid_on_blocks": sim.fluid_block_counts().map(|c| serde_json::json!({
            "assemblies": c.assemblies,
            "coupling_assemblies": c.coupling_assemblies,
            "interpolations_on_block": c.on_block,
            "interpolations_whole": c.whole,
        })),
        "checkpoints": sim.timers.checkpoints,
        "checkpoint_s": sim.timers.checkpoint.as_secs_f64(),
        "stages": stages,
        "final": final_monitors,
    });
    write_atomic(
        &dir.join("summary.json"),
        serde_json::to_string_pretty(&summary)?.as_bytes(),
    )
}

#[cfg(test)]
mod tests {
    use super::fmt_table;

    #[test]
    fn table_values_read_back_to_the_same_bits() {
        for v in [
            0.0,
            -0.0,
            1.0,
            135.0,
            4.5186664e8,
            -3.0,
            1e15,
            2e15,
            0.1,
            5.00715e1,
            1e-300,
            f64::MAX,
        ] {
            let s = fmt_table(v);
            assert_eq!(s.parse::<f64>().unwrap().to_bits(), v.to_bits(), "{v} written as {s}");
        }
        assert_eq!(fmt_table(0.0), "0");
        assert_eq!(fmt_table(135.0), "135");
        assert_eq!(fmt_table(4.5186664e8), "451866640");
        assert_eq!(fmt_table(0.1), "1e-1");
    }
}
