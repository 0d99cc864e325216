//! Two-point statistics along the coordinate axes (CDF 2014 eqs. 3.5–3.7).
//!
//! * Lagrangian, eq. 3.5–3.6: pairs of particles whose separation lies
//!   within a thin cylinder of radius `rho` around axis i, binned in
//!   |r·eᵢ|; the r.d.f. is their count over the count a homogeneous
//!   distribution gives, N(N − 1)/2 · 2Δr πρ²/V, and R(r) = ½⟨u′ₘ·u′ₙ⟩ over
//!   them, with u′ the velocity about the mean (the mean fall would
//!   otherwise dominate).
//! * Eulerian, eq. 3.7: ⟨αp(x) αp(x + r eᵢ)⟩/⟨αp⟩² from the filtered αp
//!   on the mesh, at the mesh's own shifts.

use mesoflow_abi::{HostV2, PluginError};

/// The tasks per axis of the pair loop (ranges of columns; fixed, so the
/// sums do not depend on the threads).
const CHUNKS: usize = 16;

/// Accumulated two-point statistics for the three axes.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct TwoPoint {
    /// Cylinder radius.
    pub rho: f64,
    /// Bin width and count, per axis.
    pub dr: [f64; 3],
    pub bins: usize,
    /// Pair counts, Σ u′·u′ per bin, and the expected counts, per axis.
    pub pairs: [Vec<f64>; 3],
    pub uu: [Vec<f64>; 3],
    pub expected: [Vec<f64>; 3],
    /// Σ over samples of ⟨αp αp(shifted)⟩/⟨αp⟩² per cell shift, per axis,
    /// and the number of samples.
    pub euler: [Vec<f64>; 3],
    pub euler_samples: u64,
}

impl TwoPoint {
    /// Bins of width L_i/2/`bins` up to half the box along each axis.
    pub fn new(rho: f64, bins: usize, lengths: [f64; 3], cells: [usize; 3]) -> TwoPoint {
        TwoPoint {
            rho,
            dr: lengths.map(|l| 0.5 * l / bins as f64),
            bins,
            pairs: std::array::from_fn(|_| vec![0.0; bins]),
            uu: std::array::from_fn(|_| vec![0.0; bins]),
            expected: std::array::from_fn(|_| vec![0.0; bins]),
            euler: std::array::from_fn(|d| vec![0.0; cells[d] / 2 + 1]),
            euler_samples: 0,
        }
    }

