//! Checkpoint format 3: every rank of a distributed run writes its part
//! into the one file (parallel HDF5), as the snapshots are written, and
//! nothing is gathered on one rank; alone, the process writes the whole.
//!
//! The file holds, besides the attributes of every format:
//!
//! | dataset | what | written by |
//! |---|---|---|
//! | `scalars`, `counters`, `strings` | the step's scalars, counts and texts (bytes, as format 2) | rank 0 |
//! | `particles/id` [n] | row i: id i | the rank of the id range |
//! | `particles/key` [n, 2] | the particle's place in the serial order: sorting the rows by (key₀, key₁) gives it | 〃 |
//! | `particles/x`, `u`, `w` [n, 3], `particles/d` [n] | position, velocity, angular velocity, diameter | 〃 |
//! | `coupling/alpha_p`, `alpha_f`, `alpha_f_prev`, `response_x`…`z` [nz, ny, nx] | the coupling fields the run holds (counter 7: which) | each rank its block |
//! | `contacts/pairs` [m, 2], `contacts/history` [m, h] | the contacts, sorted by pair, and their history | the rank of the first id's range |
//! | `fluid_state` | the fluid's own state (bytes), or the header of its cell state | rank 0 |
//! | `fluid/cells/<a>` [nz, ny, nx] | a cell state's arrays (counter 10: how many) | each rank its block |
//! | `statistics_state`, `outputs_state` | the statistics model's and the outputs' states (bytes) | rank 0 |
//!
//! A dataset of no rows (no particles, contacts or coupling) is not
//! written. The checksum is the sum, modulo 2³², of CRC-32s of pieces that
//! any rank can form from what it writes, each over a tag, its index
//! (8 little-endian bytes) and its values' little-endian bytes: a byte
//! dataset (tag its name, index 0); a particle (tag `particle`, index its
//! id: id, key, x, u, ω and d); a contact (tag `contact`, index its row:
//! the pair and its history); a mesh field's x-line (tag the dataset's
//! name, index j + ny k). Any changed value changes one piece's CRC and
//! so the sum; a row moved to another row changes its index.

use std::borrow::Cow;
use std::path::Path;

use abi_stable::std_types::RVec;
use anyhow::{anyhow, bail, Result};

use super::{f64_bytes, u64_bytes, SimState, FORMAT_TAG};
use crate::output::SnapFile;
use crate::parallel::ranges::{deal_by_id, member, range_start};
use crate::parallel::{Block, Cart};

mod read;
pub use read::RankRead;
pub(in crate::checkpoint) use read::{read, read_rank};

/// Words per particle record: id, key (2), x, u, ω (3 each), d.
pub const PARTICLE_WORDS: usize = 13;

/// The coupling fields' datasets, in the order of the counter's bits.
pub const COUPLING: [&str; 6] = [
    "coupling/alpha_p",
    "coupling/alpha_f",
    "coupling/alpha_f_prev",
    "coupling/response_x",
    "coupling/response_y",
    "coupling/response_z",
];

/// The byte datasets, in the order their pieces are listed.
const BLOBS: [&str; 6] = [
    "scalars",
    "counters",
    "strings",
    "fluid_state",
    "statistics_state",
    "outputs_state",
];

/// The fluid's state as one process holds it for a checkpoint.
#[derive(Debug, Clone)]
pub enum FluidPart {
    /// The model's own bytes (rank 0's are written; the gas is then the
    /// same on every rank), as the plugin returned them (converting them
    /// would copy them).
    Bytes(RVec<u8>),
    /// A cell state's bytes ([`mesoflow_abi::CellState`]: a header the
    /// same on every rank, and arrays of the whole box's cells when
    /// `whole`, else of this process's block), written as mesh fields.
    Cells {
        /// The state's bytes, as the plugin returned them.
        state: RVec<u8>,
        /// Its arrays are the whole box's (the block's values are taken
        /// from them).
        whole: bool,
    },
}

