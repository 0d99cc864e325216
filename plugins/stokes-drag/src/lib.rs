//! # `stokes` — linear (Stokes) drag
//!
//! ```text
//! a_drag = (u_f[x_p] − u_p) / τp,   τp = ρp dp² / (18 ρf ν)
//! ```
//!
//! Stokes (1851); the drag law of Capecelatro, Desjardins & Fox (2014),
//! eq. 2.2, which neglects the nonlinear volume-fraction and Reynolds-number
//! corrections for consistency with Fox (2014). Valid for particle Reynolds
//! numbers Re_p = |u_f − u_p| dp/ν ≲ 1 and dilute suspensions.
//!
//! Returned as the implicit coefficient β = 1/τp with no explicit
//! remainder, so the runtime's exponential integrator is exact for it.
//!
//! | parameter | meaning | default |
//! |---|---|---|
//! | (none) | the model takes no parameters; ρp, ρf, ν and dp come from the scene | |

use mesoflow_abi::{DragInputV1, DragModel, DragOutputV1, PluginError, Registration, Setup};
use serde::Deserialize;

/// The Stokes drag law.
pub struct Stokes;

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Config {}

impl DragModel for Stokes {
    const NAME: &'static str = "stokes";
    const VERSION: &'static str = env!("CARGO_PKG_VERSION");
    const DESCRIPTION: &'static str = "linear Stokes drag, beta = 18 rho_f nu / (rho_p d_p^2) (Stokes 1851)";

    fn new(setup: &Setup<'_>) -> Result<Self, PluginError> {
        let Config {} = setup.parse_config()?;
        Ok(Stokes)
    }

    fn config(&self) -> String {
        String::new()
    }

    fn compute(&self, input: &DragInputV1<'_>, output: &mut DragOutputV1<'_>) -> Result<(), PluginError> {
        let c = 18.0 * input.rho_f * input.nu / input.rho_p;
        let [rx, ry, rz] = output.rest.slices_mut();
        for (beta, d) in output.beta.iter_mut().zip(input.diameter.iter()) {
            *beta = c / (d * d);
        }
        rx.fill(0.0);
        ry.fill(0.0);
        rz.fill(0.0);
        Ok(())
    }
}

mesoflow_abi::export_plugin! {
    name = "stokes-drag",
    models = [Registration::drag::<Stokes>()],
}
