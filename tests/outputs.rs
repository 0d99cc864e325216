//! The run directory: results independent of the thread count (bitwise),
//! XDMF files that reference datasets that exist with the declared shapes,
//! and the `case.toml` / `summary.json` contracts.

use std::path::Path;

use mesoflow_suite::{column, monitor, TempCase};

/// Random particles with velocity fluctuations in a Taylor–Green vortex:
/// interpolation, drag and the sort all matter; 20 000 particles span
/// several parallel chunks.
fn case(integrator: &str) -> String {
    format!(
        r#"name = "tg-particles"
[scene]
units = "dimensionless"
density_ratio = 1000.0
reynolds = 1.0
n_particles = 20000
domain = [2.0, 2.0, 1.0]
[mesh]
cells = [16, 16, 8]
[time]
dt = 0.05
steps = 12
[particles]
fluctuation = 0.3
integrator = "{integrator}"
[fluid]
model = "prescribed"
flow = "taylor-green"
amplitude = 2.0
[drag]
model = "stokes"
[output]
fields_every = 6
particles_every = 4
"#
    )
}

fn datasets(file: &Path) -> Vec<(String, Vec<u8>)> {
    let f = hdf5::File::open(file).expect("open snapshot");
    let mut out = Vec::new();
    for name in f.member_names().expect("members") {
        let ds = f.dataset(&name).expect("dataset");
        let bytes: Vec<u8> = if name == "id" {
            ds.read_raw::<u64>()
                .unwrap()
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect()
        } else {
            ds.read_raw::<f64>()
                .unwrap()
                .iter()
                .flat_map(|v| v.to_bits().to_le_bytes())
                .collect()
        };
        out.push((name, bytes));
    }
    let t: f64 = f.attr("time").unwrap().read_scalar().unwrap();
    out.push(("time".into(), t.to_bits().to_le_bytes().to_vec()));
    out
}

#[test]
fn one_and_two_threads_give_bitwise_identical_outputs() {
    for integrator in ["exponential", "rk2"] {
        let c = TempCase::new(&case(integrator));
        let [a, b] = c.run_on_one_and_two_threads();
        let ma = std::fs::read(a.join("monitor.csv")).unwrap();
        let mb = std::fs::read(b.join("monitor.csv")).unwrap();
        assert!(ma == mb, "{integrator}: monitor.csv differs between 1 and 2 threads");
        let mut compared = 0;
        for sub in ["particles", "fields"] {
            let mut names: Vec<_> = std::fs::read_dir(a.join(sub))
                .unwrap()
                .map(|e| e.unwrap().file_name())
                .collect();
            names.sort();
            assert!(names.len() >= 3, "{sub}: {names:?}");
            for n in names {
                let (da, db) = (datasets(&a.join(sub).join(&n)), datasets(&b.join(sub).join(&n)));
                assert!(da == db, "{integrator}: {sub}/{n:?} differs between 1 and 2 threads");
                compared += 1;
            }
        }
        assert!(compared >= 6);
        // The particles did move through the vortex (the comparison is not vacuous).
        let (_, rows) = monitor(&a);
        assert_eq!(rows.len(), 13);
    }
}

/// `"a:/b"` of an XDMF HDF data item.
fn split_ref(text: &str) -> (&str, &str) {
    let (f, d) = text.trim().split_once(":/").expect("file:/dataset");
    (f, d)
}

#[test]
fn xdmf_references_datasets_with_the_declared_shapes_and_times() {
    let c = TempCase::new(&case("exponential"));
    c.run(2).expect("run");
    let out = c.out();
    let mut checked = 0;
    for (xdmf, expect_grids) in [("fields.xdmf", 3), ("particles.xdmf", 4)] {
        let text = std::fs::read_to_string(out.join(xdmf)).unwrap();
        let doc = roxmltree::Document::parse(&text).expect("well-formed XDMF");
        let grids: Vec<_> = doc
            .descendants()
            .filter(|n| n.has_tag_name("Grid") && n.attribute("GridType") == Some("Uniform"))
            .collect();
        assert_eq!(grids.len(), expect_grids, "{xdmf}");
        for g in grids {
            let time: f64 = g
                .children()
                .find(|n| n.has_tag_name("Time"))
                .and_then(|n| n.attribute("Value"))
                .unwrap()
                .parse()
                .unwrap();
            let mut files = std::collections::BTreeSet::new();
            for item in g
                .descendants()
                .filter(|n| n.has_tag_name("DataItem") && n.attribute("Format") == Some("HDF"))
            {
                let dims: Vec<usize> = item
                    .attribute("Dimensions")
                    .unwrap()
                    .split_whitespace()
                    .map(|d| d.parse().unwrap())
                    .collect();
                let (file, name) = split_ref(item.text().unwrap());
                let f = hdf5::File::open(out.join(file)).unwrap_or_else(|e| panic!("{xdmf}: {file}: {e}"));
                let ds = f
                    .dataset(name)
                    .unwrap_or_else(|e| panic!("{xdmf}: {file}:/{name}: {e}"));
                assert_eq!(ds.shape(), dims, "{xdmf}: {file}:/{name}");
                files.insert(file.to_string());
                checked += 1;
            }
            for file in files {
                let f = hdf5::File::open(out.join(&file)).unwrap();
                let t: f64 = f.attr("time").unwrap().read_scalar().unwrap();
                assert_eq!(t, time, "{xdmf}: {file}: time attribute");
            }
            if let Some(topo) = g.children().find(|n| n.has_tag_name("Topology")) {
                if topo.attribute("TopologyType") == Some("3DCoRectMesh") {
                    assert_eq!(topo.attribute("Dimensions"), Some("9 17 17"));
                } else {
                    assert_eq!(topo.attribute("NumberOfElements"), Some("20000"));
                }
            }
        }
    }
    assert_eq!(checked, 3 * 3 + 4 * 4);
}

