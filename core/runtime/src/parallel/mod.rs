//! Distributed runs: the box's decomposition over ranks and the exchanges
//! between them (issue 14; docs/distributed.md has the design and what is
//! distributed so far).
//!
//! The runtime alone links MPI (cargo feature `mpi`, on by default); the
//! plugins stay free of it and will receive these operations through the
//! host interface. Everything here gives the same bits on any number of
//! ranks and grid shape: halos and transposes only copy, and reductions
//! add in a fixed global order ([`comm::Cart::sum_lines`]).

pub mod comm;
pub mod decomp;
pub mod deposit;
pub mod halo;
pub mod particles;
pub mod ranges;
pub mod transpose;

pub use comm::{Cart, Comm, Group, Launch, Plain};
pub use decomp::{Block, Decomposition, Limits};
pub use deposit::deposit_block;
pub use halo::{Ghosted, GhostedField};
pub use particles::{
    ghosts, ghosts_within, migrate, migrate_with, ownership, with_ghosts, Columns, Contacts, GhostPlan, Owners, Reach,
    PARTICLE_VALUES,
};
pub use transpose::{Pencil, Pencils};

use anyhow::{anyhow, bail, Result};

use crate::case::Case;
use crate::spans::Part;

/// Ghost layers around a block: one for the default models' stencils
/// (second-order staggered differences, trilinear interpolation and
/// deposition) and one of margin for particles that cross into a
/// neighbour's block during a step, before they migrate.
pub const HALO: usize = 2;

/// The limits a case's decomposition respects: [`HALO`], and blocks of
/// whole statistics blocks when the statistics table has a `block` (cells
/// per edge) — no statistics block then straddles two ranks.
pub fn limits(case: &Case) -> Limits {
    let quantum = case
        .spec
        .statistics
        .as_ref()
        .and_then(|t| t.get("block"))
        .and_then(|v| v.as_integer())
        .filter(|&b| b >= 1)
        .map_or(1, |b| b as usize);
    Limits { halo: HALO, quantum }
}

/// The ranks of the case's own `[parallel] grid`, if it has one (refused,
/// naming the key, if its product is zero or does not fit).
pub fn grid_ranks(case: &Case) -> Result<Option<usize>> {
    let Some(g) = case.spec.parallel.grid else {
        return Ok(None);
    };
    match g[0].checked_mul(g[1]).and_then(|n| usize::try_from(n).ok()) {
        Some(n) if n > 0 => Ok(Some(n)),
        _ => bail!(
            "{}: parallel.grid: [{}, {}] is not a number of ranks (each entry >= 1)",
            case.locate(&["parallel", "grid"], Part::Value),
            g[0],
            g[1]
        ),
    }
}

/// The decomposition of `case` over `ranks` ranks: the case's
/// `[parallel] grid`, which must have `ranks` ranks, or else the grid
/// [`Decomposition::auto`] chooses. Errors name the case file's line and key.
pub fn decomposition(case: &Case, ranks: usize) -> Result<Decomposition> {
    let cells = case.scene.mesh.cells;
    let lim = limits(case);
    let Some(g) = case.spec.parallel.grid else {
        return Decomposition::auto(cells, ranks, lim).map_err(|e| anyhow!("{}: {e}", case.file));
    };
    let at = case.locate(&["parallel", "grid"], Part::Value);
    let n = grid_ranks(case)?.unwrap_or(0);
    let grid = g.map(|p| p as usize);
    if n != ranks {
        bail!(
            "{at}: parallel.grid: [{}, {}] is {n} ranks; the run has {ranks}",
            grid[0],
            grid[1]
        );
    }
    Decomposition::new(cells, grid, lim).map_err(|e| anyhow!("{at}: parallel.grid: {e}"))
}
