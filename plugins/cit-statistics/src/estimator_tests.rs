//! The adaptive filter's estimators against an independent evaluation of
//! the paper's formulas (eqs. 2.5, 3.3, 3.4) and against their closed-form
//! expectations for uncorrelated velocities.

use crate::adaptive::{self, Params};
use crate::min_image;
use crate::tests::{params, Rng};

/// Particles uniform in the 32³ box.
fn positions(n: usize, rng: &mut Rng) -> Vec<[f64; 3]> {
    (0..n)
        .map(|_| [32.0 * rng.next(), 32.0 * rng.next(), 32.0 * rng.next()])
        .collect()
}

/// The kernel weights around `p` at width `w`: (particle, weight), the
/// Gaussian of FWHM w normalised in 3-D, truncated at 1.5 w, nearest image.
fn weights(x: &[[f64; 3]], p: [f64; 3], w: f64, prm: &Params) -> Vec<(usize, f64)> {
    let s2 = w * w / (8.0 * std::f64::consts::LN_2);
    let norm = (2.0 * std::f64::consts::PI * s2).powf(-1.5);
    x.iter()
        .enumerate()
        .filter_map(|(j, xj)| {
            let r2: f64 = (0..3).map(|d| min_image(xj[d] - p[d], prm.lengths[d]).powi(2)).sum();
            (r2 < (1.5 * w).powi(2)).then(|| (j, norm * (-r2 / (2.0 * s2)).exp()))
        })
        .collect()
}

/// Eq. 3.4, one iteration from δf0, bounded to [dp, max δf0].
fn width(x: &[[f64; 3]], p: [f64; 3], prm: &Params) -> f64 {
    let vp = std::f64::consts::PI * prm.dp.powi(3) / 6.0;
    let a0: f64 = weights(x, p, prm.width0, prm).iter().map(|(_, k)| k * vp).sum();
    (prm.n_p * prm.dp.powi(3) / a0)
        .cbrt()
        .clamp(prm.dp, prm.max_width * prm.width0)
}

/// Eq. 2.5's ũ at `p`.
fn mean(x: &[[f64; 3]], u: &[[f64; 3]], p: [f64; 3], w: f64, prm: &Params) -> [f64; 3] {
    let k = weights(x, p, w, prm);
    let s: f64 = k.iter().map(|(_, k)| k).sum();
    [0, 1, 2].map(|c| k.iter().map(|(j, k)| k * u[*j][c]).sum::<f64>() / s)
}

fn split(x: &[[f64; 3]]) -> [Vec<f64>; 3] {
    std::array::from_fn(|d| x.iter().map(|p| p[d]).collect())
}

#[test]
fn the_paper_estimators_are_eqs_2_5_and_3_3_evaluated_directly() {
    // 6000 particles of dp = 0.5 in 32³ (αp = 0.012, δf ≈ 4.7 = 9.4 dp,
    // ~260 neighbours), velocities a rotation plus noise. Evaluated here
    // from the formulas pair by pair: the width (eq. 3.4), ũ(x) (eq. 2.5)
    // at the points and at every particle, Θ(x) = ⅓ (δu·δu)~ with
    // δu_j = u_j − ũ(x_j) (eq. 3.3) and the variance about ũ(x); ∇·ũ
    // against a central difference of ũ at the point's width.
    let prm = params(0.5);
    let mut rng = Rng(41);
    let x = positions(6000, &mut rng);
    let u: Vec<[f64; 3]> = x
        .iter()
        .map(|p| {
            let r = [p[0] - 16.0, p[1] - 16.0, p[2] - 16.0];
            [
                0.3 * r[1] + 0.1 * rng.gauss(),
                -0.3 * r[0] + 0.1 * rng.gauss(),
                1.0 + 0.1 * rng.gauss(),
            ]
        })
        .collect();
    let at: Vec<[f64; 3]> = (0..24)
        .map(|_| [8.0 + 16.0 * rng.next(), 8.0 + 16.0 * rng.next(), 32.0 * rng.next()])
        .collect();
    let (xs, us) = (split(&x), split(&u));
    let f = adaptive::filter([&xs[0], &xs[1], &xs[2]], [&us[0], &us[1], &us[2]], &at, prm, None).unwrap();
    // δu at every particle, each with its own width.
    let du2: Vec<f64> = (0..x.len())
        .map(|j| {
            let m = mean(&x, &u, x[j], width(&x, x[j], &prm), &prm);
            (0..3).map(|c| (u[j][c] - m[c]).powi(2)).sum()
        })
        .collect();
    let close = |a: f64, b: f64, what: &str| assert!((a - b).abs() <= 1e-10 * b.abs().max(1e-3), "{what}: {a} vs {b}");
    for (i, &p) in at.iter().enumerate() {
        let w = width(&x, p, &prm);
        let k = weights(&x, p, w, &prm);
        let s: f64 = k.iter().map(|(_, k)| k).sum();
        let m = mean(&x, &u, p, w, &prm);
        let eq33 = k.iter().map(|(j, k)| k * du2[*j]).sum::<f64>() / (3.0 * s);
        let local = k
            .iter()
            .map(|(j, k)| k * (0..3).map(|c| (u[*j][c] - m[c]).powi(2)).sum::<f64>())
            .sum::<f64>()
            / (3.0 * s);
        let q = &f[i];
        close(q.width, w, "width");
        close(q.alpha, s * std::f64::consts::PI * 0.125 / 6.0, "alpha");
        for c in 0..3 {
            close(q.u_mean[c], m[c], "u_mean");
        }
        close(q.theta_eq33, eq33, "theta eq33");
        close(q.theta_local, local, "theta local");
        let h = 1e-6;
        let div: f64 = (0..3)
            .map(|d| {
                let (mut a, mut b) = (p, p);
                a[d] += h;
                b[d] -= h;
                (mean(&x, &u, a, w, &prm)[d] - mean(&x, &u, b, w, &prm)[d]) / (2.0 * h)
            })
            .sum();
        assert!((q.div_mean - div).abs() < 1e-5, "div {} vs {div}", q.div_mean);
    }
    // A uniform velocity: no granular temperature for any estimator.
    let c = [0.7, -1.3, 0.2];
    let fu = adaptive::filter(
        [&xs[0], &xs[1], &xs[2]],
        [&vec![c[0]; 6000], &vec![c[1]; 6000], &vec![c[2]; 6000]],
        &at,
        prm,
        None,
    )
    .unwrap();
    for q in &fu {
        for t in [q.theta_eq33, q.theta_local, q.theta_fit] {
            assert!(t.abs() < 1e-14, "theta {t} of a uniform velocity");
        }
    }
}

