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
//! **Each contact is integrated over the step in closed form** (see the
//! contract in `mesoflow_abi::collision`): for the pair's overlap δ along
//! the line of centres, free flight until contact, the damped oscillator
//! δ'' + 2γδ' + ω0²δ = 0 during it (ωd = π/τcol), free flight after it — so
//! a binary collision gets e and τcol exactly, energy is kept to rounding
//! at e = 1, and the contact start and end need not fall on a step. The
//! model returns the pair's mean force over the step and the force that
//! gives its displacement. With several contacts per particle each pair is
//! advanced as if alone over the step (a splitting error of order
//! (ω0 Δt)² per step, none for binary collisions). The force is never held
//! fixed across steps or stages: a 1-D replica of a scheme that holds it
//! gives e ≈ 1.06 instead of 0.9 at 15 steps per collision.
//!
//! With `friction` μ > 0, a tangential spring with Coulomb friction: the
//! tangential displacement ξ of the contact point is kept as contact history
//! (three values per contact, owned and checkpointed by the runtime),
//! Ft = −kt ξ − ηt vt over the time in contact (ξ advanced first:
//! symplectic Euler), capped at μ times the mean normal force (sliding: ξ
//! rescaled to the cap, so the sliding impulse is μ times the normal one),
//! with the torques it implies, ri n × Ft.
//!
//! The model's stable step is τcol / `steps_per_collision` (the closed form
//! is exact for a binary contact at any step; the limit keeps the splitting
//! between simultaneous contacts, and the tangential spring, accurate).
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
//! | `overlap_tolerance` | the overlap (diameters) `mesoflow check` advises against, at the approach speed it asks about; a case that accepts more says why beside it | `0.1` |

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
    overlap_tolerance: Option<f64>,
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
    overlap_tolerance: f64,
}

/// The advice's default bound on the overlap of a contact at the approach
/// speed it is asked about, in diameters.
const OVERLAP_TOLERANCE: f64 = 0.1;

