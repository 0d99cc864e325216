//! The statistics on synthetic inputs with known answers.

use super::*;
use mesoflow_abi::{FluidFieldsV1, HostV2, LogLevel, MeshV1, ModelSetupV3, SceneV1, TaskFn, Vec3Ref};
use std::ffi::c_void;

extern "C" fn log(_: LogLevel, _: abi_stable::std_types::RStr<'_>) {}
extern "C" fn serial(n: usize, task: TaskFn, data: *const c_void) {
    for i in 0..n {
        (task.func)(data, i);
    }
}

/// A box of 32³ unit cells (blocks of 4³: 512 blocks), gravity along −x.
fn model(config: &str) -> CitStatistics {
    try_model(config).unwrap()
}

/// The error a configuration is refused with (its key and message).
fn refused(config: &str) -> String {
    match try_model(config) {
        Ok(_) => panic!("{config:?} was accepted"),
        Err(e) => format!("{}: {}", e.key.as_ref().map_or("", |k| k.as_str()), e.message),
    }
}

/// [`model`], or the error.
fn try_model(config: &str) -> Result<CitStatistics, PluginError> {
    let mesh = MeshV1 {
        cells: [32, 32, 32],
        spacing: [1.0; 3],
        origin: [0.0; 3],
    };
    let setup = ModelSetupV3 {
        config: config.into(),
        scene: SceneV1 {
            rho_p: 1000.0,
            rho_f: 1.0,
            nu: 1.0,
            d_p: 0.1,
            tau_p: 1.0,
            gravity: [-1.0, 0.0, 0.0],
            volume_fraction: 0.01,
            n_particles: 0,
            time_step: 0.0,
            mesh,
        },
        domain: mesoflow_abi::DomainV1::whole(&mesh),
        host: HostV2 {
            n_threads: 1,
            log,
            parallel_for: serial,
            comm: mesoflow_abi::CommV1::unavailable(),
        },
    };
    CitStatistics::new(&setup)
}

/// A small deterministic generator (xorshift64*), uniform in [0, 1).
pub(crate) struct Rng(pub(crate) u64);
impl Rng {
    pub(crate) fn next(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        (self.0.wrapping_mul(0x2545F4914F6CDD1D) >> 11) as f64 / (1u64 << 53) as f64
    }
    pub(crate) fn gauss(&mut self) -> f64 {
        let (a, b) = (self.next().max(1e-300), self.next());
        (-2.0 * a.ln()).sqrt() * (2.0 * std::f64::consts::PI * b).cos()
    }
}

struct Particles {
    x: [Vec<f64>; 3],
    u: [Vec<f64>; 3],
}

/// `fluid`: the fluid velocity at the particles (empty: none).
fn sample(m: &mut CitStatistics, p: &Particles, fluid: [&[f64]; 3]) {
    sample_at(m, p, fluid, 0.0);
}

/// [`sample`] at time `time`.
fn sample_at(m: &mut CitStatistics, p: &Particles, fluid: [&[f64]; 3], time: f64) {
    let n = p.x[0].len();
    let id: Vec<u64> = (0..n as u64).collect();
    let d = vec![0.1; n];
    let snap = SnapshotV1 {
        time,
        step: 0,
        id: id.as_slice().into(),
        position: Vec3Ref::new(&p.x[0], &p.x[1], &p.x[2]),
        velocity: Vec3Ref::new(&p.u[0], &p.u[1], &p.u[2]),
        diameter: d.as_slice().into(),
        fluid_velocity_at_particles: if fluid[0].is_empty() {
            Vec3Ref::empty()
        } else {
            Vec3Ref::new(fluid[0], fluid[1], fluid[2])
        },
        alpha_p: (&[] as &[f64]).into(),
        fluid: FluidFieldsV1 {
            velocity: Vec3Ref::empty(),
            momentum: Vec3Ref::empty(),
            grad_p: Vec3Ref::empty(),
            div_sigma: Vec3Ref::empty(),
        },
    };
    m.sample(&snap).unwrap();
}

fn uniform(n: usize, rng: &mut Rng, vel: impl Fn([f64; 3], &mut Rng) -> [f64; 3]) -> Particles {
    let mut p = Particles {
        x: Default::default(),
        u: Default::default(),
    };
    for _ in 0..n {
        let x = [32.0 * rng.next(), 32.0 * rng.next(), 32.0 * rng.next()];
        let u = vel(x, rng);
        for c in 0..3 {
            p.x[c].push(x[c]);
            p.u[c].push(u[c]);
        }
    }
    p
}

#[test]
fn uniform_random_particles_give_poisson_counts() {
    // 512 blocks × λ = 16 particles, 20 samples: a χ² test of the pooled
    // count histogram against Poisson(16) over the bins with ≥ 5 expected
    // (the 99.9% point of χ² with ~25 degrees of freedom is 52.6).
    let mut m = model("");
    let mut rng = Rng(0x9E3779B97F4A7C15);
    for _ in 0..20 {
        let p = uniform(512 * 16, &mut rng, |_, _| [0.0; 3]);
        sample(&mut m, &p, [&[], &[], &[]]);
    }
    let total: u64 = m.acc.counts.iter().sum();
    let (mut chi2, mut dof, mut lo) = (0.0, 0i64, 0.0);
    for k in 0..m.acc.counts.len() {
        let p = poisson_cdf(k, 16.0) - lo;
        lo += p;
        let e = p * total as f64;
        if e >= 5.0 {
            chi2 += (m.acc.counts[k] as f64 - e).powi(2) / e;
            dof += 1;
        }
    }
    eprintln!("chi2 = {chi2:.1} over {dof} bins");
    assert!(dof > 15 && chi2 < 52.6, "chi2 = {chi2} over {dof} bins");
    // And each sample is closer to Poisson than to a log-normal... or at
    // least close to it: KS distance of 512 blocks, 99% point 1.63/√512.
    for s in &m.acc.samples {
        assert!(s.ks_poisson < 1.63 / 512f64.sqrt(), "KS {}", s.ks_poisson);
    }
}

#[test]
fn rigid_body_motion_has_no_granular_temperature() {
    // 64 particles per block (every block gets its fit). Translation plus
    // rotation about the box centre: the block's linear
    // fit reproduces it, so Θ = 0 and κp = kp (to rounding).
    let mut m = model("");
    let mut rng = Rng(7);
    let w = [0.3, -0.2, 0.5];
    let p = uniform(512 * 64, &mut rng, |x, _| {
        let r = [x[0] - 16.0, x[1] - 16.0, x[2] - 16.0];
        [
            1.0 + w[1] * r[2] - w[2] * r[1],
            -2.0 + w[2] * r[0] - w[0] * r[2],
            0.5 + w[0] * r[1] - w[1] * r[0],
        ]
    });
    sample(&mut m, &p, [&[], &[], &[]]);
    let s = m.acc.samples[0];
    eprintln!("rigid: kappa {} k {} theta {}", s.kappa_p, s.k_p, s.theta_p);
    assert!(s.theta_p.abs() < 1e-9 * s.kappa_p, "theta {}", s.theta_p);
    assert!((s.kappa_p - s.k_p).abs() < 1e-9 * s.kappa_p);
}

#[test]
fn uncorrelated_gaussian_velocities_give_theta_equal_to_their_variance() {
    // u = mean flow + N(0, s²) per component: Θ = s² within its noise
    // (≈ √(2/(3 · 8192)) ≈ 0.9% per sample), and the split closes.
    let s2: f64 = 0.04;
    let mut m = model("");
    let mut rng = Rng(11);
    for _ in 0..4 {
        let p = uniform(512 * 16, &mut rng, |x, r| {
            [
                -1.0 + 0.01 * x[1] + s2.sqrt() * r.gauss(),
                s2.sqrt() * r.gauss(),
                s2.sqrt() * r.gauss(),
            ]
        });
        sample(&mut m, &p, [&[], &[], &[]]);
    }
    for s in &m.acc.samples {
        eprintln!("gauss: theta {} kappa {} k {}", s.theta_p, s.kappa_p, s.k_p);
        assert!((s.theta_p / s2 - 1.0).abs() < 0.04, "theta {}", s.theta_p);
    }
}

#[test]
fn slip_is_the_fluid_velocity_at_the_particles_minus_theirs_along_minus_g() {
    // Fluid at +0.3 along x at every particle, particles at −0.7: slip
    // (uf − up)·(−ĝ)/(τp g) = 1.0 in every occupied bin.
    let mut m = model("");
    let mut rng = Rng(3);
    let p = uniform(512 * 16, &mut rng, |_, _| [-0.7, 0.0, 0.0]);
    let n = p.x[0].len();
    let (fx, zero) = (vec![0.3; n], vec![0.0; n]);
    sample(&mut m, &p, [&fx, &zero, &zero]);
    let filled: Vec<usize> = (0..m.acc.slip_n.len()).filter(|&b| m.acc.slip_n[b] > 0).collect();
    assert!(filled.len() >= 3);
    for b in filled {
        let v = m.acc.slip_sum[b] / m.acc.slip_n[b] as f64;
        assert!((v - 1.0).abs() < 1e-12, "bin {b}: {v}");
    }
}

#[test]
fn log_normal_and_poisson_references_are_distributions() {
    assert!((poisson_cdf(200, 16.0) - 1.0).abs() < 1e-12);
    assert!((lognormal_cdf(1e6, 16.0, 30.0) - 1.0).abs() < 1e-12);
    // The median of the log-normal is e^m.
    let (mu, var) = (16.0f64, 30.0f64);
    let s2 = (1.0 + var / (mu * mu)).ln();
    let med = (mu.ln() - 0.5 * s2).exp();
    assert!((lognormal_cdf(med, mu, var) - 0.5).abs() < 1e-12);
    let (m, ci) = batch_means(&[1.0, 2.0, 3.0, 4.0, 5.0], 5);
    assert!((m - 3.0).abs() < 1e-15 && (ci - 2.776 * (2.5f64).sqrt() / 5f64.sqrt()).abs() < 1e-12);
}

#[test]
fn theta_is_conditioned_on_the_sign_of_the_fitted_divergence() {
    // u = c (x − 16) along x plus noise: ∇·ũ = c. With c < 0 every block
    // compresses, and Θ (= s²) lands in the compressing column only.
    let s2: f64 = 0.01;
    for c in [-0.2, 0.2] {
        let mut m = model("");
        let mut rng = Rng(5);
        let p = uniform(512 * 32, &mut rng, |x, r| {
            [
                c * (x[0] - 16.0) + s2.sqrt() * r.gauss(),
                s2.sqrt() * r.gauss(),
                s2.sqrt() * r.gauss(),
            ]
        });
        sample(&mut m, &p, [&[], &[], &[]]);
        let ([all, comp, exp], sums) = m.acc.theta.totals();
        if c < 0.0 {
            assert!(comp == all && exp == 0, "{comp} {exp} {all}");
        } else {
            assert!(exp == all && comp == 0, "{comp} {exp} {all}");
        }
        let th = sums[0] / all as f64;
        assert!((th / s2 - 1.0).abs() < 0.05, "theta {th}");
    }
}

#[test]
fn uniform_random_particles_have_a_radial_distribution_function_of_one() {
    // 8192 uniform points, 20 samples: g0 = 1 in every bin along every
    // axis within 4 standard errors (1/√pairs), and R = 0 for independent
    // velocities within its noise.
    let mut m = model("rdf_radius = 20.0\nrdf_bins = 8");
    let mut rng = Rng(99);
    for _ in 0..20 {
        let p = uniform(8192, &mut rng, |_, r| [r.gauss(), r.gauss(), r.gauss()]);
        sample(&mut m, &p, [&[], &[], &[]]);
    }
    let t = &m.acc.two;
    for axis in 0..3 {
        for b in 0..t.bins {
            let (n, e) = (t.pairs[axis][b], t.expected[axis][b]);
            let g = n / e;
            assert!(n > 1000.0, "axis {axis} bin {b}: {n} pairs");
            assert!(
                (g - 1.0).abs() < 4.0 / n.sqrt(),
                "axis {axis} bin {b}: g0 = {g} ({n} pairs)"
            );
            let r = 0.5 * t.uu[axis][b] / n;
            // Var of u·u' for independent unit Gaussians is 3: sd of R = ½√(3/n).
            assert!(r.abs() < 4.0 * 0.5 * (3.0 / n).sqrt(), "axis {axis} bin {b}: R = {r}");
        }
    }
}

#[test]
fn the_pair_loop_counts_every_pair_a_brute_force_scan_counts() {
    // 3,000 particles in an elongated box (8 × 2 × 3, origin off zero, so
    // the columns differ per axis and the chunks are uneven): every pair
    // counted by the column scan and its chunks is one an all-pairs scan
    // of the same cylinders counts (the counts exactly; Σ u·u′ to
    // rounding, summed in another order).
    // The second box is thin across x: 3 and 2 columns of ρ along y and
    // z, where the loop takes the nearest image pair by pair instead of
    // one image per neighbouring column.
    for (lengths, origin) in [([8.0, 2.0, 3.0], [-1.0, 0.5, 0.0]), ([2.0, 0.5, 0.4], [0.0, -0.2, 0.1])] {
        let mut rng = Rng(5);
        let n = 3000;
        let x: [Vec<f64>; 3] = std::array::from_fn(|d| (0..n).map(|_| origin[d] + lengths[d] * rng.next()).collect());
        let u: [Vec<f64>; 3] = std::array::from_fn(|_| (0..n).map(|_| rng.gauss()).collect());
        let (rho, bins) = (0.15, 5);
        let mut t = twopoint::TwoPoint::new(rho, bins, lengths, [8, 2, 2]);
        t.sample_particles([&x[0], &x[1], &x[2]], [&u[0], &u[1], &u[2]], origin, lengths, None)
            .unwrap();
        for axis in 0..3 {
            let (p, q) = ((axis + 1) % 3, (axis + 2) % 3);
            let dr = 0.5 * lengths[axis] / bins as f64;
            let (mut pairs, mut uu, mut scale) = (vec![0.0; bins], vec![0.0; bins], vec![0.0; bins]);
            for i in 0..n {
                for j in i + 1..n {
                    let d = |c: usize| crate::min_image(x[c][j] - x[c][i], lengths[c]);
                    if d(p).powi(2) + d(q).powi(2) >= rho * rho {
                        continue;
                    }
                    let b = ((d(axis).abs() / dr) as usize).min(bins - 1);
                    let w = u[0][i] * u[0][j] + u[1][i] * u[1][j] + u[2][i] * u[2][j];
                    pairs[b] += 1.0;
                    uu[b] += w;
                    scale[b] += w.abs();
                }
            }
            for b in 0..bins {
                assert!(pairs[b] > 50.0, "axis {axis} bin {b}: {} pairs", pairs[b]);
                assert_eq!(t.pairs[axis][b], pairs[b], "axis {axis} bin {b}");
                assert!((t.uu[axis][b] - uu[b]).abs() <= 1e-13 * scale[b], "axis {axis} bin {b}");
            }
        }
    }
}

#[test]
fn the_eulerian_correlation_of_a_prescribed_field_matches_its_closed_form() {
    // αp = 1 + a cos(2π x/L) on 32³ cells: ⟨αp(x) αp(x + r)⟩/⟨αp⟩² =
    // 1 + (a²/2) cos(2π r/L) along x, 1 + a²/2 along y and z.
    let mut t = twopoint::TwoPoint::new(0.1, 4, [32.0; 3], [32; 3]);
    let a = 0.5;
    let field: Vec<f64> = (0..32 * 32 * 32)
        .map(|c| 1.0 + a * (2.0 * std::f64::consts::PI * (c % 32) as f64 / 32.0).cos())
        .collect();
    t.sample_field(&field, [32; 3], None).unwrap();
    for (s, g) in t.euler[0].iter().enumerate() {
        let want = 1.0 + 0.5 * a * a * (2.0 * std::f64::consts::PI * s as f64 / 32.0).cos();
        assert!((g - want).abs() < 1e-12, "shift {s}: {g} vs {want}");
    }
    for axis in 1..3 {
        for g in &t.euler[axis] {
            assert!((g - (1.0 + 0.5 * a * a)).abs() < 1e-12);
        }
    }
}

#[test]
fn the_adaptive_filter_reproduces_linear_fields_and_their_divergence() {
    // u = a + G x (any linear field, rigid motions included) on uniform
    // random particles: away from the periodic faces (where the field
    // jumps) ũ(x_p) = u(x_p), Θ = 0 and ∇·ũ = tr G, to rounding.
    let mut rng = Rng(17);
    let gm = [[0.02, -0.3, 0.1], [0.3, -0.05, 0.2], [-0.1, -0.2, 0.01]];
    let p = uniform(20000, &mut rng, |x, _| {
        [0, 1, 2].map(|j| 0.5 + (0..3).map(|i| gm[j][i] * (x[i] - 16.0)).sum::<f64>())
    });
    let dp = 0.5;
    let at: Vec<[f64; 3]> = (0..p.x[0].len()).map(|k| [p.x[0][k], p.x[1][k], p.x[2][k]]).collect();
    let f = adaptive::filter(
        [&p.x[0], &p.x[1], &p.x[2]],
        [&p.u[0], &p.u[1], &p.u[2]],
        &at,
        params(dp),
        None,
    )
    .unwrap();
    let cut = 1.5 * 1.5 * 8.0 * dp;
    let mut checked = 0;
    for k in 0..p.x[0].len() {
        let x = [p.x[0][k], p.x[1][k], p.x[2][k]];
        if x.iter().any(|&v| v < cut || v > 32.0 - cut) {
            continue;
        }
        checked += 1;
        for c in 0..3 {
            assert!(
                (f[k].u_fit[c] - p.u[c][k]).abs() < 1e-9,
                "particle {k}: {:?} vs {}",
                f[k].u_fit,
                p.u[c][k]
            );
        }
        assert!(
            (f[k].div_fit - (0.02 - 0.05 + 0.01)).abs() < 1e-9,
            "div {}",
            f[k].div_fit
        );
        assert!(f[k].width >= dp && f[k].width <= 1.5 * 8.0 * dp);
    }
    assert!(checked > 1000, "{checked}");
}

#[test]
fn the_adaptive_filter_without_the_fit_gives_the_bits_it_gives_with_it() {
    // The field snapshots take the zero-order mean alone: αp, the width,
    // ũ, ∇·ũ and eq. 3.3's Θ bit for bit as the full evaluation gives
    // them, and NaN where the fit or the local variance would stand.
    let mut rng = Rng(23);
    let p = uniform(6000, &mut rng, |x, r| {
        [0.3 * x[1].sin() + r.gauss(), r.gauss(), 0.1 * x[0] + r.gauss()]
    });
    let at = centres();
    let (x, u) = ([&p.x[0][..], &p.x[1], &p.x[2]], [&p.u[0][..], &p.u[1], &p.u[2]]);
    let run = |fit: bool| {
        let mut out = Vec::new();
        adaptive::filter_chunked(
            x,
            u,
            (at.len(), &|i| at[i]),
            1000,
            params(0.5),
            fit,
            None,
            &mut |first, pts| {
                assert_eq!(first, out.len());
                out.extend(pts);
                Ok(())
            },
        )
        .unwrap();
        out
    };
    let (full, lean) = (run(true), run(false));
    assert_eq!(full.len(), at.len());
    for (a, b) in full.iter().zip(&lean) {
        let same = |x: f64, y: f64| x.to_bits() == y.to_bits();
        assert!(same(a.alpha, b.alpha) && same(a.width, b.width) && same(a.div_mean, b.div_mean));
        assert!(same(a.theta_eq33, b.theta_eq33) && (0..3).all(|c| same(a.u_mean[c], b.u_mean[c])));
        assert!(b.theta_local.is_nan() && b.theta_fit.is_nan() && b.div_fit.is_nan() && b.u_fit[0].is_nan());
    }
    assert!(
        full.iter()
            .filter(|a| a.theta_eq33.is_finite() && a.theta_eq33 > 0.0)
            .count()
            > at.len() / 2
    );
}

/// The adaptive filter's parameters of CDF 2014 (δf0 = 8 dp, Np = 10) in
/// the 32³ box.
pub(crate) fn params(dp: f64) -> adaptive::Params {
    adaptive::Params {
        dp,
        width0: 8.0 * dp,
        n_p: 10.0,
        max_width: 1.5,
        origin: [0.0; 3],
        lengths: [32.0; 3],
    }
}

/// The cell centres of the 32³ box of unit cells.
fn centres() -> Vec<[f64; 3]> {
    let mut v = Vec::new();
    for k in 0..32 {
        for j in 0..32 {
            for i in 0..32 {
                v.push([i as f64 + 0.5, j as f64 + 0.5, k as f64 + 0.5]);
            }
        }
    }
    v
}

#[test]
fn the_adaptive_fields_at_cell_centres_reproduce_a_linear_field_with_zero_theta() {
    // u = a + G x on uniform random particles: at the cell centres away
    // from the periodic faces ũ = u(x), ∇·ũ = tr G and Θ = 0, to rounding.
    let mut rng = Rng(23);
    let gm = [[0.02, -0.3, 0.1], [0.3, -0.05, 0.2], [-0.1, -0.2, 0.01]];
    let lin = |x: [f64; 3]| [0, 1, 2].map(|j| 0.5 + (0..3).map(|i| gm[j][i] * (x[i] - 16.0)).sum::<f64>());
    let p = uniform(20000, &mut rng, |x, _| lin(x));
    let at = centres();
    let f = adaptive::filter(
        [&p.x[0], &p.x[1], &p.x[2]],
        [&p.u[0], &p.u[1], &p.u[2]],
        &at,
        params(0.5),
        None,
    )
    .unwrap();
    let cut = 1.5 * 1.5 * 8.0 * 0.5;
    let mut checked = 0;
    for (k, x) in at.iter().enumerate() {
        if x.iter().any(|&v| v < cut || v > 32.0 - cut) {
            continue;
        }
        checked += 1;
        let want = lin(*x);
        for c in 0..3 {
            assert!(
                (f[k].u_fit[c] - want[c]).abs() < 1e-9,
                "cell {k}: {:?} vs {want:?}",
                f[k].u_fit
            );
        }
        assert!(
            (f[k].div_fit - (0.02 - 0.05 + 0.01)).abs() < 1e-9,
            "div {}",
            f[k].div_fit
        );
        assert!(f[k].theta_fit.abs() < 1e-12, "theta {}", f[k].theta_fit);
    }
    assert!(checked > 1000, "{checked}");
}

#[test]
fn the_adaptive_theta_field_of_uncorrelated_gaussian_velocities_is_their_variance() {
    // Velocities N(0, s²) per component about a smooth periodic mean flow:
    // the unbiased weighted residual gives Θ = s² at every cell centre (the
    // mean flow's curvature adds ~1e-5 s² over a kernel). The mean over the
    // 32 768 centres is within 3% of s²: one point averages ≈ 65 effective
    // neighbours (noise ≈ 10%) and ~300 independent kernel volumes fit in
    // the box, so the mean's standard error is ≈ 0.6%. The bias correction
    // matters: without it the residual is low by the 4 fitted parameters
    // out of ~65 (≈ 6%).
    let s2: f64 = 0.04;
    let mut rng = Rng(29);
    let k = 2.0 * std::f64::consts::PI / 32.0;
    let p = uniform(20000, &mut rng, |x, r| {
        [
            -1.0 + 0.1 * (k * x[1]).sin() + s2.sqrt() * r.gauss(),
            s2.sqrt() * r.gauss(),
            0.1 * (k * x[0]).cos() + s2.sqrt() * r.gauss(),
        ]
    });
    let at = centres();
    let f = adaptive::filter(
        [&p.x[0], &p.x[1], &p.x[2]],
        [&p.u[0], &p.u[1], &p.u[2]],
        &at,
        params(0.5),
        None,
    )
    .unwrap();
    let th: Vec<f64> = f.iter().map(|p| p.theta_fit).filter(|t| t.is_finite()).collect();
    let mean = th.iter().sum::<f64>() / th.len() as f64;
    eprintln!("theta field: mean {mean} over {} cells (s2 = {s2})", th.len());
    assert_eq!(th.len(), at.len());
    assert!((mean / s2 - 1.0).abs() < 0.03, "mean theta {mean} vs {s2}");
}

#[test]
fn the_eulerian_velocity_correlation_matches_its_closed_form() {
    // αp = 1 + a cos θ, ũ″ = (b cos θ, 0, 0), θ = 2πx/L on a 32³ lattice:
    // ⟨αα′⟩ = 1 + (a²/2) cos φ and ⟨αα′ u u′⟩ = b² [(1/2) cos φ +
    // (a²/4)(1 + (1/2) cos 2φ)] at the shift φ = 2πs/L, so
    // R̃ = ½ ⟨αα′uu′⟩/⟨αα′⟩ (eq. 3.8); along y and z, φ = 0 for the pair.
    let (a, b) = (0.6, 0.8);
    let mut alpha = Vec::new();
    let mut u = Vec::new();
    for _k in 0..32 {
        for _j in 0..32 {
            for i in 0..32 {
                let c = (2.0 * std::f64::consts::PI * i as f64 / 32.0).cos();
                alpha.push(1.0 + a * c);
                u.push([b * c, 0.0, 0.0]);
            }
        }
    }
    let mut fc = twopoint::FieldCorrelation::new([32; 3], [1.0; 3]);
    fc.sample(&alpha, &u);
    let rows = fc.rows();
    for r in rows.chunks(4) {
        let (axis, s) = (r[0] as usize, r[1]);
        let phi = if axis == 0 {
            2.0 * std::f64::consts::PI * s / 32.0
        } else {
            0.0
        };
        // Along y, z the pair shares x: ⟨α² u²⟩/⟨α²⟩ with α, u at the same θ.
        let den = 1.0 + 0.5 * a * a * phi.cos();
        let num = b * b * (0.5 * phi.cos() + 0.25 * a * a * (1.0 + 0.5 * (2.0 * phi).cos()));
        assert!((r[2] - den).abs() < 1e-12, "g0 axis {axis} r {s}: {} vs {den}", r[2]);
        assert!(
            (r[3] - 0.5 * num / den).abs() < 1e-12,
            "R axis {axis} r {s}: {} vs {}",
            r[3],
            0.5 * num / den
        );
    }
}

#[test]
fn restored_accumulators_continue_bitwise() {
    // Sample three snapshots, save, restore into a fresh model, sample a
    // fourth in both: identical tables, bit for bit.
    let mut rng = Rng(31);
    let snaps: Vec<Particles> = (0..4)
        .map(|_| {
            uniform(4000, &mut rng, |x, r| {
                [-1.0 + 0.01 * x[1] + 0.2 * r.gauss(), 0.2 * r.gauss(), 0.0]
            })
        })
        .collect();
    let cfg = "adaptive_every = 1\nadaptive_particles = 200\neuler_stride = 4";
    let mut a = model(cfg);
    for p in &snaps[..3] {
        sample(&mut a, p, [&[], &[], &[]]);
    }
    let state = a.save_state().unwrap();
    let mut b = model(cfg);
    b.restore_state(&state).unwrap();
    for m in [&mut a, &mut b] {
        sample(m, &snaps[3], [&[], &[], &[]]);
    }
    let (ta, tb) = (a.tables().unwrap(), b.tables().unwrap());
    assert_eq!(ta.len(), tb.len());
    for (x, y) in ta.iter().zip(&tb) {
        let bits = |t: &TableV1| t.values.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(x), bits(y), "table {}", x.name);
    }
    // A model configured differently refuses the state.
    let mut c = model("slip_bins = 7");
    let e = c.restore_state(&state).unwrap_err();
    assert!(e.to_string().contains("slip bins"), "{e}");
    assert!(model("").restore_state(&state[..state.len() / 2]).is_err());
}