/// A mesh field as one process holds it for a checkpoint (x fastest).
#[derive(Debug, Clone, Default)]
pub enum Field<'a> {
    /// The run holds no such field.
    #[default]
    Absent,
    /// The whole box's values; the block's are written.
    Whole(&'a [f64]),
    /// The block's values.
    Block(Vec<f64>),
}

impl<'a> Field<'a> {
    /// The whole box's field `v`, or none if `v` is empty.
    pub fn held(v: &'a [f64]) -> Field<'a> {
        match v.is_empty() {
            true => Field::Absent,
            false => Field::Whole(v),
        }
    }
}

/// Three arrays as three slices.
pub fn r3(v: &[Vec<f64>; 3]) -> [&[f64]; 3] {
    [&v[0], &v[1], &v[2]]
}

/// The particles one process holds for a checkpoint.
#[derive(Debug, Clone)]
pub enum ParticleSource<'a> {
    /// Records of [`PARTICLE_WORDS`] words (floats as their bits), in any
    /// order: a rank's, dealt out by id range before they are written.
    Records(Vec<u64>),
    /// Every particle of the run, in the serial order (alone): written
    /// from these arrays, a dataset at a time.
    Arrays {
        /// Ids.
        id: &'a [u64],
        /// Positions.
        x: [&'a [f64]; 3],
        /// Velocities.
        u: [&'a [f64]; 3],
        /// Angular velocities.
        w: [&'a [f64]; 3],
        /// Diameters.
        d: &'a [f64],
    },
}

/// What one process writes of a checkpoint: its block's fields and the
/// particles and contacts it holds (alone, the whole state), borrowed
/// where they can be.
pub struct RankPart<'a> {
    /// The ranks (none alone).
    pub cart: Option<&'static Cart<'static>>,
    /// The whole box's cells.
    pub cells: [usize; 3],
    /// This process's block (alone: the whole box).
    pub block: Block,
    /// The run's particle count.
    pub total: usize,
    /// The particles this process holds.
    pub particles: ParticleSource<'a>,
    /// History values per contact.
    pub history_len: usize,
    /// The contacts this process holds: the pair's ids, then its history
    /// (as bits); a contact may be held by several ranks, with the same
    /// values.
    pub contacts: Vec<u64>,
    /// The coupling fields of [`COUPLING`].
    pub coupling: [Field<'a>; 6],
    /// The fluid's state.
    pub fluid: FluidPart,
}

/// The CRC-32 of one piece: `tag`, `index`, `bytes`.
fn piece(tag: &[u8], index: u64, bytes: &[u8]) -> u32 {
    let mut h = crc32fast::Hasher::new();
    h.update(tag);
    h.update(&index.to_le_bytes());
    h.update(bytes);
    h.finalize()
}

/// A particle's piece: its record (id first).
fn particle_piece(rec: &[u64; PARTICLE_WORDS]) -> u32 {
    let mut b = [0u8; 8 * PARTICLE_WORDS];
    for (k, v) in rec.iter().enumerate() {
        b[8 * k..8 * k + 8].copy_from_slice(&v.to_le_bytes());
    }
    piece(b"particle", rec[0], &b)
}

/// A contact's piece: its row, pair and history.
fn contact_piece(row: u64, rec: &[u64]) -> u32 {
    piece(b"contact", row, &u64_bytes(rec))
}

/// A mesh field's values as held: floats, or a cell state's little-endian
/// bytes; of the whole box or of the block.
#[derive(Clone, Copy)]
struct View<'a> {
    values: Values<'a>,
    whole: bool,
}

#[derive(Clone, Copy)]
enum Values<'a> {
    F64(&'a [f64]),
    Le(&'a [u8]),
}

impl View<'_> {
    fn len(&self) -> usize {
        match self.values {
            Values::F64(v) => v.len(),
            Values::Le(b) => b.len() / 8,
        }
    }

    /// The block's x-line (j, k) (block coordinates) into `out`.
    fn line(&self, cells: [usize; 3], block: Block, j: usize, k: usize, out: &mut Vec<f64>) {
        let nx = cells[0];
        let start = match self.whole {
            true => nx * ((block.offset[1] + j) + cells[1] * (block.offset[2] + k)),
            false => nx * (j + block.cells[1] * k),
        };
        match self.values {
            Values::F64(v) => out.extend_from_slice(&v[start..start + nx]),
            Values::Le(b) => out.extend(
                b[8 * start..8 * (start + nx)]
                    .chunks_exact(8)
                    .map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8]))),
            ),
        }
    }
}

