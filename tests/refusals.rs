//! Every refusal of the runtime issue: bad case files and bad plugins get a
//! one-line error that names the file (and for case files the line, column
//! and key), and a panicking plugin yields an error naming the plugin while
//! the process survives.

use mesoflow_suite::{cli, library, TempCase};

const GOOD: &str = mesoflow_suite::TINY_CASE;

/// Run `text` (in-process) and return the one-line error.
fn error_of(text: &str) -> String {
    let c = TempCase::new(text);
    let e = format!("{:#}", c.run(1).expect_err("must be refused"));
    assert!(!e.contains('\n'), "error spans lines: {e}");
    e.replace(&c.file.display().to_string(), "CASE")
}

#[test]
fn the_good_case_runs() {
    TempCase::new(GOOD).run(1).expect("baseline case runs");
}

#[test]
fn unknown_key() {
    let e = error_of(&GOOD.replace("cells = [4, 4, 4]", "cells = [4, 4, 4]\ncels = 3"));
    assert!(e.starts_with("CASE:10:1: unknown field `cels`, expected"), "{e}");
}

#[test]
fn unknown_top_level_table() {
    let e = error_of(&format!("{GOOD}\n[particle]\nseed = 1\n"));
    assert!(e.starts_with("CASE:21:2: unknown field `particle`"), "{e}");
}

#[test]
fn unknown_model_lists_valid_models_and_where_it_looked() {
    let e = error_of(&GOOD.replace("model = \"stokes\"", "model = \"stokse\""));
    assert!(
        e.starts_with("CASE:19:9: drag.model: unknown drag model \"stokse\"; valid: \"stokes\" (searched "),
        "{e}"
    );
    assert!(
        e.contains("(beside the binary), MESOFLOW_PLUGIN_PATH=(unset), case plugins: none)"),
        "{e}"
    );
}

#[test]
fn wrong_type() {
    let e = error_of(&GOOD.replace("reynolds = 1.0", "reynolds = \"one\""));
    assert!(
        e.starts_with("CASE:4:12: scene.reynolds: invalid type: string \"one\", expected f64"),
        "{e}"
    );
}

#[test]
fn missing_key() {
    let e = error_of(&GOOD.replace("reynolds = 1.0\n", ""));
    assert_eq!(e, "CASE:1:2: scene: missing key `reynolds` (Re = tau_p g d_p / nu)");
    let e = error_of(&GOOD.replace("[time]\ndt = 0.1\nsteps = 3\n", ""));
    assert!(e.starts_with("CASE:1:1: missing field `time`"), "{e}");
}

#[test]
fn out_of_range_values() {
    let si = GOOD.replace(
        "units = \"dimensionless\"\ndensity_ratio = 1000.0\nreynolds = 1.0\n",
        "units = \"si\"\nrho_p = 2500.0\nrho_f = 1.2\nd_p = -1e-4\nnu = 1.5e-5\ng = 9.81\n",
    );
    assert_eq!(
        error_of(&si),
        "CASE:5:7: scene.d_p: must be a finite number > 0 (got -0.0001)"
    );
    let e = error_of(&GOOD.replace("n_particles = 8", "volume_fraction = 1.0"));
    assert_eq!(e, "CASE:5:19: scene.volume_fraction: must be in (0, 1) (got 1)");
    let e = error_of(&GOOD.replace("n_particles = 8", "n_particles = 1000000"));
    assert!(
        e.starts_with("CASE:5:15: scene.n_particles: 1000000 particles fill 3.05"),
        "{e}"
    );
    let e = error_of(&GOOD.replace("dt = 0.1", "dt = -0.1"));
    assert_eq!(e, "CASE:12:6: time.dt: must be a finite number > 0 (got -0.1)");
    let e = error_of(&GOOD.replace("[4, 4, 4]", "[4, 0, 4]"));
    assert_eq!(e, "CASE:9:9: mesh.cells: every count must be >= 1");
}

#[test]
fn mixing_unit_systems_is_refused() {
    let e = error_of(&GOOD.replace("reynolds = 1.0", "reynolds = 1.0\nrho_p = 3.0"));
    assert_eq!(
        e,
        "CASE:5:1: scene.rho_p: is an SI key; with units = \"dimensionless\" give density_ratio and reynolds"
    );
}

#[test]
fn plugin_configuration_errors_point_at_the_key_and_name_the_plugin() {
    let e = error_of(&GOOD.replace("model = \"prescribed\"", "model = \"prescribed\"\nflo = \"rest\""));
    assert!(
        e.starts_with("CASE:17:1: fluid.flo: unknown field `flo`, expected one of"),
        "{e}"
    );
    assert!(e.contains("(model 'prescribed' of plugin 'prescribed', "), "{e}");
    let e = error_of(&GOOD.replace("model = \"prescribed\"", "model = \"prescribed\"\nflow = \"still\""));
    assert!(
        e.starts_with(
            "CASE:17:8: fluid.flow: unknown variant `still`, expected one of `rest`, `uniform`, `taylor-green`"
        ),
        "{e}"
    );
}

