//! The layout the next steps build on: the engine (`core/runtime`, crate
//! `mesoflow`) links no plotting, statistics-test or command-line crate —
//! those belong to the tools above it (`core/tools`) — and the engine's
//! sources do not reach up into the tools.

use std::path::Path;

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

#[test]
fn the_engine_depends_on_no_tool_crate_and_no_tool_module() {
    let manifest: toml::Table = std::fs::read_to_string(root().join("core/runtime/Cargo.toml"))
        .unwrap()
        .parse()
        .unwrap();
    let deps = manifest["dependencies"].as_table().unwrap();
    for banned in ["plotters", "statrs", "clap", "mesoflow-tools"] {
        assert!(!deps.contains_key(banned), "the engine depends on {banned}");
    }
    let mut stack = vec![root().join("core/runtime/src")];
    let mut files = 0;
    while let Some(dir) = stack.pop() {
        for e in std::fs::read_dir(&dir).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
                continue;
            }
            let text = std::fs::read_to_string(&p).unwrap();
            files += 1;
            assert!(!text.contains("mesoflow_tools"), "{} uses the tools crate", p.display());
        }
    }
    assert!(files > 10, "read {files} engine files");
}
