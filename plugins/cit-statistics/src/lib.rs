//! # `cit` — the statistics of cluster-induced turbulence
//!
//! Capecelatro, Desjardins & Fox (JFM 2014), §3, measured on *blocks*: the
//! mesh cut into cubes of `block` × `block` × `block` cells (the analysis
//! volume; about the coupling filter's width for the default 4 cells at
//! Δx = 2.3 dp). Each sample accumulates:
//!
//! * **Particle counts per block** → the PDF of αp/⟨αp⟩ beside its Poisson
//!   reference (uniform random particles) and the log-normal with the
//!   sample's mean and variance, s² = ln(1 + Var/μ²), m = ln μ − s²/2
//!   (paper Fig. 2b), with the Kolmogorov–Smirnov distance of the counts'
//!   CDF to each;
//! * **The energy split** (eq. 3.3): κp = ⟨|u − ⟨u⟩|²⟩/2 over particles,
//!   kp = ⟨|ũ − ⟨u⟩|²⟩p/2 and ⟨Θ⟩p with Θ = (1/3)⟨|u − ũ|²⟩, where ũ(x)
//!   is the particles' velocity field filtered on the block: the
//!   least-squares linear fit u ≈ a + B (x − x̄) over the block's particles
//!   (so a rigid-body motion has no granular temperature). Θ is unbiased
//!   (residual / (n − 4) per component); blocks with fewer than 8 particles
//!   carry none. The residual κp − kp − (3/2)⟨Θ⟩p is reported (with Θ
//!   unbiased the split does not close: −5% of κp on cit-smoke; the
//!   adaptive filter's estimators below, cases/README.md "The energy split
//!   is not a closure");
//! * **The slip along gravity conditioned on αp** (Fig. 2a): per block,
//!   the mean over its particles of (u_f(x_p) − u_p)·(−ĝ)/(τp |g|) with
//!   u_f interpolated at the particle, binned in αp/⟨αp⟩.
//!
//! * **Θ conditioned on αp** (Fig. 4): per block, binned in αp/⟨αp⟩, for
//!   all blocks and separately where the fitted field compresses
//!   (∇·ũ = tr B < 0) or expands.
//!
//! The conditioned tables give each bin's 95% batch-means half-interval
//! beside its mean (`NAME_ci95`, module `batches`).
//!
//! Tables (CSV under `stats/`): `cit_samples` (one row per sample),
//! `cit_alpha_pdf`, `cit_slip`, `cit_theta`, and `cit_summary` (one row:
//! the samples' window `t_first`, `t_last`, `samples`, then each time
//! average and its 95% interval from five batch means, `NAME_mean` and
//! `NAME_ci95`: the columns of `cit_samples`, then those of
//! `cit_adaptive` over its own samples).
//!
//! | parameter | meaning | default |
//! |---|---|---|
//! | `block` | block edge in cells (≥ 1) | `4` |
//! | `slip_bins` | bins of αp/⟨αp⟩ in [0, `slip_max`) | `20` |
//! | `slip_max` | upper end of the slip bins | `10.0` |
//! | `rdf_radius` | radius of the pair cylinder, in dp | `2.0` |
//! | `rdf_bins` | bins up to half the box along each axis | `40` |
//! | `adaptive_width0` | δf0 / dp | `8.0` |
//! | `adaptive_np` | Np of eq. 3.4 | `10` |
//! | `adaptive_max` | bound on δf / δf0 (the fraction held at it is reported; at least 1/`adaptive_width0`) | `3.0`, or less where the box hosts less |
//! | `adaptive_particles` | particles evaluated per sample (0: off) | `2000` |
//! | `adaptive_every` | every this many samples | `5` |
//! | `euler_stride` | lattice stride of the Eulerian fields, cells (0: off) | `2` |
//!
//! * **Two-point statistics** (eqs. 3.5–3.7, module `twopoint`): the
//!   Lagrangian r.d.f. g0(r eᵢ) and velocity correlation R(r eᵢ) from pairs
//!   within a cylinder of radius `rdf_radius` dp around each axis, and the
//!   Eulerian ⟨αp αp(+r eᵢ)⟩/⟨αp⟩² of the filtered αp (`cit_rdf`,
//!   `cit_rdf_euler`; axis 0, 1, 2 = x, y, z).
//!
//! * **The adaptive filter** (eq. 3.4, module `adaptive`) with three
//!   estimators of ũp and Θ, side by side in every table, each column
//!   named after its estimator:
//!   - `eq33` — the paper's: ũp the zero-order kernel mean of eq. 2.5,
//!     δu = up − ũp(xp) with ũp evaluated at each particle, and
//!     Θ = ⅓ (δu·δu)~, the filtered product (eq. 3.3); kp by eq. 3.2 with
//!     that ũp (`k_p_eq32`). Biased low for uncorrelated velocities (the
//!     particle's own weight in ũp(xp); ~7% at Np = 10).
//!   - `local` — the same ũp, Θ the kernel variance about ũp(x) instead of
//!     ũp(xp): (|u|²)~ = |ũ|² + 3Θ pointwise, so κp = kp + (3/2)⟨Θ⟩p
//!     closes up to how far the adaptive kernels are from one filter.
//!   - `fit` — the kernel-weighted linear fit (ũ exact for linear fields,
//!     a rigid rotation has Θ = 0), Θ its unbiased residual (`k_p_fit`,
//!     `theta_p_fit`).
//!
//!   Evaluated every `adaptive_every` samples at a subset of
//!   `adaptive_particles` particles (`_particles`: particle averages, which
//!   are phase averages) and on the lattice of every `euler_stride`-th
//!   cell centre (`_lattice`: ⟨αp ·⟩/⟨αp⟩): `cit_adaptive` (κp, the mean
//!   width, the fraction of widths clamped at `adaptive_max` δf0, then kp
//!   and ⟨Θ⟩p per estimator and place); Θ conditioned on the filtered αp
//!   and the sign of ∇·ũp, per estimator (`theta_eq33`, `theta_local`,
//!   `theta_fit` with `_compressing`, `_expanding`, counts and intervals;
//!   ∇·ũp of the estimator's own ũp) at the particles
//!   (`cit_adaptive_theta`) and the lattice cells (`cit_field_theta`); the
//!   Eulerian r.d.f. and velocity correlation of eqs. 3.7–3.8 with the
//!   paper's ũp (`cit_rdf_field`). With the field output the paper's
//!   fields at every cell centre go to HDF5 beside the fluid's:
//!   `alpha_p_adaptive`, `up_filtered` and `div_up` (eq. 2.5), `theta`
//!   (eq. 3.3).