#[test]
fn two_way_coupling_with_a_prescribed_fluid_is_refused() {
    let e = error_of(&format!("{GOOD}\n[coupling]\nmode = \"two-way\"\n"));
    assert!(
        e.starts_with("CASE:22:8: coupling.mode: \"two-way\" needs a fluid solver"),
        "{e}"
    );
}

fn with_plugin(path: &str) -> String {
    format!("plugins = [\"{path}\"]\n{GOOD}")
}

#[test]
fn missing_plugin_file() {
    let e = error_of(&with_plugin("/nonexistent/libnothing.so"));
    assert_eq!(e, "plugin /nonexistent/libnothing.so: no such file");
}

#[test]
fn a_file_that_is_not_a_shared_library() {
    let dir = tempfile::tempdir().unwrap();
    let fake = dir.path().join("libfake.so");
    std::fs::write(&fake, "not a library").unwrap();
    let e = error_of(&with_plugin(&fake.display().to_string()));
    assert!(
        e.starts_with(&format!("plugin {}: not a loadable shared library (", fake.display())),
        "{e}"
    );
}

#[test]
fn a_shared_library_that_is_not_a_plugin() {
    let lib = library("fixture-not-a-plugin");
    let e = error_of(&with_plugin(&lib.display().to_string()));
    assert_eq!(
        e,
        format!(
            "plugin {}: not a mesoflow plugin (no MESOFLOW_PLUGIN_DECLARATION symbol; export it with mesoflow_abi::export_plugin!)",
            lib.display()
        )
    );
}

#[test]
fn a_plugin_built_against_another_interface_version() {
    let lib = library("fixture-other-version");
    let e = error_of(&with_plugin(&lib.display().to_string()));
    assert_eq!(
        e,
        format!(
            "plugin {}: plugin 'from-the-future' was built against plugin interface version 999, this mesoflow has version 3; rebuild it against this mesoflow-abi",
            lib.display()
        )
    );
}

#[test]
fn a_plugin_with_another_interface_layout() {
    let lib = library("fixture-other-layout");
    let e = error_of(&with_plugin(&lib.display().to_string()));
    assert_eq!(
        e,
        format!(
            "plugin {}: plugin 'bent' has an incompatible interface layout: type PluginMod: mismatched package; expected mesoflow-abi, found fixture-other-layout",
            lib.display()
        )
    );
}

#[test]
fn two_models_with_one_name() {
    let lib = library("fixture-duplicate");
    let e = error_of(&with_plugin(&lib.display().to_string()));
    assert!(
        e.starts_with(&format!(
            "plugin {}: drag model 'stokes' is also provided by plugin 'stokes-drag' (",
            lib.display()
        )),
        "{e}"
    );
    assert!(e.ends_with("); model names must be unique"), "{e}");
}

#[test]
fn a_second_plugin_loads_beside_the_first() {
    // The panic fixture is a second library of the same interface type: it
    // must load with its own root module, not the first library's.
    let lib = library("fixture-panic");
    let text = with_plugin(&lib.display().to_string());
    TempCase::new(&text)
        .run(1)
        .expect("stokes still resolves with a second plugin loaded");
    let e = error_of(&text.replace("model = \"stokes\"", "model = \"nope\""));
    assert!(e.contains("valid: \"stokes\", \"panic-drag\""), "{e}");
}

#[test]
fn a_panicking_plugin_is_an_error_naming_it_and_the_process_survives() {
    let lib = library("fixture-panic").display().to_string();
    let text = with_plugin(&lib).replace("model = \"stokes\"", "model = \"panic-drag\"");
    let e = error_of(&text);
    assert!(
        e.contains("plugin 'panicky', drag model 'panic-drag' panicked: deliberate panic in compute"),
        "{e}"
    );
    let e = error_of(&text.replace("model = \"panic-drag\"", "model = \"panic-drag\"\nat = \"new\""));
    assert!(
        e.contains("plugin 'panicky', drag model 'panic-drag' panicked: deliberate panic while creating the model"),
        "{e}"
    );
    assert!(e.starts_with("CASE:19:2: drag: "), "{e}");
    // And through the binary: a clean exit code, not an abort.
    let c = TempCase::new(&text);
    let out = cli(&[
        "run",
        &c.file.display().to_string(),
        "--out",
        &c.out().display().to_string(),
        "-q",
    ]);
    assert_eq!(out.status.code(), Some(1), "{out:?}");
    let stderr = String::from_utf8_lossy(&out.stderr);
    let last = stderr.lines().last().unwrap_or("");
    assert!(
        last.starts_with("error: ") && last.contains("panicked: deliberate panic in compute"),
        "{stderr}"
    );
}

#[test]
fn cli_errors_are_one_line_with_an_exit_code() {
    let out = cli(&["run"]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(err.lines().count(), 1, "{err}");
    assert!(err.starts_with("error: "), "{err}");
    let out = cli(&["run", "/nonexistent/case.toml"]);
    assert_eq!(out.status.code(), Some(1));
    assert_eq!(
        String::from_utf8_lossy(&out.stderr).trim(),
        "error: /nonexistent/case.toml: cannot read case file: No such file or directory (os error 2)"
    );
}
