//! `mesoflow bench drag`: batched Stokes drag through the plugin interface
//! against the same loop compiled into the runtime, on the same chunks of
//! the same arrays, alternating the two so that drift on a shared machine
//! hits both alike. Reports medians and their ratio.

use std::fmt::Write as _;
use std::time::Instant;

use abi_stable::std_types::RResult;
use anyhow::{anyhow, Result};
use mesoflow_abi::{DragInputV1, DragOutputV1, MeshV1, ModelSetupV3, SceneV1, Vec3Mut};
use rand::{Rng, SeedableRng};
use rayon::prelude::*;

use crate::stats::median;
use mesoflow::host::host;
use mesoflow::loader::Registry;
use mesoflow::particles::{view3, CHUNK};

/// Run the drag benchmark and return a markdown table.
pub fn bench_drag(registry: &Registry, n: usize, repeats: usize, threads: &[usize]) -> Result<String> {
    let scene = SceneV1 {
        rho_p: 1000.0,
        rho_f: 1.0,
        nu: 0.018,
        d_p: 0.018,
        tau_p: 1.0,
        gravity: [-1.0, 0.0, 0.0],
        volume_fraction: 0.01,
        n_particles: n,
        time_step: 0.0,
        mesh: MeshV1 {
            cells: [1, 1, 1],
            spacing: [1.0; 3],
            origin: [0.0; 3],
        },
    };
    let mut rng = rand_pcg::Pcg64::seed_from_u64(7);
    let mut arr = || -> Vec<f64> { (0..n).map(|_| rng.random::<f64>()).collect() };
    let (x, u, uf) = ([arr(), arr(), arr()], [arr(), arr(), arr()], [arr(), arr(), arr()]);
    let d: Vec<f64> = (0..n).map(|i| 0.018 * (1.0 + 1e-3 * (i % 7) as f64)).collect();
    let af = vec![0.99; n];
    let mut beta = vec![0.0; n];
    let mut rest = [vec![0.0; n], vec![0.0; n], vec![0.0; n]];
    let mut out = String::new();
    writeln!(
        out,
        "| threads | particles | plugin median (ms) | inline median (ms) | overhead | plugin ns/particle |"
    )?;
    writeln!(out, "|---:|---:|---:|---:|---:|---:|")?;
    for &t in threads {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(t).build()?;
        let setup = ModelSetupV3::new("", scene, host(t));
        let (drag, _) = registry
            .new_drag("stokes", &setup)
            .map_err(|_| anyhow!("the bench needs the default drag model \"stokes\"; build the plugins first"))?;
        let (mut tp, mut ti) = (Vec::new(), Vec::new());
        pool.install(|| -> Result<()> {
            for r in 0..repeats + 2 {
                let plugin = |beta: &mut Vec<f64>, rest: &mut [Vec<f64>; 3]| -> Result<f64> {
                    let t0 = Instant::now();
                    let [rx, ry, rz] = rest;
                    beta.par_chunks_mut(CHUNK)
                        .zip(rx.par_chunks_mut(CHUNK))
                        .zip(ry.par_chunks_mut(CHUNK).zip(rz.par_chunks_mut(CHUNK)))
                        .enumerate()
                        .try_for_each(|(k, ((b, rx), (ry, rz)))| {
                            let rg = k * CHUNK..k * CHUNK + b.len();
                            let v3 = |a| view3(a, rg.clone());
                            let input = DragInputV1 {
                                position: v3(&x),
                                velocity: v3(&u),
                                fluid_velocity: v3(&uf),
                                alpha_f: af[rg.clone()].into(),
                                diameter: d[rg.clone()].into(),
                                rho_p: scene.rho_p,
                                rho_f: scene.rho_f,
                                nu: scene.nu,
                            };
                            match drag.compute(
                                input,
                                DragOutputV1 {
                                    beta: b.into(),
                                    rest: Vec3Mut::new(rx, ry, rz),
                                },
                            ) {
                                RResult::ROk(()) => Ok(()),
                                RResult::RErr(e) => Err(anyhow!("{}", e.message)),
                            }
                        })?;
                    Ok(t0.elapsed().as_secs_f64())
                };
                let inline = |beta: &mut Vec<f64>, rest: &mut [Vec<f64>; 3]| -> f64 {
                    let t0 = Instant::now();
                    let c = 18.0 * scene.rho_f * scene.nu / scene.rho_p;
                    let [rx, ry, rz] = rest;
                    beta.par_chunks_mut(CHUNK)
                        .zip(rx.par_chunks_mut(CHUNK))
                        .zip(ry.par_chunks_mut(CHUNK).zip(rz.par_chunks_mut(CHUNK)))
                        .enumerate()
                        .for_each(|(k, ((b, rx), (ry, rz)))| {
                            let dd = &d[k * CHUNK..k * CHUNK + b.len()];
                            for (bb, di) in b.iter_mut().zip(dd) {
                                *bb = c / (di * di);
                            }
                            rx.fill(0.0);
                            ry.fill(0.0);
                            rz.fill(0.0);
                        });
                    t0.elapsed().as_secs_f64()
                };
                // Alternate which goes first; drop two warm-up rounds.
                let (a, b) = if r % 2 == 0 {
                    let a = plugin(&mut beta, &mut rest)?;
                    (a, inline(&mut beta, &mut rest))
                } else {
                    let b = inline(&mut beta, &mut rest);
                    (plugin(&mut beta, &mut rest)?, b)
                };
                if r >= 2 {
                    tp.push(a);
                    ti.push(b);
                }
            }
            Ok(())
        })?;
        let (mp, mi) = (median(&mut tp), median(&mut ti));
        writeln!(
            out,
            "| {t} | {n} | {:.3} | {:.3} | {:+.1}% | {:.2} |",
            1e3 * mp,
            1e3 * mi,
            100.0 * (mp / mi - 1.0),
            1e9 * mp / n as f64
        )?;
    }
    Ok(out)
}