/// The model.
pub struct SoftSphere {
    c: Config,
    /// (π² + ln² e)/τcol² and −2 ln e/τcol: kn and ηn per unit m12.
    k_per_m: f64,
    eta_per_m: f64,
    /// Particles of the scene (the multi-contact advice needs three).
    n_particles: usize,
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
        let tol = r.overlap_tolerance.unwrap_or(OVERLAP_TOLERANCE);
        if !(tol.is_finite() && tol > 0.0 && tol < 1.0) {
            return Err(PluginError::at_key(
                "overlap_tolerance",
                format!("must be in (0, 1) diameters (got {tol})"),
            ));
        }
        let ln_e = e.ln();
        if mu > 0.0 {
            let min = min_steps_tangential(kt, etat, e);
            if steps < min {
                return Err(PluginError::at_key(
                    "steps_per_collision",
                    format!(
                        "{steps} is below {min:.4}, where the tangential spring's update (symplectic Euler, kt/kn = {kt}, etat/etan = {etat}) becomes unstable with friction > 0; give steps_per_collision >= {:.2}",
                        (min * 100.0).ceil() / 100.0
                    ),
                ));
            }
        }
        Ok(SoftSphere {
            c: Config {
                restitution: e,
                tau_col,
                tau_col_over_dt: r.tau_col_over_dt,
                steps_per_collision: steps,
                friction: mu,
                tangential_stiffness: kt,
                tangential_damping: etat,
                overlap_tolerance: tol,
            },
            k_per_m: (PI * PI + ln_e * ln_e) / (tau_col * tau_col),
            eta_per_m: -2.0 * ln_e / tau_col,
            n_particles: setup.scene.n_particles,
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

    /// How far contacts at `approach_speed` overlap: a head-on contact of
    /// the linear spring compresses by at most v τcol/π (undamped; damping
    /// only lessens it), advised against above `overlap_tolerance` (a
    /// tenth of a diameter unless the case accepts more, and says so).
    fn advice(&self, scales: &CollisionScalesV1, approach_speed: f64) -> Vec<String> {
        let (d, v, tc) = (scales.min_diameter, approach_speed, self.c.tau_col);
        let tol = self.c.overlap_tolerance;
        let overlap = v * tc / (PI * d);
        let mut out = Vec::new();
        let stiffer = format!(
            "tau_col <= {:.2e} keeps that under {OVERLAP_TOLERANCE} d_p",
            OVERLAP_TOLERANCE * PI * d / v
        );
        if v > 0.0 && overlap > tol {
            out.push(format!(
                "tau_col = {tc:.4e} (the case's time unit): contacts at {v:.3e} overlap by up to ~{overlap:.2} d_p (v tau_col/pi), beyond overlap_tolerance = {tol} d_p; {}",
                if tol == OVERLAP_TOLERANCE {
                    stiffer
                } else {
                    format!("tau_col <= {:.2e} keeps that under {tol} d_p", tol * PI * d / v)
                }
            ));
        } else if v > 0.0 && overlap > OVERLAP_TOLERANCE {
            out.push(format!(
                "tau_col = {tc:.4e} (the case's time unit): contacts at {v:.3e} overlap by up to ~{overlap:.2} d_p (v tau_col/pi), within the case's overlap_tolerance = {tol} d_p (accepted there; {stiffer})"
            ));
        }
        if self.n_particles > 2 {
            out.push(format!(
                "simultaneous contacts are split pairwise (each pair integrated as if alone over the particle step): where a particle touches several others at once, as in dense clusters, the outgoing velocities err by 17% at 2 steps per collision, 3.8% at 5, 1.0% at 10 and 0.25% at 20 (three-sphere cradle, cases/studies/multi-contact.toml); steps_per_collision = {} here, at a cost that grows with it",
                self.c.steps_per_collision
            ));
        }
        out
    }

    fn compute(&self, inp: &CollisionInputV1<'_>, out: &mut CollisionOutputV1<'_>) -> Result<(), PluginError> {
        let h = self.history_len();
        let dt = inp.dt;
        let [sx, sy, sz] = inp.separation.slices();
        let [ux, uy, uz] = inp.velocity.slices();
        let [wx, wy, wz] = inp.angular_velocity.slices();
        let (d, m) = (inp.diameter.as_slice(), inp.mass.as_slice());
        let fric = self.c.friction > 0.0;
        let normal = NormalContact::new(self.k_per_m, self.eta_per_m);
        for p in 0..inp.pair_i.len() {
            let (i, j) = (inp.pair_i[p] as usize, inp.pair_j[p] as usize);
            let r = [sx[p], sy[p], sz[p]];
            let dist = (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]).sqrt();
            let (ri, rj) = (0.5 * d[i], 0.5 * d[j]);
            let mut f = [0.0; 3];
            let mut fx = [0.0; 3];
            let mut ti = [0.0; 3];
            let mut tj = [0.0; 3];
            let mut in_contact_at_end = false;
            if dist > 0.0 {
                let n = [r[0] / dist, r[1] / dist, r[2] / dist];
                let m12 = m[i] * m[j] / (m[i] + m[j]);
                // Contact-point relative velocity (i relative to j).
                let wi = [wx[i], wy[i], wz[i]];
                let wj = [wx[j], wy[j], wz[j]];
                let ci = cross(wi, [ri * n[0], ri * n[1], ri * n[2]]);
                let cj = cross(wj, [-rj * n[0], -rj * n[1], -rj * n[2]]);
                let vc = [
                    ux[i] + ci[0] - ux[j] - cj[0],
                    uy[i] + ci[1] - uy[j] - cj[1],
                    uz[i] + ci[2] - uz[j] - cj[2],
                ];
                let vn = vc[0] * n[0] + vc[1] * n[1] + vc[2] * n[2];
                // Centres: relative velocity of j to i, its part normal to
                // the line of centres, and the free flight over the step.
                let v = [ux[j] - ux[i], uy[j] - uy[i], uz[j] - uz[i]];
                let vr = v[0] * n[0] + v[1] * n[1] + v[2] * n[2];
                let vperp2 = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2] - vr * vr).max(0.0);
                let delta0 = ri + rj - dist;
                // δ'' = −|v⊥|²/ρ in free flight (the centres passing each
                // other), held at its start value over the step.
                let a_c = -vperp2 / dist;
                let s = normal.over_step(delta0, -vr, a_c, dt);
                if s.contact_time > 0.0 {
                    in_contact_at_end = s.in_contact_at_end;
                    // Against the model's own free flight: the impulse and
                    // the displacement the contact adds along the line of
                    // centres at the end of the step, where the runtime's
                    // free flight puts the pair.
                    let (d_free, v_free) = (delta0 - vr * dt + 0.5 * a_c * dt * dt, -vr + a_c * dt);
                    let jr = -m12 * (s.v_end - v_free);
                    let kr = -m12 * (s.delta_end - d_free);
                    let rf = [r[0] + v[0] * dt, r[1] + v[1] * dt, r[2] + v[2] * dt];
                    let rho_f = norm(&rf);
                    let nf = [rf[0] / rho_f, rf[1] / rho_f, rf[2] / rho_f];
                    // The central force keeps the pair's angular momentum:
                    // the normal velocity scales by ρ_free/ρ_end.
                    let rho_end = rho_f + kr / m12;
                    let vf = v[0] * nf[0] + v[1] * nf[1] + v[2] * nf[2];
                    let scale = m12 * (rho_f / rho_end - 1.0);
                    for c in 0..3 {
                        let jperp = scale * (v[c] - vf * nf[c]);
                        f[c] = -(jr * nf[c] + jperp) / dt;
                        fx[c] = -2.0 * kr / (dt * dt) * nf[c];
                    }
                    let jn = jr;
                    if fric {
                        let hs = &mut out.history.as_mut_slice()[h * p..h * p + 3];
                        let ft = self.tangential(hs, n, vc, vn, jn, s.contact_time, in_contact_at_end, m12);
                        // Mean tangential force over the step.
                        let w = s.contact_time / dt;
                        for c in 0..3 {
                            f[c] += ft[c] * w;
                            fx[c] += ft[c] * w;
                        }
                        let ftm = [ft[0] * w, ft[1] * w, ft[2] * w];
                        ti = cross([ri * n[0], ri * n[1], ri * n[2]], ftm);
                        tj = cross([rj * n[0], rj * n[1], rj * n[2]], ftm);
                    }
                }
            }
            if h > 0 && !in_contact_at_end {
                // Apart at the end of the step: the contact (if any) ends.
                out.history.as_mut_slice()[h * p..h * (p + 1)].fill(0.0);
            }
            for (o, v) in [
                (&mut out.force, f),
                (&mut out.displacement_force, fx),
                (&mut out.torque_i, ti),
                (&mut out.torque_j, tj),
            ] {
                let [ox, oy, oz] = o.slices_mut();
                ox[p] = v[0];
                oy[p] = v[1];
                oz[p] = v[2];
            }
        }
        Ok(())
    }
}

