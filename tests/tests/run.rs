//! `tightloop run` end to end: real binaries, real iceoryx2 services between real processes.

use std::process::{Child, Command, Output};
use std::time::Duration;

use serde_json::Value;
use tests::{in_process_trace, prefix, scratch, serial, tightloop};

fn run(args: &[&str], out: &std::path::Path) -> (Output, Value) {
    let output = tightloop().arg("run").args(args).arg("--quiet").arg("--out").arg(out).output().unwrap();
    let report = std::fs::read_to_string(out.join("report.json"))
        .unwrap_or_else(|_| panic!("no report: {}", String::from_utf8_lossy(&output.stderr)));
    (output, serde_json::from_str(&report).unwrap())
}

/// Starts a real-time run of the default scenario in the background and returns it with the
/// process ids it wrote, `settle` after its children were launched. The run trips only after
/// 1000 misses in a row: the tests that use this are not of the trip, and a host stall must
/// not end their run.
fn start_realtime_run(out: &std::path::Path, prefix: &str, duration: &str, settle: Duration) -> (Child, Value) {
    let scenario = tests::patient_default_scenario(&out.with_extension("cfg"));
    start_realtime_run_of(scenario.to_str().unwrap(), out, prefix, duration, settle)
}

/// As [`start_realtime_run`], with another scenario (a name or a file).
fn start_realtime_run_of(
    scenario: &str,
    out: &std::path::Path,
    prefix: &str,
    duration: &str,
    settle: Duration,
) -> (Child, Value) {
    let child = tightloop()
        .args(["run", "--scenario", scenario, "--duration", duration, "--quiet", "--prefix", prefix, "--out"])
        .arg(out)
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let pids = (0..200)
        .find_map(|_| {
            std::thread::sleep(Duration::from_millis(50));
            std::fs::read_to_string(out.join("pids.json")).ok().and_then(|t| serde_json::from_str::<Value>(&t).ok())
        })
        .expect("pids.json");
    std::thread::sleep(settle);
    (child, pids)
}

fn assert_complete(report: &Value) {
    for key in ["cycles", "deadline_misses", "max_misses_in_a_row", "lost_samples", "trips", "verdict"] {
        assert!(!report[key].is_null(), "{key} missing in {report}");
    }
    for timing in ["latency_ns", "jitter_ns", "compute_ns"] {
        for p in ["p50", "p90", "p99", "p999", "max"] {
            assert!(report[timing][p].is_u64(), "{timing}.{p} in {report}");
        }
    }
}

#[test]
fn lockstep_over_ipc_is_bit_identical_to_the_in_process_study() {
    let _guard = serial();
    let out = scratch("lockstep");
    let (output, report) = run(&["--lockstep", "--duration", "1.5", "--prefix", &prefix("lockstep")], &out);
    assert!(output.status.success(), "{report}");
    assert_complete(&report);
    assert_eq!(report["cycles"], 1500);
    assert_eq!(report["lost_samples"], 0);
    assert_eq!(report["duplicate_samples"], 0);
    // Lockstep runs faster than the clock: the supervisor falls behind by many cycles, and
    // still takes each cycle's telemetry before accounting it.
    assert_eq!(report["samples_after_resolution"], 0, "{report}");
    assert_eq!(report["verdict"], "pass");
    assert_eq!(report["preset"], "tuned");
    assert_eq!(report["preset_name"], "tuned-1khz", "the default resolves to the preset for 1 kHz");
    // The default scenario switches to case 3 at 5 s; at 1.5 s only case 1 ran.
    assert!(report["per_case"]["1"]["rmse"].is_array());
    // Heap allocations in the steady loops (counting allocator in each binary): our own
    // code makes none; iceoryx2 0.10 allocates once per publish, counted separately.
    for role in ["plant_outcome", "controller_outcome"] {
        let o = &report["processes"][role];
        let all = o["steady_allocations"].as_u64().unwrap();
        let in_send = o["steady_allocations_in_iceoryx2_send"].as_u64().unwrap();
        assert_eq!(all - in_send, 0, "{role}: {report}");
    }

    let ipc = std::fs::read_to_string(out.join("trace.csv")).unwrap();
    let local = in_process_trace(&out.join("scenario.toml"), &out.join("in_process.csv"));
    assert_eq!(ipc.lines().count(), 1501);
    for (n, (a, b)) in ipc.lines().zip(local.lines()).enumerate() {
        assert_eq!(a, b, "line {n} differs");
    }
}

