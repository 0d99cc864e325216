//! # `gaussian` — the Gaussian filter of the particle projection
//!
//! After trilinear deposition, the particle fields are smoothed so that the
//! projection kernel G of Capecelatro, Desjardins & Fox (2014, eq. 2.5) is
//! a Gaussian of full width at half maximum δf, independent of the mesh:
//!
//! ```text
//! σ² = δf² / (8 ln 2)          (variance per direction)
//! σd² = σ² − Δx²/6             (what the filter adds: deposition already spreads by Δx²/6 on average)
//! ```
//!
//! Realizations (`realization`):
//!
//! * `implicit-diffusion` — diffuse for a pseudo-time T with Dᵀ = σd²/2 in
//!   `pseudo_steps` implicit Euler steps, each factorised as in Briley &
//!   McDonald (1977): (1 − cx δx²)(1 − cy δy²)(1 − cz δz²) f⁺ = f, i.e.
//!   three sweeps of periodic tridiagonal solves with c = Dᵀ/(N Δx²). Each
//!   1-D operator has column sums 1 (conservative) and adds variance 2cΔx²
//!   exactly, so the variance is exact for any N; the *shape* is Gaussian
//!   only as N grows (one step gives an exponential kernel r^|j|). The
//!   paper uses N = 1. Solver (`solver`): `thomas`, a hand-written cyclic
//!   Thomas with Sherman–Morrison, interleaved across lines; or `faer`,
//!   faer's sparse Cholesky factorisation of the same matrix.
//! * `spectral` — the exact Gaussian in Fourier space, exp(−σd² k²/2).
//! * `direct` — direct periodic convolution with the sampled, normalised
//!   Gaussian (the reference; O(n) per point and direction).
//!
//! | parameter | meaning | default |
//! |---|---|---|
//! | `width` | δf, full width at half maximum, in units of dp | `8.0` |
//! | `realization` | `"implicit-diffusion"`, `"spectral"` or `"direct"` | `"implicit-diffusion"` |
//! | `pseudo_steps` | N, implicit-diffusion only | `1` |
//! | `solver` | `"thomas"` or `"faer"`, implicit-diffusion only | `"thomas"` |

use std::f64::consts::PI;

use faer::linalg::solvers::Solve;
use faer::sparse::{SparseColMat, Triplet};
use faer::{Mat, Side};
use mesoflow_abi::{ArrayV1, FilterModel, FootprintV1, HostV2, PencilV1, PluginError, Registration, Setup};
use mesoflow_fft::{pairs, pairs_mut, signed, Complex64, Fft3, Shared};
use serde::{Deserialize, Serialize};

#[derive(Deserialize, Serialize, Clone, Copy, PartialEq, Debug)]
#[serde(rename_all = "kebab-case")]
enum Realization {
    ImplicitDiffusion,
    Spectral,
    Direct,
}

