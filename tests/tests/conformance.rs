//! `tightloop conformance` against the simulator, the UDP driver, a plant broken on purpose
//! and a plant that never comes up.

use std::time::{Duration, Instant};

use serde_json::Value;
use tests::{binary, scratch, serial, tightloop};

fn conformance(plant_cmd: &str, name: &str) -> (Option<i32>, Value, Duration) {
    let out = scratch(&format!("conformance_{name}"));
    let mut command = tightloop(); // builds the binaries first, outside the timed part
    let started = Instant::now();
    let output = command.args(["conformance", "--plant-cmd", plant_cmd, "--out"]).arg(&out).output().unwrap();
    let took = started.elapsed();
    let text = std::fs::read_to_string(out.join("conformance.json"))
        .unwrap_or_else(|_| panic!("no conformance.json: {}", String::from_utf8_lossy(&output.stderr)));
    (output.status.code(), serde_json::from_str(&text).unwrap(), took)
}

fn failed(report: &Value) -> Vec<String> {
    report["checks"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|c| c["passed"] != true)
        .map(|c| format!("{}: {}", c["name"].as_str().unwrap(), c["detail"]))
        .collect()
}

const ALL: [&str; 13] = [
    "comes_up",
    "session_accepted",
    "period_held",
    "k_contiguous",
    "applied_next_cycle",
    "rejects_invalid",
    "holds_when_withheld",
    "trips_after_n",
    "communication",
    "release_honoured",
    "session_mismatch_refused",
    "stop_gives_final",
    "restart_after_kill9",
];

#[test]
fn the_simulator_passes_every_check() {
    let _guard = serial();
    let plant = binary("tightloop-plant");
    let (code, report, _) = conformance(&format!("{} --prefix {{prefix}}", plant.display()), "sim");
    let names: Vec<&str> = report["checks"].as_array().unwrap().iter().map(|c| c["name"].as_str().unwrap()).collect();
    assert_eq!(names, ALL);
    assert_eq!(failed(&report), Vec::<String>::new());
    assert_eq!((code, &report["passed"]), (Some(0), &Value::Bool(true)));
}

#[test]
fn the_udp_driver_passes_every_check() {
    let _guard = serial();
    let (sim, driver) = (binary("device-sim"), binary("udp-driver"));
    let port = 20_000 + std::process::id() % 20_000;
    let cmd = format!(
        "{} --listen 127.0.0.1:{port} & exec {} --prefix {{prefix}} --device 127.0.0.1:{port}",
        sim.display(),
        driver.display()
    );
    let (code, report, _) = conformance(&cmd, "udp");
    let _ = std::process::Command::new("pkill").args(["-f", &format!("device-sim --listen 127.0.0.1:{port}")]).status();
    assert_eq!(failed(&report), Vec::<String>::new());
    assert_eq!(code, Some(0));
}

#[test]
fn a_plant_that_never_trips_fails_exactly_that_check() {
    let _guard = serial();
    let plant = binary("tightloop-plant");
    let (code, report, _) =
        conformance(&format!("{} --never-trip-broken-on-purpose --prefix {{prefix}}", plant.display()), "broken");
    let failed = failed(&report);
    assert_eq!(failed.len(), 1, "{failed:?}");
    assert!(failed[0].starts_with("trips_after_n: "), "{failed:?}");
    assert_eq!(code, Some(2));
}

#[test]
fn a_plant_that_exits_at_once_fails_quickly_with_a_clear_message() {
    let (code, report, took) = conformance("echo no robot here >&2; exit 7", "exits");
    assert_eq!(code, Some(2));
    let failed = failed(&report);
    assert_eq!(failed.len(), 1, "{failed:?}");
    assert!(failed[0].contains("exited at once") && failed[0].contains("no robot here"), "{failed:?}");
    assert!(took < Duration::from_secs(10), "{took:?}");
}