#[test]
fn a_case_switch_is_injected_at_its_cycle() {
    let _guard = serial();
    let out = scratch("schedule");
    let dir = scratch("schedule_cfg");
    let text = std::fs::read_to_string(tests::workspace_root().join("config/scenarios/default.toml")).unwrap();
    let path = dir.join("s.toml");
    std::fs::write(
        &path,
        text.replace("at_s = 5.0", "at_s = 0.5")
            .replace("duration_s = 10.0", "duration_s = 1.0")
            .replace("settle_s = 1.0", "settle_s = 0.2"),
    )
    .unwrap();
    let (output, report) =
        run(&["--lockstep", "--scenario", path.to_str().unwrap(), "--prefix", &prefix("schedule")], &out);
    assert!(output.status.success(), "{report}");
    assert_eq!(report["per_case"]["1"]["cycles"], 500, "{report}");
    assert_eq!(report["per_case"]["3"]["cycles"], 500, "{report}");
    // The event log has the start, the switch at its cycle, and the end, in time order.
    let events: Vec<Value> = std::fs::read_to_string(out.join("events.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).expect("one JSON object per line"))
        .collect();
    let find = |process: &str, event: &str| events.iter().position(|e| e["process"] == process && e["event"] == event);
    let start = find("supervisor", "start").expect("start");
    let switch = find("plant", "case_switch").expect("case switch");
    let exit = find("supervisor", "exit").expect("exit");
    assert!(start < switch && switch < exit, "{events:?}");
    assert_eq!((events[switch]["k"].as_u64(), events[switch]["case"].as_u64()), (Some(500), Some(3)));
    for e in ["session", "final", "release", "exit"] {
        assert!(find("plant", e).is_some(), "the plant's {e} event: {events:?}");
    }
    assert!(find("controller", "exit").is_some(), "{events:?}");
    // run.mcap parses, with one state message per cycle (k 0 ..= 1000) and every event.
    let bytes = std::fs::read(out.join("run.mcap")).unwrap();
    let mut per_topic = std::collections::BTreeMap::<String, usize>::new();
    for message in mcap::MessageStream::new(&bytes).expect("an MCAP file") {
        let message = message.expect("a well-formed message");
        *per_topic.entry(message.channel.topic.clone()).or_default() += 1;
        serde_json::from_slice::<Value>(&message.data).expect("JSON messages");
    }
    assert_eq!(per_topic.get("/state"), Some(&1001), "{per_topic:?}");
    assert_eq!(per_topic.get("/torque"), Some(&1000), "{per_topic:?}");
    assert_eq!(per_topic.get("/events"), Some(&events.len()), "{per_topic:?}");
    // The in-process run applies the same switch at the same cycle.
    let ipc = std::fs::read_to_string(out.join("trace.csv")).unwrap();
    let local = in_process_trace(&out.join("scenario.toml"), &out.join("in_process.csv"));
    assert_eq!(ipc, local);
}

#[test]
fn a_realtime_run_completes_and_without_misses_matches_lockstep() {
    let _guard = serial();
    let out = scratch("realtime");
    let scenario = tests::patient_default_scenario(&scratch("realtime_cfg"));
    let (output, report) = run(
        &[
            "--scenario",
            scenario.to_str().unwrap(),
            "--duration",
            "1",
            "--rate",
            "1000",
            "--prefix",
            &prefix("realtime"),
        ],
        &out,
    );
    assert_complete(&report);
    assert_eq!(report["lost_samples"], 0, "{report}");
    assert_eq!(report["trips"], 0, "{report}");
    // The run reached its end; cycles the plant skipped or the controller did not answer in
    // time have no record, which a noisy machine may cause.
    assert_eq!(report["last_k"], 1000, "{report}");
    assert!(report["cycles"].as_u64().unwrap() > 900, "{report}");
    let misses = report["deadline_misses"].as_u64().unwrap();
    let ipc = std::fs::read_to_string(out.join("trace.csv")).unwrap();
    let local = in_process_trace(&out.join("scenario.toml"), &out.join("in_process.csv"));
    let skipped = report["skipped_cycles"].as_u64().unwrap();
    if misses == 0 && skipped == 0 {
        assert!(output.status.success() || report["verdict_reasons"].to_string().contains("latency"), "{report}");
        assert_eq!(ipc, local, "a real-time run with zero misses follows the lockstep trajectory");
    } else {
        // A held torque or a skipped cycle (the noisy machine's doing) changes the trajectory
        // from there on; before it, the two are identical.
        let first = ipc.lines().zip(local.lines()).position(|(a, b)| a != b);
        assert!(first.is_some(), "{misses} misses and {skipped} skipped cycles must show in the trajectory");
        eprintln!("{misses} misses, {skipped} skipped on this machine; trajectories equal up to line {first:?}");
    }
}

#[test]
fn a_stopped_controller_makes_the_plant_trip() {
    let _guard = serial();
    let out = scratch("trip");
    // Stop the controller mid-run.
    // The shipped trip rule, 20 misses in a row.
    let (child, pids) = start_realtime_run_of("default", &out, &prefix("trip"), "6", Duration::from_millis(1000));
    let controller = pids["controller"].as_i64().unwrap() as i32;
    // SAFETY: signalling a child process of the run we started.
    assert_eq!(unsafe { libc::kill(controller, libc::SIGSTOP) }, 0);
    let output = child.wait_with_output().unwrap();
    // SAFETY: as above; the supervisor has already killed it, this only tidies up.
    unsafe { libc::kill(controller, libc::SIGCONT) };
    assert_eq!(output.status.code(), Some(2), "a failed budget exits 2");
    let report: Value = serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["trips"], 1, "{report}");
    assert_eq!(report["verdict"], "fail");
    let trip_after = report["budget"]["trip_after_misses"].as_u64().unwrap();
    let trip = &report["trip"];
    let periods = trip["periods_after_last_good_torque"].as_u64().unwrap();
    // The rule counts the controller's misses; cycles the plant itself skipped (the host held
    // it a period or more) or the record lost lie between too, and the report names them.
    let between = |what: &str| trip["between"][what].as_u64().unwrap();
    let (missed, skipped, lost) = (between("missed"), between("skipped"), between("lost"));
    // The misses the rule counted, less at most one at either end of the span.
    assert!(missed + lost + 1 >= trip_after && missed <= trip_after + 1, "the trip rule counts the misses: {trip}");
    assert!(
        periods <= trip_after + 1 + skipped + lost,
        "tripped {periods} periods after the last good torque, not explained by {skipped} skipped and {lost} lost: {trip}"
    );
    assert!(report["last_k"].as_u64().unwrap() < 5000, "the run stopped early: {report}");
}

#[test]
fn two_runs_with_different_prefixes_do_not_see_each_other() {
    let _guard = serial();
    let (a, b) = (scratch("prefix_a"), scratch("prefix_b"));
    let spawn = |out: &std::path::Path, p: &str, law: &str| {
        tightloop()
            .args(["run", "--lockstep", "--duration", "1", "--quiet", "--law", law, "--prefix", p, "--out"])
            .arg(out)
            .spawn()
            .unwrap()
    };
    let mut first = spawn(&a, &prefix("side-a"), "nftsmc");
    let mut second = spawn(&b, &prefix("side-b"), "anftsmc");
    assert!(first.wait().unwrap().success());
    assert!(second.wait().unwrap().success());
    for (out, law) in [(&a, "nftsmc"), (&b, "anftsmc")] {
        let report: Value = serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
        assert_eq!(report["lost_samples"], 0);
        assert_eq!(report["duplicate_samples"], 0);
        assert_eq!(report["cycles"], 1000);
        assert_eq!(report["law"], law);
        // Each trace is its own law's, bit for bit.
        let ipc = std::fs::read_to_string(out.join("trace.csv")).unwrap();
        assert_eq!(ipc, in_process_trace(&out.join("scenario.toml"), &out.join("in_process.csv")));
    }
}

#[test]
fn a_run_after_kill_9_starts_cleanly() {
    let _guard = serial();
    let p = prefix("kill9");
    for victim in ["plant", "controller", "supervisor"] {
        let out = scratch(&format!("kill9_{victim}"));
        let (mut child, pids) = start_realtime_run(&out, &p, "20", Duration::from_millis(500));
        let pid = pids[victim].as_i64().unwrap() as i32;
        // SAFETY: killing a process of the run we started.
        assert_eq!(unsafe { libc::kill(pid, libc::SIGKILL) }, 0);
        let status = child.wait().unwrap();
        assert!(!status.success(), "{victim} killed: the run cannot pass");
        std::thread::sleep(Duration::from_millis(200));

        let again = scratch(&format!("kill9_{victim}_again"));
        let (output, report) = run(&["--lockstep", "--duration", "0.5", "--prefix", &p], &again);
        assert!(output.status.success(), "after kill -9 of the {victim}: {report}");
        assert_eq!(report["lost_samples"], 0);
        assert_eq!(report["cycles"], 500);
    }
}

#[test]
fn a_bad_flag_is_refused_before_any_process_starts() {
    let out = scratch("bad_flag");
    let output = tightloop().args(["run", "--rate", "100", "--quiet", "--out"]).arg(&out).output().unwrap();
    assert!(!output.status.success());
    assert!(String::from_utf8_lossy(&output.stderr).contains("rate_hz"));
    assert!(!out.join("pids.json").exists(), "no process was launched");
    let output =
        Command::new(tests::binary("tightloop")).args(["run", "--law", "pid", "--out"]).arg(&out).output().unwrap();
    let err = String::from_utf8_lossy(&output.stderr);
    assert!(err.contains("'pid'") && err.contains("--law") && err.contains("nftsmc, anftsmc"), "{err}");
    assert_eq!(output.status.code(), Some(2), "a usage error: {err}");
}

#[test]
fn ctrl_c_stops_the_run_safely_and_still_writes_the_report() {
    let _guard = serial();
    let out = scratch("interrupt");
    let (child, pids) = start_realtime_run(&out, &prefix("interrupt"), "20", Duration::from_millis(1000));
    // SAFETY: signalling the supervisor we started, as a terminal's Ctrl-C would.
    assert_eq!(unsafe { libc::kill(pids["supervisor"].as_i64().unwrap() as i32, libc::SIGINT) }, 0);
    let output = child.wait_with_output().unwrap();
    assert_eq!(output.status.code(), Some(2), "an interrupted run does not pass");
    let report: Value = serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    assert_complete(&report);
    assert_eq!(report["interrupted"], true);
    assert_eq!(report["trips"], 0, "a commanded stop is not a trip: {report}");
    assert_eq!(report["processes"]["plant_outcome"]["stopped_by_command"], true, "{report}");
    assert_eq!(report["lost_samples"], 0, "{report}");
    let last_k = report["last_k"].as_u64().unwrap();
    assert!(last_k > 100 && last_k < 20_000, "stopped mid-run at {last_k}");
}

/// The longest of the report's episodes of `cause` that begin within `window` of `at_ns`. The
/// longest, not the first: on a noisy host a one-cycle episode of the same cause can come just
/// before the one the test provoked.
fn episode_near(report: &Value, cause: &str, at_ns: u64, window: std::ops::Range<i64>) -> Option<Value> {
    report["episodes"]
        .as_array()?
        .iter()
        .filter(|e| {
            let start = e["start_ns"].as_u64().unwrap_or(0) as i64 - at_ns as i64;
            e["cause"] == cause && window.contains(&start)
        })
        .max_by_key(|e| e["cycles"].as_u64().unwrap_or(0))
        .cloned()
}

#[test]
fn a_stalled_plant_and_a_stalled_controller_are_each_attributed_to_their_cause() {
    let _guard = serial();
    let out = scratch("stalls");
    // The host may itself stall a process for 20 ms (a trip at 1 kHz); the test is of the
    // attribution, so this run trips only after 1000 misses in a row.
    let (child, pids) = start_realtime_run(&out, &prefix("stalls"), "4", Duration::from_millis(1200));
    // Returns when the stop began and how long it lasted, in ms, as measured here: this
    // thread's own sleep can overrun by a host stall, and the episode then is that long.
    let stop_for = |pid: i32, ms: u64| {
        let at = tightloop::contract::monotonic_ns();
        // SAFETY: signalling a child process of the run we started.
        assert_eq!(unsafe { libc::kill(pid, libc::SIGSTOP) }, 0);
        std::thread::sleep(Duration::from_millis(ms));
        // SAFETY: as above.
        assert_eq!(unsafe { libc::kill(pid, libc::SIGCONT) }, 0);
        (at, (tightloop::contract::monotonic_ns() - at) as f64 / 1e6)
    };
    let (plant_at, plant_ms) = stop_for(pids["plant"].as_i64().unwrap() as i32, 30);
    std::thread::sleep(Duration::from_millis(800));
    let (controller_at, controller_ms) = stop_for(pids["controller"].as_i64().unwrap() as i32, 10);
    let output = child.wait_with_output().unwrap();
    let report: Value = serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(output.status.code(), Some(2), "the skipped cycles fail the budget: {report}");
    assert_eq!(report["trips"], 0, "{report}");
    assert_eq!(report["cycles"], 4000, "every cycle has an outcome: {report}");

    // The plant's 30 ms: about 30 skipped cycles in one plant_stall episode.
    let stall = episode_near(&report, "plant_stall", plant_at, -5_000_000..10_000_000)
        .unwrap_or_else(|| panic!("no plant_stall episode at the SIGSTOP: {}", report["episodes"]));
    let length_ms = stall["cycles"].as_f64().unwrap();
    assert!(
        (plant_ms - 5.0..=plant_ms + 15.0).contains(&length_ms),
        "plant stall of {length_ms} ms, stopped for {plant_ms:.1} ms: {stall}"
    );
    assert_eq!(stall["skipped"], true, "{stall}");
    assert!(report["jitter_ns"]["max"].as_u64().unwrap() >= 25_000_000, "uncapped jitter: {}", report["jitter_ns"]);
    assert!(report["skipped_cycles"].as_u64().unwrap() >= 25, "{report}");
    let reasons = report["verdict_reasons"].to_string();
    assert!(reasons.contains("skipped cycles") && reasons.contains("plant_stall"), "{reasons}");

    // The controller's 10 ms: about 10 cycles, controller_silent. The host may stall the plant
    // meanwhile (once in CI its timer woke 9.8 ms late in the middle of the stop): those cycles
    // are then skipped, and named for the plant's stall, not silent. Together, the silent and
    // the skipped cycles of the episodes that start within the stop's window cover it.
    let silent = episode_near(&report, "controller_silent", controller_at, -5_000_000..10_000_000)
        .unwrap_or_else(|| panic!("no controller_silent episode at the SIGSTOP: {}", report["episodes"]));
    let window = -5_000_000..(controller_ms * 1e6) as i64 + 10_000_000;
    let (mut silent_cycles, mut skipped_cycles) = (0.0, 0.0);
    for e in report["episodes"].as_array().unwrap() {
        let start = e["start_ns"].as_u64().unwrap_or(0) as i64 - controller_at as i64;
        if window.contains(&start) {
            let cycles = e["cycles"].as_f64().unwrap();
            if e["cause"] == "controller_silent" {
                silent_cycles += cycles;
            } else if e["skipped"] == true {
                skipped_cycles += cycles;
            }
        }
    }
    assert!(
        (controller_ms - 3.0..=controller_ms + 15.0).contains(&(silent_cycles + skipped_cycles)),
        "controller silent for {silent_cycles} ms and {skipped_cycles} skipped, stopped for {controller_ms:.1} ms: {}",
        report["episodes"]
    );
    assert!(report["unanswered"].as_f64().unwrap() + skipped_cycles >= 7.0, "{report}");
    assert!(reasons.contains("controller_silent"), "{reasons}");
    // Both appear in the per-cause table, the longest episode of each at least as long as the
    // one found.
    assert!(report["misses_by_cause"]["plant_stall"]["longest_ns"].as_u64().unwrap() >= 7_000_000, "{report}");
    let silent_ns = silent["cycles"].as_u64().unwrap() * 1_000_000;
    assert!(report["misses_by_cause"]["controller_silent"]["longest_ns"].as_u64().unwrap() >= silent_ns, "{report}");
}

/// The probe binary of this package, run as `uid` (None: as this user).
fn probe(prefix: &str, uid: Option<u32>) -> Value {
    let exe = env!("CARGO_BIN_EXE_probe");
    let output = match uid {
        Some(uid) => Command::new("setpriv")
            .args(["--reuid", &uid.to_string(), "--regid", &uid.to_string(), "--clear-groups", exe, prefix, "0.5"])
            .output()
            .unwrap(),
        None => Command::new(exe).args([prefix, "0.5"]).output().unwrap(),
    };
    let text = String::from_utf8_lossy(&output.stdout);
    serde_json::from_str(text.trim())
        .unwrap_or_else(|_| panic!("probe: {text} {}", String::from_utf8_lossy(&output.stderr)))
}

#[test]
fn another_user_cannot_read_a_run_and_a_killed_run_does_not_leak_into_another() {
    let _guard = serial();
    // Switching to a throwaway uid needs root and util-linux's setpriv.
    if !tests::privileged(&["setpriv"], "acting as another user") {
        return;
    }
    let (a_out, b_out) = (scratch("isolation_a"), scratch("isolation_b"));
    let (pa, pb) = (prefix("iso-a"), prefix("iso-b"));
    let (mut a, a_pids) = start_realtime_run(&a_out, &pa, "30", Duration::from_millis(300));
    let (b, _) = start_realtime_run(&b_out, &pb, "3", Duration::from_millis(300));

    // This user reads run B's states, and only B's (k counts up from B's start).
    let own = probe(&pb, None);
    assert_eq!(own["opened"], true, "{own}");
    assert!(own["samples"].as_u64().unwrap() > 100, "{own}");
    // A uid that exists nowhere on this machine cannot open the service at all: iceoryx2's
    // own directory (/tmp/iceoryx2) is its owner's alone, so it cannot even make a node.
    let other = probe(&pb, Some(54_321));
    assert_eq!(other["opened"], false, "another user opened the run's services: {other}");
    // Nor can it read a segment directly, past iceoryx2.
    let mut segments = 0;
    for entry in std::fs::read_dir("/dev/shm").unwrap().flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        if name.starts_with("iox2_") && name.ends_with(".data") {
            segments += 1;
            let read = Command::new("setpriv")
                .args(["--reuid", "54321", "--regid", "54321", "--clear-groups", "head", "-c", "1"])
                .arg(entry.path())
                .output()
                .unwrap();
            assert!(!read.status.success(), "another user read {name}");
        }
    }
    assert!(segments > 0, "the runs' segments are in /dev/shm");
    // Owner-only: every file of the runs in /dev/shm is rw for its owner alone. iceoryx2's
    // one exception is its 16-byte node-id counter (`..._node.0_10_0.global_mgmt`), shared by
    // all users on purpose; it holds no samples (docs/contract.md, "Isolation").
    for entry in std::fs::read_dir("/dev/shm").unwrap().flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        if name.starts_with("iox2_") && !name.ends_with(".global_mgmt") {
            use std::os::unix::fs::PermissionsExt;
            let mode = entry.metadata().map(|m| m.permissions().mode() & 0o077).unwrap_or(0);
            assert_eq!(mode, 0, "{name} is open to group or others");
        }
    }

    // kill -9 of run A, all three processes, while B runs on.
    for role in ["supervisor", "controller", "plant"] {
        // SAFETY: killing a process of the run we started.
        unsafe { libc::kill(a_pids[role].as_i64().unwrap() as i32, libc::SIGKILL) };
    }
    let _ = a.wait();
    let output = b.wait_with_output().unwrap();
    let report: Value = serde_json::from_str(&std::fs::read_to_string(b_out.join("report.json")).unwrap()).unwrap();
    assert!(matches!(output.status.code(), Some(0 | 2)), "{report}");
    assert_eq!(report["last_k"], 3000, "{report}");
    assert_eq!(report["lost_samples"], 0, "{report}");
    assert_eq!(report["duplicate_samples"], 0, "{report}");
    assert_eq!(report["out_of_range_samples"], 0, "{report}");
    // A's prefix is clean for the next run.
    let again = scratch("isolation_a_again");
    let (output, report) = run(&["--lockstep", "--duration", "0.5", "--prefix", &pa], &again);
    assert!(output.status.success(), "{report}");
    assert_eq!(report["cycles"], 500);
}

