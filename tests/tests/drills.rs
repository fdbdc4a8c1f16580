//! Drills through the real processes: each kind injected on purpose, detected, and reported
//! with the outcome the plant met it with; bad drill specs refused before anything starts.

use serde_json::Value;
use tests::{prefix, scratch, serial, tightloop};

fn run_with(drills: &[&str], duration: &str, name: &str, trip_after: u32) -> Value {
    run_with_flags(drills, &[], duration, name, trip_after)
}

fn run_with_flags(drills: &[&str], flags: &[&str], duration: &str, name: &str, trip_after: u32) -> Value {
    let out = scratch(name);
    let scenario = tests::default_scenario_tripping_after(&scratch(&format!("{name}_cfg")), trip_after);
    let mut cmd = tightloop();
    cmd.args(["run", "--duration", duration, "--quiet", "--prefix", &prefix(name), "--scenario"]).arg(&scenario);
    cmd.arg("--out").arg(&out).args(flags);
    for d in drills {
        cmd.args(["--drill", d]);
    }
    let output = cmd.output().unwrap();
    assert!(matches!(output.status.code(), Some(0 | 2)), "{}", String::from_utf8_lossy(&output.stderr));
    let report: Value = serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    // Whatever the drills did to them, the supervisor collected its children: none is left
    // running, and none as a zombie.
    let pids: Value = serde_json::from_str(&std::fs::read_to_string(out.join("pids.json")).unwrap()).unwrap();
    for (role, binary) in
        [("controller", "tightloop-contr"), ("standby", "tightloop-contr"), ("plant", "tightloop-plant")]
    {
        if let Some(pid) = pids[role].as_u64() {
            // A pid taken again by another process since is not the child (the kernel cuts a
            // command name to 15 bytes).
            let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
            let ours = status.lines().any(|l| l.strip_prefix("Name:").is_some_and(|n| n.trim() == binary));
            assert!(!ours, "the {role} (pid {pid}) is still there after the run: {status}");
        }
    }
    // The drills are in the recording: the rebuilt report has them the same.
    let rebuilt = scratch(&format!("{name}_rebuilt"));
    let status = tightloop().arg("report").arg(&out).arg("--out").arg(&rebuilt).output().unwrap();
    assert!(status.status.success(), "{}", String::from_utf8_lossy(&status.stderr));
    let again: Value = serde_json::from_str(&std::fs::read_to_string(rebuilt.join("report.json")).unwrap()).unwrap();
    assert_eq!(again["drills"], report["drills"]);
    assert_eq!(again["standby"], report["standby"]);
    report
}

fn drill<'a>(report: &'a Value, kind: &str) -> &'a Value {
    report["drills"]
        .as_array()
        .unwrap()
        .iter()
        .find(|d| d["kind"] == kind)
        .unwrap_or_else(|| panic!("{kind}: {report}"))
}

/// Injected at (about) its cycle, detected after it within `within_ms`, no samples lost.
fn check(d: &Value, outcome: &str, within_ms: f64) {
    let (planned, at) = (d["planned_k"].as_u64().unwrap(), d["at_k"].as_u64().unwrap());
    // Signals go out when the supervisor sees the cycle (it drains every 5 ms or so).
    assert!((planned..planned + 60).contains(&at), "{d}");
    let detected = d["detected_k"].as_u64().unwrap_or_else(|| panic!("not detected: {d}"));
    assert!(detected >= at, "{d}");
    let ms = d["detect_ns"].as_f64().unwrap() / 1e6;
    assert!(ms <= within_ms, "detected in {ms} ms: {d}");
    assert_eq!(d["outcome"], outcome, "{d}");
    assert_eq!(d["lost_samples"], 0, "{d}");
    assert_eq!(d["trace_intact"], true, "{d}");
}

