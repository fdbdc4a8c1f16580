//! The C example plant, compiled with `cc` against include/tightloop.h and the workspace's
//! static library, under a supervised run and under `tightloop conformance`.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use serde_json::Value;
use tests::{prefix, scratch, serial, tightloop};

fn build_c_plant() -> PathBuf {
    tests::build_c("examples/c-plant/plant.c", "c-plant")
}

/// A supervised run with `flags` and the C plant beside it, under prefix `p`: both end well,
/// and the run reaches its end. Returns the report.
fn run_beside(plant: &Path, p: &str, out: &Path, flags: &[&str]) -> Value {
    let sup = tightloop()
        .args(["run", "--plant", "external", "--quiet", "--prefix", p])
        .args(flags)
        .arg("--out")
        .arg(out)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let status = Command::new(plant).args(["--prefix", p]).stderr(Stdio::piped()).output().unwrap();
    let output = sup.wait_with_output().unwrap();
    let report: Value = serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    assert!(status.status.success(), "{}", String::from_utf8_lossy(&status.stderr));
    assert_eq!(report["phase"], "done", "{report}\n{}", String::from_utf8_lossy(&output.stderr));
    report
}

#[test]
fn the_c_plant_runs_a_supervised_loop() {
    let _guard = serial();
    let plant = build_c_plant();
    let out = scratch("c_plant_run");
    let p = prefix("c-plant");
    // A host stall must not trip it: the test is of the C plant's loop.
    let scenario = tests::patient_default_scenario(&scratch("c_plant_cfg"));
    let report = run_beside(&plant, &p, &out, &["--duration", "1", "--scenario", scenario.to_str().unwrap()]);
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
    let checks = report["checks"].as_array().unwrap();
    assert_eq!(checks.len(), 13, "{report}");
    let failed: Vec<&Value> = checks.iter().filter(|c| c["passed"] != true).collect();
    assert!(failed.is_empty(), "{failed:?}");
    assert_eq!(output.status.code(), Some(0));
}

#[test]
fn the_c_plant_takes_a_hot_standby_over_from_a_killed_primary() {
    let _guard = serial();
    let plant = build_c_plant();
    let out = scratch("c_plant_standby");
    let p = prefix("c-plant-standby");
    // The takeover after 40 misses in a row (40 ms), above the host's stalls (gaps of up to
    // about 25 ms, which both controllers miss together), so that only the kill makes it; a
    // trip rule far above that, and the kill at 1 s of 3 s would trip the run without a
    // standby (2000 cycles of silence).
    let scenario = tests::patient_default_scenario(&scratch("c_plant_standby_cfg"));
    let flags = ["--duration", "3", "--takeover-after", "40", "--drill", "kill-controller@1", "--scenario"];
    let report = run_beside(&plant, &p, &out, &[&flags[..], &[scenario.to_str().unwrap()]].concat());
    assert_eq!(report["trips"], 0, "{report}");
    let standby = &report["standby"];
    assert_eq!(standby["took_over"], true, "{standby}");
    let kill = report["drills"].as_array().unwrap().iter().find(|d| d["kind"] == "kill-controller").unwrap();
    assert_eq!(kill["outcome"], "took_over", "{kill}");
    assert_eq!(report["last_k"].as_u64(), Some(3000), "the C plant ran to its last cycle under the standby");
}