#[test]
fn case_toml_records_every_resolved_value() {
    let c = TempCase::new(&case("exponential"));
    c.run(1).expect("run");
    let text = std::fs::read_to_string(c.out().join("case.toml")).unwrap();
    let t: toml::Table = toml::from_str(&text).unwrap();
    let d = t["derived"].as_table().unwrap();
    for k in [
        "tau_p",
        "d_p",
        "g",
        "gravity_direction",
        "rho_p",
        "rho_f",
        "nu",
        "L",
        "volume_fraction",
        "n_particles",
        "mass_loading",
    ] {
        assert!(d.contains_key(k), "[derived] lacks {k}");
    }
    // τp = ρp dp²/(18 ρf ν) and Re = τp g dp/ν from the recorded values.
    let f = |k: &str| d[k].as_float().unwrap();
    assert!((f("rho_p") * f("d_p").powi(2) / (18.0 * f("rho_f") * f("nu")) - f("tau_p")).abs() < 1e-14);
    assert!((f("tau_p") * f("g") * f("d_p") / f("nu") - 1.0).abs() < 1e-14);
    assert_eq!(d["n_particles"].as_integer(), Some(20000));
    // Defaults are filled in, plugin defaults included.
    assert_eq!(t["time"]["cfl"].as_float(), Some(0.5));
    assert_eq!(t["fluid"]["hydrostatic"].as_bool(), Some(false));
    assert_eq!(t["particles"]["seed"].as_integer(), Some(1));
    // The recorded case runs again and gives the same monitor.
    let again = TempCase::new(&text);
    again.run(1).expect("case.toml runs");
    assert_eq!(
        std::fs::read(c.out().join("monitor.csv")).unwrap(),
        std::fs::read(again.out().join("monitor.csv")).unwrap()
    );
}

#[test]
fn summary_has_per_stage_times_and_final_monitors() {
    let c = TempCase::new(&case("exponential"));
    c.run(1).expect("run");
    let s: serde_json::Value = serde_json::from_slice(&std::fs::read(c.out().join("summary.json")).unwrap()).unwrap();
    assert_eq!(s["status"], "completed");
    assert_eq!(s["steps"], 12);
    for stage in [
        "interpolate",
        "forces",
        "collide",
        "advance",
        "project",
        "body_force",
        "fluid",
        "sample",
    ] {
        assert!(s["stages"][stage]["total_s"].as_f64().is_some(), "stage {stage}");
    }
    let up = s["final"]["up_mean_x"].as_f64().unwrap();
    let (h, rows) = monitor(&c.out());
    let i = h.iter().position(|c| c == "up_mean_x").unwrap();
    assert_eq!(up, rows.last().unwrap()[i].parse::<f64>().unwrap());
}

#[test]
fn stationarity_is_declared_where_the_windowed_means_stop_drifting() {
    // Settling from rest: the mean velocity along gravity is 1 − e^(−t)
    // (exact integrator). With a window of 1 τp and a tolerance of 1e-3,
    // the halves' means first differ by less than 1e-3 at the time the
    // same sampling of the analytic curve predicts.
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/cases/settling.toml"))
        .unwrap()
        .replace("end = 5.0", "end = 10.0")
        .replace(
            "[output]",
            "[output]\nstationarity_window = 1.0\nstationarity_tolerance = 1e-3",
        );
    let c = TempCase::new(&text);
    c.run(1).expect("run");
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(c.out().join("summary.json")).unwrap()).unwrap();
    let since = s["stationary_since"].as_f64().expect("stationary");
    // The same test on v(t) = 1 − e^(−t) sampled every Δt = 0.05.
    let dt = 0.05;
    let v = |k: usize| 1.0 - (-(k as f64) * dt).exp();
    let expected = (20..=200)
        .find(|&k| {
            let (t, t0) = (k as f64 * dt, (k - 20) as f64 * dt);
            let mid = 0.5 * (t0 + t);
            let (mut a, mut b) = (Vec::new(), Vec::new());
            for j in k - 20..=k {
                if (j as f64 * dt) < mid {
                    a.push(v(j))
                } else {
                    b.push(v(j))
                }
            }
            let (m1, m2) = (
                a.iter().sum::<f64>() / a.len() as f64,
                b.iter().sum::<f64>() / b.len() as f64,
            );
            (m2 - m1).abs() / m1.abs().max(m2.abs()) < 1e-3
        })
        .unwrap() as f64
        * dt;
    eprintln!("stationary since {since} (expected {expected})");
    assert!((since - expected).abs() < 1e-9, "{since} vs {expected}");
    assert_eq!(s["stationary"], serde_json::Value::Bool(true));
    let st = column(&c.out(), "stationary");
    assert_eq!(st[st.len() - 1], 1.0);
    assert_eq!(st[0], 0.0);
}