#[derive(Deserialize, Serialize, Clone, Copy, PartialEq, Debug)]
#[serde(rename_all = "kebab-case")]
enum SolverKind {
    Thomas,
    Faer,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawConfig {
    width: Option<f64>,
    realization: Option<Realization>,
    pseudo_steps: Option<u32>,
    solver: Option<SolverKind>,
}

#[derive(Serialize, Debug, Clone)]
struct Config {
    width: f64,
    realization: Realization,
    #[serde(skip_serializing_if = "Option::is_none")]
    pseudo_steps: Option<u32>,
    #[serde(skip_serializing_if = "Option::is_none")]
    solver: Option<SolverKind>,
}

/// The constant-coefficient periodic system (1 + 2c) x_i − c (x_{i−1} + x_{i+1}) = r_i,
/// factorised once.
struct Cyclic {
    n: usize,
    a: f64,
    b: f64,
    /// Thomas factors of the modified tridiagonal matrix T.
    cp: Vec<f64>,
    inv: Vec<f64>,
    /// T z = u (Sherman–Morrison), and 1/(1 + v·z).
    z: Vec<f64>,
    gamma: f64,
    sm: f64,
    /// faer's factorisation, when that solver is chosen.
    llt: Option<faer::sparse::linalg::solvers::Llt<usize, f64>>,
}

impl Cyclic {
    fn new(n: usize, c: f64, faer: bool) -> Result<Cyclic, PluginError> {
        let (a, b) = (-c, 1.0 + 2.0 * c);
        let mut me = Cyclic {
            n,
            a,
            b,
            cp: vec![0.0; n],
            inv: vec![0.0; n],
            z: vec![0.0; n],
            gamma: -b,
            sm: 0.0,
            llt: None,
        };
        if n >= 3 {
            let g = me.gamma;
            let mut diag = vec![b; n];
            diag[0] = b - g;
            diag[n - 1] = b - a * a / g;
            me.inv[0] = 1.0 / diag[0];
            me.cp[0] = a * me.inv[0];
            for i in 1..n {
                me.inv[i] = 1.0 / (diag[i] - a * me.cp[i - 1]);
                me.cp[i] = a * me.inv[i];
            }
            let mut u = vec![0.0; n];
            u[0] = g;
            u[n - 1] = a;
            me.thomas_one(&mut u);
            me.sm = 1.0 / (1.0 + u[0] + a / g * u[n - 1]);
            me.z = u;
        }
        if faer && n >= 3 {
            let mut t = Vec::with_capacity(3 * n);
            for i in 0..n {
                t.push(Triplet::new(i, i, b));
                t.push(Triplet::new(i, (i + 1) % n, a));
                t.push(Triplet::new(i, (i + n - 1) % n, a));
            }
            let m = SparseColMat::<usize, f64>::try_new_from_triplets(n, n, &t)
                .map_err(|e| PluginError::new(format!("faer: cannot build the diffusion matrix: {e:?}")))?;
            let llt = m
                .sp_cholesky(Side::Lower)
                .map_err(|e| PluginError::new(format!("faer: Cholesky of the diffusion matrix failed: {e:?}")))?;
            me.llt = Some(llt);
        }
        Ok(me)
    }

    fn thomas_one(&self, r: &mut [f64]) {
        let n = self.n;
        r[0] *= self.inv[0];
        for i in 1..n {
            r[i] = (r[i] - self.a * r[i - 1]) * self.inv[i];
        }
        for i in (0..n - 1).rev() {
            r[i] -= self.cp[i] * r[i + 1];
        }
    }

    /// Solve `width` interleaved lines in place: element (i, l) at
    /// `data[off + i*stride + l]`. `coef` has room for `width` values.
    fn solve_interleaved(&self, data: &mut [f64], off: usize, stride: usize, width: usize, coef: &mut [f64]) {
        let (n, a, b) = (self.n, self.a, self.b);
        let at = |i: usize| off + i * stride;
        match n {
            1 => {}
            2 => {
                // [[b, 2a], [2a, b]]: both neighbours are the other cell.
                let det = b * b - 4.0 * a * a;
                for l in 0..width {
                    let (r0, r1) = (data[at(0) + l], data[at(1) + l]);
                    data[at(0) + l] = (b * r0 - 2.0 * a * r1) / det;
                    data[at(1) + l] = (b * r1 - 2.0 * a * r0) / det;
                }
            }
            _ => {
                for l in 0..width {
                    data[at(0) + l] *= self.inv[0];
                }
                for i in 1..n {
                    let (p, q) = (at(i - 1), at(i));
                    let inv = self.inv[i];
                    for l in 0..width {
                        data[q + l] = (data[q + l] - a * data[p + l]) * inv;
                    }
                }
                for i in (0..n - 1).rev() {
                    let (p, q) = (at(i), at(i + 1));
                    let cp = self.cp[i];
                    for l in 0..width {
                        data[p + l] -= cp * data[q + l];
                    }
                }
                let (first, last) = (at(0), at(n - 1));
                let ag = a / self.gamma;
                for l in 0..width {
                    coef[l] = (data[first + l] + ag * data[last + l]) * self.sm;
                }
                for i in 0..n {
                    let (q, z) = (at(i), self.z[i]);
                    for l in 0..width {
                        data[q + l] -= coef[l] * z;
                    }
                }
            }
        }
    }

