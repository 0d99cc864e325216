//! Records dealt out to the ranks by id range: the particle snapshot's and
//! the checkpoint's rows, which every rank writes as one contiguous range
//! of a file whose row i is the particle of id i.

use super::{Cart, Group};

/// The first id of the range of grid member `q` of `p` when `total`
/// particles are dealt out in id order (the last range ends at `total`).
pub fn range_start(q: usize, p: usize, total: usize) -> usize {
    (q as u128 * total as u128 / p as u128) as usize
}

/// The member whose id range holds `id` (of `p` ranges over `total`).
pub fn range_of(id: usize, p: usize, total: usize) -> usize {
    let mut q = (id as u128 * p as u128 / total.max(1) as u128) as usize;
    while q + 1 < p && range_start(q + 1, p, total) <= id {
        q += 1;
    }
    while q > 0 && range_start(q, p, total) > id {
        q -= 1;
    }
    q
}

/// This rank's member number in id-range order (x of the grid fastest).
pub fn member(cart: &Cart<'_>) -> usize {
    cart.coords[0] + cart.decomp.grid[0] * cart.coords[1]
}

/// The grid coordinates of member `q` (inverse of [`member`]).
pub fn coords_of(cart: &Cart<'_>, q: usize) -> [usize; 2] {
    let g0 = cart.decomp.grid[0];
    [q % g0, q / g0]
}

/// Every rank's records (`w` words each, in `recs`) delivered to the rank
/// at the grid coordinates `dest` gives each, through the grid's rows
/// and then its columns (every rank together): the records this rank
/// receives.
pub fn route_to(cart: &Cart<'_>, w: usize, recs: &[u64], dest: &[[usize; 2]]) -> Vec<u64> {
    // Each record travels with its destination in front.
    let mut cur: Vec<u64> = Vec::with_capacity(recs.len() + 2 * dest.len());
    for (r, d) in recs.chunks_exact(w).zip(dest) {
        cur.extend([d[0] as u64, d[1] as u64]);
        cur.extend_from_slice(r);
    }
    let w2 = w + 2;
    for (g, axis) in [(Group::Row, 0), (Group::Col, 1)] {
        let (members, _) = cart.group(g);
        let mut counts = vec![0usize; members];
        for r in cur.chunks_exact(w2) {
            counts[r[axis] as usize] += 1;
        }
        let mut slot = vec![0usize; members + 1];
        for m in 0..members {
            slot[m + 1] = slot[m] + counts[m];
        }
        let mut send = vec![0u64; cur.len()];
        for r in cur.chunks_exact(w2) {
            let m = r[axis] as usize;
            send[slot[m] * w2..][..w2].copy_from_slice(r);
            slot[m] += 1;
        }
        cur = cart.exchange_records(g, w2, &send, &counts);
    }
    cur.chunks_exact(w2).flat_map(|r| r[2..].iter().copied()).collect()
}

/// Records (`w` words each, the first an id below `total`) dealt out by
/// the id range of their first word (every rank together; alone, or on
/// one rank, they stay): the records of this rank's range and where it
/// starts. An id at or beyond `total` on any rank is refused on every
/// rank (the one found, or `u64::MAX` where another rank holds it).
pub fn deal_by_id(cart: Option<&Cart<'_>>, w: usize, recs: Vec<u64>, total: usize) -> Result<(usize, Vec<u64>), u64> {
    let bad = recs.chunks_exact(w).map(|r| r[0]).find(|&id| id as usize >= total);
    let Some(c) = cart.filter(|c| c.decomp.ranks() > 1) else {
        return match bad {
            Some(id) => Err(id),
            None => Ok((0, recs)),
        };
    };
    if c.all_gather(&[u64::from(bad.is_some())]).iter().any(|r| r[0] != 0) {
        return Err(bad.unwrap_or(u64::MAX));
    }
    let ranks = c.decomp.ranks();
    let dest: Vec<[usize; 2]> = recs
        .chunks_exact(w)
        .map(|r| coords_of(c, range_of(r[0] as usize, ranks, total)))
        .collect();
    Ok((range_start(member(c), ranks, total), route_to(c, w, &recs, &dest)))
}