/// The pieces' sum over a field's x-lines on `block`, each one's index
/// its line in the whole box (j + ny k), from `line(j, k)`.
fn lines_piece(name: &str, cells: [usize; 3], block: Block, line: &dyn Fn(usize, usize, &mut Vec<f64>)) -> u32 {
    let mut sum = 0u32;
    let (mut vals, mut buf) = (Vec::with_capacity(cells[0]), Vec::with_capacity(8 * cells[0]));
    for k in 0..block.cells[2] {
        for j in 0..block.cells[1] {
            vals.clear();
            line(j, k, &mut vals);
            buf.clear();
            buf.extend(vals.iter().flat_map(|v| v.to_le_bytes()));
            let global = (block.offset[1] + j) + cells[1] * (block.offset[2] + k);
            sum = sum.wrapping_add(piece(name.as_bytes(), global as u64, &buf));
        }
    }
    sum
}

/// The `i`-th value of every rank's `v`, on every rank (alone: `v`).
fn everyone(cart: Option<&Cart<'_>>, v: &[u64]) -> Vec<Vec<u64>> {
    match cart {
        Some(c) if c.decomp.ranks() > 1 => c.all_gather(v),
        _ => vec![v.to_vec()],
    }
}

/// The particles of this process's id range, by row (from `lo`): where
/// each row's particle is held.
struct Rows<'a> {
    source: &'a ParticleSource<'a>,
    /// Per row: its record's number, or its index in the arrays.
    slot: Vec<usize>,
}

impl<'a> Rows<'a> {
    /// Place `source`'s particles (this process's range, `n` rows from
    /// `lo`) by id, or say what is wrong.
    fn place(source: &'a ParticleSource<'a>, lo: usize, n: usize) -> std::result::Result<Rows<'a>, String> {
        let ids: Box<dyn Iterator<Item = u64>> = match source {
            ParticleSource::Records(r) => Box::new(r.chunks_exact(PARTICLE_WORDS).map(|r| r[0])),
            ParticleSource::Arrays { id, .. } => Box::new(id.iter().copied()),
        };
        let mut slot = vec![usize::MAX; n];
        let mut held = 0;
        for (i, id) in ids.enumerate() {
            let at = (id as usize)
                .checked_sub(lo)
                .filter(|&k| k < n && slot[k] == usize::MAX);
            let Some(k) = at else {
                return Err(format!(
                    "particle id {id} is held twice or is not this range's ({lo} to {})",
                    lo + n
                ));
            };
            slot[k] = i;
            held += 1;
        }
        if held != n {
            return Err(format!("{held} particles where the ids {lo} to {} belong", lo + n));
        }
        Ok(Rows { source, slot })
    }

    /// Row `r`'s record.
    fn row(&self, r: usize) -> [u64; PARTICLE_WORDS] {
        let i = self.slot[r];
        match self.source {
            ParticleSource::Records(recs) => {
                let mut out = [0; PARTICLE_WORDS];
                out.copy_from_slice(&recs[i * PARTICLE_WORDS..(i + 1) * PARTICLE_WORDS]);
                out
            }
            ParticleSource::Arrays { id, x, u, w, d } => {
                let mut out = [id[i], 0, i as u64, 0, 0, 0, 0, 0, 0, 0, 0, 0, d[i].to_bits()];
                for c in 0..3 {
                    out[3 + c] = x[c][i].to_bits();
                    out[6 + c] = u[c][i].to_bits();
                    out[9 + c] = w[c][i].to_bits();
                }
                out
            }
        }
    }

    fn pieces(&self) -> u32 {
        (0..self.slot.len()).fold(0u32, |s, r| s.wrapping_add(particle_piece(&self.row(r))))
    }

    /// Words `words` of every row, row after row.
    fn column(&self, words: std::ops::Range<usize>) -> Vec<u64> {
        let mut v = Vec::with_capacity(self.slot.len() * words.len());
        for r in 0..self.slot.len() {
            v.extend_from_slice(&self.row(r)[words.clone()]);
        }
        v
    }
}

