//! `cargo bench -p mesoflow-vfns`: wall time per fluid step per cell, the
//! share of the pressure projection, and the Poisson solve against the
//! bare forward + inverse transforms, at 64³ and 128³ on 1 and 2 threads.
//! Medians; prints a markdown table.

use std::time::Instant;

use mesoflow_abi::{FluidModel, FluidStepV1, MeshV1, ModelSetupV3, SceneV1, Vec3Ref};
use mesoflow_fft::{Complex64, Fft3};
use mesoflow_vfns::Vfns;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let quick = std::env::args().any(|a| a == "--quick");
    println!(
        "| mesh | threads | ns/cell/step | projection share | Poisson solve (ms) | FFT fwd+inv (ms) | solve/FFT |"
    );
    println!("|---|---:|---:|---:|---:|---:|---:|");
    for n in [64usize, 128] {
        for threads in [1usize, 2] {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| {
                let h = 2.0 * std::f64::consts::PI / n as f64;
                let scene = SceneV1 {
                    rho_p: 1000.0,
                    rho_f: 1.0,
                    nu: 0.01,
                    d_p: 0.01,
                    tau_p: 1.0,
                    gravity: [0.0; 3],
                    volume_fraction: 0.0,
                    n_particles: 0,
                    time_step: 0.0,
                    mesh: MeshV1 {
                        cells: [n; 3],
                        spacing: [h; 3],
                        origin: [0.0; 3],
                    },
                };
                let setup = ModelSetupV3::new("initial = \"taylor-green\"", scene, mesoflow::host::host(threads));
                let mut f = Vfns::new(&setup).unwrap();
                let cells = (n * n * n) as f64;
                let af = vec![1.0; n * n * n];
                let steps = if quick {
                    2
                } else if n == 64 {
                    10
                } else {
                    5
                };
                let mut per_step = Vec::new();
                let mut share = Vec::new();
                let mut solve = Vec::new();
                for _ in 0..steps + 1 {
                    let t0 = f.timing;
                    let start = Instant::now();
                    f.advance(&FluidStepV1 {
                        time: 0.0,
                        dt: 1e-3,
                        alpha_f_old: af.as_slice().into(),
                        alpha_f_new: af.as_slice().into(),
                        exchange: Vec3Ref::empty(),
                        body_force: [0.0; 3],
                        remove_mean_momentum: false,
                    })
                    .unwrap();
                    let wall = start.elapsed().as_secs_f64();
                    let t1 = f.timing;
                    per_step.push(wall);
                    share.push((t1.project_s - t0.project_s) / wall);
                    solve.push((t1.solve_s - t0.solve_s) / (t1.projections - t0.projections) as f64);
                }
                // The bare transforms on the same pool.
                let fft = Fft3::new([n; 3]);
                let mut a: Vec<f64> = (0..n * n * n).map(|i| (i % 17) as f64).collect();
                let mut b = vec![0.0; n * n * n];
                let mut spec = vec![Complex64::new(0.0, 0.0); fft.spectral_len()];
                let host = mesoflow::host::host(threads);
                let par = |k: usize, t: &(dyn Fn(usize) + Sync)| {
                    let _ = host.par_for(k, t);
                };
                let mut raw = Vec::new();
                for _ in 0..steps + 1 {
                    let s = Instant::now();
                    fft.forward(&mut a, &mut spec, &par);
                    fft.inverse(&mut spec, &mut b, &par);
                    raw.push(s.elapsed().as_secs_f64());
                }
                let (ps, sh, so, rw) = (median(per_step), median(share), median(solve), median(raw));
                println!(
                    "| {n}³ | {threads} | {:.1} | {:.0}% | {:.2} | {:.2} | {:.2} |",
                    1e9 * ps / cells,
                    100.0 * sh,
                    1e3 * so,
                    1e3 * rw,
                    so / rw
                );
            });
        }
    }
}
