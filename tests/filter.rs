//! The Gaussian projection filter (docs/validation.md, "Filter"): conservation
//! to round-off, the exact per-direction variance of the implicit
//! diffusion (with the trilinear deposition's share), and the kernel
//! shape against the independent FWHM figures of docs/validation.md.

use mesoflow::deposit::deposit;
use mesoflow::particles::Particles;
use mesoflow_suite::{apply, filter, registry, scene};

const DP: f64 = 0.018;
const DX: f64 = 1.75 * DP;

fn sigma2(width: f64) -> f64 {
    (width * DP).powi(2) / (8.0 * 2f64.ln())
}

#[test]
fn every_realization_conserves_the_sum() {
    let reg = registry();
    let cells = [24, 20, 16];
    let n: usize = cells.iter().product();
    let field: Vec<f64> = (0..n).map(|i| ((i * 2654435761usize) % 1000) as f64 / 1000.0).collect();
    let total: f64 = field.iter().sum();
    for cfg in [
        "",
        "pseudo_steps = 4\nsolver = \"faer\"",
        "pseudo_steps = 32",
        "realization = \"spectral\"",
        "realization = \"direct\"",
    ] {
        let f = filter(&reg, cfg, scene(cells, [DX; 3], DP));
        let mut g = field.clone();
        apply(&f, &mut g);
        let after: f64 = g.iter().sum();
        assert!(
            ((after - total) / total).abs() < 1e-13,
            "{cfg:?}: {:e}",
            (after - total) / total
        );
        assert!(g != field, "{cfg:?}: the filter did nothing");
    }
}

/// Per-direction mean and variance of `f` along direction `d` on a long
/// line of `n` cells, positions relative to cell `origin`.
fn moments(f: &[f64], cells: [usize; 3], d: usize, at: f64) -> (f64, f64) {
    let (mut s0, mut s1, mut s2) = (0.0, 0.0, 0.0);
    for k in 0..cells[2] {
        for j in 0..cells[1] {
            for i in 0..cells[0] {
                let idx = [i, j, k][d];
                let n = cells[d] as f64;
                // Centre position, unwrapped to within half a box of `at`.
                let mut x = (idx as f64 + 0.5) * DX;
                if x - at > 0.5 * n * DX {
                    x -= n * DX;
                }
                if at - x > 0.5 * n * DX {
                    x += n * DX;
                }
                // Moments about `at`: no cancellation.
                let (w, r) = (f[i + cells[0] * (j + cells[1] * k)], x - at);
                s0 += w;
                s1 += w * r;
                s2 += w * r * r;
            }
        }
    }
    let m = s1 / s0;
    (at + m, s2 / s0 - m * m)
}

#[test]
fn implicit_diffusion_plus_deposition_has_the_gaussians_variance() {
    // σd² = σ² − Δx²/6; a particle at fractional offset s of the centre
    // spacing adds s(1 − s)Δx² by trilinear deposition.
    let reg = registry();
    let want_d = sigma2(8.0) - DX * DX / 6.0;
    for (d, cells) in [(0, [256, 4, 4]), (1, [4, 256, 4]), (2, [4, 4, 256])] {
        for cfg in ["", "pseudo_steps = 8", "solver = \"faer\""] {
            let f = filter(&reg, cfg, scene(cells, [DX; 3], DP));
            for s in [0.0, 0.3] {
                let mut x = [0.5 * DX; 3];
                x[d] = (100.5 + s) * DX;
                let mut p = Particles {
                    id: vec![0],
                    x: [vec![x[0]], vec![x[1]], vec![x[2]]],
                    u: [vec![0.0], vec![0.0], vec![0.0]],
                    d: vec![DP],
                    ..Default::default()
                };
                let mesh = scene(cells, [DX; 3], DP).mesh;
                p.sort_by_cell(&mesh);
                let mut field = vec![0.0; mesh.n_cells()];
                deposit(&mesh, &p, &[1.0], &[], &mut field).expect("sorted");
                apply(&f, &mut field);
                let (mean, var) = moments(&field, cells, d, x[d]);
                let want = want_d + s * (1.0 - s) * DX * DX;
                assert!(
                    (mean - x[d]).abs() < 1e-12 * DX,
                    "d = {d} {cfg:?} s = {s}: mean {mean} vs {}",
                    x[d]
                );
                assert!(
                    ((var - want) / want).abs() < 1e-12,
                    "d = {d} {cfg:?} s = {s}: variance {var:e} vs {want:e} (rel {:e})",
                    (var - want) / want
                );
            }
        }
    }
}

