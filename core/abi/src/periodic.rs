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
/// for the hot loops of contact search and pair statistics.
#[inline]
pub fn min_image(dx: f64, l: f64) -> f64 {
    if dx > 0.5 * l {
        dx - l
    } else if dx < -0.5 * l {
        dx + l
    } else {
        dx
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
