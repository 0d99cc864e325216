//! Case files: strict TOML, resolved to physical quantities.
//!
//! Every key is documented in `cases/README.md`. Unknown keys, wrong
//! types, missing keys and out-of-range values are errors of the form
//! `cases/x.toml:12:3: scene.reynolds: must be > 0 (got -1)`.
//!
//! A scene is given either **dimensionless** — ρp/ρf, Re = τp g dp/ν,
//! ⟨αp⟩ and the domain in units of L = τp² g, with τp = g = ρf = 1 — or in
//! **SI** units. Either way the resolved values are recorded in the run
//! directory's `case.toml` under `[derived]`.
//!
//! From τp = ρp dp²/(18 ρf ν) and Re = τp g dp/ν follows
//! L/dp = τp² g/dp = (ρp/ρf) Re/18 (55.6 for the paper's ρp/ρf = 1000,
//! Re = 1).

use std::f64::consts::PI;
use std::fmt;
use std::path::{Path, PathBuf};

use mesoflow_abi::{MeshV1, SceneV1};

use crate::spans::{line_col, locate, path_at, Part};

mod spec;
pub use spec::*;

/// A model selection: `[section] model = "name"` plus its own keys.
#[derive(Debug, Clone)]
pub struct ModelTable {
    /// The case-file section (`"drag"`).
    pub section: String,
    /// The selected model name.
    pub model: String,
    /// The remaining keys as TOML text, one per line (what the plugin parses).
    pub config_text: String,
}

/// How long to run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum End {
    /// Until this time.
    Time(f64),
    /// This many steps.
    Steps(u64),
}

/// A resolved case.
#[derive(Debug, Clone)]
pub struct Case {
    /// The case file as named by the user.
    pub file: String,
    /// Its directory (plugin paths are relative to it).
    pub dir: PathBuf,
    /// Its source text.
    pub src: String,
    /// The case as written, with defaults filled in.
    pub spec: CaseSpec,
    /// Case name.
    pub name: String,
    /// The resolved physical scene (case units).
    pub scene: SceneV1,
    /// |g|.
    pub g: f64,
    /// Normalised gravity direction (zero if gravity is off).
    pub gravity_direction: [f64; 3],
    /// L = τp² g.
    pub length_scale: f64,
    /// Fixed Δt, if given.
    pub dt: Option<f64>,
    /// When to stop.
    pub end: End,
    /// The fluid model.
    pub fluid: ModelTable,
    /// The drag model, if any.
    pub drag: Option<ModelTable>,
    /// The filter model, if any.
    pub filter: Option<ModelTable>,
    /// The statistics model, if any.
    pub statistics: Option<ModelTable>,
    /// The collision model, if any.
    pub collisions: Option<ModelTable>,
    /// The resolved body-force mode.
    pub body_force: BodyForce,
}

