//! # `prescribed` — a fluid that is given, not solved
//!
//! For one-way coupled cases: the particles feel the fluid, the fluid does
//! not feel them. Three flows, evaluated exactly on the staggered (MAC)
//! faces of the scene's mesh:
//!
//! * `rest` — u_f = 0.
//! * `uniform` — u_f = `velocity`, constant.
//! * `taylor-green` — the decaying 2-D Taylor–Green vortex in the x–y
//!   plane (Taylor & Green 1937), an exact Navier–Stokes solution with
//!   a = 2π/Lx, b = 2π/Ly:
//!
//!   ```text
//!   u = U sin(a x) cos(b y) F,   v = −U (a/b) cos(a x) sin(b y) F,   w = 0
//!   p = (ρf U²/4) [cos(2 a x) + (a/b)² cos(2 b y)] F²,   F = exp(−ν (a² + b²) t)
//!   ∇·σ = ρf ν ∇²u = −ρf ν (a² + b²) u
//!   ```
//!
//! With `hydrostatic = true` the fluid also carries the hydrostatic
//! pressure gradient ∇p = ρf g, so particles feel buoyancy and settle at
//! τp g (1 − ρf/ρp).
//!
//! | parameter | meaning | default |
//! |---|---|---|
//! | `flow` | `"rest"`, `"uniform"` or `"taylor-green"` | `"rest"` |
//! | `velocity` | uniform velocity (case units), `uniform` only | `[0, 0, 0]` |
//! | `amplitude` | U, `taylor-green` only | `1.0` |
//! | `hydrostatic` | add ∇p = ρf g | `false` |

use std::f64::consts::PI;

use mesoflow_abi::{
    FluidFieldsV1, FluidModel, FluidStepV1, FootprintV1, MeshV1, PluginError, Registration, SceneV1, Setup, Vec3Ref,
};
use serde::{Deserialize, Serialize};

#[derive(Deserialize, Serialize, Clone, Copy, PartialEq, Debug)]
#[serde(rename_all = "kebab-case")]
enum Flow {
    Rest,
    Uniform,
    TaylorGreen,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawConfig {
    flow: Option<Flow>,
    velocity: Option<[f64; 3]>,
    amplitude: Option<f64>,
    hydrostatic: Option<bool>,
}

#[derive(Serialize, Debug, Clone)]
struct Config {
    flow: Flow,
    #[serde(skip_serializing_if = "Option::is_none")]
    velocity: Option<[f64; 3]>,
    #[serde(skip_serializing_if = "Option::is_none")]
    amplitude: Option<f64>,
    hydrostatic: bool,
}

/// Staggered vector field: one array per component, each on its own faces.
#[derive(Default)]
struct Faces {
    c: [Vec<f64>; 3],
}

impl Faces {
    fn view(&self) -> Vec3Ref<'_> {
        Vec3Ref::new(&self.c[0], &self.c[1], &self.c[2])
    }
}

/// The prescribed fluid.
pub struct Prescribed {
    config: Config,
    scene: SceneV1,
    velocity: Faces,
    grad_p: Faces,
    div_sigma: Faces,
    /// The time the fields were last evaluated at (the whole state).
    t_eval: f64,
}

/// Position of the face of component `c` with index (i, j, k).
fn face_position(mesh: &MeshV1, c: usize, i: usize, j: usize, k: usize) -> [f64; 3] {
    let idx = [i, j, k];
    let mut x = [0.0; 3];
    for d in 0..3 {
        let shift = if d == c { 0.0 } else { 0.5 };
        x[d] = mesh.origin[d] + (idx[d] as f64 + shift) * mesh.spacing[d];
    }
    x
}

impl Prescribed {
    /// Evaluate every field at time `t`.
    fn evaluate(&mut self, t: f64) {
        self.t_eval = t;
        let mesh = self.scene.mesh;
        let n = mesh.n_cells();
        let s = &self.scene;
        let hydro = if self.config.hydrostatic {
            Some(s.gravity.map(|g| s.rho_f * g))
        } else {
            None
        };
        match self.config.flow {
            Flow::Rest | Flow::Uniform => {
                if self.config.flow == Flow::Uniform {
                    let v = self.config.velocity.unwrap_or([0.0; 3]);
                    self.velocity.c = v.map(|vc| vec![vc; n]);
                }
                // ∇·σ = 0 for a uniform flow: left empty (zero).
            }
            Flow::TaylorGreen => {
                let l = mesh.lengths();
                let (a, b) = (2.0 * PI / l[0], 2.0 * PI / l[1]);
                let u0 = self.config.amplitude.unwrap_or(1.0);
                let f = (-s.nu * (a * a + b * b) * t).exp();
                let mut vel = [vec![0.0; n], vec![0.0; n], vec![0.0; n]];
                let mut gp = [vec![0.0; n], vec![0.0; n], vec![0.0; n]];
                let mut ds = [vec![0.0; n], vec![0.0; n], vec![0.0; n]];
                for c in 0..2 {
                    for k in 0..mesh.cells[2] {
                        for j in 0..mesh.cells[1] {
                            for i in 0..mesh.cells[0] {
                                let x = face_position(&mesh, c, i, j, k);
                                let (ax, by) = (a * (x[0] - mesh.origin[0]), b * (x[1] - mesh.origin[1]));
                                let id = mesh.index(i, j, k);
                                let (uc, dpc) = if c == 0 {
                                    (
                                        u0 * ax.sin() * by.cos() * f,
                                        // ∂p/∂x = −(ρ U² a / 2) sin(2 a x) F²
                                        -s.rho_f * u0 * u0 * a / 2.0 * (2.0 * ax).sin() * f * f,
                                    )
                                } else {
                                    (
                                        -u0 * (a / b) * ax.cos() * by.sin() * f,
                                        -s.rho_f * u0 * u0 * a * a / (2.0 * b) * (2.0 * by).sin() * f * f,
                                    )
                                };
                                vel[c][id] = uc;
                                gp[c][id] = dpc;
                                ds[c][id] = -s.rho_f * s.nu * (a * a + b * b) * uc;
                            }
                        }
                    }
                }
                self.velocity.c = vel;
                self.grad_p.c = gp;
                self.div_sigma.c = ds;
            }
        }
        if let Some(h) = hydro {
            for c in 0..3 {
                if self.grad_p.c[c].is_empty() {
                    self.grad_p.c[c] = vec![0.0; n];
                }
                for v in &mut self.grad_p.c[c] {
                    *v += h[c];
                }
            }
            // Keep all three components present (equal lengths).
        }
        for field in [&mut self.velocity, &mut self.grad_p, &mut self.div_sigma] {
            if field.c.iter().any(|c| !c.is_empty()) {
                for c in &mut field.c {
                    if c.is_empty() {
                        *c = vec![0.0; n];
                    }
                }
            }
        }
    }
}