    /// One snapshot of particles (positions in the periodic box at
    /// `origin` of `lengths`; `u` about the mean).
    pub fn sample_particles(
        &mut self,
        x: [&[f64]; 3],
        u: [&[f64]; 3],
        origin: [f64; 3],
        lengths: [f64; 3],
        host: Option<&HostV2>,
    ) -> Result<(), PluginError> {
        let n = x[0].len();
        if n < 2 {
            return Ok(());
        }
        let vol = lengths[0] * lengths[1] * lengths[2];
        let rho2 = self.rho * self.rho;
        let (rho, dr, bins) = (self.rho, self.dr, self.bins);
        // Per axis, the particles in columns across it, at least ρ wide.
        let grid = |axis: usize| {
            let (p, q) = ((axis + 1) % 3, (axis + 2) % 3);
            let nc = [p, q].map(|d| ((lengths[d] / rho).floor() as usize).max(1));
            (p, q, nc)
        };
        let columns = |axis: usize| {
            let (p, q, nc) = grid(axis);
            let mut members: Vec<Vec<u32>> = vec![Vec::new(); nc[0] * nc[1]];
            for i in 0..n {
                let c = [p, q].map(|d| (x[d][i] - origin[d]) / lengths[d]);
                let a = ((c[0] * nc[0] as f64).floor().max(0.0) as usize).min(nc[0] - 1);
                let b = ((c[1] * nc[1] as f64).floor().max(0.0) as usize).min(nc[1] - 1);
                members[a + nc[0] * b].push(i as u32);
            }
            // In column order (ids increasing within a column), the
            // coordinates and velocities side by side, so that a column's
            // partners are one contiguous run.
            Columns::new(&members, x, u, (p, q))
        };
        let sorted: [std::sync::Mutex<Option<Columns>>; 3] = Default::default();
        let build = |axis: usize| {
            if let Ok(mut m) = sorted[axis].lock() {
                *m = Some(columns(axis));
            }
        };
        match host {
            Some(h) => h.par_for(3, build)?,
            None => (0..3).for_each(build),
        }
        let sorted: Vec<Columns> = sorted
            .into_iter()
            .map(|m| m.into_inner().ok().flatten())
            .collect::<Option<_>>()
            .ok_or_else(|| PluginError::new("two-point statistics: a task failed"))?;
        // Each axis's columns are cut into CHUNKS ranges of the first
        // column index, one task each with its own bins; the long axis of
        // an elongated box then no longer keeps one thread busy alone. The
        // chunks' bins are added in chunk order, a count that does not
        // depend on the threads.
        let chunks: Vec<(usize, std::ops::Range<usize>)> = (0..3)
            .flat_map(|axis| {
                let nc0 = grid(axis).2[0];
                let k = CHUNKS.min(nc0);
                (0..k).map(move |c| (axis, c * nc0 / k..(c + 1) * nc0 / k))
            })
            .collect();
        let parts: Vec<std::sync::Mutex<(Vec<f64>, Vec<f64>)>> = chunks
            .iter()
            .map(|_| std::sync::Mutex::new((vec![0.0; bins], vec![0.0; bins])))
            .collect();
        let run = |task: usize| {
            let (axis, ref range) = chunks[task];
            let Ok(mut slot) = parts[task].lock() else { return };
            let (pairs, uu) = &mut *slot;
            let (p, q, nc) = grid(axis);
            let cols = &sorted[axis];
            let rmax = dr[axis] * bins as f64;
            let (lp, lq, la) = (lengths[p], lengths[q], lengths[axis]);
            let mut near = [0.0f64; 64];
            let mut kept = [0u32; 64];
            let (mut bin, mut dot) = ([0usize; 64], [0.0f64; 64]);
            // Counts as integers (exact in any order) and the sums, with
            // a last bin that takes the pairs beyond half the box.
            let (mut count, mut sums) = (vec![0u64; bins + 1], vec![0.0f64; bins + 1]);
            // The pairs of particle `a` with the places `run` (images
            // `shift` across the axis; None: each pair's nearest image),
            // up to 64 partners at a time: first |d|² across the axis (a
            // loop without dependences), then those within the cylinder,
            // their bins (the last, `bins`, for those beyond half the box)
            // and u·u′, then added in order.
            let mut scan = |a: usize, run: std::ops::Range<usize>, shift: Option<(f64, f64)>| {
                let (xpi, xqi, xai) = (cols.xp[a], cols.xq[a], cols.xa[a]);
                let ui = [cols.u[0][a], cols.u[1][a], cols.u[2][a]];
                let mut b0 = run.start;
                while b0 < run.end {
                    let c = (run.end - b0).min(64);
                    let (xp, xq) = (&cols.xp[b0..b0 + c], &cols.xq[b0..b0 + c]);
                    if let Some((sp, sq)) = shift {
                        for (t, v) in near[..c].iter_mut().enumerate() {
                            let (dp, dq) = ((xp[t] - xpi) + sp, (xq[t] - xqi) + sq);
                            *v = dp * dp + dq * dq;
                        }
                    } else {
                        for (t, v) in near[..c].iter_mut().enumerate() {
                            let dp = crate::min_image(xp[t] - xpi, lp);
                            let dq = crate::min_image(xq[t] - xqi, lq);
                            *v = dp * dp + dq * dq;
                        }
                    }
                    let mut m = 0;
                    for (t, &v) in near[..c].iter().enumerate() {
                        kept[m] = t as u32;
                        m += usize::from(v < rho2);
                    }
                    for (k, &t) in kept[..m].iter().enumerate() {
                        let bj = b0 + t as usize;
                        let r = crate::min_image(cols.xa[bj] - xai, la).abs();
                        bin[k] = if r >= rmax {
                            bins
                        } else {
                            ((r / dr[axis]) as usize).min(bins - 1)
                        };
                        dot[k] = ui[0] * cols.u[0][bj] + ui[1] * cols.u[1][bj] + ui[2] * cols.u[2][bj];
                    }
                    for k in 0..m {
                        count[bin[k]] += 1;
                        sums[bin[k]] += dot[k];
                    }
                    b0 += c;
                }
            };
            let col = |a: usize, b: usize| a + nc[0] * b;
            if nc[0] >= 4 && nc[1] >= 4 {
                // Half the neighbouring columns, so that every pair of
                // columns is visited once: the column itself after a's
                // place and the next one along p, which follows it in
                // memory (one run), then the three columns of the next row
                // along q (one run, two across the box's faces). Columns
                // at least ρ wide and at least 4 of them: a pair within
                // the cylinder has its nearest image in the neighbouring
                // column's own image (shift ±L across a face), so
                // (xⱼ − xᵢ) + shift has min_image's bits wherever the
                // pair is kept.
                let mut runs: Vec<(std::ops::Range<usize>, (f64, f64))> = Vec::with_capacity(4);
                for ca in range.clone() {
                    for cb in 0..nc[1] {
                        let here = col(ca, cb);
                        let places = |c0: usize, c1: usize| cols.start[c0]..cols.start[c1 + 1];
                        runs.clear();
                        let (next, sq) = if cb + 1 == nc[1] { (0, lq) } else { (cb + 1, 0.0) };
                        if ca + 1 == nc[0] {
                            runs.push((places(col(0, cb), col(0, cb)), (lp, 0.0)));
                            runs.push((places(col(ca - 1, next), col(ca, next)), (0.0, sq)));
                            runs.push((places(col(0, next), col(0, next)), (lp, sq)));
                        } else if ca == 0 {
                            runs.push((places(col(nc[0] - 1, next), col(nc[0] - 1, next)), (-lp, sq)));
                            runs.push((places(col(0, next), col(1, next)), (0.0, sq)));
                        } else {
                            runs.push((places(col(ca - 1, next), col(ca + 1, next)), (0.0, sq)));
                        }
                        // The own column's places after a, and the next
                        // column when it follows in memory.
                        let own_end = if ca + 1 < nc[0] {
                            cols.start[here + 2]
                        } else {
                            cols.start[here + 1]
                        };
                        for a in cols.start[here]..cols.start[here + 1] {
                            scan(a, a + 1..own_end, Some((0.0, 0.0)));
                            for (run, shift) in &runs {
                                scan(a, run.clone(), Some(*shift));
                            }
                        }
                    }
                }
            } else {
                // Fewer columns: every neighbouring column (without
                // repeats), the partners j > i (ids increase along both
                // columns, so the suffix's start only moves on), nearest
                // images pair by pair.
                let (oa, ob) = (crate::stencil(nc[0]), crate::stencil(nc[1]));
                for ca in range.clone() {
                    for cb in 0..nc[1] {
                        let here = col(ca, cb);
                        for &da in &oa {
                            for &db in &ob {
                                let there = col((ca + da) % nc[0], (cb + db) % nc[1]);
                                let (t0, t1) = (cols.start[there], cols.start[there + 1]);
                                let mut after = t0;
                                for a in cols.start[here]..cols.start[here + 1] {
                                    let i = cols.id[a];
                                    while after < t1 && cols.id[after] <= i {
                                        after += 1;
                                    }
                                    scan(a, after..t1, None);
                                }
                            }
                        }
                    }
                }
            }
            for b in 0..bins {
                pairs[b] += count[b] as f64;
                uu[b] += sums[b];
            }
        };
        match host {
            Some(h) => h.par_for(chunks.len(), run)?,
            None => (0..chunks.len()).for_each(run),
        }
        if parts.iter().any(|s| s.is_poisoned()) {
            return Err(PluginError::new("two-point statistics: a task failed"));
        }
        for ((axis, _), part) in chunks.iter().zip(parts) {
            let (pairs, uu) = part.into_inner().unwrap_or_default();
            for b in 0..bins {
                self.pairs[*axis][b] += pairs[b];
                self.uu[*axis][b] += uu[b];
            }
        }
        for axis in 0..3 {
            let per_bin = 0.5 * (n as f64) * (n as f64 - 1.0) * 2.0 * self.dr[axis] * std::f64::consts::PI * rho2 / vol;
            for e in &mut self.expected[axis] {
                *e += per_bin;
            }
        }
        Ok(())
    }