#[test]
fn faults_the_loop_survives_are_detected_and_recovered_from() {
    let _guard = serial();
    let r = run_with(
        &[
            "stop-controller@1:10",
            "nan-torque@1.5",
            "limit-torque@2",
            "delay-controller@2.5:3000x2",
            "stop-supervisor@3:50",
        ],
        "4",
        "drills_survived",
        // The host alone can stall the controller for 20 ms (a trip at 1 kHz); this run is of
        // the drills, so it trips only after 1000 misses in a row.
        1000,
    );
    assert_eq!(r["trips"], 0, "{r}");
    // A stopped controller: the plant holds the last torque from the next deadline on, and
    // the controller answers again after 10 ms.
    let stop = drill(&r, "stop-controller");
    check(stop, "recovered", 20.0);
    // Missed, or skipped where the host stalled the plant over the same cycles.
    let missed_or_skipped = |d: &Value| d["misses"].as_u64().unwrap() + d["skipped"].as_u64().unwrap();
    assert!(missed_or_skipped(stop) >= 5, "{stop}");
    // A NaN and an over-limit torque: rejected at the deadline of the cycle they answer.
    for kind in ["nan-torque", "limit-torque"] {
        let d = drill(&r, kind);
        check(d, "rejected", 5.0);
        // At its cycle, or the next answered one if the controller passed over that state, or
        // the plant skipped cycles.
        let (at, detected) = (d["at_k"].as_u64().unwrap(), d["detected_k"].as_u64().unwrap());
        assert!(detected <= at + 2 + d["skipped"].as_u64().unwrap(), "{d}");
        assert!(d["rejected"].as_u64().unwrap() >= 1, "{d}");
    }
    // 3 ms of delay on two cycles at 1 kHz: both answers late.
    let delay = drill(&r, "delay-controller");
    check(delay, "recovered", 5.0);
    assert!(missed_or_skipped(delay) >= 2, "{delay}");
    // The supervisor stopped for 50 ms: it reads the buffered samples on, none lost.
    let sup = drill(&r, "stop-supervisor");
    check(sup, "recovered", 1000.0);
    assert!(sup["detect_ns"].as_u64().unwrap() >= 45_000_000, "{sup}");
    assert_eq!(r["lost_cycles"], 0, "{r}");
    assert_eq!(r["cycles"], 4000, "{r}");
}

#[test]
fn a_killed_controller_trips_the_plant_and_a_killed_plant_ends_the_run() {
    let _guard = serial();
    // A trip rule of 100, above the host's own stalls of the controller (up to about 25 ms),
    // which would trip the run before the drill; far below the kill's 2000 cycles of silence.
    let r = run_with(&["kill-controller@1"], "3", "drills_kill_controller", 100);
    let d = drill(&r, "kill-controller");
    check(d, "tripped", 10.0);
    assert_eq!(r["trips"], 1, "{r}");
    assert!(d["misses"].as_u64().unwrap() >= 100, "trips after 100 misses in a row: {d}");

    let r = run_with(&["kill-plant@1"], "3", "drills_kill_plant", 100);
    let d = drill(&r, "kill-plant");
    // Seen by the supervisor (the child exited, or 100 ms of silence).
    check(d, "tripped", 250.0);
    assert_eq!(r["verdict"], "fail");
    assert!(r["verdict_reasons"].to_string().contains("the plant was killed"), "{r}");
}

#[test]
fn a_hot_standby_takes_over_from_a_killed_primary_without_a_trip() {
    let _guard = serial();
    // The trip rule is 1000 misses in a row here, so that a 20 ms stall of the host cannot
    // trip the run; a kill at 2 s of a 5 s run without a standby still trips it (3000
    // cycles of silence), which the takeover must prevent. The takeover rule, 40 misses in a
    // row, is above the host's stalls too (both controllers miss those together): only the
    // kill makes it, and the drill's outcome says so.
    let m = 40u64;
    let r = run_with_flags(&["kill-controller@2"], &["--takeover-after", "40"], "5", "standby_takeover", 1000);
    let s = &r["standby"];
    assert_eq!(r["trips"], 0, "{r}");
    assert_eq!(r["lost_samples"], 0, "{r}");
    assert_eq!(s["took_over"], true, "{s}");
    let d = drill(&r, "kill-controller");
    assert_eq!(d["outcome"], "took_over", "a takeover outside the drill's window: {s} {d}");
    check(d, "took_over", 10.0);
    // The takeover comes after exactly M of the primary's misses in a row, after the kill.
    let (at, takeover) = (d["at_k"].as_u64().unwrap(), s["takeover_k"].as_u64().unwrap());
    assert!(takeover > at && takeover <= at + m + 60, "{s} {d}");
    // M misses, plus any the standby missed too (a host stall of the core they share).
    let before = s["misses_before_takeover"].as_u64().unwrap();
    let both_silent = s["standby_silent_before_takeover"].as_u64().unwrap();
    assert!(before >= m && before - m <= both_silent, "{s}");
    // The shadow answered the same states as the primary with the same law state, bit for
    // bit, on (nearly) every cycle before the kill.
    assert_eq!(s["shadow"]["divergent_cycles"], 0, "{s}");
    assert!(s["shadow"]["compared_cycles"].as_u64().unwrap() >= at * 8 / 10, "{s}");
    // The standby continues the primary's control: the tracking error after the takeover
    // stays within twice the settled error before it, on each joint.
    for (j, ratio) in s["rmse_after_over_before"].as_array().unwrap().iter().enumerate() {
        assert!(ratio.as_f64().unwrap() <= 2.0, "joint {}: {s}", j + 1);
    }
}

