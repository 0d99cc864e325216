//! Checkpoints and exact restart (issue 7): a restarted run is the
//! uninterrupted one bit for bit — monitor rows, statistics, snapshots,
//! particles, contact history, fluid and statistics state — on another
//! thread count too; `kill -9` at random moments always leaves a readable
//! checkpoint the run continues from; SIGTERM writes one and stops; bad
//! checkpoints get one-line errors.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use mesoflow::checkpoint::{self, SimState};
use mesoflow_suite::{bin, cli, no_hdf5_file_locks};

/// A small coupled, colliding (with friction: tangential history), sampled
/// CIT box: 1L³ on 24³ cells, ~3,300 particles with an initial
/// fluctuation so that contacts form from the start.
const CASE: &str = r#"
name = "restart"

[scene]
units = "dimensionless"
density_ratio = 1000.0
reynolds = 1.0
volume_fraction = 0.01
domain = [1.0, 1.0, 1.0]
gravity_direction = [-1.0, 0.0, 0.0]

[mesh]
cells = [24, 24, 24]

[time]
cfl = 0.5
end = 100.0

[particles]
arrangement = "random"
seed = 7
fluctuation = 0.5
integrator = "exponential"

[coupling]
mode = "two-way"
body_force = "fluid"

[fluid]
model = "vfns"

[drag]
model = "stokes"

[filter]
model = "gaussian"
width = 8.0

[collisions]
model = "soft-sphere"
restitution = 0.9
friction = 0.1
tau_col = 0.027
steps_per_collision = 5

[statistics]
model = "cit"
adaptive_particles = 200
adaptive_every = 2
euler_stride = 4

[output]
monitor_every = 3
fields_every = 20
particles_every = 20
statistics_every = 2
checkpoint_every = 10
checkpoint_seconds = 0.0
checkpoint_keep = 50
"#;

struct Dir(tempfile::TempDir);