impl Case {
    /// Read and resolve a case file.
    pub fn from_file(path: &Path) -> Result<Case, CaseError> {
        let file = path.display().to_string();
        let src =
            std::fs::read_to_string(path).map_err(|e| CaseError(format!("{file}: cannot read case file: {e}")))?;
        let dir = path.parent().map(Path::to_path_buf).unwrap_or_default();
        let stem = path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "case".into());
        Case::from_source(&file, &dir, &stem, &src)
    }

    /// Resolve a case from its source text; `file` labels errors.
    pub fn from_source(file: &str, dir: &Path, stem: &str, src: &str) -> Result<Case, CaseError> {
        let spec: CaseSpec = toml::from_str(src).map_err(|e| {
            let (l, c) = e.span().map_or((1, 1), |s| line_col(src, s.start));
            // Name the key whose value is refused, as the checks after
            // parsing do.
            let key = e
                .span()
                .and_then(|s| path_at(src, s))
                .map_or(String::new(), |k| format!("{k}: "));
            CaseError(format!("{file}:{l}:{c}: {key}{}", e.message().trim()))
        })?;
        Resolver { file, src }.resolve(spec, dir, stem)
    }

    /// `file:line:col` of the value (or key) at `path`.
    pub fn locate(&self, path: &[&str], part: Part) -> String {
        locate(&self.file, &self.src, path, part)
    }

    /// The periodic box and the block of it this process holds: with one
    /// process, the whole box (a distributed run will give each process
    /// its block).
    pub fn domain(&self) -> mesoflow_abi::DomainV1 {
        mesoflow_abi::DomainV1::whole(&self.scene.mesh)
    }

    /// Time unit name for outputs.
    pub fn time_unit(&self) -> &'static str {
        match self.spec.scene.units {
            Units::Dimensionless => "tau_p",
            Units::Si => "s",
        }
    }

    /// Length unit name for outputs.
    pub fn length_unit(&self) -> &'static str {
        match self.spec.scene.units {
            Units::Dimensionless => "tau_p^2 g",
            Units::Si => "m",
        }
    }

    /// Mass loading φ = ρp⟨αp⟩/(ρf⟨αf⟩).
    pub fn mass_loading(&self) -> f64 {
        let s = &self.scene;
        s.rho_p * s.volume_fraction / (s.rho_f * (1.0 - s.volume_fraction))
    }

    /// Particle volume πdp³/6.
    pub fn particle_volume(&self) -> f64 {
        PI * self.scene.d_p.powi(3) / 6.0
    }

    /// The `[derived]` table of the run directory's `case.toml`.
    pub fn derived(&self) -> toml::Table {
        let s = &self.scene;
        let mut t = toml::Table::new();
        let mut put = |k: &str, v: toml::Value| {
            t.insert(k.to_string(), v);
        };
        put("units", self.time_unit_note().into());
        put("time_unit", self.time_unit().into());
        put("length_unit", self.length_unit().into());
        put("tau_p", s.tau_p.into());
        put("d_p", s.d_p.into());
        put("g", self.g.into());
        put(
            "gravity_direction",
            toml::Value::Array(self.gravity_direction.iter().map(|&v| v.into()).collect()),
        );
        put("rho_p", s.rho_p.into());
        put("rho_f", s.rho_f.into());
        put("nu", s.nu.into());
        put("L", self.length_scale.into());
        put("volume_fraction", s.volume_fraction.into());
        put("n_particles", (s.n_particles as i64).into());
        put("mass_loading", self.mass_loading().into());
        put("density_ratio", (s.rho_p / s.rho_f).into());
        put("reynolds", (s.tau_p * self.g * s.d_p / s.nu).into());
        put("L_over_d_p", (self.length_scale / s.d_p).into());
        put(
            "cells",
            toml::Value::Array(s.mesh.cells.iter().map(|&c| (c as i64).into()).collect()),
        );
        put(
            "dx",
            toml::Value::Array(s.mesh.spacing.iter().map(|&v| v.into()).collect()),
        );
        put(
            "dx_over_d_p",
            toml::Value::Array(s.mesh.spacing.iter().map(|&v| (v / s.d_p).into()).collect()),
        );
        put(
            "domain",
            toml::Value::Array(s.mesh.lengths().iter().map(|&v| v.into()).collect()),
        );
        put("terminal_velocity", (s.tau_p * self.g).into());
        t
    }

    fn time_unit_note(&self) -> &'static str {
        match self.spec.scene.units {
            Units::Dimensionless => "dimensionless: tau_p = g = rho_f = 1",
            Units::Si => "SI",
        }
    }
}

struct Resolver<'a> {
    file: &'a str,
    src: &'a str,
}

