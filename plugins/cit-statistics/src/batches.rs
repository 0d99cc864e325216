//! Batch-means intervals for binned (conditioned) statistics, in bounded
//! memory: the samples go into consecutive mini-batches of `len` samples
//! each, per bin a sum and a count; when [`MINI`] mini-batches are full,
//! neighbours merge pairwise and `len` doubles. The interval of a bin's
//! mean comes from five batches of consecutive full mini-batches (the
//! open one left out), as `batch_means` does for a time series.

use serde::{Deserialize, Serialize};

/// Mini-batches kept before they merge.
const MINI: usize = 40;
/// Batches the interval is formed from.
const BATCHES: usize = 5;

/// Per-bin sums and counts of consecutive mini-batches of samples.
#[derive(Serialize, Deserialize, Debug, Clone)]
pub(crate) struct Batches {
    bins: usize,
    /// Samples per mini-batch.
    len: usize,
    /// Samples in the last mini-batch so far.
    open: usize,
    sum: Vec<Vec<f64>>,
    n: Vec<Vec<u64>>,
}

impl Batches {
    pub(crate) fn new(bins: usize) -> Batches {
        Batches {
            bins,
            len: 1,
            open: 0,
            sum: Vec::new(),
            n: Vec::new(),
        }
    }

    /// A new sample begins: it goes into the last mini-batch, or a new one
    /// when that is full (merging pairs first when there are [`MINI`]).
    pub(crate) fn begin(&mut self) {
        if self.sum.is_empty() || self.open == self.len {
            if self.sum.len() == MINI {
                merge_pairs(&mut self.sum);
                merge_pairs(&mut self.n);
                self.len *= 2;
            }
            self.sum.push(vec![0.0; self.bins]);
            self.n.push(vec![0; self.bins]);
            self.open = 0;
        }
        self.open += 1;
    }

    /// Add a value to bin `b` of the current sample.
    pub(crate) fn add(&mut self, b: usize, v: f64) {
        if let (Some(s), Some(n)) = (self.sum.last_mut(), self.n.last_mut()) {
            s[b] += v;
            n[b] += 1;
        }
    }

    /// The 95% half-interval of each bin's mean from five batches of
    /// consecutive full mini-batches (Student t over the batches with
    /// values in the bin; NaN with fewer than two of them, or fewer than
    /// five full mini-batches).
    pub(crate) fn ci95(&self) -> Vec<f64> {
        let full = if self.open == self.len {
            self.sum.len()
        } else {
            self.sum.len().saturating_sub(1)
        };
        let per = full / BATCHES;
        (0..self.bins)
            .map(|b| {
                if per == 0 {
                    return f64::NAN;
                }
                let means: Vec<f64> = (0..BATCHES)
                    .filter_map(|k| {
                        let r = k * per..(k + 1) * per;
                        let (s, n) = r.fold((0.0, 0u64), |(s, n), j| (s + self.sum[j][b], n + self.n[j][b]));
                        (n > 0).then(|| s / n as f64)
                    })
                    .collect();
                let m = means.len();
                if m < 2 {
                    return f64::NAN;
                }
                let mean = means.iter().sum::<f64>() / m as f64;
                let sd = (means.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (m - 1) as f64).sqrt();
                // t(0.975) for 1..=4 degrees of freedom.
                const T: [f64; 4] = [12.706, 4.303, 3.182, 2.776];
                T[m - 2] * sd / (m as f64).sqrt()
            })
            .collect()
    }
}

/// A quantity conditioned on αp/⟨αp⟩ (bins) over all evaluations and by
/// the sign of ∇·ũ (< 0: compressing; ≥ 0: expanding): per bin its sums,
/// counts and mini-batches.
#[derive(Serialize, Deserialize, Debug, Clone)]
pub(crate) struct Conditioned {
    sum: [Vec<f64>; 3],
    n: [Vec<u64>; 3],
    b: [Batches; 3],
}

impl Conditioned {
    pub(crate) fn new(bins: usize) -> Conditioned {
        Conditioned {
            sum: std::array::from_fn(|_| vec![0.0; bins]),
            n: std::array::from_fn(|_| vec![0; bins]),
            b: std::array::from_fn(|_| Batches::new(bins)),
        }
    }

    /// A new sample begins.
    pub(crate) fn begin(&mut self) {
        for b in &mut self.b {
            b.begin();
        }
    }

    /// `v` into bin `bin`, all and on the side of the divergence `div`.
    pub(crate) fn add(&mut self, bin: usize, div: f64, v: f64) {
        let side = if div < 0.0 { 1 } else { 2 };
        for k in [0, side] {
            self.sum[k][bin] += v;
            self.n[k][bin] += 1;
            self.b[k].add(bin, v);
        }
    }

