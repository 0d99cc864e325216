//! Particles across ranks: each is owned by the rank whose block holds its
//! cell. After the particles move, [`migrate`] sends each to its new owner
//! and puts every rank's particles in the order the serial run has them;
//! [`ghosts`] copies to each rank the particles of its neighbours within a
//! reach of its block (for contacts).
//!
//! **The serial order.** The serial runtime keeps its particles sorted by
//! cell with a stable counting sort, so within a cell they stand in the
//! order of the previous sort: by the cell they were in then, and their
//! place in it. That order is a key every particle can carry — its
//! previous cell and its place there — and a rank that sorts its particles
//! by (new cell, previous cell, previous place) has them exactly as the
//! serial array has its block's cells, whichever ranks they came from. No
//! change to the serial sort is needed, and the serial bits stay.
//!
//! Particles are columns: ids, then `f64` columns of which the first three
//! are the positions (wrapped into the box), then the key's two columns.

use super::comm::{Cart, Group};
use super::decomp::Decomposition;
use mesoflow_abi::MeshV1;

/// The grid coordinate that owns every global y row and z plane.
#[derive(Debug, Clone)]
pub struct Owners {
    y: Vec<u32>,
    z: Vec<u32>,
}

impl Owners {
    /// The owners of `decomp`'s rows and planes.
    pub fn new(decomp: &Decomposition) -> Owners {
        let of = |d: usize| {
            let mut v = vec![0u32; decomp.global[d]];
            for c in 0..decomp.grid[d - 1] {
                let (o, n) = decomp.part(d, c);
                v[o..o + n].fill(c as u32);
            }
            v
        };
        Owners { y: of(1), z: of(2) }
    }

    /// Grid coordinates of the rank owning global cell row `j`, plane `k`.
    pub fn of(&self, j: usize, k: usize) -> [usize; 2] {
        [self.y[j] as usize, self.z[k] as usize]
    }
}

/// A rank's particles, as columns.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Columns {
    /// Global ids.
    pub id: Vec<u64>,
    /// Values per particle; the first three are x, y, z (wrapped).
    pub val: Vec<Vec<f64>>,
    /// The serial-order key: the global cell of the previous sort.
    pub prev_cell: Vec<u64>,
    /// The serial-order key: the place within that cell.
    pub prev_place: Vec<u64>,
}

impl Columns {
    /// No particles, with `values` columns per particle (≥ 3: positions
    /// first). Every rank's columns must have the same count, a rank
    /// without particles included.
    pub fn new(values: usize) -> Columns {
        assert!(values >= 3, "the positions are the first three columns");
        Columns {
            val: vec![Vec::new(); values],
            ..Default::default()
        }
    }

    /// Particles held.
    pub fn len(&self) -> usize {
        self.id.len()
    }

    /// Whether none are held.
    pub fn is_empty(&self) -> bool {
        self.id.is_empty()
    }

    fn words(&self) -> usize {
        3 + self.val.len()
    }

    fn pack(&self, i: usize, out: &mut Vec<u64>) {
        out.push(self.id[i]);
        out.push(self.prev_cell[i]);
        out.push(self.prev_place[i]);
        out.extend(self.val.iter().map(|c| c[i].to_bits()));
    }

    fn unpack(&mut self, rec: &[u64]) {
        self.id.push(rec[0]);
        self.prev_cell.push(rec[1]);
        self.prev_place.push(rec[2]);
        for (c, &w) in self.val.iter_mut().zip(&rec[3..]) {
            c.push(f64::from_bits(w));
        }
    }

    /// Particles of `values` columns from records of `3 + values` words
    /// (id, key, then the values' bits), in order.
    pub fn from_records(values: usize, recs: &[u64]) -> Columns {
        let mut c = Columns::new(values);
        for r in recs.chunks_exact(3 + values) {
            c.unpack(r);
        }
        c
    }