impl Dir {
    fn new(case: &str) -> Dir {
        no_hdf5_file_locks();
        let d = tempfile::tempdir().unwrap();
        std::fs::write(d.path().join("case.toml"), case).unwrap();
        Dir(d)
    }
    fn case(&self) -> String {
        self.0.path().join("case.toml").display().to_string()
    }
    fn run_dir(&self, name: &str) -> PathBuf {
        self.0.path().join(name)
    }
    /// `mesoflow run` with extra arguments; panics with its stderr on failure.
    fn run(&self, out: &str, args: &[&str]) {
        let o = self.try_run(out, args);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    fn try_run(&self, out: &str, args: &[&str]) -> std::process::Output {
        let out = self.run_dir(out).display().to_string();
        let case = self.case();
        let mut a = vec!["run", case.as_str(), "--out", out.as_str(), "-q"];
        a.extend_from_slice(args);
        cli(&a)
    }
}

/// The state of a checkpoint without the wall-clock timers and the
/// neighbour list's motion bound, which is relative to the frame of the
/// list's last build: a restart builds a fresh list, so its bound differs
/// once the two runs have built their lists at different steps, and it is
/// rewritten before it is read (`SimState::motion`). The outputs the tests
/// compare byte for byte show that nothing depends on it.
fn state(path: &Path) -> SimState {
    let mut s = checkpoint::read(path, None).unwrap_or_else(|e| panic!("{e:#}")).sim;
    s.timers.clear();
    s.motion = [0.0; 2];
    s
}

fn same_state(a: &SimState, b: &SimState, what: &str) {
    // Compare through bits: NaN monitors are equal to themselves here.
    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(
        bits(&a.fluid_monitors),
        bits(&b.fluid_monitors),
        "{what}: fluid monitors"
    );
    let (mut a, mut b) = (a.clone(), b.clone());
    a.fluid_monitors.clear();
    b.fluid_monitors.clear();
    assert!(a == b, "{what}: states differ (step {} vs {})", a.step, b.step);
}

fn datasets(path: &Path, names: &[&str]) -> Vec<Vec<f64>> {
    let f = hdf5::File::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    names
        .iter()
        .map(|n| f.dataset(n).and_then(|d| d.read_raw::<f64>()).unwrap())
        .collect()
}

fn bits(v: &[Vec<f64>]) -> Vec<Vec<u64>> {
    v.iter().map(|x| x.iter().map(|y| y.to_bits()).collect()).collect()
}

#[test]
fn a_restart_reproduces_the_uninterrupted_run_bitwise() {
    let d = Dir::new(CASE);
    // Uninterrupted, 2 threads.
    d.run("a", &["--steps", "60", "--threads", "2"]);
    // Stopped at step 25 (its final outputs at 25), continued from the
    // checkpoint of step 20 on 1 thread.
    d.run("b", &["--steps", "25", "--threads", "2"]);
    let ck20 = d.run_dir("b").join("checkpoints/000000020.h5");
    let s20 = state(&ck20);
    let contacts = s20.contacts.len() / 2;
    let tangential = s20.history.iter().filter(|h| **h != 0.0).count();
    eprintln!(
        "restart: checkpoint at step 20 holds {contacts} contacts with history ({tangential} nonzero values), {} statistics bytes, {} fluid bytes",
        s20.statistics.len(),
        s20.fluid.len()
    );
    assert!(
        contacts > 0,
        "no contact history to restore: the test would not test it"
    );
    assert!(s20.statistics_samples > 0 && !s20.statistics.is_empty());
    d.run(
        "b",
        &[
            "--steps",
            "60",
            "--threads",
            "1",
            "--restart",
            &ck20.display().to_string(),
        ],
    );
    let (a, b) = (d.run_dir("a"), d.run_dir("b"));
    // Monitor rows, statistics tables and snapshot indexes: byte for byte.
    let mut files = vec!["monitor.csv".to_string(), "fields.xdmf".into(), "particles.xdmf".into()];
    for e in std::fs::read_dir(a.join("stats")).unwrap() {
        files.push(format!("stats/{}", e.unwrap().file_name().to_string_lossy()));
    }
    for f in &files {
        let (x, y) = (std::fs::read(a.join(f)).unwrap(), std::fs::read(b.join(f)).unwrap());
        assert!(x == y, "{f} differs after the restart");
    }
    // The stopped run's own final snapshots (step 25) are gone; the
    // snapshot files are the uninterrupted run's.
    let names = |dir: &Path, kind: &str| {
        let mut v: Vec<String> = std::fs::read_dir(dir.join(kind))
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    };
    for kind in ["fields", "particles"] {
        assert_eq!(names(&a, kind), names(&b, kind), "{kind}/");
    }
    // Fields (the fluid's and the statistics model's) and particles at 40 and 60.
    for step in ["000040", "000060"] {
        let f = ["fluid_velocity", "alpha_p", "alpha_f", "theta", "div_up", "up_filtered"];
        let fa = datasets(&a.join(format!("fields/{step}.h5")), &f);
        let fb = datasets(&b.join(format!("fields/{step}.h5")), &f);
        assert!(bits(&fa) == bits(&fb), "fields at step {step} differ");
        let p = ["position", "velocity", "angular_velocity"];
        let pa = datasets(&a.join(format!("particles/{step}.h5")), &p);
        let pb = datasets(&b.join(format!("particles/{step}.h5")), &p);
        assert!(bits(&pa) == bits(&pb), "particles at step {step} differ");
    }
    // The complete state at the end: particles in their order, contact
    // history, coupling fields, fluid and statistics state.
    same_state(
        &state(&a.join("checkpoints/000000060.h5")),
        &state(&b.join("checkpoints/000000060.h5")),
        "step 60",
    );
}

/// A tiny deterministic generator for the kill moments.
fn lcg(s: &mut u64) -> f64 {
    *s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
    (*s >> 11) as f64 / (1u64 << 53) as f64
}

/// Start `mesoflow run` on `case` into `out` without waiting.
fn spawn(case: &str, out: &Path, steps: &str) -> std::process::Child {
    Command::new(bin())
        .args([
            "run",
            case,
            "--out",
            &out.display().to_string(),
            "--steps",
            steps,
            "-q",
            "--threads",
            "1",
        ])
        .env_remove("MESOFLOW_PLUGIN_PATH")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn mesoflow")
}

/// Wait until `dir` has a checkpoint (or the process ended).
fn wait_for_checkpoint(child: &mut std::process::Child, dir: &Path) {
    let t0 = Instant::now();
    while checkpoint::list(dir).is_empty() && child.try_wait().unwrap().is_none() {
        assert!(t0.elapsed() < Duration::from_secs(120), "no checkpoint after 2 minutes");
        std::thread::sleep(Duration::from_millis(5));
    }
}

#[test]
fn kill_dash_nine_at_ten_moments_always_leaves_a_checkpoint_to_continue_from() {
    // Checkpoints every 3 steps (so kills land inside checkpoint writes
    // too); the reference is the uninterrupted run.
    let case = CASE
        .replace("checkpoint_every = 10", "checkpoint_every = 3")
        .replace("checkpoint_keep = 50", "checkpoint_keep = 2");
    let d = Dir::new(&case);
    let steps = "90";
    let t0 = Instant::now();
    d.run("ref", &["--steps", steps, "--threads", "1"]);
    let run_time = t0.elapsed().as_secs_f64();
    let reference = state(&checkpoint::resolve(&d.run_dir("ref")).unwrap());
    assert_eq!(reference.step, 90);
    let mut seed = 2014u64;
    let mut killed = 0;
    for trial in 0..10 {
        let out = d.run_dir(&format!("k{trial}"));
        let mut child = spawn(&d.case(), &out, steps);
        wait_for_checkpoint(&mut child, &out);
        // A moment within the rest of the run: within the first half of the
        // reference's time, so that a run that happens to go faster than
        // the reference (the other tests of this file share the cores) is
        // still running.
        std::thread::sleep(Duration::from_secs_f64(lcg(&mut seed) * 0.5 * run_time));
        if child.try_wait().unwrap().is_none() {
            child.kill().unwrap(); // SIGKILL
            killed += 1;
        }
        child.wait().unwrap();
        let latest = checkpoint::resolve(&out).unwrap();
        let at = checkpoint::read(&latest, None).unwrap_or_else(|e| panic!("trial {trial}: {e:#}"));
        let o = d.try_run(
            &format!("k{trial}"),
            &[
                "--steps",
                steps,
                "--threads",
                "1",
                "--restart",
                &out.display().to_string(),
            ],
        );
        assert!(
            o.status.success(),
            "trial {trial}: restart from step {}: {}",
            at.sim.step,
            String::from_utf8_lossy(&o.stderr)
        );
        eprintln!(
            "kill -9 trial {trial}: latest checkpoint at step {}, restarted to {steps}",
            at.sim.step
        );
        same_state(
            &reference,
            &state(&checkpoint::resolve(&out).unwrap()),
            &format!("trial {trial}"),
        );
        let (x, y) = (
            std::fs::read(d.run_dir("ref").join("monitor.csv")).unwrap(),
            std::fs::read(out.join("monitor.csv")).unwrap(),
        );
        assert!(x == y, "trial {trial}: monitor.csv differs");
    }
    assert!(killed >= 8, "only {killed} of 10 runs were still running when killed");
}

#[test]
fn sigterm_writes_a_checkpoint_and_stops_and_the_run_continues() {
    let d = Dir::new(&CASE.replace("checkpoint_every = 10", "checkpoint_every = 1000"));
    d.run("ref", &["--steps", "40", "--threads", "1"]);
    let reference = state(&checkpoint::resolve(&d.run_dir("ref")).unwrap());
    let out = d.run_dir("t");
    let child = spawn(&d.case(), &out, "40");
    // Wait for a few monitor rows, then SIGTERM.
    let t0 = Instant::now();
    while std::fs::read_to_string(out.join("monitor.csv")).map_or(0, |s| s.lines().count()) < 4 {
        assert!(t0.elapsed() < Duration::from_secs(120));
        std::thread::sleep(Duration::from_millis(5));
    }
    let pid = child.id().to_string();
    assert!(Command::new("kill").args(["-TERM", &pid]).status().unwrap().success());
    let o = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "a run stopped by SIGTERM must not report success");
    assert!(
        err.contains("interrupted at step") && err.contains("--restart"),
        "{err}"
    );
    let ck = checkpoint::resolve(&out).unwrap();
    let at = state(&ck);
    eprintln!("sigterm: checkpoint at step {}", at.step);
    assert!(at.step > 0 && at.step < 40, "step {}", at.step);
    let summary = std::fs::read_to_string(out.join("summary.json")).unwrap();
    assert!(summary.contains("\"interrupted\""), "{summary}");
    // Continued without naming the case: the run directory's case.toml.
    let o = cli(&[
        "run",
        "--restart",
        &out.display().to_string(),
        "--steps",
        "40",
        "--threads",
        "1",
        "-q",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    same_state(&reference, &state(&checkpoint::resolve(&out).unwrap()), "after SIGTERM");
}

/// `mesoflow run CASE --restart PATH` fails with one line naming the problem.
fn refused(d: &Dir, case: &str, path: &Path, want: &str) {
    let o = cli(&[
        "run",
        case,
        "--out",
        &d.run_dir("src").display().to_string(),
        "-q",
        "--restart",
        &path.display().to_string(),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert_eq!(err.trim_end().lines().count(), 1, "not one line: {err}");
    assert!(err.contains(want), "expected '{want}' in: {err}");
    assert!(!err.contains("panicked"), "{err}");
}

#[test]
fn truncated_corrupted_foreign_and_future_checkpoints_get_one_line_errors() {
    let d = Dir::new(CASE);
    d.run("src", &["--steps", "10", "--threads", "2"]);
    let good = d.run_dir("src").join("checkpoints/000000010.h5");
    let case = d.case();
    let copy = |name: &str| {
        let p = d.0.path().join(name);
        std::fs::copy(&good, &p).unwrap();
        p
    };
    // Truncated to a third.
    let t = copy("truncated.h5");
    let bytes = std::fs::read(&t).unwrap();
    std::fs::write(&t, &bytes[..bytes.len() / 3]).unwrap();
    refused(&d, &case, &t, "truncated.h5");
    // One particle's position changed in place: the checksum catches it.
    let c = copy("corrupted.h5");
    {
        let f = hdf5::File::open_rw(&c).unwrap();
        let ds = f.dataset("particles/x").unwrap();
        let mut v = ds.read_raw::<f64>().unwrap();
        v[5] = f64::from_bits(v[5].to_bits() ^ 0x40);
        ds.write_raw(&v).unwrap();
    }
    refused(&d, &case, &c, "checksum mismatch");
    // Two particles with one id, the checksum made to match: the ids
    // must be 0 to n - 1, each once (a snapshot's row is its id).
    let twice = copy("twice.h5");
    {
        let f = hdf5::File::open_rw(&twice).unwrap();
        let ds = f.dataset("particles/id").unwrap();
        let mut v = ds.read_raw::<u64>().unwrap();
        v[1] = v[0];
        ds.write_raw(&v).unwrap();
        drop((ds, f));
        // The checksum made to match what the datasets now give.
        let sum = mesoflow::checkpoint::checksum_of(&twice).unwrap();
        let f = hdf5::File::open_rw(&twice).unwrap();
        f.attr("checksum").unwrap().write_scalar(&sum).unwrap();
    }
    refused(&d, &case, &twice, "row 1 holds id 0");
    // From a newer format.
    let v = copy("future.h5");
    {
        let f = hdf5::File::open_rw(&v).unwrap();
        f.attr("format_version").unwrap().write_scalar(&99u32).unwrap();
    }
    refused(&d, &case, &v, "checkpoint format 99");
    // From another case (other restitution).
    let other = d.0.path().join("other.toml");
    std::fs::write(&other, CASE.replace("restitution = 0.9", "restitution = 0.8")).unwrap();
    refused(&d, &other.display().to_string(), &good, "another case");
    // Not a checkpoint at all: a field snapshot.
    refused(
        &d,
        &case,
        &d.run_dir("src").join("fields/000000.h5"),
        "not a mesoflow checkpoint",
    );
    // Nothing there; a directory without checkpoints.
    refused(&d, &case, &d.0.path().join("nowhere"), "no such checkpoint");
    let empty = d.0.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    refused(&d, &case, &empty, "no checkpoint in");
    // The good one still restarts.
    d.run("src", &["--steps", "12", "--restart", &good.display().to_string()]);
}

/// A copy of a run directory (files and sub-directories).
fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let target = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &target);
        } else {
            std::fs::copy(e.path(), target).unwrap();
        }
    }
}