    /// Per bin: the means (all, compressing, expanding), the count of all,
    /// then the three means' 95% batch-means half-intervals.
    pub(crate) fn rows(&self) -> Vec<[f64; 7]> {
        let ci = self.b.each_ref().map(|b| b.ci95());
        let mean = |k: usize, b: usize| {
            if self.n[k][b] > 0 {
                self.sum[k][b] / self.n[k][b] as f64
            } else {
                f64::NAN
            }
        };
        (0..self.sum[0].len())
            .map(|b| {
                [
                    mean(0, b),
                    mean(1, b),
                    mean(2, b),
                    self.n[0][b] as f64,
                    ci[0][b],
                    ci[1][b],
                    ci[2][b],
                ]
            })
            .collect()
    }

    /// Counts and sums over all bins: all, compressing, expanding.
    #[cfg(test)]
    pub(crate) fn totals(&self) -> ([u64; 3], [f64; 3]) {
        (
            self.n.each_ref().map(|n| n.iter().sum()),
            self.sum.each_ref().map(|s| s.iter().sum()),
        )
    }

    /// The number of bins.
    pub(crate) fn bins(&self) -> usize {
        self.sum[0].len()
    }
}

/// A table of conditioned quantities side by side: per bin its centre
/// (bins of width `max / bins`), then each quantity's [`Conditioned::rows`].
pub(crate) fn conditioned_table(max: f64, parts: &[&Conditioned]) -> Vec<f64> {
    let bins = parts.first().map_or(0, |c| c.bins());
    let rows: Vec<Vec<[f64; 7]>> = parts.iter().map(|c| c.rows()).collect();
    let mut v = Vec::new();
    for b in 0..bins {
        v.push((b as f64 + 0.5) * max / bins as f64);
        for r in &rows {
            v.extend(r[b]);
        }
    }
    v
}

/// The column names of [`conditioned_table`] for quantities named `names`
/// (after `alpha_over_mean`): NAME, NAME_compressing, NAME_expanding,
/// `count`_SUFFIX and the three intervals NAME…_ci95.
pub(crate) fn conditioned_columns(names: &[(&str, &str)]) -> Vec<String> {
    let mut c = vec!["alpha_over_mean".to_string()];
    for (name, count) in names {
        c.extend([
            name.to_string(),
            format!("{name}_compressing"),
            format!("{name}_expanding"),
            count.to_string(),
            format!("{name}_ci95"),
            format!("{name}_compressing_ci95"),
            format!("{name}_expanding_ci95"),
        ]);
    }
    c
}

/// Neighbouring mini-batches summed pairwise ([`MINI`] is even).
fn merge_pairs<T: Copy + std::ops::Add<Output = T>>(v: &mut Vec<Vec<T>>) {
    *v = v
        .chunks(2)
        .map(|p| p[0].iter().zip(&p[1]).map(|(a, b)| *a + *b).collect())
        .collect();
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn intervals_are_those_of_five_batch_means_and_memory_stays_bounded() {
        // 1000 samples, bin 0 one value each: the samples' index mod 7;
        // bin 1 never filled. Five batches of 200 consecutive samples (the
        // mini-batches merge to 32 each: 31 full, 6 per batch).
        let mut b = Batches::new(2);
        for s in 0..1000 {
            b.begin();
            b.add(0, (s % 7) as f64);
        }
        assert!(
            b.sum.len() <= MINI && b.len == 32,
            "{} mini-batches of {}",
            b.sum.len(),
            b.len
        );
        let ci = b.ci95();
        // Independently: the same five batches of 6 × 32 samples.
        let means: Vec<f64> = (0..5)
            .map(|k| (k * 192..(k + 1) * 192).map(|s| (s % 7) as f64).sum::<f64>() / 192.0)
            .collect();
        let mean = means.iter().sum::<f64>() / 5.0;
        let sd = (means.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / 4.0).sqrt();
        let want = 2.776 * sd / 5f64.sqrt();
        assert!((ci[0] - want).abs() < 1e-12, "{} vs {want}", ci[0]);
        assert!(ci[1].is_nan());
        // A constant has no spread; too few samples, no interval.
        let mut c = Batches::new(1);
        for _ in 0..100 {
            c.begin();
            c.add(0, 2.5);
        }
        assert_eq!(c.ci95()[0], 0.0);
        let mut d = Batches::new(1);
        for _ in 0..4 {
            d.begin();
            d.add(0, 1.0);
        }
        assert!(d.ci95()[0].is_nan());
    }
}
