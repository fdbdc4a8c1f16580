//! `tightloop study` and `tightloop model` through the real binary.

use serde_json::Value;
use tests::{scratch, tightloop};

#[test]
fn study_writes_the_table_json_traces_and_figures() {
    let out = scratch("study");
    let result = tightloop().args(["study", "--duration", "1.5", "--out"]).arg(&out).output().unwrap();
    let stdout = String::from_utf8_lossy(&result.stdout);
    assert!(result.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&result.stderr));
    assert!(stdout.contains("NFTSMC") && stdout.contains("ANFTSMC"), "{stdout}");

    let study: Value = serde_json::from_str(&std::fs::read_to_string(out.join("study.json")).unwrap()).unwrap();
    let runs = study["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 6);
    for case in 1..=3 {
        for law in ["nftsmc", "anftsmc"] {
            let run =
                runs.iter().find(|r| r["case"] == case && r["law"] == law).unwrap_or_else(|| panic!("{case} {law}"));
            for key in ["rmse", "rmse_settled", "max_abs_error", "peak_torque"] {
                let v = run[key].as_array().unwrap_or_else(|| panic!("{key} in {run}"));
                assert_eq!(v.len(), 2);
                assert!(
                    v.iter().all(|x| x.as_f64().unwrap().is_finite() && x.as_f64().unwrap() >= 0.0),
                    "{key}: {v:?}"
                );
            }
            assert!(run["clamped_cycles"].as_u64().is_some());
            assert_eq!(run["diverged"], false, "{run}");
            assert_eq!(run["cycles"], 1500);
            let trace = std::fs::read_to_string(out.join(run["trace"].as_str().unwrap())).unwrap();
            let mut lines = trace.lines();
            let header = lines.next().unwrap();
            for column in ["t", "q1", "qa2", "e1", "de2", "tau1", "s2", "m0hat1", "F2"] {
                assert!(header.split(',').any(|c| c == column), "{column} in {header}");
            }
            assert_eq!(lines.count(), 1500);
        }
        for fig in ["torque", "position_error", "velocity_error", "uncertainty"] {
            let png = std::fs::read(out.join(format!("case{case}_{fig}.png"))).unwrap();
            assert_eq!(&png[1..4], b"PNG");
        }
    }
    assert_eq!(study["comparison"].as_array().unwrap().len(), 3);
}

#[test]
fn study_refuses_a_rate_out_of_range_and_a_bad_preset() {
    let out = scratch("study_bad");
    let result = tightloop().args(["study", "--rate", "50000", "--no-plots", "--out"]).arg(&out).output().unwrap();
    assert!(!result.status.success());
    let stderr = String::from_utf8_lossy(&result.stderr);
    assert!(stderr.contains("rate_hz"), "{stderr}");
    let result = tightloop().args(["study", "--preset", "fast", "--out"]).arg(&out).output().unwrap();
    assert!(!result.status.success());
    assert!(String::from_utf8_lossy(&result.stderr).contains("unknown preset `fast`"));
}

#[test]
fn model_prints_the_nominal_model_as_json() {
    let result = tightloop().args(["model", "--q", "3.6,2.3", "--dq", "0.5,-0.5"]).output().unwrap();
    assert!(result.status.success(), "{}", String::from_utf8_lossy(&result.stderr));
    let v: Value = serde_json::from_slice(&result.stdout).unwrap();
    let m = &v["M"];
    assert_eq!(m[0][1], m[1][0], "M is symmetric");
    assert!(m[0][0].as_f64().unwrap() > 0.3, "Jr alone is 0.3 kg m²");
    for key in ["Cdq", "G", "ee", "phi"] {
        assert_eq!(v[key].as_array().unwrap().len(), 2, "{key}");
    }
    assert_ne!(v["Cdq"][0].as_f64().unwrap(), 0.0, "a moving robot has Coriolis torques");
}

#[test]
fn model_reports_a_singular_pose_and_a_bad_robot_file() {
    let result = tightloop().args(["model", "--q", "0,3.14159"]).output().unwrap();
    assert!(!result.status.success());
    assert!(String::from_utf8_lossy(&result.stderr).contains("distal links reach"));

    let dir = scratch("bad_robot");
    let text = std::fs::read_to_string(tests::workspace_root().join("config/robots/five-bar.toml")).unwrap();
    let path = dir.join("robot.toml");
    std::fs::write(&path, text.replace("m1 = 0.1", "m1 = 0")).unwrap();
    let result = tightloop().args(["model", "--q", "3.6,2.3", "--robot"]).arg(&path).output().unwrap();
    assert!(!result.status.success());
    let stderr = String::from_utf8_lossy(&result.stderr);
    assert!(stderr.contains("inertia.m1") && stderr.contains("robot.toml"), "{stderr}");

    let result = tightloop().args(["model", "--q", "1,2,3"]).output().unwrap();
    assert!(!result.status.success());
    assert!(String::from_utf8_lossy(&result.stderr).contains("two comma-separated numbers"));
}
