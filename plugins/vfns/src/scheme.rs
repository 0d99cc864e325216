//! The time integrators: Heun's RK2 and the three-stage SSP-RK3 in
//! Shu–Osher form, with the viscous term explicit or through the implicit
//! increment filter; the one table both the solver and its stability
//! limit read, so the limit is that of the scheme that runs.
//!
//! Stage k forms, from the state it reads (m_{k−1}, with m_0 = mⁿ), the
//! explicit stage value
//!
//! ```text
//! e_k = a_k mⁿ + b_k (m_{k−1} + Δt r(m_{k−1}))
//! ```
//!
//! (r the whole right-hand side, the viscous term ν∇²(m/αf) + ⅓ν∇(∇·u)
//! included). With the implicit viscous term the stage value is then
//!
//! ```text
//! m_k = ref_k + H (e_k − ref_k),   ref_1 = mⁿ,  ref_k = m_1 (k ≥ 2),
//! Ĥ(k) = (1 + x̃)/(1 + x̃ + x̃²),  x̃ = Δt ν̃ |λ(k)|,  ν̃ = ν/αf,min
//! ```
//!
//! and projected: a rational function of the constant-coefficient
//! Laplacian applied to the stage's increment, exact on the periodic mesh
//! through the FFT and the discrete Laplacian's eigenvalues λ(k) the
//! projection already uses (one forward and one inverse transform per
//! component and stage). With H = I it is the explicit scheme. Why this
//! form:
//!
//! * **Order two is kept.** Ĥ = 1 − x̃² + O(x̃³): for a resolved mode the
//!   filter changes an increment of size O(Δt) by O(Δt³), so the local
//!   error stays O(Δt³) on the full variable-αf viscous term that the
//!   explicit stages carry, whatever ν̃. The Crank–Nicolson-like
//!   (I − ½ Δt ν̃ ∇²)⁻¹ does not: it changes the increment by O(Δt²) and
//!   the scheme falls to first order (test
//!   `a_first_order_filter_would_lose_an_order`).
//! * **Every diffusive mode is damped at any Δt.** For x̃ → ∞, Ĥ x̃ → 1, so
//!   the first stage's Euler step of a stiff mode lands near zero instead
//!   of at 1 − x: with ν̃ ≥ ν/αf on every face, |A| < 1 for pure diffusion at
//!   every Δt (test `pure_diffusion_decays_at_any_step`), and RK3's
//!   amplification follows e^(−x) closely up to x ≈ 4 (0.333, 0.114, 0.017
//!   at x = 1, 2, 4 against 0.368, 0.135, 0.018).
//! * What is left is convection: central differences put its eigenvalues
//!   on the imaginary axis, where Heun is never stable alone (it needs the
//!   viscous damping), while SSP-RK3 is stable up to |Δt β| ≤ √3. The
//!   limit is computed mode by mode from the amplification of the scheme
//!   that runs ([`crate::limit::scheme_limit`]).

use mesoflow_fft::Complex64;

/// How a stage combines mⁿ and the Euler step of the state it reads:
/// `Euler` e = m_{k−1} + Δt r; `Half` e = ½ (mⁿ + m_{k−1} + Δt r) (Heun's
/// second stage, in the order of its sums); `Mix(a, b)`
/// e = a mⁿ + b (m_{k−1} + Δt r).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Combine {
    /// m_{k−1} + Δt r.
    Euler,
    /// ½ (mⁿ + m_{k−1} + Δt r).
    Half,
    /// a mⁿ + b (m_{k−1} + Δt r).
    Mix(f64, f64),
}

impl Combine {
    /// (a, b) of e = a mⁿ + b (m_{k−1} + Δt r).
    pub fn weights(self) -> (f64, f64) {
        match self {
            Combine::Euler => (0.0, 1.0),
            Combine::Half => (0.5, 0.5),
            Combine::Mix(a, b) => (a, b),
        }
    }
}

