//! Exact sums of doubles, rounded once: the same bits in any order, on any
//! number of threads and ranks.
//!
//! [`ExactSum`] keeps the running sum exactly, as a short list of
//! non-overlapping doubles whose sum is the exact sum of everything added
//! (Shewchuk's partials, as Python's `math.fsum` keeps them); [`ExactSum::sum`]
//! rounds that exact value to the nearest double (ties to even). Two
//! accumulators merge exactly ([`ExactSum::merge`]), so a sum split over
//! threads or ranks and merged in any order is the same double, and equal
//! to the exactly rounded sum itself. The monitors use it: a monitor row of
//! a distributed run is then reduced over the ranks' partials instead of
//! gathered. (The crates that sum exactly, `accurate` and `xsum`, keep
//! their state private: it cannot be sent to another rank.)

/// An exact running sum (see the module's notes).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ExactSum {
    /// Non-overlapping, increasing in magnitude; their exact sum is the
    /// sum of every finite value added.
    partials: Vec<f64>,
    /// The non-finite values added (inf, NaN), summed as doubles: the
    /// result when any was added.
    special: f64,
    /// Whether a non-finite value (or an overflow) was added.
    has_special: bool,
}

impl ExactSum {
    /// An empty sum.
    pub fn new() -> ExactSum {
        ExactSum::default()
    }

    /// Add `x` exactly.
    pub fn add(&mut self, x: f64) {
        if !x.is_finite() {
            self.special += x;
            self.has_special = true;
            return;
        }
        let mut x = x;
        let mut i = 0;
        for k in 0..self.partials.len() {
            let mut y = self.partials[k];
            if x.abs() < y.abs() {
                std::mem::swap(&mut x, &mut y);
            }
            let hi = x + y;
            if !hi.is_finite() {
                // Beyond the largest double: the sum overflows.
                self.special += hi;
                self.has_special = true;
                return;
            }
            let lo = y - (hi - x);
            if lo != 0.0 {
                self.partials[i] = lo;
                i += 1;
            }
            x = hi;
        }
        self.partials.truncate(i);
        self.partials.push(x);
    }

    /// Add every value of `other`'s sum exactly.
    pub fn merge(&mut self, other: &ExactSum) {
        for &p in &other.partials {
            self.add(p);
        }
        if other.has_special {
            self.special += other.special;
            self.has_special = true;
        }
    }

    /// The exact sum rounded to the nearest double (ties to even); with a
    /// non-finite value added, their sum (inf or NaN).
    pub fn sum(&self) -> f64 {
        if self.has_special {
            return self.special;
        }
        let p = &self.partials;
        let Some(mut n) = p.len().checked_sub(1) else {
            return 0.0;
        };
        let mut hi = p[n];
        let mut lo = 0.0;
        while n > 0 {
            let x = hi;
            n -= 1;
            let y = p[n];
            hi = x + y;
            let yr = hi - x;
            lo = y - yr;
            if lo != 0.0 {
                break;
            }
        }
        // A tie broken the wrong way by the last addition, when the
        // partials below push the exact value past the half-way point.
        if n > 0 && ((lo < 0.0 && p[n - 1] < 0.0) || (lo > 0.0 && p[n - 1] > 0.0)) {
            let y = lo * 2.0;
            let x = hi + y;
            if y == x - hi {
                hi = x;
            }
        }
        hi
    }

    /// The accumulator as words (to send to another rank): the special
    /// sum's bits and flag, then the partials' bits.
    pub fn to_words(&self) -> Vec<u64> {
        let mut w = vec![
            self.special.to_bits(),
            u64::from(self.has_special),
            self.partials.len() as u64,
        ];
        w.extend(self.partials.iter().map(|p| p.to_bits()));
        w
    }

    /// Read one accumulator off the front of `words` (as [`ExactSum::to_words`]
    /// writes it); the rest of `words` after it.
    pub fn from_words(words: &[u64]) -> Option<(ExactSum, &[u64])> {
        let [special, flag, n, rest @ ..] = words else {
            return None;
        };
        let n = *n as usize;
        let parts = rest.get(..n)?;
        let s = ExactSum {
            partials: parts.iter().map(|&b| f64::from_bits(b)).collect(),
            special: f64::from_bits(*special),
            has_special: *flag != 0,
        };
        Some((s, &rest[n..]))
    }
}