    /// Append particle `i` of `src` (the same columns), key included.
    pub fn push_from(&mut self, src: &Columns, i: usize) {
        self.id.push(src.id[i]);
        self.prev_cell.push(src.prev_cell[i]);
        self.prev_place.push(src.prev_place[i]);
        for (c, s) in self.val.iter_mut().zip(&src.val) {
            c.push(s[i]);
        }
    }

    fn empty_like(&self) -> Columns {
        Columns {
            val: vec![Vec::new(); self.val.len()],
            ..Default::default()
        }
    }

    /// Global cell of particle `i` on the whole box's `mesh`.
    pub fn cell(&self, mesh: &MeshV1, i: usize) -> usize {
        crate::particles::Particles::cell_of(mesh, [self.val[0][i], self.val[1][i], self.val[2][i]])
    }

    /// Sort by cell as the serial runtime does (stable, from the current
    /// order) and record the key of this order: for the particles of a
    /// serial run, or of a rank after [`migrate`].
    ///
    /// The serial order of the last sort is the key's order; the new one
    /// is by cell, stably from it: a sort by key (adaptive: a rank's
    /// particles after a migration are sorted runs, the ones that stayed
    /// and those from each sender), then a counting sort by cell over the
    /// cells the particles occupy (a rank's block, after a migration).
    pub fn sort_serial(&mut self, mesh: &MeshV1) {
        let n = self.len();
        let mut by_key: Vec<u32> = (0..n as u32).collect();
        by_key.sort_by_key(|&i| (self.prev_cell[i as usize], self.prev_place[i as usize]));
        let cells: Vec<usize> = (0..n).map(|i| self.cell(mesh, i)).collect();
        // The cells' range along y and z (x is whole), for the counts.
        let [nx, ny, _] = mesh.cells;
        let (mut lo, mut hi) = ([usize::MAX; 2], [0usize; 2]);
        for &c in &cells {
            let (j, k) = ((c / nx) % ny, c / (nx * ny));
            lo = [lo[0].min(j), lo[1].min(k)];
            hi = [hi[0].max(j), hi[1].max(k)];
        }
        let span = if n == 0 {
            [0, 0]
        } else {
            [hi[0] + 1 - lo[0], hi[1] + 1 - lo[1]]
        };
        let local = |c: usize| {
            let (i, j, k) = (c % nx, (c / nx) % ny, c / (nx * ny));
            i + nx * ((j - lo[0]) + span[0] * (k - lo[1]))
        };
        let mut start = vec![0usize; nx * span[0] * span[1] + 1];
        for &c in &cells {
            start[local(c) + 1] += 1;
        }
        for m in 1..start.len() {
            start[m] += start[m - 1];
        }
        let mut perm = vec![0u32; n];
        for &i in &by_key {
            let l = local(cells[i as usize]);
            perm[start[l]] = i;
            start[l] += 1;
        }
        let take = |v: &[u64]| perm.iter().map(|&i| v[i as usize]).collect::<Vec<u64>>();
        let mut out = Columns {
            id: take(&self.id),
            val: self
                .val
                .iter()
                .map(|v| perm.iter().map(|&i| v[i as usize]).collect())
                .collect(),
            prev_cell: Vec::with_capacity(n),
            prev_place: Vec::with_capacity(n),
        };
        // The new key: the cell, and the place in it.
        let mut place = 0;
        for m in 0..n {
            let c = cells[perm[m] as usize] as u64;
            place = if m > 0 && out.prev_cell[m - 1] == c {
                place + 1
            } else {
                0
            };
            out.prev_cell.push(c);
            out.prev_place.push(place);
        }
        *self = out;
    }
}

/// Values per particle of [`Columns::from_sorted`]: position, velocity,
/// angular velocity (three each) and diameter.
pub const PARTICLE_VALUES: usize = 10;

