//! Exact sums of doubles, rounded once: the same bits in any order, on any
//! number of threads and ranks.
//!
//! [`ExactSum`] holds the running sum exactly, as one fixed-point number
//! wide enough for every double (2^-1074 to 2^1024), in 32-bit digits
//! kept in 64-bit words (a superaccumulator, after Neal, "Fast exact
//! summation using small and large superaccumulators", 2015): a double
//! adds its 53-bit significand into the two or three digits it covers,
//! with no rounding; carries are settled only now and then.
//! [`ExactSum::sum`] rounds the exact value once to the nearest double
//! (ties to even). Two accumulators add exactly ([`ExactSum::merge`]), so
//! a sum split over threads or ranks and merged in any order is the same
//! double, and equal to the exactly rounded sum itself. The monitors use
//! it: a monitor row of a distributed run is reduced over the ranks'
//! accumulators instead of gathered. (The crates that sum exactly,
//! `accurate` and `xsum`, keep their state private: it cannot be sent to
//! another rank.)

/// Digits of 32 bits from 2^-1074 up past 2^1024 (2098 bits and carries).
const DIGITS: usize = 67;
/// Adds between two settlings of the carries: each add puts less than
/// 2^32 into a digit, so the 64-bit words cannot overflow.
const SETTLE_EVERY: u32 = 1 << 30;

/// An exact running sum (see the module's notes).
#[derive(Clone, Debug, PartialEq)]
pub struct ExactSum {
    /// Digit k weighs 2^(32 k - 1074); signed, carries unsettled.
    digits: [i64; DIGITS],
    /// Adds since the carries were settled.
    adds: u32,
    /// The non-finite values added (inf, NaN), summed as doubles: the
    /// result when any was added.
    special: f64,
    /// Whether a non-finite value was added.
    has_special: bool,
}

impl Default for ExactSum {
    fn default() -> ExactSum {
        ExactSum {
            digits: [0; DIGITS],
            adds: 0,
            special: 0.0,
            has_special: false,
        }
    }
}

impl ExactSum {
    /// An empty sum.
    pub fn new() -> ExactSum {
        ExactSum::default()
    }

    /// Add `x` exactly.
    #[inline]
    pub fn add(&mut self, x: f64) {
        let bits = x.to_bits();
        let e = ((bits >> 52) & 0x7ff) as usize;
        if e == 0x7ff {
            self.special += x;
            self.has_special = true;
            return;
        }
        let frac = bits & ((1 << 52) - 1);
        // x = m 2^(p - 1074), p ≥ 0 (subnormals: p = 0, no hidden bit).
        let (m, p) = match e {
            0 => (frac, 0),
            _ => (frac | (1 << 52), e - 1),
        };
        if m == 0 {
            return;
        }
        let (k, shift) = (p / 32, p % 32);
        let wide = (m as u128) << shift;
        let d = [wide as u32, (wide >> 32) as u32, (wide >> 64) as u32];
        if bits >> 63 == 0 {
            for (j, v) in d.iter().enumerate() {
                self.digits[k + j] += *v as i64;
            }
        } else {
            for (j, v) in d.iter().enumerate() {
                self.digits[k + j] -= *v as i64;
            }
        }
        self.adds += 1;
        if self.adds >= SETTLE_EVERY {
            self.settle();
        }
    }

    /// Settle the carries: every digit in 0..2^32 but the top one, which
    /// holds the sign (the number in two's complement).
    fn settle(&mut self) {
        let mut carry = 0i64;
        for k in 0..DIGITS - 1 {
            let v = self.digits[k] + carry;
            self.digits[k] = v & 0xffff_ffff;
            carry = v >> 32;
        }
        self.digits[DIGITS - 1] += carry;
        self.adds = 0;
    }

