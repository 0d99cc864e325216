//! Checkpoints: the complete state of a run at a step boundary in one HDF5
//! file, from which `mesoflow run CASE --restart PATH` continues bit for
//! bit as if the run had not stopped.
//!
//! A checkpoint holds the particles (in their current order), the coupling
//! fields, the contact history, the fluid solver's and the statistics
//! model's own state (opaque bytes from their `save_state`), the step,
//! time and step-size state, the stage timers, and the outputs' state (the
//! snapshot lists, the stationarity detector, the monitor's length). It is
//! written to a temporary name and renamed, so a run killed at any moment
//! leaves the previous checkpoints intact; the oldest beyond
//! `[output] checkpoint_keep` are then removed.
//!
//! On reading, every dataset is checked against a CRC-32 over all of them
//! (a truncated or altered file is refused), and the file's format version,
//! the case's digest (its physics: everything but `[output]` and the end
//! of `[time]`, which a restart may change), and the particle count against
//! the case being restarted.

use std::borrow::Cow;
use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};

mod format3;

pub use format3::{
    r3, whole_part, write, Field, FluidPart, ParticleSource, RankPart, RankRead, COUPLING, PARTICLE_WORDS,
};

/// The checkpoint format this build writes and reads: 3, written by every
/// rank of a distributed run, each its part (`format3.rs`).
pub const FORMAT_VERSION: u32 = 3;

/// Formats 1 (before the time grid's epoch) and 2 (written whole, by one
/// process) are read too.
const FORMAT_READ: [u32; 3] = [1, 2, 3];

/// The `format` attribute of every checkpoint file.
const FORMAT_TAG: &str = "mesoflow-checkpoint";

/// The simulation's state at a step boundary.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SimState {
    /// Steps done.
    pub step: u64,
    /// Time.
    pub time: f64,
    /// Step size of the last step, its particle sub-step and sub-step count.
    pub dt: f64,
    /// Particle sub-step of the last step.
    pub dt_sub: f64,
    /// Sub-steps of the last step.
    pub n_sub: u64,
    /// Statistics samples taken.
    pub statistics_samples: u64,
    /// The binding limit at the last step.
    pub limit_dt: f64,
    /// What set it.
    pub limit_name: String,
    /// What chose Δt.
    pub dt_source: String,
    /// The last sub-step's displacement bound and largest speed, relative
    /// to the frame of the neighbour list's last build: list bookkeeping,
    /// rewritten at every sub-step before it is read (a restart, which
    /// builds a fresh list, never reads it). A run and its restart that last
    /// built their lists at different steps hold different values here
    /// and the same state otherwise.
    pub motion: [f64; 2],
    /// Where a fixed step's time grid starts: (n₀, t₀) (format 2; (0, 0)
    /// in format 1, which had no other).
    pub epoch: (u64, f64),
    /// Particles, in their current order.
    pub id: Vec<u64>,
    /// Positions.
    pub x: [Vec<f64>; 3],
    /// Velocities.
    pub u: [Vec<f64>; 3],
    /// Angular velocities.
    pub w: [Vec<f64>; 3],
    /// Diameters.
    pub d: Vec<f64>,
    /// Coupling: filtered αp, αf now and at the previous step.
    pub alpha_p: Vec<f64>,
    /// αf.
    pub alpha_f: Vec<f64>,
    /// αf of the previous step.
    pub alpha_f_prev: Vec<f64>,
    /// `fluid_response = "local"`: the gas's acceleration by everything but
    /// the particles over its last step, per component at its faces (empty
    /// otherwise, or before the first step).
    pub response_rate: [Vec<f64>; 3],
    /// Mean pressure gradient of the last fluid step.
    pub g_mean: [f64; 3],
    /// The αf guard's monitors.
    pub alpha_f_min_seen: f64,
    /// Cells guarded at the last step.
    pub guarded: u64,
    /// Steps in which the guard acted.
    pub guarded_steps: u64,
    /// Contact pairs (id_i, id_j), flattened, sorted.
    pub contacts: Vec<u64>,
    /// History values per contact.
    pub history_len: u64,
    /// Their history, `history_len` per pair.
    pub history: Vec<f64>,
    /// The fluid solver's state.
    pub fluid: abi_stable::std_types::RVec<u8>,
    /// The statistics model's state (empty: no model).
    pub statistics: abi_stable::std_types::RVec<u8>,
    /// The fluid's monitors of the last step.
    pub fluid_monitors: Vec<f64>,
    /// Stage timers in seconds: stepping, then each stage.
    pub timers: Vec<f64>,
}

