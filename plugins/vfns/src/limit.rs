//! Heun's stable step on the periodic mesh: the exact worst-mode limit of
//! central convection and diffusion, and the same for every scheme of
//! [`crate::scheme`] from its own amplification.

use crate::scheme::{amplification2, Stage};
use mesoflow_fft::Complex64;

/// Heun's stable step for central convection and diffusion on a periodic
/// mesh, and whether it is the purely viscous one.
///
/// A Fourier mode of angles θ_c has the eigenvalue −α + iβ with
/// α = Σ a_c (1 − cos θ_c) (diffusion, a_c = 2ν/h_c²) and
/// β = Σ b_c sin θ_c (convection, b_c = |u_c|/h_c). With z = Δt(−α + iβ),
/// x = Δt α, y = Δt β and q = x (2 − x), Heun's amplification
/// R = 1 + z + z²/2 has |R|² − 1 = (y⁴ − 2 q y² − q (4 − q))/4, so the mode
/// is stable iff x ≤ 2 and y² ≤ q + 2√q. On the imaginary axis (q = 0) no
/// step is stable: convection needs enough viscous damping. Along each
/// mode's ray the stable steps form an interval from 0 (y² is convex and
/// q + 2√q concave in Δt), so any fraction of the limit is stable too.
///
/// For a given α the worst mode has the largest β: the upper boundary of
/// the set of (α, β), a Minkowski sum of three half-ellipses, traced by
/// equal slopes, θ_c = atan2(b_c sin ψ, a_c cos ψ) for ψ in (0, π). The
/// limit is the smallest mode limit along that curve: sampled in ψ, then
/// refined by golden-section search around the smallest sample.
pub fn heun_limit(a: [f64; 3], b: [f64; 3]) -> (f64, bool) {
    let viscous = 1.0 / (a[0] + a[1] + a[2]); // x = 2 at θ = π in every direction
    if b.iter().all(|v| *v == 0.0) {
        return (viscous, true);
    }
    // The stable step of the mode on the boundary at ψ.
    let mode = |psi: f64| -> f64 {
        let (al, be) = boundary_mode(a, b, psi);
        if al <= 0.0 {
            return if be > 0.0 { 0.0 } else { f64::INFINITY };
        }
        // The root in x of r² x² = q + 2√q, q = x (2 − x), r = β/α: the
        // left side minus the right is negative just above 0 and 4r² ≥ 0
        // at x = 2. Halving from 2 brackets it (the root can be tiny for a
        // long-wave mode of a nearly still fluid), then bisection to
        // rounding.
        let r2 = (be / al) * (be / al);
        let stable = |x: f64| {
            let q = x * (2.0 - x);
            r2 * x * x <= q + 2.0 * q.sqrt()
        };
        let mut hi = 2.0f64;
        while hi > f64::MIN_POSITIVE && !stable(0.5 * hi) {
            hi *= 0.5;
        }
        let mut lo = 0.5 * hi;
        for _ in 0..64 {
            let x = 0.5 * (lo + hi);
            if stable(x) {
                lo = x;
            } else {
                hi = x;
            }
        }
        lo / al
    };
    let best = worst_on_boundary(&mode);
    let dt = best.min(viscous);
    (dt, dt >= viscous * (1.0 - 1e-9))
}

/// The stable step of a scheme of [`crate::scheme`] for central convection
/// and diffusion on a periodic mesh: the largest Δt at which no Fourier
/// mode grows, from the scheme's own amplification
/// ([`amplification2`]). `a` and `b` are as in [`heun_limit`] (the
/// explicit diffusion, a_c = 2ν_e/h_c², and convection, b_c = |u_c|/h_c);
/// the filter, if `filtered`, acts on each mode at `kappa` times its
/// explicit diffusion rate. The worst modes are sought on the same
/// boundary curve as Heun's; along each mode's ray the first growing step
/// is bracketed by halving or doubling from the mode's time scale
/// 1/(α + β) and found by bisection. A mode that grows at no step up to 2⁴⁰ of its time scale (the
/// implicit scheme's diffusion alone) has no limit: infinity.
pub fn scheme_limit(stages: &[Stage], filtered: bool, a: [f64; 3], kappa: f64, b: [f64; 3]) -> f64 {
    let mode = |psi: f64| -> f64 {
        let (al, be) = boundary_mode(a, b, psi);
        if al + be <= 0.0 {
            return f64::INFINITY;
        }
        let grows =
            |dt: f64| amplification2(stages, filtered, Complex64::new(-al * dt, be * dt), kappa * al * dt) > 1.0;
        let scale = 1.0 / (al + be);
        // Bracket the first growing step from the mode's time scale: down
        // by halving while it grows (to 2⁻³⁰ of the scale), else up by
        // doubling (to 2⁴⁰); then bisect to 2⁻⁴⁰ of the bracket.
        let (mut lo, mut hi) = (scale, scale);
        if grows(scale) {
            while grows(lo) {
                hi = lo;
                lo *= 0.5;
                if lo < scale * 2f64.powi(-30) {
                    return lo;
                }
            }
        } else {
            while !grows(hi) {
                lo = hi;
                hi *= 2.0;
                if hi > scale * 2f64.powi(40) {
                    return f64::INFINITY;
                }
            }
        }
        for _ in 0..40 {
            let mid = 0.5 * (lo + hi);
            if grows(mid) {
                hi = mid;
            } else {
                lo = mid;
            }
        }
        lo
    };
    worst_on_boundary(&mode)
}

