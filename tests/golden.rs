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

use mesoflow_suite::{golden_digests, TempCase, GOLDEN_CASE};

#[test]
fn the_golden_run_matches_its_committed_digests_bitwise() {
    let case = TempCase::new(GOLDEN_CASE);
    case.run(2).expect("golden run");
    let got = golden_digests(&case.out());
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
