//! `mesoflow check`'s scene advice: models the case selects that will do
//! nothing, and the Δt limit that binds now and once clusters form.

use mesoflow_suite::{cli, TempCase};

fn advice(text: &str) -> String {
    let c = TempCase::new(text);
    advice_of(&c.file)
}

fn advice_of(file: &std::path::Path) -> String {
    let o = cli(&["check", &file.display().to_string()]);
    let out = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    out[out.find("advice:").expect("an advice section")..].to_string()
}

fn root(p: &str) -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(p)
}

fn settling() -> String {
    std::fs::read_to_string(root("cases/settling.toml")).unwrap()
}

const COLLISIONS: &str = "\n[collisions]\nmodel = \"soft-sphere\"\ntau_col = 0.05\n";

#[test]
fn collisions_that_cannot_happen_are_called_unnecessary() {
    // One-way, gas at rest, all particles start at rest: identical paths.
    let a = advice(&(settling() + COLLISIONS));
    assert!(
        a.contains("every particle starts with the same velocity") && a.contains("unnecessary"),
        "{a}"
    );
    // Two particles flying apart (the head-on pair's velocities reversed).
    let tmp = tempfile::tempdir().unwrap();
    std::fs::write(
        tmp.path().join("pair.csv"),
        "x,y,z,u,v,w\n0.08,0.1,0.1,-0.5,0,0\n0.12,0.1,0.1,0.5,0,0\n",
    )
    .unwrap();
    let case = std::fs::read_to_string(root("cases/hard/stiff-springs.toml"))
        .unwrap()
        .replace("head-on-pair.csv", "pair.csv");
    std::fs::write(tmp.path().join("c.toml"), case).unwrap();
    let a = advice_of(&tmp.path().join("c.toml"));
    assert!(a.contains("no pair's straight path brings it into contact"), "{a}");
    // The same pair approaching: no such advice.
    let a = advice_of(&root("cases/hard/stiff-springs.toml"));
    assert!(!a.contains("unnecessary"), "{a}");
    // A dilute gas of 10,000 slowly moving particles: kinetic theory.
    let dilute = settling()
        .replace("n_particles = 100", "n_particles = 10000")
        .replace("seed = 1", "seed = 1\nfluctuation = 1e-4")
        .replace("end = 5.0", "end = 0.5")
        + COLLISIONS;
    let a = advice(&dilute);
    assert!(a.contains("by kinetic theory") && a.contains("unnecessary"), "{a}");
    // HCS (fluctuations 1e4 particles at alpha_p = 0.1): they collide.
    let a = advice_of(&root("cases/hcs.toml"));
    assert!(!a.contains("unnecessary"), "{a}");
    // One particle, and none.
    let a = advice_of(&root("cases/hard/single-particle.toml"));
    assert!(a.contains("one particle has nobody to collide with"), "{a}");
    let a = advice_of(&root("cases/hard/zero-particles.toml"));
    assert!(
        a.contains("no particles: [drag], [collisions], [statistics], [filter] act on nothing"),
        "{a}"
    );
}

#[test]
fn two_way_coupling_at_negligible_mass_loading_and_the_binding_limits() {
    let two_way = settling()
        .replace("mode = \"one-way\"", "mode = \"two-way\"")
        .replace("model = \"prescribed\"\nflow = \"rest\"", "model = \"vfns\"")
        .replace("dt = 0.05", "cfl = 0.5")
        .replace("n_particles = 100", "n_particles = 1");
    let a = advice(&two_way);
    assert!(a.contains("one-way coupling would do"), "{a}");
    assert!(a.contains("dt is set by cfl x fluid viscous limit"), "{a}");
    let a = advice_of(&root("cases/hard/dense-cluster.toml"));
    assert!(a.contains("dt is set by two-way coupling without overshoot"), "{a}");
    // cit-smoke, coarse, with a fixed step the clusters will not allow.
    let cit = std::fs::read_to_string(root("cases/cit-smoke.toml"))
        .unwrap()
        .replace("cells = [96, 24, 24]", "cells = [48, 12, 12]")
        .replace("dt = 0.013", "dt = 0.03");
    let a = advice(&cit);
    assert!(
        a.contains("time.dt = 0.03 will be refused once clusters reach alpha_p = 0.050"),
        "{a}"
    );
}

