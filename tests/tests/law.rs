//! A control law of the user's own on the controller runtime, run by the supervisor through
//! `--controller-cmd`: the same loop, report and faults as the paper's laws.

use std::path::{Path, PathBuf};
use std::process::Output;

use serde_json::Value;
use tests::{binary, in_process_trace, prefix, scratch, serial, tightloop};

/// `tightloop run --controller-cmd CMD` with `flags`, into `out`: its output and report.
fn run_law(cmd: &str, flags: &[&str], out: &Path) -> (Output, Value) {
    let output = tightloop()
        .args(["run", "--quiet", "--controller-cmd", cmd, "--out"])
        .arg(out)
        .args(flags)
        .output()
        .expect("tightloop runs");
    let report = std::fs::read_to_string(out.join("report.json"))
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or(Value::Null);
    (output, report)
}

fn broken_law(flags: &str) -> String {
    format!("{} {flags}", binary("broken-law").display())
}

/// The default scenario, `seconds` long, with a trip rule no host stall reaches.
fn patient(dir: &str, seconds: f64) -> PathBuf {
    let dir = scratch(dir);
    let text = std::fs::read_to_string(tests::patient_default_scenario(&dir)).unwrap();
    let path = dir.join("s.toml");
    std::fs::write(&path, text.replace("duration_s = 10.0", &format!("duration_s = {seconds:?}"))).unwrap();
    path
}

#[test]
fn a_law_by_command_in_lockstep_gives_the_shipped_laws_trace_bit_for_bit() {
    let _guard = serial();
    let out = scratch("law_lockstep");
    // broken-law with nothing broken is the scenario's ANFTSMC through the law API, in a
    // binary of its own: the runtime must give it exactly the inputs the shipped one gets.
    let (output, report) =
        run_law(&broken_law(""), &["--lockstep", "--duration", "1.5", "--prefix", &prefix("law-lockstep")], &out);
    assert!(output.status.success(), "{report} {}", String::from_utf8_lossy(&output.stderr));
    assert_eq!(report["cycles"], 1500, "{report}");
    assert_eq!(report["verdict"], "pass", "{report}");
    // The report names the law as it declared itself, and its command; no preset of ours.
    assert_eq!(report["law"], "broken-on-purpose", "{report}");
    assert!(report["controller_cmd"].as_str().unwrap().contains("broken-law"), "{report}");
    assert_eq!(report["preset"], Value::Null, "{report}");
    assert_eq!(report["processes"]["controller"]["law"], "broken-on-purpose");
    // This binary does not install the counting allocator: its count is absent, not 0.
    assert_eq!(report["processes"]["controller_outcome"]["steady_allocations"], Value::Null, "{report}");
    let ipc = std::fs::read_to_string(out.join("trace.csv")).unwrap();
    let local = in_process_trace(&out.join("scenario.toml"), &out.join("in_process.csv"));
    assert_eq!(ipc.lines().count(), 1501);
    for (n, (a, b)) in ipc.lines().zip(local.lines()).enumerate() {
        assert_eq!(a, b, "line {n} differs");
    }
    // `replay` knows the shipped laws only: it refuses, rather than name a difference at 0.
    let replay = tightloop().arg("replay").arg(&out).output().unwrap();
    let stderr = String::from_utf8_lossy(&replay.stderr);
    assert!(!replay.status.success() && stderr.contains("the run's law was the user's own"), "{stderr}");
}

#[test]
fn a_command_that_would_lose_the_appended_arguments_is_refused_by_name() {
    for (cmd, needle) in [
        ("./law | tee log", "`|`: the command is one program and its arguments"),
        ("./law > log", "`>`"),
        ("cd d; ./law", "`;`"),
        ("FOO=1 ./law", "`FOO=1`: an environment assignment"),
        ("./law \\", "ends with a backslash"),
        ("  ", "the command is empty"),
    ] {
        let output = tightloop().args(["run", "--dry-run", "--controller-cmd", cmd]).output().unwrap();
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert_eq!(output.status.code(), Some(2), "{cmd}: {stderr}");
        assert!(stderr.contains(needle), "{cmd}: {stderr}");
    }
    // And --law, --preset are the shipped laws': they conflict with it.
    let output =
        tightloop().args(["run", "--dry-run", "--controller-cmd", "./law", "--law", "nftsmc"]).output().unwrap();
    assert_eq!(output.status.code(), Some(2));
}

