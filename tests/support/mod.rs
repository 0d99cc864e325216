//! Helpers for the workspace-level integration tests: where the built
//! binary and plugins are, temporary cases, running them, reading outputs.
//!
//! The tests load the *built* cdylib plugins. Plain `cargo test` does not
//! build cdylibs: run `scripts/test`, which builds the workspace first.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use mesoflow::loader::Search;
use mesoflow::run::{run, RunOptions, RunReport};

/// `target/<profile>` of the running test (its executable is in `deps/`).
pub fn target_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    exe.parent()
        .and_then(Path::parent)
        .expect("test executable in target/<profile>/deps")
        .to_path_buf()
}

fn require(path: PathBuf) -> PathBuf {
    assert!(
        path.exists(),
        "{} is missing: build the workspace first (scripts/test does; plain `cargo test` builds no cdylibs)",
        path.display()
    );
    path
}

/// The built `mesoflow` binary.
pub fn bin() -> PathBuf {
    require(target_dir().join(format!("mesoflow{}", std::env::consts::EXE_SUFFIX)))
}

/// A built fixture or plugin library by crate name (`fixture-panic`).
pub fn library(crate_name: &str) -> PathBuf {
    require(target_dir().join(format!(
        "{}{}{}",
        std::env::consts::DLL_PREFIX,
        crate_name.replace('-', "_"),
        std::env::consts::DLL_SUFFIX
    )))
}

/// The default plugins, as the binary would find them, and nothing else.
pub fn search() -> Search {
    require(target_dir().join(format!(
        "{}mesoflow_stokes_drag{}",
        std::env::consts::DLL_PREFIX,
        std::env::consts::DLL_SUFFIX
    )));
    Search {
        default_dirs: vec![target_dir()],
        plugin_path: None,
        files: Vec::new(),
    }
}

/// As the `mesoflow` binary does: no HDF5 file locks (outputs are written
/// under a temporary name and renamed). Must precede the first HDF5 call.
pub fn no_hdf5_file_locks() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| std::env::set_var("HDF5_USE_FILE_LOCKING", "FALSE"));
}

/// A temporary directory holding a case file.
pub struct TempCase {
    /// The directory (removed on drop).
    pub dir: tempfile::TempDir,
    /// The case file.
    pub file: PathBuf,
}

impl TempCase {
    /// Write `text` as `case.toml` in a new temporary directory.
    pub fn new(text: &str) -> TempCase {
        no_hdf5_file_locks();
        let dir = tempfile::tempdir().expect("temp dir");
        let file = dir.path().join("case.toml");
        std::fs::write(&file, text).expect("write case");
        TempCase { dir, file }
    }

    /// The run directory used by [`TempCase::run`].
    pub fn out(&self) -> PathBuf {
        self.dir.path().join("run")
    }

    /// Run the case with the `mesoflow` binary on 1 and on 2 threads;
    /// returns the two run directories.
    pub fn run_on_one_and_two_threads(&self) -> [PathBuf; 2] {
        ["1", "2"].map(|t| {
            let out = self.dir.path().join(format!("t{t}"));
            let o = cli(&[
                "run",
                &self.file.display().to_string(),
                "--out",
                &out.display().to_string(),
                "--threads",
                t,
                "-q",
            ]);
            assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
            out
        })
    }

    /// Run the case in-process with the default plugins.
    pub fn run(&self, threads: usize) -> anyhow::Result<RunReport> {
        run(&RunOptions {
            case: self.file.clone(),
            out: Some(self.out()),
            threads: Some(threads),
            overwrite: true,
            quiet: true,
            search: Some(search()),
            ..Default::default()
        })
    }
}

/// Run the `mesoflow` binary with `args` (no plugin path from the
/// environment).
pub fn cli(args: &[&str]) -> Output {
    let mut c = Command::new(bin());
    c.args(args).env_remove("MESOFLOW_PLUGIN_PATH");
    // Not a rank, should the suite itself run under a launcher.
    for v in mesoflow::parallel::Launch::VARIABLES {
        c.env_remove(v);
    }
    c.output().expect("run mesoflow")
}