#[test]
fn a_second_run_or_plant_on_a_live_prefix_is_refused_at_once() {
    let _guard = serial();
    let p = prefix("one-per-prefix");
    let out = scratch("one_per_prefix");
    let (first, pids) = start_realtime_run(&out, &p, "3", Duration::from_millis(300));
    let supervisor = pids["supervisor"].as_u64().unwrap().to_string();
    let plant = pids["plant"].as_u64().unwrap().to_string();

    // A second supervisor: refused before it writes or opens anything, naming the holder.
    let second_out = scratch("one_per_prefix_second");
    let started = std::time::Instant::now();
    let second = tightloop()
        .args(["run", "--duration", "1", "--quiet", "--prefix", &p, "--out"])
        .arg(&second_out)
        .output()
        .unwrap();
    let took = started.elapsed();
    let err = String::from_utf8_lossy(&second.stderr);
    assert_eq!(second.status.code(), Some(1), "{err}");
    assert!(err.contains(&format!("prefix `{p}` is in use")) && err.contains(&supervisor), "{err}");
    assert!(took < Duration::from_secs(1), "refused after {took:?}");
    assert!(!second_out.join("scenario.toml").exists(), "the refused run wrote into its folder");

    // A second plant: refused by the plant runtime, naming the first plant.
    let plant_exe = tests::binary("tightloop-plant");
    let second_plant = Command::new(plant_exe).args(["--prefix", &p]).output().unwrap();
    let err = String::from_utf8_lossy(&second_plant.stderr);
    assert_eq!(second_plant.status.code(), Some(1), "{err}");
    assert!(err.contains("is in use") && err.contains(&plant), "{err}");

    // A second primary controller: refused before it opens a port, naming the first one.
    let controller = pids["controller"].as_u64().unwrap().to_string();
    let started = std::time::Instant::now();
    let second_controller = Command::new(tests::binary("tightloop-controller"))
        .args(["--prefix", &p, "--role", "primary", "--scenario"])
        .arg(out.join("scenario.toml"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&second_controller.stderr);
    assert_eq!(second_controller.status.code(), Some(1), "{err}");
    assert!(err.contains("its controller is pid") && err.contains(&controller), "{err}");
    assert!(started.elapsed() < Duration::from_secs(2), "refused after {:?}", started.elapsed());

    // The first run went on undisturbed: every sample its own.
    let output = first.wait_with_output().unwrap();
    assert!(matches!(output.status.code(), Some(0 | 2)), "{}", String::from_utf8_lossy(&output.stderr));
    let report: Value = serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["duplicate_samples"], 0, "{report}");
    assert_eq!(report["phase"], "done", "{report}");
}

