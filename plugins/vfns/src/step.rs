//! The time step by stages (see [`crate::scheme`]): one stage's explicit
//! pass, the implicit viscous filter of its increment (and the FFT
//! multipliers it shares with the projection), and the step that runs the
//! integrator's stages with a projection each.

use mesoflow_abi::{HostV2, PencilV1, PluginError, ReduceV1};
use mesoflow_fft::{pairs, pairs_mut, Complex64};

use crate::grid::{by_plane, cellwise, each_face, Grid, Target, V3};
use crate::kernel::{self, Around, Face, FaceAf, StageIn};
use crate::scheme::{stabiliser, Combine, Viscous};
use crate::{BlockSpectrum, Slot, Vfns};

impl Vfns {
    /// One stage of the integrator (see [`scheme`]) in one pass per
    /// component: the right-hand side
    /// r = −∇·(m ⊗ u) + S + αf g + b + ν (∇²u + ⅓ ∇(∇·u)) of the state in
    /// `from` (with self.u and the face αf `faf` of that state), and at once the
    /// stage value into `to`: m_{k−1} + Δt r (`Euler`),
    /// ½ (mⁿ + m_{k−1} + Δt r) (`Half`) or a mⁿ + b (m_{k−1} + Δt r)
    /// (`Mix`), mⁿ read from `to` itself when that is m (in place, at the
    /// same face) and from m otherwise. No right-hand-side array is kept.
    /// The sums are those of the right-hand side formed in full, then the
    /// viscous term added.
    #[allow(clippy::too_many_arguments)]
    fn stage(
        &mut self,
        from: Slot,
        to: Slot,
        combine: Combine,
        body: [f64; 3],
        ex: [&[f64]; 3],
        faf: FaceAf<'_>,
        dt: f64,
    ) -> Result<(), PluginError> {
        let g = self.g.clone();
        let grav = self.scene.gravity;
        let nu = self.scene.nu;
        Self::divergence(&self.host, &g, &self.u, &mut self.scal)?;
        g.exchange(&self.host, &mut self.scal)?;
        let Vfns {
            m: m0,
            m1,
            m2,
            u,
            scal: div,
            host,
            ..
        } = self;
        let (read, write, mn): (&V3, &mut V3, Option<&V3>) = match (from, to) {
            (Slot::M, Slot::M1) => (&*m0, m1, None),
            (Slot::M1, Slot::M) => (&*m1, m0, None),
            (Slot::M1, Slot::M2) => (&*m1, m2, Some(&*m0)),
            (Slot::M2, Slot::M) => (&*m2, m0, None),
            _ => return Err(PluginError::new(format!("no stage reads {from:?} into {to:?}"))),
        };
        let input = StageIn {
            m: read,
            u: &*u,
            faf,
            div: &*div,
            ex,
            grav,
            body,
            nu,
            h: g.h,
        };
        let host = &*host;
        stage_component::<0>(host, &g, &input, &mut write[0], mn.map(|v| &v[0][..]), combine, dt)?;
        stage_component::<1>(host, &g, &input, &mut write[1], mn.map(|v| &v[1][..]), combine, dt)?;
        stage_component::<2>(host, &g, &input, &mut write[2], mn.map(|v| &v[2][..]), combine, dt)?;
        Ok(())
    }

    /// `self.scal2` = the periodic convolution whose Fourier multiplier at
    /// the Laplacian eigenvalue λ is `mult(λ, 1/N)` (None: zero), applied
    /// to `self.scal` (overwritten: the transform's scratch).
    pub(crate) fn spectral<F: Fn(f64, f64) -> Option<f64> + Sync>(&mut self, mult: F) -> Result<(), PluginError> {
        if self.g.is_block() {
            return self.spectral_on_block(mult);
        }
        // A failed task (a panic caught by par_for) is reported, not lost.
        let failed = std::sync::atomic::AtomicBool::new(false);
        let par = |n: usize, f: &(dyn Fn(usize) + Sync)| {
            if self.host.par_for(n, f).is_err() {
                failed.store(true, std::sync::atomic::Ordering::Relaxed);
            }
        };
        let g = &self.g;
        let norm = 1.0 / g.len() as f64;
        let eig = &self.eig;
        self.fft
            .convolve(&mut self.scal, &mut self.spec, &mut self.scal2, &par, |[i, j, k], v| {
                let lam = eig[0][i] + eig[1][j] + eig[2][k];
                match mult(lam, norm) {
                    None => Complex64::new(0.0, 0.0),
                    Some(f) => v * f,
                }
            });
        if failed.into_inner() {
            return Err(PluginError::new("the fluid's FFT failed"));
        }
        Ok(())
    }