/// One stage: its combination and the time (a fraction of Δt) of the state
/// it reads, at which αf is taken for that state's velocity and faces.
#[derive(Clone, Copy, Debug)]
pub struct Stage {
    /// How the stage value is formed.
    pub combine: Combine,
    /// Time of the state the stage reads, as a fraction of the step.
    pub reads_at: f64,
}

/// The integrators a case can choose (`integrator`).
#[derive(serde::Deserialize, serde::Serialize, Clone, Copy, PartialEq, Eq, Debug)]
#[serde(rename_all = "kebab-case")]
pub enum Integrator {
    /// Heun's RK2: two stages, two projections.
    Heun,
    /// Shu & Osher's SSP-RK3: three stages, three projections; stable on
    /// the imaginary axis up to √3.
    Rk3,
}

/// How the viscous term is advanced (`viscous`).
#[derive(serde::Deserialize, serde::Serialize, Clone, Copy, PartialEq, Eq, Debug)]
#[serde(rename_all = "kebab-case")]
pub enum Viscous {
    /// In the explicit stages only: Δt bounded by the viscous limit.
    Explicit,
    /// Explicit stages with the implicit increment filter.
    Implicit,
}

/// The filter's multiplier Ĥ(x̃) = (1 + x̃)/(1 + x̃ + x̃²) at
/// x̃ = Δt ν̃ |λ| ≥ 0.
#[inline]
pub fn stabiliser(xt: f64) -> f64 {
    (1.0 + xt) / (1.0 + xt + xt * xt)
}

impl Integrator {
    /// The stages.
    pub fn stages(self) -> &'static [Stage] {
        const HEUN: [Stage; 2] = [
            Stage {
                combine: Combine::Euler,
                reads_at: 0.0,
            },
            Stage {
                combine: Combine::Half,
                reads_at: 1.0,
            },
        ];
        const RK3: [Stage; 3] = [
            Stage {
                combine: Combine::Euler,
                reads_at: 0.0,
            },
            Stage {
                combine: Combine::Mix(0.75, 0.25),
                reads_at: 1.0,
            },
            Stage {
                combine: Combine::Mix(1.0 / 3.0, 2.0 / 3.0),
                reads_at: 0.5,
            },
        ];
        match self {
            Integrator::Heun => &HEUN,
            Integrator::Rk3 => &RK3,
        }
    }

    /// Its name in the limit's report.
    pub fn label(self) -> &'static str {
        match self {
            Integrator::Heun => "Heun",
            Integrator::Rk3 => "SSP-RK3",
        }
    }
}

/// |A|² of one Fourier mode over one step of `stages`: the explicit
/// right-hand side has the eigenvalue z/Δt (z = Δt(−α + iβ)); the filter,
/// if `filtered`, is taken at x̃ = Δt α̃. Follows the stages exactly as the
/// solver runs them (projections act on another subspace and drop out).
pub fn amplification2(stages: &[Stage], filtered: bool, z: Complex64, xt: f64) -> f64 {
    amplification(stages, filtered, z, xt).norm_sqr()
}

/// The amplification A itself (see [`amplification2`]).
pub fn amplification(stages: &[Stage], filtered: bool, z: Complex64, xt: f64) -> Complex64 {
    amplification_with(stages, if filtered { stabiliser(xt) } else { 1.0 }, z)
}

