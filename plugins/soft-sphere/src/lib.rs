//! # `soft-sphere` — Cundall–Strack soft spheres
//!
//! Linear spring–dashpot normal contact (Cundall & Strack 1979), with the
//! stiffness and damping that give contact duration τcol and restitution
//! e exactly for the continuous two-body problem:
//!
//! ```text
//! m12 = mi mj / (mi + mj)
//! kn = m12 (π² + ln² e) / τcol²,   ηn = −2 m12 ln e / τcol
//! Fn = −(kn δ + ηn vn) n           (on i; δ overlap, n from i to j, vn approach speed)
//! ```
//!
//! With `friction` μ > 0, a tangential spring with Coulomb friction: the
//! tangential displacement ξ of the contact point is kept as contact history
//! (three values per contact, owned and checkpointed by the runtime),
//! Ft = −kt ξ − ηt vt, capped at μ |Fn| (sliding: ξ rescaled to the cap),
//! with the torques it implies, ri n × Ft.
//!
//! The force is computed from the state handed in at every integrator
//! stage (never held across stages: a 1-D replica of a scheme that holds it
//! gives e ≈ 1.06 instead of 0.9 at 15 steps per collision). The model's
//! stable step is τcol / `steps_per_collision`.
//!
//! | parameter | meaning | default |
//! |---|---|---|
//! | `restitution` | e, in (0, 1] | `0.9` |
//! | `tau_col` | contact duration τcol (case time units) | one of the two |
//! | `tau_col_over_dt` | τcol as a multiple of the case's fixed `time.dt` | one of the two |
//! | `steps_per_collision` | particle steps per contact duration | `15` |
//! | `friction` | Coulomb coefficient μ ≥ 0 (0: no tangential force, no history) | `0.0` |
//! | `tangential_stiffness` | kt / kn | `2/7` |
//! | `tangential_damping` | ηt / ηn | `0.5` |

use std::f64::consts::PI;

use mesoflow_abi::{
    CollisionInputV1, CollisionModel, CollisionOutputV1, CollisionScalesV1, PluginError, Registration, Setup,
};
use serde::{Deserialize, Serialize};

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawConfig {
    restitution: Option<f64>,
    tau_col: Option<f64>,
    tau_col_over_dt: Option<f64>,
    steps_per_collision: Option<f64>,
    friction: Option<f64>,
    tangential_stiffness: Option<f64>,
    tangential_damping: Option<f64>,
}

#[derive(Serialize, Debug, Clone)]
struct Config {
    restitution: f64,
    tau_col: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    tau_col_over_dt: Option<f64>,
    steps_per_collision: f64,
    friction: f64,
    tangential_stiffness: f64,
    tangential_damping: f64,
}

/// The model.
pub struct SoftSphere {
    c: Config,
    /// (π² + ln² e)/τcol² and −2 ln e/τcol: kn and ηn per unit m12.
    k_per_m: f64,
    eta_per_m: f64,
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

impl CollisionModel for SoftSphere {
    const NAME: &'static str = "soft-sphere";
    const VERSION: &'static str = env!("CARGO_PKG_VERSION");
    const DESCRIPTION: &'static str =
        "linear spring-dashpot with exact restitution, optional Coulomb friction (Cundall & Strack 1979)";

