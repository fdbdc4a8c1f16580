//! The bodies of the fuzz harness: bytes into the loaders, the recording's reader and the
//! kernel record's page decoder, each
//! with the property that holds for every input: a valid result that a run can use, or one
//! clear error, never a panic or an abort. `fuzz/` (cargo-fuzz, libFuzzer) calls them on
//! generated inputs; `tests/tests/fuzz_corpus.rs` replays the kept corpus through them on
//! stable, in CI; the proptests in `loaders.rs` and `recordings.rs` mutate the shipped files.

use std::path::PathBuf;

use tightloop::config::from_toml_str;
use tightloop::robot::RobotParams;
use tightloop::{Robot, Scenario, Vec2};

/// One error: not empty, and short enough to be read as one.
fn one_error(text: &str) {
    assert!(!text.trim().is_empty(), "an empty error");
    assert!(text.lines().count() < 40, "an error of {} lines: {text}", text.lines().count());
}

/// What a run does with a loaded scenario and robot, short of starting processes: a scenario
/// that loaded is one a run can use, and what it refuses it refuses in words.
pub fn use_scenario(s: &Scenario, robot: &Robot) {
    // Validation held the rate to 1-10 kHz and the schedule to the paper's cases.
    assert!((100_000..=1_000_000).contains(&s.period_ns()), "period {} ns", s.period_ns());
    for (k, case) in s.switch_cycles() {
        assert!((1..=3).contains(&case), "a switch to case {case} at cycle {k}");
    }
    match s.initial_state(robot) {
        Ok((q0, dq0)) => {
            assert!(q0.iter().chain(dq0.iter()).all(|v| v.is_finite()), "{q0} {dq0}");
            if let Ok(d) = robot.dynamics(q0, dq0) {
                assert!(d.m.iter().all(|v| v.is_finite()), "M at the initial state: {}", d.m);
            }
        }
        Err(e) => one_error(&e.to_string()),
    }
    if let Err(e) = s.check_workspace(robot) {
        one_error(&e.to_string());
    }
}

/// Scenario TOML: loads and is usable with the shipped robot, or one error.
pub fn scenario(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else { return };
    match from_toml_str::<Scenario>(text, "fuzz.toml") {
        Ok(s) => use_scenario(&s, &Robot::new(RobotParams::default()).expect("the shipped robot")),
        Err(e) => one_error(&e.to_string()),
    }
}

/// Robot TOML: loads and is usable with the default scenario, its model finite or refused
/// in words, or one error.
pub fn robot(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else { return };
    let loaded = from_toml_str::<RobotParams>(text, "fuzz.toml")
        .map_err(|e| e.to_string())
        .and_then(|p| Robot::new(p).map_err(|e| e.to_string()));
    match loaded {
        Ok(robot) => {
            use_scenario(&Scenario::shipped("default").expect("the shipped scenario"), &robot);
            if let Err(e) = robot.dynamics(Vec2::new(3.6, 2.3), Vec2::new(1e3, -1e3)) {
                one_error(&e.to_string());
            }
        }
        Err(e) => one_error(&e),
    }
}

/// A folder of this thread's own for the recording's bytes (memory-backed where it can): the
/// tests replay inputs on several threads of one process at once.
fn run_folder() -> PathBuf {
    let base = if std::path::Path::new("/dev/shm").is_dir() { PathBuf::from("/dev/shm") } else { std::env::temp_dir() };
    let thread: String = format!("{:?}", std::thread::current().id()).chars().filter(char::is_ascii_digit).collect();
    let dir = base.join(format!("tightloop-fuzz-{}-{thread}", std::process::id()));
    std::fs::create_dir_all(dir.join("scratch")).expect("a scratch folder");
    dir
}

