//! Periodic 3-D real FFTs on mesoflow's mesh layout (`i` fastest), for the
//! default plugins. Not a plugin itself.
//!
//! The transform is a real-to-complex FFT along x (`realfft`), then
//! complex FFTs along y and z (`rustfft`), batched a plane at a time.
//! Spectral layout: `ix + nxh (iy + ny iz)` with `nxh = nx/2 + 1`. The
//! inverse is unnormalised (scale by 1/(nx ny nz)).
//!
//! Parallelism is the caller's: every pass takes a [`Par`], a parallel-for
//! over task indices (a plugin passes the runtime's `HostV2::par_for`), and
//! each task writes a disjoint part of the output.

use std::marker::PhantomData;
use std::sync::Arc;

pub use realfft::num_complex::Complex64;
use realfft::{ComplexToReal, RealFftPlanner, RealToComplex};
use rustfft::{Fft, FftPlanner};

/// A parallel-for: run the closure for every index in `0..n`.
pub type Par<'a> = &'a (dyn Fn(usize, &(dyn Fn(usize) + Sync)) + Sync);

/// Run the tasks one after the other.
pub fn serial(n: usize, f: &(dyn Fn(usize) + Sync)) {
    for i in 0..n {
        f(i);
    }
}

/// A mutable slice shared by parallel tasks that write disjoint parts.
pub struct Shared<'a, T> {
    ptr: *mut T,
    len: usize,
    _life: PhantomData<&'a mut [T]>,
}

// SAFETY: tasks write disjoint ranges (the caller's contract in `slice`).
unsafe impl<T: Send> Sync for Shared<'_, T> {}
unsafe impl<T: Send> Send for Shared<'_, T> {}

impl<'a, T> Shared<'a, T> {
    /// Share `s` among tasks.
    pub fn new(s: &'a mut [T]) -> Self {
        Shared {
            ptr: s.as_mut_ptr(),
            len: s.len(),
            _life: PhantomData,
        }
    }

    /// The sub-slice `start..start + len`.
    ///
    /// # Safety
    /// No two live sub-slices may overlap.
    #[allow(clippy::mut_from_ref)]
    pub unsafe fn slice(&self, start: usize, len: usize) -> &mut [T] {
        assert!(start + len <= self.len, "Shared::slice out of range");
        unsafe { std::slice::from_raw_parts_mut(self.ptr.add(start), len) }
    }

    /// Element `i`.
    ///
    /// # Safety
    /// No other task may access element `i` meanwhile.
    #[allow(clippy::mut_from_ref)]
    pub unsafe fn at(&self, i: usize) -> &mut T {
        assert!(i < self.len, "Shared::at out of range");
        unsafe { &mut *self.ptr.add(i) }
    }
}

thread_local! {
    /// Each thread's transpose buffer and transform scratch, kept between
    /// passes (every element is written before it is read).
    static BUFFERS: std::cell::RefCell<(Vec<Complex64>, Vec<Complex64>)> = const { std::cell::RefCell::new((Vec::new(), Vec::new())) };
}

/// `f(buf, scratch)` with this thread's buffers of `len` and `scratch`
/// elements (fresh ones if a pass on this thread is already using them).
fn with_buffers<R>(len: usize, scratch: usize, f: impl FnOnce(&mut [Complex64], &mut [Complex64]) -> R) -> R {
    let zero = Complex64::new(0.0, 0.0);
    BUFFERS.with(|b| match b.try_borrow_mut() {
        Ok(mut b) => {
            let (buf, scr) = &mut *b;
            buf.resize(len.max(buf.len()), zero);
            scr.resize(scratch.max(scr.len()), zero);
            f(&mut buf[..len], &mut scr[..scratch])
        }
        Err(_) => f(&mut vec![zero; len], &mut vec![zero; scratch]),
    })
}

/// Coefficients as pairs of `f64` (re, im): the form in which a
/// distributed transform's pencils cross between ranks.
pub fn pairs(c: &[Complex64]) -> &[[f64; 2]] {
    // SAFETY: Complex64 is #[repr(C)] { re: f64, im: f64 }.
    unsafe { std::slice::from_raw_parts(c.as_ptr().cast(), c.len()) }
}

/// [`pairs`], mutable.
pub fn pairs_mut(c: &mut [Complex64]) -> &mut [[f64; 2]] {
    // SAFETY: as `pairs`.
    unsafe { std::slice::from_raw_parts_mut(c.as_mut_ptr().cast(), c.len()) }
}