/// Floats from their bits.
fn floats(bits: Vec<u64>) -> Vec<f64> {
    bits.into_iter().map(f64::from_bits).collect()
}

/// The byte datasets of `st` (with `outputs`, the fluid's `bytes` or cell
/// header, and the counts every rank agreed on).
fn blobs<'a>(st: &'a SimState, outputs: &'a [u8], fluid: &'a [u8], counts: Counts) -> [Cow<'a, [u8]>; 6] {
    let mut scalars = vec![st.time, st.dt, st.dt_sub, st.limit_dt, st.motion[0], st.motion[1]];
    scalars.extend(st.g_mean);
    scalars.push(st.alpha_f_min_seen);
    scalars.extend([st.epoch.0 as f64, st.epoch.1]);
    scalars.extend(&st.fluid_monitors);
    let mut counters = vec![
        st.step,
        st.n_sub,
        st.statistics_samples,
        st.guarded,
        st.guarded_steps,
        counts.history_len as u64,
        counts.particles as u64,
        counts.coupling,
        st.fluid_monitors.len() as u64,
        counts.contacts as u64,
        counts.fluid_arrays,
    ];
    counters.extend(st.timers.iter().map(|t| t.to_bits()));
    let strings = serde_json::to_vec(&[&st.limit_name, &st.dt_source]).unwrap_or_default();
    [
        Cow::Owned(f64_bytes(&scalars)),
        Cow::Owned(u64_bytes(&counters)),
        Cow::Owned(strings),
        Cow::Borrowed(fluid),
        Cow::Borrowed(st.statistics.as_slice()),
        Cow::Borrowed(outputs),
    ]
}

/// The counts of a checkpoint every rank agrees on.
#[derive(Debug, Clone, Copy)]
struct Counts {
    particles: usize,
    contacts: usize,
    history_len: usize,
    /// Bit k: [`COUPLING`]`[k]` is written.
    coupling: u64,
    /// The cell state's arrays (`u64::MAX`: the fluid's state is bytes).
    fluid_arrays: u64,
}

/// Fixed counters before the timers.
const COUNTERS: usize = 11;

