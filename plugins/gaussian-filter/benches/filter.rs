//! `cargo bench -p mesoflow-gaussian-filter`: (1) the kernel's L2 error
//! against the exact Gaussian for N = 1, 2, 4, 8, 32 implicit pseudo-steps
//! and the spectral realization, with the cost of each at 128³; (2) the
//! cost per cell of N = 1 (Thomas and faer) and spectral at 64³ and 128³
//! on 1 and 2 threads. Paper's numbers: δf = 8 dp, Δx = 1.75 dp. Medians;
//! prints markdown tables.

use std::time::Instant;

use mesoflow_abi::{FilterModel, MeshV1, ModelSetupV3, SceneV1};
use mesoflow_gaussian_filter::Gaussian;

const DP: f64 = 1.0;
const DX: f64 = 1.75;

fn scene(n: [usize; 3]) -> SceneV1 {
    SceneV1 {
        rho_p: 1000.0,
        rho_f: 1.0,
        nu: 1.0,
        d_p: DP,
        tau_p: 1.0,
        gravity: [0.0; 3],
        volume_fraction: 0.0,
        n_particles: 0,
        time_step: 0.0,
        mesh: MeshV1 {
            cells: n,
            spacing: [DX; 3],
            origin: [0.0; 3],
        },
    }
}

fn make(cfg: &str, n: [usize; 3], threads: usize) -> Gaussian {
    Gaussian::new(&ModelSetupV3::new(cfg, scene(n), mesoflow::host::host(threads))).unwrap()
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Median wall time of one application to one field of `n³` cells.
fn cost(cfg: &str, n: usize, threads: usize, reps: usize) -> f64 {
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
    pool.install(|| {
        let f = make(cfg, [n; 3], threads);
        let mut a: Vec<f64> = (0..n * n * n).map(|i| ((i * 7919) % 101) as f64).collect();
        let mut t = Vec::new();
        for _ in 0..reps + 1 {
            let s = Instant::now();
            f.apply(&mut a, 1).unwrap();
            t.push(s.elapsed().as_secs_f64());
        }
        median(t)
    })
}

/// 1-D impulse response on a long line.
fn kernel(cfg: &str) -> Vec<f64> {
    let f = make(cfg, [512, 1, 1], 1);
    let mut k = vec![0.0; 512];
    k[256] = 1.0;
    f.apply(&mut k, 1).unwrap();
    k
}

fn fwhm(k: &[f64]) -> f64 {
    let (c, half) = (256, 0.5 * k[256]);
    let mut j = c;
    while k[j + 1] > half {
        j += 1;
    }
    2.0 * (j as f64 + (k[j] - half) / (k[j] - k[j + 1]) - c as f64) * DX / DP
}

fn main() {
    let quick = std::env::args().any(|a| a == "--quick");
    let reps = if quick { 2 } else { 7 };
    let exact = kernel("realization = \"direct\"");
    let norm = exact.iter().map(|v| v * v).sum::<f64>().sqrt();
    println!("Kernel against the exact Gaussian (per direction, delta_f = 8 dp, dx = 1.75 dp); cost at 128³, 2 threads, one field:\n");
    println!("| realization | FWHM (dp) | L2 error | ns/cell |");
    println!("|---|---:|---:|---:|");
    let mut rows: Vec<(String, String)> = [1, 2, 4, 8, 32]
        .iter()
        .map(|n| (format!("implicit, N = {n}"), format!("pseudo_steps = {n}")))
        .collect();
    rows.push(("spectral".into(), "realization = \"spectral\"".into()));
    rows.push(("exact (direct convolution)".into(), "realization = \"direct\"".into()));
    for (name, cfg) in rows {
        let k = kernel(&cfg);
        let err = k.iter().zip(&exact).map(|(a, b)| (a - b) * (a - b)).sum::<f64>().sqrt() / norm;
        let c = if cfg.contains("direct") {
            f64::NAN
        } else {
            cost(&cfg, 128, 2, reps)
        };
        println!(
            "| {name} | {:.2} | {:.2e} | {:.1} |",
            fwhm(&k),
            err,
            1e9 * c / (128f64.powi(3))
        );
    }
    println!("\nCost per cell of one application to one field:\n");
    println!("| mesh | threads | implicit N = 1, Thomas (ns/cell) | implicit N = 1, faer (ns/cell) | faer/Thomas | spectral (ns/cell) |");
    println!("|---|---:|---:|---:|---:|---:|");
    for n in [64usize, 128] {
        for threads in [1, 2] {
            let cells = (n * n * n) as f64;
            let th = cost("", n, threads, reps);
            let fa = cost("solver = \"faer\"", n, threads, reps);
            let sp = cost("realization = \"spectral\"", n, threads, reps);
            println!(
                "| {n}³ | {threads} | {:.1} | {:.1} | {:.2} | {:.1} |",
                1e9 * th / cells,
                1e9 * fa / cells,
                fa / th,
                1e9 * sp / cells
            );
        }
    }
}
