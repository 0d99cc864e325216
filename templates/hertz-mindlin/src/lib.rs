//! # `hertz-mindlin` — Hertzian normal contact with Mindlin tangential
//! stiffness and Coulomb friction
//!
//! A collision plugin built against the interface crate alone (see
//! `docs/plugins.md`). For spheres of radii Rᵢ, Rⱼ and masses mᵢ, mⱼ of one
//! material (Young's modulus E, Poisson ratio ν): R* = RᵢRⱼ/(Rᵢ+Rⱼ),
//! m* = mᵢmⱼ/(mᵢ+mⱼ), E* = E/(2(1−ν²)), G* = E/(4(2−ν)(1+ν)); at overlap δ
//!
//! ```text
//! F_n = (4/3) E* √R* δ^{3/2} − 2√(5/6) β √(S_n m*) v_n,   S_n = 2 E* √(R* δ)
//! F_t = −S_t ξ − 2√(5/6) β √(S_t m*) v_t,   S_t = 8 G* √(R* δ),  |F_t| ≤ μ F_n
//! β = ln e / √(ln² e + π²)
//! ```
//!
//! (Hertz 1882, Mindlin 1949; the damping of Tsuji, Tanaka & Ishida 1992
//! in the form of the DEM literature), with ξ the tangential spring kept as
//! the contact's history. The contact is integrated over the particle step
//! by `substeps` velocity-Verlet steps of the pair's relative motion (the
//! interface's contract: the mean force and the displacement force over the
//! step), the angular velocities held over the step. The particle step is
//! the Hertzian contact time at `impact_velocity`,
//! t_c = 2.87 (m*²/(R* E*² v))^{1/5}, over `steps_per_collision`.
//!
//! | parameter | meaning | default |
//! |---|---|---|
//! | `youngs_modulus` | E (case units) | required |
//! | `poisson_ratio` | ν | `0.3` |
//! | `restitution` | e in (0, 1] | `0.9` |
//! | `friction` | μ ≥ 0 | `0.0` |
//! | `impact_velocity` | the relative speed the step is sized for | required |
//! | `steps_per_collision` | particle steps per contact at that speed | `10` |
//! | `substeps` | internal steps per particle step | `20` |

use mesoflow_abi::{
    CollisionInputV1, CollisionModel, CollisionOutputV1, CollisionScalesV1, PluginError, Registration, Setup,
};
use serde::Deserialize;

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Config {
    youngs_modulus: f64,
    poisson_ratio: Option<f64>,
    restitution: Option<f64>,
    friction: Option<f64>,
    impact_velocity: f64,
    steps_per_collision: Option<f64>,
    substeps: Option<usize>,
}

/// The model.
pub struct HertzMindlin {
    e_young: f64,
    nu: f64,
    restitution: f64,
    mu: f64,
    v_ref: f64,
    steps: f64,
    sub: usize,
    e_star: f64,
    g_star: f64,
    beta: f64,
}

fn positive(key: &str, v: f64) -> Result<f64, PluginError> {
    if v.is_finite() && v > 0.0 {
        Ok(v)
    } else {
        Err(PluginError::at_key(
            key,
            format!("must be a finite number > 0 (got {v})"),
        ))
    }
}

type V = [f64; 3];
fn dot(a: V, b: V) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
fn cross(a: V, b: V) -> V {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}
fn axpy(a: f64, x: V, y: V) -> V {
    [a * x[0] + y[0], a * x[1] + y[1], a * x[2] + y[2]]
}