impl Resolver<'_> {
    fn err(&self, path: &[&str], part: Part, msg: impl fmt::Display) -> CaseError {
        CaseError(format!(
            "{}: {}: {msg}",
            locate(self.file, self.src, path, part),
            path.join(".")
        ))
    }

    fn positive(&self, path: &[&str], v: f64) -> Result<f64, CaseError> {
        if v.is_finite() && v > 0.0 {
            Ok(v)
        } else {
            Err(self.err(path, Part::Value, format!("must be a finite number > 0 (got {v})")))
        }
    }

    fn require(&self, path: &[&str], v: Option<f64>, why: &str) -> Result<f64, CaseError> {
        match v {
            Some(v) => self.positive(path, v),
            None => Err(self.err(
                &path[..path.len() - 1],
                Part::Key,
                format!("missing key `{}` ({why})", path[path.len() - 1]),
            )),
        }
    }

    fn forbid(&self, path: &[&str], present: bool, why: &str) -> Result<(), CaseError> {
        if present {
            Err(self.err(path, Part::Key, why))
        } else {
            Ok(())
        }
    }

    fn model_table(&self, section: &str, table: &toml::Table) -> Result<ModelTable, CaseError> {
        let model = match table.get("model") {
            Some(toml::Value::String(s)) => s.clone(),
            Some(_) => return Err(self.err(&[section, "model"], Part::Value, "must be a string naming a model")),
            None => {
                return Err(self.err(
                    &[section],
                    Part::Key,
                    "missing key `model` (the name of the model to use)",
                ))
            }
        };
        let mut rest = table.clone();
        rest.remove("model");
        let config_text = toml::to_string(&rest).map_err(|e| self.err(&[section], Part::Key, e))?;
        Ok(ModelTable {
            section: section.to_string(),
            model,
            config_text,
        })
    }

    fn resolve(&self, spec: CaseSpec, dir: &Path, stem: &str) -> Result<Case, CaseError> {
        let sc = &spec.scene;
        let si_keys = [
            ("rho_p", sc.rho_p.is_some()),
            ("rho_f", sc.rho_f.is_some()),
            ("d_p", sc.d_p.is_some()),
            ("nu", sc.nu.is_some()),
            ("g", sc.g.is_some()),
        ];
        let (rho_p, rho_f, d_p, nu, g, length_scale) = match sc.units {
            Units::Dimensionless => {
                for (k, present) in si_keys {
                    self.forbid(
                        &["scene", k],
                        present,
                        "is an SI key; with units = \"dimensionless\" give density_ratio and reynolds",
                    )?;
                }
                let ratio = self.require(&["scene", "density_ratio"], sc.density_ratio, "rho_p/rho_f")?;
                let re = self.require(&["scene", "reynolds"], sc.reynolds, "Re = tau_p g d_p / nu")?;
                // τp = g = ρf = 1, so L = 1 and L/dp = (ρp/ρf) Re/18.
                let d_p = 18.0 / (ratio * re);
                (ratio, 1.0, d_p, d_p / re, 1.0, 1.0)
            }
            Units::Si => {
                self.forbid(
                    &["scene", "density_ratio"],
                    sc.density_ratio.is_some(),
                    "is a dimensionless key; with units = \"si\" give rho_p, rho_f, d_p, nu and g",
                )?;
                self.forbid(
                    &["scene", "reynolds"],
                    sc.reynolds.is_some(),
                    "is a dimensionless key; with units = \"si\" give rho_p, rho_f, d_p, nu and g",
                )?;
                let rho_p = self.require(&["scene", "rho_p"], sc.rho_p, "particle density, kg/m^3")?;
                let rho_f = self.require(&["scene", "rho_f"], sc.rho_f, "fluid density, kg/m^3")?;
                let d_p = self.require(&["scene", "d_p"], sc.d_p, "particle diameter, m")?;
                let nu = self.require(&["scene", "nu"], sc.nu, "kinematic viscosity, m^2/s")?;
                let g = match sc.g {
                    Some(g) if g.is_finite() && g >= 0.0 => g,
                    Some(g) => {
                        return Err(self.err(
                            &["scene", "g"],
                            Part::Value,
                            format!("must be finite and >= 0 (got {g})"),
                        ))
                    }
                    None => return Err(self.err(&["scene"], Part::Key, "missing key `g` (gravity magnitude, m/s^2)")),
                };
                let tau_p = rho_p * d_p * d_p / (18.0 * rho_f * nu);
                (rho_p, rho_f, d_p, nu, g, tau_p * tau_p * g)
            }
        };
        let tau_p = rho_p * d_p * d_p / (18.0 * rho_f * nu);

        let mut lengths = [0.0; 3];
        for c in 0..3 {
            let v = sc.domain[c];
            if !(v.is_finite() && v > 0.0) {
                return Err(self.err(
                    &["scene", "domain"],
                    Part::Value,
                    format!("every length must be > 0 (got {v})"),
                ));
            }
            lengths[c] = v * match sc.units {
                Units::Dimensionless => length_scale,
                Units::Si => 1.0,
            };
        }
        let gd = sc.gravity_direction;
        if gd.iter().any(|v| !v.is_finite()) {
            return Err(self.err(
                &["scene", "gravity_direction"],
                Part::Value,
                "components must be finite",
            ));
        }
        // Scale by the largest component first: no under- or overflow.
        let big = gd.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let gravity_direction = if big > 0.0 {
            let s = gd.map(|v| v / big);
            let norm = (s[0] * s[0] + s[1] * s[1] + s[2] * s[2]).sqrt();
            s.map(|v| v / norm)
        } else {
            [0.0; 3]
        };

        // Mesh.
        let m = &spec.mesh;
        let cells = match (m.cells, m.dx_over_dp) {
            (Some(_), Some(_)) => {
                return Err(self.err(
                    &["mesh", "dx_over_dp"],
                    Part::Key,
                    "give either `cells` or `dx_over_dp`, not both",
                ))
            }
            (None, None) => return Err(self.err(&["mesh"], Part::Key, "missing key: give `cells` or `dx_over_dp`")),
            (Some(c), None) => {
                if c.contains(&0) {
                    return Err(self.err(&["mesh", "cells"], Part::Value, "every count must be >= 1"));
                }
                c.map(|v| v as usize)
            }
            (None, Some(r)) => {
                let r = self.positive(&["mesh", "dx_over_dp"], r)?;
                lengths.map(|l| ((l / (r * d_p)).round() as usize).max(1))
            }
        };
        // Indices are u32 in the sort and the pair lists.
        let n_cells = cells.iter().try_fold(1usize, |a, &c| a.checked_mul(c));
        if n_cells.is_none_or(|n| n > u32::MAX as usize) {
            return Err(self.err(
                &["mesh"],
                Part::Key,
                format!(
                    "{} x {} x {} cells is more than one block can hold (2^32)",
                    cells[0], cells[1], cells[2]
                ),
            ));
        }
        let mesh = MeshV1 {
            cells,
            spacing: [0, 1, 2].map(|c| lengths[c] / cells[c] as f64),
            origin: [0.0; 3],
        };
        let volume = lengths[0] * lengths[1] * lengths[2];
        let vp = PI * d_p.powi(3) / 6.0;

        // Particle count.
        let n_particles = match (sc.volume_fraction, sc.n_particles) {
            (Some(_), Some(_)) => {
                return Err(self.err(
                    &["scene", "n_particles"],
                    Part::Key,
                    "give either `volume_fraction` or `n_particles`, not both",
                ))
            }
            (None, None) => {
                return Err(self.err(
                    &["scene"],
                    Part::Key,
                    "missing key: give `volume_fraction` or `n_particles`",
                ))
            }
            (Some(a), None) => {
                if !(a.is_finite() && a > 0.0 && a < 1.0) {
                    return Err(self.err(
                        &["scene", "volume_fraction"],
                        Part::Value,
                        format!("must be in (0, 1) (got {a})"),
                    ));
                }
                let n = (a * volume / vp).round();
                if n < 1.0 {
                    return Err(self.err(
                        &["scene", "volume_fraction"],
                        Part::Value,
                        format!("gives {n} particles in this domain; use a larger domain or volume fraction"),
                    ));
                }
                n as usize
            }
            (None, Some(n)) => n as usize,
        };
        if n_particles > u32::MAX as usize {
            return Err(self.err(
                &["scene"],
                Part::Key,
                format!("{n_particles} particles are more than one block can hold (2^32)"),
            ));
        }
        let volume_fraction = n_particles as f64 * vp / volume;
        if volume_fraction >= 1.0 {
            return Err(self.err(
                &["scene", "n_particles"],
                Part::Value,
                format!("{n_particles} particles fill {volume_fraction:.3} of the domain (must be < 1)"),
            ));
        }

        // Time.
        let t = &spec.time;
        let dt = match t.dt {
            Some(dt) => Some(self.positive(&["time", "dt"], dt)?),
            None => None,
        };
        if !(t.cfl.is_finite() && t.cfl > 0.0 && t.cfl <= 1.0) {
            return Err(self.err(
                &["time", "cfl"],
                Part::Value,
                format!("must be in (0, 1] (got {})", t.cfl),
            ));
        }
        let end = match (t.end, t.steps) {
            (Some(_), Some(_)) => {
                return Err(self.err(&["time", "steps"], Part::Key, "give either `end` or `steps`, not both"))
            }
            (None, None) => return Err(self.err(&["time"], Part::Key, "missing key: give `end` or `steps`")),
            (Some(e), None) => End::Time(self.positive(&["time", "end"], e)?),
            (None, Some(s)) => End::Steps(s),
        };

        // Particles and outputs.
        let p = &spec.particles;
        match (p.arrangement, &p.file) {
            (Arrangement::File, None) => {
                return Err(self.err(&["particles"], Part::Key, "missing key `file` (arrangement = \"file\")"))
            }
            (Arrangement::Random | Arrangement::Lattice, Some(_)) => {
                return Err(self.err(
                    &["particles", "file"],
                    Part::Key,
                    "applies only to arrangement = \"file\"",
                ))
            }
            _ => {}
        }
        if p.velocity.iter().any(|v| !v.is_finite()) {
            return Err(self.err(&["particles", "velocity"], Part::Value, "components must be finite"));
        }
        if !(p.fluctuation.is_finite() && p.fluctuation >= 0.0) {
            return Err(self.err(
                &["particles", "fluctuation"],
                Part::Value,
                format!("must be >= 0 (got {})", p.fluctuation),
            ));
        }
        if let Some(v) = p.neighbour_skin {
            if !(v.is_finite() && v > 0.0) {
                return Err(self.err(
                    &["particles", "neighbour_skin"],
                    Part::Value,
                    format!("must be > 0 diameters (got {v})"),
                ));
            }
        }
        if let Some(v) = p.neighbour_speed_skin {
            if !(v.is_finite() && v >= 3.0) {
                return Err(self.err(
                    &["particles", "neighbour_speed_skin"],
                    Part::Value,
                    format!("must be >= 3 (the pair search reaches 2 x speed x dt; got {v})"),
                ));
            }
        }
        let o = &spec.output;
        if o.monitor_every == 0 {
            return Err(self.err(&["output", "monitor_every"], Part::Value, "must be >= 1"));
        }
        if !(o.progress_seconds.is_finite() && o.progress_seconds > 0.0) {
            return Err(self.err(&["output", "progress_seconds"], Part::Value, "must be > 0"));
        }
        if !(o.stationarity_window.is_finite() && o.stationarity_window > 0.0) {
            return Err(self.err(
                &["output", "stationarity_window"],
                Part::Value,
                "must be a finite number > 0",
            ));
        }
        if !(o.stationarity_tolerance.is_finite() && o.stationarity_tolerance > 0.0) {
            return Err(self.err(
                &["output", "stationarity_tolerance"],
                Part::Value,
                "must be a finite number > 0",
            ));
        }
        if o.statistics_every == 0 {
            return Err(self.err(&["output", "statistics_every"], Part::Value, "must be >= 1"));
        }
        if !(o.checkpoint_seconds.is_finite() && o.checkpoint_seconds >= 0.0) {
            return Err(self.err(
                &["output", "checkpoint_seconds"],
                Part::Value,
                "must be a finite number >= 0 (0: off)",
            ));
        }
        if o.checkpoint_keep == 0 {
            return Err(self.err(&["output", "checkpoint_keep"], Part::Value, "must be >= 1"));
        }
        if !(o.statistics_start.is_finite() && o.statistics_start >= 0.0) {
            return Err(self.err(
                &["output", "statistics_start"],
                Part::Value,
                "must be a finite number >= 0",
            ));
        }
        let name = spec.name.clone().unwrap_or_else(|| stem.to_string());
        if name.is_empty() || name == "." || name == ".." || name.contains(['/', '\\']) {
            return Err(self.err(
                &["name"],
                Part::Value,
                "must be non-empty and contain no path separators",
            ));
        }
        let fluid = self.model_table("fluid", &spec.fluid)?;
        let drag = spec.drag.as_ref().map(|t| self.model_table("drag", t)).transpose()?;
        let filter = spec
            .filter
            .as_ref()
            .map(|t| self.model_table("filter", t))
            .transpose()?;
        let statistics = spec
            .statistics
            .as_ref()
            .map(|t| self.model_table("statistics", t))
            .transpose()?;
        let collisions = spec
            .collisions
            .as_ref()
            .map(|t| self.model_table("collisions", t))
            .transpose()?;
        if collisions.is_some() {
            if let Some(c) = (0..3).find(|&c| lengths[c] < 3.0 * d_p) {
                return Err(self.err(
                    &["scene", "domain"],
                    Part::Value,
                    format!("side {c} is shorter than 3 particle diameters: periodic images would collide twice"),
                ));
            }
        }
        let cp = &spec.coupling;
        let body_force = match (cp.mode, cp.body_force) {
            (CouplingMode::OneWay, None | Some(BodyForce::None)) => BodyForce::None,
            (CouplingMode::OneWay, Some(_)) => {
                return Err(self.err(
                    &["coupling", "body_force"],
                    Part::Value,
                    "a mean pressure gradient needs two-way coupling (valid with mode = \"one-way\": \"none\")",
                ))
            }
            (CouplingMode::TwoWay, b) => b.unwrap_or(BodyForce::Mixture),
        };
        if cp.fluid_response == FluidResponse::Local {
            if cp.mode != CouplingMode::TwoWay {
                return Err(self.err(
                    &["coupling", "fluid_response"],
                    Part::Value,
                    "\"local\" is the fluid's response to the particles: it needs mode = \"two-way\" (valid with one-way coupling: \"frozen\")",
                ));
            }
            if spec.particles.integrator != Integrator::Exponential {
                return Err(self.err(
                    &["coupling", "fluid_response"],
                    Part::Value,
                    "\"local\" is integrated exactly by the \"exponential\" particle integrator only (set [particles] integrator = \"exponential\", or fluid_response = \"frozen\")",
                ));
            }
        }
        if !(cp.alpha_f_min.is_finite() && cp.alpha_f_min > 0.0 && cp.alpha_f_min < 1.0) {
            return Err(self.err(
                &["coupling", "alpha_f_min"],
                Part::Value,
                format!("must be in (0, 1) (got {})", cp.alpha_f_min),
            ));
        }

        Ok(Case {
            file: self.file.to_string(),
            dir: dir.to_path_buf(),
            src: self.src.to_string(),
            name,
            scene: SceneV1 {
                rho_p,
                rho_f,
                nu,
                d_p,
                tau_p,
                gravity: gravity_direction.map(|v| v * g),
                volume_fraction,
                n_particles,
                time_step: dt.unwrap_or(0.0),
                mesh,
            },
            g,
            gravity_direction,
            length_scale,
            dt,
            end,
            fluid,
            drag,
            filter,
            statistics,
            collisions,
            body_force,
            spec,
        })
    }
}

#[cfg(test)]
mod tests;