/// The iceoryx2 files of this machine: its shared memory and its node and service records.
fn ipc_files() -> std::collections::BTreeSet<std::path::PathBuf> {
    let mut files = std::collections::BTreeSet::new();
    let mut dirs = vec![std::path::PathBuf::from("/tmp/iceoryx2")];
    while let Some(dir) = dirs.pop() {
        for entry in std::fs::read_dir(&dir).into_iter().flatten().flatten() {
            match entry.file_type() {
                Ok(t) if t.is_dir() => dirs.push(entry.path()),
                _ => drop(files.insert(entry.path())),
            }
        }
    }
    for entry in std::fs::read_dir("/dev/shm").into_iter().flatten().flatten() {
        // iceoryx2's one machine-wide management file is made by the first use and kept.
        let name = entry.file_name().to_string_lossy().into_owned();
        if name.starts_with("iox2_") && !name.ends_with("global_mgmt") {
            files.insert(entry.path());
        }
    }
    files
}

#[test]
fn an_interrupt_at_any_moment_of_the_start_leaves_a_report_and_no_ipc_files() {
    use std::os::unix::process::CommandExt;
    let _guard = serial();
    let before = ipc_files();
    for ms in [0u64, 1, 2, 5, 10, 20, 40, 70, 100] {
        let out = scratch(&format!("interrupt_at_{ms}"));
        let mut command = tightloop();
        command
            .args(["run", "--duration", "2", "--quiet", "--prefix", &prefix(&format!("intr-{ms}")), "--out"])
            .arg(&out)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null());
        // The interrupt held pending from exec on, as the program holds it from its first
        // instruction: what is tested is the program's handling in every phase, not how long
        // this machine's loader takes before that first instruction (a signal in that moment
        // kills any process, which has then created nothing).
        // SAFETY: only sigprocmask, which is async-signal-safe, between fork and exec.
        unsafe {
            command.pre_exec(|| {
                let mut set: libc::sigset_t = std::mem::zeroed();
                libc::sigemptyset(&mut set);
                libc::sigaddset(&mut set, libc::SIGINT);
                libc::sigprocmask(libc::SIG_BLOCK, &set, std::ptr::null_mut());
                Ok(())
            });
        }
        let mut child = command.spawn().unwrap();
        std::thread::sleep(Duration::from_millis(ms));
        // SAFETY: signalling the child we started.
        assert_eq!(unsafe { libc::kill(child.id() as i32, libc::SIGINT) }, 0);
        // An interrupt that is lost would leave the run going: 30 s is far past any phase.
        let by = std::time::Instant::now() + Duration::from_secs(30);
        let status = loop {
            if let Some(status) = child.try_wait().unwrap() {
                break status;
            }
            if std::time::Instant::now() > by {
                let _ = child.kill();
                panic!("{ms} ms: the run did not end within 30 s of the interrupt");
            }
            std::thread::sleep(Duration::from_millis(10));
        };
        let left: Vec<_> = ipc_files().difference(&before).cloned().collect();
        assert!(left.is_empty(), "{ms} ms: iceoryx2 files left behind: {left:?}");
        let text = std::fs::read_to_string(out.join("report.json"))
            .unwrap_or_else(|e| panic!("{ms} ms: no report.json ({e}), exit {status:?}"));
        let report: Value = serde_json::from_str(&text).unwrap();
        assert_eq!(status.code(), Some(2), "{ms} ms: an interrupted run does not pass: {report}");
        assert_eq!(report["interrupted"], true, "{ms} ms: {report}");
        let phase = report["phase"].as_str().unwrap_or_default();
        assert!(!phase.is_empty() && phase != "done", "{ms} ms: the phase it reached: {report}");
    }
}