#[test]
fn the_summary_is_one_named_row_with_its_window() {
    // Ten samples at t = 1, 1.5, ..., 5.5: the summary names every column,
    // states the window, and its means are those of `cit_samples`' columns
    // (five batches of two: the batch mean is the plain mean).
    let mut rng = Rng(5);
    let mut m = model("adaptive_particles = 0\neuler_stride = 0");
    for k in 0..10 {
        let p = uniform(2000, &mut rng, |_, r| {
            [-1.0 + 0.3 * r.gauss(), 0.3 * r.gauss(), 0.3 * r.gauss()]
        });
        sample_at(&mut m, &p, [&[], &[], &[]], 1.0 + 0.5 * k as f64);
    }
    let tables = m.tables().unwrap();
    let get = |name: &str| tables.iter().find(|t| t.name.as_str() == name).unwrap();
    let (sum, samples) = (get("cit_summary"), get("cit_samples"));
    let cols: Vec<&str> = sum.columns.iter().map(|c| c.as_str()).collect();
    assert_eq!(sum.values.len(), cols.len(), "one row");
    let at = |c: &str| {
        sum.values[cols
            .iter()
            .position(|x| *x == c)
            .unwrap_or_else(|| panic!("no column {c}"))]
    };
    assert_eq!((at("t_first"), at("t_last"), at("samples")), (1.0, 5.5, 10.0));
    let scols: Vec<&str> = samples.columns.iter().map(|c| c.as_str()).collect();
    let w = scols.len();
    for q in [
        "var_alpha_over_mean2",
        "ks_poisson",
        "ks_lognormal",
        "kappa_p",
        "k_p",
        "theta_p",
    ] {
        let j = scols.iter().position(|x| *x == q).unwrap();
        let mean = samples.values.chunks(w).map(|r| r[j]).sum::<f64>() / 10.0;
        let got = at(&format!("{q}_mean"));
        assert!(
            (got - mean).abs() <= 1e-14 * mean.abs().max(1e-300),
            "{q}: {got} vs {mean}"
        );
        assert!(at(&format!("{q}_ci95")).is_finite(), "{q}: interval");
    }
}