/// A built binary of the workspace by name (`mesoflow-mpi-probe`).
pub fn program(name: &str) -> PathBuf {
    require(target_dir().join(format!("{name}{}", std::env::consts::EXE_SUFFIX)))
}

/// `mpirun -np N PROGRAM ARGS` as a test harness runs it here: as root and
/// with more ranks than this machine's two cores (Open MPI refuses both
/// unless told). `scripts/ensure-deps` installs Open MPI.
pub fn mpirun(np: usize, program: &Path, args: &[&str]) -> Output {
    mpirun_command(np, program, args)
        .output()
        .expect("run mpirun (Open MPI: scripts/ensure-deps installs it)")
}

/// The command [`mpirun`] runs, to spawn it instead ([`spawn_mpirun`])
/// and signal or time it.
pub fn mpirun_command(np: usize, program: &Path, args: &[&str]) -> Command {
    let mut c = Command::new("mpirun");
    c.arg("-np")
        .arg(np.to_string())
        .arg(program)
        .args(args)
        .env("OMPI_ALLOW_RUN_AS_ROOT", "1")
        .env("OMPI_ALLOW_RUN_AS_ROOT_CONFIRM", "1")
        .env("OMPI_MCA_rmaps_base_oversubscribe", "1")
        .env_remove("MESOFLOW_PLUGIN_PATH");
    c
}

/// [`mpirun_command`] started, stdout dropped, stderr piped (for
/// [`finish_within`]).
pub fn spawn_mpirun(mut c: Command) -> std::process::Child {
    c.stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("run mpirun (Open MPI: scripts/ensure-deps installs it)")
}

/// Wait for `child` at most `limit` from `since` (then kill it and fail
/// with `hang`); its exit status and stderr.
pub fn finish_within(
    mut child: std::process::Child,
    since: std::time::Instant,
    limit: std::time::Duration,
    hang: &str,
) -> (std::process::ExitStatus, String) {
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if since.elapsed() > limit {
            let _ = child.kill();
            panic!("{hang}");
        }
        std::thread::sleep(std::time::Duration::from_millis(50));
    };
    let mut err = String::new();
    std::io::Read::read_to_string(&mut child.stderr.take().unwrap(), &mut err).unwrap();
    (status, err)
}

/// The monitor as (header, rows of text fields).
pub fn monitor(dir: &Path) -> (Vec<String>, Vec<Vec<String>>) {
    let text = std::fs::read_to_string(dir.join("monitor.csv")).expect("monitor.csv");
    let mut lines = text.lines();
    let header: Vec<String> = lines.next().expect("header").split(',').map(str::to_string).collect();
    let rows = lines.map(|l| l.split(',').map(str::to_string).collect()).collect();
    (header, rows)
}

/// One numeric column of the monitor.
pub fn column(dir: &Path, name: &str) -> Vec<f64> {
    let (h, rows) = monitor(dir);
    let i = h
        .iter()
        .position(|c| c == name)
        .unwrap_or_else(|| panic!("no monitor column {name} in {h:?}"));
    rows.iter().map(|r| r[i].parse::<f64>().expect("number")).collect()
}

/// The snapshot files `RUN/SUB/NNNNNN.h5` of a run (`SUB`: `fields` or
/// `particles`), in order.
pub fn snapshots(dir: &Path, sub: &str) -> Vec<PathBuf> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir.join(sub))
        .unwrap_or_else(|e| panic!("{}: {e}", dir.join(sub).display()))
        .map(|e| e.expect("entry").path())
        .filter(|p| p.extension().is_some_and(|e| e == "h5"))
        .collect();
    files.sort();
    files
}

/// The fields of the last `fields/NNNNNN.h5` of a run: (name → values, shape).
pub fn last_fields(dir: &Path, name: &str) -> (Vec<f64>, Vec<usize>) {
    let files = snapshots(dir, "fields");
    let f = hdf5::File::open(files.last().expect("a snapshot")).expect("open");
    let ds = f.dataset(name).expect("dataset");
    (ds.read_raw::<f64>().expect("read"), ds.shape())
}

