//! # `vfns` — volume-filtered Navier–Stokes
//!
//! The fluid phase of Capecelatro, Desjardins & Fox (2014), eqs. 2.3–2.4
//! (after Anderson & Jackson 1967; Capecelatro & Desjardins 2013):
//!
//! ```text
//! ∂αf/∂t + ∇·(αf uf) = 0
//! ∂(αf uf)/∂t + ∇·(αf uf ⊗ uf) = −∇p*/ρf + ∇·σ/ρf − (ρp/ρf) αp Ã + αf g
//! σ = ρf ν (∇uf + ∇ufᵀ − ⅔ (∇·uf) I),   so  ∇·σ/ρf = ν (∇²uf + ⅓ ∇(∇·uf))
//! ```
//!
//! ## Discretisation
//!
//! * Triply periodic, uniform staggered (MAC) mesh: αf and p at cell
//!   centres, component c of the mass flux m = αf uf on the faces normal to
//!   c (αf averaged to the face). Second order in space.
//! * The momentum equation is advanced for **m**, so the projection is a
//!   constant-coefficient Poisson problem ∇²φ = (∇·m* − D)/Δt with the
//!   target D = −(αf^{n+1} − αf^n)/Δt. It is solved by FFT with the
//!   discrete Laplacian's own eigenvalues −(4/Δ²) sin²(πk/n) per direction,
//!   so the discrete continuity equation holds to round-off after every
//!   projection.
//! * Convection in conservative (flux) form with central averages
//!   (energy-conserving for discretely solenoidal flux; Morinishi et al.
//!   1998); viscous stress as above; every term telescopes, so the only
//!   changes of the total momentum are the sources.
//! * Time: Heun's second-order Runge–Kutta (`integrator = "heun"`, the
//!   default) or Shu & Osher's three-stage SSP-RK3 (`"rk3"`), projecting
//!   after every stage; the exchange source and the body force are held
//!   over the step, αf is taken at the time of the state each stage reads
//!   (Heun: start, end; RK3: start, end, middle). See [`scheme`].
//! * The viscous term explicit (`viscous = "explicit"`, the default) or
//!   implicit (`"implicit"`): each stage's increment passed through the
//!   rational filter Ĥ = (1 + x̃)/(1 + x̃ + x̃²), x̃ = Δt ν̃ |λ(k)|, of the
//!   constant-coefficient Laplacian at ν̃ = ν/αf,min, exact by FFT. It
//!   keeps the scheme second order on the full variable-αf term and damps
//!   every diffusive mode at any Δt, so the viscous limit is gone; it
//!   costs one FFT pair per component and stage (cit-smoke's mesh, one
//!   thread, `cargo bench -p mesoflow-vfns --bench cit_mesh`: 238–246
//!   ns per cell and Heun step against 171–183 explicit).
//!
//! * On a block of a distributed box (the setup's domain has ghost
//!   layers): every array in the block's ghosted layout (`GhostedV1`, the
//!   domain's halo), the arrays a step is given with their ghosts filled,
//!   and the fields it returns too. Each stencil pass reads ghosts the
//!   host's halo exchange filled; the projection's and the implicit
//!   filter's transforms run x on the block and y and z on whole lines in
//!   the host's pencils, the passes of the whole box's transforms line by
//!   line; sums (the kinetic energy, the held mean momentum) are x-line
//!   sums added in the global line order on the whole box too, and maxima
//!   and minima are reduced over the ranks. So a block's values are the
//!   whole box's, bit for bit (`tests/mpi.rs`,
//!   `the_fluid_on_each_rank_s_block_is_the_whole_box_s_fluid_bit_for_bit`).
//!   A checkpoint of a block restores that block.
//!
//! The step is bounded by the scheme's stability for central convection
//! and diffusion together: the largest Δt at which no Fourier mode of the
//! linearised scheme grows, with the largest face velocity per direction
//! and the diffusivity ν/αf that m sees (ν∇²(m/αf)). Explicit Heun: exact
//! ([`heun_limit`]); without flow that is the viscous limit
//! (ν/αf,min) Δt Σ 4/Δ² ≤ 2. Heun is unstable on the imaginary axis, so
//! convection alone has no stable step: the limit falls as the cell
//! Reynolds number grows. Every other scheme: from its own amplification,
//! mode by mode ([`scheme_limit`]); with the implicit viscous term a fluid
//! at rest has no limit (infinity), and the limit is convection's.
//!
//! | parameter | meaning | default |
//! |---|---|---|
//! | `initial` | `"rest"`, `"uniform"` or `"taylor-green"` | `"rest"` |
//! | `velocity` | initial uniform velocity, `uniform` only | `[0, 0, 0]` |
//! | `amplitude` | U of the initial Taylor–Green vortex u = U sin(ax) cos(by), v = −U (a/b) cos(ax) sin(by), `taylor-green` only | `1.0` |
//! | `integrator` | `"heun"` or `"rk3"` | `"heun"` |
//! | `viscous` | `"explicit"` or `"implicit"` | `"explicit"` |