/// Run `case` for its 8,000 steps with a checkpoint every 2,000, then
/// continue a copy of the run directory from every checkpoint but the last
/// (on the other thread count): monitor and last snapshots bitwise equal.
fn restarts_from_every_checkpoint(name: &str, case: &str) {
    let d = Dir::new(case);
    d.run("full", &["--threads", "1"]);
    let full = d.run_dir("full");
    let last = |dir: &Path, kind: &str| {
        let mut v: Vec<PathBuf> = std::fs::read_dir(dir.join(kind))
            .unwrap()
            .map(|e| e.unwrap().path())
            .collect();
        v.sort();
        v.pop().unwrap()
    };
    let mut checkpoints: Vec<PathBuf> = std::fs::read_dir(full.join("checkpoints"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    checkpoints.sort();
    assert_eq!(checkpoints.len(), 4, "{name}: checkpoints {checkpoints:?}");
    for ck in &checkpoints[..3] {
        let step = ck.file_stem().unwrap().to_string_lossy().into_owned();
        let dir = d.run_dir(&format!("from-{step}"));
        copy_dir(&full, &dir);
        let ck_copy = dir.join("checkpoints").join(ck.file_name().unwrap());
        let o = cli(&[
            "run",
            "--restart",
            &ck_copy.display().to_string(),
            "--out",
            &dir.display().to_string(),
            "-q",
            "--threads",
            "2",
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let (a, b) = (
            std::fs::read(full.join("monitor.csv")).unwrap(),
            std::fs::read(dir.join("monitor.csv")).unwrap(),
        );
        assert!(a == b, "{name}: the monitor differs after a restart from step {step}");
        let p = ["position", "velocity", "angular_velocity"];
        let (pa, pb) = (
            datasets(&last(&full, "particles"), &p),
            datasets(&last(&dir, "particles"), &p),
        );
        assert!(
            bits(&pa) == bits(&pb),
            "{name}: the last particles differ after a restart from step {step}"
        );
    }
}

/// The cooling granular gas of cases/hcs.toml over 8,000 steps (the
/// neighbour list rebuilt many times): a restart used to rebuild the list
/// at another step than the uninterrupted run and sum the pair forces in
/// another order (monitors differing in the last digit from step 3,100 on).
#[test]
fn restarts_of_the_cooling_gas_from_every_checkpoint_are_bitwise() {
    let case = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/cases/hcs.toml"))
        .unwrap()
        .replace("end = 35.8                  # 2 t0", "end = 8.0")
        .replace(
            "monitor_every = 100",
            "monitor_every = 100\nparticles_every = 0\ncheckpoint_every = 2000\ncheckpoint_seconds = 0.0\ncheckpoint_keep = 10",
        );
    assert!(case.contains("end = 8.0"));
    restarts_from_every_checkpoint("hcs", &case);
}

/// A two-way coupled, filtered suspension that collides with friction
/// (~420 particles at alpha_p = 0.02 on 8³ cells), 8,000 steps.
const COUPLED: &str = r#"
[scene]
units = "dimensionless"
density_ratio = 1000.0
reynolds = 1.0
volume_fraction = 0.02
domain = [0.4, 0.4, 0.4]
gravity_direction = [-1.0, 0.0, 0.0]
[mesh]
cells = [8, 8, 8]
[time]
cfl = 0.5
steps = 8000
[particles]
arrangement = "random"
seed = 9
fluctuation = 0.5
[coupling]
mode = "two-way"
body_force = "fluid"
[fluid]
model = "vfns"
[drag]
model = "stokes"
[filter]
model = "gaussian"
width = 4.0
[collisions]
model = "soft-sphere"
restitution = 0.9
friction = 0.1
tau_col = 0.02
steps_per_collision = 5
[output]
monitor_every = 50
particles_every = 0
checkpoint_every = 2000
checkpoint_seconds = 0.0
checkpoint_keep = 10
"#;

/// [`COUPLED`] from every checkpoint.
#[test]
fn restarts_of_a_long_coupled_colliding_run_from_every_checkpoint_are_bitwise() {
    restarts_from_every_checkpoint("coupled", COUPLED);
}

/// [`COUPLED`] over 2,000 steps with the gas responding over each step
/// (`fluid_response = "local"`): the gas's last-step rate it responds from
/// is written to every checkpoint, so restarts continue bitwise.
#[test]
fn restarts_with_the_local_fluid_response_from_every_checkpoint_are_bitwise() {
    let case = COUPLED
        .replace("steps = 8000", "steps = 2000")
        .replace(
            "body_force = \"fluid\"",
            "body_force = \"fluid\"\nfluid_response = \"local\"",
        )
        .replace("checkpoint_every = 2000", "checkpoint_every = 500");
    assert!(case.contains("fluid_response") && case.contains("steps = 2000"));
    restarts_from_every_checkpoint("local response", &case);
}

/// The (step, time) rows of a run's monitor.
fn monitor_times(dir: &Path) -> Vec<(u64, f64)> {
    let text = std::fs::read_to_string(dir.join("monitor.csv")).unwrap();
    text.lines()
        .skip(1)
        .map(|l| {
            let mut f = l.split(',');
            (f.next().unwrap().parse().unwrap(), f.next().unwrap().parse().unwrap())
        })
        .collect()
}

#[test]
fn a_refused_step_keeps_the_state_and_the_run_continues_with_a_new_step() {
    // A fixed step between the viscous limit at t = 0 (0.015727) and its
    // lows over the first steps (0.015717 at step 4): accepted at the
    // start, refused once αf has moved.
    let fixed = CASE.replace("cfl = 0.5", "dt = 0.015722");
    let d = Dir::new(&fixed);
    let o = d.try_run("src", &["--steps", "300", "--threads", "2"]);
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert_eq!(err.trim_end().lines().count(), 1, "not one line: {err}");
    assert!(err.contains("exceeds the stability limit"), "{err}");
    assert!(err.contains("--new-time-step"), "{err}");
    let dir = d.run_dir("src");
    let kept = checkpoint::list(&dir).pop().expect("a checkpoint at the refusal");
    assert!(err.contains(&kept.display().to_string()), "{err}");
    let at = state(&kept);
    assert!(at.step > 0 && at.step < 300, "refused at step {}", at.step);
    // The kept state is the one a run that stops at that step ends with:
    // the refusal moved nothing.
    d.run("ref", &["--steps", &at.step.to_string(), "--threads", "2"]);
    let end = checkpoint::list(&d.run_dir("ref")).pop().unwrap();
    same_state(&state(&end), &at, "kept at the refusal");

    let dir_s = dir.display().to_string();
    let variant = |name: &str, text: String| {
        let p = d.0.path().join(name);
        std::fs::write(&p, text).unwrap();
        p.display().to_string()
    };
    let restart = |case: &str, extra: &[&str]| {
        let mut a = vec!["run", case, "--out", dir_s.as_str(), "-q", "--restart", dir_s.as_str()];
        a.extend_from_slice(extra);
        cli(&a)
    };
    let one_line_error = |o: &std::process::Output, want: &str| {
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(1), "{err}");
        assert_eq!(err.trim_end().lines().count(), 1, "not one line: {err}");
        assert!(err.contains(want), "expected '{want}' in: {err}");
    };
    let dt = 0.012;
    let small = variant("small.toml", small_with(&fixed, dt));
    // Without the flag another step is another case; other physics than
    // the step, or the same step, are refused with the flag, naming why.
    one_line_error(&restart(&small, &[]), "another case");
    let other = variant(
        "other.toml",
        small_with(&fixed, dt).replace("restitution = 0.9", "restitution = 0.8"),
    );
    one_line_error(&restart(&other, &["--new-time-step"]), "beyond [time] dt and cfl");
    one_line_error(
        &restart(&d.case(), &["--new-time-step"]),
        "restart without --new-time-step",
    );
    // With it the run goes on from the kept step on the grid
    // t = t_k + (n − k) dt, every row exactly, and says that the step changed.
    let k = at.step;
    let until = (k + 25).to_string();
    let o = restart(&small, &["--new-time-step", "--steps", &until]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(err.contains(&format!("the step changes at step {k}")), "{err}");
    let rows = monitor_times(&dir);
    let after: Vec<_> = rows.iter().filter(|(n, _)| *n > k).collect();
    assert!(after.len() >= 8, "{rows:?}");
    for (n, t) in after {
        assert_eq!(*t, at.time + (n - k) as f64 * dt, "step {n}");
    }
    // A plain restart of the continued run (its case.toml now the new
    // step's) from its last checkpoint before the end is bit for bit.
    let last = checkpoint::list(&dir).pop().unwrap();
    let mid = checkpoint::list(&dir)
        .into_iter()
        .rfind(|p| state(p).step > k && state(p).step < k + 25)
        .expect("a checkpoint between the restart and the end");
    let want = state(&last);
    let o = cli(&["run", "--restart", &mid.display().to_string(), "-q", "--steps", &until]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    same_state(&want, &state(&last), "restart after the step change");
}

/// `case` with its fixed step replaced by `dt`.
fn small_with(case: &str, dt: f64) -> String {
    case.replace("dt = 0.015722", &format!("dt = {dt}"))
}

/// The `stats/` tables of a run directory, by name.
fn stats_tables(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut v: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .map(|p| {
            (
                p.file_name().unwrap().to_string_lossy().into_owned(),
                std::fs::read(&p).unwrap(),
            )
        })
        .collect();
    v.sort();
    v
}

#[test]
fn statistics_started_again_at_a_restart_are_a_run_sampled_from_there() {
    // A run sampled from the start to step 20; restarted from its step-10
    // checkpoint with the statistics started again and statistics_start
    // moved past step 10: its tables are, byte for byte, those of a run
    // sampled from that start alone (the statistics do not act on the
    // flow), and the tables it replaced are kept.
    let d = Dir::new(CASE);
    d.run("src", &["--steps", "20", "--threads", "2"]);
    let dir = d.run_dir("src");
    let before = stats_tables(&dir.join("stats"));
    let at10 = state(&dir.join("checkpoints/000000010.h5"));
    assert!(at10.statistics_samples > 0);
    let start = at10.time + 0.5 * at10.dt;
    let later = CASE.replace("[output]\n", &format!("[output]\nstatistics_start = {start}\n"));
    let p = d.0.path().join("later.toml");
    std::fs::write(&p, &later).unwrap();
    let (case, dir_s) = (p.display().to_string(), dir.display().to_string());
    let ck = dir.join("checkpoints/000000010.h5").display().to_string();
    let o = cli(&[
        "run",
        &case,
        "--out",
        &dir_s,
        "-q",
        "--restart",
        &ck,
        "--reset-statistics",
        "--steps",
        "20",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let reference = Dir::new(&later);
    reference.run("ref", &["--steps", "20", "--threads", "2"]);
    let want = stats_tables(&reference.run_dir("ref").join("stats"));
    assert!(!want.is_empty());
    assert_eq!(stats_tables(&dir.join("stats")), want, "the restarted statistics");
    assert_eq!(
        stats_tables(&dir.join("stats-replaced-at-000000010")),
        before,
        "the tables replaced"
    );
    assert_ne!(
        before, want,
        "the two windows must differ for this test to mean anything"
    );
}