/// Signed wavenumber index of `i` on a periodic line of `n` points.
pub fn signed(i: usize, n: usize) -> f64 {
    if 2 * i <= n {
        i as f64
    } else {
        i as f64 - n as f64
    }
}

/// Plans of a periodic 3-D real FFT.
pub struct Fft3 {
    /// Points per direction.
    pub n: [usize; 3],
    /// nx/2 + 1.
    pub nxh: usize,
    r2c: Arc<dyn RealToComplex<f64>>,
    c2r: Arc<dyn ComplexToReal<f64>>,
    fy: Arc<dyn Fft<f64>>,
    iy: Arc<dyn Fft<f64>>,
    fz: Arc<dyn Fft<f64>>,
    iz: Arc<dyn Fft<f64>>,
}

impl Fft3 {
    /// Plan transforms of an `n[0] × n[1] × n[2]` periodic array.
    pub fn new(n: [usize; 3]) -> Fft3 {
        let mut rp = RealFftPlanner::<f64>::new();
        let mut cp = FftPlanner::<f64>::new();
        Fft3 {
            n,
            nxh: n[0] / 2 + 1,
            r2c: rp.plan_fft_forward(n[0]),
            c2r: rp.plan_fft_inverse(n[0]),
            fy: cp.plan_fft_forward(n[1]),
            iy: cp.plan_fft_inverse(n[1]),
            fz: cp.plan_fft_forward(n[2]),
            iz: cp.plan_fft_inverse(n[2]),
        }
    }

    /// Length of the spectral array.
    pub fn spectral_len(&self) -> usize {
        self.nxh * self.n[1] * self.n[2]
    }

    /// Forward transform of `input` (overwritten: used as scratch) into `spec`.
    pub fn forward(&self, input: &mut [f64], spec: &mut [Complex64], par: Par<'_>) {
        self.forward_xy(input, spec, par);
        if self.n[2] > 1 {
            self.z_rows(spec, par, |_, buf, scratch| self.fz.process_with_scratch(buf, scratch));
        }
    }

    /// Unnormalised inverse transform of `spec` (overwritten) into `out`.
    pub fn inverse(&self, spec: &mut [Complex64], out: &mut [f64], par: Par<'_>) {
        if self.n[2] > 1 {
            self.z_rows(spec, par, |_, buf, scratch| self.iz.process_with_scratch(buf, scratch));
        }
        self.inverse_yx(spec, out, par);
    }