    fn new(setup: &Setup<'_>) -> Result<Self, PluginError> {
        let r: RawConfig = setup.parse_config()?;
        let e = r.restitution.unwrap_or(0.9);
        if !(e.is_finite() && e > 0.0 && e <= 1.0) {
            return Err(PluginError::at_key(
                "restitution",
                format!("must be in (0, 1] (got {e})"),
            ));
        }
        let tau_col = match (r.tau_col, r.tau_col_over_dt) {
            (Some(_), Some(_)) => {
                return Err(PluginError::at_key(
                    "tau_col_over_dt",
                    "give either `tau_col` or `tau_col_over_dt`, not both",
                ))
            }
            (None, None) => return Err(PluginError::new("missing key: give `tau_col` or `tau_col_over_dt`")),
            (Some(t), None) => positive("tau_col", t)?,
            (None, Some(m)) => {
                let m = positive("tau_col_over_dt", m)?;
                if setup.scene.time_step <= 0.0 {
                    return Err(PluginError::at_key(
                        "tau_col_over_dt",
                        "needs a fixed time step (time.dt); with an adaptive step give `tau_col`",
                    ));
                }
                m * setup.scene.time_step
            }
        };
        let steps = positive("steps_per_collision", r.steps_per_collision.unwrap_or(15.0))?;
        let mu = r.friction.unwrap_or(0.0);
        if !(mu.is_finite() && mu >= 0.0) {
            return Err(PluginError::at_key("friction", format!("must be >= 0 (got {mu})")));
        }
        let kt = positive("tangential_stiffness", r.tangential_stiffness.unwrap_or(2.0 / 7.0))?;
        let etat = r.tangential_damping.unwrap_or(0.5);
        if !(etat.is_finite() && etat >= 0.0) {
            return Err(PluginError::at_key(
                "tangential_damping",
                format!("must be >= 0 (got {etat})"),
            ));
        }
        let ln_e = e.ln();
        Ok(SoftSphere {
            c: Config {
                restitution: e,
                tau_col,
                tau_col_over_dt: r.tau_col_over_dt,
                steps_per_collision: steps,
                friction: mu,
                tangential_stiffness: kt,
                tangential_damping: etat,
            },
            k_per_m: (PI * PI + ln_e * ln_e) / (tau_col * tau_col),
            eta_per_m: -2.0 * ln_e / tau_col,
        })
    }

    fn config(&self) -> String {
        toml::to_string(&self.c).unwrap_or_default()
    }

    fn history_len(&self) -> usize {
        if self.c.friction > 0.0 {
            3
        } else {
            0
        }
    }

    fn time_step_limit(&self, _: &CollisionScalesV1) -> (f64, String) {
        (
            self.c.tau_col / self.c.steps_per_collision,
            format!("collision (tau_col / {})", self.c.steps_per_collision),
        )
    }