use std::f64::consts::PI;

use mesoflow_abi::{
    ArrayV1, ExtentV1, FluidFieldsV1, FluidModel, FluidStepV1, FootprintV1, HostV2, PencilV1, PluginError, ReduceV1,
    Registration, SceneV1, Setup, Vec3Ref,
};
use mesoflow_fft::{Complex64, Fft3};
use serde::{Deserialize, Serialize};

mod grid;
mod kernel;
mod limit;
pub mod scheme;
mod step;

use grid::{by_plane, each_face, face_extrema, r3, zeros3, Grid, Target, V3};
use kernel::{Around, Face, FaceAf};
pub use limit::{heun_limit, scheme_limit};
use scheme::{Integrator, Viscous};

#[derive(Deserialize, Serialize, Clone, Copy, PartialEq, Debug)]
#[serde(rename_all = "kebab-case")]
enum Initial {
    Rest,
    Uniform,
    TaylorGreen,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawConfig {
    initial: Option<Initial>,
    velocity: Option<[f64; 3]>,
    amplitude: Option<f64>,
    integrator: Option<Integrator>,
    viscous: Option<Viscous>,
}

#[derive(Serialize, Debug, Clone)]
struct Config {
    initial: Initial,
    #[serde(skip_serializing_if = "Option::is_none")]
    velocity: Option<[f64; 3]>,
    #[serde(skip_serializing_if = "Option::is_none")]
    amplitude: Option<f64>,
    integrator: Integrator,
    viscous: Viscous,
}

/// The integrator without `integrator` in the case.
const DEFAULT_INTEGRATOR: Integrator = Integrator::Heun;
/// The viscous term without `viscous` in the case.
const DEFAULT_VISCOUS: Viscous = Viscous::Explicit;

/// The arrays only some schemes hold: RK3's second stage m₂ (3 per cell)
/// and the applied pressure potential (1 per cell; all but explicit Heun).
fn optional_arrays(config: &Config, n: usize) -> (V3, Vec<f64>) {
    let m2 = if config.integrator == Integrator::Rk3 {
        zeros3(n)
    } else {
        [vec![], vec![], vec![]]
    };
    let explicit_heun = config.integrator == Integrator::Heun && config.viscous == Viscous::Explicit;
    (m2, if explicit_heun { vec![] } else { vec![0.0; n] })
}

/// The momentum arrays a stage reads or writes: mⁿ (then m^{n+1}), the
/// first stage's m₁ and RK3's second-stage m₂.
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum Slot {
    M,
    M1,
    M2,
}

impl Slot {
    /// The array of this slot among mⁿ, m₁ and m₂.
    fn of<'a>(self, m: &'a V3, m1: &'a V3, m2: &'a V3) -> &'a V3 {
        match self {
            Slot::M => m,
            Slot::M1 => m1,
            Slot::M2 => m2,
        }
    }
}

/// The solver.
pub struct Vfns {
    config: Config,
    scene: SceneV1,
    host: HostV2,
    g: Grid,
    fft: Fft3,
    /// Laplacian eigenvalues per direction.
    eig: [Vec<f64>; 3],
    m: V3,
    u: V3,
    af: Vec<f64>,
    /// RK3's second stage (empty for Heun).
    m2: V3,
    /// The pressure potential the step has applied so far, in units of
    /// Δt ∇ (empty for explicit Heun, which keeps φ₁ in `phi1` alone).
    gacc: Vec<f64>,
    grad_p: V3,
    div_sigma: V3,
    // Work arrays.
    m1: V3,
    scal: Vec<f64>,
    scal2: Vec<f64>,
    phi1: Vec<f64>,
    spec: Vec<Complex64>,
    /// On a block: the y and z pencils of the spectrum.
    pencils: Option<BlockSpectrum>,
    max_div: f64,
    /// Wall time spent in projections and, within them, in the Poisson
    /// solve (FFT, divide, inverse FFT), in seconds: for benchmarks.
    pub timing: Timing,
}

/// A block's transforms: its interior as one real array, the spectrum's
/// y and z pencils, and where this rank's part of the z pencil lies.
struct BlockSpectrum {
    real: Vec<f64>,
    ys: Vec<Complex64>,
    zs: Vec<Complex64>,
    z: ExtentV1,
}