/// Write `part` of the checkpoint of `st` (rank 0's scalars, statistics
/// and `outputs` are the ones written) to `path`, every rank together:
/// into a temporary name, renamed by rank 0 once every rank has written.
pub fn write(
    path: &Path,
    st: &SimState,
    part: RankPart<'_>,
    outputs: &[u8],
    digest: u32,
    case_name: &str,
) -> Result<()> {
    let cart = part.cart.filter(|c| c.decomp.ranks() > 1);
    let root = cart.is_none_or(|c| c.rank == 0);
    let total = part.total;
    let (cells, block) = (part.cells, part.block);
    // The particles dealt out by id range.
    let (lo, source) = match part.particles {
        ParticleSource::Records(recs) => {
            let (lo, recs) = deal_by_id(cart, PARTICLE_WORDS, recs, total)
                .map_err(|id| anyhow!("checkpoint: particle id {id} is not below the {total} particles"))?;
            (lo, ParticleSource::Records(recs))
        }
        arrays => (0, arrays),
    };
    let range = match cart {
        Some(c) => range_start(member(c) + 1, c.decomp.ranks(), total) - lo,
        None => total,
    };
    let rows = Rows::place(&source, lo, range);
    // The contacts dealt out by their first id's range, sorted, each once.
    let h = part.history_len;
    let cw = 2 + h;
    let (_, contacts) = deal_by_id(cart, cw, part.contacts, total)
        .map_err(|id| anyhow!("checkpoint: contact of particle id {id}, beyond the {total} particles"))?;
    let mut pairs: Vec<&[u64]> = contacts.chunks_exact(cw).collect();
    pairs.sort_unstable_by_key(|r| (r[0], r[1]));
    pairs.dedup_by_key(|r| (r[0], r[1]));
    // The mesh fields as held: the coupling's, then the fluid's arrays.
    let mut fields: Vec<(String, View)> = Vec::new();
    let mut mask = 0u64;
    for (k, f) in part.coupling.iter().enumerate() {
        let view = match f {
            Field::Absent => continue,
            Field::Whole(v) => View {
                values: Values::F64(v),
                whole: true,
            },
            Field::Block(v) => View {
                values: Values::F64(v),
                whole: false,
            },
        };
        mask |= 1 << k;
        fields.push((COUPLING[k].to_string(), view));
    }
    let (fluid_arrays, fluid_bytes): (u64, &[u8]) = match &part.fluid {
        FluidPart::Bytes(b) => (u64::MAX, b),
        FluidPart::Cells { state, whole } => {
            let (header, arrays) =
                mesoflow_abi::CellState::parse(state).map_err(|e| anyhow!("checkpoint: fluid: its state: {e}"))?;
            for (a, bytes) in arrays.iter().enumerate() {
                let view = View {
                    values: Values::Le(bytes),
                    whole: *whole,
                };
                fields.push((format!("fluid/cells/{a}"), view));
            }
            (arrays.len() as u64, header)
        }
    };
    let wrong = match &rows {
        Err(e) => Some(e.clone()),
        Ok(_) => fields.iter().find_map(|(name, v)| {
            let want = if v.whole { cells.iter().product() } else { block.len() };
            (v.len() != want).then(|| format!("{name}: {} values for {want} cells", v.len()))
        }),
    };
    let member_no = cart.map_or(0, member);
    let agreed = everyone(
        cart,
        &[
            u64::from(wrong.is_some()),
            mask,
            fluid_arrays,
            pairs.len() as u64,
            member_no as u64,
        ],
    );
    if let Some(e) = wrong {
        bail!("checkpoint: {e} (a defect of the runtime)");
    }
    if agreed.iter().any(|a| a[0] != 0) {
        bail!("checkpoint: another rank's part is malformed (a defect of the runtime)");
    }
    if agreed.iter().any(|a| a[1] != mask || a[2] != fluid_arrays) {
        bail!("checkpoint: the ranks hold different coupling fields or fluid states (a defect of the runtime)");
    }
    let rows = rows.map_err(|e| anyhow!(e))?;
    // This rank's contacts' first row: those of the ranges before its.
    let lo_c: usize = agreed
        .iter()
        .filter(|a| (a[4] as usize) < member_no)
        .map(|a| a[3] as usize)
        .sum();
    let counts = Counts {
        particles: total,
        contacts: agreed.iter().map(|a| a[3] as usize).sum(),
        history_len: h,
        coupling: mask,
        fluid_arrays,
    };
    let blobs = blobs(st, outputs, fluid_bytes, counts);
    let lens: Vec<u64> = blobs.iter().map(|b| b.len() as u64).collect();
    let lens = everyone(cart, &lens).swap_remove(0);
    // This rank's pieces of the checksum.
    let mut sum = rows.pieces();
    for (r, c) in pairs.iter().enumerate() {
        sum = sum.wrapping_add(contact_piece((lo_c + r) as u64, c));
    }
    for (name, v) in &fields {
        sum = sum.wrapping_add(lines_piece(name, cells, block, &|j, k, out| {
            v.line(cells, block, j, k, out)
        }));
    }
    if root {
        for (name, b) in BLOBS.iter().zip(&blobs) {
            sum = sum.wrapping_add(piece(name.as_bytes(), 0, b));
        }
    }
    let checksum = everyone(cart, &[u64::from(sum)])
        .iter()
        .fold(0u32, |s, r| s.wrapping_add(r[0] as u32));
    // The file, every rank together.
    let dir = path.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).map_err(|e| anyhow!("cannot create {}: {e}", dir.display()))?;
    let tmp = dir.join(format!(
        ".{}.tmp",
        path.file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default()
    ));
    let written = (|| -> Result<()> {
        let f = SnapFile::create(&tmp, cart)?;
        f.attr_text("format", FORMAT_TAG)?;
        f.attr_text("mesoflow_version", env!("CARGO_PKG_VERSION"))?;
        f.attr_text("case_name", case_name)?;
        f.attr("format_version", &3u32)?;
        f.attr("case_digest", &digest)?;
        f.attr("checksum", &checksum)?;
        f.attr("step", &st.step)?;
        f.attr("n_particles", &(total as u64))?;
        for (k, name) in BLOBS.iter().enumerate() {
            f.bytes_from_root(name, lens[k] as usize, &blobs[k])?;
        }
        if total > 0 {
            // A dataset at a time: one column of the rows in memory.
            f.rows_range("particles/id", total, 1, lo, &rows.column(0..1))?;
            f.rows_range("particles/key", total, 2, lo, &rows.column(1..3))?;
            f.rows_range("particles/x", total, 3, lo, &floats(rows.column(3..6)))?;
            f.rows_range("particles/u", total, 3, lo, &floats(rows.column(6..9)))?;
            f.rows_range("particles/w", total, 3, lo, &floats(rows.column(9..12)))?;
            f.rows_range("particles/d", total, 1, lo, &floats(rows.column(12..13)))?;
        }
        if counts.contacts > 0 {
            let flat: Vec<u64> = pairs.iter().flat_map(|r| r[..2].iter().copied()).collect();
            f.rows_range("contacts/pairs", counts.contacts, 2, lo_c, &flat)?;
            if h > 0 {
                let hist: Vec<f64> = pairs
                    .iter()
                    .flat_map(|r| r[2..].iter().map(|&b| f64::from_bits(b)))
                    .collect();
                f.rows_range("contacts/history", counts.contacts, h, lo_c, &hist)?;
            }
        }
        for (name, v) in &fields {
            f.cells_by_plane(name, cells, block, &|j, k, out| v.line(cells, block, j, k, out))?;
        }
        Ok(())
    })();
    let failed = everyone(cart, &[u64::from(written.is_err())]).iter().any(|r| r[0] != 0);
    let context = |e: anyhow::Error| anyhow!("cannot write checkpoint {}: {e}", path.display());
    written.map_err(context)?;
    if failed {
        bail!(
            "cannot write checkpoint {}: another rank failed to write its part",
            path.display()
        );
    }
    if root {
        std::fs::rename(&tmp, path)
            .map_err(|e| anyhow!("cannot rename {} to {}: {e}", tmp.display(), path.display()))?;
    }
    // Every rank sees the file under its name before it goes on.
    everyone(cart, &[0]);
    Ok(())
}

