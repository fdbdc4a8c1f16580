//! `tightloop doctor`: the host-readiness report, through the real binary.

use serde_json::Value;
use tests::{scratch, serial, tightloop};

#[test]
fn doctor_json_has_every_field_with_its_type() {
    let _guard = serial(); // it spins on both cores
    let out = scratch("doctor");
    let output = tightloop().args(["doctor", "--seconds", "0.2", "--json", "--out"]).arg(&out).output().unwrap();
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let d: Value = serde_json::from_slice(&output.stdout).expect("JSON on stdout");
    assert!(d["kernel"].is_string() && d["clocksource"].is_string(), "{d}");
    assert!(d["realtime_kernel"].is_boolean(), "{d}");
    assert!(d["cores"].as_u64().unwrap() >= 1, "{d}");
    assert!(d["can_sched_fifo"].is_boolean() && d["can_mlockall"].is_boolean(), "{d}");
    let noise = d["noise"].as_array().unwrap();
    assert!(!noise.is_empty(), "{d}");
    for n in noise.iter().chain(d["noise_alone"].as_array().unwrap()) {
        let f = n["stolen_fraction"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&f), "{n}");
        assert!(n["max_gap_ns"].is_u64() && n["gaps_over_1ms"].is_u64(), "{n}");
    }
    let rates = d["rates"].as_array().unwrap();
    assert_eq!(rates.iter().map(|r| r["hz"].as_u64().unwrap()).collect::<Vec<_>>(), [1000, 2000, 5000, 10000]);
    for r in rates {
        assert!(["holds", "marginal", "cannot_hold"].contains(&r["verdict"].as_str().unwrap()), "{r}");
        assert!(!r["reason"].as_str().unwrap().is_empty(), "{r}");
    }
    assert_eq!(d["wake_up"].as_array().unwrap().len(), 3, "{d}");
    // The same report in the out folder.
    let saved: Value = serde_json::from_str(&std::fs::read_to_string(out.join("doctor.json")).unwrap()).unwrap();
    assert_eq!(saved["rates"], d["rates"]);
}

#[test]
fn doctor_refuses_bad_input_with_one_line() {
    for (args, needle) in [
        (vec!["--seconds", "0"], "--seconds"),
        (vec!["--seconds", "-1"], "--seconds"),
        (vec!["--seconds", "1e9"], "--seconds"),
        (vec!["--seconds", "NaN"], "--seconds"),
        (vec!["--seconds", "soon"], "soon"),
        (vec!["--out", "/proc/version/x"], "--out"),
    ] {
        let output = tightloop().arg("doctor").args(&args).output().unwrap();
        let err = String::from_utf8_lossy(&output.stderr);
        assert!(!output.status.success(), "{args:?} was accepted");
        assert!(err.contains(needle), "{args:?}: {err}");
        assert!(!err.contains("panicked"), "{args:?}: {err}");
        assert!(err.trim().lines().count() <= 4, "{args:?}: one clear error, got {err}");
    }
}
