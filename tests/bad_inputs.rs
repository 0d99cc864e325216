//! The bad-input campaign (issue 7): case files, plugins, checkpoints and
//! command-line arguments that must be refused, each with the one-line
//! message and exit code it gets from the `mesoflow` binary. The table of
//! actual messages is `docs/bad-inputs.md`; this test regenerates it and
//! fails when it is out of date (`MESOFLOW_BLESS=1` rewrites it).
//! Plus a property test: the case parser never panics on mutated cases.

use std::path::Path;

use mesoflow_suite::{bin, library, target_dir};

const GOOD: &str = mesoflow_suite::TINY_CASE;

/// Writes an input's files into the directory and returns the arguments.
type Make = Box<dyn Fn(&Path) -> Vec<String>>;

/// One bad input: a category, what is wrong, and how to make it (files
/// written into the directory, then the arguments after `mesoflow`).
struct Row {
    category: &'static str,
    what: &'static str,
    make: Make,
    /// Expected exit code and a part of the message.
    code: i32,
    want: &'static str,
}

/// A case text written as `case.toml`; `mesoflow run case.toml`.
fn case(text: String) -> Make {
    Box::new(move |d: &Path| {
        let f = d.join("case.toml");
        std::fs::write(&f, &text).unwrap();
        run_args(d, &f)
    })
}

fn run_args(d: &Path, f: &Path) -> Vec<String> {
    vec![
        "run".into(),
        f.display().to_string(),
        "--out".into(),
        d.join("run").display().to_string(),
        "-q".into(),
    ]
}

fn edit(from: &str, to: &str) -> Make {
    assert!(GOOD.contains(from), "{from}");
    case(GOOD.replace(from, to))
}

fn with_plugin(lib: &str, body: &str) -> Make {
    case(format!("plugins = [\"{lib}\"]\n{body}"))
}

/// A study file written as `s.toml`; `mesoflow study s.toml --out o`.
fn study(text: &'static str) -> Make {
    Box::new(move |d: &Path| {
        let f = d.join("s.toml");
        std::fs::write(&f, text).unwrap();
        vec![
            "study".into(),
            f.display().to_string(),
            "--out".into(),
            d.join("o").display().to_string(),
        ]
    })
}

fn args(a: &'static [&'static str]) -> Make {
    Box::new(move |_| a.iter().map(|s| s.to_string()).collect())
}