/// The fewest steps per collision at which the tangential spring is
/// stable. Over a step h the contact point's tangential motion under the
/// spring is ξ' = ξ + h v, v' = v + h (−kt ξ' − ηt v)/mt with the
/// effective mass mt = (2/7) m12 of two solid spheres' contact point
/// (translation and rotation): with ω² = kt/mt and c = ηt/mt the update
/// has determinant 1 − hc and trace 2 − h²ω² − hc, stable (Jury) for
/// h²ω² + 2hc ≤ 4. With h = τcol/s, ω² τcol² = 3.5 (kt/kn)(π² + ln² e) and
/// c τcol = −7 (ηt/ηn) ln e, the smallest s solves 4s² − 2cτ s − ω²τ² = 0.
fn min_steps_tangential(kt_ratio: f64, etat_ratio: f64, e: f64) -> f64 {
    let ln = e.ln();
    let w2 = 3.5 * kt_ratio * (PI * PI + ln * ln);
    let c = -7.0 * etat_ratio * ln;
    (2.0 * c + (4.0 * c * c + 16.0 * w2).sqrt()) / 8.0
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

impl SoftSphere {
    /// The tangential spring over the `tc` of the step in contact:
    /// Ft = −kt ξ − ηt vt with ξ advanced by vt tc first (symplectic Euler:
    /// stable, no energy drift of the spring), capped at μ times the mean
    /// normal force over the contact, `jn / tc` (sliding: ξ rescaled to the
    /// cap). Returns the force during the contact; writes ξ at the end.
    #[allow(clippy::too_many_arguments)]
    fn tangential(
        &self,
        hs: &mut [f64],
        n: [f64; 3],
        vc: [f64; 3],
        vn: f64,
        jn: f64,
        tc: f64,
        keep: bool,
        m12: f64,
    ) -> [f64; 3] {
        let vt = [vc[0] - vn * n[0], vc[1] - vn * n[1], vc[2] - vn * n[2]];
        // The spring at the start of the step, turned into the tangent
        // plane with its length kept (no energy lost to rotation).
        let xn = hs[0] * n[0] + hs[1] * n[1] + hs[2] * n[2];
        let mut xi = [hs[0] - xn * n[0], hs[1] - xn * n[1], hs[2] - xn * n[2]];
        let (old, new) = (norm(hs), norm(&xi));
        if new > 0.0 {
            for v in &mut xi {
                *v *= old / new;
            }
        }
        for c in 0..3 {
            xi[c] += vt[c] * tc;
        }
        let kt = self.c.tangential_stiffness * self.k_per_m * m12;
        let etat = self.c.tangential_damping * self.eta_per_m * m12;
        let mut ft = [0.0; 3];
        for c in 0..3 {
            ft[c] = -kt * xi[c] - etat * vt[c];
        }
        let ft_mag = norm(&ft);
        // No friction from a net attractive (dashpot-dominated) contact.
        let cap = self.c.friction * (jn / tc).max(0.0);
        if ft_mag > cap {
            // Sliding: Coulomb's cap, the spring consistent with it.
            for c in 0..3 {
                ft[c] *= cap / ft_mag;
                xi[c] = -(ft[c] + etat * vt[c]) / kt;
            }
        }
        if keep {
            hs.copy_from_slice(&xi);
        }
        ft
    }
}

fn norm(v: &[f64]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

/// The normal relative motion of an isolated pair over a step, in closed
/// form: free flight until the overlap δ becomes positive, then the damped
/// oscillator δ'' + 2γ δ' + ω0² δ = 0 (ω0² = kn/m12, 2γ = ηn/m12) until δ
/// returns to zero, then free flight again.
struct NormalContact {
    gamma: f64,
    omega0_sq: f64,
    omega_d: f64,
}

/// The end of a step of [`NormalContact`].
struct StepEnd {
    /// Overlap at the end of the step.
    delta_end: f64,
    /// Approach speed dδ/dt at the end of the step.
    v_end: f64,
    /// Time in contact within the step.
    contact_time: f64,
    /// Whether the pair still overlaps at the end.
    in_contact_at_end: bool,
}

impl NormalContact {
    fn new(k_per_m: f64, eta_per_m: f64) -> NormalContact {
        let gamma = 0.5 * eta_per_m;
        NormalContact {
            gamma,
            omega0_sq: k_per_m,
            // ω_d = π/τcol by the choice of kn and ηn.
            omega_d: (k_per_m - gamma * gamma).sqrt(),
        }
    }

    /// From overlap `delta` and approach speed `v` over `dt`, with the
    /// constant free-flight acceleration `a_c` ≤ 0 of the overlap (the
    /// centres passing each other).
    fn over_step(&self, delta: f64, v: f64, a_c: f64, dt: f64) -> StepEnd {
        let free = |delta: f64, v: f64, t: f64| StepEnd {
            delta_end: delta + v * t + 0.5 * a_c * t * t,
            v_end: v + a_c * t,
            contact_time: 0.0,
            in_contact_at_end: false,
        };
        let mut t = 0.0;
        let (mut delta, mut v) = (delta, v);
        if delta <= 0.0 {
            // Apart: the contact starts when free flight closes the gap,
            // δ + v t + a_c t²/2 = 0, discriminant v² − 2 a_c δ (≤ v², as
            // a_c ≤ 0 and δ ≤ 0; negative: the pair passes without
            // touching). The smaller positive root, written stably.
            if v <= 0.0 {
                return free(delta, v, dt);
            }
            let disc = v * v - 2.0 * a_c * delta;
            if disc < 0.0 {
                return free(delta, v, dt);
            }
            t = -2.0 * delta / (v + disc.sqrt());
            if t >= dt {
                return free(delta, v, dt);
            }
            v += a_c * t;
            delta = 0.0;
        }
        let (g, wd) = (self.gamma, self.omega_d);
        // y = δ − δ_eq with δ_eq = a_c/ω0² ≤ 0 obeys the free damped
        // oscillator: y(s) = e^(−γs) (A cos ωd s + B sin ωd s). The contact
        // ends where δ = 0, y = c = −δ_eq, on the way down.
        let c = -a_c / self.omega0_sq;
        let (a, b) = (delta + c, (v + g * (delta + c)) / wd);
        let y = |s: f64| {
            let (sin, cos) = (wd * s).sin_cos();
            (-g * s).exp() * (a * cos + b * sin)
        };
        let dy = |s: f64| {
            let (sin, cos) = (wd * s).sin_cos();
            (-g * s).exp() * (v * cos - (self.omega0_sq * a + g * v) / wd * sin)
        };
        let rest = dt - t;
        // y rises to its peak, then falls monotonically to zero at
        // ωd s0 = π − φ, φ = atan2(A, B): the end lies in [peak, s0].
        let phi = a.atan2(b);
        let s0 = (std::f64::consts::PI - phi) / wd;
        let peak = (((wd / g.max(f64::MIN_POSITIVE)).atan() - phi) / wd).max(0.0);
        let ends = rest >= s0 || (rest > peak && y(rest) <= c);
        let s = if ends {
            // Newton from the zero, kept inside the bracket by bisection.
            let (mut lo, mut hi) = (peak, rest.min(s0));
            let mut s = hi;
            for _ in 0..100 {
                let f = y(s) - c;
                if f > 0.0 {
                    lo = s;
                } else if f < 0.0 {
                    hi = s;
                } else {
                    break;
                }
                let step = f / dy(s);
                let next = s - step;
                if next > lo && next < hi {
                    s = next;
                    if step.abs() <= 4.0 * f64::EPSILON * s {
                        break;
                    }
                } else if hi - lo <= 4.0 * f64::EPSILON * hi {
                    break;
                } else {
                    s = 0.5 * (lo + hi);
                }
            }
            s
        } else {
            rest
        };
        let v_s = dy(s);
        if ends {
            // Apart again within the step: free flight to its end.
            let mut e = free(0.0, v_s, rest - s);
            e.contact_time = s;
            return e;
        }
        StepEnd {
            delta_end: y(s) - c,
            v_end: v_s,
            contact_time: s,
            in_contact_at_end: true,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two bodies of m12 = 1/2 meeting at approach speed 2, stepped with
    /// [`NormalContact::over_step`] at 15 steps per contact from an
    /// arbitrary phase: the restitution, the duration and (e = 1) the
    /// energy are those of the continuous problem to rounding.
    #[test]
    fn a_binary_contact_is_exact_at_any_phase() {
        let tau = 0.1;
        for e in [0.5f64, 0.9, 1.0] {
            let ln = e.ln();
            let nc = NormalContact::new((PI * PI + ln * ln) / (tau * tau), -2.0 * ln / tau);
            for (phase, steps) in [
                (0.0, 15.0),
                (0.137, 15.0),
                (0.5, 15.0),
                (0.999, 15.0),
                (0.3, 5.0),
                (0.7, 2.0),
                (0.4, 0.5),
            ] {
                let dt = tau / steps;
                let (mut delta, mut v) = (-(phase + 1.0) * 2.0 * dt, 2.0);
                let mut touched = 0.0;
                for _ in 0..40 {
                    let s = nc.over_step(delta, v, 0.0, dt);
                    (delta, v, touched) = (s.delta_end, s.v_end, touched + s.contact_time);
                }
                assert!(((-v / 2.0) - e).abs() < 1e-13, "e = {e}, phase {phase}: {}", -v / 2.0);
                assert!((touched / tau - 1.0).abs() < 1e-12, "duration {}", touched / tau);
            }
        }
    }
}

/// The tangential spring's update through [`SoftSphere::tangential`]
/// (sticking: μ large) with the runtime's kick on the contact point's
/// effective mass (2/7) m12: bounded just above the smallest stable steps
/// per collision, growing just below it.
#[cfg(test)]
#[test]
fn the_tangential_spring_is_stable_exactly_down_to_the_bound() {
    let (e, tau, kt, etat) = (0.9f64, 1.0, 2.0 / 7.0, 0.5);
    let min = min_steps_tangential(kt, etat, e);
    let ln = e.ln();
    let model = |steps: f64| SoftSphere {
        c: Config {
            restitution: e,
            tau_col: tau,
            tau_col_over_dt: None,
            steps_per_collision: steps,
            friction: 1e12,
            tangential_stiffness: kt,
            tangential_damping: etat,
            overlap_tolerance: OVERLAP_TOLERANCE,
        },
        k_per_m: (PI * PI + ln * ln) / (tau * tau),
        eta_per_m: -2.0 * ln / tau,
        n_particles: 2,
    };
    let amplitude = |steps: f64| {
        let m = model(steps);
        let (m12, h) = (0.5, tau / steps);
        let n = [0.0, 0.0, 1.0];
        let mut hs = [0.0; 3];
        let mut v = 1.0;
        let mut peak: f64 = 0.0;
        for k in 0..400 {
            let ft = m.tangential(&mut hs, n, [v, 0.0, 0.0], 0.0, 1.0, h, true, m12);
            v += h * ft[0] / (2.0 / 7.0 * m12);
            if k >= 200 {
                peak = peak.max(v.abs() + hs[0].abs());
            }
        }
        peak
    };
    assert!(amplitude(min * 1.01) < 10.0, "unstable above the bound {min}");
    assert!(amplitude(min * 0.99) > 1e3, "stable below the bound {min}");
}

mesoflow_abi::export_plugin! {
    name = "soft-sphere",
    models = [Registration::collision::<SoftSphere>()],
}
