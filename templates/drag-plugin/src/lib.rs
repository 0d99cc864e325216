//! # `tenneti` — the Tenneti, Garg & Subramaniam (2011) drag law
//!
//! A mesoflow plugin built against the interface crate alone (the
//! template of `docs/plugins.md`). The mean drag on a particle in a random
//! assembly at solid fraction φ = 1 − αf and mean-slip Reynolds number
//! Re_m = αf |W| dp/ν, W = u_f − u_p (Tenneti, Garg & Subramaniam, Int. J.
//! Multiphase Flow 37, 2011, from particle-resolved simulations,
//! 0.01 ≤ Re_m ≤ 300, φ ≤ 0.5):
//!
//! ```text
//! F_d = 3π μ dp αf F(φ, Re_m) W
//! F   = (1 + 0.15 Re_m^0.687)/αf³ + 5.81 φ/αf³ + 0.48 φ^(1/3)/αf⁴
//!       + φ³ Re_m (0.95 + 0.61 φ³/αf²)
//! ```
//!
//! per unit particle mass a = β W with β = αf F/τp, τp = ρp dp²/(18 ρf ν),
//! returned as the implicit coefficient (no explicit remainder). At φ → 0,
//! F is Schiller & Naumann's 1 + 0.15 Re^0.687. F includes the share of
//! the mean pressure gradient the correlation was fitted with; mesoflow
//! also applies the resolved ∇p to the particles, an O(φ) overlap in dense
//! two-way runs that this template leaves as the paper defines F.
//!
//! | parameter | meaning | default |
//! |---|---|---|
//! | `max_solid_fraction` | refuse αf below 1 − this (the fit's range) | `0.5` |

use mesoflow_abi::{DragInputV1, DragModel, DragOutputV1, PluginError, Registration, Setup};
use serde::Deserialize;

/// The drag law.
pub struct Tenneti {
    max_phi: f64,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Config {
    max_solid_fraction: Option<f64>,
}

/// F(φ, Re_m) of Tenneti, Garg & Subramaniam (2011).
pub fn normalized_drag(phi: f64, re_m: f64) -> f64 {
    let af = 1.0 - phi;
    let af3 = af * af * af;
    (1.0 + 0.15 * re_m.powf(0.687)) / af3
        + 5.81 * phi / af3
        + 0.48 * phi.cbrt() / (af3 * af)
        + phi * phi * phi * re_m * (0.95 + 0.61 * phi * phi * phi / (af * af))
}

impl DragModel for Tenneti {
    const NAME: &'static str = "tenneti";
    const VERSION: &'static str = env!("CARGO_PKG_VERSION");
    const DESCRIPTION: &'static str =
        "Tenneti, Garg & Subramaniam (2011) drag for random assemblies: F(phi, Re_m), beta = alpha_f F / tau_p";

    fn new(setup: &Setup<'_>) -> Result<Self, PluginError> {
        let c: Config = setup.parse_config()?;
        let max_phi = c.max_solid_fraction.unwrap_or(0.5);
        if !(max_phi > 0.0 && max_phi < 1.0) {
            return Err(PluginError::at_key(
                "max_solid_fraction",
                format!("must be in (0, 1) (got {max_phi})"),
            ));
        }
        Ok(Tenneti { max_phi })
    }

    fn config(&self) -> String {
        format!("max_solid_fraction = {:?}\n", self.max_phi)
    }

    fn compute(&self, input: &DragInputV1<'_>, output: &mut DragOutputV1<'_>) -> Result<(), PluginError> {
        let [upx, upy, upz] = input.velocity.slices();
        let [ufx, ufy, ufz] = input.fluid_velocity.slices();
        let inv_tau0 = 18.0 * input.rho_f * input.nu / input.rho_p;
        let [rx, ry, rz] = output.rest.slices_mut();
        for (i, beta) in output.beta.iter_mut().enumerate() {
            let af = input.alpha_f[i];
            let phi = 1.0 - af;
            if !(phi >= 0.0 && phi <= self.max_phi) {
                return Err(PluginError::new(format!(
                    "alpha_f = {af} at a particle is outside the correlation's range (solid fraction 0 to max_solid_fraction = {})",
                    self.max_phi
                )));
            }
            let w = [ufx[i] - upx[i], ufy[i] - upy[i], ufz[i] - upz[i]];
            let d = input.diameter[i];
            let re_m = af * (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt() * d / input.nu;
            *beta = af * normalized_drag(phi, re_m) * inv_tau0 / (d * d);
        }
        rx.fill(0.0);
        ry.fill(0.0);
        rz.fill(0.0);
        Ok(())
    }
}

mesoflow_abi::export_plugin! {
    name = "tenneti-drag",
    models = [Registration::drag::<Tenneti>()],
}
