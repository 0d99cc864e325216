//! The periodic box's geometry, once for the runtime and every plugin: a
//! position put back into the box, the minimum image of a separation.
//! Plain Rust on each side of the boundary (nothing here crosses it).

/// A position put back into [o, o + l) (it may be any number of periods
/// away; one comparison when it is already inside).
#[inline]
pub fn wrap(x: f64, o: f64, l: f64) -> f64 {
    if x >= o && x < o + l {
        return x;
    }
    let mut r = o + (x - o).rem_euclid(l);
    // rem_euclid can round up to exactly l.
    if r >= o + l {
        r -= l;
    }
    r
}

/// The minimum periodic image of a separation `dx` along a side of length
/// `l`, for |dx| < l (positions in the box): no division or rounding call,
/// for the hot loops of contact search and pair statistics. dx − l, dx + l
/// or dx, written as two selects rather than branches, so that a loop of
/// them can run several lanes at a time (the adaptive filter's gather);
/// dx − l > −l/2 rounds to no less than −l/2, so the second select never
/// undoes the first.
#[inline]
pub fn min_image(dx: f64, l: f64) -> f64 {
    let h = 0.5 * l;
    let a = if dx > h { dx - l } else { dx };
    if a < -h {
        a + l
    } else {
        a
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// min_image as it was first written, with branches: the select form
    /// has its bits at the half-period, next to it, at zero of either sign
    /// and across the range.
    #[test]
    fn min_image_as_selects_has_the_branches_bits() {
        fn branches(dx: f64, l: f64) -> f64 {
            if dx > 0.5 * l {
                dx - l
            } else if dx < -0.5 * l {
                dx + l
            } else {
                dx
            }
        }
        for l in [1.0f64, 4.0, 0.3, 55.6] {
            let h = 0.5 * l;
            let mut cases = vec![0.0, -0.0, h, -h, l, -l, 0.99 * l, -0.99 * l];
            for v in [h, -h, l, -l] {
                cases.push(f64::from_bits(v.to_bits() + 1));
                cases.push(f64::from_bits(v.to_bits() - 1));
            }
            cases.extend((1..20_000).map(|i| (i as f64 / 10_000.0 - 1.0) * l * 0.999_999));
            for dx in cases {
                assert_eq!(
                    min_image(dx, l).to_bits(),
                    branches(dx, l).to_bits(),
                    "dx {dx:e}, l {l}"
                );
            }
        }
    }

    #[test]
    fn wrap_and_min_image_stay_in_their_ranges() {
        let (o, l) = (-1.0, 3.0);
        for x in [-1.0, 1.999_999, 2.0, -1.0 - 1e-17, 17.3, -40.25] {
            let w = wrap(x, o, l);
            assert!(w >= o && w < o + l, "{x} -> {w}");
            let k = ((x - w) / l).round();
            assert!((x - w - k * l).abs() < 1e-12, "{x} -> {w}");
        }
        for dx in [-2.9, -1.6, -1.5, 0.0, 1.4, 1.6, 2.9] {
            let m = min_image(dx, l);
            assert!(
                m.abs() <= 0.5 * l && ((dx - m) / l - ((dx - m) / l).round()).abs() < 1e-12,
                "{dx} -> {m}"
            );
        }
    }
}
