//! Trilinear interpolation of mesh fields to particle positions,
//! staggered-aware: component `c` of a staggered field lives on the faces
//! normal to `c` (shift 0 along `c`, ½ along the others); cell-centred
//! fields have shift ½ everywhere. Periodic in every direction.

use rayon::prelude::*;

use mesoflow_abi::MeshV1;

use crate::particles::CHUNK;

/// Where a field's samples sit in a cell, per direction (0 = lower face,
/// 0.5 = centre).
#[derive(Clone, Copy, Debug)]
pub struct Stagger(pub [f64; 3]);

impl Stagger {
    /// The faces normal to direction `c` (MAC component `c`).
    pub fn face(c: usize) -> Stagger {
        let mut s = [0.5; 3];
        s[c] = 0.0;
        Stagger(s)
    }

    /// Cell centres.
    pub fn centre() -> Stagger {
        Stagger([0.5; 3])
    }
}

/// Interpolate `field` (on `mesh`, sampled at `stagger`) at the points
/// `(x, y, z)` into `out`, scaled by `scale`.
pub fn interpolate(mesh: &MeshV1, field: &[f64], stagger: Stagger, pos: [&[f64]; 3], out: &mut [f64], scale: f64) {
    out.par_chunks_mut(CHUNK).enumerate().for_each(|(k, chunk)| {
        let base = k * CHUNK;
        for (m, o) in chunk.iter_mut().enumerate() {
            let st = Stencil::at(mesh, stagger, pos, base + m);
            *o = scale * st.apply(mesh, field);
        }
    });
}

/// ⌊s⌋, the same value as `f64::floor` (signed zeros, integers, NaN and
/// infinities included) without its library call on CPUs the baseline
/// build cannot assume SSE4.1 of: by truncation for |s| < 2⁵², where every
/// f64 of that size is exactly an i64.
#[inline(always)]
pub fn floor(s: f64) -> f64 {
    if s.abs() < 4_503_599_627_370_496.0 {
        let t = s as i64 as f64;
        if t == s {
            s
        } else if t > s {
            t - 1.0
        } else {
            t
        }
    } else {
        // Already an integer, an infinity or NaN.
        s.floor()
    }
}

/// The periodic index of sample `f` (an integer-valued float) on `n`
/// samples: a comparison for the indices of points in the box (−1 to n),
/// the integer remainder, a division, only for points outside it.
#[inline]
pub fn periodic_index(f: f64, n: usize) -> usize {
    let i = f as i64;
    let n = n as i64;
    if i >= 0 && i < n {
        i as usize
    } else if i == -1 {
        (n - 1) as usize
    } else {
        i.rem_euclid(n) as usize
    }
}

/// The trilinear stencil of one point: lower and upper sample indices
/// (periodic) and the weights of the upper ones.
struct Stencil {
    lo: [usize; 3],
    hi: [usize; 3],
    w: [f64; 3],
}

impl Stencil {
    #[inline]
    fn at(mesh: &MeshV1, stagger: Stagger, pos: [&[f64]; 3], i: usize) -> Stencil {
        let n = mesh.cells;
        let mut st = Stencil {
            lo: [0; 3],
            hi: [0; 3],
            w: [0.0; 3],
        };
        for c in 0..3 {
            let s = (pos[c][i] - mesh.origin[c]) / mesh.spacing[c] - stagger.0[c];
            let f = floor(s);
            st.w[c] = s - f;
            let i0 = periodic_index(f, n[c]);
            st.lo[c] = i0;
            st.hi[c] = if i0 + 1 == n[c] { 0 } else { i0 + 1 };
        }
        st
    }

    /// The linear indices of the 8 samples, in the order [`Stencil::apply`]
    /// reads them.
    #[inline]
    fn offsets(&self, mesh: &MeshV1) -> [usize; 8] {
        let n = mesh.cells;
        let (lo, hi) = (self.lo, self.hi);
        let at = |a: usize, b: usize, c: usize| a + n[0] * (b + n[1] * c);
        [
            at(lo[0], lo[1], lo[2]),
            at(hi[0], lo[1], lo[2]),
            at(lo[0], hi[1], lo[2]),
            at(hi[0], hi[1], lo[2]),
            at(lo[0], lo[1], hi[2]),
            at(hi[0], lo[1], hi[2]),
            at(lo[0], hi[1], hi[2]),
            at(hi[0], hi[1], hi[2]),
        ]
    }

    #[inline]
    fn apply(&self, mesh: &MeshV1, field: &[f64]) -> f64 {
        self.apply_at(&self.offsets(mesh), field)
    }

    /// The trilinear sum at the samples `o` (from [`Stencil::offsets`]).
    #[inline]
    fn apply_at(&self, o: &[usize; 8], field: &[f64]) -> f64 {
        let f = |k: usize| field[o[k]];
        let [wx, wy, wz] = self.w;
        (1.0 - wz) * ((1.0 - wy) * ((1.0 - wx) * f(0) + wx * f(1)) + wy * ((1.0 - wx) * f(2) + wx * f(3)))
            + wz * ((1.0 - wy) * ((1.0 - wx) * f(4) + wx * f(5)) + wy * ((1.0 - wx) * f(6) + wx * f(7)))
    }
}