#[test]
fn a_lockstep_run_says_its_pace_and_how_long_it_has_to_go() {
    let _guard = serial();
    let out = scratch("lockstep_pace");
    // Long enough in cycles to outlast the one second after which the pace is told, even on a
    // fast machine (the supervised lockstep goes at some 28 000 cycles/s on 2 cores here, so about 1.8 s).
    let (output, report) = run(&["--lockstep", "--duration", "50", "--prefix", &prefix("lockstep-pace")], &out);
    assert!(output.status.success(), "{report}");
    let stderr = String::from_utf8_lossy(&output.stderr);
    let events = std::fs::read_to_string(out.join("events.jsonl")).unwrap();
    let pace: Vec<Value> =
        events.lines().map(|l| serde_json::from_str::<Value>(l).unwrap()).filter(|e| e["event"] == "pace").collect();
    if pace.is_empty() {
        // Only a machine that ran the whole loop within about the second may say nothing.
        let t: Vec<u64> =
            events.lines().filter_map(|l| serde_json::from_str::<Value>(l).ok()?["t_ns"].as_u64()).collect();
        let span = t.iter().max().unwrap() - t.iter().min().unwrap();
        assert!(span < 2_000_000_000, "a run of {span} ns told no pace");
        return;
    }
    assert_eq!(pace.len(), 1, "the pace is told once: {pace:?}");
    let (k, per_s) = (pace[0]["k"].as_u64().unwrap(), pace[0]["cycles_per_s"].as_f64().unwrap());
    assert_eq!(pace[0]["cycles"], 50_000);
    assert!(k > 0 && k < 50_000 && per_s > 0.0, "{:?}", pace[0]);
    // The time to go is what the pace gives for the cycles still to come.
    let to_go = pace[0]["to_go_s"].as_f64().unwrap();
    assert!((to_go - (50_000 - k) as f64 / per_s).abs() <= 1.0, "{:?}", pace[0]);
    // Without a terminal, one plain line says it too.
    assert!(stderr.contains("lockstep:") && stderr.contains("s to go"), "{stderr}");
}