/// For every shipped case with collisions, the particle sub-steps per
/// fluid step that `mesoflow check` reports are those the run takes in
/// its first step (monitor column `n_substeps`); the paper's case, too big
/// to run here, gets its count from the collision model as well, and cases
/// of more than a GiB are checked without a step.
#[test]
fn check_reports_the_runs_collision_sub_steps_for_every_shipped_case() {
    let mut files: Vec<std::path::PathBuf> = ["cases", "cases/hard", "cases/studies", "cases/cit-boxes"]
        .iter()
        .flat_map(|d| std::fs::read_dir(root(d)).unwrap().map(|e| e.unwrap().path()))
        .filter(|p| p.extension().is_some_and(|e| e == "toml"))
        .filter(|p| std::fs::read_to_string(p).unwrap().contains("\n[collisions]"))
        .collect();
    files.sort();
    assert!(files.len() >= 5, "{files:?}");
    let tmp = tempfile::tempdir().unwrap();
    for f in &files {
        let o = cli(&["check", &f.display().to_string()]);
        let out = String::from_utf8_lossy(&o.stdout).into_owned();
        assert!(
            o.status.success(),
            "{}: {}",
            f.display(),
            String::from_utf8_lossy(&o.stderr)
        );
        if out.contains("needs a distributed run") {
            assert!(
                out.contains("particle sub-steps each as the collision model asks"),
                "{out}"
            );
            continue;
        }
        let line = out
            .lines()
            .find(|l| l.contains("particle sub-steps:"))
            .unwrap_or_else(|| panic!("{}: no sub-step line in\n{out}", f.display()));
        let checked: u64 = line
            .rsplit(": ")
            .next()
            .and_then(|t| t.split_whitespace().next())
            .and_then(|n| n.parse().ok())
            .unwrap_or_else(|| panic!("{line}"));
        // Cases of more than a GiB are checked, not run, here.
        let gib: f64 = out
            .split("memory estimate: ")
            .nth(1)
            .and_then(|r| r.split_whitespace().next())
            .and_then(|n| n.parse().ok())
            .unwrap_or_else(|| panic!("{}: no memory estimate in\n{out}", f.display()));
        if gib > 1.0 {
            continue;
        }
        let run = tmp.path().join(f.file_stem().unwrap());
        let o = cli(&[
            "run",
            &f.display().to_string(),
            "--out",
            &run.display().to_string(),
            "--steps",
            "1",
            "-q",
        ]);
        assert!(
            o.status.success(),
            "{}: {}",
            f.display(),
            String::from_utf8_lossy(&o.stderr)
        );
        let sub = mesoflow_suite::column(&run, "n_substeps");
        assert_eq!(
            sub.last().copied(),
            Some(checked as f64),
            "{}: check says {checked}",
            f.display()
        );
    }
}

/// The collision model gives its own advice (the runtime reads none of its
/// keys): a linear spring of duration τcol met head-on at the settling
/// speed τp g compresses by up to τp g τcol/π; soft-sphere advises
/// τcol ≤ 0.1 π dp/(τp g) to keep that under a tenth of a diameter. In the
/// paper's scene dp = L·18/1000 with L = τp² g = 1: τcol ≤ 5.655e-3.
#[test]
fn the_collision_model_advises_on_its_own_overlap_at_the_settling_speed() {
    let text = advice_of(&root("cases/cit-smoke.toml"));
    let line = text
        .lines()
        .find(|l| l.contains("keeps that under 0.1 d_p"))
        .unwrap_or_else(|| panic!("no overlap advice in:\n{text}"));
    let bound: f64 = line
        .split("tau_col <= ")
        .nth(1)
        .and_then(|r| r.split_whitespace().next())
        .and_then(|w| w.parse().ok())
        .unwrap_or_else(|| panic!("no bound in: {line}"));
    let exact = 0.1 * std::f64::consts::PI * 18.0 / 1000.0;
    // Printed with three significant digits.
    assert!((bound / exact - 1.0).abs() < 1e-3, "{bound} against {exact}: {line}");
    assert!(
        text.contains("asked at approach speed 1.000e0, the settling speed tau_p g"),
        "{text}"
    );
    // The main job accepts its overlap, and the advice says the case does
    // (cases/cit-smoke.toml gives the reason beside the key); without the
    // key the same contact is advised against.
    assert!(
        line.contains("overlap by up to ~0.48 d_p")
            && line.contains("within the case's overlap_tolerance = 0.5 d_p (accepted there"),
        "{line}"
    );
    let text = std::fs::read_to_string(root("cases/cit-smoke.toml")).unwrap();
    let without: String = text
        .lines()
        .filter(|l| !l.starts_with("overlap_tolerance"))
        .collect::<Vec<_>>()
        .join("\n");
    let c = mesoflow_suite::TempCase::new(&without);
    let advice = advice_of(&c.file);
    assert!(
        advice.contains("overlap by up to ~0.48 d_p (v tau_col/pi), beyond overlap_tolerance = 0.1 d_p; tau_col <= 5.65e-3 keeps that under 0.1 d_p"),
        "{advice}"
    );
}
