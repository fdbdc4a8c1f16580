//! A plant started on its own (`--plant external`): the session, a UDP hardware driver, a
//! mismatched plant, a plant killed mid-run, one stopped by SIGTERM, and Ctrl-C while the
//! supervisor waits.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;
use tests::{binary, prefix, scratch, serial, tightloop};

fn read_report(out: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).expect("report.json")).unwrap()
}

/// A copy of the default scenario with `edits` applied, and a trip rule the host's own
/// stalls cannot meet (these tests are of the driver, not of the host).
fn scenario(dir: &Path, name: &str, edits: &[(&str, &str)]) -> String {
    let mut text = std::fs::read_to_string(tests::workspace_root().join("config/scenarios/default.toml")).unwrap();
    text =
        text.replace("trip_after_misses = 20", "trip_after_misses = 1000").replace("settle_s = 1.0", "settle_s = 0.2");
    for (from, to) in edits {
        assert!(text.contains(from), "{from}");
        text = text.replace(from, to);
    }
    let path = dir.join(name);
    std::fs::write(&path, text).unwrap();
    path.to_str().unwrap().to_owned()
}

fn supervisor(scenario: &str, prefix: &str, out: &Path) -> Child {
    tightloop()
        .args(["run", "--plant", "external", "--scenario", scenario, "--quiet", "--prefix", prefix, "--out"])
        .arg(out)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

/// A supervisor waiting for an external plant, and the simulator started beside it as that
/// plant, 1.5 s into the default scenario's 10 s: the run's folder and both processes.
fn plant_beside(name: &str) -> (std::path::PathBuf, Child, Child) {
    let dir = scratch(name);
    let out = dir.join("run");
    let p = prefix(name);
    let sup = supervisor(&scenario(&dir, "s.toml", &[]), &p, &out);
    let plant = Command::new(binary("tightloop-plant"))
        .args(["--prefix", &p, "--core", "1", "--start-timeout", "20"])
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_millis(1500));
    (out, sup, plant)
}

fn kill(child: &mut Child) {
    let _ = child.kill();
    let _ = child.wait();
}

#[test]
fn a_udp_hardware_driver_runs_a_supervised_loop() {
    let _guard = serial();
    let dir = scratch("udp");
    let out = dir.join("run");
    let p = prefix("udp");
    let mut device =
        Command::new(binary("device-sim")).args(["--listen", "127.0.0.1:0"]).stdout(Stdio::piped()).spawn().unwrap();
    let mut address = String::new();
    BufReader::new(device.stdout.take().unwrap()).read_line(&mut address).unwrap();
    let sup = supervisor(&scenario(&dir, "s.toml", &[("duration_s = 10.0", "duration_s = 1.0")]), &p, &out);
    let mut driver = Command::new(binary("udp-driver"))
        .args([
            "--prefix",
            &p,
            "--core",
            "1",
            "--cpu-dma-latency",
            "0",
            "--start-timeout",
            "20",
            "--device",
            address.trim(),
            // The device simulator is an unpinned process of this host: a stall of the host
            // (gaps of up to about 25 ms) silences it for as long, and 20 lost answers in a
            // row (the driver's default, 16 ms) would fault a sound loop. The test is of the
            // loop over UDP; each lost answer still costs its 800 µs wait, which the report shows
            // as late or skipped cycles.
            "--max-lost-in-a-row",
            "1000",
        ])
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    let output = sup.wait_with_output().unwrap();
    let driver_status = driver.wait().unwrap();
    kill(&mut device);
    let report = read_report(&out);
    assert_eq!(report["phase"], "done", "{report}\n{}", String::from_utf8_lossy(&output.stderr));
    assert_eq!(report["session"]["accepted"], true, "{report}");
    assert_eq!(report["cycles"], 1000, "{report}");
    assert_eq!(report["last_k"], 1000, "{report}");
    assert_eq!(report["lost_cycles"], 0, "{report}");
    assert!(driver_status.success(), "the driver ends cleanly: {driver_status}");
    // What the external driver obtained, read off its process by the supervisor: pinned to
    // the core it was given, its memory locked, PM QoS held.
    let obtained = &report["obtained"]["plant"];
    assert_eq!(report["processes"]["plant"]["pid"], driver.id(), "{}", report["processes"]);
    assert_eq!(obtained["core"], 1, "{obtained}");
    assert!(obtained["pinning"].as_str().unwrap().starts_with("ok (observed"), "{obtained}");
    assert!(obtained["mlockall"].as_str().unwrap().starts_with("ok (observed"), "{obtained}");
    assert!(obtained["pm_qos"].as_str().unwrap().starts_with("held (observed"), "{obtained}");
    // The loop closed over UDP: the robot tracked the reference. (A hardware plant does not
    // know the disturbance case; its samples say case 0.)
    let rmse = report["per_case"]["0"]["rmse_settled"][0].as_f64().unwrap();
    assert!(rmse.is_finite() && rmse < 0.05, "settled RMSE {rmse}: {report}");
    assert!(report["latency_ns"]["p50"].as_u64().unwrap() > 0, "{report}");
}

