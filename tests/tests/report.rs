//! `tightloop report DIR`: a real run's recording (run.mcap) rebuilds a report equal to the
//! original; the supervisor's memory does not grow with the run's length; recordings that
//! are missing, cut short or of another version get one clear error and leave no files.

use std::path::Path;
use std::process::Output;

use serde_json::Value;
use tests::{prefix, scratch, serial, tightloop};

fn report(dir: &Path, out: &Path) -> Output {
    tightloop().arg("report").arg(dir).arg("--out").arg(out).output().unwrap()
}

fn read_json(path: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// The summary lines of a run's or a report's stdout (all but the last line, which says
/// where the files went).
fn summary(stdout: &[u8]) -> String {
    let text = String::from_utf8_lossy(stdout);
    let lines: Vec<&str> = text.lines().collect();
    lines[..lines.len().saturating_sub(1)].join("\n")
}

/// Files the rebuild writes, beside report.json.
const SAME_BYTES: [&str; 5] = ["trace.csv", "outcomes.csv", "jitter.hgrm", "latency.hgrm", "compute.hgrm"];

#[test]
fn the_report_rebuilt_from_a_real_runs_recording_equals_the_original() {
    let _guard = serial();
    let out = scratch("report_run");
    // A real-time run: on this host it has misses and skips now and then, which the
    // rebuilt report must account for in the same way.
    let scenario = tests::patient_default_scenario(&scratch("report_run_cfg"));
    let run = tightloop()
        .args(["run", "--duration", "1.5", "--quiet", "--prefix", &prefix("report"), "--out"])
        .arg(&out)
        .arg("--scenario")
        .arg(&scenario)
        .output()
        .unwrap();
    assert!(matches!(run.status.code(), Some(0 | 2)), "{}", String::from_utf8_lossy(&run.stderr));
    let original = read_json(&out.join("report.json"));
    assert_eq!(original["recording"]["file"], "run.mcap");

    let rebuilt_dir = scratch("report_rebuilt");
    let rebuilt = report(&out, &rebuilt_dir);
    assert!(rebuilt.status.success(), "{}", String::from_utf8_lossy(&rebuilt.stderr));
    assert_eq!(read_json(&rebuilt_dir.join("report.json")), original);
    for name in SAME_BYTES {
        assert_eq!(std::fs::read(out.join(name)).unwrap(), std::fs::read(rebuilt_dir.join(name)).unwrap(), "{name}");
    }
    for figure in ["jitter.png", "timeline.png", "tracking.png"] {
        assert!(std::fs::metadata(rebuilt_dir.join(figure)).unwrap().len() > 1000, "{figure}");
    }
    assert_eq!(summary(&rebuilt.stdout), summary(&run.stdout));

    // In place (the default), the recording untouched and the report the same.
    let mcap = std::fs::read(out.join("run.mcap")).unwrap();
    let in_place = tightloop().arg("report").arg(&out).output().unwrap();
    assert!(in_place.status.success(), "{}", String::from_utf8_lossy(&in_place.stderr));
    assert_eq!(read_json(&out.join("report.json")), original);
    assert_eq!(std::fs::read(out.join("run.mcap")).unwrap(), mcap);

    // The recording cut short (a supervisor killed mid-write): recovered. Every complete chunk
    // is read, the report covers the cycles they hold, and it says the recording was cut off.
    // Cut inside the last chunk, which holds the end: the header's chunk and the chunk the
    // run closed after its first second are whole before it.
    let index = mcap::Summary::read(&mcap).unwrap().expect("a finished recording has a summary");
    let chunks: Vec<u64> = index.chunk_indexes.iter().map(|c| c.chunk_start_offset).collect();
    assert!(chunks.len() >= 3, "a chunk closed each second of a 1.5 s run: {chunks:?}");
    let cut = scratch("report_cut");
    std::fs::write(cut.join("run.mcap"), &mcap[..*chunks.last().unwrap() as usize + 20]).unwrap();
    let target = scratch("report_cut_out");
    let output = report(&cut, &target);
    let err = String::from_utf8_lossy(&output.stderr).into_owned();
    assert!(output.status.success(), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    let recovered = read_json(&target.join("report.json"));
    assert_eq!(recovered["recording"]["truncated"], true, "{}", recovered["recording"]);
    let k = recovered["recording"]["truncated_after_k"].as_u64().expect("the cycle of the cut");
    assert!(k > 0 && k < original["last_k"].as_u64().unwrap(), "cut at {k} of {}", original["last_k"]);
    assert_eq!(recovered["last_k"].as_u64(), Some(k));
    assert_eq!(recovered["verdict"], "fail", "a run whose end is unknown does not pass");
    let reasons = recovered["verdict_reasons"].to_string();
    assert!(reasons.contains("cut off") && reasons.contains(&format!("cycle {k}")), "{reasons}");
    assert!(summary(&output.stdout).contains("cut off"), "{}", summary(&output.stdout));
}

#[test]
fn the_supervisors_memory_does_not_grow_with_the_run() {
    let _guard = serial();
    // Lockstep at 10 kHz: 50 000 cycles, then 400 000. A whole-run record (as before the
    // streaming recorder) grew by about 350 B a cycle: 120 MB more for the long run.
    let mut peaks = Vec::new();
    for seconds in ["5", "40"] {
        let out = scratch(&format!("report_memory_{seconds}"));
        let status = tightloop()
            .args(["run", "--lockstep", "--rate", "10000", "--duration", seconds, "--quiet"])
            .args(["--prefix", &prefix(&format!("memory{seconds}")), "--out"])
            .arg(&out)
            .status()
            .unwrap();
        let r = read_json(&out.join("report.json"));
        // The subject here is memory. A lockstep run at 10 kHz sometimes outruns a supervisor
        // that the host starves, and the record then loses cycles: 4 259 of 400 000 once in
        // CI. The report says so and fails the run. That is a defect of its own, still open
        // (the record of a lockstep run should lose nothing), and no other reason is let by.
        let lost_only = r["verdict_reasons"].as_array().is_some_and(|v| {
            !v.is_empty() && v.iter().all(|x| x.as_str().unwrap_or("").ends_with("cycles lost from the record"))
        });
        assert!(status.success() || (status.code() == Some(2) && lost_only), "{status}: {}", r["verdict_reasons"]);
        assert_eq!(r["cycles"].as_f64().unwrap(), seconds.parse::<f64>().unwrap() * 10_000.0, "{r}");
        peaks.push(r["recording"]["supervisor_peak_rss_bytes"].as_u64().expect("the supervisor's peak RSS"));
    }
    let mib = |b: u64| b as f64 / (1 << 20) as f64;
    assert!(peaks.iter().all(|&p| p < 64 << 20), "peaks {:.1} and {:.1} MiB", mib(peaks[0]), mib(peaks[1]));
    assert!(peaks[1] <= peaks[0] + (8 << 20), "5 s: {:.1} MiB, 40 s: {:.1} MiB", mib(peaks[0]), mib(peaks[1]));
}

#[test]
fn bad_folders_and_recordings_get_one_clear_error() {
    let target = scratch("report_bad_out");
    let check = |dir: &Path, expect: &str| {
        let output = report(dir, &target);
        let err = String::from_utf8_lossy(&output.stderr).into_owned();
        assert!(!output.status.success() && err.contains(expect), "expected `{expect}`: {err}");
        assert!(!err.contains("panicked"), "{err}");
        assert_eq!(err.lines().filter(|l| l.starts_with("error")).count(), 1, "one error: {err}");
        assert_eq!(std::fs::read_dir(&target).unwrap().count(), 0, "no files left behind");
    };
    let missing = scratch("report_missing").join("nothing-here");
    check(&missing, "no such run folder");
    // In place (no --out), a mistyped folder is not made either.
    let output = tightloop().arg("report").arg(&missing).output().unwrap();
    assert!(String::from_utf8_lossy(&output.stderr).contains("no such run folder"));
    assert!(!missing.exists(), "report made the folder it was given");
    let empty = scratch("report_empty");
    check(&empty, "no run.mcap");
    std::fs::write(empty.join("run.mcap"), b"not an mcap file at all").unwrap();
    check(&empty, "not a readable MCAP file");

    // A recording of another version: a well-formed MCAP whose /run header says so.
    let other = scratch("report_other_version");
    let file = std::fs::File::create(other.join("run.mcap")).unwrap();
    let mut w = mcap::Writer::new(std::io::BufWriter::new(file)).unwrap();
    let channel = w.add_channel(0, "/run", "json", &Default::default()).unwrap();
    let header = serde_json::json!({"recording_version": 99, "tightloop_version": "9.9.9"});
    let message = mcap::records::MessageHeader { channel_id: channel, sequence: 0, log_time: 0, publish_time: 0 };
    w.write_to_known_channel(&message, header.to_string().as_bytes()).unwrap();
    w.finish().unwrap();
    drop(w);
    check(&other, "a recording of version 99 (written by tightloop 9.9.9)");
    // An --out folder that did not exist is not left behind, empty, by a failed rebuild.
    let fresh = scratch("report_fresh_out").join("new");
    let output = report(&other, &fresh);
    assert!(!output.status.success());
    assert!(!fresh.exists(), "report left an empty {}", fresh.display());
}

#[test]
fn a_killed_supervisors_recording_is_recovered_up_to_its_last_second() {
    let _guard = serial();
    let out = scratch("report_killed");
    // A trip before the kill would end the run cleanly: a host stall must not trip it.
    let scenario = tests::patient_default_scenario(&scratch("report_killed_cfg"));
    let mut sup = tightloop()
        .args(["run", "--duration", "10", "--quiet", "--prefix", &prefix("report-killed"), "--out"])
        .arg(&out)
        .arg("--scenario")
        .arg(&scenario)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let pids: Value = (0..200)
        .find_map(|_| {
            std::thread::sleep(std::time::Duration::from_millis(50));
            std::fs::read_to_string(out.join("pids.json")).ok().and_then(|t| serde_json::from_str(&t).ok())
        })
        .expect("pids.json");
    // Two and a half seconds in: the loop has run for about two, and its chunks were closed
    // every second. SIGKILL leaves the supervisor no moment to finish anything.
    std::thread::sleep(std::time::Duration::from_millis(2500));
    sup.kill().unwrap();
    sup.wait().unwrap();
    for role in ["controller", "plant"] {
        if let Some(pid) = pids[role].as_i64() {
            // SAFETY: signalling a child of the run we started; it may be gone already.
            unsafe { libc::kill(pid as i32, libc::SIGKILL) };
        }
    }
    let rebuilt = scratch("report_killed_out");
    let output = report(&out, &rebuilt);
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let r = read_json(&rebuilt.join("report.json"));
    assert_eq!(r["recording"]["truncated"], true, "{}", r["recording"]);
    let k = r["recording"]["truncated_after_k"].as_u64().unwrap();
    assert!((100..10_000).contains(&k), "recovered up to cycle {k}");
    assert_eq!(r["cycles"].as_u64(), Some(k), "every recovered cycle accounted: {r}");
    assert_eq!(r["verdict"], "fail");
}

#[test]
fn a_disk_that_fills_during_a_run_stops_it_safely_and_names_the_file() {
    if !tests::privileged(&["mount", "umount"], "mounting a small file system") {
        return;
    }
    let _guard = serial();
    let disk = scratch("report_full_disk").join("disk");
    std::fs::create_dir_all(&disk).unwrap();
    let mounted = std::process::Command::new("mount")
        .args(["-t", "tmpfs", "-o", "size=16m", "tmpfs"])
        .arg(&disk)
        .status()
        .unwrap();
    assert!(mounted.success(), "mount a 16 MB tmpfs");
    let out = disk.join("run");
    let scenario = tests::patient_default_scenario(&scratch("report_full_disk_cfg"));
    let run = tightloop()
        .args(["run", "--duration", "10", "--quiet", "--prefix", &prefix("report-full"), "--out"])
        .arg(&out)
        .arg("--scenario")
        .arg(&scenario)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let up = (0..200).any(|_| {
        std::thread::sleep(std::time::Duration::from_millis(50));
        out.join("pids.json").exists()
    });
    assert!(up, "the run started");
    // A second into the loop, something else fills the disk but for 300 kB.
    std::thread::sleep(std::time::Duration::from_secs(1));
    let free = tightloop::process::disk_free_bytes(&disk).unwrap();
    let filler = vec![0u8; free.saturating_sub(300_000) as usize];
    let _ = std::fs::write(disk.join("filler"), filler);
    let output = run.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&output.stderr).into_owned();
    // Kept before the file system goes: what was written, for the rebuild below.
    let kept = scratch("report_full_disk_kept");
    std::fs::copy(out.join("run.mcap"), kept.join("run.mcap")).unwrap();
    let umounted = std::process::Command::new("umount").arg(&disk).status().unwrap();
    assert!(umounted.success());
    assert_eq!(output.status.code(), Some(1), "{err}");
    assert!(err.contains("stopped safely at cycle") && err.contains("No space left"), "{err}");
    assert!(err.contains(&disk.display().to_string()), "the file that filled is named: {err}");
    assert!(!err.contains("panicked"), "{err}");
    // What was written is recovered.
    let rebuilt = scratch("report_full_disk_rebuilt");
    let output = report(&kept, &rebuilt);
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let r = read_json(&rebuilt.join("report.json"));
    assert_eq!(r["recording"]["truncated"], true, "{}", r["recording"]);
    assert!(r["recording"]["truncated_after_k"].as_u64().is_some_and(|k| k > 0), "{}", r["recording"]);
}

/// A recording whose header is a valid scenario of 10^6 s at 10 kHz (10^10 cycles), with
/// states of its own making.
fn crafted_recording(dir: &Path, states: &[tightloop::contract::StateSample]) {
    use tightloop_run::recording::{Item, Writer};
    std::fs::create_dir_all(dir).unwrap();
    let text = std::fs::read_to_string(tests::workspace_root().join("config/scenarios/default.toml")).unwrap();
    let text = text.replace("duration_s = 10.0", "duration_s = 1e6").replace("rate_hz = 1000", "rate_hz = 10000");
    let header = serde_json::json!({"scenario_toml": text, "mode": "realtime"});
    let mut w = Writer::create(&dir.join("run.mcap"), &header, 0).unwrap();
    for s in states {
        w.item(&Item::State(*s)).unwrap();
    }
    w.finish(&serde_json::json!({}), 1).unwrap();
}

#[test]
fn a_crafted_recording_that_claims_ten_billion_cycles_is_bounded_and_named() {
    use tightloop::contract::StateSample;
    let state = |k: u64, skipped_before: u32| StateSample { k, skipped_before, ..Default::default() };
    for (name, states, field) in [
        ("k", vec![state(10_000_000_000, 0)], "(its `k`)"),
        ("skipped", vec![state(0, 0), state(u64::from(u32::MAX), u32::MAX)], "`skipped_before`"),
    ] {
        let dir = scratch(&format!("report_crafted_{name}"));
        crafted_recording(&dir, &states);
        assert!(std::fs::metadata(dir.join("run.mcap")).unwrap().len() < 8192);
        let out = scratch(&format!("report_crafted_{name}_out"));
        // Built (if need be) before the clock starts.
        tests::binary("tightloop");
        let started = std::time::Instant::now();
        let rebuilt = report(&dir, &out);
        let took = started.elapsed();
        let stdout = String::from_utf8_lossy(&rebuilt.stdout);
        assert!(took < std::time::Duration::from_secs(5), "{name}: {took:?}");
        assert!(rebuilt.status.success(), "{name}: {}", String::from_utf8_lossy(&rebuilt.stderr));
        let report = read_json(&out.join("report.json"));
        assert_eq!(report["verdict"], "fail");
        let reasons = report["verdict_reasons"].to_string();
        assert!(reasons.contains(field), "{name}: {reasons}");
        assert!(stdout.contains(field), "{name}: the summary does not name the field: {stdout}");
        // Bounded by what the recording holds: no more than a state's own rows.
        let outcomes = std::fs::metadata(out.join("outcomes.csv")).unwrap().len();
        assert!(outcomes < 1 << 20, "{name}: outcomes.csv of {outcomes} bytes");
        let left: Vec<_> = std::fs::read_dir(&out)
            .unwrap()
            .flatten()
            .filter(|e| e.file_name().to_string_lossy().starts_with(".report-"))
            .collect();
        assert!(left.is_empty(), "{name}: scratch left behind");
    }
}