    /// [`Vfns::spectral`] on a block: the x transforms of its interior,
    /// the y and z transforms on whole lines in the spectrum's y and z
    /// pencils (the host's transposes), the multiplier there, and back:
    /// the passes of the whole box's `Fft3::convolve` line by line, the
    /// same products, so the same bits. `self.scal2`'s ghosts are filled.
    fn spectral_on_block<F: Fn(f64, f64) -> Option<f64>>(&mut self, mult: F) -> Result<(), PluginError> {
        let Vfns {
            g,
            host,
            fft,
            eig,
            scal,
            scal2,
            spec,
            pencils,
            ..
        } = self;
        let Some(BlockSpectrum { real, ys, zs, z }) = pencils.as_mut() else {
            return Err(PluginError::new("a block without its pencils"));
        };
        let a = crate::spectral_array(fft, g.global);
        let tr = |from: PencilV1, to: PencilV1, src: &[Complex64], dst: &mut [Complex64]| {
            host.transpose(
                a,
                from,
                to,
                pairs(src).as_flattened(),
                pairs_mut(dst).as_flattened_mut(),
            )
        };
        let norm = 1.0 / g.global.iter().product::<usize>() as f64;
        g.interior_of(scal, real);
        fft.x_lines(real, spec);
        tr(PencilV1::X, PencilV1::Y, spec, ys)?;
        fft.lines(1, true, ys);
        tr(PencilV1::Y, PencilV1::Z, ys, zs)?;
        fft.lines(2, true, zs);
        // This rank's part of the z pencil: (x, y) columns of whole z lines.
        let ([ox, oy, _], [bx, _, nz]) = (z.offset, z.len);
        for (col, line) in zs.chunks_exact_mut(nz.max(1)).enumerate() {
            let (i, j) = (ox + col % bx.max(1), oy + col / bx.max(1));
            for (k, v) in line.iter_mut().enumerate() {
                let lam = eig[0][i] + eig[1][j] + eig[2][k];
                *v = match mult(lam, norm) {
                    None => Complex64::new(0.0, 0.0),
                    Some(f) => *v * f,
                };
            }
        }
        fft.lines(2, false, zs);
        tr(PencilV1::Z, PencilV1::Y, zs, ys)?;
        fft.lines(1, false, ys);
        tr(PencilV1::Y, PencilV1::X, ys, spec)?;
        fft.x_lines_inverse(spec, real);
        g.set_interior(real, scal2);
        g.exchange(host, scal2)
    }

    /// `self.scal2` = H `self.scal`, the implicit viscous filter
    /// Ĥ = [`stabiliser`](x̃) at x̃ = −c λ (c = Δt ν̃), exact on the
    /// periodic mesh.
    fn helmholtz(&mut self, c: f64) -> Result<(), PluginError> {
        self.spectral(|lam, norm| Some(norm * stabiliser(-c * lam)))
    }

    /// The implicit increment filter of a stage: `to` = ref + H (to − ref)
    /// per component, in place (see [`scheme`]).
    fn filter(&mut self, to: Slot, reference: Slot, c: f64) -> Result<(), PluginError> {
        let (host, g) = (self.host, self.g.clone());
        for comp in 0..3 {
            {
                let (t, r, d) = self.pair(to, reference)?;
                cellwise(&host, &g, d, [&t[comp], &r[comp]], |_, [t, r]| t - r)?;
            }
            self.helmholtz(c)?;
            let h = std::mem::take(&mut self.scal2);
            {
                let (t, r, _) = self.pair(to, reference)?;
                cellwise(&host, &g, &mut t[comp], [&r[comp], &h], |_, [r, h]| r + h)?;
            }
            self.scal2 = h;
        }
        Ok(())
    }