#[test]
fn files_another_user_plants_neither_block_nor_refuse_a_run() {
    let _guard = serial();
    if !tests::privileged(&["setpriv"], "planting files as another user") {
        return;
    }
    let p = prefix("planted");
    let hex: String = p.bytes().map(|b| format!("{b:02x}")).collect();
    let as_nobody = |script: &str| {
        Command::new("setpriv")
            .args(["--reuid", "65534", "--regid", "65534", "--clear-groups", "sh", "-c", script])
            .output()
            .unwrap()
    };
    // Where the locks once were, in the world-writable /tmp: a FIFO, a file of escape
    // sequences, a 256 MB sparse file, and the folder root's locks would fall back to.
    let planted: Vec<String> = ["supervisor", "plant", "controller", "standby"]
        .iter()
        .map(|r| format!("/tmp/tightloop-{hex}.{r}.lock"))
        .collect();
    let script = format!(
        "mkfifo {0}; printf '\\033]0;owned\\007\\033[2J' > {1}; truncate -s 256M {2}; mkfifo {3}; mkdir -p /tmp/tightloop-0",
        planted[0], planted[1], planted[2], planted[3]
    );
    let made = as_nobody(&script);
    assert!(made.status.success(), "{}", String::from_utf8_lossy(&made.stderr));
    // Root's own lock folder takes no file of another user's.
    let lock_dir = tightloop::contract::lock::lock_dir().unwrap();
    let into = as_nobody(&format!("mkfifo {}/tightloop-{hex}.supervisor.lock", lock_dir.display()));
    assert!(!into.status.success(), "another user planted a FIFO in {}", lock_dir.display());

    let out = scratch("planted");
    tests::binary("tightloop");
    let started = std::time::Instant::now();
    let (output, report) = run(&["--lockstep", "--duration", "0.5", "--prefix", &p], &out);
    assert!(output.status.success(), "{report}");
    assert_eq!(report["cycles"], 500);
    assert!(started.elapsed() < Duration::from_secs(30), "{:?}", started.elapsed());
    // The locks are gone once the run is.
    for role in ["supervisor", "plant", "controller"] {
        let path = lock_dir.join(format!("tightloop-{hex}.{role}.lock"));
        assert!(!path.exists(), "{} left behind", path.display());
    }
    for path in &planted {
        let _ = std::fs::remove_file(path);
    }
    // Only a folder nobody made: one root made for itself stays.
    let fallback = std::path::Path::new("/tmp/tightloop-0");
    if std::fs::metadata(fallback).is_ok_and(|m| std::os::unix::fs::MetadataExt::uid(&m) == 65534) {
        let _ = std::fs::remove_dir(fallback);
    }
}

