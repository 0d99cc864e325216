//! Failure reports (issue 7): a non-finite value or an overlap beyond the
//! limit stops the run at the stage where it appears, with the particle
//! id(s), the stage and the value, and the outputs (a final field and
//! particle dump, `summary.json` with the status) are written for
//! inspection.

use mesoflow_suite::{cli, library, TempCase};

/// Read particle `id`'s position from the last particle snapshot.
fn last_position(c: &TempCase, id: u64) -> [f64; 3] {
    let mut files: Vec<_> = std::fs::read_dir(c.out().join("particles"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "h5"))
        .collect();
    files.sort();
    let h = hdf5::File::open(files.last().unwrap()).unwrap();
    let ids = h.dataset("id").unwrap().read_raw::<u64>().unwrap();
    let k = ids.iter().position(|&i| i == id).unwrap();
    let x = h.dataset("position").unwrap().read_raw::<f64>().unwrap();
    [x[3 * k], x[3 * k + 1], x[3 * k + 2]]
}

fn run_failing(c: &TempCase) -> String {
    let o = cli(&[
        "run",
        &c.file.display().to_string(),
        "--out",
        &c.out().display().to_string(),
        "-q",
    ]);
    let err = String::from_utf8_lossy(&o.stderr).trim_end().to_string();
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert_eq!(err.lines().count(), 1, "{err}");
    err
}

#[test]
fn a_nan_from_a_plugin_is_caught_at_its_stage_with_the_particle_id_and_value() {
    // Three particles falling along +x (gas at rest) from x = 0.2, 0.5 and
    // 1.5; the test drag model returns NaN for any particle past x = 2:
    // particle 2 (the third row) gets there first, at t ≈ 0.9.
    let c = TempCase::new(&format!(
        r#"plugins = ["{}"]
[scene]
units = "dimensionless"
density_ratio = 1000.0
reynolds = 1.0
n_particles = 3
domain = [4.0, 1.0, 1.0]
gravity_direction = [1.0, 0.0, 0.0]
[mesh]
cells = [8, 2, 2]
[time]
dt = 0.05
end = 5.0
[particles]
arrangement = "file"
file = "p.csv"
[fluid]
model = "prescribed"
[drag]
model = "nan-drag"
x_above = 2.0
[output]
particles_every = 1000
"#,
        library("fixture-nan").display()
    ));
    std::fs::write(
        c.dir.path().join("p.csv"),
        "x,y,z,u,v,w\n0.2,0.5,0.5,0,0,0\n0.5,0.5,0.5,0,0,0\n1.5,0.5,0.5,0,0,0\n",
    )
    .unwrap();
    let err = run_failing(&c);
    eprintln!("{err}");
    assert!(
        err.contains("stage forces: drag model 'nan-drag' returned a non-finite force for particle id 2 at t = ")
            && err.contains("component y = NaN"),
        "{err}"
    );
    assert!(err.contains("run stopped at step"), "{err}");
    // The dump at the failure: particle 2 is past x = 2, the others not.
    let x = last_position(&c, 2);
    assert!(x[0] > 2.0 && last_position(&c, 1)[0] < 2.0, "{x:?}");
    let summary = std::fs::read_to_string(c.out().join("summary.json")).unwrap();
    assert!(summary.contains("failed: stage forces"), "{summary}");
}

#[test]
fn an_overlap_beyond_the_limit_stops_the_run_naming_the_pair() {
    // Two spheres closing at 20 m/s with contacts as soft as tau_col = 1 s:
    // they would overlap by ~6 diameters; the run stops at 0.9 of one.
    let c = TempCase::new(&format!(
        r#"{}[time]
dt = 0.01
steps = 100
[particles]
arrangement = "file"
file = "pair.csv"
integrator = "exponential"
[fluid]
model = "prescribed"
[collisions]
model = "soft-sphere"
restitution = 0.9
tau_col = 1.0
"#,
        mesoflow_suite::UNIT_PAIR_SCENE
    ));
    std::fs::write(
        c.dir.path().join("pair.csv"),
        "x,y,z,u,v,w\n3.0,5.0,5.0,10.0,0.0,0.0\n7.0,5.0,5.0,-10.0,0.0,0.0\n",
    )
    .unwrap();
    let err = run_failing(&c);
    eprintln!("{err}");
    assert!(
        err.contains("stage collide: particles id 0 and id 1 overlap by ")
            && err.contains("of the smaller diameter (limit 0.9) at relative speed ")
            && err.contains("the collision model advises: tau_col = 1.0000e0"),
        "{err}"
    );
}

#[test]
fn a_nan_in_the_fluid_is_caught_after_the_fluid_step_naming_the_cell() {
    // Linear cell 37 of 4 x 4 x 4 is (1, 1, 2); the NaN appears at step 3.
    let c = mesoflow_suite::nan_fluid_case("");
    let err = run_failing(&c);
    eprintln!("{err}");
    assert!(
        err.contains(
            "stage fluid: fluid model 'nan-fluid' produced a non-finite velocity after the step to t = 0.30000000000000004: u_x = NaN on the face of cell (1, 1, 2)"
        ),
        "{err}"
    );
    assert!(err.contains("run stopped at step 2"), "{err}");
}