/// A checkpoint read back: the simulation's state and the outputs' state.
#[derive(Debug, Clone)]
pub struct Checkpoint {
    /// Where it was read from.
    pub path: PathBuf,
    /// The simulation's state.
    pub sim: SimState,
    /// The outputs' state (JSON, see `Outputs::save_state`).
    pub outputs: Vec<u8>,
}

/// The case's digest: a CRC-32 of the case as run (`case.toml`) without
/// `[output]`, `[derived]` and the end of `[time]`.
pub fn case_digest(case_toml: &str) -> Result<u32> {
    digest_without(case_toml, &["end", "steps"])
}

/// The digest of a case as run without `[output]`, `[derived]` and the
/// given keys of `[time]`.
fn digest_without(case_toml: &str, time_keys: &[&str]) -> Result<u32> {
    let mut t: toml::Table = toml::from_str(case_toml).map_err(|e| anyhow!("case as run: {}", e.message()))?;
    t.remove("output");
    t.remove("derived");
    if let Some(time) = t.get_mut("time").and_then(|v| v.as_table_mut()) {
        for k in time_keys {
            time.remove(*k);
        }
    }
    Ok(crc32fast::hash(toml::to_string(&t)?.as_bytes()))
}

/// The digest a checkpoint of the run in `dir` carries, for a restart
/// that changes the step (`--new-time-step`): the run's case as run
/// (`dir/case.toml`), which may differ from `case_toml` in `[time]`'s `dt`
/// and `cfl` only, and must differ there.
pub fn digest_before_step_change(dir: &Path, case_toml: &str) -> Result<u32> {
    let path = dir.join("case.toml");
    let old = std::fs::read_to_string(&path)
        .with_context(|| format!("--new-time-step: cannot read the run's case {}", path.display()))?;
    let stepless = |text: &str| digest_without(text, &["end", "steps", "dt", "cfl"]);
    if stepless(&old).with_context(|| path.display().to_string())? != stepless(case_toml)? {
        bail!(
            "--new-time-step: the case differs from the run's ({}) beyond [time] dt and cfl; only the step (and [output], the end time) may change",
            path.display()
        );
    }
    let digest = case_digest(&old).with_context(|| path.display().to_string())?;
    if digest == case_digest(case_toml)? {
        bail!(
            "--new-time-step: the case's [time] dt and cfl are the run's ({}); restart without --new-time-step",
            path.display()
        );
    }
    Ok(digest)
}

/// The name of the checkpoint of `step` in the run directory `dir`.
pub fn file_name(dir: &Path, step: u64) -> PathBuf {
    dir.join("checkpoints").join(format!("{step:09}.h5"))
}

/// The checkpoints in a run directory's `checkpoints/`, oldest first.
pub fn list(dir: &Path) -> Vec<PathBuf> {
    let Ok(entries) = std::fs::read_dir(dir.join("checkpoints")) else {
        return Vec::new();
    };
    let mut v: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension().is_some_and(|e| e == "h5")
                && p.file_stem()
                    .is_some_and(|s| !s.is_empty() && s.to_string_lossy().bytes().all(|b| b.is_ascii_digit()))
        })
        .collect();
    v.sort();
    v
}

/// The checkpoint `path` names: the file itself, or the latest checkpoint
/// of a run directory.
pub fn resolve(path: &Path) -> Result<PathBuf> {
    if path.is_file() {
        return Ok(path.to_path_buf());
    }
    if path.is_dir() {
        return list(path).pop().ok_or_else(|| {
            anyhow!(
                "{}: no checkpoint in {}/checkpoints (set [output] checkpoint_every or checkpoint_seconds)",
                path.display(),
                path.display()
            )
        });
    }
    bail!("{}: no such checkpoint file or run directory", path.display())
}

/// Everything hashed, in one order: named byte blobs (as read back).
struct Blobs<'a>(Vec<(&'static str, Cow<'a, [u8]>)>);

fn f64_bytes(v: &[f64]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn u64_bytes(v: &[u64]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn f64s(b: &[u8]) -> Vec<f64> {
    b.chunks_exact(8)
        .map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8])))
        .collect()
}

fn u64s(b: &[u8]) -> Vec<u64> {
    b.chunks_exact(8)
        .map(|c| u64::from_le_bytes(c.try_into().unwrap_or([0; 8])))
        .collect()
}