impl HertzMindlin {
    /// Force on i from j at relative position r = x_j − x_i and relative
    /// velocity v = v_j − v_i (+ the surface velocity from rotation), with
    /// the tangential spring ξ updated over `h`; returns (F on i, |F_n|,
    /// tangential force on i).
    #[allow(clippy::too_many_arguments)]
    fn force(&self, r: V, v: V, w_surf: V, xi: &mut V, ri: f64, rj: f64, m_eff: f64, h: f64) -> (V, V) {
        let dist = dot(r, r).sqrt();
        let delta = ri + rj - dist;
        if delta <= 0.0 || dist == 0.0 {
            *xi = [0.0; 3];
            return ([0.0; 3], [0.0; 3]);
        }
        let n = r.map(|c| c / dist); // from i to j
        let r_eff = ri * rj / (ri + rj);
        let vn = dot(v, n); // < 0 approaching
        let sn = 2.0 * self.e_star * (r_eff * delta).sqrt();
        let damp = -2.0 * (5.0f64 / 6.0).sqrt() * self.beta; // ≥ 0
                                                             // Normal force on j along +n (repulsive), damped; never attractive.
        let fn_mag =
            ((4.0 / 3.0) * self.e_star * r_eff.sqrt() * delta.powf(1.5) - damp * (sn * m_eff).sqrt() * vn).max(0.0);
        // Tangential relative velocity at the contact point.
        let vt_full = axpy(1.0, v, w_surf);
        let vt = axpy(-dot(vt_full, n), n, vt_full);
        // The spring: kept tangential, stretched by the slip velocity.
        *xi = axpy(h, vt, axpy(-dot(*xi, n), n, *xi));
        let st = 8.0 * self.g_star * (r_eff * delta).sqrt();
        // Force on j opposing its tangential motion relative to i.
        let mut ft = axpy(-damp * (st * m_eff).sqrt(), vt, xi.map(|c| -st * c));
        ft = ft.map(|c| -c);
        let ftm = dot(ft, ft).sqrt();
        let cap = self.mu * fn_mag;
        if ftm > cap {
            // Sliding: the spring shrinks to carry the Coulomb force.
            let s = if ftm > 0.0 { cap / ftm } else { 0.0 };
            ft = ft.map(|c| c * s);
            *xi = ft.map(|c| c / st);
        }
        // On i: −(normal on j) + tangential on i (= −tangential on j … which
        // opposes i's motion relative to j).
        let fi = axpy(-fn_mag, n, ft);
        (fi, ft)
    }
}

impl CollisionModel for HertzMindlin {
    const NAME: &'static str = "hertz-mindlin";
    const VERSION: &'static str = env!("CARGO_PKG_VERSION");
    const DESCRIPTION: &'static str =
        "Hertz normal contact, Mindlin tangential stiffness, Coulomb friction, Tsuji-type damping (Hertz 1882, Mindlin 1949)";

    fn new(setup: &Setup<'_>) -> Result<Self, PluginError> {
        let c: Config = setup.parse_config()?;
        let e_young = positive("youngs_modulus", c.youngs_modulus)?;
        let nu = c.poisson_ratio.unwrap_or(0.3);
        if !(nu > -1.0 && nu < 0.5) {
            return Err(PluginError::at_key(
                "poisson_ratio",
                format!("must be in (-1, 0.5) (got {nu})"),
            ));
        }
        let restitution = c.restitution.unwrap_or(0.9);
        if !(restitution > 0.0 && restitution <= 1.0) {
            return Err(PluginError::at_key(
                "restitution",
                format!("must be in (0, 1] (got {restitution})"),
            ));
        }
        let mu = c.friction.unwrap_or(0.0);
        if !(mu.is_finite() && mu >= 0.0) {
            return Err(PluginError::at_key(
                "friction",
                format!("must be a finite number >= 0 (got {mu})"),
            ));
        }
        let v_ref = positive("impact_velocity", c.impact_velocity)?;
        let steps = positive("steps_per_collision", c.steps_per_collision.unwrap_or(10.0))?;
        let sub = c.substeps.unwrap_or(20);
        if sub == 0 {
            return Err(PluginError::at_key("substeps", "must be >= 1"));
        }
        let ln_e = restitution.ln();
        Ok(HertzMindlin {
            e_young,
            nu,
            restitution,
            mu,
            v_ref,
            steps,
            sub,
            e_star: e_young / (2.0 * (1.0 - nu * nu)),
            g_star: e_young / (4.0 * (2.0 - nu) * (1.0 + nu)),
            beta: ln_e / (ln_e * ln_e + std::f64::consts::PI * std::f64::consts::PI).sqrt(),
        })
    }

    fn config(&self) -> String {
        format!(
            "youngs_modulus = {:?}\npoisson_ratio = {:?}\nrestitution = {:?}\nfriction = {:?}\nimpact_velocity = {:?}\nsteps_per_collision = {:?}\nsubsteps = {}\n",
            self.e_young, self.nu, self.restitution, self.mu, self.v_ref, self.steps, self.sub
        )
    }

    fn history_len(&self) -> usize {
        3
    }

    fn time_step_limit(&self, s: &CollisionScalesV1) -> (f64, String) {
        // Two of the smallest spheres.
        let (m_eff, r_eff) = (0.5 * s.min_mass, 0.25 * s.min_diameter);
        let tc = 2.87 * (m_eff * m_eff / (r_eff * self.e_star * self.e_star * self.v_ref)).powf(0.2);
        (
            tc / self.steps,
            format!("Hertz contact time at impact_velocity / {}", self.steps),
        )
    }