#[test]
fn the_example_pd_law_closes_the_loop_on_the_clock_and_the_report_names_it() {
    let _guard = serial();
    let out = scratch("law_pd");
    let scenario = patient("law_pd_cfg", 2.0);
    let cmd = format!("{} --omega 40", binary("pd-law").display());
    let (output, report) =
        run_law(&cmd, &["--scenario", scenario.to_str().unwrap(), "--prefix", &prefix("law-pd")], &out);
    assert_eq!(report["phase"], "done", "{report} {}", String::from_utf8_lossy(&output.stderr));
    assert_eq!((report["cycles"].as_u64(), report["last_k"].as_u64()), (Some(2000), Some(2000)), "{report}");
    assert_eq!(report["lost_cycles"], 0, "{report}");
    assert_eq!(report["law"], "pd-computed-torque", "{report}");
    assert_eq!(report["controller_faults"], 0, "{report}");
    // Launched where the shipped controller goes: its core, pinned.
    let obtained = &report["obtained"]["controller"];
    assert_eq!(obtained["core"], 0, "{obtained}");
    assert_eq!(obtained["pinning"], "ok", "{obtained}");
    assert!(report["compute_ns"]["p50"].as_u64().unwrap() > 0, "{report}");
    // The loop closed: computed torque on the nominal model tracks the true robot's reference.
    let rmse = report["per_case"]["1"]["rmse_settled"][0].as_f64().unwrap();
    assert!(rmse.is_finite() && rmse < 0.05, "settled RMSE {rmse}: {report}");
    // The example installs the counting allocator: its steady loop makes none of its own.
    let o = &report["processes"]["controller_outcome"];
    let all = o["steady_allocations"].as_u64().unwrap();
    assert_eq!(all - o["steady_allocations_in_iceoryx2_send"].as_u64().unwrap(), 0, "{o}");
}

#[test]
fn a_law_that_refuses_errs_panics_or_returns_nan_is_reported_in_its_words() {
    let _guard = serial();
    // A refusal ends the run before the session, with the law's words.
    let out = scratch("law_refuses");
    let (output, _) = run_law(
        &broken_law("--refuse 'no torque sensor'"),
        &["--lockstep", "--duration", "0.5", "--prefix", &prefix("law-refuses")],
        &out,
    );
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success());
    assert!(stderr.contains("the law `broken-on-purpose` refused the run: no torque sensor"), "{stderr}");

    // A fault at one cycle: the torque is not sent, the plant holds and counts it, the run
    // goes on, and the verdict quotes the law.
    for (flag, words) in [
        ("--error-at 300", "cycle 300: the law: no torque at cycle 300 on purpose"),
        ("--panic-at 300", "cycle 300: the law panicked: a panic at cycle 300 on purpose"),
        ("--nan-at 300", "cycle 300: the law produced a non-finite torque"),
    ] {
        let out = scratch("law_fault");
        let (_, report) =
            run_law(&broken_law(flag), &["--lockstep", "--duration", "0.5", "--prefix", &prefix("law-fault")], &out);
        assert_eq!(report["cycles"], 500, "{flag}: {report}");
        assert_eq!(report["controller_faults"], 1, "{flag}: {report}");
        assert_eq!(report["verdict"], "fail", "{flag}: {report}");
        let reasons = report["verdict_reasons"].to_string();
        assert!(reasons.contains(&format!("the controller's first fault, at {words}")), "{flag}: {reasons}");
        assert_eq!(report["processes"]["controller_outcome"]["faults"], 1, "{flag}: {report}");
    }
}