/// Format 1 and 2's dataset names, in the order they are hashed (the
/// checksum is the CRC-32 of each one's name, its length as 8
/// little-endian bytes and its bytes without the stored trailing byte, in
/// this order).
pub const NAMES: [&str; 14] = [
    "scalars",
    "counters",
    "strings",
    "particles/id",
    "particles/x",
    "particles/u",
    "particles/w",
    "particles/d",
    "coupling",
    "contacts/pairs",
    "contacts/history",
    "fluid_state",
    "statistics_state",
    "outputs_state",
];

impl Blobs<'_> {
    fn checksum(&self) -> u32 {
        let mut h = crc32fast::Hasher::new();
        for (name, b) in &self.0 {
            h.update(name.as_bytes());
            h.update(&(b.len() as u64).to_le_bytes());
            h.update(b);
        }
        h.finalize()
    }

    fn get(&self, name: &str) -> &[u8] {
        self.0.iter().find(|(n, _)| *n == name).map_or(&[], |(_, b)| b.as_ref())
    }
}

fn h5(path: &Path) -> impl Fn(hdf5::Error) -> anyhow::Error + '_ {
    move |e| anyhow!("{}: {e}", path.display())
}

/// Keep the newest `keep` checkpoints of `dir`.
pub fn prune(dir: &Path, keep: usize) -> Result<()> {
    let all = list(dir);
    for old in &all[..all.len().saturating_sub(keep)] {
        std::fs::remove_file(old).with_context(|| format!("cannot remove old checkpoint {}", old.display()))?;
    }
    Ok(())
}

/// Read and verify a checkpoint; with `expect` = (case digest, particle
/// count), also that it belongs to that case. Every failure is one line
/// naming the file.
/// `path` opened as a checkpoint of a format this build reads, of the case
/// and particle count `expect` (if given): the file, its format and its
/// stored checksum.
fn open_checked(path: &Path, expect: Option<(u32, usize)>) -> Result<(hdf5::File, u32, u32)> {
    let p = path.display();
    let f = hdf5::File::open(path).map_err(|e| {
        anyhow!(
            "{p}: not a readable checkpoint ({})",
            e.to_string().lines().next().unwrap_or("HDF5 error")
        )
    })?;
    let attr_str = |name: &str| -> Option<String> {
        f.attr(name)
            .and_then(|a| a.read_scalar::<hdf5::types::VarLenUnicode>())
            .ok()
            .map(|s| s.as_str().to_string())
    };
    let attr_u32 = |name: &str| f.attr(name).and_then(|a| a.read_scalar::<u32>()).ok();
    let attr_u64 = |name: &str| f.attr(name).and_then(|a| a.read_scalar::<u64>()).ok();
    if attr_str("format").as_deref() != Some(FORMAT_TAG) {
        bail!("{p}: not a mesoflow checkpoint (no format = \"{FORMAT_TAG}\" attribute)");
    }
    let version = attr_str("mesoflow_version").unwrap_or_else(|| "?".into());
    let format = attr_u32("format_version");
    match format {
        Some(v) if FORMAT_READ.contains(&v) => {}
        Some(v) => bail!(
            "{p}: checkpoint format {v} (written by mesoflow {version}); this mesoflow ({}) reads formats 1 to {FORMAT_VERSION}",
            env!("CARGO_PKG_VERSION")
        ),
        None => bail!("{p}: checkpoint has no format_version"),
    }
    let name = attr_str("case_name").unwrap_or_else(|| "?".into());
    if let Some(case_digest) = expect.map(|e| e.0).filter(|d| attr_u32("case_digest") != Some(*d)) {
        bail!(
            "{p}: checkpoint of another case ('{name}', digest {:08x}; this case's is {case_digest:08x}): restart with the case it was written by (only [output] and the end time may change)",
            attr_u32("case_digest").unwrap_or(0)
        );
    }
    let want = attr_u32("checksum").ok_or_else(|| anyhow!("{p}: checkpoint has no checksum"))?;
    if let Some(n) = expect
        .map(|e| e.1)
        .filter(|&n| attr_u64("n_particles").is_some_and(|m| m != n as u64))
    {
        bail!(
            "{p}: checkpoint holds {} particles; the case has {n}",
            attr_u64("n_particles").unwrap_or(0)
        );
    }
    Ok((f, format.unwrap_or(FORMAT_VERSION), want))
}