impl Columns {
    /// The runtime's particles `p`, as [`Particles::sort_by_cell`] on the
    /// whole box's `mesh` leaves them, with the key of that order (each
    /// one's cell and place in it).
    ///
    /// [`Particles::sort_by_cell`]: crate::particles::Particles::sort_by_cell
    pub fn from_sorted(p: &crate::particles::Particles, mesh: &MeshV1) -> Columns {
        let mut c = Columns::of(p, &[], &[]);
        let mut place = 0;
        for i in 0..p.len() {
            let cell = c.cell(mesh, i) as u64;
            place = if i > 0 && c.prev_cell[i - 1] == cell {
                place + 1
            } else {
                0
            };
            assert!(i == 0 || c.prev_cell[i - 1] <= cell, "particles not sorted by cell");
            c.prev_cell.push(cell);
            c.prev_place.push(place);
        }
        c
    }

    /// [`Columns::to_particles`], without copying.
    pub fn into_particles(self) -> crate::particles::Particles {
        assert_eq!(self.val.len(), PARTICLE_VALUES, "particle columns");
        let mut v = self.val.into_iter();
        let mut next = || v.next().unwrap_or_default();
        crate::particles::Particles {
            id: self.id,
            x: [next(), next(), next()],
            u: [next(), next(), next()],
            w: [next(), next(), next()],
            d: next(),
            ..Default::default()
        }
    }

    /// The particles of [`PARTICLE_VALUES`] columns as the runtime holds
    /// them (no cell starts: a rank's particles are not the whole box's).
    pub fn to_particles(&self) -> crate::particles::Particles {
        assert_eq!(self.val.len(), PARTICLE_VALUES, "particle columns");
        let v = |k: usize| self.val[k].clone();
        crate::particles::Particles {
            id: self.id.clone(),
            x: [v(0), v(1), v(2)],
            u: [v(3), v(4), v(5)],
            w: [v(6), v(7), v(8)],
            d: v(9),
            ..Default::default()
        }
    }

    /// The runtime's particles `p` (a rank's own) with their keys in the
    /// serial order (`cell`, `place`: see the module's notes).
    pub fn of(p: &crate::particles::Particles, cell: &[u64], place: &[u64]) -> Columns {
        let mut c = Columns::new(PARTICLE_VALUES);
        c.id = p.id.clone();
        for k in 0..3 {
            c.val[k] = p.x[k].clone();
            c.val[3 + k] = p.u[k].clone();
            c.val[6 + k] = p.w[k].clone();
        }
        c.val[9] = p.d.clone();
        c.prev_cell = cell.to_vec();
        c.prev_place = place.to_vec();
        c
    }

    /// Into the serial array's order of the last sort: by the key.
    pub fn sort_by_key(&mut self) {
        let mut perm: Vec<usize> = (0..self.len()).collect();
        perm.sort_unstable_by_key(|&i| (self.prev_cell[i], self.prev_place[i]));
        if perm.iter().enumerate().all(|(k, &i)| k == i) {
            return;
        }
        let mut out = self.empty_like();
        for &i in &perm {
            out.push_from(self, i);
        }
        *self = out;
    }

    /// Take the positions, velocities and angular velocities of `p`: the
    /// same particles, in the same order, after they moved.
    pub fn set_motion(&mut self, p: &crate::particles::Particles) {
        assert_eq!(p.id, self.id, "the same particles in the same order");
        for k in 0..3 {
            self.val[k].clone_from(&p.x[k]);
            self.val[3 + k].clone_from(&p.u[k]);
            self.val[6 + k].clone_from(&p.w[k]);
        }
    }
}