impl FluidModel for Prescribed {
    const NAME: &'static str = "prescribed";
    const VERSION: &'static str = env!("CARGO_PKG_VERSION");
    const DESCRIPTION: &'static str =
        "prescribed fluid: gas at rest, uniform flow, or the decaying Taylor-Green vortex (Taylor & Green 1937)";

    fn new(setup: &Setup<'_>) -> Result<Self, PluginError> {
        let raw: RawConfig = setup.parse_config()?;
        let flow = raw.flow.unwrap_or(Flow::Rest);
        if raw.velocity.is_some() && flow != Flow::Uniform {
            return Err(PluginError::at_key(
                "velocity",
                "`velocity` applies only to flow = \"uniform\"",
            ));
        }
        if raw.amplitude.is_some() && flow != Flow::TaylorGreen {
            return Err(PluginError::at_key(
                "amplitude",
                "`amplitude` applies only to flow = \"taylor-green\"",
            ));
        }
        if let Some(v) = raw.velocity {
            if v.iter().any(|c| !c.is_finite()) {
                return Err(PluginError::at_key("velocity", "components must be finite"));
            }
        }
        if let Some(a) = raw.amplitude {
            if !a.is_finite() {
                return Err(PluginError::at_key("amplitude", "must be finite"));
            }
        }
        let config = Config {
            flow,
            velocity: (flow == Flow::Uniform).then(|| raw.velocity.unwrap_or([0.0; 3])),
            amplitude: (flow == Flow::TaylorGreen).then(|| raw.amplitude.unwrap_or(1.0)),
            hydrostatic: raw.hydrostatic.unwrap_or(false),
        };
        let mut me = Prescribed {
            config,
            scene: setup.scene,
            velocity: Faces::default(),
            grad_p: Faces::default(),
            div_sigma: Faces::default(),
            t_eval: 0.0,
        };
        me.evaluate(0.0);
        Ok(me)
    }

    fn config(&self) -> String {
        toml::to_string(&self.config).unwrap_or_default()
    }

    fn accepts_exchange(&self) -> bool {
        false
    }

    fn save_state(&self) -> Result<Vec<u8>, PluginError> {
        Ok(self.t_eval.to_le_bytes().to_vec())
    }

    fn restore_state(&mut self, state: &[u8]) -> Result<(), PluginError> {
        let t: [u8; 8] = state
            .try_into()
            .map_err(|_| PluginError::new(format!("the checkpointed state has {} bytes, expected 8", state.len())))?;
        self.evaluate(f64::from_le_bytes(t));
        Ok(())
    }

    fn advance(&mut self, step: &FluidStepV1<'_>) -> Result<(Vec<f64>, [f64; 3]), PluginError> {
        if self.config.flow == Flow::TaylorGreen {
            self.evaluate(step.time + step.dt);
        }
        // Prescribed: no body force acts on it.
        Ok((Vec::new(), [0.0; 3]))
    }

    fn fields(&self) -> FluidFieldsV1<'_> {
        FluidFieldsV1 {
            velocity: self.velocity.view(),
            momentum: Vec3Ref::empty(),
            grad_p: self.grad_p.view(),
            div_sigma: self.div_sigma.view(),
        }
    }

    fn time_step_limit(&self, _cfl: f64, _alpha_f: &[f64]) -> (f64, String) {
        (f64::INFINITY, "prescribed fluid (no limit)".to_string())
    }

    /// The fields it holds, one `f64` per face: the velocity (uniform: 3
    /// arrays, Taylor–Green: 3 with the pressure gradient and viscous
    /// stress, 9), the hydrostatic pressure gradient (3); twice that while
    /// a new time is evaluated beside the old fields.
    fn footprint(setup: &Setup<'_>) -> Result<Option<FootprintV1>, PluginError> {
        let raw: RawConfig = setup.parse_config()?;
        let arrays = match raw.flow.unwrap_or(Flow::Rest) {
            Flow::Rest => 0,
            Flow::Uniform => 3,
            Flow::TaylorGreen => 9,
        } + if raw.hydrostatic.unwrap_or(false) { 3 } else { 0 };
        Ok(Some(FootprintV1::f64_arrays(2 * arrays, setup.scene.mesh.n_cells())))
    }
}

mesoflow_abi::export_plugin! {
    name = "prescribed",
    models = [Registration::fluid::<Prescribed>()],
}