/// The monitor's row of step 0 holds the fluid's own columns too, from the
/// initial state: a Taylor–Green vortex u = U sin(ax) cos(by), v = −U
/// cos(ax) sin(by) on a square box has the mean kinetic energy U²/4
/// exactly on the staggered mesh (sums of sin² over whole periods), no
/// divergence, and a CFL of U Δt/h.
#[test]
fn the_monitors_first_row_holds_the_fluids_initial_state() {
    let c = TempCase::new(
        r#"name = "tg-row0"
[scene]
units = "dimensionless"
density_ratio = 1000.0
reynolds = 1.0
n_particles = 100
domain = [1.0, 1.0, 1.0]
[mesh]
cells = [16, 16, 4]
[time]
dt = 0.001
steps = 2
[coupling]
mode = "two-way"
[fluid]
model = "vfns"
initial = "taylor-green"
amplitude = 2.0
[drag]
model = "stokes"
"#,
    );
    c.run(1).expect("run");
    let (h, rows) = monitor(&c.out());
    let row0 = &rows[0];
    for (name, v) in h.iter().zip(row0) {
        // Text, and the drift of windowed means, which has no window yet.
        if name == "dt_source" || name == "stationarity_drift" {
            continue;
        }
        let x: f64 = v.parse().unwrap_or_else(|_| panic!("{name} = {v}"));
        assert!(x.is_finite(), "row 0: {name} = {v}");
    }
    let at = |name: &str| -> f64 { row0[h.iter().position(|c| c == name).unwrap()].parse().unwrap() };
    let (u, dt, h_cell) = (2.0, 0.001, 1.0 / 16.0);
    assert!((at("fluid_ke") - u * u / 4.0).abs() < 1e-12, "ke {}", at("fluid_ke"));
    assert!(at("fluid_max_div_error") < 1e-10, "div {}", at("fluid_max_div_error"));
    // The largest face velocity is U times the largest |sin(ax) cos(by)| on
    // the mesh (at x = h·4, y = (j + ½) h: cos(π/16) for 16 cells).
    let peak = u * (std::f64::consts::PI / 16.0).cos();
    assert!(
        (at("fluid_cfl") - peak * dt / h_cell).abs() < 1e-12,
        "cfl {}",
        at("fluid_cfl")
    );
}

#[test]
fn particle_snapshots_hold_each_particle_in_the_row_of_its_id() {
    // The particles are sorted by cell as they move (the array's order is
    // not the ids'), yet each snapshot writes row i for particle i: the
    // `id` dataset is 0, 1, ..., n - 1, and a row moves between two
    // snapshots no farther than its particle can (the largest speed at
    // either snapshot times the time between them, twice over for the
    // change of speed in between; the periodic box's nearest image).
    let c = TempCase::new(&case("exponential"));
    c.run(2).expect("run");
    let snaps = mesoflow_suite::snapshots(&c.out(), "particles");
    assert_eq!(snaps.len(), 4, "{snaps:?}");
    let read = |p: &Path, name: &str| {
        hdf5::File::open(p)
            .unwrap()
            .dataset(name)
            .unwrap()
            .read_raw::<f64>()
            .unwrap()
    };
    for s in &snaps {
        let ids = hdf5::File::open(s)
            .unwrap()
            .dataset("id")
            .unwrap()
            .read_raw::<u64>()
            .unwrap();
        assert!(
            ids.iter().copied().eq(0..20000u64),
            "{}: ids not in row order",
            s.display()
        );
    }
    let domain = [2.0, 2.0, 1.0];
    let mut moved = 0;
    for w in snaps.windows(2) {
        let (xa, xb) = (read(&w[0], "position"), read(&w[1], "position"));
        let (va, vb) = (read(&w[0], "velocity"), read(&w[1], "velocity"));
        let speed = |v: &[f64]| {
            v.chunks(3)
                .map(|u| (u[0] * u[0] + u[1] * u[1] + u[2] * u[2]).sqrt())
                .fold(0.0, f64::max)
        };
        let reach = 2.0 * speed(&va).max(speed(&vb)) * 4.0 * 0.05;
        for (a, b) in xa.chunks(3).zip(xb.chunks(3)) {
            let d2: f64 = (0..3)
                .map(|k| {
                    let d = (b[k] - a[k]).rem_euclid(domain[k]);
                    d.min(domain[k] - d).powi(2)
                })
                .sum();
            assert!(
                d2.sqrt() <= reach,
                "a row moved {} between snapshots, beyond {reach}",
                d2.sqrt()
            );
            moved += usize::from(d2 > 0.0);
        }
    }
    assert!(moved > 50000, "the particles moved ({moved} row moves)");
}