/// The mode (α, β) at ψ on the upper boundary of the set of modes, the
/// curve of [`heun_limit`]: θ_c = atan2(b_c sin ψ, a_c cos ψ).
fn boundary_mode(a: [f64; 3], b: [f64; 3], psi: f64) -> (f64, f64) {
    let (sp, cp) = psi.sin_cos();
    let (mut al, mut be) = (0.0, 0.0);
    for c in 0..3 {
        let th = (b[c] * sp).atan2(a[c] * cp);
        let half = (0.5 * th).sin();
        al += a[c] * 2.0 * half * half; // 1 − cos θ without cancellation
        be += b[c] * th.sin();
    }
    (al, be)
}

/// The smallest of `mode(ψ)` over ψ in (0, π): sampled at 63 points, then
/// refined by golden-section search on the bracket around the smallest
/// sample (the mode limits along the boundary curve of [`heun_limit`]).
fn worst_on_boundary(mode: &dyn Fn(f64) -> f64) -> f64 {
    const N: usize = 64;
    let (mut best, mut at) = (f64::INFINITY, 0);
    for k in 1..N {
        let v = mode(std::f64::consts::PI * k as f64 / N as f64);
        if v < best {
            (best, at) = (v, k);
        }
    }
    // Golden section on the bracket around the smallest sample.
    let h = std::f64::consts::PI / N as f64;
    let (mut lo, mut hi) = ((at as f64 - 1.0) * h, (at as f64 + 1.0) * h);
    let g = 0.5 * (5f64.sqrt() - 1.0);
    let (mut c, mut d) = (hi - g * (hi - lo), lo + g * (hi - lo));
    let (mut fc, mut fd) = (mode(c), mode(d));
    for _ in 0..60 {
        if fc < fd {
            (hi, d, fd) = (d, c, fc);
            c = hi - g * (hi - lo);
            fc = mode(c);
        } else {
            (lo, c, fc) = (c, d, fd);
            d = lo + g * (hi - lo);
            fd = mode(d);
        }
    }
    best.min(fc).min(fd)
}

#[cfg(test)]
mod tests {
    use super::{heun_limit, scheme_limit};
    use crate::scheme::{amplification2, Integrator};
    use mesoflow_fft::Complex64;

    /// The largest `amp(α, β)` over the modes of an n³ periodic mesh
    /// (α = Σ a_c (1 − cos θ_c), β = Σ b_c sin θ_c).
    fn worst_mode(n: usize, a: [f64; 3], b: [f64; 3], amp: &dyn Fn(f64, f64) -> f64) -> f64 {
        let mut w: f64 = 0.0;
        for i in 0..=n / 2 {
            for j in 0..=n / 2 {
                for k in 0..=n / 2 {
                    let th = [i, j, k].map(|m| 2.0 * std::f64::consts::PI * m as f64 / n as f64);
                    let al: f64 = (0..3).map(|c| a[c] * (1.0 - th[c].cos())).sum();
                    let be: f64 = (0..3).map(|c| b[c] * th[c].sin()).sum();
                    w = w.max(amp(al, be));
                }
            }
        }
        w
    }

    /// Heun's |R(z)|² for z = Δt(−α + iβ), evaluated directly.
    fn amp2(x: f64, y: f64) -> f64 {
        let (re, im) = (1.0 - x + 0.5 * (x * x - y * y), y - x * y);
        re * re + im * im
    }