/// Read and verify a checkpoint; with `expect` = (case digest, particle
/// count), also that it belongs to that case. Every failure is one line
/// naming the file.
pub fn read(path: &Path, expect: Option<(u32, usize)>) -> Result<Checkpoint> {
    let p = path.display();
    let (f, format, want) = open_checked(path, expect)?;
    let n_particles = expect.map(|e| e.1);
    if format == 3 {
        let (sim, outputs, _) = format3::read(&f, Some(want)).map_err(|e| anyhow!("{p}: {e}"))?;
        if let Some(n) = n_particles.filter(|n| *n != sim.id.len()) {
            bail!("{p}: checkpoint holds {} particles; the case has {n}", sim.id.len());
        }
        return Ok(Checkpoint {
            path: path.to_path_buf(),
            sim,
            outputs,
        });
    }
    let mut blobs = Blobs(Vec::new());
    for name in NAMES {
        let mut v = f
            .dataset(name)
            .and_then(|d| d.read_raw::<u8>())
            .map_err(|e| anyhow!("{p}: dataset {name}: {}", e.to_string().lines().next().unwrap_or("")))?;
        if v.pop().is_none() {
            bail!("{p}: dataset {name} is empty (truncated checkpoint)");
        }
        blobs.0.push((name, Cow::Owned(v)));
    }
    let got = blobs.checksum();
    if got != want {
        bail!("{p}: checksum mismatch (stored {want:08x}, computed {got:08x}): the checkpoint is corrupted");
    }
    let sim = decode(&blobs, format).map_err(|e| anyhow!("{p}: {e}"))?;
    if let Some(n) = n_particles.filter(|n| *n != sim.id.len()) {
        bail!("{p}: checkpoint holds {} particles; the case has {n}", sim.id.len());
    }
    Ok(Checkpoint {
        path: path.to_path_buf(),
        sim,
        outputs: blobs.get(NAMES[13]).to_vec(),
    })
}

/// A checkpoint as the ranks of a distributed run read it: whole (formats
/// 1 and 2), or each rank its part (format 3).
pub enum Restored {
    /// The whole state, on every rank.
    Whole(Checkpoint),
    /// This rank's part.
    Part(RankRead),
}

/// Read and verify a checkpoint of the case and particle count `expect` on
/// the ranks of `cart`, every rank together: each its part (format 3; with
/// `fluid_by_block`, also its block of the fluid's cell state), or the
/// whole on every rank (formats 1 and 2). Every rank gets the same verdict;
/// each failure is one line naming the file.
pub fn read_ranks(
    path: &Path,
    expect: (u32, usize),
    cart: &crate::parallel::Cart<'_>,
    fluid_by_block: bool,
) -> Result<Restored> {
    let p = path.display();
    let opened = open_checked(path, Some(expect));
    let failed = cart.all_gather(&[u64::from(opened.is_err())]).iter().any(|f| f[0] != 0);
    let (f, format, want) = opened?;
    if failed {
        bail!("{p}: another rank could not open it");
    }
    if format != 3 {
        drop(f);
        return read(path, Some(expect)).map(Restored::Whole);
    }
    let (part, _) = format3::read_rank(&f, Some(want), Some(cart), fluid_by_block).map_err(|e| anyhow!("{p}: {e}"))?;
    Ok(Restored::Part(part))
}

/// The checksum a format-3 checkpoint's datasets give (the one its
/// `checksum` attribute must hold; see `format3.rs` for how it is formed).
pub fn checksum_of(path: &Path) -> Result<u32> {
    let f = hdf5::File::open(path).map_err(h5(path))?;
    let (_, _, sum) = format3::read(&f, None).map_err(|e| anyhow!("{}: {e}", path.display()))?;
    Ok(sum)
}