use abi_stable::std_types::{RString, RVec};
use mesoflow_abi::{FieldV1, FootprintV1, PluginError, Registration, Setup, SnapshotV1, StatisticsModel, TableV1};
use serde::{Deserialize, Serialize};

mod adaptive;
mod adaptive_sample;
mod batches;
mod blocks;
mod pdf;
mod twopoint;

use batches::{conditioned_columns, conditioned_table, Batches, Conditioned};
use blocks::*;
use pdf::*;

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawConfig {
    block: Option<i64>,
    slip_bins: Option<i64>,
    slip_max: Option<f64>,
    rdf_radius: Option<f64>,
    rdf_bins: Option<i64>,
    adaptive_width0: Option<f64>,
    adaptive_np: Option<f64>,
    adaptive_max: Option<f64>,
    adaptive_particles: Option<i64>,
    adaptive_every: Option<i64>,
    euler_stride: Option<i64>,
}

#[derive(Serialize, Debug, Clone)]
struct Config {
    block: usize,
    slip_bins: usize,
    slip_max: f64,
    /// Radius of the pair cylinder of the two-point statistics, in dp.
    rdf_radius: f64,
    rdf_bins: usize,
    /// The adaptive filter: δf0 in dp, Np, the bound on δf/δf0, the
    /// particles it is evaluated at per sample, every how many samples.
    adaptive_width0: f64,
    adaptive_np: f64,
    adaptive_max: f64,
    adaptive_particles: usize,
    adaptive_every: usize,
    /// Cell stride of the lattice the adaptive filter's Eulerian fields
    /// are evaluated on at the adaptive samples (0: off).
    euler_stride: usize,
}

/// The default bound on δf/δf0: eq. 3.4 asks for up to ~2.6 δf0 (21 dp)
/// in cit-smoke's voids; 3 covers that (a smaller box lowers it to what it
/// hosts, as the case as run states).
const ADAPTIVE_MAX: f64 = 3.0;

/// Cell centres the adaptive filter evaluates at a time for the fields.
const FIELD_CHUNK: usize = 1 << 16;

