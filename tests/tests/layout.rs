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
