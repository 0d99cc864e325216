//! What this process writes of a snapshot: alone the whole box and every
//! particle; on several ranks its block of the box and its own particles,
//! which every rank writes into one file (the outputs' parallel HDF5).
//! Nothing here gathers: a rank reads only what it holds.

use super::fluid_blocks::on_block;
use super::*;
use crate::parallel::{Block, Cart};

/// This rank's part of a field snapshot: its block of the box (alone, the
/// whole box), its cells in order (x fastest).
pub struct FieldPart {
    /// The cells this part holds.
    pub block: Block,
    /// The fluid velocity at the cell centres, the mean of each cell's two
    /// faces, 3 components per cell (components innermost).
    pub velocity: Vec<f64>,
    /// αp and αf of the coupling's last projection (two-way coupling;
    /// otherwise none: they are the snapshot's own deposit of the whole
    /// particle set).
    pub alpha: Option<[Vec<f64>; 2]>,
}

/// The cells of `block` of a whole box's field `whole` (a box of `cells`,
/// x fastest), in the block's order.
pub(super) fn block_rows(whole: &[f64], cells: [usize; 3], block: Block) -> Vec<f64> {
    let [nx, ny, _] = cells;
    let [bx, by, bz] = block.cells;
    let o = block.offset;
    let mut part = Vec::with_capacity(block.len());
    for k in 0..bz {
        for j in 0..by {
            let row = nx * ((o[1] + j) + ny * (o[2] + k));
            part.extend_from_slice(&whole[row..row + bx]);
        }
    }
    part
}

impl Simulation {
    /// This rank's block of the box (alone, the whole box) and its
    /// decomposition (none alone).
    pub fn snapshot_block(&self) -> (Block, Option<&'static Cart<'static>>) {
        match &self.dist {
            Some(d) => (d.cart().block, Some(d.cart())),
            None => (
                Block {
                    offset: [0; 3],
                    cells: self.mesh.cells,
                },
                None,
            ),
        }
    }

    /// The fluid's fields as this rank holds them: its block's, ghosted
    /// (the gas on blocks), or the whole box's; checked either way.
    pub(super) fn held_fluid_fields(&self) -> Result<FluidFieldsV1<'_>> {
        match on_block(&self.dist) {
            Some(on) => {
                let f = rerr(self.fluid.fields(), "fluid")?;
                on.check_block_fields(&f)?;
                Ok(f)
            }
            None => super::forces::validated_fields(&self.fluid, self.mesh.n_cells(), &self.case.fluid.model),
        }
    }

    /// This rank's part of a field snapshot, from the fields it holds: its
    /// block's (the gas on blocks) or the whole box's (alone, or the gas
    /// replicated on every rank). The cell-centre means are the whole
    /// box's bits: each takes the same two face values.
    pub fn field_part(&self) -> Result<FieldPart> {
        let (block, _) = self.snapshot_block();
        let n = self.mesh.cells;
        let [bx, by, bz] = block.cells;
        let o = block.offset;
        let on = on_block(&self.dist);
        let f = self.held_fluid_fields()?;
        // Where cell (i, j, k) of the block is stored: the block's ghosted
        // layout (its upper neighbours in y and z are ghosts), or the whole
        // box with its periodic wrap. x is whole either way and wraps.
        let at = |i: usize, j: usize, k: usize| -> usize {
            match on {
                Some(on) => on.layout().at((i % bx) as isize, j as isize, k as isize),
                None => self.mesh.index(i % n[0], (o[1] + j) % n[1], (o[2] + k) % n[2]),
            }
        };
        let mut velocity = vec![0.0; 3 * block.len()];
        for c in 0..3 {
            let v = f.velocity.slices()[c];
            if v.is_empty() {
                continue;
            }
            let mut a = 0;
            for k in 0..bz {
                for j in 0..by {
                    for i in 0..bx {
                        let mut up = [i, j, k];
                        up[c] += 1;
                        velocity[3 * a + c] = 0.5 * (v[at(i, j, k)] + v[at(up[0], up[1], up[2])]);
                        a += 1;
                    }
                }
            }
        }
        let alpha = match (self.coupling.two_way, on) {
            (false, _) => None,
            (true, Some(on)) => Some(on.alpha_part()),
            (true, None) => {
                let whole = [self.coupling.alpha_p(), self.coupling.alpha_f.as_slice()];
                Some(whole.map(|w| block_rows(w, n, block)))
            }
        };
        Ok(FieldPart { block, velocity, alpha })
    }

    /// The number of particles of the whole run (every rank calls this
    /// together).
    pub fn particles_total(&self) -> usize {
        match &self.dist {
            Some(d) => d
                .cart()
                .all_gather(&[self.particles.len() as u64])
                .iter()
                .map(|r| r[0] as usize)
                .sum(),
            None => self.particles.len(),
        }
    }
}