#[test]
fn a_law_that_sleeps_or_exits_is_met_as_the_drills_meet_it() {
    let _guard = serial();
    // 5 ms of compute once, on the clock: a late answer the accounting names.
    let out = scratch("law_sleeps");
    let scenario = patient("law_sleeps_cfg", 2.0);
    let (_, report) = run_law(
        &broken_law("--sleep-at 500"),
        &["--scenario", scenario.to_str().unwrap(), "--prefix", &prefix("law-sleeps")],
        &out,
    );
    assert_eq!(report["last_k"], 2000, "{report}");
    assert!(report["compute_ns"]["max"].as_u64().unwrap() >= 5_000_000, "{report}");
    assert!(report["misses_by_cause"]["compute_overrun"]["count"].as_u64().unwrap() >= 1, "{report}");

    // A law that exits: in lockstep the plant trips at once on the missing torque.
    let out = scratch("law_exits");
    let (_, report) = run_law(
        &broken_law("--exit-at 200"),
        &["--lockstep", "--duration", "0.5", "--prefix", &prefix("law-exits")],
        &out,
    );
    assert_eq!(report["trips"], 1, "{report}");
    assert_eq!(report["verdict"], "fail", "{report}");
    assert_eq!(report["processes"]["controller_ended"], "exit code 7", "{report}");
}

#[test]
fn a_standby_of_the_same_command_takes_a_killed_primary_over() {
    let _guard = serial();
    let out = scratch("law_standby");
    let scenario = patient("law_standby_cfg", 3.0);
    let cmd = format!("{} --omega 40", binary("pd-law").display());
    // Takeover after 40 misses in a row: above the host's stalls, which both controllers
    // miss together, so that only the kill makes it.
    let (_, report) = run_law(
        &cmd,
        &[
            "--scenario",
            scenario.to_str().unwrap(),
            "--takeover-after",
            "40",
            "--drill",
            "kill-controller@1",
            "--prefix",
            &prefix("law-standby"),
        ],
        &out,
    );
    assert_eq!(report["trips"], 0, "{report}");
    assert_eq!(report["standby"]["took_over"], true, "{}", report["standby"]);
    assert_eq!(report["processes"]["standby"]["law"], "pd-computed-torque", "{report}");
    let kill = report["drills"].as_array().unwrap().iter().find(|d| d["kind"] == "kill-controller").unwrap();
    assert_eq!(kill["outcome"], "took_over", "{kill}");
    assert_eq!(report["last_k"], 3000, "{report}");
}

#[test]
fn the_c_example_law_runs_on_the_same_runtime_and_matches_the_rust_one_bit_for_bit() {
    let _guard = serial();
    let c_law = tests::build_c("examples/c-law/law.c", "c-law");
    let out = scratch("law_c");
    let scenario = patient("law_c_cfg", 2.0);
    let (output, report) = run_law(
        c_law.to_str().unwrap(),
        &["--scenario", scenario.to_str().unwrap(), "--prefix", &prefix("law-c")],
        &out,
    );
    assert_eq!(report["phase"], "done", "{report} {}", String::from_utf8_lossy(&output.stderr));
    assert_eq!(report["last_k"], 2000, "{report}");
    assert_eq!(report["law"], "c-pd-computed-torque", "{report}");
    assert_eq!(report["controller_faults"], 0, "{report}");
    let rmse = report["per_case"]["1"]["rmse_settled"][0].as_f64().unwrap();
    assert!(rmse.is_finite() && rmse < 0.05, "settled RMSE {rmse}: {report}");

    // The same formula in C and in Rust, in lockstep: the same trace, bit for bit, which the
    // C ABI's marshalling (the state, the reference, the model's terms) must not disturb. (M is
    // symmetric here: its row order is capi's unit test, on one that is not.)
    let mut traces = Vec::new();
    for (name, cmd) in
        [("c", c_law.display().to_string()), ("rust", format!("{} --omega 40", binary("pd-law").display()))]
    {
        let out = scratch(&format!("law_lockstep_{name}"));
        let (_, report) =
            run_law(&cmd, &["--lockstep", "--duration", "1", "--prefix", &prefix("law-c-lockstep")], &out);
        assert_eq!(report["cycles"], 1000, "{name}: {report}");
        traces.push(std::fs::read_to_string(out.join("trace.csv")).unwrap());
    }
    assert_eq!(traces[0].lines().count(), 1001);
    for (n, (a, b)) in traces[0].lines().zip(traces[1].lines()).enumerate() {
        assert_eq!(a, b, "line {n} differs");
    }
}

