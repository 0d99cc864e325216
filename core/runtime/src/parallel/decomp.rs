//! The x-pencil decomposition of the periodic box over a `p1 × p2` grid of
//! ranks: x (the gravity direction) whole on every rank, y split over `p1`,
//! z over `p2`, uneven splits allowed. Pure arithmetic: no MPI here, so
//! `mesoflow check` can describe the decomposition of a rank count it does
//! not run on, and the unit tests cover every grid.
//!
//! Ranks are numbered row-major over the grid, `rank = c1 · p2 + c2` for
//! grid coordinates `(c1, c2)`, as `MPI_Cart_create` numbers a Cartesian
//! communicator that is not reordered.

use anyhow::{bail, Result};

/// The offset and length of part `c` of `n` items split into `p` parts,
/// the first `n mod p` parts one longer than the others.
pub fn split(n: usize, p: usize, c: usize) -> (usize, usize) {
    let (base, rem) = (n / p, n % p);
    (c * base + c.min(rem), base + usize::from(c < rem))
}

/// The limits a decomposition must respect.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    /// Ghost layers the stencils read around a block: a block thinner than
    /// this would need its neighbour's neighbour.
    pub halo: usize,
    /// Cells a block's edges are multiples of (the statistics block, so
    /// that no statistics block straddles two ranks; 1 without statistics).
    pub quantum: usize,
}

/// One rank's block of the box.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Block {
    /// Global index of the first cell per direction (x always 0).
    pub offset: [usize; 3],
    /// Cells per direction (x always the whole box).
    pub cells: [usize; 3],
}

impl Block {
    /// Cells in the block.
    pub fn len(&self) -> usize {
        self.cells.iter().product()
    }

    /// Whether the block holds no cells (never, for a valid decomposition).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// The decomposition of a box over a grid of ranks.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Decomposition {
    /// Cells of the whole box.
    pub global: [usize; 3],
    /// Ranks along y and z.
    pub grid: [usize; 2],
    /// The limits it was checked against.
    pub limits: Limits,
}

impl Decomposition {
    /// The decomposition of `global` over `grid`, refused (naming the
    /// limit) if a block would be thinner than the halo or than the
    /// statistics block, or a direction's cells are not a whole number of
    /// statistics blocks.
    pub fn new(global: [usize; 3], grid: [usize; 2], limits: Limits) -> Result<Self> {
        let q = limits.quantum.max(1);
        if grid.contains(&0) {
            bail!(
                "a {} x {} grid: every direction needs at least one rank",
                grid[0],
                grid[1]
            );
        }
        for (d, name) in [(0, "x"), (1, "y"), (2, "z")] {
            if global[d] < limits.halo {
                bail!(
                    "{name} has {} cell(s), fewer than the {} ghost layers the stencils read: too thin a box to distribute",
                    global[d],
                    limits.halo
                );
            }
        }
        for (d, name) in [(1, "y"), (2, "z")] {
            let (n, p) = (global[d], grid[d - 1]);
            if n % q != 0 {
                bail!("{name} has {n} cells, not a whole number of statistics blocks of {q}: blocks of ranks are whole statistics blocks");
            }
            let thinnest = (n / q / p) * q;
            if thinnest < q {
                let what = if q > 1 {
                    format!("{} statistics blocks of {q} cells", n / q)
                } else {
                    format!("{n} cells")
                };
                bail!(
                    "a {} x {} grid puts {p} ranks along {name}, which has {what}: at most {} rank(s) there",
                    grid[0],
                    grid[1],
                    max_ranks(n, q, limits.halo)
                );
            }
            if thinnest < limits.halo {
                bail!(
                    "a {} x {} grid gives blocks {thinnest} cells thick along {name}, thinner than the {} ghost layers the stencils read: at most {} rank(s) there",
                    grid[0],
                    grid[1],
                    limits.halo,
                    max_ranks(n, q, limits.halo)
                );
            }
        }
        Ok(Decomposition { global, grid, limits })
    }

    /// The grid chosen for `ranks` ranks: of the factorisations
    /// `p1 · p2 = ranks` the limits allow, the one with the least ghost
    /// volume per rank (the smallest sum of the thickest blocks along y
    /// and z), the fewer ranks along y on a tie. Refused, naming the limit,
    /// if none fits.
    pub fn auto(global: [usize; 3], ranks: usize, limits: Limits) -> Result<Self> {
        if ranks == 0 {
            bail!("no ranks");
        }
        let q = limits.quantum.max(1);
        let mut best: Option<([usize; 2], usize)> = None;
        // p1 beyond what y takes cannot fit: the loop stays short for any
        // rank count.
        for p1 in 1..=ranks.min(max_ranks(global[1], q, limits.halo)) {
            if !ranks.is_multiple_of(p1) {
                continue;
            }
            let grid = [p1, ranks / p1];
            let Ok(d) = Decomposition::new(global, grid, limits) else {
                continue;
            };
            // The first parts are the thickest.
            let cost = d.part(1, 0).1 + d.part(2, 0).1;
            if best.is_none_or(|(_, c)| cost < c) {
                best = Some((grid, cost));
            }
        }
        match best {
            Some((grid, _)) => Decomposition::new(global, grid, limits),
            None => {
                let (my, mz) = (
                    max_ranks(global[1], q, limits.halo),
                    max_ranks(global[2], q, limits.halo),
                );
                bail!(
                    "{ranks} ranks cannot split {} x {} x {} cells into x-pencils: at most {my} along y and {mz} along z (blocks of whole {q}-cell statistics blocks, at least {} cells thick), and {ranks} must be their product p1 x p2",
                    global[0],
                    global[1],
                    global[2],
                    limits.halo.max(q)
                )
            }
        }
    }

