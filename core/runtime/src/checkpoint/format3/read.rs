//! Reading a format-3 checkpoint (its layout and checksum: `format3.rs`):
//! whole by one process, or each rank its part.

use anyhow::{anyhow, bail, Result};

use super::super::{f64s, u64s, SimState};
use super::{
    contact_piece, everyone, lines_piece, particle_piece, piece, Values, View, BLOBS, COUNTERS, COUPLING,
    PARTICLE_WORDS,
};
use crate::parallel::ranges::{member, range_start};
use crate::parallel::{Block, Cart};

/// What one process reads of a format-3 checkpoint: the state without its
/// particles and contacts (its fields whole), the outputs' state, the
/// particles of its id range (records of [`PARTICLE_WORDS`] words, in row
/// order from `lo`) and its share of the contact rows (the pair, then the
/// history, as bits).
pub struct RankRead {
    /// The state but its particles and contacts.
    pub sim: SimState,
    /// The outputs' state.
    pub outputs: Vec<u8>,
    /// The first id of this process's range.
    pub lo: usize,
    /// Its particles, in row (id) order.
    pub particles: Vec<u64>,
    /// Its contact rows.
    pub contacts: Vec<u64>,
    /// The fluid's state in `sim` is a cell state of this rank's block
    /// (read so because the gas runs on the blocks), not of the whole box.
    pub fluid_of_block: bool,
}