/// The exact sum of `v` rounded once, on the pool's threads in chunks of
/// `chunk` values merged exactly: the same bits on any number of threads.
pub fn exact_sum_by(n: usize, chunk: usize, f: impl Fn(usize) -> f64 + Sync) -> ExactSum {
    use rayon::prelude::*;
    let chunk = chunk.max(1);
    (0..n.div_ceil(chunk))
        .into_par_iter()
        .map(|k| {
            let mut s = ExactSum::new();
            for i in k * chunk..((k + 1) * chunk).min(n) {
                s.add(f(i));
            }
            s
        })
        .reduce(ExactSum::new, |mut a, b| {
            a.merge(&b);
            a
        })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn sum(v: &[f64]) -> f64 {
        let mut s = ExactSum::new();
        v.iter().for_each(|&x| s.add(x));
        s.sum()
    }

    /// The exact sum of values that are integers times 2^-60 within
    /// ±2^60, as an i128 (exactly representable): the independent
    /// reference.
    fn fixed(v: &[f64]) -> i128 {
        v.iter().map(|x| (x * 2f64.powi(60)) as i128).sum()
    }

    #[test]
    fn cancellation_and_ties_are_exact() {
        assert_eq!(sum(&[1e100, 1.0, -1e100]), 1.0);
        assert_eq!(sum(&[0.1; 10]), 1.0);
        // 1 + 2^-53 is a tie between 1 and 1 + 2^-52 (to even: 1); a tiny
        // positive value beyond it rounds up.
        let e = 2f64.powi(-53);
        assert_eq!(sum(&[1.0, e]), 1.0);
        assert_eq!(sum(&[1.0, e, 1e-300]), 1.0 + 2.0 * e);
        assert_eq!(sum(&[1.0, e, -1e-300]), 1.0);
        assert_eq!(sum(&[]), 0.0);
        assert!(sum(&[1.0, f64::NAN]).is_nan());
        assert_eq!(sum(&[1.0, f64::INFINITY]), f64::INFINITY);
        assert!(sum(&[f64::INFINITY, f64::NEG_INFINITY]).is_nan());
        assert_eq!(sum(&[f64::MAX, f64::MAX]), f64::INFINITY);
    }

    #[test]
    fn any_order_and_any_split_give_the_exactly_rounded_sum() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(3);
        for trial in 0..20 {
            // Values k 2^-60 with |k| < 2^100 / 2^(trial): sums exact in i128.
            let scale = 2f64.powi(30 - trial);
            let mut v: Vec<f64> = (0..5000)
                .map(|_| {
                    let x: f64 = rng.random_range(-1.0..1.0) * scale;
                    (x * 2f64.powi(60)).round() / 2f64.powi(60)
                })
                .collect();
            let want = fixed(&v);
            let s = sum(&v);
            // The exact integer sum rounded to the nearest double (an
            // integer's `as f64` rounds to nearest, ties to even; the
            // power of two scales exactly).
            assert_eq!(s.to_bits(), (want as f64 / 2f64.powi(60)).to_bits(), "trial {trial}");
            // Reversed, shuffled, split in parts merged in another order.
            v.reverse();
            assert_eq!(sum(&v).to_bits(), s.to_bits());
            for i in (1..v.len()).rev() {
                v.swap(i, rng.random_range(0..=i));
            }
            assert_eq!(sum(&v).to_bits(), s.to_bits());
            let parts: Vec<ExactSum> = v
                .chunks(377)
                .map(|c| {
                    let mut a = ExactSum::new();
                    c.iter().for_each(|&x| a.add(x));
                    a
                })
                .collect();
            let mut m = ExactSum::new();
            for p in parts.iter().rev() {
                let words = p.to_words();
                let (back, rest) = ExactSum::from_words(&words).unwrap();
                assert!(rest.is_empty());
                m.merge(&back);
            }
            assert_eq!(m.sum().to_bits(), s.to_bits());
            let by = exact_sum_by(v.len(), 100, |i| v[i]);
            assert_eq!(by.sum().to_bits(), s.to_bits());
        }
    }
}