    /// The same with faer: gather the lines into a column-major matrix.
    fn solve_faer(&self, data: &mut [f64], off: usize, stride: usize, width: usize, mat: &mut Mat<f64>) {
        let Some(llt) = &self.llt else {
            return self.solve_interleaved(data, off, stride, width, &mut vec![0.0; width]);
        };
        let n = self.n;
        if mat.nrows() != n || mat.ncols() != width {
            *mat = Mat::zeros(n, width);
        }
        for i in 0..n {
            for l in 0..width {
                mat[(i, l)] = data[off + i * stride + l];
            }
        }
        llt.solve_in_place(mat.as_mut());
        for i in 0..n {
            for l in 0..width {
                data[off + i * stride + l] = mat[(i, l)];
            }
        }
    }
}

/// Lines solved together in one task.
const BLOCK: usize = 64;

/// The scratch of an interleaved solve of up to [`BLOCK`] lines `n` long.
struct Lanes {
    n: usize,
    buf: Vec<f64>,
    coef: Vec<f64>,
    mat: Mat<f64>,
}

impl Lanes {
    fn new(n: usize) -> Lanes {
        Lanes {
            n,
            buf: vec![0.0; n * BLOCK],
            coef: vec![0.0; BLOCK],
            mat: Mat::zeros(0, 0),
        }
    }

    /// Solve the `w` lines of `data` (element i of line l at
    /// `l * stride + i`) interleaved (at `i * w + l`), so that the
    /// recurrence runs over w lanes at once; each lane's arithmetic is
    /// that of its line alone.
    fn solve(&mut self, cyc: &Cyclic, data: &mut [f64], stride: usize, w: usize, faer: bool) {
        let (n, buf) = (self.n, &mut self.buf[..self.n * w]);
        for l in 0..w {
            for (i, v) in data[l * stride..l * stride + n].iter().enumerate() {
                buf[i * w + l] = *v;
            }
        }
        if faer {
            cyc.solve_faer(buf, 0, w, w, &mut self.mat);
        } else {
            cyc.solve_interleaved(buf, 0, w, w, &mut self.coef);
        }
        for l in 0..w {
            for (i, v) in data[l * stride..l * stride + n].iter_mut().enumerate() {
                *v = buf[i * w + l];
            }
        }
    }
}

/// The filter.
pub struct Gaussian {
    config: Config,
    host: HostV2,
    /// Cells of the block filtered (the whole box on one process).
    n: [usize; 3],
    /// Cells of the whole box, when the block is not all of it: the y and
    /// z sweeps then run on whole lines in the y and z pencils.
    pencils: Option<[usize; 3]>,
    h: [f64; 3],
    /// σd² per direction.
    var: [f64; 3],
    steps: u32,
    cyc: Vec<Cyclic>,
    fft: Option<Fft3>,
    spectral_factor: Vec<f64>,
    /// Direct-convolution weights per direction (periodic offsets 0..n).
    weights: [Vec<f64>; 3],
}

impl Gaussian {
    fn sweep(&self, f: &mut [f64], d: usize) -> Result<(), PluginError> {
        let [nx, ny, nz] = self.n;
        if self.n[d] == 1 {
            return Ok(());
        }
        let cyc = &self.cyc[d];
        let faer = self.config.solver == Some(SolverKind::Faer);
        let plane = nx * ny;
        let sh = Shared::new(f);
        match d {
            0 => self.host.par_for(nz, |k| {
                // Rows of plane k, transposed so the recurrence runs over i
                // with the rows interleaved.
                // SAFETY: task k owns plane k.
                let p = unsafe { sh.slice(k * plane, plane) };
                let mut scratch = Lanes::new(nx);
                for j0 in (0..ny).step_by(BLOCK) {
                    let w = BLOCK.min(ny - j0);
                    scratch.solve(cyc, &mut p[nx * j0..], nx, w, faer);
                }
            }),
            1 => self.host.par_for(nz, |k| {
                let p = unsafe { sh.slice(k * plane, plane) };
                let mut coef = vec![0.0; nx];
                let mut mat = Mat::zeros(0, 0);
                if faer {
                    cyc.solve_faer(p, 0, nx, nx, &mut mat);
                } else {
                    cyc.solve_interleaved(p, 0, nx, nx, &mut coef);
                }
            }),
            _ => {
                let blocks = plane.div_ceil(BLOCK);
                self.host.par_for(blocks, |b| {
                    let p0 = b * BLOCK;
                    let w = BLOCK.min(plane - p0);
                    // SAFETY: block b owns columns p0..p0+w of every plane;
                    // the view spans the whole array but only those are touched.
                    let all = unsafe { sh.slice(0, plane * nz) };
                    let mut coef = vec![0.0; w];
                    let mut mat = Mat::zeros(0, 0);
                    if faer {
                        cyc.solve_faer(all, p0, plane, w, &mut mat);
                    } else {
                        cyc.solve_interleaved(all, p0, plane, w, &mut coef);
                    }
                })
            }
        }
    }

