//! `mesoflow bench exchange`: what the distributed primitives cost on this
//! machine, run as `mpirun -np N mesoflow bench exchange NX,NY,NZ` (or
//! without mpirun, on one rank). Every rank runs one thread. Each row is
//! the median over the repeats of the slowest rank's time. For the halo
//! and the transposes the bytes are those each rank's memory must move:
//! a value is packed, sent and unpacked, each copy reading and writing it
//! (16 B per f64 per copy; a transpose inside a group of one rank skips
//! the message), so the last column compares the operation with the
//! STREAM triad each rank measures in the same run.
//! The FFT rows compare the distributed transform with the same transform
//! of the whole box on rank 0 alone.

use std::fmt::Write;
use std::time::Instant;

use anyhow::Result;
use mesoflow::parallel::{Cart, Comm, Decomposition, Ghosted, GhostedField, Limits, Pencil, Pencils, HALO};
use mesoflow_fft::{pairs, pairs_mut, serial, Complex64, Fft3};

/// The median of the slowest rank's times.
fn slowest_median(cart: &Cart<'_>, times: &[f64]) -> f64 {
    let all = cart.all_gather(times);
    let mut worst: Vec<f64> = (0..times.len())
        .map(|i| all.iter().map(|r| r[i]).fold(0.0, f64::max))
        .collect();
    worst.sort_by(f64::total_cmp);
    worst[worst.len() / 2]
}

fn time(repeats: usize, mut f: impl FnMut()) -> Vec<f64> {
    f(); // untimed: first touch, plans
    (0..repeats)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .collect()
}