/// The half spectrum of the box `cells` as the host's transposes see it:
/// complex values as (re, im) pairs.
fn spectral_array(fft: &Fft3, cells: [usize; 3]) -> ArrayV1 {
    ArrayV1 {
        n: [fft.nxh, cells[1], cells[2]],
        width: 2,
    }
}

/// The state of a checkpoint written before cell states, read back
/// (postcard of these fields).
#[derive(serde::Deserialize)]
struct State {
    n: u64,
    m: V3,
    af: Vec<f64>,
    grad_p: V3,
    div_sigma: V3,
    max_div: f64,
}

/// Accumulated wall times of the pressure projection.
#[derive(Debug, Default, Clone, Copy)]
pub struct Timing {
    /// Whole projections (divergence, solve, correction).
    pub project_s: f64,
    /// Poisson solves alone.
    pub solve_s: f64,
    /// Number of projections.
    pub projections: u64,
}

impl Vfns {
    /// u = m / αf on the faces, for the momentum `src` and the face αf
    /// `faf`.
    fn velocity_from(host: &HostV2, g: &Grid, src: &V3, faf: FaceAf<'_>, u: &mut V3) -> Result<(), PluginError> {
        // The component as a constant: fixed neighbour offsets, so that
        // the row's inside loop vectorises.
        struct Velocity<'a, const C: usize> {
            m: &'a [f64],
            faf: FaceAf<'a>,
        }
        impl<const C: usize> Face for Velocity<'_, C> {
            #[inline(always)]
            fn face<A: Around>(&mut self, w: &mut f64, nb: &A) {
                *w = nb.at(self.m, [0; 3]) / self.faf.at(nb, C);
            }
        }
        if [faf.old, faf.new]
            .into_iter()
            .chain(src.iter().map(|v| v.as_slice()))
            .any(|a| a.len() != g.len())
        {
            return Err(PluginError::new("alpha_f or momentum arrays do not match the mesh"));
        }
        let [u0, u1, u2] = u;
        by_plane(host, g, u0, |_| Velocity::<0> { m: &src[0], faf })?;
        by_plane(host, g, u1, |_| Velocity::<1> { m: &src[1], faf })?;
        by_plane(host, g, u2, |_| Velocity::<2> { m: &src[2], faf })?;
        Ok(())
    }

    /// Cell-centred divergence of a face field into `out`.
    fn divergence(host: &HostV2, g: &Grid, f: &V3, out: &mut [f64]) -> Result<(), PluginError> {
        struct Div<'a> {
            f: [&'a [f64]; 3],
            h: [f64; 3],
        }
        impl Face for Div<'_> {
            #[inline(always)]
            fn face<A: Around>(&mut self, w: &mut f64, nb: &A) {
                let mut d = 0.0;
                for c in 0..3 {
                    d += (nb.at(self.f[c], kernel::unit(c, 1)) - nb.at(self.f[c], [0; 3])) / self.h[c];
                }
                *w = d;
            }
        }
        by_plane(host, g, out, |_| Div { f: r3(f), h: g.h })
    }

    /// ν (∇²u + ⅓ ∇(∇·u)) on the faces, added to `out` times `scale`.
    /// Uses `self.scal` for ∇·u.
    fn add_viscous(&mut self, scale: f64) -> Result<(), PluginError> {
        let g = self.g.clone();
        Self::divergence(&self.host, &g, &self.u, &mut self.scal)?;
        g.exchange(&self.host, &mut self.scal)?;
        // The component as a constant (see `velocity_from`).
        struct Add<'a, const C: usize> {
            uc: &'a [f64],
            div: &'a [f64],
            h: [f64; 3],
            k: f64,
        }
        impl<const C: usize> Face for Add<'_, C> {
            #[inline(always)]
            fn face<A: Around>(&mut self, w: &mut f64, nb: &A) {
                *w += self.k * kernel::viscous(nb, self.uc, self.div, C, self.h);
            }
        }
        let (k, h) = (scale * self.scene.nu, g.h);
        let (u, div) = (&self.u, &self.scal);
        let [s0, s1, s2] = &mut self.div_sigma;
        by_plane(&self.host, &g, s0, |_| Add::<0> { uc: &u[0], div, h, k })?;
        by_plane(&self.host, &g, s1, |_| Add::<1> { uc: &u[1], div, h, k })?;
        by_plane(&self.host, &g, s2, |_| Add::<2> { uc: &u[2], div, h, k })?;
        Ok(())
    }

    /// Project `target` (m̂ on input) onto ∇·m = D with `scale` = Δt':
    /// solves ∇²φ = (∇·m̂ − D)/Δt', m = m̂ − Δt' ∇φ; φ left in `self.scal2`.
    fn project(&mut self, into: Slot, d_target: Target<'_>, dt: f64) -> Result<(), PluginError> {
        let t0 = std::time::Instant::now();
        let g = self.g.clone();
        {
            let Vfns {
                m, m1, m2, host, scal, ..
            } = self;
            let target = match into {
                Slot::M => m,
                Slot::M1 => m1,
                Slot::M2 => m2,
            };
            for t in target.iter_mut() {
                g.exchange(host, t)?;
            }
            Self::divergence(host, &g, target, scal)?;
        }
        if d_target.new.is_empty() {
            grid::cellwise(&self.host, &g, &mut self.scal, [], |s, []| (s - 0.0) / dt)?;
        } else {
            let t = d_target.dt;
            let (new, old) = (d_target.new, d_target.old);
            // (∇·m̂ − D)/Δt' with D = Target::at: −(αf,new − αf,old)/Δt.
            grid::cellwise(&self.host, &g, &mut self.scal, [new, old], |s, [n, o]| {
                (s - -(n - o) / t) / dt
            })?;
        }
        let t1 = std::time::Instant::now();
        self.spectral(|lam, norm| if lam == 0.0 { None } else { Some(norm / lam) })?;
        let solve = t1.elapsed().as_secs_f64();
        let phi = &self.scal2;
        let target = match into {
            Slot::M => &mut self.m,
            Slot::M1 => &mut self.m1,
            Slot::M2 => &mut self.m2,
        };
        for (c, t) in target.iter_mut().enumerate() {
            each_face(&self.host, &g, c, t, true, [phi], |a, l| -(dt * (a[0] - l[0]) / g.h[c]))?;
            g.exchange(&self.host, t)?;
        }
        self.timing.solve_s += solve;
        self.timing.project_s += t0.elapsed().as_secs_f64();
        self.timing.projections += 1;
        Ok(())
    }

    /// The mean kinetic energy ½⟨m·u⟩ and the largest |u|/h (the largest
    /// |u| over h: division is monotonic, so the same value).
    fn ke_and_rate(&self) -> Result<(f64, f64), PluginError> {
        // Each component's sum from its x-line sums in the global line
        // order (the same bits on a block and on the whole box); the
        // maximum on the pool (it does not depend on the order).
        let g = &self.g;
        let mut ke = 0.0;
        let mut umax: f64 = 0.0;
        for c in 0..3 {
            let (m, u) = (&self.m[c], &self.u[c]);
            ke += grid::box_sum(&self.host, g, |i| 0.5 * m[i] * u[i])?;
            let local = grid::abs_max(&self.host, g, u)?;
            umax = umax.max(grid::over_ranks(&self.host, g, ReduceV1::Max, local)? / g.h[c]);
        }
        Ok((ke / g.global.iter().product::<usize>() as f64, umax))
    }

    /// The state of a checkpoint written before cell states (postcard).
    fn restore_postcard(&mut self, bytes: &[u8]) -> Result<(), PluginError> {
        let st: State = postcard::from_bytes(bytes)
            .map_err(|e| PluginError::new(format!("the checkpointed state is unreadable: {e}")))?;
        let n = self.g.len();
        let fits = |v: &V3| v.iter().all(|c| c.len() == n);
        if st.n != n as u64 || st.af.len() != n || ![&st.m, &st.grad_p, &st.div_sigma].iter().all(|v| fits(v)) {
            return Err(PluginError::new(format!(
                "the checkpointed state is for {} cells; this mesh has {n}",
                st.n
            )));
        }
        self.m = st.m;
        self.af = st.af;
        self.grad_p = st.grad_p;
        self.div_sigma = st.div_sigma;
        self.max_div = st.max_div;
        self.velocity_after_restore()
    }

    /// u = m over the face αf of the restored state (ghosts filled).
    fn velocity_after_restore(&mut self) -> Result<(), PluginError> {
        let faf = FaceAf {
            old: &self.af,
            new: &self.af,
            w: 1.0,
        };
        Self::velocity_from(&self.host, &self.g, &self.m, faf, &mut self.u)?;
        self.exchange_u()
    }

    /// Fill the velocity's ghosts on a block.
    fn exchange_u(&mut self) -> Result<(), PluginError> {
        for c in 0..3 {
            self.g.exchange(&self.host, &mut self.u[c])?;
        }
        Ok(())
    }

    fn max_divergence_error(&mut self, d_target: Target<'_>) -> Result<f64, PluginError> {
        let g = self.g.clone();
        Self::divergence(&self.host, &g, &self.m, &mut self.scal)?;
        let scal = &self.scal;
        let parts = grid::per_plane(&self.host, &g, |k| {
            g.runs(k)
                .flatten()
                .fold(0.0, |m, i| f64::max(m, (scal[i] - d_target.at(i)).abs()))
        })?;
        grid::over_ranks(&self.host, &g, ReduceV1::Max, parts.into_iter().fold(0.0, f64::max))
    }
}