    fn direct(&self, f: &mut [f64], d: usize) {
        let n = self.n;
        if n[d] == 1 {
            return;
        }
        let w = &self.weights[d];
        let src = f.to_vec();
        let stride = match d {
            0 => 1,
            1 => n[0],
            _ => n[0] * n[1],
        };
        for k in 0..n[2] {
            for j in 0..n[1] {
                for i in 0..n[0] {
                    let ijk = [i, j, k];
                    let id = i + n[0] * (j + n[1] * k);
                    let base = id - ijk[d] * stride;
                    let mut s = 0.0;
                    for (off, wj) in w.iter().enumerate() {
                        let q = (ijk[d] + n[d] - off) % n[d];
                        s += wj * src[base + q * stride];
                    }
                    f[id] = s;
                }
            }
        }
    }

    /// Solve the whole lines of pencil `p` (y or z), contiguous and
    /// `n` long: the same arithmetic per line as the interleaved sweep.
    fn sweep_lines(&self, f: &mut [f64], d: usize, n: usize) -> Result<(), PluginError> {
        let cyc = &self.cyc[d];
        let lines = f.len() / n;
        let tasks = lines.div_ceil(BLOCK);
        let sh = Shared::new(f);
        self.host.par_for(tasks, |t| {
            let (l0, l1) = (t * BLOCK, ((t + 1) * BLOCK).min(lines));
            let w = l1 - l0;
            // SAFETY: task t owns lines l0..l1.
            let part = unsafe { sh.slice(l0 * n, w * n) };
            Lanes::new(n).solve(cyc, part, n, w, false);
        })
    }

    /// One implicit-diffusion step on a block of the box: x on the block,
    /// y and z on whole lines after transposes (X → Y → Z and back).
    fn step_on_block(&self, f: &mut [f64], global: [usize; 3]) -> Result<(), PluginError> {
        self.sweep(f, 0)?;
        if global[1] == 1 && global[2] == 1 {
            return Ok(());
        }
        let a = ArrayV1 { n: global, width: 1 };
        let h = &self.host;
        let mut y = vec![0.0; h.pencil(a, PencilV1::Y)?.count()];
        h.transpose(a, PencilV1::X, PencilV1::Y, f, &mut y)?;
        if global[1] > 1 {
            self.sweep_lines(&mut y, 1, global[1])?;
        }
        if global[2] > 1 {
            let mut z = vec![0.0; h.pencil(a, PencilV1::Z)?.count()];
            h.transpose(a, PencilV1::Y, PencilV1::Z, &y, &mut z)?;
            self.sweep_lines(&mut z, 2, global[2])?;
            h.transpose(a, PencilV1::Z, PencilV1::Y, &z, &mut y)?;
        }
        h.transpose(a, PencilV1::Y, PencilV1::X, &y, f)
    }