    fn compute(&self, inp: &CollisionInputV1<'_>, out: &mut CollisionOutputV1<'_>) -> Result<(), PluginError> {
        let h = self.history_len();
        let [sx, sy, sz] = inp.separation.slices();
        let [ux, uy, uz] = inp.velocity.slices();
        let [wx, wy, wz] = inp.angular_velocity.slices();
        let (d, m) = (inp.diameter.as_slice(), inp.mass.as_slice());
        let fric = self.c.friction > 0.0;
        for p in 0..inp.pair_i.len() {
            let (i, j) = (inp.pair_i[p] as usize, inp.pair_j[p] as usize);
            let r = [sx[p], sy[p], sz[p]];
            let dist = (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]).sqrt();
            let (ri, rj) = (0.5 * d[i], 0.5 * d[j]);
            let overlap = ri + rj - dist;
            let mut f = [0.0; 3];
            let mut ti = [0.0; 3];
            let mut tj = [0.0; 3];
            if overlap > 0.0 && dist > 0.0 {
                let n = [r[0] / dist, r[1] / dist, r[2] / dist];
                let m12 = m[i] * m[j] / (m[i] + m[j]);
                let (kn, eta) = (self.k_per_m * m12, self.eta_per_m * m12);
                // Contact-point relative velocity (i relative to j).
                let wi = [wx[i], wy[i], wz[i]];
                let wj = [wx[j], wy[j], wz[j]];
                let cross = |a: [f64; 3], b: [f64; 3]| {
                    [
                        a[1] * b[2] - a[2] * b[1],
                        a[2] * b[0] - a[0] * b[2],
                        a[0] * b[1] - a[1] * b[0],
                    ]
                };
                let ci = cross(wi, [ri * n[0], ri * n[1], ri * n[2]]);
                let cj = cross(wj, [-rj * n[0], -rj * n[1], -rj * n[2]]);
                let vc = [
                    ux[i] + ci[0] - ux[j] - cj[0],
                    uy[i] + ci[1] - uy[j] - cj[1],
                    uz[i] + ci[2] - uz[j] - cj[2],
                ];
                let vn = vc[0] * n[0] + vc[1] * n[1] + vc[2] * n[2];
                let fn_mag = kn * overlap + eta * vn;
                for c in 0..3 {
                    f[c] = -fn_mag * n[c];
                }
                if fric {
                    let hs = &mut out.history.as_mut_slice()[h * p..h * p + 3];
                    let vt = [vc[0] - vn * n[0], vc[1] - vn * n[1], vc[2] - vn * n[2]];
                    // Spring at the start of the step, turned into the tangent
                    // plane with its length kept (no energy lost to rotation).
                    let xn = hs[0] * n[0] + hs[1] * n[1] + hs[2] * n[2];
                    let mut xi = [hs[0] - xn * n[0], hs[1] - xn * n[1], hs[2] - xn * n[2]];
                    let (old, new) = (
                        (hs[0] * hs[0] + hs[1] * hs[1] + hs[2] * hs[2]).sqrt(),
                        (xi[0] * xi[0] + xi[1] * xi[1] + xi[2] * xi[2]).sqrt(),
                    );
                    if new > 0.0 {
                        for v in &mut xi {
                            *v *= old / new;
                        }
                    }
                    for c in 0..3 {
                        xi[c] += vt[c] * inp.elapsed;
                    }
                    let (kt, etat) = (self.c.tangential_stiffness * kn, self.c.tangential_damping * eta);
                    let mut ft = [0.0; 3];
                    for c in 0..3 {
                        ft[c] = -kt * xi[c] - etat * vt[c];
                    }
                    let ft_mag = (ft[0] * ft[0] + ft[1] * ft[1] + ft[2] * ft[2]).sqrt();
                    // No friction from an attractive (dashpot-dominated) normal force.
                    let cap = self.c.friction * fn_mag.max(0.0);
                    if ft_mag > cap {
                        // Sliding: Coulomb's cap, the spring consistent with it.
                        for c in 0..3 {
                            ft[c] *= cap / ft_mag;
                            xi[c] = -(ft[c] + etat * vt[c]) / kt;
                        }
                    }
                    // The spring at the end of the step, as predicted here.
                    let rest = inp.dt - inp.elapsed;
                    let mut xe = [xi[0] + vt[0] * rest, xi[1] + vt[1] * rest, xi[2] + vt[2] * rest];
                    let xe_mag = (xe[0] * xe[0] + xe[1] * xe[1] + xe[2] * xe[2]).sqrt();
                    if kt * xe_mag > cap && xe_mag > 0.0 {
                        for v in &mut xe {
                            *v *= cap / (kt * xe_mag);
                        }
                    }
                    hs.copy_from_slice(&xe);
                    for c in 0..3 {
                        f[c] += ft[c];
                    }
                    ti = cross([ri * n[0], ri * n[1], ri * n[2]], ft);
                    tj = cross([rj * n[0], rj * n[1], rj * n[2]], ft);
                }
            } else if h > 0 {
                // Not in contact at this state: the contact ends.
                out.history.as_mut_slice()[h * p..h * (p + 1)].fill(0.0);
            }
            let [fx, fy, fz] = out.force.slices_mut();
            fx[p] = f[0];
            fy[p] = f[1];
            fz[p] = f[2];
            let [tx, ty, tz] = out.torque_i.slices_mut();
            tx[p] = ti[0];
            ty[p] = ti[1];
            tz[p] = ti[2];
            let [tx, ty, tz] = out.torque_j.slices_mut();
            tx[p] = tj[0];
            ty[p] = tj[1];
            tz[p] = tj[2];
        }
        Ok(())
    }
}

mesoflow_abi::export_plugin! {
    name = "soft-sphere",
    models = [Registration::collision::<SoftSphere>()],
}
