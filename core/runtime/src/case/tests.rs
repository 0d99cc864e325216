//! Unit tests of the parent module.

use super::*;

const PAPER: &str = r#"
[scene]
units = "dimensionless"
density_ratio = 1000
reynolds = 1
volume_fraction = 0.01
domain = [64, 16, 16]
[mesh]
cells = [2048, 512, 512]
[time]
dt = 0.01
end = 1.0
[fluid]
model = "prescribed"
"#;

fn case(src: &str) -> Result<Case, CaseError> {
    Case::from_source("x.toml", Path::new("."), "x", src)
}

#[test]
fn dimensionless_paper_scene_resolves_to_the_papers_numbers() {
    let c = case(PAPER).unwrap();
    let s = c.scene;
    assert!((s.tau_p - 1.0).abs() < 1e-14);
    assert!((s.tau_p * c.g * s.d_p / s.nu - 1.0).abs() < 1e-14);
    assert!((c.length_scale / s.d_p - 1000.0 / 18.0).abs() < 1e-10);
    // ⟨αp⟩ V / Vp = 5.37e7 particles (docs/validation.md, "Scales of the paper's case").
    assert!((s.n_particles as f64 / 5.37e7 - 1.0).abs() < 2e-3, "{}", s.n_particles);
    assert!((c.mass_loading() - 10.10).abs() < 5e-3);
    assert!((s.mesh.spacing[0] / s.d_p - 1.736).abs() < 1e-3);
}

#[test]
fn reynolds_other_than_one_keeps_tau_p_and_re() {
    let c = case(&PAPER.replace("reynolds = 1", "reynolds = 2.5")).unwrap();
    let s = c.scene;
    assert!((s.tau_p - 1.0).abs() < 1e-14);
    assert!((s.tau_p * c.g * s.d_p / s.nu - 2.5).abs() < 1e-13);
}

#[test]
fn si_scene_derives_tau_p() {
    let src = r#"
[scene]
units = "si"
rho_p = 2500
rho_f = 1.2
d_p = 1e-4
nu = 1.5e-5
g = 9.81
n_particles = 10
domain = [0.01, 0.01, 0.01]
[mesh]
cells = [4, 4, 4]
[time]
dt = 1e-4
steps = 3
[fluid]
model = "prescribed"
"#;
    let c = case(src).unwrap();
    let tau = 2500.0 * 1e-8 / (18.0 * 1.2 * 1.5e-5);
    assert!((c.scene.tau_p / tau - 1.0).abs() < 1e-14);
    assert!((c.length_scale - tau * tau * 9.81).abs() < 1e-15);
}

#[test]
fn errors_name_file_line_and_column() {
    let e = case(&PAPER.replace("reynolds = 1", "reynolds = -1")).unwrap_err().0;
    assert_eq!(e, "x.toml:5:12: scene.reynolds: must be a finite number > 0 (got -1)");
    let e = case(&PAPER.replace("volume_fraction = 0.01", "volume_fraction = 1.5"))
        .unwrap_err()
        .0;
    assert!(
        e.starts_with("x.toml:6:19: scene.volume_fraction: must be in (0, 1)"),
        "{e}"
    );
    let e = case(&PAPER.replace("[mesh]", "[mesh]\nfoo = 1")).unwrap_err().0;
    assert!(e.starts_with("x.toml:9:1: unknown field `foo`"), "{e}");
}