impl FluidModel for Vfns {
    const NAME: &'static str = "vfns";
    const VERSION: &'static str = env!("CARGO_PKG_VERSION");
    const DESCRIPTION: &'static str = "volume-filtered Navier-Stokes, staggered periodic mesh, FFT projection for alpha_f u_f (Capecelatro & Desjardins 2013)";

    fn new(setup: &Setup<'_>) -> Result<Self, PluginError> {
        let raw: RawConfig = setup.parse_config()?;
        // Ghost layers mean the ghosted layout of a block (one rank's
        // block may be the whole box); none, the whole box alone.
        let whole = setup.domain.halo == 0;
        if whole && !setup.domain.is_whole(&setup.scene.mesh) {
            return Err(PluginError::new(
                "vfns on a block of a distributed box needs at least one ghost layer (the domain's halo is 0)",
            ));
        }
        let initial = raw.initial.unwrap_or(Initial::Rest);
        if raw.velocity.is_some() && initial != Initial::Uniform {
            return Err(PluginError::at_key(
                "velocity",
                "`velocity` applies only to initial = \"uniform\"",
            ));
        }
        if raw.amplitude.is_some() && initial != Initial::TaylorGreen {
            return Err(PluginError::at_key(
                "amplitude",
                "`amplitude` applies only to initial = \"taylor-green\"",
            ));
        }
        if raw.velocity.is_some_and(|v| v.iter().any(|x| !x.is_finite())) {
            return Err(PluginError::at_key("velocity", "components must be finite"));
        }
        if raw.amplitude.is_some_and(|a| !a.is_finite()) {
            return Err(PluginError::at_key("amplitude", "must be finite"));
        }
        let config = Config {
            initial,
            velocity: (initial == Initial::Uniform).then(|| raw.velocity.unwrap_or([0.0; 3])),
            amplitude: (initial == Initial::TaylorGreen).then(|| raw.amplitude.unwrap_or(1.0)),
            integrator: raw.integrator.unwrap_or(DEFAULT_INTEGRATOR),
            viscous: raw.viscous.unwrap_or(DEFAULT_VISCOUS),
        };
        let mesh = setup.scene.mesh;
        let g = if whole {
            Grid::new(&mesh)
        } else {
            Grid::block(&mesh, &setup.domain)
        };
        let n = g.len();
        let (m2, gacc) = optional_arrays(&config, n);
        let cells = g.global;
        let eig = [0, 1, 2].map(|d| {
            let len = if d == 0 { cells[0] / 2 + 1 } else { cells[d] };
            (0..len)
                .map(|i| {
                    let s = (PI * i as f64 / cells[d] as f64).sin();
                    -4.0 * s * s / (mesh.spacing[d] * mesh.spacing[d])
                })
                .collect()
        });
        let fft = Fft3::new(cells);
        let zero = Complex64::new(0.0, 0.0);
        // The whole box's half spectrum, or on a block its x pencil's and
        // the buffers of its y and z pencils.
        let (spec, pencils) = if whole {
            (vec![zero; fft.spectral_len()], None)
        } else {
            let a = spectral_array(&fft, cells);
            let (ey, ez) = (setup.host.pencil(a, PencilV1::Y)?, setup.host.pencil(a, PencilV1::Z)?);
            let pencils = BlockSpectrum {
                real: vec![0.0; g.cells()],
                ys: vec![zero; ey.count()],
                zs: vec![zero; ez.count()],
                z: ez,
            };
            (vec![zero; fft.nxh * g.n[1] * g.n[2]], Some(pencils))
        };
        let mut me = Vfns {
            config,
            scene: setup.scene,
            host: setup.host,
            g,
            fft,
            eig,
            m: zeros3(n),
            u: zeros3(n),
            af: vec![1.0; n],
            grad_p: zeros3(n),
            div_sigma: zeros3(n),
            m1: zeros3(n),
            m2,
            gacc,
            scal: vec![0.0; n],
            scal2: vec![0.0; n],
            phi1: vec![0.0; n],
            spec,
            pencils,
            max_div: 0.0,
            timing: Timing::default(),
        };
        match me.config.initial {
            Initial::Rest => {}
            Initial::Uniform => {
                let v = me.config.velocity.unwrap_or([0.0; 3]);
                for c in 0..3 {
                    me.m[c].fill(v[c]);
                }
            }
            Initial::TaylorGreen => {
                let l = setup.domain.lengths(mesh.spacing);
                let (a, b) = (2.0 * PI / l[0], 2.0 * PI / l[1]);
                let u0 = me.config.amplitude.unwrap_or(1.0);
                let o = me.g.offset;
                for k in 0..mesh.cells[2] {
                    for j in 0..mesh.cells[1] {
                        for i in 0..mesh.cells[0] {
                            let id = me.g.idx(i, j, k);
                            // Global indices: the same values on a block.
                            let (gi, gj) = ((o[0] + i) as f64, (o[1] + j) as f64);
                            let (xf, yc) = (gi * mesh.spacing[0], (gj + 0.5) * mesh.spacing[1]);
                            let (xc, yf) = ((gi + 0.5) * mesh.spacing[0], gj * mesh.spacing[1]);
                            me.m[0][id] = u0 * (a * xf).sin() * (b * yc).cos();
                            me.m[1][id] = -u0 * (a / b) * (a * xc).cos() * (b * yf).sin();
                        }
                    }
                }
            }
        }
        for c in 0..3 {
            let g = me.g.clone();
            g.exchange(&me.host, &mut me.m[c])?;
            me.u[c].clone_from(&me.m[c]);
        }
        me.add_viscous(1.0)?;
        for c in 0..3 {
            let g = me.g.clone();
            g.exchange(&me.host, &mut me.div_sigma[c])?;
        }
        // The initial field's divergence error (target zero), for the
        // monitor's row of step 0.
        me.max_div = me.max_divergence_error(Target::ZERO)?;
        let rf = me.scene.rho_f;
        for c in 0..3 {
            me.div_sigma[c].iter_mut().for_each(|v| *v *= rf);
        }
        Ok(me)
    }