#[test]
fn a_plant_whose_run_disagrees_is_refused_with_a_report() {
    let _guard = serial();
    let dir = scratch("mismatch");
    for (name, plant_edit, needle) in [
        ("longer", ("duration_s = 10.0", "duration_s = 3.0"), "3000 cycles"),
        ("shorter", ("duration_s = 10.0", "duration_s = 0.5"), "500 cycles"),
        ("rate", ("rate_hz = 1000", "rate_hz = 2000"), "2000 Hz"),
    ] {
        let out = dir.join(name);
        let p = prefix(&format!("mismatch-{name}"));
        let ours = scenario(&dir, &format!("{name}-supervisor.toml"), &[("duration_s = 10.0", "duration_s = 1.0")]);
        let theirs = scenario(&dir, &format!("{name}-plant.toml"), &[plant_edit]);
        let sup = supervisor(&ours, &p, &out);
        let plant = Command::new(binary("tightloop-plant"))
            .args(["--prefix", &p, "--start-timeout", "20", "--scenario", &theirs])
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let output = sup.wait_with_output().unwrap();
        let plant_output = plant.wait_with_output().unwrap();
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert_eq!(output.status.code(), Some(2), "{name}: {stderr}");
        assert!(!stderr.contains("panicked"), "{name}: {stderr}");
        assert!(stderr.contains("refused the session") && stderr.contains(needle), "{name}: {stderr}");
        let report = read_report(&out);
        assert_eq!(report["phase"], "session", "{name}: {report}");
        assert!(report["verdict_reasons"][0].as_str().unwrap().contains(needle), "{name}: {report}");
        // The plant says so too, and exits with an error.
        assert!(!plant_output.status.success(), "{name}");
        assert!(String::from_utf8_lossy(&plant_output.stderr).contains("refused"), "{name}");
    }
}

#[test]
fn a_plant_killed_mid_run_is_reported_gone_within_100_ms() {
    let _guard = serial();
    let (out, sup, mut plant) = plant_beside("gone");
    plant.kill().unwrap();
    let killed = Instant::now();
    let _ = plant.wait();
    let output = sup.wait_with_output().unwrap();
    let took = killed.elapsed();
    let report = read_report(&out);
    assert_eq!(output.status.code(), Some(2), "{report}");
    let reasons = report["verdict_reasons"].to_string();
    assert!(reasons.contains("plant gone at cycle") && reasons.contains("100 ms"), "{reasons}");
    // Detection is 100 ms of silence; the rest is the teardown (RELEASE, the controller's exit).
    assert!(took < Duration::from_secs(4), "the supervisor took {took:?} after the kill");
    let last_k = report["last_k"].as_u64().unwrap();
    assert!((500..9000).contains(&last_k), "{last_k}");
}

#[test]
fn an_external_plant_that_takes_sigterm_ends_the_run_on_its_side_without_a_contract_violation() {
    let _guard = serial();
    let (out, sup, mut plant) = plant_beside("sigterm");
    // SAFETY: kill sends a signal to the child this test started.
    assert_eq!(unsafe { libc::kill(plant.id() as i32, libc::SIGTERM) }, 0);
    let plant_status = plant.wait().unwrap();
    let output = sup.wait_with_output().unwrap();
    let report = read_report(&out);
    assert!(plant_status.success(), "the plant stops safely on SIGTERM: {plant_status}");
    assert_eq!(output.status.code(), Some(2), "{report}");
    let reasons = report["verdict_reasons"].to_string();
    assert!(
        reasons.contains("the plant ended the run at cycle") && reasons.contains("termination signal"),
        "{reasons}"
    );
    assert!(!reasons.contains("contract violation"), "{reasons}");
    // Its FINAL state came, with the flag, and nothing was lost before it.
    assert_eq!(report["lost_cycles"], 0, "{report}");
    let last_k = report["last_k"].as_u64().unwrap();
    assert!((500..9000).contains(&last_k), "{last_k}");
}

#[test]
fn a_plant_that_subscribes_to_the_session_after_commands_still_gets_it() {
    let _guard = serial();
    let dir = scratch("late-session");
    let out = dir.join("run");
    let p = prefix("late-session");
    let sup = supervisor(&scenario(&dir, "s.toml", &[("duration_s = 10.0", "duration_s = 1.0")]), &p, &out);
    // Commands first, the session 700 ms later: the supervisor's first offer goes to nobody.
    let mut plant = Command::new(binary("tightloop-plant"))
        .args(["--prefix", &p, "--start-timeout", "20", "--session-late-ms", "700"])
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    let output = sup.wait_with_output().unwrap();
    let plant_status = plant.wait().unwrap();
    let report = read_report(&out);
    assert!(plant_status.success(), "{plant_status}");
    assert!(output.status.code().is_some_and(|c| c == 0 || c == 2), "{report}");
    assert_eq!(report["phase"], "done", "{report}");
    assert_eq!(report["last_k"], 1000, "{report}");
}

#[test]
fn ctrl_c_while_waiting_for_a_plant_still_writes_a_report() {
    let _guard = serial();
    let dir = scratch("waiting");
    let out = dir.join("run");
    let sup = supervisor("default", &prefix("waiting"), &out);
    let pids = (0..100)
        .find_map(|_| {
            std::thread::sleep(Duration::from_millis(50));
            std::fs::read_to_string(out.join("pids.json")).ok().and_then(|t| serde_json::from_str::<Value>(&t).ok())
        })
        .expect("pids.json");
    std::thread::sleep(Duration::from_millis(300));
    // SAFETY: signalling the supervisor we started, as a terminal's Ctrl-C would.
    assert_eq!(unsafe { libc::kill(pids["supervisor"].as_i64().unwrap() as i32, libc::SIGINT) }, 0);
    let output = sup.wait_with_output().unwrap();
    assert_eq!(output.status.code(), Some(2));
    let report = read_report(&out);
    assert_eq!(report["interrupted"], true, "{report}");
    assert!(report["phase"].as_str().unwrap().starts_with("waiting for a plant"), "{report}");
    assert!(String::from_utf8_lossy(&output.stdout).contains("before the loop started"));
}
