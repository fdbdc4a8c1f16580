//! `tightloop replay`: a real run's states through the controller offline give its torques
//! bit for bit; an altered torque is found at its cycle; bad folders get one clear error.

use std::process::Output;

use tests::{prefix, scratch, serial, tightloop};

fn replay(dir: &std::path::Path) -> Output {
    tightloop().arg("replay").arg(dir).output().unwrap()
}

#[test]
fn a_real_run_replays_bit_for_bit_and_an_altered_torque_is_found() {
    let _guard = serial();
    let out = scratch("replay");
    // A 3 ms delay at 0.5 s: the controller then finds several states waiting, integrates
    // the older ones without answering them, and answers the newest.
    let scenario = tests::patient_default_scenario(&scratch("replay_cfg"));
    let status = tightloop()
        .args(["run", "--duration", "1", "--quiet", "--prefix", &prefix("replay"), "--out"])
        .arg(&out)
        .arg("--scenario")
        .arg(&scenario)
        .args(["--drill", "delay-controller@0.5:3000"])
        .status()
        .unwrap();
    assert!(matches!(status.code(), Some(0 | 2)), "{status}");
    let trace = std::fs::read_to_string(out.join("trace.csv")).unwrap();
    let passed_over =
        trace.lines().skip(1).filter(|l| l.ends_with(",0")).filter_map(|l| l.split(',').next()?.parse::<u64>().ok());
    assert!(passed_over.into_iter().any(|k| (500..510).contains(&k)), "no state passed over at the drill");
    let output = replay(&out);
    let text = String::from_utf8_lossy(&output.stdout);
    assert!(output.status.success() && text.contains("every torque identical, bit for bit"), "{text}");

    // Alter the recorded tau1 of the 500th answered cycle by one bit.
    let trace = std::fs::read_to_string(out.join("trace.csv")).unwrap();
    let mut lines: Vec<String> = trace.lines().map(str::to_owned).collect();
    let tau1 = lines[0].split(',').position(|c| c == "tau1").unwrap();
    // The 500th answered cycle (a state the controller passed over has no torque to alter).
    let line = (1..lines.len()).filter(|&i| lines[i].ends_with(",1")).nth(499).unwrap();
    let mut fields: Vec<String> = lines[line].split(',').map(str::to_owned).collect();
    let k = fields[0].clone();
    let v: f64 = fields[tau1].parse().unwrap();
    fields[tau1] = format!("{:e}", f64::from_bits(v.to_bits() ^ 1));
    lines[line] = fields.join(",");
    std::fs::write(out.join("trace.csv"), lines.join("\n") + "\n").unwrap();
    let output = replay(&out);
    let text = String::from_utf8_lossy(&output.stdout);
    assert_eq!(output.status.code(), Some(2), "{text}");
    assert!(text.contains(&format!("first difference at cycle {k}:")), "{text}");
}

#[test]
fn bad_folders_get_one_clear_error() {
    let missing = scratch("replay_missing").join("nothing-here");
    let err = String::from_utf8_lossy(&replay(&missing).stderr).into_owned();
    assert!(err.contains("no such run folder"), "{err}");

    // A run folder from another version (another trace header), and one cut short.
    let dir = scratch("replay_bad");
    let text = std::fs::read_to_string(tests::workspace_root().join("config/scenarios/default.toml")).unwrap();
    std::fs::write(dir.join("scenario.toml"), text).unwrap();
    std::fs::write(dir.join("trace.csv"), "k,t,q1,q2,tau1,tau2\n0,0,1,2,3,4\n").unwrap();
    let err = String::from_utf8_lossy(&replay(&dir).stderr).into_owned();
    assert!(err.contains("not a trace of this version"), "{err}");
    let header = tightloop_record::trace::TRACE_HEADER;
    std::fs::write(dir.join("trace.csv"), format!("{header}\n0,0,1,2,3")).unwrap();
    let output = replay(&dir);
    let err = String::from_utf8_lossy(&output.stderr).into_owned();
    assert!(!output.status.success() && err.contains("truncated"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    assert!(output.stdout.is_empty(), "no partial result passed off as whole");
}
