//! `mesoflow check`'s memory estimate against the peak resident set of the
//! run it describes (Linux `VmHWM`, which `mesoflow run` reports at its
//! end): within 15% on the shipped CIT cases. Each runs 20 steps with the
//! statistics sampled from the start and the final checkpoint written,
//! so that every array of the estimate is touched.

use mesoflow_suite::{cli, TempCase};

/// A number printed right after `key` in `text`.
fn number_after(text: &str, key: &str) -> f64 {
    let at = text.find(key).unwrap_or_else(|| panic!("no '{key}' in:\n{text}")) + key.len();
    text[at..]
        .split_whitespace()
        .next()
        .and_then(|w| w.trim_end_matches(',').parse().ok())
        .unwrap_or_else(|| panic!("no number after '{key}' in:\n{text}"))
}

fn estimate_against_resident(case: &str) {
    estimate_against_resident_with(case, &[]);
}

/// [`estimate_against_resident`] with lines of the case replaced.
fn estimate_against_resident_with(case: &str, edits: &[(&str, &str)]) {
    let mut text = std::fs::read_to_string(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(case)).unwrap();
    for (from, to) in edits {
        assert!(text.contains(from), "{case}: no '{from}'");
        text = text.replace(from, to);
    }
    let text: String = text
        .lines()
        .map(|l| {
            if l.starts_with("end =") {
                "steps = 20".to_string()
            } else if l.starts_with("statistics_start") {
                "statistics_start = 0.0".to_string()
            } else {
                l.to_string()
            }
        })
        .collect::<Vec<_>>()
        .join("\n");
    let c = TempCase::new(&text);
    let file = c.file.display().to_string();
    let o = cli(&["check", &file, "--threads", "2"]);
    let check = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let estimate = number_after(&check, "memory estimate:") * 1024.0; // MiB
    let out = c.out().display().to_string();
    let o = cli(&["run", &file, "--out", &out, "--threads", "2", "-q"]);
    let run = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(o.status.success(), "{run}");
    let measured = number_after(&run, "peak resident memory");
    let ratio = estimate / measured;
    eprintln!("{case}: estimate {estimate:.1} MiB, measured {measured:.1} MiB, ratio {ratio:.3}");
    assert!(
        (ratio - 1.0).abs() <= 0.15,
        "{case}: estimate {estimate:.1} MiB against a peak resident set of {measured:.1} MiB (ratio {ratio:.3})"
    );
}

#[test]
fn the_estimate_of_cit_smoke_is_within_15_percent_of_its_resident_set() {
    estimate_against_resident("cases/cit-smoke.toml");
}

#[test]
fn the_estimate_of_cit_small_is_within_15_percent_of_its_resident_set() {
    estimate_against_resident("cases/cit-small.toml");
}

/// With the local fluid response its arrays (7 per cell, 8 per particle:
/// ~20% of cit-small's resident set) must be in the estimate too.
#[test]
fn the_estimate_with_the_local_fluid_response_is_within_15_percent_of_its_resident_set() {
    estimate_against_resident_with(
        "cases/cit-small.toml",
        &[(
            "body_force = \"fluid\"",
            "body_force = \"fluid\"\nfluid_response = \"local\"",
        )],
    );
}