#[test]
fn the_clamped_fraction_counts_the_widths_held_at_the_bound() {
    // 4000 particles of d = 0.1 in 32³: αp = 6.4e-5, so eq. 3.4 asks for
    // δf ≈ 2–5 (a lone particle's own kernel gives 2.3), far beyond
    // 1.5 δf0 = 1.2 and far below 15 δf0 = 12.
    let fraction = |max: f64| {
        let mut rng = Rng(17);
        let cfg = format!("adaptive_every = 1\nadaptive_particles = 200\neuler_stride = 0\nadaptive_max = {max}");
        let mut m = model(&cfg);
        let p = uniform(4000, &mut rng, |_, r| [r.gauss(), r.gauss(), r.gauss()]);
        sample(&mut m, &p, [&[], &[], &[]]);
        let tables = m.tables().unwrap();
        let t = tables.iter().find(|t| t.name.as_str() == "cit_adaptive").unwrap();
        let cols: Vec<&str> = t.columns.iter().map(|c| c.as_str()).collect();
        let j = cols.iter().position(|c| *c == "width_clamped_fraction").unwrap();
        let w = cols.iter().position(|c| *c == "width_over_dp").unwrap();
        (t.values[j], t.values[w])
    };
    let (low, w_low) = fraction(1.5);
    let (high, w_high) = fraction(15.0);
    assert!(low > 0.95, "{low} (mean width {w_low} dp)");
    assert!((w_low - 12.0).abs() < 0.5, "clamped widths sit at 1.5 x 8 dp: {w_low}");
    assert_eq!(high, 0.0, "mean width {w_high} dp");
}

#[test]
fn the_width_bound_is_what_the_box_hosts() {
    // δf0 = 8 dp = 0.8 in 32³: a Gaussian keeps all but 1% of its mass
    // within ±16 along an axis up to σ = 16/2.576, δf = 14.63 = 18.28 δf0.
    // The default 3 fits; beyond the bound the
    // configuration is refused, naming the key and the bound.
    let hosted = 16.0 / 2.576 * (8.0 * std::f64::consts::LN_2).sqrt() / 0.8;
    assert!((hosted - 18.28).abs() < 0.01, "{hosted}");
    assert_eq!(model("").c.adaptive_max, 3.0);
    assert_eq!(model("adaptive_max = 18.0").c.adaptive_max, 18.0);
    let err = refused("adaptive_max = 18.5");
    assert!(err.contains("adaptive_max") && err.contains("18.28"), "{err}");
    // A bound below one diameter (δf0 = 0.25 dp at the default 3: 0.75 dp)
    // is refused too, naming the key and the least value.
    let err = refused("adaptive_width0 = 0.25");
    assert!(
        err.contains("adaptive_max") && err.contains("1/adaptive_width0 = 4.000"),
        "{err}"
    );
}