    /// The stage value a filter writes, its reference, and `self.scal`.
    fn pair(&mut self, to: Slot, reference: Slot) -> Result<(&mut V3, &V3, &mut Vec<f64>), PluginError> {
        let Vfns { m, m1, m2, scal, .. } = self;
        Ok(match (to, reference) {
            (Slot::M1, Slot::M) => (m1, &*m, scal),
            (Slot::M, Slot::M1) => (m, &*m1, scal),
            (Slot::M2, Slot::M1) => (m2, &*m1, scal),
            _ => return Err(PluginError::new(format!("no stage filters {to:?} about {reference:?}"))),
        })
    }

    /// The step from αf_old to αf_new: the integrator's stages (see
    /// [`scheme`]), each with the implicit viscous filter if asked and a
    /// projection, the mean momentum held if asked, the fields the
    /// particles read and the monitors.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn step_with(
        &mut self,
        af_old: &[f64],
        af_new: &[f64],
        ex: [&[f64]; 3],
        d_target: Target<'_>,
        body: [f64; 3],
        dt: f64,
        remove_mean_momentum: bool,
    ) -> Result<(Vec<f64>, [f64; 3]), PluginError> {
        let g = self.g.clone();
        let stages = self.config.integrator.stages();
        let implicit = self.config.viscous == Viscous::Implicit;
        let accumulate = !self.gacc.is_empty();
        // The filter at x̃ = Δt ν̃ |λ| with ν̃ = ν/αf,min over the step: at
        // least the diffusivity ν/αf of every face, so every diffusive mode
        // is damped.
        let c = if implicit {
            let parts = crate::grid::per_plane(&self.host, &g, |k| {
                g.runs(k).fold(f64::INFINITY, |m, r| {
                    af_old[r.clone()].iter().chain(&af_new[r]).fold(m, |m, a| m.min(*a))
                })
            })?;
            let af_min = parts.into_iter().fold(f64::INFINITY, f64::min);
            let af_min = crate::grid::over_ranks(&self.host, &g, ReduceV1::Min, af_min)?;
            dt * self.scene.nu / af_min
        } else {
            0.0
        };
        let last = stages.len() - 1;
        for (k, st) in stages.iter().enumerate() {
            let from = [Slot::M, Slot::M1, Slot::M2][k];
            let to = match k {
                0 if last > 0 => Slot::M1,
                _ if k == last => Slot::M,
                _ => Slot::M2,
            };
            // The state read, at its time: its face αf and velocity.
            let faf = FaceAf {
                old: af_old,
                new: af_new,
                w: st.reads_at,
            };
            Self::velocity_from(&self.host, &g, from.of(&self.m, &self.m1, &self.m2), faf, &mut self.u)?;
            self.exchange_u()?;
            self.stage(from, to, st.combine, body, ex, faf, dt)?;
            let reference = if k == 0 { Slot::M } else { Slot::M1 };
            if implicit {
                self.filter(to, reference, c)?;
            }
            // The potential applied so far, in units of Δt ∇ (P₁ = φ₁):
            // the stage carries b P_{k−1} over and filters it about P₁,
            // P_k = P₁ + H (b P_{k−1} − P₁), then adds its own projection's.
            if accumulate && k > 0 {
                let b = st.combine.weights().1;
                {
                    let prev = if k == 1 { &self.phi1 } else { &self.gacc };
                    cellwise(&self.host, &g, &mut self.scal, [prev, &self.phi1], |_, [p, p1]| {
                        b * p - p1
                    })?;
                }
                if implicit {
                    self.helmholtz(c)?;
                } else {
                    self.scal2.clone_from(&self.scal);
                }
                cellwise(
                    &self.host,
                    &g,
                    &mut self.gacc,
                    [&self.phi1, &self.scal2],
                    |_, [p1, h]| p1 + h,
                )?;
            }
            self.project(to, d_target, if k == last { 1.0 } else { dt })?;
            if k == 0 {
                self.phi1.clone_from(&self.scal2);
            } else if accumulate {
                let w = if k == last { 1.0 / dt } else { 1.0 };
                cellwise(&self.host, &g, &mut self.gacc, [&self.scal2], |a, [phi]| a + w * phi)?;
            }
        }
        // Hold the mean momentum at zero if asked.
        let mut applied = body;
        if remove_mean_momentum {
            for c in 0..3 {
                let mc = &self.m[c];
                let mean = crate::grid::box_sum(&self.host, &g, |i| mc[i])? / g.global.iter().product::<usize>() as f64;
                cellwise(&self.host, &g, &mut self.m[c], [], |v, []| v - mean)?;
                applied[c] -= mean / dt;
            }
        }
        let faf = FaceAf {
            old: af_old,
            new: af_new,
            w: 1.0,
        };
        Self::velocity_from(&self.host, &g, &self.m, faf, &mut self.u)?;
        self.exchange_u()?;

        // Effective pressure gradient over the step: ρf ∇P, which for
        // explicit Heun is ρf (½ ∇φ1 + ∇ψ/Δt).
        let g = self.g.clone();
        let rf = self.scene.rho_f;
        {
            let (p1, psi, acc) = (&self.phi1, &self.scal2, &self.gacc);
            for (c, out) in self.grad_p.iter_mut().enumerate() {
                if accumulate {
                    each_face(&self.host, &g, c, out, false, [acc], |a, l| rf * (a[0] - l[0]) / g.h[c])?;
                } else {
                    each_face(&self.host, &g, c, out, false, [p1, psi], |a, l| {
                        rf * (0.5 * (a[0] - l[0]) + (a[1] - l[1]) / dt) / g.h[c]
                    })?;
                }
            }
        }
        for c in 0..3 {
            self.div_sigma[c].fill(0.0);
        }
        self.add_viscous(rf)?;
        // The fields the particles read, with their ghosts on a block.
        for c in 0..3 {
            g.exchange(&self.host, &mut self.grad_p[c])?;
            g.exchange(&self.host, &mut self.div_sigma[c])?;
        }
        self.max_div = self.max_divergence_error(d_target)?;
        let (ke, umax) = self.ke_and_rate()?;
        Ok((vec![ke, self.max_div, umax * dt], applied))
    }
}

