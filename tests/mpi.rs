//! The runtime's distributed primitives under `mpirun` (issue 14): each
//! run of `mesoflow-mpi-probe` checks on every rank, bit for bit against
//! the serial answer computed from the whole box, the halo exchange
//! (ghosts = periodic images, edges and corners included), the pencil
//! transposes, a distributed 3-D real FFT and its inverse (= the serial
//! `Fft3`), the fixed-order sum, the gathering of blocks (to every rank and
//! to rank 0), the migration of
//! moved particles (each rank's = the runtime's serial sort of its cells,
//! in its order), the ghost particles (= brute force) and the deposition
//! into each block (= the serial deposition); here the grids
//! of DISTRIBUTED's design (1 to 4 ranks, uneven splits, one and several
//! ranks per direction, blocks of whole statistics blocks), and the sum's
//! bits must be the same for every grid and for the run without mpirun.
//! `mesoflow-mpi-contacts` checks the collision stage across ranks
//! (ghosts, contacts of the own particles, history migrating with its
//! pair) against the serial stage, bit for bit.

use mesoflow_suite::{
    bin, cli, finish_within, golden_digests, monitor, mpirun, mpirun_command, program, spawn_mpirun, TempCase,
    GOLDEN_CASE, TINY_CASE,
};

/// (ranks, grid, cells, statistics block, halo).
const RUNS: &[(usize, &str, &str, &str, &str)] = &[
    (1, "1,1", "12,10,9", "1", "2"),
    (2, "1,2", "12,10,9", "1", "2"),
    (2, "2,1", "12,10,9", "1", "2"),
    (3, "3,1", "12,10,9", "1", "2"),
    (3, "1,3", "12,10,9", "1", "3"),
    (4, "2,2", "12,10,9", "1", "2"),
    (4, "1,4", "12,10,9", "1", "2"),
    (4, "4,1", "12,10,9", "1", "2"),
    // Statistics blocks of 3 cells: 4 x 3 blocks across y and z, split
    // unevenly.
    (3, "3,1", "12,12,9", "3", "1"),
    (3, "1,3", "12,12,9", "3", "1"),
    (4, "2,2", "12,12,9", "3", "1"),
    (2, "2,1", "12,12,9", "3", "1"),
    // An odd x; and a spectrum of 3 x lines over 4 ranks, so that one
    // rank's y and z pencils are empty.
    (4, "2,2", "11,8,6", "1", "2"),
    (4, "4,1", "4,8,8", "1", "2"),
];

fn sum_line(out: &str) -> String {
    out.lines()
        .find_map(|l| l.split_once(" sum ").map(|(_, s)| s.to_string()))
        .unwrap_or_else(|| panic!("no sum line in:\n{out}"))
}

