//! Reading a finished run directory back: `monitor.csv`, `summary.json`,
//! `case.toml` (with its `[derived]` table), field and particle snapshots.

use std::path::{Path, PathBuf};

use anyhow::{anyhow, Context, Result};

use crate::report::{self, Table};

/// What a finished run left behind, read back from its directory.
pub(crate) struct RunData {
    pub(crate) dir: PathBuf,
    pub(crate) monitor: Table,
    pub(crate) summary: serde_json::Value,
    pub(crate) case: toml::Table,
}

impl RunData {
    pub(crate) fn read(dir: &Path) -> Result<RunData> {
        let monitor = Table::read(&dir.join("monitor.csv"))?;
        let s = dir.join("summary.json");
        let summary: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&s).with_context(|| format!("cannot read {}", s.display()))?)
                .with_context(|| format!("{}: not JSON", s.display()))?;
        let c = dir.join("case.toml");
        let case: toml::Table = std::fs::read_to_string(&c)
            .with_context(|| format!("cannot read {}", c.display()))?
            .parse()
            .with_context(|| format!("{}: not TOML", c.display()))?;
        Ok(RunData {
            dir: dir.to_path_buf(),
            monitor,
            summary,
            case,
        })
    }

    pub(crate) fn col(&self, name: &str) -> Result<Vec<f64>> {
        self.monitor
            .col(name)
            .ok_or_else(|| anyhow!("{}: no column '{name}'", self.dir.join("monitor.csv").display()))
    }

    pub(crate) fn derived(&self, key: &str) -> Result<&toml::Value> {
        self.case
            .get("derived")
            .and_then(|d| d.get(key))
            .ok_or_else(|| anyhow!("{}: no [derived] {key}", self.dir.join("case.toml").display()))
    }

    pub(crate) fn derived_f(&self, key: &str) -> Result<f64> {
        let v = self.derived(key)?;
        v.as_float()
            .or_else(|| v.as_integer().map(|i| i as f64))
            .ok_or_else(|| anyhow!("{}: [derived] {key} is not a number", self.dir.display()))
    }

    pub(crate) fn derived_vec(&self, key: &str) -> Result<Vec<f64>> {
        self.derived(key)?
            .as_array()
            .map(|a| {
                a.iter()
                    .filter_map(|x| x.as_float().or(x.as_integer().map(|i| i as f64)))
                    .collect()
            })
            .ok_or_else(|| anyhow!("{}: [derived] {key} is not an array", self.dir.display()))
    }

    pub(crate) fn summary_f(&self, path: &[&str]) -> Result<f64> {
        let mut v = &self.summary;
        for p in path {
            v = &v[*p];
        }
        v.as_f64().ok_or_else(|| {
            anyhow!(
                "{}: no number at {}",
                self.dir.join("summary.json").display(),
                path.join(".")
            )
        })
    }

    /// Simulated time in τp.
    pub(crate) fn tau_p_simulated(&self) -> Result<f64> {
        Ok(self.summary_f(&["time"])? / self.derived_f("tau_p")?)
    }

    /// The time and the velocities (by particle id) of the last particle
    /// snapshot (the highest step number).
    pub(crate) fn last_velocities(&self) -> Result<(f64, std::collections::BTreeMap<u64, [f64; 3]>)> {
        let dir = self.dir.join("particles");
        let f = std::fs::read_dir(&dir)
            .with_context(|| format!("{}: no particle snapshots", dir.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|e| e == "h5"))
            .filter_map(|p| {
                let step: u64 = p.file_stem()?.to_str()?.parse().ok()?;
                Some((step, p))
            })
            .max_by_key(|(step, _)| *step)
            .map(|(_, p)| p)
            .ok_or_else(|| anyhow!("{}: no particle snapshot", dir.display()))?;
        let f = &f;
        let h = hdf5::File::open(f).map_err(|e| anyhow!("{}: {e}", f.display()))?;
        let time = h
            .attr("time")
            .and_then(|a| a.read_scalar::<f64>())
            .map_err(|e| anyhow!("{}: time: {e}", f.display()))?;
        let read = |name: &str| h.dataset(name).map_err(|e| anyhow!("{}: {name}: {e}", f.display()));
        let ids = read("id")?
            .read_raw::<u64>()
            .map_err(|e| anyhow!("{}: id: {e}", f.display()))?;
        let v = read("velocity")?
            .read_raw::<f64>()
            .map_err(|e| anyhow!("{}: velocity: {e}", f.display()))?;
        if v.len() != 3 * ids.len() {
            return Err(anyhow!(
                "{}: {} velocities for {} ids",
                f.display(),
                v.len() / 3,
                ids.len()
            ));
        }
        Ok((
            time,
            ids.iter()
                .enumerate()
                .map(|(k, id)| (*id, [v[3 * k], v[3 * k + 1], v[3 * k + 2]]))
                .collect(),
        ))
    }

    pub(crate) fn last_field(&self, name: &str) -> Result<Vec<f64>> {
        let (_, h, f) =
            report::last_fields(&self.dir)?.ok_or_else(|| anyhow!("{}: no field snapshot", self.dir.display()))?;
        report::dataset(&h, &f, name)?.ok_or_else(|| anyhow!("{}: no dataset '{name}'", f.display()))
    }
}