fn rows() -> Vec<Row> {
    let lib = |name: &str| library(name).display().to_string();
    let row = |category, what, make, code, want| Row {
        category,
        what,
        make,
        code,
        want,
    };
    vec![
        // Case files.
        row(
            "case",
            "unknown key",
            edit("cells = [4, 4, 4]", "cells = [4, 4, 4]\ncels = 3"),
            1,
            "unknown field `cels`",
        ),
        row(
            "case",
            "unknown table",
            case(format!("{GOOD}\n[particle]\nseed = 1\n")),
            1,
            "unknown field `particle`",
        ),
        row(
            "case",
            "a parallel grid the mesh cannot take",
            case(format!("{GOOD}\n[parallel]\ngrid = [1, 3]\n")),
            1,
            "parallel.grid: a 1 x 3 grid gives blocks 1 cells thick along z, thinner than the 2 ghost layers the stencils read: at most 2 rank(s) there",
        ),
        row(
            "case",
            "misspelt model",
            edit("model = \"stokes\"", "model = \"stokse\""),
            1,
            "unknown drag model \"stokse\"; valid: \"stokes\"",
        ),
        row(
            "case",
            "wrong type",
            edit("reynolds = 1.0", "reynolds = \"one\""),
            1,
            "invalid type: string \"one\", expected f64",
        ),
        row(
            "case",
            "missing key",
            edit("reynolds = 1.0\n", ""),
            1,
            "missing key `reynolds`",
        ),
        row(
            "case",
            "missing table",
            edit("[time]\ndt = 0.1\nsteps = 3\n", ""),
            1,
            "missing field `time`",
        ),
        row(
            "case",
            "TOML syntax error",
            edit("cells = [4, 4, 4]", "cells = [4, 4, 4"),
            1,
            "missing comma between array elements",
        ),
        row(
            "case",
            "duplicate key",
            edit("reynolds = 1.0", "reynolds = 1.0\nreynolds = 2.0"),
            1,
            "duplicate key",
        ),
        row(
            "case",
            "fluid response without two-way coupling",
            case(format!("{GOOD}\n[coupling]\nfluid_response = \"local\"\n")),
            1,
            "it needs mode = \"two-way\"",
        ),
        row(
            "case",
            "fluid response with another particle integrator",
            case(format!(
                "{GOOD}\n[particles]\nintegrator = \"rk2\"\n[coupling]\nmode = \"two-way\"\nfluid_response = \"local\"\n"
            )),
            1,
            "by the \"exponential\" particle integrator only",
        ),
        row(
            "case",
            "a neighbour list's speed skin below the pair search's reach",
            case(format!("{GOOD}\n[particles]\nneighbour_speed_skin = 2.0\n")),
            1,
            "neighbour_speed_skin",
        ),
        row(
            "case",
            "an unknown fluid sampling",
            case(format!("{GOOD}\n[particles]\nfluid_sampling = \"stage\"\n")),
            1,
            "fluid_sampling",
        ),
        row("case", "empty file", case(String::new()), 1, "missing field `scene`"),
        row(
            "case",
            "control characters",
            case("\u{0}\u{1}\u{2}".into()),
            1,
            "case.toml:1:",
        ),
        row(
            "case",
            "not UTF-8",
            Box::new(|d: &Path| {
                let f = d.join("case.toml");
                std::fs::write(&f, b"[scene]\nunits = \"\xff\xfe\"\n").unwrap();
                run_args(d, &f)
            }),
            1,
            "case.toml",
        ),
        row(
            "case",
            "volume fraction 1",
            edit("n_particles = 8", "volume_fraction = 1.0"),
            1,
            "scene.volume_fraction: must be in (0, 1)",
        ),
        row(
            "case",
            "particles overfill the box",
            edit("n_particles = 8", "n_particles = 1000000"),
            1,
            "scene.n_particles: 1000000 particles fill",
        ),
        row(
            "case",
            "negative dt",
            edit("dt = 0.1", "dt = -0.1"),
            1,
            "time.dt: must be a finite number > 0",
        ),
        row(
            "case",
            "zero cells",
            edit("[4, 4, 4]", "[4, 0, 4]"),
            1,
            "mesh.cells: every count must be >= 1",
        ),
        row(
            "case",
            "SI key in a dimensionless case",
            edit("reynolds = 1.0", "reynolds = 1.0\nrho_p = 3.0"),
            1,
            "scene.rho_p: is an SI key",
        ),
        row(
            "case",
            "plugin key misspelt",
            edit("model = \"prescribed\"", "model = \"prescribed\"\nflo = \"rest\""),
            1,
            "fluid.flo: unknown field `flo`",
        ),
        row(
            "case",
            "plugin value not a choice",
            edit("model = \"prescribed\"", "model = \"prescribed\"\nflow = \"still\""),
            1,
            "unknown variant `still`, expected one of `rest`, `uniform`, `taylor-green`",
        ),
        row(
            "case",
            "two-way with a prescribed fluid",
            case(format!("{GOOD}\n[coupling]\nmode = \"two-way\"\n")),
            1,
            "coupling.mode: \"two-way\" needs a fluid solver",
        ),
        row(
            "case",
            "monitor_every = 0",
            case(format!("{GOOD}\n[output]\nmonitor_every = 0\n")),
            1,
            "output.monitor_every: must be >= 1",
        ),
        row(
            "case",
            "negative stationarity window",
            case(format!("{GOOD}\n[output]\nstationarity_window = -1.0\n")),
            1,
            "output.stationarity_window: must be a finite number > 0",
        ),
        row(
            "case",
            "checkpoint_keep = 0",
            case(format!("{GOOD}\n[output]\ncheckpoint_keep = 0\n")),
            1,
            "output.checkpoint_keep: must be >= 1",
        ),
        row(
            "case",
            "negative checkpoint interval",
            case(format!("{GOOD}\n[output]\ncheckpoint_seconds = -5.0\n")),
            1,
            "output.checkpoint_seconds: must be a finite number >= 0",
        ),
        row(
            "case",
            "statistics block of 0 cells",
            case(format!("{GOOD}\n[statistics]\nmodel = \"cit\"\nblock = 0\n")),
            1,
            "statistics.block: must be an integer >= 1",
        ),
        row(
            "case",
            "restitution above 1",
            case(format!(
                "{GOOD}\n[collisions]\nmodel = \"soft-sphere\"\nrestitution = 1.5\n"
            )),
            1,
            "collisions.restitution",
        ),
        row(
            "case",
            "an overlap tolerance of a whole diameter",
            case(format!(
                "{GOOD}\n[collisions]\nmodel = \"soft-sphere\"\ntau_col = 0.1\noverlap_tolerance = 1.0\n"
            )),
            1,
            "collisions.overlap_tolerance: must be in (0, 1) diameters (got 1)",
        ),
        row(
            "case",
            "fixed dt beyond the rk2 drag limit",
            case(
                GOOD.replace("dt = 0.1", "dt = 5.0")
                    .replace("steps = 3", "steps = 3\n\n[particles]\nintegrator = \"rk2\""),
            ),
            1,
            "exceeds the stability limit",
        ),
        row(
            "case",
            "particle file missing",
            case(
                GOOD.replace("n_particles = 8", "n_particles = 2")
                    + "\n[particles]\narrangement = \"file\"\nfile = \"none.csv\"\n",
            ),
            1,
            "none.csv",
        ),
        // Plugins.
        row(
            "plugin",
            "plugin file missing",
            with_plugin("/nonexistent/libnothing.so", GOOD),
            1,
            "plugin /nonexistent/libnothing.so: no such file",
        ),
        row(
            "plugin",
            "not a shared library",
            Box::new(|d: &Path| {
                let fake = d.join("libfake.so");
                std::fs::write(&fake, "not a library").unwrap();
                let f = d.join("case.toml");
                std::fs::write(&f, format!("plugins = [\"{}\"]\n{GOOD}", fake.display())).unwrap();
                run_args(d, &f)
            }),
            1,
            "not a loadable shared library",
        ),
        row(
            "plugin",
            "a library that is not a plugin",
            with_plugin(&lib("fixture-not-a-plugin"), GOOD),
            1,
            "not a mesoflow plugin (no MESOFLOW_PLUGIN_DECLARATION symbol",
        ),
        row(
            "plugin",
            "built against another interface version",
            with_plugin(&lib("fixture-other-version"), GOOD),
            1,
            "built against plugin interface version 999, this mesoflow has version 3",
        ),
        row(
            "plugin",
            "another interface layout",
            with_plugin(&lib("fixture-other-layout"), GOOD),
            1,
            "incompatible interface layout",
        ),
        row(
            "plugin",
            "a model name taken twice",
            with_plugin(&lib("fixture-duplicate"), GOOD),
            1,
            "model names must be unique",
        ),
        row(
            "plugin",
            "a model that panics",
            with_plugin(
                &lib("fixture-panic"),
                &GOOD.replace("model = \"stokes\"", "model = \"panic-drag\""),
            ),
            1,
            "drag model 'panic-drag' panicked: deliberate panic in compute",
        ),
        row(
            "plugin",
            "a model that returns NaN",
            with_plugin(
                &lib("fixture-nan"),
                &GOOD.replace("model = \"stokes\"", "model = \"nan-drag\"\nx_above = 0.0"),
            ),
            1,
            "drag model 'nan-drag' returned a non-finite force for particle id",
        ),
        // Checkpoints.
        row(
            "checkpoint",
            "no such checkpoint",
            Box::new(|d: &Path| {
                let mut a = (edit("steps = 3", "steps = 3"))(d);
                a.extend(["--restart".into(), d.join("nowhere.h5").display().to_string()]);
                a
            }),
            1,
            "no such checkpoint file or run directory",
        ),
        row(
            "checkpoint",
            "a text file named .h5",
            Box::new(|d: &Path| {
                let mut a = (edit("steps = 3", "steps = 3"))(d);
                let f = d.join("fake.h5");
                std::fs::write(&f, "not HDF5").unwrap();
                a.extend(["--restart".into(), f.display().to_string()]);
                a
            }),
            1,
            "not a readable checkpoint",
        ),
        row(
            "checkpoint",
            "a directory without checkpoints",
            Box::new(|d: &Path| {
                let mut a = (edit("steps = 3", "steps = 3"))(d);
                a.extend(["--restart".into(), d.display().to_string()]);
                a
            }),
            1,
            "no checkpoint in",
        ),
        // Command line.
        row(
            "cli",
            "unknown option",
            args(&["run", "case.toml", "--frobnicate"]),
            2,
            "unexpected argument '--frobnicate'",
        ),
        row(
            "cli",
            "unknown subcommand",
            args(&["frobnicate"]),
            2,
            "unrecognized subcommand 'frobnicate'",
        ),
        row(
            "cli",
            "run without a case",
            args(&["run"]),
            2,
            "the following required arguments were not provided",
        ),
        row(
            "cli",
            "case file missing",
            args(&["run", "/nonexistent/case.toml"]),
            1,
            "/nonexistent/case.toml: cannot read case file",
        ),
        row(
            "cli",
            "steps not a number",
            Box::new(|d: &Path| {
                let mut a = (edit("steps = 3", "steps = 3"))(d);
                a.extend(["--steps".into(), "abc".into()]);
                a
            }),
            2,
            "invalid value 'abc' for '--steps <STEPS>'",
        ),
        row(
            "cli",
            "zero threads",
            Box::new(|d: &Path| {
                let mut a = (edit("steps = 3", "steps = 3"))(d);
                a.extend(["--threads".into(), "0".into()]);
                a
            }),
            1,
            "--threads must be >= 1",
        ),
        row(
            "cli",
            "negative end time",
            Box::new(|d: &Path| {
                let mut a = (edit("steps = 3", "steps = 3"))(d);
                a.extend(["--until=-1".into()]);
                a
            }),
            1,
            "--until must be a time > 0",
        ),
        row(
            "cli",
            "run directory exists",
            Box::new(|d: &Path| {
                let a = (edit("steps = 3", "steps = 3"))(d);
                let o = std::process::Command::new(bin())
                    .args(&a)
                    .env_remove("MESOFLOW_PLUGIN_PATH")
                    .output()
                    .unwrap();
                assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
                a
            }),
            1,
            "exists; pass --overwrite to replace it, --restart",
        ),
        row(
            "case",
            "particle file: a position outside the box",
            Box::new(|d: &Path| {
                std::fs::write(d.join("p.csv"), "x,y,z,u,v,w\n0.5,0.5,0.5,0,0,0\n2.5,0.5,0.5,0,0,0\n").unwrap();
                let text = format!(
                    "{}\n[particles]\narrangement = \"file\"\nfile = \"p.csv\"\n",
                    GOOD.replace("n_particles = 8", "n_particles = 2")
                );
                (case(text))(d)
            }),
            1,
            "p.csv:3: x = 2.5 is outside the domain",
        ),
        row(
            "study",
            "unknown metric kind",
            study("base = \"c.toml\"\n[metric]\nkind = \"l2\"\n[[variant]]\nlabel = \"a\"\n"),
            1,
            "unknown variant `l2`, expected one of `settling`, `taylor-green`, `ke-ratio`, `field`, `particles`, `monitor`",
        ),
        row(
            "study",
            "reference variant that does not exist",
            study(
                "base = \"c.toml\"\n[metric]\nkind = \"monitor\"\ncolumn = \"ke_p\"\nreference = \"fine\"\n[[variant]]\nlabel = \"coarse\"\n",
            ),
            1,
            "metric.reference: no variant is labelled 'fine' (labels: coarse)",
        ),
        row(
            "cli",
            "compare: an input that is neither a case nor a run",
            Box::new(|d: &Path| {
                vec![
                    "compare".into(),
                    d.join("nothing").display().to_string(),
                    d.join("nothing").display().to_string(),
                ]
            }),
            1,
            "neither a case file nor a run directory",
        ),
        row(
            "cli",
            "report of a directory that is not a run",
            Box::new(|d: &Path| vec!["report".into(), d.display().to_string()]),
            1,
            "not a run directory (no monitor.csv)",
        ),
    ]
}

