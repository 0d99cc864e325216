//! The values of a monitor row that sum over the particles or the cells,
//! reduced without gathering: each rank sums what it holds exactly
//! ([`ExactSum`]), the ranks' partial sums are merged exactly and rounded
//! once. The row is then the same bits alone and on any number of ranks
//! and threads, and equal to the exactly rounded sums.

use super::fluid_blocks::on_block;
use super::*;
use crate::exact::{exact_sum_by, ExactSum};

/// A monitor row's sums over the whole run, as means.
#[derive(Clone, Debug, PartialEq)]
pub struct MonitorValues {
    /// The step they are of.
    pub step: u64,
    /// The mean particle velocity.
    pub up_mean: [f64; 3],
    /// The mean fluid velocity over the mesh (of the staggered samples).
    pub uf_mean: [f64; 3],
    /// ½⟨|u_p|²⟩.
    pub ke_p: f64,
    /// The particles of the run.
    pub n_particles: u64,
    /// The mean fluid velocity at the particles.
    pub uf_at_p_mean: [f64; 3],
    /// ρf⟨αf uf⟩ + ρp Σ Vp up / V.
    pub mixture_momentum: [f64; 3],
    /// The variance of αp over the cells (two-way; 0 otherwise).
    pub alpha_p_var: f64,
    /// ⅓⟨|u_p − ⟨u_p⟩|²⟩.
    pub up_var: f64,
    /// The contacts at the last collision stage.
    pub n_contacts: u64,
    /// The largest overlap at the last collision stage.
    pub max_overlap: f64,
}

/// Particles summed per task on the pool (the sums are exact: the split
/// does not change them).
const SUM_CHUNK: usize = 4096;

/// The exact sum of g over the lines of `v` that start at `starts`, each
/// `len` long, on the pool (any split: the sum is exact).
fn lines_sum(v: &[f64], starts: &[usize], len: usize, g: impl Fn(f64) -> f64 + Sync) -> ExactSum {
    starts
        .par_iter()
        .fold(ExactSum::new, |mut a, &s| {
            for &x in &v[s..s + len] {
                a.add(g(x));
            }
            a
        })
        .reduce(ExactSum::new, |mut a, b| {
            a.merge(&b);
            a
        })
}

impl Simulation {
    /// This rank's cells as x lines (x is whole in every block): where
    /// each line starts in the fluid's arrays (the block's ghosted layout,
    /// or the whole box) and in αp (the block's interior, or the whole
    /// box), and the line's length.
    fn own_lines(&self) -> (Vec<usize>, Vec<usize>, usize) {
        let (block, _) = self.snapshot_block();
        let [bx, by, bz] = block.cells;
        let o = block.offset;
        let lines = (0..bz).flat_map(|k| (0..by).map(move |j| (j, k)));
        match on_block(&self.dist) {
            Some(on) => {
                let l = on.layout();
                let fluid = lines.map(|(j, k)| l.at(0, j as isize, k as isize)).collect();
                (fluid, (0..by * bz).map(|r| r * bx).collect(), bx)
            }
            None => {
                let whole: Vec<usize> = lines.map(|(j, k)| self.mesh.index(0, o[1] + j, o[2] + k)).collect();
                (whole.clone(), whole, bx)
            }
        }
    }