/// A scene and host for calling a model directly, outside a run.
pub fn scene(cells: [usize; 3], spacing: [f64; 3], d_p: f64) -> mesoflow_abi::SceneV1 {
    mesoflow_abi::SceneV1 {
        rho_p: 1000.0,
        rho_f: 1.0,
        nu: d_p,
        d_p,
        tau_p: 1.0,
        gravity: [-1.0, 0.0, 0.0],
        volume_fraction: 0.01,
        n_particles: 0,
        time_step: 0.0,
        mesh: mesoflow_abi::MeshV1 {
            cells,
            spacing,
            origin: [0.0; 3],
        },
    }
}

/// The default plugins' registry.
pub fn registry() -> mesoflow::Registry {
    mesoflow::Registry::load(search()).expect("default plugins load")
}

/// A filter model from the default plugins, configured by `config` (TOML).
pub fn filter(reg: &mesoflow::Registry, config: &str, scene: mesoflow_abi::SceneV1) -> mesoflow_abi::FilterV1Box {
    let setup = mesoflow_abi::ModelSetupV3::new(config, scene, mesoflow::host::host(2));
    match reg.new_filter("gaussian", &setup) {
        Ok((f, _)) => f,
        Err(e) => panic!("filter: {e:?}"),
    }
}

/// Apply a filter to one field.
pub fn apply(f: &mesoflow_abi::FilterV1Box, field: &mut [f64]) {
    match f.apply(field.into(), 1) {
        abi_stable::std_types::RResult::ROk(()) => {}
        abi_stable::std_types::RResult::RErr(e) => panic!("filter failed: {}", e.message),
    }
}

/// The smallest case that runs: 8 particles in gas at rest, 3 steps (the
/// base the refusal and bad-input tests edit).
pub const TINY_CASE: &str = r#"[scene]
units = "dimensionless"
density_ratio = 1000.0
reynolds = 1.0
n_particles = 8
domain = [1.0, 1.0, 1.0]

[mesh]
cells = [4, 4, 4]

[time]
dt = 0.1
steps = 3

[fluid]
model = "prescribed"

[drag]
model = "stokes"
"#;

/// The tiny case with the `nan-fluid` fixture, whose x-velocity turns NaN
/// at linear cell 37 of 4 x 4 x 4 ((1, 1, 2)) at step 3, run for 10
/// steps, with `extra` appended.
pub fn nan_fluid_case(extra: &str) -> TempCase {
    assert!(TINY_CASE.contains("steps = 3") && TINY_CASE.contains("model = \"prescribed\""));
    TempCase::new(&format!(
        "plugins = [\"{}\"]\n{}\n{extra}\n",
        library("fixture-nan").display(),
        TINY_CASE.replace("steps = 3", "steps = 10").replace(
            "model = \"prescribed\"",
            "model = \"nan-fluid\"\ncell = 37\nat_step = 3"
        )
    ))
}

/// `[scene]` and `[mesh]` of two unit spheres (d = 1, m = 1, SI) in a 10³
/// box of 5³ cells, no gravity: the binary-collision cases (particles from
/// a file, a prescribed fluid, no drag).
pub const UNIT_PAIR_SCENE: &str = r#"[scene]
units = "si"
rho_p = 1.909859317102744   # 6/π: m = 1 for d = 1
rho_f = 1.0
d_p = 1.0
nu = 1.0
g = 0.0
n_particles = 2
domain = [10.0, 10.0, 10.0]
gravity_direction = [0.0, 0.0, 0.0]
[mesh]
cells = [5, 5, 5]
"#;

/// Two unit spheres (d = 1, m = 1) in a 10³ box, no gas forces, no
/// gravity, from the rows `x,y,z,u,v,w` given; a particle snapshot every step.
pub fn pair_case(rows: &str, integrator: &str, collisions: &str, steps: u64, dt: f64) -> TempCase {
    let c = TempCase::new(&format!(
        r#"
{scene}[time]
dt = {dt}
steps = {steps}
[particles]
arrangement = "file"
file = "pair.csv"
integrator = "{integrator}"
[fluid]
model = "prescribed"
[collisions]
model = "soft-sphere"
{collisions}
[output]
particles_every = 1
"#,
        scene = UNIT_PAIR_SCENE
    ));
    std::fs::write(c.dir.path().join("pair.csv"), format!("x,y,z,u,v,w\n{rows}")).unwrap();
    c
}