/// A rank's own particles (in the serial order, as [`migrate`] leaves
/// them) and its `ghosts` in one array, in the order the serial run holds
/// them all (by the key: the cell of the last sort and the place in it,
/// which no two particles share); with where each comes from: own (its
/// index among them) or a ghost (its index in `ghosts`).
pub fn with_ghosts(own: &Columns, ghosts: &Columns) -> (Columns, Vec<(bool, u32)>) {
    let key = |c: &Columns, i: usize| (c.prev_cell[i], c.prev_place[i]);
    assert!(
        (1..own.len()).all(|i| key(own, i - 1) < key(own, i)),
        "the own particles in the serial order"
    );
    // The ghosts sorted, then merged with the own particles (already in
    // order).
    let mut g: Vec<u32> = (0..ghosts.len() as u32).collect();
    g.sort_unstable_by_key(|&i| key(ghosts, i as usize));
    let mut from = Vec::with_capacity(own.len() + g.len());
    let (mut a, mut b) = (0usize, 0usize);
    while a < own.len() || b < g.len() {
        let take_own = b == g.len() || (a < own.len() && key(own, a) < key(ghosts, g[b] as usize));
        if take_own {
            from.push((true, a as u32));
            a += 1;
        } else {
            from.push((false, g[b]));
            b += 1;
        }
    }
    let mut all = Columns {
        id: Vec::with_capacity(from.len()),
        val: vec![Vec::with_capacity(from.len()); own.val.len()],
        prev_cell: Vec::with_capacity(from.len()),
        prev_place: Vec::with_capacity(from.len()),
    };
    let pick = |mine: bool| if mine { own } else { ghosts };
    all.id.extend(from.iter().map(|&(m, i)| pick(m).id[i as usize]));
    all.prev_cell
        .extend(from.iter().map(|&(m, i)| pick(m).prev_cell[i as usize]));
    all.prev_place
        .extend(from.iter().map(|&(m, i)| pick(m).prev_place[i as usize]));
    for (k, col) in all.val.iter_mut().enumerate() {
        col.extend(from.iter().map(|&(m, i)| pick(m).val[k][i as usize]));
    }
    (all, from)
}

/// From [`with_ghosts`]'s sources: which particles are own, and the
/// index of each among the own (`u32::MAX` for a ghost).
pub fn ownership(from: &[(bool, u32)]) -> (Vec<bool>, Vec<u32>) {
    from.iter()
        .map(|&(mine, i)| (mine, if mine { i } else { u32::MAX }))
        .unzip()
}

/// Records travel as whole words of every column: every rank must have
/// the same columns (checked on all ranks alike, so all stop together).
fn same_columns(cart: &Cart<'_>, p: &Columns) {
    let n = p.val.len() as u64;
    let all = cart.all_gather(&[n]);
    assert!(
        all.iter().all(|r| r[0] == n),
        "ranks hold particles with different numbers of columns: {:?}",
        all.iter().map(|r| r[0]).collect::<Vec<_>>()
    );
    assert!(n >= 3, "the positions are the first three columns");
}

/// The grid coordinates owning a particle at global cell `g`.
fn owner(owners: &Owners, mesh: &MeshV1, g: usize) -> [usize; 2] {
    let [nx, ny, _] = mesh.cells;
    owners.of((g / nx) % ny, g / (nx * ny))
}

/// Send every particle to the member of `group` that owns it along the
/// group's direction. Those this rank keeps stay where they are, in their
/// order; the others' records travel, and arrive member by member after
/// them (the serial order is restored by the sort that follows).
fn route(
    cart: &Cart<'_>,
    g: Group,
    owners: &Owners,
    mesh: &MeshV1,
    p: &mut Columns,
    history: Option<&mut Contacts<'_>>,
) {
    let (members, me) = cart.group(g);
    if members == 1 {
        return;
    }
    let axis = match g {
        Group::Row => 0,
        Group::Col => 1,
    };
    let dest: Vec<usize> = (0..p.len())
        .map(|i| owner(owners, mesh, p.cell(mesh, i))[axis])
        .collect();
    let w = p.words();
    let mut counts = vec![0usize; members];
    for &d in &dest {
        counts[d] += 1;
    }
    counts[me] = 0;
    let mut send = Vec::with_capacity(counts.iter().sum::<usize>() * w);
    let mut slot = vec![0usize; members + 1];
    for m in 0..members {
        slot[m + 1] = slot[m] + counts[m];
    }
    send.resize(slot[members] * w, 0);
    let mut stay = p.empty_like();
    let mut rec = Vec::with_capacity(w);
    for (i, &d) in dest.iter().enumerate() {
        if d == me {
            stay.push_from(p, i);
        } else {
            rec.clear();
            p.pack(i, &mut rec);
            send[slot[d] * w..][..w].copy_from_slice(&rec);
            slot[d] += 1;
        }
    }
    let recv = cart.exchange_records(g, w, &send, &counts);
    for rec in recv.chunks_exact(w) {
        stay.unpack(rec);
    }
    if let Some(h) = history {
        // The leavers' contacts go with them (to both members when the two
        // particles of a contact leave for different ones).
        let leaving: std::collections::HashMap<u64, usize> = dest
            .iter()
            .enumerate()
            .filter(|&(_, &d)| d != me)
            .map(|(i, &d)| (p.id[i], d))
            .collect();
        h.send(cart, g, members, &leaving);
    }
    *p = stay;
}