/// Read this process's part of a format-3 checkpoint (`cart`: its id range
/// and share of the contacts, and with `fluid_by_block` its block of the
/// fluid's cell state; none: all of it), every rank together, and check
/// the whole file against its checksum `want` (none: only form it). With
/// the checksum formed over what every rank read.
pub(in crate::checkpoint) fn read_rank(
    f: &hdf5::File,
    want: Option<u32>,
    cart: Option<&Cart<'_>>,
    fluid_by_block: bool,
) -> Result<(RankRead, u32)> {
    let cart = cart.filter(|c| c.decomp.ranks() > 1);
    let fluid_block = cart.filter(|_| fluid_by_block).map(|c| c.block);
    let root = cart.is_none_or(|c| c.rank == 0);
    let local = (|| -> Result<(RankRead, u32)> {
        let mut sum = 0u32;
        let mut blob = Vec::with_capacity(BLOBS.len());
        for name in BLOBS {
            let mut v = f
                .dataset(name)
                .and_then(|d| d.read_raw::<u8>())
                .map_err(|e| anyhow!("dataset {name}: {}", first_line(&e)))?;
            if v.pop().is_none() {
                bail!("dataset {name} is empty (truncated checkpoint)");
            }
            if root {
                sum = sum.wrapping_add(piece(name.as_bytes(), 0, &v));
            }
            blob.push(v);
        }
        let counters = u64s(&blob[1]);
        if counters.len() < COUNTERS {
            bail!("counters: {} values, expected at least {COUNTERS}", counters.len());
        }
        let [h, n, mask, nmon, m, fluid_arrays] = [5, 6, 7, 8, 9, 10].map(|k| counters[k]);
        let (h, n, nmon, m) = (h as usize, n as usize, nmon as usize, m as usize);
        let scalars = f64s(&blob[0]);
        if scalars.len() != 12 + nmon {
            bail!("scalars: {} values, expected {}", scalars.len(), 12 + nmon);
        }
        let strings: Vec<String> = serde_json::from_slice(&blob[2]).map_err(|e| anyhow!("strings: {e}"))?;
        if strings.len() != 2 {
            bail!("strings: {} values, expected 2", strings.len());
        }
        // This process's rows: its id range, its share of the contacts.
        let share = |total: usize| match cart {
            Some(c) => {
                let (q, p) = (member(c), c.decomp.ranks());
                range_start(q, p, total)..range_start(q + 1, p, total)
            }
            None => 0..total,
        };
        let rows = share(n);
        let id = read_rows::<u64>(f, "particles/id", 1, n, rows.clone())?;
        let key = read_rows::<u64>(f, "particles/key", 2, n, rows.clone())?;
        let x = read_rows::<f64>(f, "particles/x", 3, n, rows.clone())?;
        let u = read_rows::<f64>(f, "particles/u", 3, n, rows.clone())?;
        let w = read_rows::<f64>(f, "particles/w", 3, n, rows.clone())?;
        let d = read_rows::<f64>(f, "particles/d", 1, n, rows.clone())?;
        let mut particles = Vec::with_capacity(rows.len() * PARTICLE_WORDS);
        for k in 0..rows.len() {
            let mut rec = [
                id[k],
                key[2 * k],
                key[2 * k + 1],
                0,
                0,
                0,
                0,
                0,
                0,
                0,
                0,
                0,
                d[k].to_bits(),
            ];
            for c in 0..3 {
                rec[3 + c] = x[3 * k + c].to_bits();
                rec[6 + c] = u[3 * k + c].to_bits();
                rec[9 + c] = w[3 * k + c].to_bits();
            }
            sum = sum.wrapping_add(particle_piece(&rec));
            particles.extend(rec);
        }
        drop((id, key, x, u, w, d));
        // The mesh fields, whole on every process (their pieces formed by
        // rank 0): the box's cells from the datasets' shape.
        let mut box_cells: Option<[usize; 3]> = None;
        // A field of `block` (none: the whole box; its pieces then formed by
        // rank 0, else by every rank for its block).
        let mut field = |name: &str, block: Option<Block>, sum: &mut u32| -> Result<Vec<f64>> {
            let ds = f
                .dataset(name)
                .map_err(|e| anyhow!("dataset {name}: {}", first_line(&e)))?;
            let s = ds.shape();
            if s.len() != 3 {
                bail!("dataset {name}: shape {s:?}, expected [nz, ny, nx]");
            }
            let cells = [s[2], s[1], s[0]];
            if box_cells.is_some_and(|b| b != cells) {
                bail!("dataset {name}: {cells:?} cells, where the other fields have {box_cells:?}");
            }
            box_cells = Some(cells);
            let e = |e: hdf5::Error| anyhow!("dataset {name}: {}", first_line(&e));
            let (v, part) = match block {
                None => (ds.read_raw::<f64>().map_err(e)?, Block { offset: [0; 3], cells }),
                Some(b) => {
                    let (o, n) = (b.offset, b.cells);
                    let slab = ds
                        .read_slice::<f64, _, ndarray::Ix3>((o[2]..o[2] + n[2], o[1]..o[1] + n[1], ..))
                        .map_err(e)?;
                    (slab.iter().copied().collect(), b)
                }
            };
            if root || block.is_some() {
                let view = View {
                    values: Values::F64(&v),
                    whole: false,
                };
                *sum = sum.wrapping_add(lines_piece(name, cells, part, &|j, k, out| {
                    view.line(cells, part, j, k, out)
                }));
            }
            Ok(v)
        };
        let mut coupling: [Vec<f64>; 6] = Default::default();
        for (k, name) in COUPLING.iter().enumerate() {
            if mask & (1 << k) != 0 {
                coupling[k] = field(name, None, &mut sum)?;
            }
        }
        let fluid = match fluid_arrays {
            u64::MAX => std::mem::take(&mut blob[3]),
            a => {
                let mut arrays = Vec::with_capacity(a as usize);
                for k in 0..a {
                    arrays.push(field(&format!("fluid/cells/{k}"), fluid_block, &mut sum)?);
                }
                let views: Vec<&[f64]> = arrays.iter().map(|v| v.as_slice()).collect();
                mesoflow_abi::encode_cells(&blob[3], &views)
            }
        };
        let crow = share(m);
        let pairs = read_rows::<u64>(f, "contacts/pairs", 2, m, crow.clone())?;
        let history = match h {
            0 => Vec::new(),
            _ => read_rows::<f64>(f, "contacts/history", h, m, crow.clone())?,
        };
        let mut contacts = Vec::with_capacity(crow.len() * (2 + h));
        for r in 0..crow.len() {
            let at = contacts.len();
            contacts.extend_from_slice(&pairs[2 * r..2 * r + 2]);
            contacts.extend(history[h * r..h * (r + 1)].iter().map(|v| v.to_bits()));
            sum = sum.wrapping_add(contact_piece((crow.start + r) as u64, &contacts[at..]));
        }
        let [a0, a1, a2, r0, r1, r2] = coupling;
        let sim = SimState {
            alpha_p: a0,
            alpha_f: a1,
            alpha_f_prev: a2,
            response_rate: [r0, r1, r2],
            fluid: fluid.into(),
            statistics: std::mem::take(&mut blob[4]).into(),
            ..super::super::scalar_state(&counters, &scalars, &strings, 12, COUNTERS)
        };
        let read = RankRead {
            sim,
            outputs: std::mem::take(&mut blob[5]),
            lo: rows.start,
            particles,
            contacts,
            fluid_of_block: fluid_block.is_some() && fluid_arrays != u64::MAX,
        };
        Ok((read, sum))
    })();
    // The ranks agree on what they read and on the checksum.
    let parts = everyone(
        cart,
        &[u64::from(local.is_err()), local.as_ref().map_or(0, |r| u64::from(r.1))],
    );
    let (read, _) = local?;
    if parts.iter().any(|p| p[0] != 0) {
        bail!("another rank could not read its part");
    }
    let sum = parts.iter().fold(0u32, |s, p| s.wrapping_add(p[1] as u32));
    match want {
        None => return Ok((read, sum)),
        Some(want) if want != sum => {
            bail!("checksum mismatch (stored {want:08x}, computed {sum:08x}): the checkpoint is corrupted")
        }
        Some(_) => {}
    }
    // Row i holds id i (each rank its range).
    let bad = read
        .particles
        .chunks_exact(PARTICLE_WORDS)
        .enumerate()
        .find(|(k, r)| r[0] != (read.lo + k) as u64)
        .map(|(k, r)| (read.lo + k, r[0]));
    let any_bad = everyone(cart, &[u64::from(bad.is_some())]).iter().any(|b| b[0] != 0);
    if let Some((row, id)) = bad {
        bail!("particles: row {row} holds id {id} (the ids are 0 to n - 1, each once, row i holding id i)");
    }
    if any_bad {
        bail!("particles: another rank's rows do not hold their ids (the ids are 0 to n - 1, each once, row i holding id i)");
    }
    Ok((read, sum))
}