/// `tightloop conformance --controller-cmd CMD`: its exit code and conformance.json.
fn controller_conformance(cmd: &str, name: &str) -> (Option<i32>, Value) {
    let out = scratch(&format!("cconf_{name}"));
    let output = tightloop().args(["conformance", "--controller-cmd", cmd, "--out"]).arg(&out).output().unwrap();
    let report = std::fs::read_to_string(out.join("conformance.json"))
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or(Value::Null);
    (output.status.code(), report)
}

/// The names of the checks that failed.
fn failed(report: &Value) -> Vec<String> {
    report["checks"]
        .as_array()
        .into_iter()
        .flatten()
        .filter(|c| c["passed"] != true)
        .map(|c| c["name"].as_str().unwrap_or_default().to_owned())
        .collect()
}

const CONTROLLER_CHECKS: [&str; 9] = [
    "comes_up",
    "answers_every_state",
    "torques_valid",
    "fault_in_words",
    "final_and_release",
    "second_primary_refused",
    "same_states_same_torques",
    "deadline",
    "supervisor_gone",
];

#[test]
fn the_shipped_controller_and_the_rust_and_c_laws_pass_controller_conformance() {
    let _guard = serial();
    let c_law = tests::build_c("examples/c-law/law.c", "c-law");
    for (name, cmd, law) in [
        ("shipped", binary("tightloop-controller").display().to_string(), "anftsmc"),
        ("rust", format!("{} --omega 40", binary("pd-law").display()), "pd-computed-torque"),
        ("c", c_law.display().to_string(), "c-pd-computed-torque"),
    ] {
        let (code, report) = controller_conformance(&cmd, name);
        assert_eq!(code, Some(0), "{name}: {report:#}");
        assert_eq!(report["passed"], true, "{name}: {report:#}");
        assert_eq!(report["law"], law, "{name}: {report:#}");
        let names: Vec<&str> =
            report["checks"].as_array().unwrap().iter().map(|c| c["name"].as_str().unwrap()).collect();
        assert_eq!(names, CONTROLLER_CHECKS, "{name}");
    }
}

#[test]
fn a_law_broken_on_purpose_fails_the_controller_check_it_breaks_and_only_that() {
    let _guard = serial();
    // A refusal: the candidate never comes up, and the check quotes the law.
    let (code, report) = controller_conformance(&broken_law("--refuse 'no torque sensor'"), "refuses");
    assert_eq!(code, Some(2), "{report:#}");
    assert_eq!(failed(&report), ["comes_up"], "{report:#}");
    let detail = report["checks"][0]["detail"].as_str().unwrap();
    assert!(detail.contains("refused the run: no torque sensor"), "{detail}");
    for (flags, check, words) in [
        ("--nan-at 300", "torques_valid", "cycle 300: the law produced a non-finite torque"),
        // Over the 1 ms period of the session, every cycle.
        ("--slow-us 1500", "deadline", "over the period of 1000 µs"),
        ("--noise", "same_states_same_torques", "the first time"),
    ] {
        let (code, report) = controller_conformance(&broken_law(flags), "broken");
        assert_eq!(code, Some(2), "{flags}: {report:#}");
        assert_eq!(failed(&report), [check], "{flags}: {report:#}");
        let detail =
            report["checks"].as_array().unwrap().iter().find(|c| c["name"] == check).unwrap()["detail"].to_string();
        assert!(detail.contains(words), "{flags}: {detail}");
    }
}