    /// A fluid at rest to rounding (velocities ~1e-17) is limited by
    /// viscosity alone, not by a spurious zero.
    #[test]
    fn a_nearly_still_fluid_has_the_viscous_limit() {
        let (dt, viscous) = heun_limit([2.0; 3], [1e-17, 3e-18, 0.0]);
        assert!(viscous && (dt - 1.0 / 6.0).abs() < 1e-15, "{dt} {viscous}");
    }

    /// The limit against a brute-force scan of the modes of a 64³ mesh:
    /// no mode grows at the limit, and some mode grows just above it.
    #[test]
    fn the_limit_is_the_worst_mode_of_a_brute_force_scan() {
        for (a, b) in [
            ([2.0, 2.0, 2.0], [0.0, 0.0, 0.0]),
            ([2.0, 2.0, 2.0], [46.3, 0.0, 0.0]),
            ([2.0, 2.0, 2.0], [10.0, 10.0, 10.0]),
            ([0.5, 2.0, 8.0], [3.0, 0.1, 20.0]),
            ([2e-3, 2e-3, 2e-3], [1.0, 0.5, 0.0]),
        ] {
            let (dt, _) = heun_limit(a, b);
            let worst = |dt: f64| worst_mode(64, a, b, &|al, be| amp2(dt * al, dt * be));
            assert!(
                worst(dt) <= 1.0 + 1e-12,
                "{a:?} {b:?}: |R|² = {} at the limit {dt}",
                worst(dt)
            );
            assert!(
                worst(1.05 * dt) > 1.0,
                "{a:?} {b:?}: no mode grows at 1.05 x the limit {dt}"
            );
        }
    }

    /// [`scheme_limit`] against a brute-force scan of the modes of a 48³
    /// mesh, for each integrator explicit and filtered, with the filter's
    /// rate 1 and 1.4 times the explicit one: no mode grows at the limit,
    /// and some mode grows at 1.05 times it.
    #[test]
    fn the_scheme_limit_is_the_worst_mode_of_a_brute_force_scan() {
        for int in [Integrator::Heun, Integrator::Rk3] {
            for filtered in [false, true] {
                for kappa in [1.0, 1.4] {
                    for (a, b) in [
                        ([2.0, 2.0, 2.0], [46.3, 0.0, 0.0]),
                        ([2.0, 2.0, 2.0], [10.0, 10.0, 10.0]),
                        ([0.5, 2.0, 8.0], [3.0, 0.1, 20.0]),
                        ([20.7, 20.7, 20.7], [52.8, 31.2, 31.2]),
                    ] {
                        let dt = scheme_limit(int.stages(), filtered, a, kappa, b);
                        let worst = |dt: f64| {
                            worst_mode(48, a, b, &|al, be| {
                                let z = Complex64::new(-dt * al, dt * be);
                                amplification2(int.stages(), filtered, z, kappa * dt * al)
                            })
                        };
                        let tag = format!("{int:?} filtered {filtered} κ {kappa} {a:?} {b:?}");
                        assert!(dt.is_finite(), "{tag}: no limit");
                        assert!(
                            worst(dt) <= 1.0 + 1e-12,
                            "{tag}: |A|² = {} at the limit {dt}",
                            worst(dt)
                        );
                        assert!(worst(1.05 * dt) > 1.0, "{tag}: no mode grows at 1.05 x the limit {dt}");
                    }
                }
            }
        }
    }

    /// Filtered, a fluid at rest has no limit (every diffusive mode is
    /// damped at any step); explicit, RK3's is its viscous limit, where
    /// 1 − x + x²/2 − x³/6 = −1 at x = Δt Σ 2 a_c ≈ 2.5127.
    #[test]
    fn at_rest_the_filtered_schemes_have_no_limit() {
        for int in [Integrator::Heun, Integrator::Rk3] {
            assert_eq!(scheme_limit(int.stages(), true, [2.0; 3], 1.0, [0.0; 3]), f64::INFINITY);
        }
        let dt = scheme_limit(Integrator::Rk3.stages(), false, [2.0; 3], 1.0, [0.0; 3]);
        let x = dt * 12.0;
        let p = 1.0 - x + x * x / 2.0 - x * x * x / 6.0;
        assert!((p + 1.0).abs() < 1e-9, "x = {x}: amplification {p}");
    }
}