    fn config(&self) -> String {
        toml::to_string(&self.config).unwrap_or_default()
    }

    /// Everything a step reads that the previous one left: the momentum,
    /// αf, the pressure gradient and viscous stress the particles see, and
    /// the divergence monitor (the velocity and the face αf follow from m
    /// and αf, and are recomputed on restore), as a cell state
    /// ([`mesoflow_abi::CellState`]: the header the divergence monitor,
    /// then 10 arrays of the interior cells), which the runtime assembles
    /// from the ranks' blocks into the whole box's.
    fn save_state(&self) -> Result<Vec<u8>, PluginError> {
        let g = &self.g;
        let arrays: [&[f64]; 10] = [
            &self.m[0],
            &self.m[1],
            &self.m[2],
            &self.af,
            &self.grad_p[0],
            &self.grad_p[1],
            &self.grad_p[2],
            &self.div_sigma[0],
            &self.div_sigma[1],
            &self.div_sigma[2],
        ];
        let header = self.max_div.to_le_bytes();
        if !g.is_block() {
            return Ok(mesoflow_abi::encode_cells(&header, &arrays));
        }
        let interior: Vec<Vec<f64>> = arrays
            .iter()
            .map(|a| {
                let mut v = vec![0.0; g.cells()];
                g.interior_of(a, &mut v);
                v
            })
            .collect();
        let views: Vec<&[f64]> = interior.iter().map(|v| v.as_slice()).collect();
        Ok(mesoflow_abi::encode_cells(&header, &views))
    }

