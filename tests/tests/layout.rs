//! docs/layout.md names every crate of the workspace, by path and by name, as `cargo
//! metadata` lists them: a crate added or moved without the map fails here.

use serde_json::Value;
use tests::workspace_root;

#[test]
fn docs_layout_names_every_workspace_member() {
    let root = workspace_root();
    let output = std::process::Command::new(std::env::var("CARGO").unwrap_or_else(|_| "cargo".into()))
        .args(["metadata", "--no-deps", "--offline", "--format-version", "1", "--manifest-path"])
        .arg(root.join("Cargo.toml"))
        .output()
        .expect("cargo metadata runs");
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let metadata: Value = serde_json::from_slice(&output.stdout).unwrap();
    let layout = std::fs::read_to_string(root.join("docs/layout.md")).unwrap();
    let root_text = root.canonicalize().unwrap().display().to_string();
    let packages = metadata["packages"].as_array().unwrap();
    assert!(packages.len() >= 10, "{} packages", packages.len());
    for package in packages {
        let name = package["name"].as_str().unwrap();
        let manifest = package["manifest_path"].as_str().unwrap();
        let dir = manifest.trim_end_matches("Cargo.toml").trim_start_matches(&root_text).trim_matches('/');
        let path = if dir.is_empty() { "src/".to_owned() } else { format!("{dir}/") };
        let row = layout.lines().find(|l| l.starts_with(&format!("| `{path}`")));
        let row = row.unwrap_or_else(|| panic!("docs/layout.md has no row for `{path}` ({name})"));
        assert!(row.contains(&format!("`{name}`")), "docs/layout.md's row for `{path}` does not name `{name}`: {row}");
    }
}

/// Every Rust file of the workspace, but the build's own.
fn sources(dir: &std::path::Path, out: &mut Vec<std::path::PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        let name = path.file_name().unwrap().to_string_lossy().into_owned();
        if path.is_dir() {
            if !matches!(name.as_str(), "target" | ".git" | "shared") {
                sources(&path, out);
            }
        } else if name.ends_with(".rs") {
            out.push(path);
        }
    }
}

#[test]
fn iceoryx2_nodes_services_and_ports_are_built_in_the_contract_crate_alone() {
    let root = workspace_root();
    let mut files = Vec::new();
    sources(&root, &mut files);
    assert!(files.len() > 50, "the walk found only {} files", files.len());
    let builders = [
        "NodeBuilder",
        "service_builder(",
        "publisher_builder(",
        "subscriber_builder(",
        "listener_builder(",
        "notifier_builder(",
    ];
    let mut outside = Vec::new();
    let mut inside = 0;
    for file in &files {
        let text = std::fs::read_to_string(file).unwrap();
        let found = builders.iter().filter(|b| text.contains(*b)).count();
        if file.starts_with(root.join("contract/src")) {
            inside += found;
        } else if found > 0 && file != &root.join("tests/tests/layout.rs") {
            outside.push(file.strip_prefix(&root).unwrap().display().to_string());
        }
    }
    assert!(inside >= builders.len(), "the contract crate builds {inside} kinds of port: did the walk miss it?");
    assert!(outside.is_empty(), "iceoryx2 builders outside the contract crate: {outside:?}");
}