    /// Add `other`'s sum exactly.
    pub fn merge(&mut self, other: &ExactSum) {
        let mut o = other.clone();
        o.settle();
        self.settle();
        for (a, b) in self.digits.iter_mut().zip(o.digits) {
            *a += b;
        }
        self.adds = 2;
        if other.has_special {
            self.special += other.special;
            self.has_special = true;
        }
    }

    /// The exact sum rounded to the nearest double (ties to even); with a
    /// non-finite value added, their sum (inf or NaN). A sum beyond the
    /// largest double is infinite; one below the normal range (2^-1022)
    /// may be rounded twice.
    pub fn sum(&self) -> f64 {
        if self.has_special {
            return self.special;
        }
        let mut s = self.clone();
        s.settle();
        let negative = s.digits[DIGITS - 1] < 0;
        if negative {
            // The magnitude: every digit negated, the carries settled again.
            for d in s.digits.iter_mut() {
                *d = -*d;
            }
            s.settle();
        }
        let Some(top) = s.digits.iter().rposition(|&d| d != 0) else {
            return 0.0;
        };
        // The top three digits (at least 65 significant bits) and a sticky
        // bit for anything below: rounding these to 53 bits is rounding
        // the exact value.
        let lo = top.saturating_sub(2);
        let mut v: u128 = 0;
        for k in (lo..=top).rev() {
            v = (v << 32) | s.digits[k] as u128;
        }
        let below = s.digits[..lo].iter().any(|&d| d != 0);
        let scale = 32 * lo as i32 - 1074;
        let r = match top < 2 {
            // Every digit is in v: exact.
            true => ldexp(v as f64, scale),
            // The sticky bit below v's last: never a tie, on the side of
            // the exact value.
            false => ldexp(((v << 1) | u128::from(below)) as f64, scale - 1),
        };
        if negative {
            -r
        } else {
            r
        }
    }

    /// The accumulator as words (to send to another rank): the special
    /// sum's bits and flag, then the settled digits.
    pub fn to_words(&self) -> Vec<u64> {
        let mut s = self.clone();
        s.settle();
        let mut w = vec![self.special.to_bits(), u64::from(self.has_special)];
        w.extend(s.digits.iter().map(|&d| d as u64));
        w
    }

    /// Read one accumulator off the front of `words` (as [`ExactSum::to_words`]
    /// writes it); the rest of `words` after it.
    pub fn from_words(words: &[u64]) -> Option<(ExactSum, &[u64])> {
        let [special, flag, rest @ ..] = words else {
            return None;
        };
        let digits = rest.get(..DIGITS)?;
        let mut s = ExactSum {
            special: f64::from_bits(*special),
            has_special: *flag != 0,
            ..ExactSum::default()
        };
        for (a, &b) in s.digits.iter_mut().zip(digits) {
            *a = b as i64;
        }
        s.adds = 1;
        Some((s, &rest[DIGITS..]))
    }
}

/// x 2^e, by exact powers of two (rounded once if the result is below the
/// normal range or beyond the largest double).
fn ldexp(mut x: f64, mut e: i32) -> f64 {
    let pow2 = |k: i32| f64::from_bits(((k + 1023) as u64) << 52);
    while e > 1000 {
        x *= pow2(1000);
        e -= 1000;
    }
    while e < -1000 {
        x *= pow2(-1000);
        e += 1000;
    }
    x * pow2(e)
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
        assert_eq!(sum(&[-1e100, -1.0, 1e100]), -1.0);
        assert_eq!(sum(&[2f64.powi(300), 1.5, -2f64.powi(300), 2f64.powi(-300)]), 1.5);
        assert_eq!(sum(&[-2f64.powi(-300), 2f64.powi(-301), 2f64.powi(-301)]), 0.0);
        assert_eq!(sum(&[5e-324, 5e-324]), 1e-323);
        assert_eq!(sum(&[-0.5, -0.25]), -0.75);
        assert_eq!(sum(&[f64::MAX, -f64::MAX, 1.0]), 1.0);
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