fn check(np: usize, args: &[&str]) -> String {
    let out = mpirun(np, &program("mesoflow-mpi-probe"), args);
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(
        out.status.success(),
        "mpirun -np {np} mesoflow-mpi-probe {}: {}\n{text}{}",
        args.join(" "),
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    // The runtime's own primitives (10 checks) and the host's exchanges a
    // plugin calls (8).
    assert_eq!(text.lines().filter(|l| l.starts_with("ok ")).count(), 18, "{text}");
    sum_line(&text)
}

/// The probe's sum line on one rank without mpirun (MPI not initialised).
fn alone(cells: &str, q: &str, h: &str) -> String {
    let mut c = std::process::Command::new(program("mesoflow-mpi-probe"));
    c.args([cells, "1,1", q, h]);
    for v in mesoflow::parallel::Launch::VARIABLES {
        c.env_remove(v);
    }
    let out = c.output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    sum_line(&String::from_utf8_lossy(&out.stdout))
}

#[test]
fn halos_transposes_the_fft_and_sums_are_the_serial_bits_on_every_grid() {
    for &(np, grid, cells, q, h) in RUNS {
        assert_eq!(
            check(np, &[cells, grid, q, h]),
            alone(cells, q, h),
            "{np} ranks on {grid}, {cells} cells"
        );
    }
}

/// `mesoflow-mpi-fluid` on `np` ranks (none: one process without mpirun):
/// every check passed; its summary line.
fn fluid(np: Option<usize>, args: &[&str]) -> String {
    let out = match np {
        Some(np) => mpirun(np, &program("mesoflow-mpi-fluid"), args),
        None => {
            let mut c = std::process::Command::new(program("mesoflow-mpi-fluid"));
            c.args(args);
            for v in mesoflow::parallel::Launch::VARIABLES {
                c.env_remove(v);
            }
            c.output().unwrap()
        }
    };
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(
        out.status.success() && !text.contains("FAILED"),
        "mesoflow-mpi-fluid on {np:?} ranks {}: {}\n{text}{}",
        args.join(" "),
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    text.lines().last().unwrap_or_default().to_string()
}

/// The `vfns` fluid solver on each rank's block (ghosted, its FFT
/// projection and implicit viscous filter through the host's transposes,
/// its sums, maxima and minima through the host's reductions) against the
/// solver on the whole box, every step: velocity, momentum, pressure
/// gradient and viscous stress (interior and ghosts), the monitors, the
/// body force applied and the time-step limit, bit for bit. Explicit
/// Heun, Heun with the implicit viscous filter and RK3, with varying αf
/// and exchange source, the mean momentum held or not, on 1 to 4 ranks
/// with uneven splits (12 × 10 × 9 cells).
#[test]
fn the_fluid_on_each_rank_s_block_is_the_whole_box_s_fluid_bit_for_bit() {
    let runs: &[(Option<usize>, &str, &str)] = &[
        (None, "1,1", "implicit-mean"),
        (Some(2), "1,2", "heun-mean"),
        (Some(2), "2,1", "implicit-mean"),
        (Some(3), "3,1", "rk3-mean"),
        (Some(3), "1,3", "heun"),
        (Some(4), "2,2", "implicit-mean"),
        (Some(4), "1,4", "rk3"),
    ];
    for &(np, grid, scheme) in runs {
        let summary = fluid(np, &["12,10,9", grid, "4", scheme]);
        assert!(
            summary.ends_with(", 0 failed") && summary.contains("80 checks"),
            "{summary}"
        );
    }
}

/// `mesoflow-mpi-contacts` on `np` ranks: every check passed; its
/// account of what the run exercised.
fn contacts(np: usize, args: &[&str]) -> String {
    let out = mpirun(np, &program("mesoflow-mpi-contacts"), args);
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(
        out.status.success() && !text.contains("FAILED"),
        "mpirun -np {np} mesoflow-mpi-contacts {}: {}\n{text}{}",
        args.join(" "),
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    text
}

/// The number after `what` in the probe's account.
fn count(text: &str, what: &str) -> u64 {
    let at = text.find(what).unwrap_or_else(|| panic!("no `{what}` in:\n{text}")) + what.len();
    text[at..]
        .trim_start()
        .split(|c: char| !c.is_ascii_digit())
        .next()
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no count after `{what}` in:\n{text}"))
}

#[test]
fn contacts_across_ranks_are_the_serial_bits_on_every_grid() {
    // 2000 spheres at αp = 0.1 and Θ = 100 for 300 particle steps with
    // friction (tangential history), sorted and migrated every 5 steps
    // (and every step on 2 x 2): on every grid each rank's particles are
    // the serial run's, bit for bit, the contact counts add up and the
    // history of every contact of a rank's particles is the serial one.
    for (np, grid, sub) in [
        (2, "1,2", "5"),
        (2, "2,1", "5"),
        (3, "3,1", "5"),
        (4, "2,2", "5"),
        (4, "1,4", "5"),
        (4, "2,2", "1"),
    ] {
        let text = contacts(np, &[grid, "300", "0.3", sub]);
        assert_eq!(text.lines().filter(|l| l.starts_with("ok ")).count(), 3, "{text}");
        // The run exercised what it checks: contacts across blocks,
        // particles changing rank, and contacts with history at the end.
        assert!(count(&text, "pairs across ranks (over the steps)") > 1000, "{text}");
        assert!(count(&text, "rank changes") > 100, "{text}");
        assert!(count(&text, "contacts with history at the end") > 100, "{text}");
    }
}

#[test]
fn a_head_on_pair_across_the_periodic_corner_keeps_the_serial_bits_and_its_restitution() {
    // Two spheres meeting across the corner y = z = L, a third crossing the
    // corner y = L, z = 0 in one step. On 2 x 2 the pair straddles the
    // diagonal ranks and the third changes row and column at once; on
    // 1 x 4 two ranks hold no particles throughout.
    let text = contacts(4, &["2,2", "120", "0.0", "3", "corner"]);
    assert_eq!(text.lines().filter(|l| l.starts_with("ok ")).count(), 4, "{text}");
    assert!(count(&text, "pairs across ranks (over the steps)") > 10, "{text}");
    assert_eq!(count(&text, "corner crossings"), 1, "{text}");
    let text = contacts(4, &["1,4", "120", "0.0", "1", "corner"]);
    assert_eq!(text.lines().filter(|l| l.starts_with("ok ")).count(), 4, "{text}");
    assert_eq!(count(&text, "ranks without particles at the end"), 2, "{text}");
}

#[test]
fn a_grid_that_does_not_match_the_ranks_or_the_halo_is_refused_naming_it() {
    let probe = program("mesoflow-mpi-probe");
    let out = mpirun(2, &probe, &["12,10,9", "2,2", "1", "2"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("a 2 x 2 grid has 4 ranks; the run has 2"), "{err}");
    // 9 cells over 5 ranks along z: blocks of 1 cell, under the 2-layer halo.
    let out = mpirun(5, &probe, &["12,10,9", "1,5", "1", "2"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("1 cells thick along z, thinner than the 2 ghost layers") && err.contains("at most 4 rank(s)"),
        "{err}"
    );
}

/// The workspace's `cases/` file `name`.
fn case(name: &str) -> String {
    format!("{}/cases/{name}", env!("CARGO_MANIFEST_DIR"))
}

/// A granular gas under gravity (no gas forces): 2000 unit spheres at
/// αp = 0.1 and Θ0 = 100 in a box of 8³ cells, colliding with friction;
/// `extra` appended (a `[parallel]` grid).
fn gas(extra: &str) -> TempCase {
    gas_in("", extra)
}

/// [`gas`] with `fluid` added to its `[fluid]` section (the prescribed
/// flow).
fn gas_in(fluid: &str, extra: &str) -> TempCase {
    TempCase::new(&gas_text(fluid, extra))
}

/// The case file of [`gas_in`].
fn gas_text(fluid: &str, extra: &str) -> String {
    let l = (2000.0 * std::f64::consts::PI / 6.0 / 0.1f64).cbrt();
    format!(
        r#"
name = "gas"
[scene]
units = "si"
rho_p = 1.909859317102744
rho_f = 1.0
d_p = 1.0
nu = 1.0
g = 9.81
n_particles = 2000
domain = [{l}, {l}, {l}]
gravity_direction = [-1.0, 0.0, 0.0]
[mesh]
cells = [8, 8, 8]
[time]
dt = 0.001
steps = 200
[particles]
arrangement = "random"
fluctuation = 10.0
seed = 7
[fluid]
model = "prescribed"
{fluid}
[collisions]
model = "soft-sphere"
restitution = 0.9
tau_col = 0.02
steps_per_collision = 20
friction = 0.3
[output]
monitor_every = 5
particles_every = 50
fields_every = 100
{extra}
"#
    )
}

/// Run `c` without a launcher (the serial run) into `dir`/serial.
fn run_alone(c: &TempCase, dir: &std::path::Path) -> std::path::PathBuf {
    let s = dir.join("serial");
    let o = cli(&[
        "run",
        &c.file.display().to_string(),
        "--out",
        &s.display().to_string(),
        "-q",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    s
}

/// Run `c` on `np` ranks (`args` after the case) into `out`.
fn run_on(np: usize, c: &TempCase, out: &std::path::Path, args: &[&str]) {
    let file = c.file.display().to_string();
    let out_s = out.display().to_string();
    let mut a = vec!["run", &file, "--out", &out_s, "-q"];
    a.extend_from_slice(args);
    let o = mpirun(np, &bin(), &a);
    assert!(
        o.status.success(),
        "mpirun -np {np} mesoflow {}: {}",
        a.join(" "),
        String::from_utf8_lossy(&o.stderr)
    );
}

/// `mpirun -np np mesoflow run CASE --out OUT -q`, whatever its outcome.
fn ran_on(np: usize, c: &TempCase, out: &std::path::Path) -> std::process::Output {
    let (file, out_s) = (c.file.display().to_string(), out.display().to_string());
    mpirun(np, &bin(), &["run", &file, "--out", &out_s, "-q"])
}

/// The files of run directory `dir` that must be the serial run's, byte
/// for byte: the monitor and every particle and field snapshot.
fn results(dir: &std::path::Path) -> Vec<(String, Vec<u8>)> {
    let mut v = vec![(
        "monitor.csv".to_string(),
        std::fs::read(dir.join("monitor.csv")).unwrap(),
    )];
    for kind in ["particles", "fields"] {
        let mut files: Vec<_> = std::fs::read_dir(dir.join(kind))
            .unwrap()
            .map(|e| e.unwrap().path())
            .collect();
        files.sort();
        for f in files {
            v.push((
                format!("{kind}/{}", f.file_name().unwrap().to_string_lossy()),
                std::fs::read(&f).unwrap(),
            ));
        }
    }
    v
}

/// A run directory's files by name, as [`results`] gives them.
type Files = Vec<(String, Vec<u8>)>;

/// [`results`] and the statistics tables (`stats/*.csv`).
fn results_with_statistics(dir: &std::path::Path) -> Vec<(String, Vec<u8>)> {
    let mut v = results(dir);
    let mut tables: Vec<_> = std::fs::read_dir(dir.join("stats"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "csv"))
        .collect();
    tables.sort();
    for t in tables {
        v.push((
            format!("stats/{}", t.file_name().unwrap().to_string_lossy()),
            std::fs::read(&t).unwrap(),
        ));
    }
    v
}

/// The golden reference's case (two-way coupled, colliding with
/// friction, filtered, the `cit` statistics every second step) run for
/// `steps` steps, `extra` appended.
fn coupled(steps: u64, extra: &str) -> TempCase {
    let text = GOLDEN_CASE.replace("steps = 40", &format!("steps = {steps}"));
    assert_ne!(text, GOLDEN_CASE, "the golden case's step count");
    TempCase::new(&format!("{text}\n{extra}\n"))
}

fn same(a: &[(String, Vec<u8>)], b: &[(String, Vec<u8>)], what: &str) {
    let names = |v: &[(String, Vec<u8>)]| v.iter().map(|(n, _)| n.clone()).collect::<Vec<_>>();
    assert_eq!(names(a), names(b), "{what}: other files");
    for ((n, x), (_, y)) in a.iter().zip(b) {
        assert!(x == y, "{what}: {n} differs from the run on one rank");
    }
}

/// Run the case `make(extra)` gives on every grid of the issue (1 × 1,
/// 1 × 2, 2 × 1, 3 × 1, 2 × 2, 1 × 4, and 2 × 2 with 2 threads per rank;
/// `extra` is its `[parallel]` grid) into `dir`, and check its `files`
/// against the serial run's (`want`).
fn on_every_grid(
    dir: &std::path::Path,
    want: &Files,
    make: impl Fn(&str) -> TempCase,
    files: fn(&std::path::Path) -> Files,
    what: &str,
) {
    for (np, grid, threads) in [
        (1, "1, 1", "1"),
        (2, "1, 2", "1"),
        (2, "2, 1", "1"),
        (3, "3, 1", "1"),
        (4, "2, 2", "1"),
        (4, "1, 4", "1"),
        (4, "2, 2", "2"),
    ] {
        let c = make(&format!("[parallel]\ngrid = [{grid}]"));
        let out = dir.join(format!("r{np}-{}-{threads}", grid.replace(", ", "x")));
        run_on(np, &c, &out, &["--threads", threads]);
        same(
            want,
            &files(&out),
            &format!("{what}{np} ranks on {grid}, {threads} threads each"),
        );
    }
}

#[test]
fn a_colliding_gas_on_1_to_4_ranks_is_the_serial_run_bit_for_bit() {
    // The serial run (no launcher), then the same case under mpirun on
    // every grid of the issue, and with 2 threads per rank: the monitor
    // (contact counts, kinetic energy, largest overlap, …), the particle
    // snapshots and the field snapshots are the same bytes.
    let dir = tempfile::tempdir().unwrap();
    let serial = gas("");
    let s = run_alone(&serial, dir.path());
    let want = results(&s);
    assert_eq!(want.len(), 1 + 5 + 3, "the snapshots the case asks for");
    let contacts: f64 = mesoflow_suite::column(&s, "n_contacts").iter().sum();
    assert!(
        contacts > 1000.0,
        "the gas collides ({contacts} contacts over the rows)"
    );
    on_every_grid(dir.path(), &want, gas, results, "");
}

#[test]
fn a_coupled_colliding_filtered_run_with_statistics_on_1_to_4_ranks_is_the_serial_run_bit_for_bit() {
    // Two-way coupled through the Gaussian filter, colliding with
    // friction, sampled by the `cit` statistics every second step, for
    // 100 steps: the monitor, the particle and field snapshots and every
    // statistics table are the serial run's bytes on every grid of the
    // issue, and with 2 threads per rank.
    let dir = tempfile::tempdir().unwrap();
    let s = run_alone(&coupled(100, ""), dir.path());
    let want = results_with_statistics(&s);
    let contacts: f64 = mesoflow_suite::column(&s, "n_contacts").iter().sum();
    assert!(
        contacts > 100.0,
        "the particles collide ({contacts} contacts over the rows)"
    );
    let var = mesoflow_suite::column(&s, "alpha_p_var");
    assert!(var.iter().all(|v| *v > 0.0), "the particles deposit into the gas");
    assert!(
        want.iter().filter(|(n, _)| n.starts_with("stats/")).count() >= 5,
        "the statistics tables"
    );
    on_every_grid(
        dir.path(),
        &want,
        |g| coupled(100, g),
        results_with_statistics,
        "coupled, ",
    );
    // With the mixture's mean pressure gradient (from Σ Vp over every
    // rank's particles, summed in the serial order) on 2 x 2.
    let mixture = |extra: &str| {
        let text = GOLDEN_CASE
            .replace("steps = 40", "steps = 100")
            .replace("body_force = \"fluid\"", "body_force = \"mixture\"");
        assert!(text.contains("\"mixture\""));
        TempCase::new(&format!("{text}\n{extra}\n"))
    };
    let s = run_alone(&mixture(""), &dir.path().join("mixture"));
    let out = dir.path().join("mixture-2x2");
    run_on(4, &mixture("[parallel]\ngrid = [2, 2]"), &out, &[]);
    same(
        &results_with_statistics(&s),
        &results_with_statistics(&out),
        "coupled with body_force = mixture, 2 x 2 ranks",
    );
}

#[test]
fn the_filter_runs_on_each_block_or_says_why_it_runs_whole_and_both_are_the_serial_run() {
    // The golden case's implicit filter takes the ranks' blocks (its y and
    // z lines solved whole through the host's transposes): no note, on
    // 2 x 2, and with two pseudo-steps on the uneven 3 x 1 and 1 x 4 grids
    // (16 cells over 3 and 4 ranks); so does the spectral realisation (its
    // y and z transforms on whole lines of the transposed spectrum). The
    // direct convolution does not take a block: rank 0 says so once and the
    // filter runs on the assembled box. Each equals its serial run bit for
    // bit.
    let dir = tempfile::tempdir().unwrap();
    let with = |line: &'static str| {
        move |extra: &str| {
            let text = GOLDEN_CASE
                .replace("steps = 40", "steps = 20")
                .replace("width = 8.0\n", &format!("width = 8.0\n{line}\n"));
            assert!(
                text.contains(line) && text.contains("steps = 20"),
                "the golden case's tables"
            );
            TempCase::new(&format!("{text}\n{extra}\n"))
        }
    };
    let implicit = |g: &str| coupled(20, g);
    let two_steps = with("pseudo_steps = 2");
    let spectral = with("realization = \"spectral\"");
    let direct = with("realization = \"direct\"");
    type Run<'a> = (&'a str, &'a dyn Fn(&str) -> TempCase, &'a [(usize, &'a str)]);
    let runs: [Run<'_>; 4] = [
        ("implicit", &implicit, &[(4, "2, 2")]),
        ("two pseudo-steps", &two_steps, &[(3, "3, 1"), (4, "1, 4")]),
        ("spectral", &spectral, &[(4, "2, 2")]),
        ("direct", &direct, &[(4, "2, 2")]),
    ];
    for (name, make, grids) in runs {
        let s = run_alone(&make(""), &dir.path().join(name));
        for &(np, grid) in grids {
            let out = dir.path().join(format!("{name}-{}", grid.replace(", ", "x")));
            let c = make(&format!("[parallel]\ngrid = [{grid}]"));
            let o = ran_on(np, &c, &out);
            let err = String::from_utf8_lossy(&o.stderr);
            assert!(o.status.success(), "{name} on {grid}: {err}");
            let notes = err.matches("runs on the whole box on every rank").count();
            assert_eq!(
                notes,
                usize::from(name == "direct"),
                "{name} on {grid}: the note, once or not at all: {err}"
            );
            same(
                &results_with_statistics(&s),
                &results_with_statistics(&out),
                &format!("{name} on {grid}"),
            );
            // Rank 0's bytes sent away by the filter's transposes, by hand:
            // 20 steps of 4 filtered fields, each pseudo-step X -> Y -> Z
            // -> Y -> X; what leaves a pencil is all but its overlap with
            // the next one (16^3 cells, y split in statistics blocks of 4).
            let summary: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
            let sent = summary["plugin_exchange_bytes"]["transposes"].as_u64();
            let per_sweep = match (name, grid) {
                // 2 x 2: a block of 16 x 8 x 8 and pencils of 8 x 16 x 8 and
                // 8 x 8 x 16; each transpose keeps half of 1024 values:
                // the traffic model's 2 (1/2 + 1/2) x 8 B x the block.
                ("implicit", _) => 2.0 * (0.5 + 0.5) * 8.0 * 1024.0,
                // 3 x 1: a block of 16 x 8 x 16 (2048) and a y pencil of
                // 6 x 16 x 16 (1536) sharing 6 x 8 x 16 (768); z whole in
                // both, so y <-> z stays on the rank.
                (_, "3, 1") => 8.0 * ((2048 - 768) + (1536 - 768)) as f64,
                // 1 x 4: a block of 16 x 16 x 4; x <-> y stays on the rank;
                // y pencil 16 x 16 x 4, z pencil 16 x 4 x 16, sharing
                // 16 x 4 x 4 (256) of 1024, twice.
                (_, "1, 4") => 8.0 * 2.0 * (1024 - 256) as f64,
                // The spectral filter's half spectrum (9 x 16 x 16, 16 B a
                // value) on 2 x 2: a block of 9 x 8 x 8 (576), y and z
                // pencils of 5 x 16 x 8 and 5 x 8 x 16 (640 each); each pair
                // shares 5 x 8 x 8 (320). One round per field.
                ("spectral", _) => 16.0 * ((576 - 320) + 3 * (640 - 320)) as f64,
                _ => 0.0,
            };
            let pseudo = if name == "two pseudo-steps" { 2.0 } else { 1.0 };
            if name == "direct" {
                // With the gas on the blocks too: the deposit assembled
                // and filtered on every rank, and each block taking its
                // part of αf and the exchange source.
                let out = dir.path().join("direct-blocks");
                run_on(
                    np,
                    &make(&format!("[parallel]\ngrid = [{grid}]\nfluid = \"blocks\"")),
                    &out,
                    &[],
                );
                assert!(fluid_on_blocks(&out), "direct: the gas ran on the blocks");
                same(
                    &results_with_statistics(&s),
                    &results_with_statistics(&out),
                    &format!("direct on {grid}, the gas on blocks"),
                );
            }
            assert_eq!(
                sent,
                Some((20.0 * 4.0 * pseudo * per_sweep) as u64),
                "{name} on {grid}: bytes the filter's transposes sent"
            );
        }
    }
}

/// Whether the run in `dir` advanced the gas on the ranks' blocks (its
/// fluid's exchanges counted in `summary.json`).
fn fluid_on_blocks(dir: &std::path::Path) -> bool {
    summary(dir)["fluid_exchange_bytes"]["halo"]
        .as_u64()
        .is_some_and(|b| b > 0)
}

fn summary(dir: &std::path::Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap()
}

/// Rank 0's counts of the gas on its block: `[assemblies of its fields,
/// interpolations from the block, interpolations from the assembled box,
/// assemblies of its coupling]`.
fn block_counts(dir: &std::path::Path) -> [u64; 4] {
    let s = summary(dir);
    let c = &s["fluid_on_blocks"];
    [
        "assemblies",
        "interpolations_on_block",
        "interpolations_whole",
        "coupling_assemblies",
    ]
    .map(|k| c[k].as_u64().unwrap())
}

#[test]
fn the_gas_on_the_ranks_blocks_is_the_serial_run_bit_for_bit() {
    // `[parallel] fluid = "blocks"`: each rank advances its block of the
    // gas (vfns); the particles take the fluid from the block's ghosted
    // fields, which are assembled only where the whole gas is read (here
    // the monitors of every step, and cit-smoke's every 20). The coupled, colliding, filtered case with statistics for 100
    // steps on 1 x 2, 3 x 1 and 2 x 2 with 2 threads per rank; the golden
    // run's digests on 2 x 2; cit-smoke (the implicit viscous filter) on
    // 2 x 2; a checkpoint of 2 ranks continued on 4 (blocks) and on 1.
    let dir = tempfile::tempdir().unwrap();
    let blocks = "fluid = \"blocks\"";
    let s = run_alone(&coupled(100, ""), dir.path());
    let want = results_with_statistics(&s);
    for (np, grid, threads) in [(2, "1, 2", "1"), (3, "3, 1", "1"), (4, "2, 2", "2")] {
        let c = coupled(100, &format!("[parallel]\ngrid = [{grid}]\n{blocks}"));
        let out = dir.path().join(format!("b{np}-{threads}"));
        run_on(np, &c, &out, &["--threads", threads]);
        assert!(fluid_on_blocks(&out), "the gas ran on the blocks ({np} ranks)");
        same(
            &want,
            &results_with_statistics(&out),
            &format!("gas on blocks, {np} ranks on {grid}"),
        );
    }
    // Without the option the gas is whole on every rank.
    let out = dir.path().join("whole2");
    run_on(2, &coupled(20, "[parallel]\ngrid = [1, 2]"), &out, &[]);
    assert!(!fluid_on_blocks(&out), "the gas is whole without the option");

    let file = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden/reference.txt");
    let golden = std::fs::read_to_string(file).unwrap();
    let c = TempCase::new(&format!("{GOLDEN_CASE}\n[parallel]\ngrid = [2, 2]\n{blocks}\n"));
    let out = dir.path().join("golden");
    run_on(4, &c, &out, &[]);
    let got: String = golden_digests(&out)
        .iter()
        .map(|(n, d)| format!("{n} {d:016x}\n"))
        .collect();
    assert_eq!(got, golden, "the golden run with the gas on 2 x 2 blocks");

    let smoke = std::fs::read_to_string(case("cit-smoke.toml")).unwrap();
    let mut text = smoke.replace("end = 40.0", "end = 0.65");
    text = text.replace("statistics_start = 10.0", "statistics_start = 0.0");
    assert!(text.contains("end = 0.65") && text.contains("statistics_start = 0.0"));
    let s = run_alone(&TempCase::new(&text), &dir.path().join("smoke"));
    let out = dir.path().join("smoke-b4");
    run_on(4, &TempCase::new(&format!("{text}\n[parallel]\n{blocks}\n")), &out, &[]);
    assert!(fluid_on_blocks(&out), "cit-smoke's gas ran on the blocks");
    // Every interpolation of cit-smoke's (at the sub-steps too) from the
    // blocks; the gas assembled at the setup and then only where the
    // statistics sample it, every 10 steps (its monitors, every 20, and
    // the final state's outputs fall on those steps). Its coupling (αf,
    // αp, the exchange source) stays on the blocks too, from the setup's
    // projection on: assembled at the same steps.
    let [assembled, on_block, whole, coupling] = block_counts(&out);
    let steps = summary(&out)["steps"].as_u64().unwrap();
    assert!(
        on_block > steps && whole == 0,
        "cit-smoke's interpolations: {on_block} from the blocks, {whole} whole"
    );
    assert_eq!(steps % 10, 0, "cit-smoke's steps to 0.65 tau_p");
    assert_eq!(assembled, 1 + steps / 10, "cit-smoke's gas assembled in {steps} steps");
    assert_eq!(
        coupling,
        1 + steps / 10,
        "cit-smoke's coupling assembled in {steps} steps"
    );
    same(
        &results_with_statistics(&s),
        &results_with_statistics(&out),
        "cit-smoke with the gas on 4 blocks",
    );

    continues_as_uninterrupted(
        &coupled(60, &format!("[parallel]\n{blocks}")),
        31,
        60,
        results_with_statistics,
    );
}

#[test]
fn the_alpha_f_guard_with_the_gas_on_blocks_is_the_serial_run_bit_for_bit() {
    // The dense cluster (cases/hard: αp up to 0.49 on a 24^3 mesh, no
    // filter) with `alpha_f_min = 0.447`: the smallest αf, 0.4478 at the
    // start, falls below the bound after about ten steps. Until then each
    // rank forms αf on its block; from then on the guard acts, the
    // deposit is assembled and αf formed whole as one process forms it,
    // and the block takes its part. On 1 x 2 blocks: the serial run's
    // bytes and its one warning.
    let text = std::fs::read_to_string(case("hard/dense-cluster.toml"))
        .unwrap()
        .replace(
            "body_force = \"mixture\"",
            "body_force = \"mixture\"\nalpha_f_min = 0.447",
        )
        .replace("end = 0.2", "end = 0.02")
        .replace("monitor_every = 5", "monitor_every = 1");
    assert!(text.contains("alpha_f_min = 0.447") && text.contains("end = 0.02"));
    let with = |extra: &str| {
        let c = TempCase::new(&format!("{text}\n{extra}\n"));
        std::fs::copy(case("hard/dense-cluster.csv"), c.dir.path().join("dense-cluster.csv")).unwrap();
        c
    };
    let dir = tempfile::tempdir().unwrap();
    let s = run_alone(&with(""), dir.path());
    let guarded = mesoflow_suite::column(&s, "alpha_f_guarded");
    assert!(
        guarded[1..].contains(&0.0) && guarded.iter().any(|g| *g > 0.0),
        "the guard idle in some steps and acting in others: {guarded:?}"
    );
    let c = with("[parallel]\ngrid = [1, 2]\nfluid = \"blocks\"");
    let out = dir.path().join("b2");
    let o = ran_on(2, &c, &out);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert_eq!(err.matches("warning: alpha_f fell to").count(), 1, "one warning: {err}");
    assert!(fluid_on_blocks(&out), "the gas ran on the blocks");
    same(
        &results(&s),
        &results(&out),
        "the guarded dense cluster on 1 x 2 blocks",
    );
}

#[test]
fn a_moving_gas_under_fluid_body_force_on_blocks_is_refused_as_alone_before_anything_is_written() {
    // The gas is built for the blocks alone, and its initial state is
    // checked once the run is distributed: the mean momentum that
    // `body_force = "fluid"` would remove is found from the blocks (the
    // whole box's sums, on rank 0) and refused with the serial run's
    // one-line error, and no run directory is made.
    let text = |extra: &str| {
        TempCase::new(&format!(
            "[scene]\nunits = \"dimensionless\"\ndensity_ratio = 1000.0\nreynolds = 1.0\nn_particles = 8\n\
             domain = [1.0, 1.0, 1.0]\n[mesh]\ncells = [8, 8, 8]\n[time]\ndt = 1e-3\nsteps = 1\n\
             [coupling]\nmode = \"two-way\"\nbody_force = \"fluid\"\n\
             [fluid]\nmodel = \"vfns\"\ninitial = \"uniform\"\nvelocity = [0.5, 0.0, 0.0]\n{extra}\n"
        ))
    };
    let dir = tempfile::tempdir().unwrap();
    let alone = text("");
    let o = cli(&[
        "run",
        &alone.file.display().to_string(),
        "--out",
        &dir.path().join("serial").display().to_string(),
        "-q",
    ]);
    assert!(!o.status.success(), "the moving gas was accepted alone");
    let want = String::from_utf8_lossy(&o.stderr).trim().to_string();
    assert!(
        want.contains("coupling.body_force") && want.contains("mean momentum"),
        "{want}"
    );
    let c = text("[parallel]\ngrid = [1, 2]\nfluid = \"blocks\"");
    let out = dir.path().join("r2");
    let o = ran_on(2, &c, &out);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "the moving gas was accepted on 2 ranks: {err}");
    // The error names the case file, which differs: compare what follows it.
    let tail = |e: &str| {
        e.split_once("case.toml:")
            .map(|(_, t)| t.to_string())
            .unwrap_or_default()
    };
    let lines: Vec<&str> = err.lines().filter(|l| l.starts_with("error:")).collect();
    assert_eq!(lines.len(), 1, "one error line: {err}");
    assert_eq!(
        tail(lines[0]),
        tail(want.lines().next().unwrap()),
        "the serial run's error"
    );
    assert!(!out.exists(), "nothing written for a refused run");
}

#[test]
fn a_fluid_that_cannot_run_on_blocks_runs_whole_and_says_so() {
    // The prescribed flow's state is not a cell state: with `fluid =
    // "blocks"` rank 0 says the gas advances whole, and the run is the
    // serial one.
    let fluid = "flow = \"taylor-green\"\namplitude = 10.0";
    let dir = tempfile::tempdir().unwrap();
    let s = run_alone(&gas_in(fluid, "[drag]\nmodel = \"stokes\""), dir.path());
    let c = gas_in(fluid, "[drag]\nmodel = \"stokes\"\n[parallel]\nfluid = \"blocks\"");
    let out = dir.path().join("r2");
    let o = ran_on(2, &c, &out);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert_eq!(
        err.matches("advances the whole box on every rank").count(),
        1,
        "one message, from rank 0: {err}"
    );
    assert!(err.contains("not a cell state"), "{err}");
    assert!(!fluid_on_blocks(&out));
    same(
        &results(&s),
        &results(&out),
        "the prescribed flow asked for blocks, on 2 ranks",
    );
}

#[test]
fn a_nan_in_the_gas_on_blocks_names_the_serial_run_s_cell() {
    // The nan-fluid fixture on the ranks' blocks (4 x 4 x 4 on 1 x 2): its
    // NaN at cell (1, 1, 2) lies on rank 1's block and in rank 0's ghosts.
    // The ranks agree on the first non-finite value in the whole box's
    // order, and the run stops with the serial run's error.
    let c = mesoflow_suite::nan_fluid_case("[parallel]\ngrid = [1, 2]\nfluid = \"blocks\"");
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("r2");
    let o = ran_on(2, &c, &out);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{err}");
    assert!(
        !err.contains("advances the whole box"),
        "the gas ran on the blocks: {err}"
    );
    let lines: Vec<&str> = err.lines().filter(|l| l.starts_with("error: rank ")).collect();
    assert!(!lines.is_empty(), "{err}");
    for l in lines {
        assert!(
            l.contains(
                "stage fluid: fluid model 'nan-fluid' produced a non-finite velocity after the step to t = 0.30000000000000004: u_x = NaN on the face of cell (1, 1, 2)"
            ),
            "{err}"
        );
    }
}

#[test]
fn the_golden_run_on_several_ranks_has_the_committed_digests() {
    // The digests of tests/golden/reference.txt (the serial run's), from
    // runs on 2 x 2 ranks with 2 threads each and on 3 x 1.
    let file = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden/reference.txt");
    let want = std::fs::read_to_string(file).unwrap();
    let dir = tempfile::tempdir().unwrap();
    for (np, grid, threads) in [(4, "2, 2", "2"), (3, "3, 1", "1")] {
        let c = TempCase::new(&format!("{GOLDEN_CASE}\n[parallel]\ngrid = [{grid}]\n"));
        let out = dir.path().join(format!("r{np}"));
        run_on(np, &c, &out, &["--threads", threads]);
        let got: String = golden_digests(&out)
            .iter()
            .map(|(n, d)| format!("{n} {d:016x}\n"))
            .collect();
        assert_eq!(got, want, "the golden run on {np} ranks ({grid})");
    }
}

#[test]
fn cit_smoke_on_4_ranks_is_the_serial_run_for_100_steps() {
    // The main job's case (96 x 24 x 24 cells, 13,100 particles), sampled
    // from the start: 100 steps on 2 x 2 ranks against the serial run.
    let smoke = std::fs::read_to_string(case("cit-smoke.toml")).unwrap();
    let mut text = smoke.clone();
    for (from, to) in [
        ("end = 40.0", "end = 1.3"),
        ("statistics_start = 10.0", "statistics_start = 0.0"),
        ("fields_every = 500", "fields_every = 50\nparticles_every = 50"),
    ] {
        assert!(text.contains(from), "cit-smoke.toml: {from}");
        text = text.replace(from, to);
    }
    let dir = tempfile::tempdir().unwrap();
    let s = run_alone(&TempCase::new(&text), dir.path());
    let want = results_with_statistics(&s);
    assert_eq!(mesoflow_suite::monitor(&s).1.last().unwrap()[0], "100", "100 steps");
    let out = dir.path().join("r4");
    run_on(4, &TempCase::new(&text), &out, &[]);
    same(&want, &results_with_statistics(&out), "cit-smoke on 2 x 2 ranks");
}

#[test]
fn the_gas_s_local_response_on_2_and_4_ranks_is_the_serial_run_bit_for_bit() {
    // The golden case with the gas's local response over a step
    // (`fluid_response = "local"`): the deposit of the particles' fluid
    // forces on the ranks' blocks and the gas-weighted means of the
    // responses (the mean gas momentum is held) over every rank's
    // particles, both in the serial order. For 60 steps on 1 x 2 and 2 x 2,
    // and 2 x 2 with 2 threads per rank, the monitor, the snapshots and
    // every statistics table are the serial run's bytes; the response is
    // on (the run differs from the frozen gas's). A checkpoint of it from 2
    // ranks continues on 4 and on 1.
    let local = |extra: &str| {
        let text = GOLDEN_CASE.replace("steps = 40", "steps = 60").replace(
            "body_force = \"fluid\"",
            "body_force = \"fluid\"\nfluid_response = \"local\"",
        );
        assert!(text.contains("\"local\"") && text.contains("steps = 60"));
        TempCase::new(&format!("{text}\n{extra}\n"))
    };
    let dir = tempfile::tempdir().unwrap();
    let s = run_alone(&local(""), &dir.path().join("serial"));
    let frozen = run_alone(&coupled(60, ""), &dir.path().join("frozen"));
    let col = |d: &std::path::Path| mesoflow_suite::column(d, "uf_at_p_mean_x");
    assert_ne!(
        col(&s),
        col(&frozen),
        "the local response changes what the particles see"
    );
    let want = results_with_statistics(&s);
    // The last with the gas on the blocks: the response reads the whole
    // gas velocity, assembled on every rank before and after each step.
    for (np, grid, threads, fluid) in [
        (2, "1, 2", "1", ""),
        (4, "2, 2", "1", ""),
        (4, "2, 2", "2", ""),
        (2, "1, 2", "1", "fluid = \"blocks\""),
    ] {
        let out = dir
            .path()
            .join(format!("r{np}-{}-{threads}{}", grid.replace(", ", "x"), fluid.len()));
        run_on(
            np,
            &local(&format!("[parallel]\ngrid = [{grid}]\n{fluid}")),
            &out,
            &["--threads", threads],
        );
        assert_eq!(
            fluid_on_blocks(&out),
            !fluid.is_empty(),
            "the gas on blocks with the local response"
        );
        same(
            &want,
            &results_with_statistics(&out),
            &format!("local response, {np} ranks on {grid}, {threads} threads each"),
        );
    }
    // Its state (the gas's acceleration over the last step) in the
    // checkpoint: stopped at step 31 on 2 ranks, continued to 60 on 4 and on
    // 1, as the uninterrupted run.
    continues_as_uninterrupted(&local(""), 31, 60, results_with_statistics);
}

#[test]
fn a_gas_drifting_across_the_ranks_is_the_serial_run() {
    // The gas with a mean velocity of 20 along y and z (twice its
    // fluctuation): the particles cross the blocks' faces all the time,
    // migrate often, and arrive from beyond the margin the ghosts were
    // chosen with; the neighbour lists are carried across the migrations
    // only while every own particle's partners are held (else rebuilt).
    let drifting = |extra: &str| {
        let text = gas_text("", extra);
        let text = text.replace("seed = 7", "seed = 7\nvelocity = [0.0, 20.0, 20.0]");
        assert!(text.contains("velocity = [0.0, 20.0, 20.0]"));
        TempCase::new(&text)
    };
    let dir = tempfile::tempdir().unwrap();
    let s = run_alone(&drifting(""), dir.path());
    let want = results(&s);
    let contacts: f64 = mesoflow_suite::column(&s, "n_contacts").iter().sum();
    assert!(
        contacts > 1000.0,
        "the gas collides ({contacts} contacts over the rows)"
    );
    for (np, grid) in [(4, "2, 2"), (3, "1, 3")] {
        let out = dir.path().join(format!("r{np}-{}", grid.replace(", ", "x")));
        run_on(np, &drifting(&format!("[parallel]\ngrid = [{grid}]")), &out, &[]);
        same(&want, &results(&out), &format!("drifting, {np} ranks on {grid}"));
    }
}

#[test]
fn a_pair_that_drifts_into_a_rank_between_two_list_builds_collides_as_in_the_serial_run() {
    // Two unit spheres moving together at 5 along y, closing at 0.4 along
    // x, start on rank 0's block (y in [0, 10)) 3.5 beyond the reach of
    // rank 1's ghosts; they enter rank 1's block and migrate to it at step
    // 80, between two list builds, and collide from step ~101. Rank 1 had
    // not seen them at its last build, so its list cannot be carried
    // across that migration: it must be rebuilt, or the contact is lost.
    let scene = mesoflow_suite::UNIT_PAIR_SCENE
        .replace("domain = [10.0, 10.0, 10.0]", "domain = [20.0, 20.0, 20.0]")
        .replace("cells = [5, 5, 5]", "cells = [10, 10, 10]");
    assert!(scene.contains("[20.0, 20.0, 20.0]") && scene.contains("[10, 10, 10]"));
    let pair = |extra: &str| {
        let c = TempCase::new(&format!(
            "{scene}[time]\ndt = 0.01\nsteps = 150\n[particles]\narrangement = \"file\"\nfile = \"pair.csv\"\n\
             [fluid]\nmodel = \"prescribed\"\n[collisions]\nmodel = \"soft-sphere\"\nrestitution = 0.9\n\
             tau_col = 0.1\nsteps_per_collision = 10\n[output]\nmonitor_every = 1\nparticles_every = 10\n{extra}"
        ));
        std::fs::write(
            c.dir.path().join("pair.csv"),
            "x,y,z,u,v,w\n9.3,6.0,10.0,0.2,5.0,0.0\n10.7,6.0,10.0,-0.2,5.0,0.0\n",
        )
        .unwrap();
        c
    };
    let dir = tempfile::tempdir().unwrap();
    let s = run_alone(&pair(""), dir.path());
    let contacts = mesoflow_suite::column(&s, "n_contacts");
    let first = contacts.iter().position(|c| *c > 0.0).expect("the pair collides");
    assert!((90..120).contains(&first), "the contact starts at row {first}");
    let out = dir.path().join("r2");
    run_on(2, &pair("[parallel]\ngrid = [2, 1]"), &out, &[]);
    same(&results(&s), &results(&out), "the drifting pair on 2 ranks");
    // Rank 0's lists were carried across migrations too.
    let summary = std::fs::read_to_string(out.join("summary.json")).unwrap();
    let carries: u64 = count(&summary, "\"neighbour_list_carries\": ");
    assert!(carries > 0, "{summary}");
}

#[test]
fn colliding_particles_with_drag_in_a_prescribed_vortex_on_several_ranks_are_the_serial_run() {
    // One-way coupled: the gas above in a Taylor-Green vortex (U = 10,
    // the particles' response time 0.1) with Stokes drag. Every rank
    // holds the whole flow; the particles feel it at their positions.
    let fluid = "flow = \"taylor-green\"\namplitude = 10.0";
    let dir = tempfile::tempdir().unwrap();
    let serial = gas_in(fluid, "[drag]\nmodel = \"stokes\"");
    let s = run_alone(&serial, dir.path());
    let want = results(&s);
    // The particles do feel the vortex: the fluid at them is not zero.
    let uf: f64 = mesoflow_suite::column(&s, "uf_at_p_mean_y")
        .iter()
        .map(|v| v.abs())
        .sum();
    assert!(uf > 0.0, "the fluid at the particles");
    for (np, grid) in [(2, "2, 1"), (4, "2, 2"), (4, "1, 4")] {
        let c = gas_in(
            fluid,
            &format!("[drag]\nmodel = \"stokes\"\n[parallel]\ngrid = [{grid}]"),
        );
        let out = dir.path().join(format!("r{np}-{}", grid.replace(", ", "x")));
        run_on(np, &c, &out, &[]);
        same(&want, &results(&out), &format!("with drag, {np} ranks on {grid}"));
    }
}

/// A run of `c` on 2 ranks stopped at step `stop` and continued to `end`
/// on 4 ranks and on 1 gives the files (`files` of its directory) of the
/// uninterrupted run.
fn continues_as_uninterrupted(c: &TempCase, stop: u64, end: u64, files: fn(&std::path::Path) -> Files) {
    let dir = tempfile::tempdir().unwrap();
    let whole = dir.path().join("whole");
    run_on(2, c, &whole, &[]);
    let want = files(&whole);
    for np in [4, 1] {
        let out = dir.path().join(format!("from2-on{np}"));
        run_on(2, c, &out, &["--steps", &stop.to_string()]);
        let o = mpirun(
            np,
            &bin(),
            &[
                "run",
                "--restart",
                &out.display().to_string(),
                "--steps",
                &end.to_string(),
                "-q",
            ],
        );
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        same(&want, &files(&out), &format!("checkpoint of 2 ranks continued on {np}"));
    }
}

#[test]
fn a_checkpoint_from_2_ranks_continues_on_4_and_on_1_as_the_uninterrupted_run() {
    // Stopped at step 130 (between two sorts by cell, which come every 20
    // steps), continued to 200 on 4 ranks and on 1.
    continues_as_uninterrupted(&gas(""), 130, 200, results);
}

#[test]
fn a_coupled_run_with_statistics_from_2_ranks_continues_on_4_and_on_1_as_the_uninterrupted_run() {
    // The coupled case (the statistics' state in the checkpoint too),
    // stopped at step 31 (between two samples), continued to 60.
    continues_as_uninterrupted(&coupled(60, ""), 31, 60, results_with_statistics);
}

#[test]
fn sigterm_to_mpirun_checkpoints_every_rank_at_one_step_and_the_run_continues() {
    // mpirun passes SIGTERM to every rank; the ranks agree on the step to
    // stop at, rank 0 writes the checkpoint and says so once; the run
    // continues from it on 2 ranks (that a continued run is the
    // uninterrupted one is the test above). The run is long (50,000
    // steps, about half a minute) so that the signal finds it running.
    use std::time::{Duration, Instant};
    let dir = tempfile::tempdir().unwrap();
    let c = gas("");
    let out = dir.path().join("stopped");
    let (file, out_s) = (c.file.display().to_string(), out.display().to_string());
    let child = spawn_mpirun(mpirun_command(
        2,
        &bin(),
        &["run", &file, "--out", &out_s, "--steps", "50000", "-q"],
    ));
    // A few monitor rows, then SIGTERM to mpirun.
    let t0 = Instant::now();
    while std::fs::read_to_string(out.join("monitor.csv")).map_or(0, |s| s.lines().count()) < 4 {
        assert!(t0.elapsed() < Duration::from_secs(120), "no monitor rows");
        std::thread::sleep(Duration::from_millis(5));
    }
    let pid = child.id().to_string();
    assert!(std::process::Command::new("kill")
        .args(["-TERM", &pid])
        .status()
        .unwrap()
        .success());
    let (status, err) = finish_within(
        child,
        t0,
        Duration::from_secs(180),
        "the ranks did not stop after SIGTERM",
    );
    assert!(!status.success(), "a run stopped by SIGTERM must not report success");
    assert_eq!(err.matches("interrupted at step").count(), 1, "{err}");
    let at: u64 = count(&err, "interrupted at step");
    assert!(at > 0 && at < 50000, "{err}");
    let summary = std::fs::read_to_string(out.join("summary.json")).unwrap();
    assert!(summary.contains("\"interrupted\""), "{summary}");
    let end = (at + 50).to_string();
    let o = mpirun(
        2,
        &bin(),
        &["run", "--restart", &out.display().to_string(), "--steps", &end, "-q"],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (_, rows) = monitor(&out);
    assert_eq!(
        rows.last().map(|r| r[0].clone()),
        Some(end),
        "the continued run's last row"
    );
}

#[test]
fn a_rank_that_fails_while_stepping_stops_every_rank_with_its_error() {
    // Two spheres meeting head-on inside one rank's block, with contacts
    // far too soft: the collision stage of that rank stops the run
    // (overlap beyond the limit); the other rank, waiting for it in the
    // next exchange, is ended too, and the error is printed once.
    use std::time::{Duration, Instant};
    let c = mesoflow_suite::pair_case(
        "4.0,2.5,2.5,5.0,0.0,0.0\n6.0,2.5,2.5,-5.0,0.0,0.0\n",
        "exponential",
        "restitution = 0.9\ntau_col = 2.0\nsteps_per_collision = 15",
        400,
        0.01,
    );
    let out = c.dir.path().join("run");
    let (file, out_s) = (c.file.display().to_string(), out.display().to_string());
    let child = spawn_mpirun(mpirun_command(2, &bin(), &["run", &file, "--out", &out_s, "-q"]));
    let (status, err) = finish_within(
        child,
        Instant::now(),
        Duration::from_secs(60),
        "the ranks hang after a failure on one of them",
    );
    assert!(!status.success());
    let lines: Vec<&str> = err.lines().filter(|l| l.starts_with("error: rank ")).collect();
    assert_eq!(lines.len(), 1, "{err}");
    assert!(
        lines[0].contains("overlap by") && lines[0].contains("stage collide"),
        "{err}"
    );
}

#[test]
fn a_run_on_several_ranks_is_refused_before_it_writes_anything() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    // cit-smoke with a grid of 4 ranks, started on 2.
    let smoke = std::fs::read_to_string(case("cit-smoke.toml")).unwrap();
    let c = TempCase::new(&format!("{smoke}\n[parallel]\ngrid = [2, 2]\n"));
    let o = ran_on(2, &c, &out);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    // Rank 0 alone explains.
    assert_eq!(err.matches("error: ").count(), 1, "{err}");
    assert!(err.contains("parallel.grid: [2, 2] is 4 ranks; the run has 2"), "{err}");
    assert!(!out.exists(), "a refused run wrote {}", out.display());
    // Commands other than `run` and `bench exchange` are refused on
    // several ranks.
    let o = mpirun(2, &bin(), &["check", &case("cit-smoke.toml")]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(err.matches("error: started on 2 ranks").count(), 1, "{err}");
}

#[test]
fn check_describes_the_decomposition_and_refuses_a_grid_that_does_not_fit() {
    // cit-smoke: 96 x 24 x 24 cells in statistics blocks of 4 (6 x 6 across
    // y and z). 4 ranks: 2 x 2, blocks of 96 x 12 x 12.
    let o = cli(&["check", &case("cit-smoke.toml"), "--ranks", "4"]);
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(
        text.contains(
            "distributed on 4 ranks: x-pencils on a 2 x 2 grid (the least ghost volume), blocks of 96 x 12 x 12 cells"
        ),
        "{text}"
    );
    // 5 ranks: 1 x 5, y whole and z's 6 statistics blocks split 2,1,1,1,1.
    let text = String::from_utf8_lossy(&cli(&["check", &case("cit-smoke.toml"), "--ranks", "5"]).stdout).to_string();
    assert!(
        text.contains("1 x 5 grid") && text.contains("blocks of 96 x 24 x 4-8 cells"),
        "{text}"
    );
    // The case's own grid, against the mesh and against the rank count.
    let smoke = std::fs::read_to_string(case("cit-smoke.toml")).unwrap();
    let c = TempCase::new(&format!("{smoke}\n[parallel]\ngrid = [7, 1]\n"));
    let o = cli(&["check", &c.file.display().to_string()]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("case.toml:")
            && err.contains(
                "parallel.grid: a 7 x 1 grid puts 7 ranks along y, which has 6 statistics blocks of 4 cells: at most 6"
            ),
        "{err}"
    );
    let c = TempCase::new(&format!("{smoke}\n[parallel]\ngrid = [3, 2]\n"));
    let o = cli(&["check", &c.file.display().to_string(), "--ranks", "4"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("parallel.grid: [3, 2] is 6 ranks; the run has 4"), "{err}");
}

#[test]
fn the_exchange_benchmark_runs_on_several_ranks_and_rank_0_alone_writes_its_table() {
    let o = mpirun(2, &bin(), &["bench", "exchange", "24,8,8", "--repeats", "2"]);
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}{text}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(
        text.matches("on 2 rank(s), grid 1 x 2, block 24 x 8 x 4").count(),
        1,
        "{text}"
    );
    assert_eq!(
        text.lines()
            .filter(|l| l.starts_with("| ") && !l.starts_with("| operation"))
            .count(),
        5,
        "{text}"
    );
}

#[test]
fn a_panic_on_one_rank_stops_every_rank_instead_of_hanging() {
    use std::time::{Duration, Instant};
    let mut c = mpirun_command(3, &program("mesoflow-mpi-probe"), &["12,10,9", "3,1", "1", "2"]);
    c.env("MESOFLOW_PROBE_PANIC_RANK", "1");
    let child = spawn_mpirun(c);
    let (status, err) = finish_within(
        child,
        Instant::now(),
        Duration::from_secs(60),
        "the ranks still run 60 s after rank 1 panicked: they hang",
    );
    assert!(!status.success());
    assert!(err.contains("deliberate panic on rank 1"), "{err}");
}

#[test]
fn one_rank_under_mpirun_is_the_serial_run() {
    let c = TempCase::new(TINY_CASE);
    let (a, b) = (c.dir.path().join("alone"), c.dir.path().join("mpirun"));
    let file = c.file.display().to_string();
    let o = cli(&["run", &file, "--out", &a.display().to_string(), "-q"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = mpirun(1, &bin(), &["run", &file, "--out", &b.display().to_string(), "-q"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // Every monitor value, as text (all digits of every f64), the same
    // (the monitor holds no wall-clock column).
    let (ma, mb) = (monitor(&a), monitor(&b));
    assert!(!ma.1.is_empty());
    assert_eq!(ma, mb);
}

#[test]
fn a_step_refused_on_2_ranks_keeps_the_state_the_serial_run_keeps() {
    // The fixed step of tests/cases/refused-step.toml is refused at step 4
    // (tests/restart.rs). The limits are reduced over the ranks, so both
    // ranks refuse it, and the checkpoint they keep holds the serial
    // run's state.
    let dir = tempfile::tempdir().unwrap();
    let case = format!("{}/tests/cases/refused-step.toml", env!("CARGO_MANIFEST_DIR"));
    let (serial, ranks) = (dir.path().join("serial"), dir.path().join("ranks"));
    let run = |out: &std::path::Path, np: Option<usize>| {
        let out = out.display().to_string();
        let a = [
            "run",
            case.as_str(),
            "--out",
            out.as_str(),
            "-q",
            "--steps",
            "300",
            "--threads",
            "1",
        ];
        let o = match np {
            Some(np) => mpirun(np, &bin(), &a),
            None => cli(&a),
        };
        let err = String::from_utf8_lossy(&o.stderr).into_owned();
        assert!(!o.status.success(), "{err}");
        assert!(err.contains("exceeds the stability limit"), "{err}");
        // Said once (by rank 0 on 2 ranks), with the way on, and the run's
        // summary written: every rank refused the same step.
        assert_eq!(err.matches("exceeds the stability limit").count(), 1, "{err}");
        assert!(err.contains("--new-time-step"), "{err}");
        let summary = std::fs::read_to_string(std::path::Path::new(&out).join("summary.json")).expect("summary.json");
        assert!(summary.contains("failed: "), "{summary}");
    };
    run(&serial, None);
    run(&ranks, Some(2));
    let kept = |d: &std::path::Path| {
        let p = mesoflow::checkpoint::list(d)
            .pop()
            .expect("a checkpoint at the refusal");
        let mut s = mesoflow::checkpoint::read(&p, None)
            .unwrap_or_else(|e| panic!("{e:#}"))
            .sim;
        // Wall-clock timers; the neighbour list's motion bound (rewritten
        // before it is read; see tests/restart.rs).
        s.timers.clear();
        s.motion = [0.0; 2];
        s
    };
    let (a, b) = (kept(&serial), kept(&ranks));
    assert_eq!(a.step, 4);
    assert!(a == b, "the state kept on 2 ranks differs from the serial one");
}

#[test]
fn every_rank_writes_its_part_of_the_snapshots_and_reduces_the_monitor_rows_without_gathering_the_gas() {
    // The golden case without statistics, its snapshots every 5 steps and
    // a monitor row every 10, the gas on 2 x 2 blocks: every snapshot is
    // written by the four ranks into one file (parallel HDF5), each rank
    // its block of the mesh fields and its own particles' rows, and the
    // files are the serial run's byte for byte. The monitor rows are
    // reduced over the ranks (exact sums), also the serial bytes. A
    // checkpoint every 10 steps is written the same way, each rank its
    // block and its particles' rows, and holds the serial run's state. The
    // gas and its coupling are never assembled: not for the 8 snapshots,
    // the 4 monitor rows, the 4 checkpoints, nor for the setup's outputs
    // and the summary, which rank 0 writes from its own part.
    let text = GOLDEN_CASE.replace(
        "[statistics]\nmodel = \"cit\"\nblock = 4\nadaptive_particles = 200\nadaptive_every = 2\neuler_stride = 4\n",
        "",
    );
    let text = text
        .replace(
            "monitor_every = 1",
            "monitor_every = 10\ncheckpoint_every = 10\ncheckpoint_keep = 4",
        )
        .replace("fields_every = 20", "fields_every = 5")
        .replace("particles_every = 20", "particles_every = 5");
    assert!(!text.contains("[statistics]") && text.contains("monitor_every = 10") && text.contains("fields_every = 5"));
    let dir = tempfile::tempdir().unwrap();
    let s = run_alone(&TempCase::new(&text), dir.path());
    let want = results(&s);
    assert_eq!(want.len(), 1 + 2 * 9, "the monitor and 9 snapshots of each kind");
    let out = dir.path().join("b4");
    run_on(
        4,
        &TempCase::new(&format!("{text}\n[parallel]\ngrid = [2, 2]\nfluid = \"blocks\"\n")),
        &out,
        &[],
    );
    assert!(fluid_on_blocks(&out), "the gas ran on the blocks");
    same(&want, &results(&out), "snapshots written by 4 ranks");
    let [assembled, _, _, coupling] = block_counts(&out);
    assert_eq!([assembled, coupling], [0, 0], "the gas and the coupling assembled");
    let kept = |d: &std::path::Path| -> Vec<mesoflow::checkpoint::SimState> {
        mesoflow::checkpoint::list(d)
            .iter()
            .map(|p| {
                let mut s = mesoflow::checkpoint::read(p, None)
                    .unwrap_or_else(|e| panic!("{e:#}"))
                    .sim;
                // Wall-clock timers; the neighbour list's motion bound
                // (rewritten before it is read; see tests/restart.rs).
                s.timers.clear();
                s.motion = [0.0; 2];
                s
            })
            .collect()
    };
    let (a, b) = (kept(&s), kept(&out));
    assert_eq!(a.iter().map(|s| s.step).collect::<Vec<_>>(), [10, 20, 30, 40]);
    for (a, b) in a.iter().zip(&b) {
        let differ = [
            (
                "particles",
                a.id != b.id || a.x != b.x || a.u != b.u || a.w != b.w || a.d != b.d,
            ),
            (
                "coupling",
                a.alpha_p != b.alpha_p || a.alpha_f != b.alpha_f || a.alpha_f_prev != b.alpha_f_prev,
            ),
            ("contacts", a.contacts != b.contacts || a.history != b.history),
            ("fluid", a.fluid != b.fluid),
            ("statistics", a.statistics != b.statistics),
        ];
        let names: Vec<&str> = differ.iter().filter(|d| d.1).map(|d| d.0).collect();
        assert!(
            a == b,
            "the checkpoint of step {} written by 4 ranks holds another state: {names:?}",
            a.step
        );
    }
    // ParaView's description of them is the serial run's.
    for x in ["fields.xdmf", "particles.xdmf"] {
        assert_eq!(
            std::fs::read(s.join(x)).unwrap(),
            std::fs::read(out.join(x)).unwrap(),
            "{x}"
        );
    }
}