#[test]
fn each_estimator_of_uncorrelated_velocities_has_its_closed_form_expectation() {
    // Velocities N(0, s²) per component, independent: averaged over 40
    // draws at 200 points, Θ of eq. 3.3 approaches s² Σ_j k_xj c_j / K_x
    // with c_j = 1 − 2 k_jj/K_j + Σ_m k_jm²/K_j² (ũ(x_j) includes u_j),
    // the variance about ũ(x) s² (1 − Σ k²/K²), the linear fit's unbiased
    // residual s². Measured: the three within 0.31–0.33% of their
    // expectations, the same draws' shared sample variance; the factors
    // themselves are 0.929 (eq. 3.3) and 0.985 (local), so 1% tells each
    // closed form from s².
    let prm = params(0.5);
    let mut rng = Rng(43);
    let x = positions(6000, &mut rng);
    let at = positions(200, &mut rng);
    let s2 = 0.09;
    // Expectations from the kernels alone.
    let ks: Vec<(Vec<(usize, f64)>, f64)> = x
        .iter()
        .map(|&p| {
            let k = weights(&x, p, width(&x, p, &prm), &prm);
            let s: f64 = k.iter().map(|(_, k)| k).sum();
            (k, s)
        })
        .collect();
    let cj: Vec<f64> = (0..x.len())
        .map(|j| {
            let (k, s) = &ks[j];
            let kjj = k.iter().find(|(m, _)| *m == j).map(|(_, k)| *k).unwrap();
            1.0 - 2.0 * kjj / s + k.iter().map(|(_, k)| k * k).sum::<f64>() / (s * s)
        })
        .collect();
    let (mut want_eq33, mut want_local) = (0.0, 0.0);
    for &p in &at {
        let k = weights(&x, p, width(&x, p, &prm), &prm);
        let s: f64 = k.iter().map(|(_, k)| k).sum();
        want_eq33 += s2 * k.iter().map(|(j, k)| k * cj[*j]).sum::<f64>() / s;
        want_local += s2 * (1.0 - k.iter().map(|(_, k)| k * k).sum::<f64>() / (s * s));
    }
    let m = at.len() as f64;
    let (want_eq33, want_local) = (want_eq33 / m, want_local / m);
    let xs = split(&x);
    let (mut eq33, mut local, mut fit, mut draws) = (0.0, 0.0, 0.0, 0.0);
    for _ in 0..40 {
        let us: [Vec<f64>; 3] = std::array::from_fn(|_| (0..x.len()).map(|_| s2.sqrt() * rng.gauss()).collect());
        let f = adaptive::filter([&xs[0], &xs[1], &xs[2]], [&us[0], &us[1], &us[2]], &at, prm, None).unwrap();
        eq33 += f.iter().map(|q| q.theta_eq33).sum::<f64>() / m;
        local += f.iter().map(|q| q.theta_local).sum::<f64>() / m;
        fit += f.iter().map(|q| q.theta_fit).sum::<f64>() / m;
        draws += 1.0;
    }
    let (eq33, local, fit) = (eq33 / draws, local / draws, fit / draws);
    eprintln!(
        "eq33 {eq33:.5} (expected {want_eq33:.5}), local {local:.5} (expected {want_local:.5}), fit {fit:.5} (expected {s2})"
    );
    assert!((eq33 / want_eq33 - 1.0).abs() < 0.01, "eq33 {eq33} vs {want_eq33}");
    assert!((local / want_local - 1.0).abs() < 0.01, "local {local} vs {want_local}");
    assert!((fit / s2 - 1.0).abs() < 0.01, "fit {fit} vs {s2}");
}