/// The state from its (checksum-verified) blobs (formats 1 and 2).
fn decode(b: &Blobs, format: u32) -> Result<SimState> {
    let counters = u64s(b.get("counters"));
    if counters.len() < 9 {
        bail!("counters: {} values, expected at least 9", counters.len());
    }
    let (n, ncell, nmon) = (counters[6] as usize, counters[7] as usize, counters[8] as usize);
    let scalars = f64s(b.get("scalars"));
    // Format 2 has the epoch after the 10 scalars of format 1.
    let fixed = if format >= 2 { 12 } else { 10 };
    if scalars.len() != fixed + nmon {
        bail!("scalars: {} values, expected {}", scalars.len(), fixed + nmon);
    }
    let strings: Vec<String> = serde_json::from_slice(b.get("strings")).map_err(|e| anyhow!("strings: {e}"))?;
    if strings.len() != 2 {
        bail!("strings: {} values, expected 2", strings.len());
    }
    let split3 = |name: &str| -> Result<[Vec<f64>; 3]> {
        let v = f64s(b.get(name));
        if v.len() != 3 * n {
            bail!("{name}: {} values for {n} particles", v.len());
        }
        Ok([v[..n].to_vec(), v[n..2 * n].to_vec(), v[2 * n..].to_vec()])
    };
    let id = u64s(b.get("particles/id"));
    let d = f64s(b.get("particles/d"));
    if id.len() != n || d.len() != n {
        bail!(
            "particles: {} ids and {} diameters for {n} particles",
            id.len(),
            d.len()
        );
    }
    // Each of 0..n once: a snapshot's row is its particle's id.
    let mut seen = vec![false; n];
    for &i in &id {
        match seen.get_mut(i as usize) {
            Some(s) if !*s => *s = true,
            _ => {
                bail!("particles: id {i} is beyond the {n} particles or held twice (the ids are 0 to n - 1, each once)")
            }
        }
    }
    // αp, αf, αf of the step before, and the fluid response's rate (3
    // more fields) when the case has one.
    let coupling = f64s(b.get("coupling"));
    if coupling.len() != 3 * ncell && coupling.len() != 6 * ncell {
        bail!("coupling: {} values for {ncell} cells", coupling.len());
    }
    let response_rate: [Vec<f64>; 3] = if coupling.len() == 6 * ncell {
        [3, 4, 5].map(|k| coupling[k * ncell..(k + 1) * ncell].to_vec())
    } else {
        Default::default()
    };
    let contacts = u64s(b.get("contacts/pairs"));
    let history = f64s(b.get("contacts/history"));
    let h = counters[5] as usize;
    if !contacts.len().is_multiple_of(2) || history.len() != contacts.len() / 2 * h {
        bail!(
            "contacts: {} ids and {} history values ({h} per contact)",
            contacts.len(),
            history.len()
        );
    }
    Ok(SimState {
        x: split3("particles/x")?,
        u: split3("particles/u")?,
        w: split3("particles/w")?,
        id,
        d,
        alpha_p: coupling[..ncell].to_vec(),
        alpha_f: coupling[ncell..2 * ncell].to_vec(),
        alpha_f_prev: coupling[2 * ncell..3 * ncell].to_vec(),
        response_rate,
        contacts,
        history,
        fluid: b.get("fluid_state").to_vec().into(),
        statistics: b.get("statistics_state").to_vec().into(),
        ..scalar_state(&counters, &scalars, &strings, fixed, 9)
    })
}