#[test]
fn bad_drills_get_one_clear_error() {
    // A drill that does not parse is a usage error (2, as every bad flag); one that parses
    // but does not fit the run is refused by the scenario's validation (1).
    for (spec, expect, code) in [
        ("foo@1", "unknown drill `foo`", 2),
        ("stop-controller@1", "needs an argument in ms", 2),
        ("kill-plant@1:5", "takes no argument", 2),
        ("nan-torque@9", "not within the 2 s run", 1),
        ("nan-torque", "expected KIND@T[:ARG]", 2),
        ("delay-controller@1:500x0", "at least 1", 2),
        ("stop-controller@abc:5", "not a time", 2),
        // A supervisor stopped for hours would leave its children unreaped all that time.
        ("stop-supervisor@0.2:1e7", "stops for at most 60000 ms", 2),
    ] {
        let output = tightloop()
            .args(["run", "--duration", "2", "--quiet", "--drill", spec, "--out"])
            .arg(scratch("drills_bad"))
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&output.stderr).into_owned();
        assert_eq!(output.status.code(), Some(code), "{spec}: {err}");
        assert!(err.contains(expect), "{spec}: expected `{expect}` in {err}");
        if code == 2 {
            assert!(err.contains("--drill"), "{spec}: the error names the flag: {err}");
        }
        assert!(!err.contains("panicked"), "{err}");
    }
    let output = tightloop()
        .args(["run", "--lockstep", "--drill", "nan-torque@1", "--quiet", "--out"])
        .arg(scratch("drills_bad"))
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&output.stderr).contains("drills need the clock"));
    for (flags, expect) in [
        (&["--lockstep", "--standby"][..], "a lockstep run has none"),
        (&["--takeover-after", "20"][..], "below deadline.trip_after_misses (20)"),
        (&["--takeover-after", "0"][..], "must be at least 1"),
        (&["--standby", "--wait", "spin"][..], "would starve the standby"),
        (&["--standby", "--fifo-priority", "1"][..], "--fifo-priority 2 or more"),
    ] {
        let output =
            tightloop().args(["run", "--quiet", "--out"]).arg(scratch("drills_bad")).args(flags).output().unwrap();
        let err = String::from_utf8_lossy(&output.stderr).into_owned();
        assert_eq!(output.status.code(), Some(1), "{flags:?}: {err}");
        assert!(err.contains(expect), "{flags:?}: expected `{expect}` in {err}");
    }
}

#[test]
fn a_standby_that_stops_answering_fails_the_verdict() {
    let _guard = serial();
    // The standby is stopped for 100 ms (100 cycles, above the trip rule's 20): for that
    // time the run had no hot standby, and the verdict must say so.
    let out = scratch("standby_silent");
    let mut child = tightloop()
        .args(["run", "--standby", "--duration", "3", "--quiet", "--prefix", &prefix("standby_silent"), "--out"])
        .arg(&out)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let by = std::time::Instant::now() + std::time::Duration::from_secs(20);
    let pid = loop {
        let pids: Option<Value> =
            std::fs::read_to_string(out.join("pids.json")).ok().and_then(|t| serde_json::from_str(&t).ok());
        if let Some(pid) = pids.and_then(|p| p["standby"].as_i64()) {
            break pid as i32;
        }
        assert!(std::time::Instant::now() < by, "no pids.json with a standby");
        std::thread::sleep(std::time::Duration::from_millis(10));
    };
    std::thread::sleep(std::time::Duration::from_millis(1500));
    // SAFETY: signals to the standby process this test's run launched.
    unsafe { libc::kill(pid, libc::SIGSTOP) };
    std::thread::sleep(std::time::Duration::from_millis(100));
    unsafe { libc::kill(pid, libc::SIGCONT) };
    assert_eq!(child.wait().unwrap().code(), Some(2));
    let r: Value = serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    let silence = &r["standby"]["standby_longest_silence"];
    assert!(silence["cycles"].as_u64().unwrap() >= 60, "{}", r["standby"]);
    assert!(r["verdict_reasons"].to_string().contains("the run had no hot standby then"), "{}", r["verdict_reasons"]);
}