    /// One snapshot of the filtered αp on the mesh (x fastest). Each
    /// shift's sum runs over the cells in storage order; groups of shifts
    /// are summed side by side (independent chains) and the groups run as
    /// tasks on the pool, which changes no sum.
    pub fn sample_field(&mut self, alpha: &[f64], cells: [usize; 3], host: Option<&HostV2>) -> Result<(), PluginError> {
        let [nx, ny, nz] = cells;
        if alpha.len() != nx * ny * nz || alpha.is_empty() {
            return Ok(());
        }
        let mean = alpha.iter().sum::<f64>() / alpha.len() as f64;
        if mean <= 0.0 {
            return Ok(());
        }
        const GROUP: usize = 8;
        // (axis, first shift) of each group, and its sums.
        let groups: Vec<(usize, usize)> = (0..3)
            .flat_map(|axis| (0..self.euler[axis].len()).step_by(GROUP).map(move |s| (axis, s)))
            .collect();
        let sums: Vec<std::sync::Mutex<[f64; GROUP]>> =
            groups.iter().map(|_| std::sync::Mutex::new([0.0; GROUP])).collect();
        let run = |t: usize| {
            let (axis, s0) = groups[t];
            let mut acc = [0.0; GROUP];
            // The partners along each row x fastest, without a wrap test
            // per cell: along x from the row and its periodic extension,
            // along y and z from the rows the shifts land on (found once
            // per row). The products and their order are those of one
            // pass over the cells in storage order per shift.
            let mut ext = vec![0.0; if axis == 0 { nx + s0 + GROUP } else { 0 }];
            for k in 0..nz {
                for j in 0..ny {
                    let row = &alpha[nx * (j + ny * k)..][..nx];
                    if axis == 0 {
                        for (i, e) in ext.iter_mut().enumerate() {
                            *e = row[i % nx];
                        }
                        for i in 0..nx {
                            // All GROUP sums, a loop of fixed length (those
                            // past the axis's last shift are not used).
                            let (here, after) = (ext[i], &ext[i + s0..i + s0 + GROUP]);
                            for (sum, &there) in acc.iter_mut().zip(after) {
                                *sum += here * there;
                            }
                        }
                    } else {
                        let partner: [&[f64]; GROUP] = std::array::from_fn(|q| {
                            let (mut jj, mut kk) = (j, k);
                            if axis == 1 {
                                jj = (j + s0 + q) % ny;
                            } else {
                                kk = (k + s0 + q) % nz;
                            }
                            &alpha[nx * (jj + ny * kk)..][..nx]
                        });
                        for i in 0..nx {
                            let here = row[i];
                            for (sum, there) in acc.iter_mut().zip(&partner) {
                                *sum += here * there[i];
                            }
                        }
                    }
                }
            }
            if let Ok(mut slot) = sums[t].lock() {
                *slot = acc;
            }
        };
        match host {
            Some(h) => h.par_for(groups.len(), run)?,
            None => (0..groups.len()).for_each(run),
        }
        for (t, &(axis, s0)) in groups.iter().enumerate() {
            let acc = sums[t]
                .lock()
                .map_err(|_| PluginError::new("two-point statistics: a task failed"))?;
            for (q, v) in acc.iter().enumerate().take((self.euler[axis].len() - s0).min(GROUP)) {
                self.euler[axis][s0 + q] += v / alpha.len() as f64 / (mean * mean);
            }
        }
        self.euler_samples += 1;
        Ok(())
    }
}

