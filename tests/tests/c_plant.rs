//! The C example plant, compiled with `cc` against include/tightloop.h and the workspace's
//! static library, under a supervised run and under `tightloop conformance`.

use std::path::PathBuf;
use std::process::{Command, Stdio};

use serde_json::Value;
use tests::{binary, prefix, scratch, serial, tightloop, workspace_root};

fn build_c_plant() -> PathBuf {
    // The static library sits beside the binaries; build it (a no-op when up to date).
    let dir = binary("tightloop").parent().unwrap().to_path_buf();
    let mut cargo = Command::new(std::env::var("CARGO").unwrap_or_else(|_| "cargo".into()));
    cargo
        .args(["build", "--quiet", "-p", "tightloop-capi", "--manifest-path"])
        .arg(workspace_root().join("Cargo.toml"));
    if dir.file_name().is_some_and(|n| n == "release") {
        cargo.arg("--release");
    }
    assert!(cargo.status().unwrap().success(), "cargo build -p tightloop-capi failed");
    let lib = dir.join("libtightloop_c.a");
    assert!(lib.exists(), "{} was not built", lib.display());
    let out = scratch("c_plant_build").join("c-plant");
    let root = workspace_root();
    let status = Command::new("cc")
        .args(["-O2", "-std=c11", "-Wall", "-Wextra", "-Werror", "-I"])
        .arg(root.join("include"))
        .arg(root.join("examples/c-plant/plant.c"))
        .arg(&lib)
        .args(["-lpthread", "-ldl", "-lm", "-o"])
        .arg(&out)
        .status()
        .expect("cc is installed");
    assert!(status.success(), "cc failed: {status}");
    out
}

#[test]
fn the_c_plant_runs_a_supervised_loop() {
    let _guard = serial();
    let plant = build_c_plant();
    let out = scratch("c_plant_run");
    let p = prefix("c-plant");
    let sup = tightloop()
        .args(["run", "--plant", "external", "--duration", "1", "--quiet", "--prefix", &p, "--out"])
        .arg(&out)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let status = Command::new(&plant).args(["--prefix", &p]).stderr(Stdio::piped()).output().unwrap();
    let output = sup.wait_with_output().unwrap();
    let report: Value = serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    assert!(status.status.success(), "{}", String::from_utf8_lossy(&status.stderr));
    assert_eq!(report["phase"], "done", "{report}\n{}", String::from_utf8_lossy(&output.stderr));
    assert_eq!((report["cycles"].as_u64(), report["last_k"].as_u64()), (Some(1000), Some(1000)), "{report}");
    assert_eq!(report["lost_cycles"], 0);
    let rmse = report["per_case"]["0"]["rmse_settled"][0].as_f64().unwrap();
    assert!(rmse.is_finite() && rmse < 0.05, "the C plant tracked: {rmse}");
}

#[test]
fn the_c_plant_passes_conformance() {
    let _guard = serial();
    let plant = build_c_plant();
    let out = scratch("c_plant_conformance");
    let output = tightloop()
        .args(["conformance", "--plant-cmd", &format!("{} --prefix {{prefix}}", plant.display()), "--out"])
        .arg(&out)
        .output()
        .unwrap();
    let report: Value = serde_json::from_str(&std::fs::read_to_string(out.join("conformance.json")).unwrap()).unwrap();
    let failed: Vec<&Value> = report["checks"].as_array().unwrap().iter().filter(|c| c["passed"] != true).collect();
    assert!(failed.is_empty(), "{failed:?}");
    assert_eq!(output.status.code(), Some(0));
}
