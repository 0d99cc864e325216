//! A third-party plugin (issue 6): the template in `templates/drag-plugin`
//! (the Tenneti, Garg & Subramaniam 2011 drag law) is copied to a temporary
//! directory outside the workspace, built there against the interface crate
//! alone, and loaded by path from a case run by the already built runtime,
//! which is not rebuilt. Physics check: one particle settling through gas
//! at rest, where αf = 1 and the law is Schiller & Naumann's, reaches the
//! terminal velocity w with w (1 + 0.15 (w dp/ν)^0.687) = τp g.

use std::path::Path;
use std::process::Command;

use mesoflow_suite::{bin, cli, column};

#[test]
fn the_template_plugin_builds_outside_the_workspace_and_runs_in_the_built_runtime() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("tenneti-drag");
    std::fs::create_dir_all(dir.join("src")).unwrap();
    let manifest = std::fs::read_to_string(root.join("templates/drag-plugin/Cargo.toml")).unwrap();
    assert!(manifest.contains("path = \"../../core/abi\""));
    let abi = root.join("core/abi").display().to_string();
    std::fs::write(
        dir.join("Cargo.toml"),
        manifest.replace("path = \"../../core/abi\"", &format!("path = \"{abi}\"")),
    )
    .unwrap();
    std::fs::copy(root.join("templates/drag-plugin/src/lib.rs"), dir.join("src/lib.rs")).unwrap();
    // The workspace's lock file: the same versions, already downloaded.
    std::fs::copy(root.join("Cargo.lock"), dir.join("Cargo.lock")).unwrap();
    let runtime = bin();
    let built_at = std::fs::metadata(&runtime).unwrap().modified().unwrap();
    let target = tmp.path().join("target");
    let o = Command::new(env!("CARGO"))
        .args(["build", "--release", "--offline", "--manifest-path"])
        .arg(dir.join("Cargo.toml"))
        .env("CARGO_TARGET_DIR", &target)
        .output()
        .expect("cargo");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let lib = target.join(format!(
        "release/{}tenneti_drag{}",
        std::env::consts::DLL_PREFIX,
        std::env::consts::DLL_SUFFIX
    ));
    assert!(lib.exists(), "{}", lib.display());

    // One particle, dimensionless: τp = g = 1, Re = τp g dp/ν = 1, so
    // Re_m = w (in units of τp g) and w (1 + 0.15 w^0.687) = 1.
    let case = tmp.path().join("case.toml");
    std::fs::write(
        &case,
        format!(
            r#"plugins = ["{}"]
[scene]
units = "dimensionless"
density_ratio = 1000.0
reynolds = 1.0
n_particles = 1
domain = [1.0, 1.0, 1.0]
[mesh]
cells = [4, 4, 4]
[time]
dt = 0.05
end = 25.0
[particles]
integrator = "exponential"
[fluid]
model = "prescribed"
[drag]
model = "tenneti"
[output]
monitor_every = 10
"#,
            lib.display()
        ),
    )
    .unwrap();
    let out = tmp.path().join("run");
    let o = cli(&[
        "run",
        &case.display().to_string(),
        "--out",
        &out.display().to_string(),
        "-q",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (mut lo, mut hi) = (0.0f64, 1.0f64);
    for _ in 0..200 {
        let w = 0.5 * (lo + hi);
        if w * (1.0 + 0.15 * w.powf(0.687)) > 1.0 {
            hi = w;
        } else {
            lo = w;
        }
    }
    let want = 0.5 * (lo + hi);
    let up = column(&out, "up_mean_x");
    let got = -up[up.len() - 1];
    eprintln!("tenneti (out of tree): terminal velocity {got:.12} vs {want:.12} (Stokes: 1)");
    assert!((got / want - 1.0).abs() < 1e-9, "{got} vs {want}");
    // The runtime was not rebuilt.
    assert_eq!(std::fs::metadata(&runtime).unwrap().modified().unwrap(), built_at);
}