/// The contact history of a rank's particles, keyed by the ids of each
/// pair (lower first) with `len` values per contact, as the collision
/// stage keeps it (`Collider::history`).
pub struct Contacts<'a> {
    /// The history.
    pub map: &'a mut std::collections::HashMap<(u64, u64), Vec<f64>>,
    /// Values per contact.
    pub len: usize,
}

impl Contacts<'_> {
    /// Send the contacts of the particles in `leaving` (id → member) to
    /// the members they leave for, and keep those that arrive. A contact
    /// arriving at a rank that already has it brings the same values:
    /// every rank that holds a contact computed it from the same state.
    fn send(&mut self, cart: &Cart<'_>, g: Group, members: usize, leaving: &std::collections::HashMap<u64, usize>) {
        let w = 2 + self.len;
        let mut per: Vec<Vec<u64>> = vec![Vec::new(); members];
        if !leaving.is_empty() {
            let mut keys: Vec<&(u64, u64)> = self.map.keys().collect();
            keys.sort_unstable();
            for &(a, b) in keys {
                let (da, db) = (leaving.get(&a), leaving.get(&b));
                for (k, d) in [da, db].into_iter().enumerate() {
                    let Some(&d) = d else { continue };
                    if k == 1 && da == Some(&d) {
                        continue;
                    }
                    let rec = &mut per[d];
                    rec.push(a);
                    rec.push(b);
                    rec.extend(self.map[&(a, b)].iter().map(|v| v.to_bits()));
                }
            }
        }
        let ones = vec![1usize; members];
        let sc: Vec<u64> = per.iter().map(|v| (v.len() / w) as u64).collect();
        let mut rc = vec![0u64; members];
        cart.alltoallv(g, &sc, &ones, &mut rc, &ones);
        let send_lens: Vec<usize> = per.iter().map(Vec::len).collect();
        let recv_lens: Vec<usize> = rc.iter().map(|&c| c as usize * w).collect();
        let send: Vec<u64> = per.concat();
        let mut recv = vec![0u64; recv_lens.iter().sum()];
        cart.alltoallv(g, &send, &send_lens, &mut recv, &recv_lens);
        for rec in recv.chunks_exact(w) {
            self.map
                .insert((rec[0], rec[1]), rec[2..].iter().map(|&v| f64::from_bits(v)).collect());
        }
    }
}

/// Move every particle to the rank owning its cell (positions wrapped into
/// the box; `mesh` is the whole box's), first along y inside the grid row,
/// then along z inside the column — a particle that crossed a corner takes
/// both — and sort each rank's particles into the serial order
/// ([`Columns::sort_serial`]). Every rank calls this together.
pub fn migrate(cart: &Cart<'_>, owners: &Owners, mesh: &MeshV1, p: &mut Columns) {
    migrate_with(cart, owners, mesh, p, None, true);
}

/// [`migrate`], with the particles' contact history: each leaver's
/// contacts travel with it, so that every rank holds the history of every
/// contact of its particles (the collision stage finds each contact on
/// the ranks of both its particles and drops the history of contacts it
/// no longer sees). With `resort`, each rank's particles are then sorted
/// by cell as the serial run sorts its array ([`Columns::sort_serial`]);
/// without, they keep the serial array's order of the last sort (by their
/// key), for the steps the serial run does not sort.
pub fn migrate_with(
    cart: &Cart<'_>,
    owners: &Owners,
    mesh: &MeshV1,
    p: &mut Columns,
    mut history: Option<Contacts<'_>>,
    resort: bool,
) {
    same_columns(cart, p);
    route(cart, Group::Row, owners, mesh, p, history.as_mut());
    route(cart, Group::Col, owners, mesh, p, history.as_mut());
    if resort {
        p.sort_serial(mesh);
    } else {
        p.sort_by_key();
    }
}

