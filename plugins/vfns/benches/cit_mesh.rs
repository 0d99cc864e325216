//! `cargo bench -p mesoflow-vfns --bench cit_mesh`: one fluid step on
//! cit-smoke's mesh (96 × 24 × 24 cells, 4 × 1 × 1 box) with a varying αf
//! and an exchange source, as the coupled CIT run takes it, the viscous
//! term explicit and implicit, on 1 and 2 threads: ns per cell per step,
//! medians of `--steps N` steps (default 60) after 5 untimed ones
//! (`--viscous explicit|implicit` and `--threads N` run one row). Prints a
//! markdown table.

use std::time::Instant;

use mesoflow_abi::{FluidModel, FluidStepV1, MeshV1, ModelSetupV3, SceneV1, Vec3Ref};
use mesoflow_vfns::Vfns;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let steps = args
        .iter()
        .position(|a| a == "--steps")
        .and_then(|i| args.get(i + 1))
        .and_then(|s| s.parse().ok())
        .unwrap_or(60usize);
    let value = |key: &str| {
        args.iter()
            .position(|a| a == key)
            .and_then(|i| args.get(i + 1))
            .cloned()
    };
    let only_viscous = value("--viscous");
    let only_threads: Option<usize> = value("--threads").and_then(|s| s.parse().ok());
    let cells = [96usize, 24, 24];
    let n = cells[0] * cells[1] * cells[2];
    let h = 4.0 / 96.0;
    // A smooth αf around 0.99 and a source of the size CIT's drag gives.
    let (mut af0, mut af1, mut ex) = (vec![0.0; n], vec![0.0; n], [vec![0.0; n], vec![0.0; n], vec![0.0; n]]);
    for k in 0..cells[2] {
        for j in 0..cells[1] {
            for i in 0..cells[0] {
                let id = i + cells[0] * (j + cells[1] * k);
                let (x, y, z) = (i as f64 * h, j as f64 * h, k as f64 * h);
                let w = (std::f64::consts::PI * x).sin() * (2.0 * std::f64::consts::PI * y).cos();
                af0[id] = 0.99 + 0.005 * w * (2.0 * std::f64::consts::PI * z).cos();
                af1[id] = af0[id] + 1e-5 * w;
                ex[0][id] = 0.01 * w;
                ex[1][id] = 0.002 * w;
                ex[2][id] = -0.003 * w;
            }
        }
    }
    println!("| viscous | threads | ns/cell/step | ms/step |");
    println!("|---|---:|---:|---:|");
    for viscous in ["explicit", "implicit"] {
        for threads in [1usize, 2] {
            if only_viscous.as_deref().is_some_and(|v| v != viscous) || only_threads.is_some_and(|t| t != threads) {
                continue;
            }
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| {
                let scene = SceneV1 {
                    rho_p: 1000.0,
                    rho_f: 1.0,
                    nu: 0.018,
                    d_p: 0.018,
                    tau_p: 1.0,
                    gravity: [-1.0, 0.0, 0.0],
                    volume_fraction: 0.01,
                    n_particles: 0,
                    time_step: 0.0,
                    mesh: MeshV1 {
                        cells,
                        spacing: [h; 3],
                        origin: [0.0; 3],
                    },
                };
                let cfg = format!("initial = \"taylor-green\"\namplitude = 0.3\nviscous = \"{viscous}\"");
                let setup = ModelSetupV3::new(&cfg, scene, mesoflow::host::host(threads));
                let mut f = Vfns::new(&setup).unwrap();
                let mut per_step = Vec::new();
                for s in 0..steps + 5 {
                    let start = Instant::now();
                    f.advance(&FluidStepV1 {
                        time: 0.0,
                        dt: 0.005,
                        alpha_f_old: af0.as_slice().into(),
                        alpha_f_new: af1.as_slice().into(),
                        exchange: Vec3Ref::new(&ex[0], &ex[1], &ex[2]),
                        body_force: [0.0; 3],
                        remove_mean_momentum: true,
                    })
                    .unwrap();
                    if s >= 5 {
                        per_step.push(start.elapsed().as_secs_f64());
                    }
                }
                let t = median(per_step);
                println!("| {viscous} | {threads} | {:.1} | {:.2} |", 1e9 * t / n as f64, 1e3 * t);
            });
        }
    }
}