/// The scalar part of a state from its counters, scalars (`fixed` before
/// the fluid's monitors; the epoch at 10 and 11 when `fixed` is 12) and
/// strings, the timers from counter `timers` on (the arrays empty).
fn scalar_state(counters: &[u64], scalars: &[f64], strings: &[String], fixed: usize, timers: usize) -> SimState {
    SimState {
        step: counters[0],
        n_sub: counters[1],
        statistics_samples: counters[2],
        guarded: counters[3],
        guarded_steps: counters[4],
        history_len: counters[5],
        timers: counters[timers..].iter().map(|&t| f64::from_bits(t)).collect(),
        time: scalars[0],
        dt: scalars[1],
        dt_sub: scalars[2],
        limit_dt: scalars[3],
        motion: [scalars[4], scalars[5]],
        g_mean: [scalars[6], scalars[7], scalars[8]],
        alpha_f_min_seen: scalars[9],
        epoch: match fixed >= 12 {
            true => (scalars[10] as u64, scalars[11]),
            false => (0, 0.0),
        },
        fluid_monitors: scalars[fixed..].to_vec(),
        limit_name: strings[0].clone(),
        dt_source: strings[1].clone(),
        ..Default::default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn state() -> SimState {
        SimState {
            step: 42,
            time: 0.125,
            dt: 1e-3,
            dt_sub: 5e-4,
            n_sub: 2,
            statistics_samples: 3,
            limit_dt: 2e-3,
            limit_name: "cfl".into(),
            dt_source: "cfl x fluid".into(),
            motion: [0.1, 0.2],
            epoch: (40, 0.1225),
            id: vec![2, 0, 1],
            x: [vec![0.1, 0.2, 0.3], vec![1.0, 2.0, 3.0], vec![-1.0, -2.0, -3.0]],
            u: [vec![1.5; 3], vec![2.5; 3], vec![3.5; 3]],
            w: [vec![0.0; 3], vec![0.0; 3], vec![f64::MIN_POSITIVE; 3]],
            d: vec![0.01; 3],
            alpha_p: vec![0.1, 0.2],
            alpha_f: vec![0.9, 0.8],
            alpha_f_prev: vec![0.95, 0.85],
            response_rate: [vec![0.5, -0.5], vec![1e-3, 2e-3], vec![7.0, 8.0]],
            g_mean: [1.0, 2.0, 3.0],
            alpha_f_min_seen: 0.8,
            guarded: 0,
            guarded_steps: 1,
            contacts: vec![1, 2],
            history_len: 3,
            history: vec![1e-9, 2e-9, 3e-9],
            fluid: vec![1, 2, 3].into(),
            statistics: vec![].into(),
            fluid_monitors: vec![0.5, f64::NAN],
            timers: vec![1.0, 2.0],
        }
    }

    #[test]
    fn a_checkpoint_reads_back_what_was_written_and_refuses_damage() {
        let dir = tempfile_dir();
        let path = dir.join("checkpoints/000000042.h5");
        let s = state();
        write(
            &path,
            &s,
            whole_part(&s, [2, 1, 1], FluidPart::Bytes(s.fluid.clone())),
            b"{}",
            7,
            "c",
        )
        .unwrap();
        let r = read(&path, Some((7, 3))).unwrap();
        assert_eq!(checksum_of(&path).unwrap(), stored_checksum(&path));
        // Bitwise (NaN monitors included).
        let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&r.sim.fluid_monitors), bits(&s.fluid_monitors));
        let mut a = r.sim.clone();
        let mut b = s.clone();
        a.fluid_monitors.clear();
        b.fluid_monitors.clear();
        assert_eq!(a, b);
        assert_eq!(r.outputs, b"{}");
        // Another case, another particle count.
        assert!(read(&path, Some((8, 3)))
            .unwrap_err()
            .to_string()
            .contains("another case"));
        assert!(read(&path, Some((7, 4)))
            .unwrap_err()
            .to_string()
            .contains("3 particles"));
        // One flipped byte in the middle of the file: refused, one line.
        let mut bytes = std::fs::read(&path).unwrap();
        let bad = dir.join("bad.h5");
        let len = bytes.len();
        for k in (len / 2..len).step_by(97) {
            bytes[k] ^= 0x55;
        }
        std::fs::write(&bad, &bytes).unwrap();
        let e = read(&bad, Some((7, 3))).unwrap_err().to_string();
        assert_eq!(e.lines().count(), 1, "{e}");
        // Truncated.
        std::fs::write(&bad, &std::fs::read(&path).unwrap()[..len / 3]).unwrap();
        let e = read(&bad, Some((7, 3))).unwrap_err().to_string();
        assert_eq!(e.lines().count(), 1, "{e}");
        assert_eq!(resolve(&dir).unwrap(), path);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    fn stored_checksum(path: &Path) -> u32 {
        hdf5::File::open(path)
            .and_then(|f| f.attr("checksum"))
            .and_then(|a| a.read_scalar::<u32>())
            .unwrap()
    }

    #[test]
    fn a_fluid_cell_state_is_written_as_mesh_fields_and_read_back_as_its_bytes() {
        let dir = tempfile_dir();
        let path = dir.join("checkpoints/000000042.h5");
        let mut s = state();
        let arrays = [vec![1.5, -2.5], vec![f64::MAX, f64::MIN_POSITIVE]];
        let views: Vec<&[f64]> = arrays.iter().map(|a| a.as_slice()).collect();
        s.fluid = mesoflow_abi::encode_cells(b"head", &views).into();
        let fluid = FluidPart::Cells {
            state: s.fluid.clone(),
            whole: true,
        };
        write(&path, &s, whole_part(&s, [2, 1, 1], fluid), b"{}", 7, "c").unwrap();
        let f = hdf5::File::open(&path).unwrap();
        let a1 = f.dataset("fluid/cells/1").unwrap();
        assert_eq!(a1.shape(), vec![1, 1, 2]);
        assert_eq!(a1.read_raw::<f64>().unwrap(), vec![f64::MAX, f64::MIN_POSITIVE]);
        drop(f);
        let r = read(&path, Some((7, 3))).unwrap();
        assert_eq!(r.sim.fluid, s.fluid);
        assert_eq!(r.sim.id, s.id);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    fn tempfile_dir() -> PathBuf {
        let d = std::env::temp_dir().join(format!(
            "mesoflow-ckpt-{}-{:?}",
            std::process::id(),
            std::thread::current().id()
        ));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }
}