/// FWHM of a sampled symmetric kernel peaked at cell `c` (linear
/// interpolation of the half-maximum crossing), in units of dp.
fn fwhm(k: &[f64], c: usize) -> f64 {
    let half = 0.5 * k[c];
    let mut j = c;
    while k[j + 1] > half {
        j += 1;
    }
    let x = j as f64 + (k[j] - half) / (k[j] - k[j + 1]);
    2.0 * (x - c as f64) * DX / DP
}

#[test]
fn kernel_width_matches_the_independent_figures() {
    // docs/validation.md, "Filter": per-direction FWHM of N implicit sub-steps at the
    // paper's numbers (δf = 8 dp, Δx = 1.75 dp), about
    // 3.42 / 5.26 / 6.30 / 6.88 / 7.44 dp for N = 1 / 2 / 4 / 8 / 32.
    // Those figures diffuse the whole σ² (they leave out the deposition's
    // Δx²/6), so ask for the width whose diffusion part is σ²(8 dp).
    let width = (64.0 + 8.0 * 2f64.ln() * (DX / DP).powi(2) / 6.0).sqrt();
    let reg = registry();
    let cells = [512, 1, 1];
    let mut widths = Vec::new();
    for (n, want) in [(1, 3.42), (2, 5.26), (4, 6.30), (8, 6.88), (32, 7.44)] {
        let f = filter(
            &reg,
            &format!("width = {width}\npseudo_steps = {n}"),
            scene(cells, [DX; 3], DP),
        );
        let mut k = vec![0.0; 512];
        k[256] = 1.0;
        apply(&f, &mut k);
        let w = fwhm(&k, 256);
        widths.push((n, w, want));
    }
    for (n, w, want) in &widths {
        assert!(
            (w - want).abs() < 0.03,
            "N = {n}: FWHM {w:.3} dp, docs/validation.md says about {want}: {widths:?}"
        );
    }
    // The reference, a sampled Gaussian of variance σd² (its discrete
    // variance equals σd² up to e^(−2π²σd²/Δx²) ≈ 1e-31 by Poisson summation).
    let f = filter(&reg, "realization = \"direct\"", scene(cells, [DX; 3], DP));
    let mut k = vec![0.0; 512];
    k[256] = 1.0;
    apply(&f, &mut k);
    let (_, var) = moments(&k, cells, 0, 256.5 * DX);
    let want = sigma2(8.0) - DX * DX / 6.0;
    assert!(((var - want) / want).abs() < 1e-12, "{var} vs {want}");
}

#[test]
fn a_width_below_the_deposition_spread_is_refused() {
    let reg = registry();
    let setup = mesoflow_abi::ModelSetupV3::new("width = 1.0", scene([8, 8, 8], [DX; 3], DP), mesoflow::host::host(1));
    match reg.new_filter("gaussian", &setup) {
        Err(mesoflow::loader::CreateError::Plugin { error, .. }) => {
            assert!(
                error.message.contains("narrower than trilinear deposition"),
                "{}",
                error.message
            );
            assert_eq!(error.key.as_ref().into_option().map(|k| k.as_str()), Some("width"));
        }
        other => panic!("expected a refusal, got {:?}", other.map(|_| ())),
    }
}