#[test]
fn a_controller_that_dies_before_the_session_is_named_at_once() {
    let _guard = serial();
    let p = prefix("dies-early");
    let out = scratch("dies_early");
    // An external plant that never comes: the supervisor would wait 120 s for it.
    let mut run = tightloop()
        .args(["run", "--plant", "external", "--quiet", "--prefix", &p, "--out"])
        .arg(&out)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let pids_path = out.join("pids.json");
    let by = std::time::Instant::now() + Duration::from_secs(30);
    while !pids_path.exists() && std::time::Instant::now() < by {
        std::thread::sleep(Duration::from_millis(20));
    }
    std::thread::sleep(Duration::from_millis(100));
    let pids: Value = serde_json::from_str(&std::fs::read_to_string(&pids_path).unwrap()).unwrap();
    // SAFETY: signalling the controller this test's run launched.
    assert_eq!(unsafe { libc::kill(pids["controller"].as_i64().unwrap() as i32, libc::SIGKILL) }, 0);
    let killed = std::time::Instant::now();
    let status = loop {
        if let Some(status) = run.try_wait().unwrap() {
            break status;
        }
        assert!(killed.elapsed() < Duration::from_secs(10), "the run still waits for its plant");
        std::thread::sleep(Duration::from_millis(20));
    };
    let report: Value = serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(status.code(), Some(2), "{report}");
    let reasons = report["verdict_reasons"].to_string();
    assert!(reasons.contains("the controller exited (killed by signal 9)"), "{reasons}");
    assert!(report["phase"].as_str().unwrap().starts_with("waiting for a plant"), "{report}");
    assert_eq!(report["processes"]["controller_ended"], "killed by signal 9", "{report}");
}