/// How a stage value is formed (see [`Combine`]), as a type parameter so
/// that the loop over a row carries no branch: `EULER`, `HALF`, `MIX`
/// with mⁿ in the written array, `MIX_MN` with mⁿ from its own array.
const EULER: u8 = 0;
const HALF: u8 = 1;
const MIX: u8 = 2;
const MIX_MN: u8 = 3;

/// The stage's writer of one component's faces.
struct Write<'a, 'b, const C: usize, const K: u8, const EX: bool> {
    input: &'a StageIn<'b>,
    m: &'a [f64],
    mn: &'a [f64],
    weights: (f64, f64),
    dt: f64,
}

impl<const C: usize, const K: u8, const EX: bool> Write<'_, '_, C, K, EX> {
    /// The stage value at a face from its right-hand side `r`, the state
    /// read `m` and mⁿ (`old`, from the written array or its own).
    #[inline(always)]
    fn value(&self, w: f64, m: f64, mn: f64, r: f64) -> f64 {
        let ((a, b), dt) = (self.weights, self.dt);
        match K {
            EULER => m + dt * r,
            HALF => 0.5 * (w + m + dt * r),
            MIX => a * w + b * (m + dt * r),
            _ => a * mn + b * (m + dt * r),
        }
    }
}

impl<const C: usize, const K: u8, const EX: bool> Face for Write<'_, '_, C, K, EX> {
    #[inline(always)]
    fn face<A: Around>(&mut self, w: &mut f64, nb: &A) {
        let r = match self.input.faf.mode() {
            kernel::AT_OLD => kernel::rhs::<C, EX, { kernel::AT_OLD }, A>(self.input, nb),
            kernel::AT_NEW => kernel::rhs::<C, EX, { kernel::AT_NEW }, A>(self.input, nb),
            _ => kernel::rhs::<C, EX, { kernel::BETWEEN }, A>(self.input, nb),
        };
        let mn = if K == MIX_MN { nb.at(self.mn, [0; 3]) } else { 0.0 };
        *w = self.value(*w, nb.at(self.m, [0; 3]), mn, r);
    }