/// Positions and velocities of particle `id` in every snapshot.
pub fn track(c: &TempCase, id: u64) -> Vec<([f64; 3], [f64; 3])> {
    let mut files: Vec<_> = std::fs::read_dir(c.out().join("particles"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "h5"))
        .collect();
    files.sort();
    files
        .iter()
        .map(|f| {
            let h = hdf5::File::open(f).unwrap();
            let ids = h.dataset("id").unwrap().read_raw::<u64>().unwrap();
            let k = ids.iter().position(|&i| i == id).unwrap();
            let x = h.dataset("position").unwrap().read_raw::<f64>().unwrap();
            let v = h.dataset("velocity").unwrap().read_raw::<f64>().unwrap();
            (
                [x[3 * k], x[3 * k + 1], x[3 * k + 2]],
                [v[3 * k], v[3 * k + 1], v[3 * k + 2]],
            )
        })
        .collect()
}

/// The golden reference's case (`tests/golden.rs`, `tests/mpi.rs`):
/// 16³ cells, ~3,300 particles with an initial fluctuation (contacts from
/// the first step), friction (tangential history), the Gaussian filter,
/// the `cit` statistics every second step from the start.
pub const GOLDEN_CASE: &str = r#"
name = "golden"

[scene]
units = "dimensionless"
density_ratio = 1000.0
reynolds = 1.0
volume_fraction = 0.01
domain = [1.0, 1.0, 1.0]
gravity_direction = [-1.0, 0.0, 0.0]

[mesh]
cells = [16, 16, 16]

[time]
cfl = 0.5
steps = 40

[particles]
arrangement = "random"
seed = 11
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
block = 4
adaptive_particles = 200
adaptive_every = 2
euler_stride = 4

[output]
monitor_every = 1
fields_every = 20
particles_every = 20
statistics_every = 2
statistics_start = 0.0
"#;

/// 64-bit FNV-1a: a digest of bytes that is the same on every machine.
pub fn fnv(bytes: impl IntoIterator<Item = u8>) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// Every dataset of an HDF5 file, by name, as the bits of its values.
pub fn h5_digest(path: &Path) -> u64 {
    let f = hdf5::File::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut names = f.member_names().expect("members");
    names.sort();
    let mut bytes = Vec::new();
    for n in names {
        let Ok(ds) = f.dataset(&n) else { continue };
        bytes.extend(n.bytes());
        let values: Vec<f64> = match ds.read_raw::<f64>() {
            Ok(v) => v,
            Err(_) => ds
                .read_raw::<u64>()
                .expect("f64 or u64 dataset")
                .into_iter()
                .map(|v| v as f64)
                .collect(),
        };
        for v in values {
            bytes.extend(v.to_bits().to_le_bytes());
        }
    }
    fnv(bytes)
}

/// The digests of a run directory: the monitor, every statistics table,
/// the last field and particle snapshots.
pub fn golden_digests(dir: &Path) -> Vec<(String, u64)> {
    let mut out = vec![(
        "monitor.csv".to_string(),
        fnv(std::fs::read(dir.join("monitor.csv")).expect("monitor")),
    )];
    let mut tables: Vec<_> = std::fs::read_dir(dir.join("stats"))
        .expect("stats/")
        .map(|e| e.expect("entry").path())
        .filter(|p| p.extension().is_some_and(|e| e == "csv"))
        .collect();
    tables.sort();
    for t in tables {
        let name = format!("stats/{}", t.file_name().unwrap().to_string_lossy());
        out.push((name, fnv(std::fs::read(&t).expect("table"))));
    }
    for sub in ["fields", "particles"] {
        let last = snapshots(dir, sub).pop().expect("a snapshot");
        let name = format!("{sub}/{}", last.file_name().unwrap().to_string_lossy());
        out.push((name, h5_digest(&last)));
    }
    out
}