/// The parts of a whole state `st` (its particles in the serial order,
/// its fields on a box of `cells`) as one process alone writes them, with
/// the fluid's state `fluid` ([`write`]).
pub fn whole_part(st: &SimState, cells: [usize; 3], fluid: FluidPart) -> RankPart<'_> {
    let h = st.history_len as usize;
    let mut contacts = Vec::with_capacity(st.contacts.len() / 2 * (2 + h));
    for (k, ij) in st.contacts.chunks_exact(2).enumerate() {
        contacts.extend_from_slice(ij);
        contacts.extend(st.history[k * h..(k + 1) * h].iter().map(|v| v.to_bits()));
    }
    let r = &st.response_rate;
    RankPart {
        cart: None,
        cells,
        block: Block { offset: [0; 3], cells },
        total: st.id.len(),
        particles: ParticleSource::Arrays {
            id: &st.id,
            x: r3(&st.x),
            u: r3(&st.u),
            w: r3(&st.w),
            d: &st.d,
        },
        history_len: h,
        contacts,
        coupling: [
            Field::held(&st.alpha_p),
            Field::held(&st.alpha_f),
            Field::held(&st.alpha_f_prev),
            Field::held(&r[0]),
            Field::held(&r[1]),
            Field::held(&r[2]),
        ],
        fluid,
    }
}
