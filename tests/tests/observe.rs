//! `tightloop observe` on a real-time program nobody here wrote: cyclictest (Debian's
//! rt-tests, which .ci/run installs), launched under observation. Its every cycle is found,
//! its worst wake-up is cyclictest's own, and a FIFO 90 busy loop of another name on its core
//! is named with its pid. Mechanisms, with margins a slow host meets; the timing comparison
//! (p50/p99 within µs) is bench/observe's.

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use serde_json::Value;
use tests::{scratch, serial, tightloop};

fn ready(what: &str) -> bool {
    tests::privileged(&["cyclictest"], what)
}

/// cyclictest's own summary line `# NAME: v1 v2 ...`, one value per thread.
fn cyclictest_line(stdout: &str, name: &str) -> Vec<u64> {
    let line = stdout
        .lines()
        .find_map(|l| l.strip_prefix(&format!("# {name}:")))
        .unwrap_or_else(|| panic!("no '# {name}:' line from cyclictest: {stdout}"));
    line.split_whitespace().map(|v| v.parse().unwrap()).collect()
}

fn observe(out: &Path, cyclictest: &[&str]) -> (Value, String) {
    let output = tightloop()
        .args(["observe", "--quiet", "--out"])
        .arg(out)
        .arg("--")
        .arg("cyclictest")
        .args(cyclictest)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr).into_owned();
    assert!(output.status.success(), "{stderr}");
    let report: Value = serde_json::from_str(&std::fs::read_to_string(out.join("observe.json")).unwrap()).unwrap();
    (report, String::from_utf8_lossy(&output.stdout).into_owned())
}

/// The timer-paced threads of the report, the busiest first (cyclictest's measurement ones).
fn timer_threads(report: &Value) -> Vec<&Value> {
    report["threads"].as_array().unwrap().iter().filter(|t| t["wake"] == "timer").collect()
}

#[test]
fn every_cycle_of_cyclictests_threads_is_found_and_its_worst_wake_up_is_cyclictests() {
    let _serial = serial();
    if !ready("observing cyclictest") {
        return;
    }
    let out = scratch("observe_cyclictest");
    // Two measurement threads at FIFO 50, 2 000 cycles of 1 ms each, latencies to 20 ms.
    let (report, stdout) = observe(&out, &["-m", "-q", "-t2", "-p50", "-i1000", "-l2000", "-h20000"]);
    assert_eq!(report["kernel_record"]["status"]["status"], "available", "{}", report["kernel_record"]);
    assert_eq!(report["target"]["exit_code"], 0, "{}", report["target"]);
    let threads = timer_threads(&report);
    assert!(threads.len() >= 2, "{}", report["threads"]);
    let measured = &threads[..2];
    // Each ran its 2 000 cycles (cyclictest counts the cycles it ran: where a stall swallowed
    // periods, it moves its next expiry on past them, and observe counts them as skipped).
    for t in measured {
        assert!((1_999..=2_000).contains(&t["cycles"].as_u64().unwrap()), "cycles: {t}");
        assert_eq!(t["period_ns"], 1_000_000, "{t}");
        assert_eq!(t["period_inferred"], true, "{t}");
    }
    // cyclictest's worst latency per thread, µs, against observe's (from the programmed
    // expiry to the return from the sleep; cyclictest reads its clock just after, in user
    // space). Compared as sets: the order of threads is not the same.
    let mut theirs = cyclictest_line(&stdout, "Max Latencies");
    let mut ours: Vec<u64> = measured.iter().map(|t| t["latency_ns"]["max"].as_u64().unwrap() / 1_000).collect();
    theirs.sort_unstable();
    ours.sort_unstable();
    for (o, c) in ours.iter().zip(&theirs) {
        let margin = 20 + c / 10;
        assert!(o.abs_diff(*c) <= margin, "worst wake-up: observe {ours:?} µs, cyclictest {theirs:?} µs");
    }
    // The percentiles are there and ordered.
    for t in measured {
        let l = &t["latency_ns"];
        assert!(l["p50"].as_u64() <= l["p99"].as_u64() && l["p99"].as_u64() <= l["max"].as_u64(), "{t}");
    }
}

/// Waits (up to a minute: the first test builds the binaries) for a process of this name.
fn wait_for_process(comm: &str) {
    for _ in 0..6_000 {
        let found = std::fs::read_dir("/proc")
            .unwrap()
            .flatten()
            .any(|e| std::fs::read_to_string(e.path().join("comm")).is_ok_and(|c| c.trim() == comm));
        if found {
            return;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    panic!("no {comm} process came up");
}

#[test]
fn a_fifo_90_busy_loop_on_the_observed_core_is_named_with_its_pid() {
    let _serial = serial();
    if !ready("observing cyclictest beside a hog") {
        return;
    }
    let out = scratch("observe_hog");
    let dir = out.clone();
    // cyclictest on CPU 1 for 3 s; a second in, a FIFO 90 busy loop named tl-hog takes CPU 1
    // three times for 30 ms.
    let hog = std::thread::spawn(move || {
        wait_for_process("cyclictest");
        std::thread::sleep(Duration::from_millis(800));
        let script = "import os, time\n\
            open('/proc/self/comm', 'w').write('tl-hog')\n\
            os.sched_setaffinity(0, {1})\n\
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(90))\n\
            for _ in range(3):\n\
            \x20   t = time.monotonic()\n\
            \x20   while time.monotonic() - t < 0.03: pass\n\
            \x20   time.sleep(0.2)\n";
        let mut child = Command::new("python3").args(["-c", script]).spawn().unwrap();
        let pid = child.id();
        let status = child.wait().unwrap();
        assert!(status.success(), "the hog failed (in {})", dir.display());
        pid
    });
    let (report, _) = observe(&out, &["-m", "-q", "-t1", "-a1", "-p50", "-i1000", "-D3"]);
    let pid = u64::from(hog.join().unwrap());
    let named: Vec<&Value> =
        report["episodes"].as_array().unwrap().iter().filter(|e| e["kernel"]["culprit"]["pid"] == pid).collect();
    assert!(!named.is_empty(), "no episode names the hog (pid {pid}): {}", report["episodes"]);
    // Named as it was then: a task is named from the switches to and from it, and the hog
    // renames itself and takes FIFO 90 only once it runs.
    assert!(
        named.iter().any(|e| e["kernel"]["culprit"]["comm"] == "tl-hog" && e["kernel"]["culprit"]["policy"] == "fifo"),
        "{named:?}"
    );
    // Preempted, unless a host burst took more than the hog held (the larger evidence wins).
    assert!(named.iter().any(|e| e["explanation"] == "preempted"), "{named:?}");
    let line = report["culprits"].as_array().unwrap().iter().find(|c| c["pid"] == pid);
    let line = line.unwrap_or_else(|| panic!("the hog is not among the culprits: {}", report["culprits"]));
    assert!(line["culprit"].as_str().unwrap().starts_with(&format!("tl-hog (pid {pid}, fifo 90)")), "{line}");
    // Three bursts of 30 ms at 1 kHz: most of their cycles are bad and counted to the hog.
    assert!(line["bad_cycles"].as_u64().unwrap() >= 30, "{line}");
}
