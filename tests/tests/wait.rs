//! The controller's predictive wait through the real processes: it answers every state and,
//! sleeping until shortly before each is due, uses a fraction of a spinner's CPU; lockstep,
//! which has no clock to predict from, refuses it.

use serde_json::Value;
use tests::{prefix, scratch, serial, tightloop};

#[test]
fn a_predictive_controller_answers_every_cycle_and_sleeps_between_them() {
    let _serial = serial();
    let out = scratch("wait_predictive");
    // A host stall must not trip the run: the test is of the wait.
    let scenario = tests::patient_default_scenario(&scratch("wait_predictive_cfg"));
    let output = tightloop()
        .args(["run", "--duration", "2", "--quiet", "--wait", "predictive", "--prefix", &prefix("wait_predictive")])
        .arg("--scenario")
        .arg(&scenario)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(matches!(output.status.code(), Some(0 | 2)), "{}", String::from_utf8_lossy(&output.stderr));
    let report: Value = serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["wait"], "predictive");
    assert_eq!(report["cycles"], 2000, "{}", report["verdict_reasons"]);
    let c = &report["processes"]["controller_outcome"];
    let integrated = c["answered"].as_u64().unwrap() + c["passed_over"].as_u64().unwrap();
    // Every state the plant published before its FINAL one is integrated: the cycles it did
    // not skip (a host stall skips some; their states never exist).
    let skipped = report["skipped_cycles"].as_u64().unwrap();
    assert_eq!(integrated + skipped, 2000, "{c}, skipped {skipped}");
    // A spinner would be on CPU for the whole 2 s; a predictive wait spins about 50 µs of
    // each 1 ms period. Half the run is a margin any machine meets.
    let cpu_ns = c["cpu_ns"].as_u64().unwrap();
    assert!(cpu_ns > 0 && cpu_ns < 1_000_000_000, "controller on CPU {cpu_ns} ns of a 2 s run: {c}");
}

#[test]
fn lockstep_refuses_a_predictive_wait_before_anything_starts() {
    let out = scratch("wait_predictive_lockstep");
    let output = tightloop()
        .args(["run", "--lockstep", "--duration", "0.1", "--wait", "predictive", "--quiet"])
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert_eq!(output.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("--wait predictive") && stderr.contains("lockstep"), "{stderr}");
    assert!(!out.join("report.json").exists());
}