    /// The right-hand sides of a run of faces first, into a local buffer
    /// (which nothing else can alias, so the loop along x vectorises),
    /// then the stage values. The face αf's form is chosen once per row.
    #[inline(always)]
    fn inside(&mut self, w: &mut [f64], from: usize, shift: [[isize; 3]; 3]) {
        match self.input.faf.mode() {
            kernel::AT_OLD => self.inside_as::<{ kernel::AT_OLD }>(w, from, shift),
            kernel::AT_NEW => self.inside_as::<{ kernel::AT_NEW }>(w, from, shift),
            _ => self.inside_as::<{ kernel::BETWEEN }>(w, from, shift),
        }
    }
}

impl<const C: usize, const K: u8, const EX: bool> Write<'_, '_, C, K, EX> {
    /// [`Face::inside`] with the face αf's form `M`.
    #[inline(always)]
    fn inside_as<const M: u8>(&mut self, w: &mut [f64], from: usize, shift: [[isize; 3]; 3]) {
        let mut r = [0.0f64; kernel::RUN];
        for (chunk, w) in w.chunks_mut(kernel::RUN).enumerate() {
            let start = from + chunk * kernel::RUN;
            let r = &mut r[..w.len()];
            for (t, r) in r.iter_mut().enumerate() {
                *r = kernel::rhs::<C, EX, M, _>(self.input, &kernel::inside(shift, start + t));
            }
            let m = &self.m[start..start + w.len()];
            if K == MIX_MN {
                let mn = &self.mn[start..start + w.len()];
                for (((w, m), r), mn) in w.iter_mut().zip(m).zip(&*r).zip(mn) {
                    *w = self.value(*w, *m, *mn, *r);
                }
            } else {
                for ((w, m), r) in w.iter_mut().zip(m).zip(&*r) {
                    *w = self.value(*w, *m, 0.0, *r);
                }
            }
        }
    }
}

/// One component of a stage: every face's right-hand side and at once its
/// stage value into `out` (see [`Vfns::stage`]), plane by plane.
fn stage_component<const C: usize>(
    host: &HostV2,
    g: &Grid,
    input: &StageIn<'_>,
    out: &mut [f64],
    mn: Option<&[f64]>,
    combine: Combine,
    dt: f64,
) -> Result<(), PluginError> {
    let ex = !input.ex[C].is_empty();
    let k = match (combine, mn) {
        (Combine::Euler, _) => EULER,
        (Combine::Half, None) => HALF,
        (Combine::Mix(..), None) => MIX,
        (Combine::Mix(..), Some(_)) => MIX_MN,
        (Combine::Half, Some(_)) => return Err(PluginError::new("a half stage reads m^n from the array it writes")),
    };
    type Run = fn(&HostV2, &Grid, &StageIn<'_>, &mut [f64], Option<&[f64]>, Combine, f64) -> Result<(), PluginError>;
    let run: Run = match (k, ex) {
        (EULER, false) => run::<C, EULER, false>,
        (EULER, true) => run::<C, EULER, true>,
        (HALF, false) => run::<C, HALF, false>,
        (HALF, true) => run::<C, HALF, true>,
        (MIX, false) => run::<C, MIX, false>,
        (MIX, true) => run::<C, MIX, true>,
        (_, false) => run::<C, MIX_MN, false>,
        (_, true) => run::<C, MIX_MN, true>,
    };
    run(host, g, input, out, mn, combine, dt)
}

/// [`stage_component`] with the stage's form and the exchange source fixed.
fn run<const C: usize, const K: u8, const EX: bool>(
    host: &HostV2,
    g: &Grid,
    input: &StageIn<'_>,
    out: &mut [f64],
    mn: Option<&[f64]>,
    combine: Combine,
    dt: f64,
) -> Result<(), PluginError> {
    // The stage writes an array it does not read around the face.
    by_plane(host, g, out, |_| Write::<C, K, EX> {
        input,
        m: &input.m[C],
        mn: mn.unwrap_or(&[]),
        weights: combine.weights(),
        dt,
    })
}