/// Eulerian two-point statistics of filtered fields on a periodic lattice
/// (eqs. 3.7–3.8): g̃0(r eᵢ) = ⟨αp αp′⟩/⟨αp⟩² and
/// R̃(r eᵢ) = ½ ⟨αp αp′ ũ″·ũ″′⟩/⟨αp αp′⟩ (primes: at x + r eᵢ), at the
/// lattice's shifts up to half the box.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct FieldCorrelation {
    pub dims: [usize; 3],
    pub spacing: [f64; 3],
    /// Σ over samples of ⟨αp αp′⟩/⟨αp⟩², per axis and shift.
    pub g: [Vec<f64>; 3],
    /// Σ over samples of ⟨αp αp′ ũ″·ũ″′⟩ and of ⟨αp αp′⟩ (over the points
    /// where both velocities are defined), per axis and shift.
    pub num: [Vec<f64>; 3],
    pub den: [Vec<f64>; 3],
    pub samples: u64,
}

impl FieldCorrelation {
    /// Empty accumulators for a lattice of `dims` points `spacing` apart.
    pub fn new(dims: [usize; 3], spacing: [f64; 3]) -> FieldCorrelation {
        FieldCorrelation {
            dims,
            spacing,
            g: std::array::from_fn(|d| vec![0.0; dims[d] / 2 + 1]),
            num: std::array::from_fn(|d| vec![0.0; dims[d] / 2 + 1]),
            den: std::array::from_fn(|d| vec![0.0; dims[d] / 2 + 1]),
            samples: 0,
        }
    }

