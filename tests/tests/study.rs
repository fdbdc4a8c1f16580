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
            assert_eq!(lines.clone().count(), 1500);
            floors_binding_agrees_with_the_trace(&study, run, header, lines);
        }
        for fig in ["torque", "position_error", "velocity_error", "uncertainty"] {
            let png = std::fs::read(out.join(format!("case{case}_{fig}.png"))).unwrap();
            assert_eq!(&png[1..4], b"PNG");
        }
    }
    assert_eq!(study["comparison"].as_array().unwrap().len(), 3);
}

/// ANFTSMC's `floors_binding` counted again from the trace's e and ė, with the preset's δ.
fn floors_binding_agrees_with_the_trace<'a>(
    study: &Value,
    run: &Value,
    header: &str,
    lines: impl Iterator<Item = &'a str>,
) {
    if run["law"] == "nftsmc" {
        assert!(run.get("floors_binding").is_none(), "NFTSMC has no floors: {run}");
        return;
    }
    let preset = controller::Preset::load(study["preset"].as_str().unwrap(), 1000).unwrap();
    let (d1, d2, settle) = (preset.anftsmc.delta1, preset.anftsmc.delta2, study["settle_s"].as_f64().unwrap());
    let col = |name: &str| header.split(',').position(|c| c == name).unwrap();
    let (t, e, de) = (col("t"), [col("e1"), col("e2")], [col("de1"), col("de2")]);
    let (mut n, mut kp, mut kd) = (0u64, [0u64; 2], [0u64; 2]);
    for line in lines {
        let v: Vec<f64> = line.split(',').map(|x| x.parse().unwrap_or(f64::NAN)).collect();
        if v[t] < settle {
            continue;
        }
        n += 1;
        for j in 0..2 {
            kp[j] += u64::from(v[e[j]].abs() < d1);
            kd[j] += u64::from(v[de[j]].abs() < d2);
        }
    }
    let got = &run["floors_binding"];
    assert_eq!(got["settled_cycles"], n, "{got}");
    for j in 0..2 {
        assert_eq!(got["delta1"][j].as_f64().unwrap(), kp[j] as f64 / n as f64, "δ1, joint {}: {got}", j + 1);
        assert_eq!(got["delta2"][j].as_f64().unwrap(), kd[j] as f64 / n as f64, "δ2, joint {}: {got}", j + 1);
    }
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

fn case1_with(dir: &std::path::Path, name: &str, extra: &str) -> std::path::PathBuf {
    tests::case1_scenario(dir, name, 3.0, extra)
}

fn rows(path: &std::path::Path) -> Vec<Vec<String>> {
    std::fs::read_to_string(path).unwrap().lines().skip(1).map(|l| l.split(',').map(str::to_owned).collect()).collect()
}

#[test]
fn a_payload_step_mid_run_lands_at_its_cycle_in_every_mode_and_its_windows_are_in_the_study() {
    let _one_at_a_time = tests::serial();
    let dir = scratch("study_payload");
    let with = case1_with(&dir, "payload.toml", "\n[[schedule]]\nat_s = 1.5\npayload_kg = 2.0\n");
    let without = case1_with(&dir, "plain.toml", "");
    let study = |scenario: &std::path::Path, out: &str| {
        let out = dir.join(out);
        tests::succeeds(tightloop().args(["study", "--no-plots", "--scenario"]).arg(scenario).arg("--out").arg(&out));
        let json: Value = serde_json::from_str(&std::fs::read_to_string(out.join("study.json")).unwrap()).unwrap();
        (out, json)
    };
    let (stepped, report) = study(&with, "stepped");
    let (plain, plain_report) = study(&without, "plain");
    assert!(plain_report["runs"][0].get("steps").is_none(), "no schedule, no windows");
    for law in ["nftsmc", "anftsmc"] {
        let run = report["runs"].as_array().unwrap().iter().find(|r| r["law"] == law).unwrap();
        let step = &run["steps"][0];
        assert_eq!((step["k"].as_u64(), step["what"].as_str()), (Some(1500), Some("payload 2 kg")), "{step}");
        // Windows from the settling time (1 s) to the step, and from the step to the end.
        assert_eq!((step["cycles_before"].as_u64(), step["cycles_after"].as_u64()), (Some(500), Some(1500)), "{step}");
        for field in ["rmse_before", "rmse_after", "peak_before", "peak_after"] {
            assert!(step[field].as_array().unwrap().iter().all(|v| v.as_f64().unwrap() > 0.0), "{field}: {step}");
        }
        // The controller does not know the payload: the error after the step peaks higher.
        assert!(step["peak_after"][0].as_f64() > step["peak_before"][0].as_f64(), "{step}");
        // The step in the trace: every cycle before it is the plain run's, bit for bit, and
        // the total uncertainty F differs from its cycle on.
        let (a, b) = (rows(&stepped.join(format!("case1_{law}.csv"))), rows(&plain.join(format!("case1_{law}.csv"))));
        assert_eq!(a[..1500], b[..1500], "{law}: the runs agree before the step");
        assert_eq!(a[1500][0], "1500");
        let f = |r: &Vec<String>| (r[22].parse::<f64>().unwrap(), r[23].parse::<f64>().unwrap());
        assert!(
            f(&a[1500]) != f(&b[1500]),
            "{law}: F at the step's cycle is the payload's: {:?} {:?}",
            a[1500],
            b[1500]
        );
    }
    // The supervised run, through the real processes (lockstep): the simulated plant applies the
    // step at the same cycle, so its trace is the study's, bit for bit.
    let out = dir.join("supervised");
    let result = tightloop()
        .args(["run", "--lockstep", "--quiet", "--scenario"])
        .arg(&with)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(matches!(result.status.code(), Some(0 | 2)), "{}", String::from_utf8_lossy(&result.stderr));
    assert_eq!(rows(&out.join("trace.csv")), rows(&stepped.join("case1_anftsmc.csv")));
}

#[test]
fn a_schedule_step_that_changes_nothing_or_steps_out_of_range_is_named() {
    let dir = scratch("study_bad_steps");
    for (extra, says) in [
        ("\n[[schedule]]\nat_s = 1.0\n", "schedule[0]: changes nothing"),
        ("\n[[schedule]]\nat_s = 1.0\npayload_kg = -1.0\n", "schedule[0].payload_kg"),
        ("\n[[schedule]]\nat_s = 1.0\nmass_scale = -2.0\n", "schedule[0].mass_scale"),
        ("\n[[schedule]]\nat_s = 1.0\ncase = 3\n[[schedule]]\nat_s = 2.0\ncase = 9\n", "schedule[1].case"),
        ("\n[[schedule]]\nat_s = 1.0\npayload = 1.0\n", "payload"),
    ] {
        let path = case1_with(&dir, "bad.toml", extra);
        let result = tightloop()
            .args(["study", "--no-plots", "--scenario"])
            .arg(&path)
            .arg("--out")
            .arg(dir.join("out"))
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&result.stderr);
        assert_eq!(result.status.code(), Some(1), "{extra}: {stderr}");
        assert!(stderr.contains(says), "{extra}: {stderr}");
        assert!(!stderr.contains("panicked"), "{stderr}");
    }
}
