//! A model's state as per-cell arrays: the form of state the runtime can
//! assemble from the ranks' blocks for a checkpoint and split among them
//! again on a restart, for any number of ranks.
//!
//! A model on a block of a distributed box (a fluid solver, say) whose
//! [`save_state`](crate::FluidV2::save_state) returns these bytes — a
//! header the same on every rank and arrays of one value per interior
//! cell of the block (x fastest, no ghosts) — has its state gathered into
//! the whole box's arrays in the checkpoint, which is then the state the
//! same model saves on the whole box (so a checkpoint restarts on any
//! number of ranks, and on one). The runtime splits it again into each
//! rank's block and hands that to
//! [`restore_state`](crate::FluidV2::restore_state). The bytes:
//!
//! | bytes | what |
//! |---|---|
//! | 8 | the tag `MFCELLS1` |
//! | 8 | header length h (little-endian u64) |
//! | h | the header |
//! | 8 | number of arrays a |
//! | 8 | values per array n |
//! | 8 a n | the arrays, one after the other, little-endian f64 |

/// The tag that opens a cell state.
pub const CELL_STATE_TAG: [u8; 8] = *b"MFCELLS1";

/// A model's state as a header and per-cell arrays (see the module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct CellState {
    /// Bytes the same on every rank (scalars of the state).
    pub header: Vec<u8>,
    /// One value per cell each, all of one length.
    pub arrays: Vec<Vec<f64>>,
}

/// The bytes of a cell state of `header` and `arrays` (all of one length),
/// written straight from the slices.
pub fn encode_cells(header: &[u8], arrays: &[&[f64]]) -> Vec<u8> {
    let n = arrays.first().map_or(0, |a| a.len());
    assert!(arrays.iter().all(|a| a.len() == n), "cell-state arrays of one length");
    let mut out = Vec::with_capacity(40 + header.len() + 8 * n * arrays.len());
    out.extend_from_slice(&CELL_STATE_TAG);
    out.extend_from_slice(&(header.len() as u64).to_le_bytes());
    out.extend_from_slice(header);
    out.extend_from_slice(&(arrays.len() as u64).to_le_bytes());
    out.extend_from_slice(&(n as u64).to_le_bytes());
    for a in arrays {
        for v in *a {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    out
}

impl CellState {
    /// Its bytes (see [`encode_cells`]).
    pub fn encode(&self) -> Vec<u8> {
        let arrays: Vec<&[f64]> = self.arrays.iter().map(|a| a.as_slice()).collect();
        encode_cells(&self.header, &arrays)
    }

    /// Whether `bytes` open with the tag of a cell state.
    pub fn is_cell_state(bytes: &[u8]) -> bool {
        bytes.starts_with(&CELL_STATE_TAG)
    }

    /// The cell state in `bytes`; an error says what is wrong with them.
    pub fn decode(bytes: &[u8]) -> Result<CellState, String> {
        let (header, arrays) = Self::parse(bytes)?;
        Ok(CellState {
            header: header.to_vec(),
            arrays: arrays.iter().map(|a| a.chunks_exact(8).map(le_f64).collect()).collect(),
        })
    }

    /// The header and each array's bytes (little-endian f64s, read with
    /// [`value_at`]) in `bytes`, without copying them.
    pub fn parse(bytes: &[u8]) -> Result<(&[u8], Vec<&[u8]>), String> {
        let mut at = 0usize;
        let mut take = |len: usize| -> Result<&[u8], String> {
            let end = at.checked_add(len).filter(|&e| e <= bytes.len());
            let Some(end) = end else {
                return Err(format!("a cell state cut short at byte {at} of {}", bytes.len()));
            };
            let s = &bytes[at..end];
            at = end;
            Ok(s)
        };
        let word = |s: &[u8]| u64::from_le_bytes(s.try_into().unwrap_or([0; 8]));
        if take(8)? != CELL_STATE_TAG {
            return Err("not a cell state (no MFCELLS1 tag)".into());
        }
        let h = word(take(8)?) as usize;
        let header = take(h)?;
        let (a, n) = (word(take(8)?) as usize, word(take(8)?) as usize);
        let total = a.checked_mul(n).and_then(|v| v.checked_mul(8));
        let Some(total) = total else {
            return Err(format!("a cell state of {a} arrays of {n} values is too large"));
        };
        let data = take(total)?;
        if at != bytes.len() {
            return Err(format!("{} bytes after the cell state's arrays", bytes.len() - at));
        }
        let arrays = (0..a).map(|k| &data[8 * n * k..8 * n * (k + 1)]).collect();
        Ok((header, arrays))
    }
}

/// A little-endian f64 from 8 bytes.
fn le_f64(b: &[u8]) -> f64 {
    f64::from_le_bytes(b.try_into().unwrap_or([0; 8]))
}

/// Value `i` of an array's bytes from [`CellState::parse`].
pub fn value_at(array: &[u8], i: usize) -> f64 {
    le_f64(&array[8 * i..8 * i + 8])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_cell_state_round_trips_and_refuses_damaged_bytes() {
        let s = CellState {
            header: vec![1, 2, 3],
            arrays: vec![vec![0.5, -1.0, f64::MIN_POSITIVE], vec![3.0, -0.0, 7.25]],
        };
        let b = s.encode();
        assert!(CellState::is_cell_state(&b));
        assert_eq!(CellState::decode(&b).unwrap(), s);
        assert!(CellState::decode(&b[..b.len() - 1]).unwrap_err().contains("cut short"));
        let mut longer = b.clone();
        longer.push(0);
        assert!(CellState::decode(&longer).unwrap_err().contains("after"));
        assert!(CellState::decode(b"postcard").is_err());
        let empty = CellState {
            header: vec![],
            arrays: vec![vec![], vec![]],
        };
        assert_eq!(CellState::decode(&empty.encode()).unwrap(), empty);
    }
}