    /// One sample of αp and ũ″ (velocity about the phase average; NaN where
    /// undefined) on the lattice (x fastest).
    pub fn sample(&mut self, alpha: &[f64], u: &[[f64; 3]]) {
        let [nx, ny, nz] = self.dims;
        let n = nx * ny * nz;
        if alpha.len() != n || u.len() != n || n == 0 {
            return;
        }
        let mean = alpha.iter().sum::<f64>() / n as f64;
        if mean <= 0.0 {
            return;
        }
        let ok: Vec<bool> = u.iter().map(|v| v.iter().all(|c| c.is_finite())).collect();
        let idx = |c: [usize; 3]| c[0] + nx * (c[1] + ny * c[2]);
        for axis in 0..3 {
            for s in 0..self.g[axis].len() {
                let (mut aa, mut num, mut den) = (0.0, 0.0, 0.0);
                for k in 0..nz {
                    for j in 0..ny {
                        for i in 0..nx {
                            let a = idx([i, j, k]);
                            let mut c = [i, j, k];
                            c[axis] = (c[axis] + s) % self.dims[axis];
                            let b = idx(c);
                            let w = alpha[a] * alpha[b];
                            aa += w;
                            if ok[a] && ok[b] {
                                den += w;
                                num += w * (u[a][0] * u[b][0] + u[a][1] * u[b][1] + u[a][2] * u[b][2]);
                            }
                        }
                    }
                }
                self.g[axis][s] += aa / n as f64 / (mean * mean);
                self.num[axis][s] += num / n as f64;
                self.den[axis][s] += den / n as f64;
            }
        }
        self.samples += 1;
    }

    /// Rows (axis, r, g̃0, R̃) averaged over the samples.
    pub fn rows(&self) -> Vec<f64> {
        let mut v = Vec::new();
        if self.samples == 0 {
            return v;
        }
        for axis in 0..3 {
            for s in 0..self.g[axis].len() {
                let den = self.den[axis][s];
                v.extend([
                    axis as f64,
                    s as f64 * self.spacing[axis],
                    self.g[axis][s] / self.samples as f64,
                    if den > 0.0 {
                        0.5 * self.num[axis][s] / den
                    } else {
                        f64::NAN
                    },
                ]);
            }
        }
        v
    }
}

/// One axis's particles in column order: column c holds places
/// `start[c]..start[c + 1]`, ids increasing; the coordinates across the
/// axis (`xp`, `xq`), along it (`xa`) and the velocity, by place.
struct Columns {
    start: Vec<usize>,
    id: Vec<u32>,
    xp: Vec<f64>,
    xq: Vec<f64>,
    xa: Vec<f64>,
    u: [Vec<f64>; 3],
}

impl Columns {
    fn new(members: &[Vec<u32>], x: [&[f64]; 3], u: [&[f64]; 3], (p, q): (usize, usize)) -> Columns {
        let axis = 3 - p - q;
        let mut start = Vec::with_capacity(members.len() + 1);
        start.push(0);
        for m in members {
            start.push(start.last().copied().unwrap_or(0) + m.len());
        }
        let id: Vec<u32> = members.iter().flatten().copied().collect();
        let by = |v: &[f64]| id.iter().map(|&i| v[i as usize]).collect::<Vec<f64>>();
        Columns {
            xp: by(x[p]),
            xq: by(x[q]),
            xa: by(x[axis]),
            u: [by(u[0]), by(u[1]), by(u[2])],
            start,
            id,
        }
    }
}