/// run.mcap bytes: the report of what they hold (a truncated recording says so and fails
/// its verdict), or one error.
pub fn recording(data: &[u8]) {
    let dir = run_folder();
    std::fs::write(dir.join("run.mcap"), data).expect("writing the input");
    let result = tightloop_run::rebuild::report_of(&dir, &dir.join("scratch"));
    // Nothing left behind, whatever came of it.
    let _ = std::fs::remove_dir_all(&dir);
    match result {
        Ok(report) => {
            let truncated = report["recording"]["truncated"].as_bool();
            assert!(truncated.is_some(), "recording.truncated missing: {}", report["recording"]);
            if truncated == Some(true) {
                assert_eq!(report["verdict"], "fail", "a truncated recording passed");
            }
        }
        Err(e) => {
            let text = format!("{e:#}");
            assert!(!text.is_empty() && text.lines().count() < 10, "{text}");
        }
    }
}

/// sched_switch's format as Linux 6.18 on x86_64 gives it: the fields the kernel page target
/// decodes.
const SCHED_SWITCH_FORMAT: &str = include_str!("../../kernel/tests/sched_switch.format");

/// A page of the kernel's binary record (trace_pipe_raw): its events, or fewer, never a
/// panic; every event decoded is one of the CPU it was read for.
pub fn kernel_page(data: &[u8]) {
    let out = decode_kernel_page(data);
    assert!(out.len() <= data.len() / 4 + 1, "{} events from {} bytes", out.len(), data.len());
    assert!(out.iter().all(|e| e.cpu == 3));
}

/// The events of one page, decoded with [`SCHED_SWITCH_FORMAT`], read for CPU 3.
pub fn decode_kernel_page(data: &[u8]) -> Vec<tightloop_kernel::RawEvent> {
    let mut formats = tightloop_kernel::Formats::default();
    formats.add("sched", "sched_switch", SCHED_SWITCH_FORMAT).expect("the format");
    let mut out = Vec::new();
    tightloop_kernel::decode_page(data, 3, &formats, &mut out);
    out
}

/// Bytes as the stamps and counters of a recording's states, each 12 bytes: k's step from
/// the previous state (a u64, read as a jump of any size) and `skipped_before` (a u32),
/// behind a valid header of 10^6 s at 10 kHz (10^10 cycles). Whatever they claim, the report
/// holds no more rows than the states and the run's allowance of cycles without a sample
/// ([`tightloop_run::analysis::UNBACKED_FLOOR`]), and the claims it refused are named.
pub fn crafted_recording(data: &[u8]) {
    use tightloop::contract::StateSample;
    use tightloop_run::recording::{Item, Writer};
    let dir = run_folder();
    let text = include_str!("../../config/scenarios/default.toml")
        .replace("duration_s = 10.0", "duration_s = 1e6")
        .replace("rate_hz = 1000", "rate_hz = 10000");
    let header = serde_json::json!({"scenario_toml": text, "mode": "realtime"});
    let mut w = Writer::create(&dir.join("run.mcap"), &header, 0).expect("a recording");
    let mut k = 0u64;
    let mut states = 0u64;
    for field in data.chunks_exact(12) {
        let step = u64::from_le_bytes(field[..8].try_into().expect("8 bytes"));
        let skipped_before = u32::from_le_bytes(field[8..].try_into().expect("4 bytes"));
        k = k.wrapping_add(step);
        w.item(&Item::State(StateSample { k, skipped_before, ideal_ns: 0, ..Default::default() })).expect("a state");
        states += 1;
    }
    w.finish(&serde_json::json!({}), 1).expect("the end");
    let result = tightloop_run::rebuild::report_of(&dir, &dir.join("scratch"));
    let rows = std::fs::read_to_string(dir.join("scratch/outcomes.csv")).map_or(0, |t| t.lines().count() as u64);
    let _ = std::fs::remove_dir_all(&dir);
    let bound = tightloop_run::analysis::UNBACKED_FLOOR + 2 * states + 1;
    assert!(rows <= bound, "{rows} rows of outcomes from {states} states (bound {bound})");
    match result {
        Ok(report) => {
            if report["out_of_range_samples"].as_u64().unwrap_or(0) > 0 {
                let reasons = report["verdict_reasons"].to_string();
                assert!(reasons.contains("(its `k`") || reasons.contains("beyond the run"), "{reasons}");
            }
        }
        Err(e) => one_error(&format!("{e:#}")),
    }
}