/// A format-3 checkpoint read whole by one process and checked against
/// its checksum `want`: the state (its particles in the serial order), the
/// outputs' state, and the checksum of what was read. Without `want` only
/// the checksum is formed (the state and outputs returned are empty).
pub(in crate::checkpoint) fn read(f: &hdf5::File, want: Option<u32>) -> Result<(SimState, Vec<u8>, u32)> {
    let (r, sum) = read_rank(f, want, None, false)?;
    if want.is_none() {
        return Ok((SimState::default(), Vec::new(), sum));
    }
    let RankRead {
        mut sim,
        outputs,
        particles,
        contacts,
        ..
    } = r;
    // The serial order: the rows sorted by their keys.
    let mut order: Vec<&[u64]> = particles.chunks_exact(PARTICLE_WORDS).collect();
    order.sort_unstable_by_key(|r| (r[1], r[2]));
    let col = |k: usize| order.iter().map(|r| f64::from_bits(r[k])).collect::<Vec<f64>>();
    sim.id = order.iter().map(|r| r[0]).collect();
    sim.x = [col(3), col(4), col(5)];
    sim.u = [col(6), col(7), col(8)];
    sim.w = [col(9), col(10), col(11)];
    sim.d = col(12);
    let cw = 2 + sim.history_len as usize;
    for r in contacts.chunks_exact(cw) {
        sim.contacts.extend_from_slice(&r[..2]);
        sim.history.extend(r[2..].iter().map(|&b| f64::from_bits(b)));
    }
    Ok((sim, outputs, sum))
}

/// Rows `rows` of dataset `name` of `count` rows of `comps` values (none
/// if `count` is 0), its shape checked.
fn read_rows<T: hdf5::H5Type + Copy>(
    f: &hdf5::File,
    name: &str,
    comps: usize,
    count: usize,
    rows: std::ops::Range<usize>,
) -> Result<Vec<T>> {
    if count == 0 {
        return Ok(Vec::new());
    }
    let d = f
        .dataset(name)
        .map_err(|e| anyhow!("dataset {name}: {}", first_line(&e)))?;
    let want = if comps == 1 { vec![count] } else { vec![count, comps] };
    if d.shape() != want {
        bail!("dataset {name}: shape {:?}, expected {want:?}", d.shape());
    }
    let e = |e: hdf5::Error| anyhow!("dataset {name}: {}", first_line(&e));
    if rows == (0..count) {
        return d.read_raw::<T>().map_err(e);
    }
    if rows.is_empty() {
        return Ok(Vec::new());
    }
    Ok(match comps {
        1 => d.read_slice_1d::<T, _>(rows).map_err(e)?.iter().copied().collect(),
        _ => d
            .read_slice_2d::<T, _>((rows, ..))
            .map_err(e)?
            .iter()
            .copied()
            .collect(),
    })
}

fn first_line(e: &hdf5::Error) -> String {
    e.to_string().lines().next().unwrap_or("HDF5 error").to_string()
}