    fn restore_state(&mut self, bytes: &[u8]) -> Result<(), PluginError> {
        let g = self.g.clone();
        if !mesoflow_abi::CellState::is_cell_state(bytes) {
            // A checkpoint of an earlier version (postcard), whole box only.
            if g.is_block() {
                return Err(PluginError::new(
                    "the checkpointed state is not a cell state: a block restores from one",
                ));
            }
            return self.restore_postcard(bytes);
        }
        let st = mesoflow_abi::CellState::decode(bytes)
            .map_err(|e| PluginError::new(format!("the checkpointed state is unreadable: {e}")))?;
        let n = g.cells();
        if st.arrays.len() != 10 || st.header.len() != 8 || st.arrays.iter().any(|a| a.len() != n) {
            return Err(PluginError::new(format!(
                "the checkpointed state is {} arrays of {} cells and {} header bytes; this mesh has 10 of {n} and 8",
                st.arrays.len(),
                st.arrays.first().map_or(0, |a| a.len()),
                st.header.len()
            )));
        }
        let mut it = st.arrays.iter();
        let targets: [&mut Vec<f64>; 10] = {
            let Vfns {
                m,
                af,
                grad_p,
                div_sigma,
                ..
            } = self;
            let [m0, m1, m2] = m;
            let [g0, g1, g2] = grad_p;
            let [s0, s1, s2] = div_sigma;
            [m0, m1, m2, af, g0, g1, g2, s0, s1, s2]
        };
        for t in targets {
            if let Some(a) = it.next() {
                g.set_interior(a, t);
                g.exchange(&self.host, t)?;
            }
        }
        self.max_div = f64::from_le_bytes(st.header.as_slice().try_into().unwrap_or([0; 8]));
        self.velocity_after_restore()
    }