/// A `cit_summary` column pair: its name and the sample scalar it averages.
type SummarySeries = (&'static str, fn(&Sample) -> f64);

/// One sample's scalars.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
struct Sample {
    time: f64,
    var_alpha: f64,
    ks_poisson: f64,
    ks_lognormal: f64,
    kappa_p: f64,
    k_p: f64,
    theta_p: f64,
}

/// The model.
pub struct CitStatistics {
    c: Config,
    cells: [usize; 3],
    nb: [usize; 3],
    origin: [f64; 3],
    lengths: [f64; 3],
    /// Unit vector along gravity and |g| τp (the slip scale).
    g_hat: [f64; 3],
    slip_scale: f64,
    dp: f64,
    spacing: [f64; 3],
    /// The runtime's pool (the adaptive filter's evaluation points).
    host: mesoflow_abi::HostV2,
    /// Everything accumulated over the samples (the checkpointed state).
    acc: Acc,
}

/// The accumulators.
#[derive(Serialize, Deserialize, Debug, Clone)]
struct Acc {
    /// Histogram of particle counts per block over all samples.
    counts: Vec<u64>,
    slip_sum: Vec<f64>,
    slip_n: Vec<u64>,
    /// Θ per block binned by αp/⟨αp⟩ and the sign of the fit's ∇·ũ.
    theta: Conditioned,
    samples: Vec<Sample>,
    two: twopoint::TwoPoint,
    /// The adaptive filter's Θ at the particle subset, binned by its
    /// αp/⟨αp⟩ and the sign of ∇·ũ, per estimator (`eq33`, `local`, `fit`).
    ad_theta: [Conditioned; 3],
    /// Per adaptive sample: the columns `ADAPTIVE_COLUMNS`.
    ad_rows: Vec<[f64; 14]>,
    /// The same at the lattice points (the Eulerian fields).
    field_theta: [Conditioned; 3],
    /// Eqs. 3.7–3.8 from the adaptive filter's fields on the lattice.
    field_two: Option<twopoint::FieldCorrelation>,
    /// The slip by mini-batches of samples, for its batch-means intervals.
    slip_b: Batches,
}

fn config_error(key: &str, v: impl std::fmt::Display, what: &str) -> PluginError {
    PluginError::at_key(key, format!("must be {what} (got {v})"))
}

impl StatisticsModel for CitStatistics {
    const NAME: &'static str = "cit";
    const VERSION: &'static str = env!("CARGO_PKG_VERSION");
    const DESCRIPTION: &'static str =
        "CIT statistics on blocks of cells: alpha_p PDF vs Poisson and log-normal, slip vs alpha_p, kappa_p = k_p + 3/2 <Theta>_p (Capecelatro, Desjardins & Fox 2014)";

    /// The model's memory at its peak, in a sample or at a field output:
    /// per particle, its block index, its fluctuation (3 `f64`), a
    /// cell-sorted copy of its position and velocity with the sort order
    /// and its cell, and its eq. 3.3 residual (~112 B); per block, the sums
    /// of the linear fit and the counts (~192 B); per point of the Eulerian
    /// lattice (one cell in `euler_stride`³), its position and results
    /// (~128 B); at a field output, per cell the four fields (48 B), and the
    /// adaptive filter's results (104 B) for the cells of one chunk
    /// (`FIELD_CHUNK`) at a time. The accumulated
    /// histograms and series are small beside these.
    fn footprint(setup: &Setup<'_>) -> Result<Option<FootprintV1>, PluginError> {
        let r: RawConfig = setup.parse_config()?;
        let block = r.block.unwrap_or(4).max(1) as usize;
        let stride = r.euler_stride.unwrap_or(2).max(0) as usize;
        let c = setup.scene.mesh.cells;
        let blocks: usize = c.iter().map(|n| (n / block).max(1)).product();
        let lattice: usize = if stride > 0 {
            c.iter().map(|n| n.div_ceil(stride)).product()
        } else {
            0
        };
        let adaptive = r.adaptive_particles.unwrap_or(2000) > 0;
        let cells: usize = c.iter().product();
        let particles = 112 * setup.scene.n_particles;
        let fields = if adaptive {
            48 * cells + 104 * cells.min(FIELD_CHUNK) + particles
        } else {
            0
        };
        let bytes = (particles + 192 * blocks + 128 * lattice).max(fields);
        Ok(Some(FootprintV1 {
            bytes: bytes as u64,
            checkpoint_bytes: 0,
        }))
    }

    fn new(setup: &Setup<'_>) -> Result<Self, PluginError> {
        let r: RawConfig = setup.parse_config()?;
        if !setup.domain.is_whole(&setup.scene.mesh) {
            return Err(PluginError::new(
                "cit statistics need every particle and the whole box in one process: a distributed block is not supported",
            ));
        }
        let block = r.block.unwrap_or(4);
        if block < 1 {
            return Err(config_error("block", block, "an integer >= 1"));
        }
        let slip_bins = r.slip_bins.unwrap_or(20);
        if slip_bins < 1 {
            return Err(config_error("slip_bins", slip_bins, "an integer >= 1"));
        }
        let slip_max = r.slip_max.unwrap_or(10.0);
        if !(slip_max.is_finite() && slip_max > 0.0) {
            return Err(config_error("slip_max", slip_max, "a finite number > 0"));
        }
        let rdf_radius = r.rdf_radius.unwrap_or(2.0);
        if !(rdf_radius.is_finite() && rdf_radius > 0.0) {
            return Err(config_error(
                "rdf_radius",
                rdf_radius,
                "a finite number > 0 (particle diameters)",
            ));
        }
        let rdf_bins = r.rdf_bins.unwrap_or(40);
        if rdf_bins < 1 {
            return Err(config_error("rdf_bins", rdf_bins, "an integer >= 1"));
        }
        let pos = |key: &str, v: Option<f64>, d: f64| -> Result<f64, PluginError> {
            let v = v.unwrap_or(d);
            if v.is_finite() && v > 0.0 {
                Ok(v)
            } else {
                Err(config_error(key, v, "a finite number > 0"))
            }
        };
        let adaptive_width0 = pos("adaptive_width0", r.adaptive_width0, 8.0)?;
        let adaptive_np = pos("adaptive_np", r.adaptive_np, 10.0)?;
        // The widest kernel the periodic box hosts: at most 1% of its mass
        // beyond half the shortest box length along an axis (neighbours are
        // taken at their nearest image), σ ≤ (L/2)/2.576.
        let mesh = setup.scene.mesh;
        let half = (0..3)
            .map(|d| 0.5 * mesh.cells[d] as f64 * mesh.spacing[d])
            .fold(f64::INFINITY, f64::min);
        let hosted = half / 2.576 * (8.0 * std::f64::consts::LN_2).sqrt() / (adaptive_width0 * setup.scene.d_p);
        let adaptive_max = match r.adaptive_max {
            None => ADAPTIVE_MAX.min(hosted),
            Some(v) if v.is_finite() && v > 0.0 && v <= hosted => v,
            Some(v) if v.is_finite() && v > hosted => {
                return Err(config_error(
                    "adaptive_max",
                    v,
                    &format!(
                    "at most {hosted:.3} in this box (1.5 x that x delta_f0 would reach past half its shortest side)"
                ),
                ))
            }
            Some(v) => return Err(config_error("adaptive_max", v, "a finite number > 0")),
        };
        let adaptive_particles = r.adaptive_particles.unwrap_or(2000);
        if adaptive_particles < 0 {
            return Err(config_error(
                "adaptive_particles",
                adaptive_particles,
                "an integer >= 0 (0: off)",
            ));
        }
        // The filter bounds δf to [dp, adaptive_max δf0]: a bound below one
        // diameter leaves no width to take.
        if adaptive_particles > 0 && adaptive_max * adaptive_width0 < 1.0 {
            return Err(config_error(
                "adaptive_max",
                adaptive_max,
                &format!(
                    "at least 1/adaptive_width0 = {:.3}, so that adaptive_max x delta_f0 is one particle diameter or more (this box hosts at most {hosted:.3})",
                    1.0 / adaptive_width0
                ),
            ));
        }
        let adaptive_every = r.adaptive_every.unwrap_or(5);
        if adaptive_every < 1 {
            return Err(config_error("adaptive_every", adaptive_every, "an integer >= 1"));
        }
        let euler_stride = r.euler_stride.unwrap_or(2);
        if euler_stride < 0 {
            return Err(config_error("euler_stride", euler_stride, "an integer >= 0 (0: off)"));
        }
        let nb = mesh.cells.map(|n| (n / block as usize).max(1));
        let g = setup.scene.gravity;
        let gm = (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt();
        let g_hat = if gm > 0.0 { g.map(|v| v / gm) } else { [0.0; 3] };
        let scale = if gm > 0.0 { gm * setup.scene.tau_p } else { 1.0 };
        Ok(CitStatistics {
            c: Config {
                block: block as usize,
                slip_bins: slip_bins as usize,
                slip_max,
                rdf_radius,
                rdf_bins: rdf_bins as usize,
                adaptive_width0,
                adaptive_np,
                adaptive_max,
                adaptive_particles: adaptive_particles as usize,
                adaptive_every: adaptive_every as usize,
                euler_stride: euler_stride as usize,
            },
            spacing: mesh.spacing,
            host: setup.host,
            dp: setup.scene.d_p,
            cells: mesh.cells,
            nb,
            origin: mesh.origin,
            lengths: [0, 1, 2].map(|d| mesh.cells[d] as f64 * mesh.spacing[d]),
            g_hat,
            slip_scale: scale,
            acc: Acc {
                field_theta: std::array::from_fn(|_| Conditioned::new(slip_bins as usize)),
                field_two: None,
                ad_theta: std::array::from_fn(|_| Conditioned::new(slip_bins as usize)),
                ad_rows: Vec::new(),
                two: twopoint::TwoPoint::new(
                    rdf_radius * setup.scene.d_p,
                    rdf_bins as usize,
                    [0, 1, 2].map(|d| mesh.cells[d] as f64 * mesh.spacing[d]),
                    mesh.cells,
                ),
                counts: Vec::new(),
                slip_b: Batches::new(slip_bins as usize),
                slip_sum: vec![0.0; slip_bins as usize],
                slip_n: vec![0; slip_bins as usize],
                theta: Conditioned::new(slip_bins as usize),
                samples: Vec::new(),
            },
        })
    }

    fn config(&self) -> String {
        toml::to_string(&self.c).unwrap_or_default()
    }

    fn sample(&mut self, s: &SnapshotV1<'_>) -> Result<(), PluginError> {
        let n = s.id.len();
        let [px, py, pz] = s.position.slices();
        let [ux, uy, uz] = s.velocity.slices();
        let nbt = self.nb[0] * self.nb[1] * self.nb[2];
        // Per block: count, Σx, Σxxᵀ, Σu, Σxuᵀ, Σ|u|².
        let mut cnt = vec![0u64; nbt];
        let mut acc = vec![BlockSums::default(); nbt];
        let mut mean = [0.0f64; 3];
        let block: Vec<usize> = (0..n).map(|i| self.block_of([px[i], py[i], pz[i]])).collect();
        for i in 0..n {
            let x = [px[i], py[i], pz[i]];
            let b = block[i];
            let u = [ux[i], uy[i], uz[i]];
            cnt[b] += 1;
            acc[b].add(x, u);
            for c in 0..3 {
                mean[c] += u[c];
            }
        }
        let nf = n.max(1) as f64;
        mean = mean.map(|m| m / nf);
        // Energy split.
        let (mut kappa, mut kp, mut theta_w, mut theta_n) = (0.0, 0.0, 0.0, 0.0);
        self.acc.slip_b.begin();
        self.acc.theta.begin();
        for (b, a) in acc.iter().enumerate() {
            if cnt[b] == 0 {
                continue;
            }
            let m = cnt[b] as f64;
            let fit = a.fit(cnt[b] >= 8);
            let d = [fit.mean[0] - mean[0], fit.mean[1] - mean[1], fit.mean[2] - mean[2]];
            let offset = m * (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]);
            kappa += offset + fit.explained + fit.residual;
            kp += offset + fit.explained;
            if cnt[b] >= 8 {
                let th = fit.residual / (3.0 * (m - 4.0));
                theta_w += m * th;
                theta_n += m;
                // Θ conditioned on αp/⟨αp⟩, all blocks and by the sign of ∇·ũ.
                let bin = (m / (n as f64 / nbt as f64) / self.c.slip_max * self.c.slip_bins as f64).floor() as usize;
                if bin < self.c.slip_bins {
                    self.acc.theta.add(bin, fit.divergence, th);
                }
            }
        }
        let kappa = 0.5 * kappa / nf;
        let kp = 0.5 * kp / nf;
        let theta = if theta_n > 0.0 { theta_w / theta_n } else { 0.0 };
        // Counts: this sample's distribution and the pooled histogram.
        let lam = n as f64 / nbt as f64;
        let var = cnt.iter().map(|&c| (c as f64 - lam).powi(2)).sum::<f64>() / nbt as f64;
        let kmax = cnt.iter().cloned().max().unwrap_or(0) as usize;
        let mut hist = vec![0u64; kmax + 1];
        for &c in &cnt {
            hist[c as usize] += 1;
        }
        if self.acc.counts.len() < hist.len() {
            self.acc.counts.resize(hist.len(), 0);
        }
        for (k, h) in hist.iter().enumerate() {
            self.acc.counts[k] += h;
        }
        let (ks_p, ks_l) = ks_distances(&hist, lam, var);
        // Slip along gravity, per block, binned by αp/⟨αp⟩ = count/λ: the
        // fluid velocity at the particles (what their drag sees) minus
        // theirs, averaged over the block's particles.
        let [fx, fy, fz] = s.fluid_velocity_at_particles.slices();
        if fx.len() == n && lam > 0.0 {
            let mut sw = vec![0.0f64; nbt];
            for i in 0..n {
                let b = block[i];
                let w = [fx[i] - ux[i], fy[i] - uy[i], fz[i] - uz[i]];
                sw[b] -= w[0] * self.g_hat[0] + w[1] * self.g_hat[1] + w[2] * self.g_hat[2];
            }
            for b in 0..nbt {
                if cnt[b] == 0 {
                    continue;
                }
                let m = cnt[b] as f64;
                let x = m / lam;
                let bin = (x / self.c.slip_max * self.c.slip_bins as f64).floor() as usize;
                if bin < self.c.slip_bins {
                    self.acc.slip_sum[bin] += sw[b] / m / self.slip_scale;
                    self.acc.slip_n[bin] += 1;
                    self.acc.slip_b.add(bin, sw[b] / m / self.slip_scale);
                }
            }
        }
        // Two-point statistics: the velocity about its mean.
        let uprime: [Vec<f64>; 3] = [(ux, 0), (uy, 1), (uz, 2)].map(|(v, c)| v.iter().map(|w| w - mean[c]).collect());
        self.acc.two.sample_particles(
            [px, py, pz],
            [&uprime[0], &uprime[1], &uprime[2]],
            self.origin,
            self.lengths,
            Some(&self.host),
        )?;
        self.acc
            .two
            .sample_field(s.alpha_p.as_slice(), self.cells, Some(&self.host))?;
        if self.c.adaptive_particles > 0 && self.acc.samples.len().is_multiple_of(self.c.adaptive_every) && n > 0 {
            self.sample_adaptive([px, py, pz], [ux, uy, uz], mean, s.time)?;
        }
        self.acc.samples.push(Sample {
            time: s.time,
            var_alpha: var / (lam * lam).max(f64::MIN_POSITIVE),
            ks_poisson: ks_p,
            ks_lognormal: ks_l,
            kappa_p: kappa,
            k_p: kp,
            theta_p: theta,
        });
        Ok(())
    }

    /// The adaptive filter's Eulerian fields at every cell centre: αp,
    /// ũp, ∇·ũp and Θ (Fig. 4a/4b).
    fn fields(&self, s: &SnapshotV1<'_>) -> Result<Vec<FieldV1>, PluginError> {
        if self.c.adaptive_particles == 0 || s.id.is_empty() {
            return Ok(Vec::new());
        }
        // Cell centres (x fastest), a chunk at a time, into the four fields.
        let (cells, [x, u]) = (self.cells, [s.position.slices(), s.velocity.slices()]);
        let n = cells[0] * cells[1] * cells[2];
        let scalar = || Vec::with_capacity(n);
        let (mut alpha, mut up, mut div) = (scalar(), Vec::with_capacity(3 * n), scalar());
        let mut eq33 = scalar();
        let centre = |m: usize| {
            let c = [m % cells[0], (m / cells[0]) % cells[1], m / (cells[0] * cells[1])];
            [0, 1, 2].map(|d| self.origin[d] + (c[d] as f64 + 0.5) * self.spacing[d])
        };
        adaptive::filter_chunked(
            x,
            u,
            (n, &centre),
            FIELD_CHUNK,
            self.adaptive_params(),
            false,
            Some(&self.host),
            &mut |_, pts| {
                for p in pts {
                    alpha.push(p.alpha);
                    up.extend(p.u_mean);
                    div.push(p.div_mean);
                    eq33.push(p.theta_eq33);
                }
                Ok(())
            },
        )?;
        let field = |name: &str, components: u32, values: Vec<f64>| FieldV1 {
            name: RString::from(name),
            components,
            values: values.into(),
        };
        Ok(vec![
            field("alpha_p_adaptive", 1, alpha),
            field("up_filtered", 3, up),
            field("div_up", 1, div),
            field("theta", 1, eq33),
        ])
    }

    fn save_state(&self) -> Result<Vec<u8>, PluginError> {
        postcard::to_allocvec(&self.acc).map_err(|e| PluginError::new(format!("cannot encode the accumulators: {e}")))
    }

    fn restore_state(&mut self, state: &[u8]) -> Result<(), PluginError> {
        let acc: Acc = postcard::from_bytes(state)
            .map_err(|e| PluginError::new(format!("checkpointed accumulators are unreadable: {e}")))?;
        let bins = self.c.slip_bins;
        let shifts = self.cells.map(|n| n / 2 + 1);
        if acc.two.euler.iter().zip(shifts).any(|(e, s)| e.len() != s) {
            return Err(PluginError::new(format!(
                "checkpointed accumulators have Eulerian correlations of {:?} shifts; this mesh has {shifts:?}",
                acc.two.euler.each_ref().map(|e| e.len())
            )));
        }
        if acc.slip_sum.len() != bins || acc.two.bins != self.c.rdf_bins {
            return Err(PluginError::new(format!(
                "checkpointed accumulators have {} slip bins and {} r.d.f. bins; this configuration has {bins} and {}",
                acc.slip_sum.len(),
                acc.two.bins,
                self.c.rdf_bins
            )));
        }
        self.acc = acc;
        Ok(())
    }

    fn tables(&self) -> Result<Vec<TableV1>, PluginError> {
        let mut out = Vec::new();
        let table = |name: &str, cols: &[&str], values: Vec<f64>| TableV1 {
            name: RString::from(name),
            columns: cols.iter().map(|c| RString::from(*c)).collect::<RVec<_>>(),
            values: values.into_iter().collect(),
        };
        let mut v = Vec::new();
        for s in &self.acc.samples {
            v.extend([
                s.time,
                s.var_alpha,
                s.ks_poisson,
                s.ks_lognormal,
                s.kappa_p,
                s.k_p,
                s.theta_p,
                s.kappa_p - s.k_p - 1.5 * s.theta_p,
            ]);
        }
        out.push(table(
            "cit_samples",
            &[
                "time",
                "var_alpha_over_mean2",
                "ks_poisson",
                "ks_lognormal",
                "kappa_p",
                "k_p",
                "theta_p",
                "split_residual",
            ],
            v,
        ));
        // Pooled PDF of αp/⟨αp⟩ with its references.
        let total: u64 = self.acc.counts.iter().sum();
        if total > 0 {
            let mean = self
                .acc
                .counts
                .iter()
                .enumerate()
                .map(|(k, &h)| k as f64 * h as f64)
                .sum::<f64>()
                / total as f64;
            let var = self
                .acc
                .counts
                .iter()
                .enumerate()
                .map(|(k, &h)| (k as f64 - mean).powi(2) * h as f64)
                .sum::<f64>()
                / total as f64;
            let mut v = Vec::new();
            let (mut cp, mut cl) = (0.0, 0.0);
            for (k, &h) in self.acc.counts.iter().enumerate() {
                let p_cdf = poisson_cdf(k, mean);
                let l_cdf = lognormal_cdf(k as f64 + 0.5, mean, var);
                v.extend([
                    k as f64,
                    if mean > 0.0 { k as f64 / mean } else { 0.0 },
                    h as f64 / total as f64,
                    p_cdf - cp,
                    l_cdf - cl,
                ]);
                (cp, cl) = (p_cdf, l_cdf);
            }
            out.push(table(
                "cit_alpha_pdf",
                &["count", "alpha_over_mean", "pdf", "poisson", "lognormal"],
                v,
            ));
        }
        let mut v = Vec::new();
        let slip_ci = self.acc.slip_b.ci95();
        for b in 0..self.c.slip_bins {
            let x = (b as f64 + 0.5) * self.c.slip_max / self.c.slip_bins as f64;
            let n = self.acc.slip_n[b];
            v.extend([
                x,
                if n > 0 {
                    self.acc.slip_sum[b] / n as f64
                } else {
                    f64::NAN
                },
                n as f64,
                slip_ci[b],
            ]);
        }
        out.push(table(
            "cit_slip",
            &["alpha_over_mean", "slip", "blocks", "slip_ci95"],
            v,
        ));
        // Θ conditioned on αp: by estimator at the particle subset and on
        // the lattice, and on blocks.
        let names = |count: &str| -> Vec<String> {
            let named: Vec<(String, String)> = adaptive_sample::ESTIMATORS
                .iter()
                .map(|e| (format!("theta_{e}"), format!("{count}_{e}")))
                .collect();
            let named: Vec<(&str, &str)> = named.iter().map(|(a, b)| (a.as_str(), b.as_str())).collect();
            conditioned_columns(&named)
        };
        let cond = |name: &str, cols: Vec<String>, parts: &[&Conditioned]| {
            let cols: Vec<&str> = cols.iter().map(|c| c.as_str()).collect();
            table(name, &cols, conditioned_table(self.c.slip_max, parts))
        };
        let ad: Vec<&Conditioned> = self.acc.ad_theta.iter().collect();
        out.push(cond("cit_adaptive_theta", names("particles"), &ad));
        out.push(table(
            "cit_adaptive",
            &adaptive_sample::ADAPTIVE_COLUMNS,
            self.acc.ad_rows.iter().flatten().copied().collect(),
        ));
        let field: Vec<&Conditioned> = self.acc.field_theta.iter().collect();
        out.push(cond("cit_field_theta", names("cells"), &field));
        out.push(table(
            "cit_rdf_field",
            &["axis", "r", "g0", "R"],
            self.acc.field_two.as_ref().map(|f| f.rows()).unwrap_or_default(),
        ));
        out.push(cond(
            "cit_theta",
            conditioned_columns(&[("theta", "blocks")]),
            &[&self.acc.theta],
        ));
        // Two-point statistics, Lagrangian and Eulerian, per axis.
        let t = &self.acc.two;
        let mut v = Vec::new();
        for axis in 0..3 {
            for b in 0..t.bins {
                let (n, e) = (t.pairs[axis][b], t.expected[axis][b]);
                v.extend([
                    axis as f64,
                    (b as f64 + 0.5) * t.dr[axis],
                    if e > 0.0 { n / e } else { f64::NAN },
                    if n > 0.0 { 0.5 * t.uu[axis][b] / n } else { f64::NAN },
                    n,
                ]);
            }
        }
        out.push(table("cit_rdf", &["axis", "r", "g0", "R", "pairs"], v));
        let mut v = Vec::new();
        if t.euler_samples > 0 {
            for axis in 0..3 {
                let dx = self.lengths[axis] / self.cells[axis] as f64;
                for (k, g) in t.euler[axis].iter().enumerate() {
                    v.extend([axis as f64, k as f64 * dx, g / t.euler_samples as f64]);
                }
            }
        }
        out.push(table("cit_rdf_euler", &["axis", "r", "g0"], v));
        // Time averages with 95% intervals from five batch means: one row,
        // named columns, with the window the samples cover.
        let series: [SummarySeries; 6] = [
            ("var_alpha_over_mean2", |s| s.var_alpha),
            ("ks_poisson", |s| s.ks_poisson),
            ("ks_lognormal", |s| s.ks_lognormal),
            ("kappa_p", |s| s.kappa_p),
            ("k_p", |s| s.k_p),
            ("theta_p", |s| s.theta_p),
        ];
        let samples = &self.acc.samples;
        let mut columns = vec!["t_first".to_string(), "t_last".to_string(), "samples".to_string()];
        let mut v = vec![
            samples.first().map_or(f64::NAN, |s| s.time),
            samples.last().map_or(f64::NAN, |s| s.time),
            samples.len() as f64,
        ];
        for (name, f) in series {
            let x: Vec<f64> = samples.iter().map(f).collect();
            let (m, ci) = batch_means(&x, 5);
            columns.extend([format!("{name}_mean"), format!("{name}_ci95")]);
            v.extend([m, ci]);
        }
        // The adaptive filter's columns over its own samples (every
        // `adaptive_every`-th, NaN where none was taken).
        for (j, name) in adaptive_sample::ADAPTIVE_COLUMNS.iter().enumerate().skip(1) {
            let x: Vec<f64> = self.acc.ad_rows.iter().map(|r| r[j]).collect();
            let (m, ci) = batch_means(&x, 5);
            columns.extend([format!("{name}_mean"), format!("{name}_ci95")]);
            v.extend([m, ci]);
        }
        let columns: Vec<&str> = columns.iter().map(|c| c.as_str()).collect();
        out.push(table("cit_summary", &columns, v));
        Ok(out)
    }
}

impl CitStatistics {
    /// The adaptive filter's parameters.
    fn adaptive_params(&self) -> adaptive::Params {
        adaptive::Params {
            dp: self.dp,
            width0: self.c.adaptive_width0 * self.dp,
            n_p: self.c.adaptive_np,
            max_width: self.c.adaptive_max,
            origin: self.origin,
            lengths: self.lengths,
        }
    }

    /// Cell centres every `stride` cells along each axis (x fastest) and
    /// the lattice's dimensions.
    fn lattice(&self, stride: usize) -> ([usize; 3], Vec<[f64; 3]>) {
        let dims = self.cells.map(|n| n.div_ceil(stride));
        let mut pts = Vec::with_capacity(dims[0] * dims[1] * dims[2]);
        for k in 0..dims[2] {
            for j in 0..dims[1] {
                for i in 0..dims[0] {
                    let c = [i, j, k];
                    pts.push([0, 1, 2].map(|d| self.origin[d] + ((c[d] * stride) as f64 + 0.5) * self.spacing[d]));
                }
            }
        }
        (dims, pts)
    }

    /// ⟨αp⟩ of `n` particles in the box.
    fn alpha_mean(&self, n: usize) -> f64 {
        let vp = std::f64::consts::PI * self.dp.powi(3) / 6.0;
        n as f64 * vp / (self.lengths[0] * self.lengths[1] * self.lengths[2])
    }

    /// The bin of αp/⟨αp⟩ = `ratio` in the conditioned tables.
    fn ratio_bin(&self, ratio: f64) -> Option<usize> {
        let b = (ratio / self.c.slip_max * self.c.slip_bins as f64).floor();
        (b >= 0.0 && b < self.c.slip_bins as f64).then_some(b as usize)
    }

    fn block_index(&self, cell: [usize; 3]) -> usize {
        let b = [0, 1, 2].map(|d| (cell[d] * self.nb[d] / self.cells[d]).min(self.nb[d] - 1));
        b[0] + self.nb[0] * (b[1] + self.nb[1] * b[2])
    }

    fn block_of(&self, x: [f64; 3]) -> usize {
        let cell = [0, 1, 2].map(|d| {
            let f = (x[d] - self.origin[d]) / self.lengths[d];
            ((f * self.cells[d] as f64).floor().max(0.0) as usize).min(self.cells[d] - 1)
        });
        self.block_index(cell)
    }
}

pub(crate) use mesoflow_abi::periodic::min_image;

/// Neighbour cell offsets (−1, 0, +1 as wrapped indices) on a periodic
/// axis of `k` cells, without repeats when k < 3.
pub(crate) fn stencil(k: usize) -> Vec<usize> {
    let mut v: Vec<usize> = [k - 1, 0, 1].iter().map(|o| o % k).collect();
    v.sort_unstable();
    v.dedup();
    v
}

#[cfg(test)]
mod estimator_tests;
#[cfg(test)]
mod tests;