    /// The spectral filter on a block: the x transforms on the block, the
    /// y and z ones on whole lines in the spectrum's y and z pencils, the
    /// factor there, and back — the passes of `Fft3::forward` and
    /// `Fft3::inverse` line by line, so the same bits.
    fn spectral_on_block(&self, f: &mut [f64], global: [usize; 3]) -> Result<(), PluginError> {
        let Some(fft) = self.fft.as_ref() else {
            return Err(PluginError::new("spectral filter without an FFT plan"));
        };
        let h = &self.host;
        let a = ArrayV1 {
            n: [fft.nxh, global[1], global[2]],
            width: 2,
        };
        let zero = Complex64::new(0.0, 0.0);
        let mut xs = vec![zero; fft.nxh * self.n[1] * self.n[2]];
        let mut ys = vec![zero; h.pencil(a, PencilV1::Y)?.count()];
        let mut zs = vec![zero; h.pencil(a, PencilV1::Z)?.count()];
        // A transpose of complex values, as (re, im) pairs.
        let tr = |from: PencilV1, to: PencilV1, src: &[Complex64], dst: &mut [Complex64]| {
            h.transpose(
                a,
                from,
                to,
                pairs(src).as_flattened(),
                pairs_mut(dst).as_flattened_mut(),
            )
        };
        fft.x_lines(f, &mut xs);
        tr(PencilV1::X, PencilV1::Y, &xs, &mut ys)?;
        fft.lines(1, true, &mut ys);
        tr(PencilV1::Y, PencilV1::Z, &ys, &mut zs)?;
        fft.lines(2, true, &mut zs);
        for (s, w) in zs.iter_mut().zip(&self.spectral_factor) {
            *s *= *w;
        }
        fft.lines(2, false, &mut zs);
        tr(PencilV1::Z, PencilV1::Y, &zs, &mut ys)?;
        fft.lines(1, false, &mut ys);
        tr(PencilV1::Y, PencilV1::X, &ys, &mut xs)?;
        fft.x_lines_inverse(&mut xs, f);
        Ok(())
    }

    fn filter_one(&self, f: &mut [f64]) -> Result<(), PluginError> {
        if let Some(global) = self.pencils {
            if self.config.realization == Realization::Spectral {
                return self.spectral_on_block(f, global);
            }
            for _ in 0..self.steps {
                self.step_on_block(f, global)?;
            }
            return Ok(());
        }
        match self.config.realization {
            Realization::ImplicitDiffusion => {
                for _ in 0..self.steps {
                    for d in 0..3 {
                        self.sweep(f, d)?;
                    }
                }
            }
            Realization::Direct => {
                for d in 0..3 {
                    self.direct(f, d);
                }
            }
            Realization::Spectral => {
                let Some(fft) = self.fft.as_ref() else {
                    return Err(PluginError::new("spectral filter without an FFT plan"));
                };
                let mut spec = vec![Complex64::new(0.0, 0.0); fft.spectral_len()];
                // A failed task (a panic caught by par_for) is reported, not lost.
                let failed = std::sync::atomic::AtomicBool::new(false);
                let par = |n: usize, t: &(dyn Fn(usize) + Sync)| {
                    if self.host.par_for(n, t).is_err() {
                        failed.store(true, std::sync::atomic::Ordering::Relaxed);
                    }
                };
                fft.forward(f, &mut spec, &par);
                for (s, w) in spec.iter_mut().zip(&self.spectral_factor) {
                    *s *= *w;
                }
                fft.inverse(&mut spec, f, &par);
                if failed.into_inner() {
                    return Err(PluginError::new("the spectral filter's FFT failed"));
                }
            }
        }
        Ok(())
    }
}

impl FilterModel for Gaussian {
    const NAME: &'static str = "gaussian";
    const VERSION: &'static str = env!("CARGO_PKG_VERSION");
    const DESCRIPTION: &'static str =
        "Gaussian kernel of FWHM delta_f: implicit diffusion (Briley & McDonald 1977), spectral, or direct";

