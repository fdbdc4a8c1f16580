//! The kernel's record through the real processes: a foreign FIFO 90 busy loop on the
//! controller's core is named as what ran instead; with the record turned off the run still
//! runs and says why it had none; the rebuilt report has the same evidence.

use serde_json::Value;
use tests::{prefix, scratch, serial, tightloop};

fn read(path: &std::path::Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn run(name: &str, flags: &[&str]) -> (std::path::PathBuf, Value) {
    let out = scratch(name);
    // Trips after 100 misses in a row, so that a 30 ms hog at 1 kHz does not end the run.
    let scenario = tests::default_scenario_tripping_after(&scratch(&format!("{name}_cfg")), 100);
    let output = tightloop()
        .args(["run", "--duration", "2", "--quiet", "--prefix", &prefix(name), "--scenario"])
        .arg(&scenario)
        .arg("--out")
        .arg(&out)
        .args(flags)
        .output()
        .unwrap();
    assert!(matches!(output.status.code(), Some(0 | 2)), "{}", String::from_utf8_lossy(&output.stderr));
    let report = read(&out.join("report.json"));
    (out, report)
}

#[test]
fn a_fifo_90_hog_on_the_controllers_core_is_named_as_what_ran_instead() {
    let _serial = serial();
    if !tests::privileged(&[], "the kernel's record") {
        return;
    }
    // The default reader decodes the binary pages; the text reader names the hog the same.
    hog_is_named("kernel_hog", "binary");
    hog_is_named("kernel_hog_text", "text");
}

fn hog_is_named(name: &str, reader: &str) {
    let flags = ["--drill", "hog-controller-core@1:30", "--kernel-reader", reader];
    let (mut out, mut report) = run(name, &flags);
    // A run the host ended before the drill (once in CI: the plant stalled 170 ms at cycle
    // 693, and the supervisor ends a run whose plant is silent for 100 ms) has no hog to name:
    // said here, and run once more. A second such run fails below.
    if report["drills"][0]["at_k"].is_null() {
        eprintln!("the run ended before the drill, run again: {}", report["verdict_reasons"]);
        (out, report) = run(name, &flags);
    }
    assert_eq!(report["kernel_evidence"]["status"], "available", "{}", report["kernel_evidence"]);
    assert_eq!(report["kernel_evidence"]["reader"], reader, "{}", report["kernel_evidence"]);
    assert!(report["kernel_evidence"]["events_read"].as_u64().unwrap() > 1000, "{}", report["kernel_evidence"]);
    let events = std::fs::read_to_string(out.join("events.jsonl")).unwrap();
    let hog: Value = events
        .lines()
        .map(|l| serde_json::from_str::<Value>(l).unwrap())
        .find(|e| e["event"] == "hog")
        .unwrap_or_else(|| panic!("no hog event: {events}"));
    let pid = hog["pid"].as_u64().unwrap_or_else(|| panic!("the hog did not start: {hog}"));
    let named: Vec<&Value> =
        report["episodes"].as_array().unwrap().iter().filter(|e| e["kernel"]["culprit"]["pid"] == pid).collect();
    assert!(!named.is_empty(), "no episode names the hog (pid {pid}): {}", report["episodes"]);
    assert!(named.iter().all(|e| e["kernel"]["culprit"]["comm"] == "tightloop-hog"), "{named:?}");
    // Preempted, unless a host burst stole more than the hog held (the larger evidence wins).
    assert!(named.iter().any(|e| e["explanation"] == "preempted"), "{named:?}");
    // The hog ran 30 ms: the evidence says it held the core for most of that.
    let held: u64 = named.iter().map(|e| e["kernel"]["culprit_ns"].as_u64().unwrap()).sum();
    assert!(held >= 15_000_000, "the hog held the core {held} ns: {named:?}");
    let culprits = report["misses_by_culprit"].as_object().unwrap();
    assert!(culprits.keys().any(|k| k.starts_with(&format!("tightloop-hog (pid {pid}, "))), "{culprits:?}");
    // The evidence is in the recording: the rebuilt report has it the same.
    let rebuilt = scratch(&format!("{name}_rebuilt"));
    let status = tightloop().arg("report").arg(&out).arg("--out").arg(&rebuilt).output().unwrap();
    assert!(status.status.success(), "{}", String::from_utf8_lossy(&status.stderr));
    let again = read(&rebuilt.join("report.json"));
    for field in ["episodes", "misses_by_culprit", "misses_by_explanation", "unexplained_misses", "kernel_evidence"] {
        assert_eq!(again[field], report[field], "{field}");
    }
    // PM QoS was held by both loop processes.
    for role in ["plant", "controller"] {
        assert_eq!(report["obtained"][role]["pm_qos"], "held at 0 µs", "{}", report["obtained"]);
    }
}

#[test]
fn without_the_kernels_record_the_run_runs_and_says_why() {
    let _serial = serial();
    let (_, report) = run("kernel_off", &["--no-kernel-record", "--no-pm-qos"]);
    assert_eq!(report["kernel_evidence"]["status"], "unavailable");
    assert!(report["kernel_evidence"]["reason"].as_str().unwrap().contains("--no-kernel-record"));
    assert_eq!(report["cycles"], 2000, "{report}");
    assert!(report["episodes"].as_array().unwrap().iter().all(|e| e["kernel"].is_null()));
    for role in ["plant", "controller"] {
        assert_eq!(report["obtained"][role]["pm_qos"], "not requested");
    }
}

#[test]
fn a_run_without_the_rights_to_the_kernels_record_runs_and_says_why() {
    let _serial = serial();
    if !tests::privileged(&["unshare", "setpriv"], "taking the kernel record's rights away") {
        return;
    }
    // In a mount namespace of its own, tracefs (and debugfs) are hidden under empty read-only
    // folders, and the supervisor runs without CAP_SYS_ADMIN, so it cannot mount tracefs again:
    // root as far as iceoryx2, SCHED_FIFO and mlockall go, without the kernel's record.
    let out = scratch("kernel_no_rights");
    let exe = tests::binary("tightloop");
    let script = format!(
        "mount -t tmpfs -o ro,size=4k none /sys/kernel/tracing && mount -t tmpfs -o ro,size=4k none /sys/kernel/debug; \
         exec setpriv --inh-caps=-sys_admin --bounding-set=-sys_admin {} run --duration 1 --quiet --prefix {} --out {}",
        exe.display(),
        prefix("kernel_no_rights"),
        out.display()
    );
    let output = std::process::Command::new("unshare").args(["-m", "sh", "-c", &script]).output().unwrap();
    assert!(matches!(output.status.code(), Some(0 | 2)), "{}", String::from_utf8_lossy(&output.stderr));
    let report = read(&out.join("report.json"));
    assert_eq!(report["kernel_evidence"]["status"], "unavailable", "{}", report["kernel_evidence"]);
    let reason = report["kernel_evidence"]["reason"].as_str().unwrap();
    assert!(reason.contains("CAP_SYS_ADMIN"), "{reason}");
    assert_eq!(report["cycles"], 1000, "the run did not run to its end: {}", report["verdict_reasons"]);
    assert!(String::from_utf8_lossy(&output.stdout).contains("kernel record unavailable"));
}
