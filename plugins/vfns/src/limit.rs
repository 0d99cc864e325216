//! Heun's stable step on the periodic mesh: the exact worst-mode limit of
//! central convection and diffusion.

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
        let (sp, cp) = psi.sin_cos();
        let (mut al, mut be) = (0.0, 0.0);
        for c in 0..3 {
            let th = (b[c] * sp).atan2(a[c] * cp);
            let half = (0.5 * th).sin();
            al += a[c] * 2.0 * half * half; // 1 − cos θ without cancellation
            be += b[c] * th.sin();
        }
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
    let dt = best.min(fc).min(fd).min(viscous);
    (dt, dt >= viscous * (1.0 - 1e-9))
}

#[cfg(test)]
mod tests {
    use super::heun_limit;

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
            let worst = |dt: f64| {
                let n = 64;
                let mut w: f64 = 0.0;
                for i in 0..=n / 2 {
                    for j in 0..=n / 2 {
                        for k in 0..=n / 2 {
                            let th = [i, j, k].map(|m| 2.0 * std::f64::consts::PI * m as f64 / n as f64);
                            let al: f64 = (0..3).map(|c| a[c] * (1.0 - th[c].cos())).sum();
                            let be: f64 = (0..3).map(|c| b[c] * th[c].sin()).sum();
                            w = w.max(amp2(dt * al, dt * be));
                        }
                    }
                }
                w
            };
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
}