/// The table, written by rank 0 (the other ranks return an empty string).
pub fn bench_exchange(n: [usize; 3], repeats: usize) -> Result<String> {
    let comm = Comm::from_launch()?;
    let lim = Limits { halo: HALO, quantum: 1 };
    let cart = comm.cart(Decomposition::auto(n, comm.size(), lim)?)?;
    // One thread per rank: MPI is funnelled through this thread, and the
    // line kernels and the serial FFT run on it; the triad's pool is one
    // thread too.
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    let b = cart.block;
    let triad = pool.install(|| crate::roofline::triad(1 << 23, 5));
    let triads = cart.all_gather(&[triad]);
    let triad = triads.iter().map(|t| t[0]).fold(f64::INFINITY, f64::min);
    let interior: Vec<f64> = (0..b.len()).map(|i| (i as f64 * 0.618).sin()).collect();
    let mut rows: Vec<(String, f64, f64)> = Vec::new();

    // The halo exchange of one field.
    let g = Ghosted {
        cells: b.cells,
        halo: HALO,
    };
    let mut field = g.ghosted_copy(&interior);
    let t = time(repeats, || g.exchange(&cart, &mut field));
    let ghosts = (g.len() - b.len()) as f64;
    rows.push((
        format!("halo exchange, {HALO} layers, one field"),
        slowest_median(&cart, &t),
        48.0 * ghosts,
    ));

    // Transposes of one real field there and back: each value packed and
    // unpacked (two copies of 16 B), and sent (a third) where the grid
    // row or column has more than one rank.
    let copies = |p: usize| 2.0 + f64::from(u8::from(p > 1));
    let [p1, p2] = cart.decomp.grid;
    let transposed = 2.0 * 16.0 * b.len() as f64 * (copies(p1) + copies(p2));
    let p = Pencils::new(&cart, n);
    let (mut y, mut z, mut x) = (
        vec![0.0; p.len(Pencil::Y)],
        vec![0.0; p.len(Pencil::Z)],
        vec![0.0; b.len()],
    );
    let t = time(repeats, || {
        p.x_to_y(&cart, &interior, &mut y);
        p.y_to_z(&cart, &y, &mut z);
        p.z_to_y(&cart, &z, &mut y);
        p.y_to_x(&cart, &y, &mut x);
    });
    rows.push((
        "transposes x → y → z → y → x, one field".into(),
        slowest_median(&cart, &t),
        transposed,
    ));

    // The distributed FFT, forward and inverse.
    let fft = Fft3::new(n);
    let nxh = fft.nxh;
    let sp = Pencils::new(&cart, [nxh, n[1], n[2]]);
    let zero = Complex64::new(0.0, 0.0);
    let (mut xs, mut ys, mut zs) = (
        vec![zero; nxh * b.cells[1] * b.cells[2]],
        vec![zero; sp.len(Pencil::Y)],
        vec![zero; sp.len(Pencil::Z)],
    );
    let mut work = interior.clone();
    let mut back = vec![0.0; b.len()];
    let t = {
        time(repeats, || {
            work.copy_from_slice(&interior);
            fft.x_lines(&mut work, &mut xs);
            sp.x_to_y(&cart, pairs(&xs), pairs_mut(&mut ys));
            fft.lines(1, true, &mut ys);
            sp.y_to_z(&cart, pairs(&ys), pairs_mut(&mut zs));
            fft.lines(2, true, &mut zs);
            fft.lines(2, false, &mut zs);
            sp.z_to_y(&cart, pairs(&zs), pairs_mut(&mut ys));
            fft.lines(1, false, &mut ys);
            sp.y_to_x(&cart, pairs(&ys), pairs_mut(&mut xs));
            fft.x_lines_inverse(&mut xs, &mut back);
        })
    };
    rows.push((
        "distributed 3-D real FFT, forward and inverse".into(),
        slowest_median(&cart, &t),
        f64::NAN,
    ));

    // The same transform serially, on rank 0 alone.
    let serial_t = if comm.is_root() {
        let whole: Vec<f64> = (0..n.iter().product::<usize>())
            .map(|i| (i as f64 * 0.618).sin())
            .collect();
        let (mut w, mut out) = (whole.clone(), vec![0.0; whole.len()]);
        let mut spec = vec![zero; fft.spectral_len()];
        time(repeats, || {
            w.copy_from_slice(&whole);
            fft.forward(&mut w, &mut spec, &serial);
            fft.inverse(&mut spec, &mut out, &serial);
        })
    } else {
        vec![0.0; repeats]
    };
    rows.push((
        "the same FFT of the whole box on rank 0 alone".into(),
        slowest_median(&cart, &serial_t),
        f64::NAN,
    ));

    // A fixed-order sum.
    let lines: Vec<f64> = interior.chunks_exact(n[0]).map(|l| l.iter().sum()).collect();
    let mut s = 0.0;
    let t = time(repeats, || s += cart.sum_lines(&lines));
    rows.push((
        "fixed-order sum (x-line sums gathered)".into(),
        slowest_median(&cart, &t),
        f64::NAN,
    ));

    if !comm.is_root() {
        return Ok(String::new());
    }
    let mut o = String::new();
    writeln!(
        o,
        "{} x {} x {} cells on {} rank(s), grid {} x {}, block {} x {} x {}, one thread per rank, {repeats} repeats; STREAM triad on one thread (slowest rank): {:.2} GB/s\n",
        n[0],
        n[1],
        n[2],
        comm.size(),
        cart.decomp.grid[0],
        cart.decomp.grid[1],
        b.cells[0],
        b.cells[1],
        b.cells[2],
        triad / 1e9
    )?;
    writeln!(
        o,
        "| operation | ms (median, slowest rank) | MB moved per rank | GB/s per rank | of triad |"
    )?;
    writeln!(o, "|---|---:|---:|---:|---:|")?;
    for (name, t, bytes) in rows {
        if bytes.is_nan() {
            writeln!(o, "| {name} | {:.3} | | | |", t * 1e3)?;
        } else {
            let gbs = bytes / t / 1e9;
            writeln!(
                o,
                "| {name} | {:.3} | {:.2} | {gbs:.2} | {:.0}% |",
                t * 1e3,
                bytes / 1e6,
                100.0 * gbs * 1e9 / triad
            )?;
        }
    }
    Ok(o)
}
