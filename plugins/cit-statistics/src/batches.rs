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

/// Rows of [`conditioned`] (5 values per bin) with the three series' 95%
/// batch-means half-intervals appended to each.
pub(crate) fn with_intervals(rows: Vec<f64>, b: &[Batches; 3]) -> Vec<f64> {
    let ci = b.each_ref().map(|b| b.ci95());
    rows.chunks(5)
        .enumerate()
        .flat_map(|(k, r)| r.iter().copied().chain([ci[0][k], ci[1][k], ci[2][k]]))
        .collect()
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