    fn new(setup: &Setup<'_>) -> Result<Self, PluginError> {
        let raw: RawConfig = setup.parse_config()?;
        let realization = raw.realization.unwrap_or(Realization::ImplicitDiffusion);
        let implicit = realization == Realization::ImplicitDiffusion;
        let whole = setup.domain.is_whole(&setup.scene.mesh);
        let thomas = implicit && raw.solver.unwrap_or(SolverKind::Thomas) == SolverKind::Thomas;
        if !(whole || thomas || realization == Realization::Spectral) {
            return Err(PluginError::new(
                "on a block of a distributed box the gaussian filter runs realization = \"implicit-diffusion\" with solver = \"thomas\", or \"spectral\" (their y and z passes run on whole lines in pencils)",
            ));
        }
        if !implicit && raw.pseudo_steps.is_some() {
            return Err(PluginError::at_key(
                "pseudo_steps",
                "applies only to realization = \"implicit-diffusion\"",
            ));
        }
        if !implicit && raw.solver.is_some() {
            return Err(PluginError::at_key(
                "solver",
                "applies only to realization = \"implicit-diffusion\"",
            ));
        }
        let width = raw.width.unwrap_or(8.0);
        if !(width.is_finite() && width > 0.0) {
            return Err(PluginError::at_key("width", format!("must be > 0 (got {width})")));
        }
        let steps = raw.pseudo_steps.unwrap_or(1);
        if steps == 0 {
            return Err(PluginError::at_key("pseudo_steps", "must be >= 1"));
        }
        let config = Config {
            width,
            realization,
            pseudo_steps: implicit.then_some(steps),
            solver: implicit.then(|| raw.solver.unwrap_or(SolverKind::Thomas)),
        };
        let mesh = setup.scene.mesh;
        let fwhm = width * setup.scene.d_p;
        let sigma2 = fwhm * fwhm / (8.0 * 2f64.ln());
        let mut var = [0.0; 3];
        for d in 0..3 {
            if setup.domain.cells[d] == 1 {
                continue;
            }
            let h = mesh.spacing[d];
            var[d] = sigma2 - h * h / 6.0;
            if var[d] < 0.0 {
                return Err(PluginError::at_key(
                    "width",
                    format!(
                        "delta_f = {width} d_p is narrower than trilinear deposition on this mesh (dx^2/6 = {:.4e} > sigma^2 = {sigma2:.4e}); use width >= {:.3}",
                        h * h / 6.0,
                        (h * h / 6.0 * 8.0 * 2f64.ln()).sqrt() / setup.scene.d_p
                    ),
                ));
            }
        }
        let mut me = Gaussian {
            config,
            host: setup.host,
            n: mesh.cells,
            pencils: (!whole).then_some(setup.domain.cells),
            h: mesh.spacing,
            var,
            steps,
            cyc: Vec::new(),
            fft: None,
            spectral_factor: Vec::new(),
            weights: Default::default(),
        };
        match realization {
            Realization::ImplicitDiffusion => {
                let faer = me.config.solver == Some(SolverKind::Faer);
                for d in 0..3 {
                    let c = var[d] / 2.0 / (steps as f64 * me.h[d] * me.h[d]);
                    // Whole lines: the box's cells (x is whole on a block).
                    me.cyc.push(Cyclic::new(setup.domain.cells[d], c, faer)?);
                }
            }
            Realization::Spectral => {
                // Planned for the whole box; on a block the factor is kept
                // for this rank's part of the z pencil only, in its layout.
                let cells = setup.domain.cells;
                let fft = Fft3::new(cells);
                let l = setup.domain.lengths(mesh.spacing);
                let nxh = fft.nxh;
                let n_all = cells.iter().product::<usize>() as f64;
                let factor = |i: usize, j: usize, k: usize| {
                    let kk = [
                        2.0 * PI * i as f64 / l[0],
                        2.0 * PI * signed(j, cells[1]) / l[1],
                        2.0 * PI * signed(k, cells[2]) / l[2],
                    ];
                    let e: f64 = (0..3).map(|d| var[d] * kk[d] * kk[d]).sum();
                    // Normalised by 1/N for the unnormalised inverse.
                    (-0.5 * e).exp() / n_all
                };
                let w = if whole {
                    let mut w = vec![0.0; fft.spectral_len()];
                    for k in 0..cells[2] {
                        for j in 0..cells[1] {
                            for i in 0..nxh {
                                w[i + nxh * (j + cells[1] * k)] = factor(i, j, k);
                            }
                        }
                    }
                    w
                } else {
                    let a = ArrayV1 {
                        n: [nxh, cells[1], cells[2]],
                        width: 2,
                    };
                    let ez = setup.host.pencil(a, PencilV1::Z)?;
                    let ([ox, oy, _], [bx, by, nz]) = (ez.offset, ez.len);
                    let mut w = vec![0.0; ez.count()];
                    for j in 0..by {
                        for i in 0..bx {
                            for k in 0..nz {
                                w[k + nz * (i + bx * j)] = factor(ox + i, oy + j, k);
                            }
                        }
                    }
                    w
                };
                me.fft = Some(fft);
                me.spectral_factor = w;
            }
            Realization::Direct => {
                for d in 0..3 {
                    let n = mesh.cells[d];
                    let mut w = vec![0.0; n];
                    if n == 1 || var[d] == 0.0 {
                        w[0] = 1.0;
                    } else {
                        let images = (10.0 * var[d].sqrt() / (n as f64 * me.h[d])).ceil() as i64 + 1;
                        for (j, wj) in w.iter_mut().enumerate() {
                            for m in -images..=images {
                                let r = (j as f64 + (m * n as i64) as f64) * me.h[d];
                                *wj += (-r * r / (2.0 * var[d])).exp();
                            }
                        }
                        let s: f64 = w.iter().sum();
                        w.iter_mut().for_each(|v| *v /= s);
                    }
                    me.weights[d] = w;
                }
            }
        }
        Ok(me)
    }