/// The amplification with the filter's multiplier given: `h` = Ĥ(x̃).
fn amplification_with(stages: &[Stage], h: f64, z: Complex64) -> Complex64 {
    let one = Complex64::new(1.0, 0.0);
    let (mut prev, mut first) = (one, one);
    for (k, s) in stages.iter().enumerate() {
        let (a, b) = s.combine.weights();
        let e = one * a + (prev + z * prev) * b;
        let reference = if k == 0 { one } else { first };
        let cur = reference + (e - reference) * h;
        if k == 0 {
            first = cur;
        }
        prev = cur;
    }
    prev
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The explicit tables reproduce the textbook amplification
    /// polynomials: 1 + z + z²/2 (Heun) and 1 + z + z²/2 + z³/6 (RK3).
    #[test]
    fn the_explicit_tables_are_heun_and_ssp_rk3() {
        for z in [
            Complex64::new(-0.3, 0.7),
            Complex64::new(-1.9, 0.1),
            Complex64::new(0.0, 1.5),
        ] {
            let heun = 1.0 + z + z * z / 2.0;
            let rk3 = heun + z * z * z / 6.0;
            let a2 = amplification2(Integrator::Heun.stages(), false, z, 0.0);
            let a3 = amplification2(Integrator::Rk3.stages(), false, z, 0.0);
            assert!((a2 - heun.norm_sqr()).abs() < 1e-14, "{z}: {a2}");
            assert!((a3 - rk3.norm_sqr()).abs() < 1e-14, "{z}: {a3}");
        }
    }

    /// The one-step error against e^z of a mode whose filter rate is 1.5
    /// times its explicit diffusion rate (ν̃ = 1.5 ν/αf), at Δt and Δt/2,
    /// with the multiplier `h(x̃)`.
    fn error_ratio(int: Integrator, h: &dyn Fn(f64) -> f64) -> f64 {
        let lam = Complex64::new(-1.0, 2.0);
        let err = |dt: f64| {
            let z = lam * dt;
            (amplification_with(int.stages(), h(1.5 * dt), z) - z.exp()).norm()
        };
        err(1e-2) / err(5e-3)
    }

    /// The filter keeps second order: the local error falls as Δt³
    /// (ratio 8 for Δt halved) for both integrators, and the error of the
    /// amplification the limit analyses is the same.
    #[test]
    fn the_filter_keeps_the_local_error_third_order() {
        for int in [Integrator::Heun, Integrator::Rk3] {
            let ratio = error_ratio(int, &stabiliser);
            assert!(
                (ratio - 8.0).abs() < 0.3,
                "{int:?}: error ratio {ratio} for Δt halved (8 = third order)"
            );
            let z = Complex64::new(-1e-2, 2e-2);
            let a = amplification(int.stages(), true, z, 1.5e-2);
            assert!((a - z.exp()).norm() < 1e-5, "{int:?}: {a} against {}", z.exp());
        }
    }

    /// Why the filter is not (I − ½ Δt ν̃ ∇²)⁻¹: with it the local error
    /// falls only as Δt² (ratio 4), i.e. the scheme is first order.
    #[test]
    fn a_first_order_filter_would_lose_an_order() {
        for int in [Integrator::Heun, Integrator::Rk3] {
            let ratio = error_ratio(int, &|x| 1.0 / (1.0 + 0.5 * x));
            assert!((ratio - 4.0).abs() < 0.3, "{int:?}: error ratio {ratio}");
        }
    }

    /// Pure diffusion decays at every step, up to x = 10⁶, with the
    /// filter's rate 1, 1.5 or 3 times the explicit one (ν̃ ≥ ν/αf), where
    /// the explicit schemes grow beyond x = 2 (Heun) and 2.51 (RK3).
    #[test]
    fn pure_diffusion_decays_at_any_step() {
        for int in [Integrator::Heun, Integrator::Rk3] {
            for kappa in [1.0, 1.5, 3.0] {
                for i in 0..=900 {
                    let x = 10f64.powf(-3.0 + i as f64 / 100.0);
                    let a2 = amplification2(int.stages(), true, Complex64::new(-x, 0.0), kappa * x);
                    assert!(a2 < 1.0, "{int:?} κ = {kappa}: |A|² = {a2} at x = {x}");
                }
            }
            let explicit = amplification2(int.stages(), false, Complex64::new(-2.6, 0.0), 0.0);
            assert!(explicit > 1.0, "{int:?}: explicit |A|² = {explicit} at x = 2.6");
        }
    }
}