    fn accepts_exchange(&self) -> bool {
        true
    }

    fn monitor_names(&self) -> Vec<String> {
        vec!["ke".into(), "max_div_error".into(), "cfl".into()]
    }

    fn monitors(&self, dt: f64) -> Vec<f64> {
        // A failed task of the pool is raised again here, where the
        // interface's guard reports it as this model's error.
        let (ke, umax) = self
            .ke_and_rate()
            .expect("a task of the monitors failed on the runtime's pool");
        vec![ke, self.max_div, umax * dt]
    }

    /// The solver's memory: 19 arrays of one `f64` per cell (momentum,
    /// velocity, pressure gradient, viscous stress and the stage momentum:
    /// five 3-vectors; αf and three scalars; the face αf is formed where
    /// it is read), 3 more for RK3's
    /// second stage and 1 for the applied pressure potential of every
    /// scheme but explicit Heun, the half-spectrum of one scalar (16 B per
    /// complex value) and the eigenvalues; nothing is allocated per step. A
    /// checkpoint encodes 10 of the arrays.
    fn footprint(setup: &Setup<'_>) -> Result<Option<FootprintV1>, PluginError> {
        let raw: RawConfig = setup.parse_config()?;
        let integrator = raw.integrator.unwrap_or(DEFAULT_INTEGRATOR);
        let viscous = raw.viscous.unwrap_or(DEFAULT_VISCOUS);
        let c = setup.scene.mesh.cells;
        // On a block: its ghosted arrays, its x pencil's spectrum and as
        // much again for the y and z pencils, and its interior once more
        // for the transforms.
        let (halo, block) = (setup.domain.halo, usize::from(setup.domain.halo > 0));
        let n = c.iter().map(|n| n + 2 * halo).product::<usize>() + block * c.iter().product::<usize>();
        let spectral = (1 + block) * (setup.domain.cells[0] / 2 + 1) * c[1] * c[2];
        let mut arrays = 19;
        if integrator == Integrator::Rk3 {
            arrays += 3;
        }
        if !(integrator == Integrator::Heun && viscous == Viscous::Explicit) {
            arrays += 1;
        }
        Ok(Some(FootprintV1 {
            bytes: (arrays * 8 * n + 16 * spectral + 8 * (c[0] + c[1] + c[2])) as u64,
            // Encoded from the arrays (on a block, from copies of their
            // interiors).
            checkpoint_bytes: ((10 + 10 * block) * 8 * c.iter().product::<usize>()) as u64,
        }))
    }

    fn advance(&mut self, step: &FluidStepV1<'_>) -> Result<(Vec<f64>, [f64; 3]), PluginError> {
        let n = self.g.len();
        let dt = step.dt;
        if !(dt.is_finite() && dt > 0.0) {
            return Err(PluginError::new(format!("step size {dt} is not a positive number")));
        }
        // αf at the start and the end of the step, without copies: this
        // solver's own (taken out for the step) when none is given.
        let own = std::mem::take(&mut self.af);
        let af_old: &[f64] = if step.alpha_f_old.is_empty() {
            &own
        } else {
            step.alpha_f_old.as_slice()
        };
        let af_new: &[f64] = if step.alpha_f_new.is_empty() {
            af_old
        } else {
            step.alpha_f_new.as_slice()
        };
        if af_old.len() != n || af_new.len() != n {
            self.af = own;
            return Err(PluginError::new("alpha_f arrays do not match the mesh"));
        }
        // The exchange source, averaged onto the faces where it is used.
        let ex: [&[f64]; 3] = match step.exchange.len() {
            Some(0) => [&[], &[], &[]],
            Some(len) if len == n => step.exchange.slices(),
            _ => {
                self.af = own;
                return Err(PluginError::new("exchange source does not match the mesh"));
            }
        };
        // Target divergence of m^{n+1}: −∂αf/∂t.
        let d_target = Target {
            new: af_new,
            old: af_old,
            dt,
        };
        let r = self.step_with(
            af_old,
            af_new,
            ex,
            d_target,
            step.body_force,
            dt,
            step.remove_mean_momentum,
        );
        // αf^{n+1} into the solver's own array (its buffer reused; nothing
        // to copy when the step gave no αf).
        let given = [step.alpha_f_new.as_slice(), step.alpha_f_old.as_slice()]
            .into_iter()
            .find(|a| !a.is_empty());
        let mut own = own;
        if let Some(a) = given {
            own.clear();
            own.extend_from_slice(a);
        }
        self.af = own;
        r
    }