    /// `out` = the unnormalised inverse transform of `mult` applied to
    /// every coefficient of the forward transform of `input` (overwritten),
    /// `spec` the work array: `mult([ix, iy, iz], c)`. The same operations
    /// as [`Fft3::forward`], the product and [`Fft3::inverse`] (the same
    /// bits) in three passes instead of seven: the z transforms, the
    /// product and the inverse z transforms of a row share one task.
    pub fn convolve<F>(&self, input: &mut [f64], spec: &mut [Complex64], out: &mut [f64], par: Par<'_>, mult: F)
    where
        F: Fn([usize; 3], Complex64) -> Complex64 + Sync,
    {
        let nz = self.n[2];
        self.forward_xy(input, spec, par);
        self.z_rows(spec, par, |j, buf, scratch| {
            // A line of one point is its own transform.
            if nz > 1 {
                self.fz.process_with_scratch(buf, scratch);
            }
            for (i, line) in buf.chunks_exact_mut(nz).enumerate() {
                for (k, v) in line.iter_mut().enumerate() {
                    *v = mult([i, j, k], *v);
                }
            }
            if nz > 1 {
                self.iz.process_with_scratch(buf, scratch);
            }
        });
        self.inverse_yx(spec, out, par);
    }

    /// The real-to-complex transforms along x of contiguous lines: `input`
    /// (overwritten: scratch) holds whole lines of `nx` points, `out` as
    /// many lines of `nxh` coefficients. The kernel of [`Fft3::forward`]'s
    /// first pass, for a distributed transform's x pencils.
    pub fn x_lines(&self, input: &mut [f64], out: &mut [Complex64]) {
        let [nx, _, _] = self.n;
        assert!(
            input.len().is_multiple_of(nx) && out.len() == input.len() / nx * self.nxh,
            "whole x lines"
        );
        let mut scratch = self.r2c.make_scratch_vec();
        for (src, dst) in input.chunks_exact_mut(nx).zip(out.chunks_exact_mut(self.nxh)) {
            // Lengths match the plan: cannot fail.
            let _ = self.r2c.process_with_scratch(src, dst, &mut scratch);
        }
    }

    /// The inverse of [`Fft3::x_lines`] (unnormalised), with the serial
    /// inverse's treatment of the DC and Nyquist coefficients.
    pub fn x_lines_inverse(&self, spec: &mut [Complex64], out: &mut [f64]) {
        let [nx, _, _] = self.n;
        let nxh = self.nxh;
        assert!(
            out.len().is_multiple_of(nx) && spec.len() == out.len() / nx * nxh,
            "whole x lines"
        );
        let mut scratch = self.c2r.make_scratch_vec();
        for (src, o) in spec.chunks_exact_mut(nxh).zip(out.chunks_exact_mut(nx)) {
            // A real signal's DC and Nyquist coefficients are real;
            // round-off leaves tiny imaginary parts that realfft refuses.
            src[0].im = 0.0;
            if nx % 2 == 0 {
                src[nxh - 1].im = 0.0;
            }
            let _ = self.c2r.process_with_scratch(src, o, &mut scratch);
        }
    }

    /// The complex transforms along y (`d = 1`) or z (`d = 2`) of
    /// contiguous lines of `n[d]` coefficients, forward or inverse: the
    /// plans of the serial passes, for a distributed transform's y and z
    /// pencils.
    pub fn lines(&self, d: usize, forward: bool, buf: &mut [Complex64]) {
        let fft = match (d, forward) {
            (1, true) => &self.fy,
            (1, false) => &self.iy,
            (2, true) => &self.fz,
            (2, false) => &self.iz,
            _ => panic!("complex lines along y (1) or z (2), not {d}"),
        };
        if self.n[d] == 1 || buf.is_empty() {
            return;
        }
        assert!(buf.len().is_multiple_of(self.n[d]), "whole lines");
        with_buffers(0, fft.get_inplace_scratch_len(), |_, scratch| {
            fft.process_with_scratch(buf, scratch)
        });
    }

    /// The lengths of a real array and a spectrum of this plan.
    fn check(&self, real: usize, spec: usize) {
        assert_eq!(real, self.n.iter().product::<usize>(), "real array length");
        assert_eq!(spec, self.spectral_len(), "spectrum length");
    }

    /// The x (real-to-complex) and y transforms, a plane per task.
    fn forward_xy(&self, input: &mut [f64], spec: &mut [Complex64], par: Par<'_>) {
        self.check(input.len(), spec.len());
        let ([nx, ny, nz], nxh) = (self.n, self.nxh);
        let inp = Shared::new(input);
        let out = Shared::new(spec);
        par(nz, &|k| {
            // SAFETY: task k owns plane k, in and out.
            let (src, plane) = unsafe { (inp.slice(k * nx * ny, nx * ny), out.slice(k * nxh * ny, nxh * ny)) };
            self.x_lines(src, plane);
            self.along_y(plane, &self.fy);
        });
    }

    /// The inverse y and x (complex-to-real) transforms, a plane per task.
    fn inverse_yx(&self, spec: &mut [Complex64], out: &mut [f64], par: Par<'_>) {
        self.check(out.len(), spec.len());
        let ([nx, ny, nz], nxh) = (self.n, self.nxh);
        let inp = Shared::new(spec);
        let dst = Shared::new(out);
        par(nz, &|k| {
            // SAFETY: task k owns plane k.
            // SAFETY: task k owns plane k, in and out.
            let (plane, o) = unsafe { (inp.slice(k * nxh * ny, nxh * ny), dst.slice(k * nx * ny, nx * ny)) };
            self.along_y(plane, &self.iy);
            self.x_lines_inverse(plane, o);
        });
    }

    /// The y transforms of one plane (`nxh × ny`), through a transpose.
    fn along_y(&self, plane: &mut [Complex64], fft: &Arc<dyn Fft<f64>>) {
        let [_, ny, _] = self.n;
        let nxh = self.nxh;
        if ny == 1 {
            return;
        }
        with_buffers(nxh * ny, fft.get_inplace_scratch_len(), |buf, scratch| {
            for j in 0..ny {
                for i in 0..nxh {
                    buf[i * ny + j] = plane[i + nxh * j];
                }
            }
            fft.process_with_scratch(buf, scratch);
            for j in 0..ny {
                for i in 0..nxh {
                    plane[i + nxh * j] = buf[i * ny + j];
                }
            }
        });
    }

    /// `f(j, buf, scratch)` for every row j, a row per task: row j of every
    /// plane gathered as `nxh` lines along z (`buf[i nz + k]`) and
    /// scattered back.
    fn z_rows<F>(&self, spec: &mut [Complex64], par: Par<'_>, f: F)
    where
        F: Fn(usize, &mut [Complex64], &mut [Complex64]) + Sync,
    {
        assert_eq!(spec.len(), self.spectral_len(), "spectrum length");
        let ([_, ny, nz], nxh) = (self.n, self.nxh);
        let s = Shared::new(spec);
        let scratch = self.fz.get_inplace_scratch_len().max(self.iz.get_inplace_scratch_len());
        par(ny, &|j| {
            with_buffers(nxh * nz, scratch, |buf, scratch| {
                for k in 0..nz {
                    // SAFETY: task j owns the row j of every plane.
                    let row = unsafe { s.slice(nxh * (j + ny * k), nxh) };
                    for i in 0..nxh {
                        buf[i * nz + k] = row[i];
                    }
                }
                f(j, buf, scratch);
                for k in 0..nz {
                    let row = unsafe { s.slice(nxh * (j + ny * k), nxh) };
                    for i in 0..nxh {
                        row[i] = buf[i * nz + k];
                    }
                }
            })
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_a_single_mode() {
        for n in [[8, 6, 4], [5, 3, 1], [1, 4, 4], [16, 16, 16]] {
            let f = Fft3::new(n);
            let len = n[0] * n[1] * n[2];
            let orig: Vec<f64> = (0..len).map(|i| ((i * 7919) % 113) as f64 / 113.0 - 0.4).collect();
            let mut a = orig.clone();
            let mut spec = vec![Complex64::new(0.0, 0.0); f.spectral_len()];
            f.forward(&mut a, &mut spec, &serial);
            let mut back = vec![0.0; len];
            f.inverse(&mut spec, &mut back, &serial);
            for (x, y) in orig.iter().zip(&back) {
                assert!((x - y / len as f64).abs() < 1e-14, "{n:?}");
            }
        }
        // cos(2π·2x/nx): a real mode at ix = 2 of amplitude N/2.
        let n = [8, 4, 2];
        let f = Fft3::new(n);
        let mut a: Vec<f64> = (0..64)
            .map(|i| (2.0 * std::f64::consts::PI * 2.0 * (i % 8) as f64 / 8.0).cos())
            .collect();
        let mut spec = vec![Complex64::new(0.0, 0.0); f.spectral_len()];
        f.forward(&mut a, &mut spec, &serial);
        for (idx, c) in spec.iter().enumerate() {
            let want = if idx == 2 { 32.0 } else { 0.0 };
            assert!((c.re - want).abs() < 1e-12 && c.im.abs() < 1e-12, "{idx}: {c}");
        }
    }

    /// `convolve` gives the bits of forward, the product and inverse.
    #[test]
    fn convolve_equals_its_three_steps_bitwise() {
        for n in [[8, 6, 4], [5, 3, 1], [6, 1, 5], [12, 8, 6]] {
            let f = Fft3::new(n);
            let len = n[0] * n[1] * n[2];
            let orig: Vec<f64> = (0..len).map(|i| ((i * 7919) % 113) as f64 / 113.0 - 0.4).collect();
            let mult = |[i, j, k]: [usize; 3], v: Complex64| v * (1.0 / (1.0 + (i + 2 * j + 3 * k) as f64));
            let (mut a, mut spec) = (orig.clone(), vec![Complex64::new(0.0, 0.0); f.spectral_len()]);
            f.forward(&mut a, &mut spec, &serial);
            let nxh = f.nxh;
            for (idx, v) in spec.iter_mut().enumerate() {
                *v = mult([idx % nxh, (idx / nxh) % n[1], idx / (nxh * n[1])], *v);
            }
            let mut want = vec![0.0; len];
            f.inverse(&mut spec, &mut want, &serial);
            let mut got = vec![0.0; len];
            f.convolve(&mut orig.clone(), &mut spec, &mut got, &serial, mult);
            let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&got), bits(&want), "{n:?}");
        }
    }
}