#[test]
fn the_study_judges_a_law_by_command_beside_the_papers_and_replay_reproduces_it() {
    let _guard = serial();
    let out = scratch("study_own");
    // The shipped controller by command: the same law as the study's ANFTSMC (the scenario's
    // law and preset), through the real processes in lockstep. Its indices must be the
    // in-process run's, to the bit.
    let cmd = binary("tightloop-controller").display().to_string();
    let output = tightloop()
        .args(["study", "--duration", "1", "--no-plots", "--controller-cmd", &cmd, "--out"])
        .arg(&out)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(output.status.success(), "{stdout} {}", String::from_utf8_lossy(&output.stderr));
    let study: Value = serde_json::from_str(&std::fs::read_to_string(out.join("study.json")).unwrap()).unwrap();
    let runs = study["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 9, "{study:#}");
    for case in 1..=3 {
        let find = |law: &str, own: bool| {
            runs.iter()
                .find(|r| r["case"] == case && r["law"] == law && r["controller_cmd"].is_string() == own)
                .unwrap()
        };
        let (paper, own) = (find("anftsmc", false), find("anftsmc", true));
        for index in ["rmse", "rmse_settled", "peak_torque", "chattering", "clamped_cycles", "cycles"] {
            assert_eq!(paper[index], own[index], "case {case} {index}: {paper} {own}");
        }
        assert_eq!(own["trace"], format!("case{case}_own/trace.csv"));
        assert!(study["comparison"][case - 1]["own_rmse_settled_change_percent"].is_array(), "{study:#}");
    }
    assert!(stdout.contains("effort: the share of cycles clamped"), "{stdout}");

    // A law of the user's own, in the table with the paper's; its run replays bit for bit
    // through its command, and another command differs at once.
    let out = scratch("study_pd");
    let pd = format!("{} --omega 40", binary("pd-law").display());
    let output = tightloop()
        .args(["study", "--duration", "1", "--no-plots", "--controller-cmd", &pd, "--out"])
        .arg(&out)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(output.status.success(), "{stdout} {}", String::from_utf8_lossy(&output.stderr));
    assert!(stdout.contains("pd-computed"), "{stdout}");
    let study: Value = serde_json::from_str(&std::fs::read_to_string(out.join("study.json")).unwrap()).unwrap();
    let own: Vec<&Value> =
        study["runs"].as_array().unwrap().iter().filter(|r| r["law"] == "pd-computed-torque").collect();
    assert_eq!(own.len(), 3, "{study:#}");
    assert!(own.iter().all(|r| r["rmse_settled"][0].as_f64().is_some_and(|x| x > 0.0 && x < 0.05)));
    let replay = |cmd: &str| {
        tightloop().arg("replay").arg(out.join("case1_own")).args(["--controller-cmd", cmd]).output().unwrap()
    };
    let same = replay(&pd);
    assert!(same.status.success(), "{}", String::from_utf8_lossy(&same.stderr));
    assert!(String::from_utf8_lossy(&same.stdout).contains("1000 cycles"), "{}", String::from_utf8_lossy(&same.stdout));
    let other = replay(&format!("{} --omega 41", binary("pd-law").display()));
    assert_eq!(other.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&other.stdout).contains("first difference at cycle 0"));

    // A law that errs at one cycle: the study says so, per case, in the law's words.
    let out = scratch("study_faults");
    let output = tightloop()
        .args(["study", "--duration", "0.5", "--no-plots", "--controller-cmd", &broken_law("--error-at 300"), "--out"])
        .arg(&out)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(output.status.success(), "{stdout} {}", String::from_utf8_lossy(&output.stderr));
    let study: Value = serde_json::from_str(&std::fs::read_to_string(out.join("study.json")).unwrap()).unwrap();
    let own: Vec<&Value> =
        study["runs"].as_array().unwrap().iter().filter(|r| r["controller_cmd"].is_string()).collect();
    assert_eq!(own.len(), 3, "{study:#}");
    for r in own {
        assert_eq!(r["controller_faults"], 1, "{r}");
        assert!(r["first_fault"].as_str().unwrap().starts_with("cycle 300: the law: no torque at cycle 300"), "{r}");
    }
    assert_eq!(stdout.matches("1 controller fault(s), the first: cycle 300").count(), 3, "{stdout}");
}