    fn fields(&self) -> FluidFieldsV1<'_> {
        fn v(a: &V3) -> Vec3Ref<'_> {
            Vec3Ref::new(&a[0], &a[1], &a[2])
        }
        FluidFieldsV1 {
            velocity: v(&self.u),
            momentum: v(&self.m),
            grad_p: v(&self.grad_p),
            div_sigma: v(&self.div_sigma),
        }
    }

    /// The largest Δt at which the integrator keeps every Fourier mode of
    /// the linearised scheme from growing, with the largest face velocity
    /// per direction and the diffusivity ν/αf that the momentum m = αf u
    /// sees; times `cfl`. Explicit Heun: [`heun_limit`] at ν/αf,min.
    /// Otherwise [`scheme_limit`] of the scheme that runs, at the densest
    /// face (explicit ν/αf,min, the filter at the same ν̃) and at the most
    /// dilute (explicit ν/αf,max, the filter at αf,max/αf,min times it),
    /// the smaller of the two.
    fn time_step_limit(&self, cfl: f64, alpha_f: &[f64]) -> (f64, String) {
        let h = self.g.h;
        let g = &self.g;
        let mut umax = [0.0f64; 3];
        let (mut af_min, mut af_max) = (f64::INFINITY, 0.0f64);
        // A failed task of the pool (a panic it caught) is raised again
        // here, where the interface's guard reports it as this model's error.
        let failed = "a task of the time-step limit failed on the runtime's pool";
        for c in 0..3 {
            umax[c] = grid::abs_max(&self.host, g, &self.u[c]).expect(failed);
            // The face values the next step will form from αf (without
            // one given, from the solver's own, whose face means the last
            // step ended on).
            let af = if alpha_f.len() == g.len() { alpha_f } else { &self.af };
            let (lo, hi) = face_extrema(&self.host, g, c, af).expect(failed);
            af_min = af_min.min(lo);
            af_max = af_max.max(hi);
        }
        if g.is_block() {
            // Every rank's extremes: the ranks take one step.
            let mut hi = [umax[0], umax[1], umax[2], af_max];
            self.host.reduce(ReduceV1::Max, &mut hi).expect(failed);
            let mut lo = [af_min];
            self.host.reduce(ReduceV1::Min, &mut lo).expect(failed);
            (umax, af_max, af_min) = ([hi[0], hi[1], hi[2]], hi[3], lo[0]);
        }
        let nu = self.scene.nu;
        let a_at = |af: f64| -> [f64; 3] { std::array::from_fn(|c| 2.0 * (nu / af) / (h[c] * h[c])) };
        let b: [f64; 3] = std::array::from_fn(|c| umax[c] / h[c]);
        let integrator = self.config.integrator;
        if integrator == Integrator::Heun && self.config.viscous == Viscous::Explicit {
            let (dt, viscous) = heun_limit(a_at(af_min), b);
            let name = if viscous {
                "fluid viscous limit at nu/alpha_f (Heun)"
            } else {
                "fluid convection-diffusion limit (Heun worst mode)"
            };
            return (cfl * dt, name.into());
        }
        let stages = integrator.stages();
        let (filtered, how) = match self.config.viscous {
            Viscous::Explicit => (false, "explicit viscous"),
            Viscous::Implicit => (true, "implicit viscous"),
        };
        let mut dt = scheme_limit(stages, filtered, a_at(af_min), 1.0, b);
        if af_max > af_min {
            dt = dt.min(scheme_limit(stages, filtered, a_at(af_max), af_max / af_min, b));
        }
        let name = format!(
            "fluid convection-diffusion limit ({}, {how}, worst mode)",
            integrator.label()
        );
        (cfl * dt, name)
    }
}

mesoflow_abi::export_plugin! {
    name = "vfns",
    models = [Registration::fluid::<Vfns>()],
}
