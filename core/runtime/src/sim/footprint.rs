//! The memory a case will hold, before anything is allocated: the
//! runtime's own arrays counted from the case, each model's as it reports
//! it ([`mesoflow_abi::FootprintV1`]). `mesoflow check` prints it for cases
//! too large to build; `tests/memory.rs` holds it against the measured
//! maximum resident set of runs.

use anyhow::{anyhow, Result};
use mesoflow_abi::{HostV2, ModelKind};

use crate::case::{Case, CouplingMode, Integrator};
use crate::loader::{CreateError, Registry};

use super::setup::model_setup;

/// One holder of memory.
#[derive(Debug, Clone)]
pub struct Share {
    /// What holds it.
    pub what: String,
    /// Bytes held while the run steps.
    pub bytes: u64,
    /// Bytes added for the moment of a checkpoint.
    pub checkpoint_bytes: u64,
    /// The part of `bytes` held per particle (a distributed run's ranks
    /// divide it with the particles).
    pub particle_bytes: u64,
    /// Held only inside the model's own calls, never while a checkpoint is
    /// written (a statistics model's scratch of a sample or a field output).
    pub transient: bool,
}

/// The case's memory, share by share.
#[derive(Debug, Clone, Default)]
pub struct Footprint {
    /// The runtime's and the models' shares.
    pub shares: Vec<Share>,
    /// Models that do not report theirs (`[section] "model"`).
    pub unreported: Vec<String>,
}

impl Footprint {
    /// The peak: at a checkpoint (the run writes one at its end at least),
    /// everything held but the transient shares plus everything a
    /// checkpoint adds; or, if larger, everything held while stepping.
    pub fn peak(&self) -> u64 {
        let at_checkpoint: u64 = self
            .shares
            .iter()
            .map(|s| if s.transient { 0 } else { s.bytes } + s.checkpoint_bytes)
            .sum();
        at_checkpoint.max(self.stepping())
    }

    /// Everything held while stepping.
    pub fn stepping(&self) -> u64 {
        self.shares.iter().map(|s| s.bytes).sum()
    }
}

/// Bytes per particle of the runtime's particle arrays: the state (id,
/// position, velocity, angular velocity, diameter: 11 words) and the
/// sort's work arrays (cell and permutation as u32, the gather's spare
/// value, through which the ids' bits pass too: 2 words).
pub const PARTICLE_STATE_BYTES: u64 = 8 * 11 + 2 * 8;

/// Bytes per cell of the runtime's particle index: the cell starts
/// (`usize`) and the sort's running copy of them (u32).
pub const CELL_INDEX_BYTES: u64 = 8 + 4;

/// The runtime's own shares for `case`.
pub fn runtime_shares(case: &Case) -> Vec<Share> {
    let n = case.scene.n_particles as u64;
    let nc = case.scene.mesh.n_cells() as u64;
    let two_way = case.spec.coupling.mode == CouplingMode::TwoWay;
    let colliding = case.collisions.is_some();
    let rk2 = case.spec.particles.integrator == Integrator::Rk2;
    let mut out = Vec::new();
    let mut push = |what: &str, bytes: u64, particle_bytes: u64| {
        out.push(Share {
            what: what.to_string(),
            bytes,
            checkpoint_bytes: 0,
            particle_bytes,
            transient: false,
        })
    };
    // A checkpoint writes the particle and coupling arrays from where they
    // live, in pieces: it adds nothing of their size.
    push(
        "runtime: particles (state, sort work) and the mesh's cell index",
        n * PARTICLE_STATE_BYTES + CELL_INDEX_BYTES * nc,
        n * PARTICLE_STATE_BYTES,
    );
    // Per particle stage arrays: fluid velocity, αf, resolved stress, β,
    // the rest of the drag and the deposition weight (12 words); two-way, the start velocity, exchange and the implicit
    // coupling force (9); rk2's start state (6); colliding, mass and
    // moment of inertia (2).
    let words = 12 + if two_way { 9 } else { 0 } + if rk2 { 6 } else { 0 } + if colliding { 2 } else { 0 };
    push("runtime: particle stage arrays", 8 * words * n, 8 * words * n);
    if two_way {
        // αf, αf of the step before and the deposition buffer of 4 fields
        // (αp and the exchange after a projection).
        push("runtime: coupling fields (6 per cell)", 8 * 6 * nc, 0);
    }
    if two_way && case.spec.coupling.fluid_response == crate::case::FluidResponse::Local {
        // The gas's rate (3 fields, also in a checkpoint) and the deposit
        // of the particles' fluid forces (4); per particle A, B, κ and φ.
        let (cells, per) = super::Response::words();
        push(
            "runtime: fluid response",
            8 * (cells as u64 * nc + per as u64 * n),
            8 * per as u64 * n,
        );
    }
    if colliding {
        // Cell of each particle and the cell order (u32), the cell starts
        // and their running copy (at most two cells per particle), the
        // kick lengths; pairs within the reach (diameter + 0.3 d skin) at
        // 5 <alpha_p> (clusters), each with its candidate entry, indices,
        // separation, four force/torque 3-vectors and three history words.
        let reach = 1.3f64;
        let neighbours = case.scene.volume_fraction.min(0.2) * 5.0 * (2.0 * reach).powi(3);
        let pairs = (0.5 * neighbours * n as f64).ceil() as u64;
        let lists = n * (4 + 4 + 2 * 2 * 8 + 8) + pairs * (8 + 8 + 8 * 15 + 8 * 3);
        push("runtime: collision lists", lists, lists);
    }
    out
}

/// The case's footprint: the runtime's shares and each model's.
pub fn footprint(case: &Case, registry: &Registry, host: HostV2) -> Result<Footprint> {
    let mut f = Footprint {
        shares: runtime_shares(case),
        unreported: Vec::new(),
    };
    let tables = [
        (ModelKind::Fluid, Some(&case.fluid)),
        (ModelKind::Drag, case.drag.as_ref()),
        (ModelKind::Filter, case.filter.as_ref()),
        (ModelKind::Collision, case.collisions.as_ref()),
        (ModelKind::Statistics, case.statistics.as_ref()),
    ];
    for (kind, t) in tables {
        let Some(t) = t else { continue };
        let who = format!("[{}] \"{}\"", t.section, t.model);
        match registry.footprint(kind, &t.model, &model_setup(case, t, host)) {
            // A statistics model works inside its sample and field output
            // only; the runtime checkpoints outside them.
            Ok((Some(fp), _)) => f.shares.push(Share {
                what: who,
                bytes: fp.bytes,
                checkpoint_bytes: fp.checkpoint_bytes,
                particle_bytes: 0,
                transient: kind == ModelKind::Statistics,
            }),
            Ok((None, _)) => f.unreported.push(who),
            Err(CreateError::Unknown(m)) => return Err(anyhow!("[{}] model: {m}", t.section)),
            Err(CreateError::Plugin { plugin, error, .. }) => {
                return Err(anyhow!("{who} (plugin '{plugin}'): footprint: {}", error.message))
            }
        }
    }
    Ok(f)
}