    /// The monitor row's sums of this state: every rank of a distributed
    /// run computes them together (alone: the one process).
    pub fn monitor_values(&self) -> Result<MonitorValues> {
        let p = &self.particles;
        let n = p.len();
        let u = &p.u;
        let uf = &self.scratch.uf;
        let w = &self.scratch.weight;
        let (fluid_at, alpha_at, bx) = self.own_lines();
        let f = self.held_fluid_fields()?;
        let cells = |v: &[f64]| match v.is_empty() {
            true => ExactSum::new(),
            false => lines_sum(v, &fluid_at, bx, |x| x),
        };
        let alpha_p = match (self.coupling.two_way, on_block(&self.dist)) {
            (false, _) => &[],
            (true, Some(on)) => on.alpha_p(),
            (true, None) => self.coupling.alpha_p(),
        };
        let alpha = |g: &(dyn Fn(f64) -> f64 + Sync)| match alpha_p.is_empty() {
            true => ExactSum::new(),
            false => lines_sum(alpha_p, &alpha_at, bx, g),
        };
        let mom = if f.momentum.is_empty() { f.velocity } else { f.momentum };
        let mut sums = Vec::with_capacity(17);
        for c in 0..3 {
            sums.push(exact_sum_by(n, SUM_CHUNK, |i| u[c][i]));
            sums.push(exact_sum_by(n, SUM_CHUNK, |i| uf[c][i]));
            sums.push(exact_sum_by(n, SUM_CHUNK, |i| w[i] * u[c][i]));
            sums.push(cells(f.velocity.slices()[c]));
            sums.push(cells(mom.slices()[c]));
        }
        sums.push(exact_sum_by(n, SUM_CHUNK, |i| {
            u[0][i] * u[0][i] + u[1][i] * u[1][i] + u[2][i] * u[2][i]
        }));
        sums.push(alpha(&|a| a));
        let (nc, ov) = self
            .collider
            .as_ref()
            .map_or((0, 0.0), |c| (c.n_contacts as u64, c.max_overlap));
        let (s, counts, maxes) = self.reduce_exactly(sums, vec![n as u64, nc], vec![ov]);
        let total = counts[0];
        let np = total.max(1) as f64;
        let ncell = self.mesh.n_cells() as f64;
        let per = |k: usize, c: usize| s[5 * c + k];
        let up_mean = [0, 1, 2].map(|c| per(0, c) / np);
        let uf_mean = [0, 1, 2].map(|c| per(3, c) / ncell);
        let sc = &self.case.scene;
        let mixture_momentum = [0, 1, 2].map(|c| sc.rho_f * (per(4, c) / ncell) + sc.rho_p * (per(2, c) / ncell));
        let alpha_mean = s[16] / ncell;
        // The second moments about the means just reduced.
        let m = up_mean;
        let var = vec![
            exact_sum_by(n, SUM_CHUNK, |i| {
                let v = [u[0][i] - m[0], u[1][i] - m[1], u[2][i] - m[2]];
                v[0] * v[0] + v[1] * v[1] + v[2] * v[2]
            }),
            alpha(&|a| (a - alpha_mean) * (a - alpha_mean)),
        ];
        let (v, _, _) = self.reduce_exactly(var, Vec::new(), Vec::new());
        Ok(MonitorValues {
            step: self.clock.step,
            up_mean,
            uf_mean,
            ke_p: 0.5 * s[15] / np,
            n_particles: total,
            uf_at_p_mean: [0, 1, 2].map(|c| per(1, c) / np),
            mixture_momentum,
            alpha_p_var: if alpha_p.is_empty() { 0.0 } else { v[1] / ncell },
            up_var: v[0] / (3.0 * np),
            n_contacts: counts[1],
            max_overlap: maxes[0],
        })
    }

    /// Reduce over the ranks (every rank together; alone: as they are)
    /// the exact `sums` (merged exactly, then rounded), the `counts`
    /// (summed) and the `maxes` (the largest).
    pub(super) fn reduce_exactly(
        &self,
        sums: Vec<ExactSum>,
        counts: Vec<u64>,
        maxes: Vec<f64>,
    ) -> (Vec<f64>, Vec<u64>, Vec<f64>) {
        let Some(d) = &self.dist else {
            return (sums.iter().map(ExactSum::sum).collect(), counts, maxes);
        };
        let mut words: Vec<u64> = counts.clone();
        words.extend(maxes.iter().map(|m| m.to_bits()));
        for s in &sums {
            words.extend(s.to_words());
        }
        let mut total = vec![ExactSum::new(); sums.len()];
        let mut count = vec![0u64; counts.len()];
        let mut max = vec![f64::NEG_INFINITY; maxes.len()];
        for r in d.cart().all_gather(&words) {
            let (c, rest) = r.split_at(counts.len());
            let (m, mut rest) = rest.split_at(maxes.len());
            for (a, b) in count.iter_mut().zip(c) {
                *a += b;
            }
            for (a, b) in max.iter_mut().zip(m) {
                *a = a.max(f64::from_bits(*b));
            }
            for t in total.iter_mut() {
                let (s, after) =
                    ExactSum::from_words(rest).expect("a rank's exact sums (the same layout on every rank)");
                t.merge(&s);
                rest = after;
            }
        }
        (total.iter().map(ExactSum::sum).collect(), count, max)
    }

    /// Form the monitor row's sums of this state for the outputs (every
    /// rank of a distributed run together, where a row is due).
    pub fn prepare_monitors(&mut self) -> Result<()> {
        self.monitors = Some(self.monitor_values()?);
        Ok(())
    }

    /// The monitor row's sums of this state: those prepared for this step,
    /// or (alone) formed now.
    pub fn monitors_now(&self) -> Result<MonitorValues> {
        match &self.monitors {
            Some(m) if m.step == self.clock.step => Ok(m.clone()),
            _ if self.dist.is_none() => self.monitor_values(),
            _ => bail!(
                "the monitor row of step {} was not reduced over the ranks (a defect of the runtime)",
                self.clock.step
            ),
        }
    }
}