/// Copies of the particles of the other ranks whose cells lie within
/// `reach` cell layers of this rank's block along y and z (periodically;
/// particles that have strayed out of their owner's block since the last
/// migration count from where they are),
/// for contacts across the block's faces, edges and corners. Along a
/// direction of one rank the block is the whole box and needs none. The
/// copies come in the order of arrival: the contact code orders partners
/// itself, and each particle comes once (with two ranks along a direction
/// the neighbour below is the one above). Every rank calls this together;
/// `reach` must not exceed the thinnest block.
pub fn ghosts(cart: &Cart<'_>, mesh: &MeshV1, reach: usize, p: &Columns) -> Columns {
    ghosts_within(cart, mesh, Reach::Layers(reach), p).0
}

/// Which particles [`ghosts_within`] sent where, to send the same ones
/// again after they moved ([`GhostPlan::refresh_motion`]): per split direction,
/// the indices sent down and up (into the own particles followed by the
/// ghosts received so far) and the counts received from below and above.
#[derive(Debug, Clone, Default)]
pub struct GhostPlan {
    steps: Vec<GhostStep>,
}

#[derive(Debug, Clone)]
struct GhostStep {
    d: usize,
    lo: Vec<u32>,
    hi: Vec<u32>,
    from_lo: usize,
    from_hi: usize,
}

/// How far from its block a rank's ghosts reach.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Reach {
    /// Whole cell layers: particles whose cells lie within this many.
    Layers(usize),
    /// A distance: particles within it of the block's faces (along y and
    /// z), wherever they are in their cells.
    Distance(f64),
}

/// The ghosts within `reach` of this rank's block (see [`ghosts`]), and
/// the plan to send the same particles again. `reach` must not exceed the
/// thinnest block.
pub fn ghosts_within(cart: &Cart<'_>, mesh: &MeshV1, reach: Reach, p: &Columns) -> (Columns, GhostPlan) {
    same_columns(cart, p);
    let b = cart.block;
    let [nx, ny, _] = mesh.cells;
    // The particles held: the own ones (`p`), then the ghosts so far.
    let own = p.len();
    let mut ghosts = p.empty_like();
    let mut plan = GhostPlan::default();
    for d in [1usize, 2] {
        if cart.decomp.grid[d - 1] == 1 {
            continue;
        }
        let thinnest = (0..cart.decomp.grid[d - 1])
            .map(|c| cart.decomp.part(d, c).1)
            .min()
            .unwrap_or(0);
        let h = mesh.spacing[d];
        let r = match reach {
            Reach::Layers(l) => l as f64,
            Reach::Distance(x) => x,
        };
        let limit = match reach {
            Reach::Layers(_) => thinnest as f64,
            Reach::Distance(_) => thinnest as f64 * h,
        };
        assert!(
            r <= limit,
            "a ghost reach of {reach:?} over blocks {thinnest} cells thick"
        );
        // Signed place along d of every particle held (own and ghosts so
        // far, so that edges and corners travel on), relative to the
        // block's lower face, in layers or in length: negative below the
        // block, its width and up above it (between migrations the
        // particles stray from their blocks; those outside count on the
        // nearer side).
        let (off, cells) = (b.offset[d], b.cells[d]);
        let (n, width) = match reach {
            Reach::Layers(_) => (mesh.cells[d] as f64, cells as f64),
            Reach::Distance(_) => (mesh.cells[d] as f64 * h, cells as f64 * h),
        };
        let signed = |t: f64| if t >= width + (n - width) / 2.0 { t - n } else { t };
        let place = |i: usize| {
            let (c, i) = if i < own { (p, i) } else { (&ghosts, i - own) };
            match reach {
                Reach::Layers(_) => {
                    let g = c.cell(mesh, i);
                    let v = if d == 1 { (g / nx) % ny } else { g / (nx * ny) };
                    signed(((v + mesh.cells[d] - off) % mesh.cells[d]) as f64)
                }
                Reach::Distance(_) => signed((c.val[d][i] - mesh.origin[d] - off as f64 * h).rem_euclid(n)),
            }
        };
        let (mut lo, mut hi) = (Vec::new(), Vec::new());
        for i in 0..own + ghosts.len() {
            let l = place(i);
            if l < r {
                lo.push(i as u32);
            }
            // With two ranks along d the neighbour below is the one above:
            // a particle near both faces goes once.
            let sent_low = l < r && cart.decomp.grid[d - 1] == 2;
            if l >= width - r && !sent_low {
                hi.push(i as u32);
            }
        }
        let (mut from_lo_n, mut from_hi_n) = ([0u64], [0u64]);
        cart.shift_exchange(
            d,
            &[lo.len() as u64],
            &[hi.len() as u64],
            &mut from_lo_n,
            &mut from_hi_n,
        );
        let step = GhostStep {
            d,
            lo,
            hi,
            from_lo: from_lo_n[0] as usize,
            from_hi: from_hi_n[0] as usize,
        };
        step.send(cart, p, &mut ghosts);
        plan.steps.push(step);
    }
    (ghosts, plan)
}

