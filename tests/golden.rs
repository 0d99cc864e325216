//! The golden reference: digests of a short run that is two-way coupled,
//! colliding with friction, filtered and sampled by the `cit` statistics,
//! committed in `tests/golden/reference.txt` and checked bitwise.
//!
//! The other bitwise tests compare runs with each other (thread counts,
//! restarts); a change that alters every run alike passes them. This one
//! pins the numbers themselves: a refactoring keeps every digest; a change
//! that alters round-off on purpose regenerates the file
//! (`MESOFLOW_GOLDEN_UPDATE=1 cargo test --release --test golden`) in a
//! commit of its own that says why.

use std::path::Path;

use mesoflow_suite::{snapshots, TempCase};

/// 16³ cells, ~3,300 particles with an initial fluctuation (contacts from
/// the first step), friction (tangential history), the Gaussian filter,
/// the `cit` statistics every second step from the start.
const CASE: &str = r#"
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
fn fnv(bytes: impl IntoIterator<Item = u8>) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// Every dataset of an HDF5 file, by name, as the bits of its values.
fn h5_digest(path: &Path) -> u64 {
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
fn digests(dir: &Path) -> Vec<(String, u64)> {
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

#[test]
fn the_golden_run_matches_its_committed_digests_bitwise() {
    let case = TempCase::new(CASE);
    case.run(2).expect("golden run");
    let got = digests(&case.out());
    let text: String = got.iter().map(|(n, d)| format!("{n} {d:016x}\n")).collect();
    let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden/reference.txt");
    if std::env::var_os("MESOFLOW_GOLDEN_UPDATE").is_some() {
        std::fs::create_dir_all(file.parent().unwrap()).expect("tests/golden/");
        std::fs::write(&file, &text).expect("write reference");
        return;
    }
    let want = std::fs::read_to_string(&file).expect("tests/golden/reference.txt");
    let differ: Vec<&str> = want
        .lines()
        .zip(text.lines())
        .filter(|(a, b)| a != b)
        .map(|(a, _)| a.split(' ').next().unwrap_or(a))
        .collect();
    assert!(
        want == text,
        "the golden run differs from tests/golden/reference.txt in: {differ:?}\n\
         (an intended change of round-off regenerates it with MESOFLOW_GOLDEN_UPDATE=1, in its own commit)\nnow:\n{text}"
    );
}
