//! Unit tests of the parent module.

use super::*;

#[test]
fn dotted_keys_create_and_replace() {
    let mut t: toml::Table = "[time]\ndt = 1.0\n".parse().unwrap();
    set_key(&mut t, "time.dt", toml::Value::Float(0.5)).unwrap();
    set_key(&mut t, "filter.pseudo_steps", toml::Value::Integer(4)).unwrap();
    assert_eq!(t["time"]["dt"].as_float(), Some(0.5));
    assert_eq!(t["filter"]["pseudo_steps"].as_integer(), Some(4));
    assert!(set_key(&mut t, "time.dt.x", toml::Value::Integer(1)).is_err());
    unset_key(&mut t, "time.dt").unwrap();
    assert!(unset_key(&mut t, "time.dt").is_err());
}

#[test]
fn pareto_front() {
    let row = |c: f64, e: f64| Row {
        label: String::new(),
        error: e,
        error_ci: f64::NAN,
        reference: false,
        s_per_tau_p: c,
        stages: vec![],
        steps: 0,
        wall_s: 0.0,
        pareto: false,
    };
    let mut rows = vec![
        row(1.0, 1.0),
        row(2.0, 0.5),
        row(3.0, 0.7),
        row(0.5, 2.0),
        row(2.0, 0.5),
    ];
    mark_pareto(&mut rows);
    let p: Vec<bool> = rows.iter().map(|r| r.pareto).collect();
    // (3, 0.7) is beaten by (2, 0.5); two equal points both stay.
    assert_eq!(p, vec![true, true, false, true, true]);
}

#[test]
fn slugs() {
    assert_eq!(slug("dt = 0.5, rk2"), "dt-0.5-rk2");
    assert_eq!(slug("N=4"), "N-4");
}