impl GhostStep {
    /// Send the planned records of the own particles `own` followed by
    /// the ghosts so far, and append those received to the ghosts.
    fn send(&self, cart: &Cart<'_>, own: &Columns, ghosts: &mut Columns) {
        let w = own.words();
        let n = own.len();
        let pack = |idx: &[u32]| {
            let mut v = Vec::with_capacity(idx.len() * w);
            for &i in idx {
                let i = i as usize;
                if i < n {
                    own.pack(i, &mut v);
                } else {
                    ghosts.pack(i - n, &mut v);
                }
            }
            v
        };
        let (lo, hi) = (pack(&self.lo), pack(&self.hi));
        let mut from_lo = vec![0u64; self.from_lo * w];
        let mut from_hi = vec![0u64; self.from_hi * w];
        cart.shift_exchange(self.d, &lo, &hi, &mut from_lo, &mut from_hi);
        for rec in from_lo.chunks_exact(w).chain(from_hi.chunks_exact(w)) {
            ghosts.unpack(rec);
        }
    }
}

impl GhostPlan {
    /// The ghosts' positions, velocities and angular velocities now (what
    /// changes between two neighbour-list builds), nine values per ghost in
    /// the order [`ghosts_within`] gave them, into `out`: `p` holds the
    /// same particles, in the same order, as the columns the plan was made
    /// from. Every rank calls this together.
    pub fn refresh_motion(&self, cart: &Cart<'_>, p: &crate::particles::Particles, out: &mut Vec<f64>) {
        const M: usize = 9;
        let n = p.len();
        out.clear();
        let mut lo = Vec::new();
        let mut hi = Vec::new();
        for step in &self.steps {
            for (idx, buf) in [(&step.lo, &mut lo), (&step.hi, &mut hi)] {
                buf.clear();
                buf.reserve(idx.len() * M);
                for &i in idx {
                    let i = i as usize;
                    if i < n {
                        for a in [&p.x, &p.u, &p.w] {
                            buf.extend([a[0][i], a[1][i], a[2][i]]);
                        }
                    } else {
                        buf.extend_from_slice(&out[(i - n) * M..(i - n + 1) * M]);
                    }
                }
            }
            let at = out.len();
            out.resize(at + (step.from_lo + step.from_hi) * M, 0.0);
            let (from_lo, from_hi) = out[at..].split_at_mut(step.from_lo * M);
            cart.shift_exchange(step.d, &lo, &hi, from_lo, from_hi);
        }
    }
}