#[test]
fn every_bad_input_gets_its_one_line_message_and_exit_code() {
    mesoflow_suite::no_hdf5_file_locks();
    let rows = rows();
    assert!(rows.len() >= 30, "{} rows", rows.len());
    let target = target_dir().display().to_string();
    let mut table = String::from(
        "# Bad inputs and the messages they get\n\n\
         Generated by `cargo test --release --test bad_inputs` (tests/bad_inputs.rs),\n\
         which checks every row against the `mesoflow` binary; `MESOFLOW_BLESS=1`\n\
         rewrites this file. `<tmp>` is the test's temporary directory, `<target>`\n\
         the build directory.\n\n\
         | # | kind | input | exit | message (stderr, one line) |\n|---|---|---|---|---|\n",
    );
    let mut failures = Vec::new();
    for (k, r) in rows.iter().enumerate() {
        let dir = tempfile::tempdir().unwrap();
        let a = (r.make)(dir.path());
        let o = std::process::Command::new(bin())
            .args(&a)
            .env_remove("MESOFLOW_PLUGIN_PATH")
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr).trim_end().to_string();
        let norm = err
            .replace(&dir.path().display().to_string(), "<tmp>")
            .replace(&target, "<target>");
        let ok = o.status.code() == Some(r.code)
            && err.lines().count() == 1
            && err.starts_with("error: ")
            && err.contains(r.want)
            && !err.contains("panicked at");
        if !ok {
            failures.push(format!(
                "row {} ({}): exit {:?}: {norm}",
                k + 1,
                r.what,
                o.status.code()
            ));
        }
        table.push_str(&format!(
            "| {} | {} | {} | {} | `{}` |\n",
            k + 1,
            r.category,
            r.what,
            o.status.code().unwrap_or(-1),
            norm.replace('|', "\\|").replace('`', "'")
        ));
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
    let doc = Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/bad-inputs.md");
    if std::env::var_os("MESOFLOW_BLESS").is_some() {
        std::fs::write(&doc, &table).unwrap();
    }
    let have = std::fs::read_to_string(&doc).unwrap_or_default();
    assert!(
        have == table,
        "docs/bad-inputs.md is out of date; regenerate it with MESOFLOW_BLESS=1 cargo test --release --test bad_inputs\n{table}"
    );
}