    fn compute(&self, inp: &CollisionInputV1<'_>, out: &mut CollisionOutputV1<'_>) -> Result<(), PluginError> {
        let dt = inp.dt;
        let h = dt / self.sub as f64;
        let [sx, sy, sz] = inp.separation.slices();
        let [ux, uy, uz] = inp.velocity.slices();
        let [wx, wy, wz] = inp.angular_velocity.slices();
        let [fx, fy, fz] = out.force.slices_mut();
        let [gx, gy, gz] = out.displacement_force.slices_mut();
        let [tix, tiy, tiz] = out.torque_i.slices_mut();
        let [tjx, tjy, tjz] = out.torque_j.slices_mut();
        for k in 0..inp.pair_i.len() {
            let (i, j) = (inp.pair_i[k] as usize, inp.pair_j[k] as usize);
            let (ri, rj) = (0.5 * inp.diameter[i], 0.5 * inp.diameter[j]);
            let (mi, mj) = (inp.mass[i], inp.mass[j]);
            let m_eff = mi * mj / (mi + mj);
            let mut r = [sx[k], sy[k], sz[k]];
            let mut v = [ux[j] - ux[i], uy[j] - uy[i], uz[j] - uz[i]];
            let (wi, wj) = ([wx[i], wy[i], wz[i]], [wx[j], wy[j], wz[j]]);
            let mut xi = [out.history[3 * k], out.history[3 * k + 1], out.history[3 * k + 2]];
            let (mut fbar, mut fhat, mut tsum) = ([0.0; 3], [0.0; 3], [0.0; 3]);
            // Velocity Verlet of the relative motion: r'' = −F_i (1/mi + 1/mj)
            // with F_i the force on i (j feels −F_i).
            let surf = |r: V| {
                let d = dot(r, r).sqrt().max(f64::MIN_POSITIVE);
                let n = r.map(|c| c / d);
                // Surface velocity of j minus that of i at the contact point.
                axpy(-1.0, cross(wi, n.map(|c| c * ri)), cross(wj, n.map(|c| -c * rj)))
            };
            let (mut f, mut ft) = self.force(r, v, surf(r), &mut xi, ri, rj, m_eff, 0.0);
            for s in 0..self.sub {
                let t_mid = (s as f64 + 0.5) * h;
                // Kick–drift–kick: the force over the sub-step is the mean
                // of its two ends.
                let a = f.map(|c| -c / m_eff);
                let v_half = axpy(0.5 * h, a, v);
                r = axpy(h, v_half, r);
                let (f1, ft1) = self.force(r, v_half, surf(r), &mut xi, ri, rj, m_eff, h);
                v = axpy(0.5 * h, f1.map(|c| -c / m_eff), v_half);
                let fm = [0.5 * (f[0] + f1[0]), 0.5 * (f[1] + f1[1]), 0.5 * (f[2] + f1[2])];
                let tm = [0.5 * (ft[0] + ft1[0]), 0.5 * (ft[1] + ft1[1]), 0.5 * (ft[2] + ft1[2])];
                fbar = axpy(h / dt, fm, fbar);
                fhat = axpy(2.0 * (dt - t_mid) * h / (dt * dt), fm, fhat);
                tsum = axpy(h / dt, tm, tsum);
                (f, ft) = (f1, ft1);
            }
            let d = dot(r, r).sqrt().max(f64::MIN_POSITIVE);
            let n = r.map(|c| c / d);
            // Torques of the tangential force: on i at +Rᵢ n, on j (−F_t at −Rⱼ n).
            let ti = cross(n.map(|c| c * ri), tsum);
            let tj = cross(n.map(|c| c * rj), tsum);
            (fx[k], fy[k], fz[k]) = (fbar[0], fbar[1], fbar[2]);
            (gx[k], gy[k], gz[k]) = (fhat[0], fhat[1], fhat[2]);
            (tix[k], tiy[k], tiz[k]) = (ti[0], ti[1], ti[2]);
            (tjx[k], tjy[k], tjz[k]) = (tj[0], tj[1], tj[2]);
            let apart = ri + rj - d <= 0.0;
            for c in 0..3 {
                out.history[3 * k + c] = if apart { 0.0 } else { xi[c] };
            }
        }
        Ok(())
    }
}

mesoflow_abi::export_plugin! {
    name = "hertz-mindlin",
    models = [Registration::collision::<HertzMindlin>()],
}