    /// Ranks in the grid.
    pub fn ranks(&self) -> usize {
        self.grid[0] * self.grid[1]
    }

    /// Grid coordinates of `rank`.
    pub fn coords(&self, rank: usize) -> [usize; 2] {
        [rank / self.grid[1], rank % self.grid[1]]
    }

    /// The rank at grid coordinates `c` (taken periodically).
    pub fn rank_at(&self, c: [isize; 2]) -> usize {
        let [p1, p2] = self.grid.map(|p| p as isize);
        (c[0].rem_euclid(p1) * p2 + c[1].rem_euclid(p2)) as usize
    }

    /// The part of direction `d` (1: y, 2: z) held at grid coordinate `c`.
    pub fn part(&self, d: usize, c: usize) -> (usize, usize) {
        let q = self.limits.quantum.max(1);
        let (o, n) = split(self.global[d] / q, self.grid[d - 1], c);
        (o * q, n * q)
    }

    /// The block of `rank`.
    pub fn block(&self, rank: usize) -> Block {
        let [c1, c2] = self.coords(rank);
        let (oy, ny) = self.part(1, c1);
        let (oz, nz) = self.part(2, c2);
        Block {
            offset: [0, oy, oz],
            cells: [self.global[0], ny, nz],
        }
    }

    /// The largest block's cells (what memory per rank is set by).
    pub fn largest(&self) -> usize {
        (0..self.ranks()).map(|r| self.block(r).len()).max().unwrap_or(0)
    }
}

/// The most ranks a direction of `n` cells takes in whole `q`-cell
/// statistics blocks at least `halo` cells thick.
fn max_ranks(n: usize, q: usize, halo: usize) -> usize {
    let blocks = n / q;
    let per = halo.div_ceil(q).max(1);
    (blocks / per).max(1)
}

#[cfg(test)]
mod tests {
    use super::*;

    const L: Limits = Limits { halo: 2, quantum: 1 };

    #[test]
    fn splits_tile_the_line_unevenly_with_the_long_parts_first() {
        for n in 1..40 {
            for p in 1..=n {
                let mut next = 0;
                for c in 0..p {
                    let (o, len) = split(n, p, c);
                    assert_eq!(o, next, "n {n} p {p} c {c}");
                    assert!(len == n / p || len == n / p + 1);
                    if c > 0 {
                        assert!(len <= split(n, p, c - 1).1);
                    }
                    next = o + len;
                }
                assert_eq!(next, n);
            }
        }
    }

    #[test]
    fn the_blocks_of_every_grid_tile_the_box_once() {
        let global = [12, 10, 9];
        for grid in [[1, 1], [1, 2], [2, 1], [2, 2], [3, 1], [1, 4], [5, 4], [3, 3]] {
            let d = Decomposition::new(global, grid, L).unwrap();
            let mut seen = vec![0u8; global.iter().product()];
            for r in 0..d.ranks() {
                assert_eq!(d.rank_at(d.coords(r).map(|c| c as isize)), r);
                let b = d.block(r);
                assert_eq!((b.offset[0], b.cells[0]), (0, 12), "x is whole");
                for k in 0..b.cells[2] {
                    for j in 0..b.cells[1] {
                        for i in 0..b.cells[0] {
                            let (gj, gk) = (b.offset[1] + j, b.offset[2] + k);
                            seen[i + 12 * (gj + 10 * gk)] += 1;
                        }
                    }
                }
            }
            assert!(seen.iter().all(|&s| s == 1), "grid {grid:?}");
        }
    }

    #[test]
    fn blocks_are_whole_statistics_blocks() {
        let lim = Limits { halo: 1, quantum: 3 };
        let d = Decomposition::new([12, 12, 9], [3, 2], lim).unwrap();
        for r in 0..d.ranks() {
            let b = d.block(r);
            assert!(
                [b.offset[1], b.cells[1], b.cells[2]]
                    .iter()
                    .all(|v| v.is_multiple_of(3)),
                "{b:?}"
            );
        }
        // 12 cells = 4 statistics blocks along y: not 5 ranks.
        let e = Decomposition::new([12, 12, 9], [5, 1], lim).unwrap_err().to_string();
        assert!(e.contains("at most 4 rank(s)"), "{e}");
        let e = Decomposition::new([12, 10, 9], [1, 1], lim).unwrap_err().to_string();
        assert!(e.contains("y has 10 cells, not a whole number"), "{e}");
    }

    #[test]
    fn blocks_thinner_than_the_halo_are_refused_naming_it() {
        let e = Decomposition::new([8, 8, 8], [1, 5], L).unwrap_err().to_string();
        assert!(
            e.contains("1 cells thick along z") && e.contains("2 ghost layers") && e.contains("at most 4"),
            "{e}"
        );
        assert!(Decomposition::new([8, 8, 8], [4, 4], L).is_ok());
    }

    #[test]
    fn the_automatic_grid_has_the_least_ghost_volume() {
        let auto = |g, n| Decomposition::auto(g, n, L).map(|d| d.grid);
        assert_eq!(auto([64, 16, 16], 1).unwrap(), [1, 1]);
        assert_eq!(auto([64, 16, 16], 4).unwrap(), [2, 2]);
        assert_eq!(auto([64, 16, 16], 2).unwrap(), [1, 2]);
        assert_eq!(auto([64, 32, 8], 4).unwrap(), [4, 1]);
        assert_eq!(auto([2048, 512, 512], 1024).unwrap(), [32, 32]);
        // 7 ranks: only 1 x 7 or 7 x 1, and 8 cells take at most 4.
        let e = auto([64, 8, 8], 7).unwrap_err().to_string();
        assert!(e.contains("at most 4 along y and 4 along z"), "{e}");
    }
}