mod parser_property {
    use proptest::prelude::*;
    use std::path::Path;

    /// Every shipped case, the starting points of the mutations.
    const CASES: [&str; 7] = [
        include_str!("../cases/settling.toml"),
        include_str!("../cases/taylor-green.toml"),
        include_str!("../cases/suspension.toml"),
        include_str!("../cases/hcs.toml"),
        include_str!("../cases/cit-smoke.toml"),
        include_str!("../cases/cit-small.toml"),
        include_str!("../cases/cit-paper.toml"),
    ];

    /// The nearest char boundary at or below `k`.
    fn floor(s: &str, k: usize) -> usize {
        let mut k = k.min(s.len());
        while !s.is_char_boundary(k) {
            k -= 1;
        }
        k
    }

    /// Apply (position, operation, payload) edits: insert, delete a span,
    /// replace a line, truncate, duplicate a line.
    fn mutate(base: &str, edits: &[(u16, u8, String)]) -> String {
        let mut s = base.to_string();
        for (pos, op, payload) in edits {
            let at = floor(&s, *pos as usize % (s.len() + 1));
            match op % 5 {
                0 => s.insert_str(at, payload),
                1 => {
                    let end = floor(&s, at + payload.len() + 1);
                    s.replace_range(at..end, "");
                }
                2 | 4 => {
                    let start = s[..at].rfind('\n').map_or(0, |k| k + 1);
                    let end = s[at..].find('\n').map_or(s.len(), |k| at + k);
                    let line = s[start..end].to_string();
                    let with = if op % 5 == 2 {
                        payload.clone()
                    } else {
                        format!("{line}\n{line}")
                    };
                    s.replace_range(start..end, &with);
                }
                _ => s.truncate(at),
            }
        }
        s
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 3000, failure_persistence: None, ..ProptestConfig::default() })]

        /// Mutated cases either parse or give a one-line error; never a panic.
        #[test]
        fn the_case_parser_never_panics_and_errors_are_one_line(
            base in 0..CASES.len(),
            edits in proptest::collection::vec(
                (any::<u16>(), any::<u8>(), "[a-z0-9_=\\[\\]{}\"'., #\n+-]{0,16}"),
                1..5,
            ),
        ) {
            let text = mutate(CASES[base], &edits);
            let r = std::panic::catch_unwind(|| {
                mesoflow::case::Case::from_source("case.toml", Path::new("."), "case", &text).map(|_| ())
            });
            prop_assert!(r.is_ok(), "the parser panicked on:\n{}", text);
            if let Ok(Err(e)) = r {
                let m = e.to_string();
                prop_assert!(!m.contains('\n') && !m.is_empty(), "error over several lines: {}", m);
            }
        }
    }
}