/// One velocity component and the particle-stress terms on the same faces
/// in one pass (one stencil per particle): `uf = interp(vel)` and
/// `stress = base + Σ scale_f · interp(f)` over `terms` in order (empty
/// fields skipped) — the same sums, in the same order, as separate
/// [`interpolate`] calls.
#[allow(clippy::too_many_arguments)]
pub fn interpolate_velocity_and_stress(
    mesh: &MeshV1,
    stagger: Stagger,
    pos: [&[f64]; 3],
    vel: &[f64],
    uf: &mut [f64],
    base: f64,
    terms: [(&[f64], f64); 2],
    stress: &mut [f64],
) {
    uf.par_chunks_mut(CHUNK)
        .zip(stress.par_chunks_mut(CHUNK))
        .enumerate()
        .for_each(|(k, (u, s))| {
            let b = k * CHUNK;
            for m in 0..u.len() {
                let st = Stencil::at(mesh, stagger, pos, b + m);
                let o = st.offsets(mesh);
                if !vel.is_empty() {
                    u[m] = st.apply_at(&o, vel);
                }
                let mut v = base;
                for (f, scale) in terms {
                    if !f.is_empty() {
                        v += scale * st.apply_at(&o, f);
                    }
                }
                s[m] = v;
            }
        });
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Trilinear interpolation reproduces any field linear in each
    /// coordinate between samples exactly; check with a periodic-safe
    /// sample away from the wrap.
    #[test]
    fn floor_is_f64_floor() {
        let mut v = vec![
            0.0,
            -0.0,
            0.5,
            -0.5,
            1.0,
            -1.0,
            2.999_999_999,
            -2.000_000_001,
            4.5e15,
            -4.5e15,
        ];
        v.extend([
            4_503_599_627_370_495.5,
            -4_503_599_627_370_495.5,
            1e300,
            -1e300,
            f64::INFINITY,
            f64::NEG_INFINITY,
        ]);
        v.extend((0..2000).map(|k| (k as f64 * 0.37 - 370.0) * 1.000_000_1));
        v.extend([f64::MIN_POSITIVE, -f64::MIN_POSITIVE, 1e-320, -1e-320]);
        for s in v {
            assert_eq!(floor(s).to_bits(), s.floor().to_bits(), "{s}");
        }
        assert!(floor(f64::NAN).is_nan());
    }

    #[test]
    fn exact_for_linear_fields_on_faces_and_centres() {
        let mesh = MeshV1 {
            cells: [8, 6, 4],
            spacing: [0.5, 1.0, 2.0],
            origin: [1.0, -2.0, 0.0],
        };
        let f = |x: f64, y: f64, z: f64| 2.0 * x - 3.0 * y + 0.5 * z + 1.0;
        for (st, name) in [
            (Stagger::face(0), "u"),
            (Stagger::face(1), "v"),
            (Stagger::centre(), "c"),
        ] {
            let mut field = vec![0.0; 8 * 6 * 4];
            for k in 0..4 {
                for j in 0..6 {
                    for i in 0..8 {
                        let p = [i as f64, j as f64, k as f64];
                        let x: Vec<f64> = (0..3)
                            .map(|c| mesh.origin[c] + (p[c] + st.0[c]) * mesh.spacing[c])
                            .collect();
                        field[mesh.index(i, j, k)] = f(x[0], x[1], x[2]);
                    }
                }
            }
            let (px, py, pz) = ([2.3, 3.1], [-0.7, 0.2], [2.2, 4.9]);
            let mut out = vec![0.0; 2];
            interpolate(&mesh, &field, st, [&px, &py, &pz], &mut out, 1.0);
            for m in 0..2 {
                let want = f(px[m], py[m], pz[m]);
                assert!((out[m] - want).abs() < 1e-12, "{name}: {} vs {want}", out[m]);
            }
        }
    }

    #[test]
    fn periodic_wrap_between_last_and_first_sample() {
        let mesh = MeshV1 {
            cells: [4, 1, 1],
            spacing: [1.0; 3],
            origin: [0.0; 3],
        };
        let field = vec![0.0, 1.0, 2.0, 3.0];
        let mut out = vec![0.0; 2];
        // Centres at 0.5..3.5: x = 3.75 lies a quarter of the way from the
        // last sample (3, at 3.5) to the first (0, at 4.5 ≡ 0.5); x = 0.25
        // three quarters of the way from the last (at −0.5) to the first.
        interpolate(
            &mesh,
            &field,
            Stagger::centre(),
            [&[3.75, 0.25], &[0.5, 0.5], &[0.5, 0.5]],
            &mut out,
            1.0,
        );
        assert!((out[0] - 2.25).abs() < 1e-15, "{}", out[0]);
        assert!((out[1] - 0.75).abs() < 1e-15, "{}", out[1]);
    }
}