    fn config(&self) -> String {
        toml::to_string(&self.config).unwrap_or_default()
    }

    fn apply(&self, fields: &mut [f64], n_fields: usize) -> Result<(), PluginError> {
        let nc = self.n.iter().product::<usize>();
        for f in 0..n_fields {
            self.filter_one(&mut fields[f * nc..(f + 1) * nc])?;
        }
        Ok(())
    }

    fn variance(&self) -> [f64; 3] {
        self.var
    }

    /// The filter's memory at its peak, in a call (fields are filtered one
    /// at a time): implicit diffusion keeps three coefficient arrays per
    /// direction and a row buffer per thread (a faer Cholesky factor of a
    /// periodic tridiagonal has under 4n entries); the spectral
    /// realisation its kernel (8 B per spectral point) and one field's
    /// spectrum per call (16 B); the direct convolution its weights and one
    /// field's copy per sweep.
    fn footprint(setup: &Setup<'_>) -> Result<Option<FootprintV1>, PluginError> {
        let raw: RawConfig = setup.parse_config()?;
        let c = setup.scene.mesh.cells;
        let n = c[0] * c[1] * c[2];
        let line = c[0] + c[1] + c[2];
        let bytes = match raw.realization.unwrap_or(Realization::ImplicitDiffusion) {
            Realization::ImplicitDiffusion => {
                let faer = 8 * 12 * line * usize::from(raw.solver == Some(SolverKind::Faer));
                3 * 8 * line + faer + setup.host.n_threads.max(1) * 8 * (c[0] + 1) * BLOCK
            }
            Realization::Spectral => 24 * (c[0] / 2 + 1) * c[1] * c[2],
            Realization::Direct => 8 * (line + n),
        };
        Ok(Some(FootprintV1 {
            bytes: bytes as u64,
            checkpoint_bytes: 0,
        }))
    }
}

mesoflow_abi::export_plugin! {
    name = "gaussian-filter",
    models = [Registration::filter::<Gaussian>()],
}
