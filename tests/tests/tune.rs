//! `tightloop tune` and `tightloop study --robust` through the real binary, and the shipped
//! tuned presets against the figures they were shipped with.

use controller::Preset;
use serde_json::Value;
use tests::{scratch, tightloop};
use tightloop::LawKind;

fn tune(out: &std::path::Path, seed: &str) -> Value {
    let result = tightloop()
        .args(["tune", "--law", "anftsmc", "--budget", "12", "--particles", "4", "--duration", "1.5", "--quiet"])
        .args(["--seed", seed, "--out"])
        .arg(out)
        .output()
        .unwrap();
    assert!(result.status.success(), "{}", String::from_utf8_lossy(&result.stderr));
    serde_json::from_str(&std::fs::read_to_string(out.join("tune.json")).unwrap()).unwrap()
}

#[test]
fn the_tuner_improves_on_its_start_and_is_deterministic_for_a_seed() {
    let a = scratch("tune_a");
    let report = tune(&a, "7");
    let search = &report["searches"][0];
    let start = search["start"]["objective"].as_f64().unwrap();
    let best = search["best"]["objective"].as_f64().unwrap();
    assert!(best < start, "best {best} not below the start {start}");
    assert_eq!(search["start"]["index"], 0, "the start preset is evaluation 0");

    let csv = std::fs::read_to_string(a.join("evaluations_anftsmc.csv")).unwrap();
    assert_eq!(csv.lines().count(), 1 + 12, "a header and one row per evaluation");
    let png = std::fs::read(a.join("objective.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");

    // The written preset holds the best gains and loads like any preset file.
    let preset = Preset::load(a.join("preset.toml").to_str().unwrap(), 1000).unwrap();
    let best_gains: Vec<f64> =
        search["best"]["gains"].as_array().unwrap().iter().map(|g| g.as_f64().unwrap()).collect();
    // φ is stored as a/b + margin, and JSON parsing may round the last bit: compare closely.
    let written = tightloop_study::tune::gains_of(LawKind::Anftsmc, &preset);
    assert_eq!(written.len(), best_gains.len());
    for (w, b) in written.iter().zip(&best_gains) {
        assert!((w - b).abs() <= 1e-12 * b.abs().max(1.0), "{written:?} vs {best_gains:?}");
    }
    assert_eq!(preset.nftsmc, Preset::load("paper", 1000).unwrap().nftsmc, "the untuned law keeps the start's gains");

    let b = scratch("tune_b");
    tune(&b, "7");
    assert_eq!(csv, std::fs::read_to_string(b.join("evaluations_anftsmc.csv")).unwrap(), "same seed, same search");
    let c = scratch("tune_c");
    tune(&c, "8");
    assert_ne!(
        csv,
        std::fs::read_to_string(c.join("evaluations_anftsmc.csv")).unwrap(),
        "another seed searches elsewhere"
    );
}

#[test]
fn the_tuner_refuses_bad_flags_before_simulating() {
    let out = scratch("tune_bad");
    for (flags, expect) in [
        (&["--law", "anftsmc", "--cases", "1,4"][..], "case 4"),
        (&["--law", "anftsmc", "--budget", "1"][..], "--budget"),
        (&["--law", "pid"][..], "pid"),
        (&["--law", "nftsmc", "--rate", "20000"][..], "rate_hz"),
        (&["--law", "nftsmc", "--start", "fast"][..], "unknown preset `fast`"),
        (&["--law", "anftsmc", "--switching-cap", "5"][..], "add --box adaptive"),
        (&["--law", "anftsmc", "--box", "adaptive", "--switching-cap", "0"][..], "--switching-cap must be"),
    ] {
        let result = tightloop().arg("tune").args(flags).arg("--out").arg(&out).output().unwrap();
        assert!(!result.status.success(), "{flags:?}");
        let stderr = String::from_utf8_lossy(&result.stderr);
        assert!(stderr.contains(expect), "{flags:?}: {stderr}");
    }
    assert!(!out.join("tune.json").exists());
}

/// Each shipped tuned preset, studied again, gives the figures recorded in it.
#[test]
fn each_shipped_tuned_preset_reproduces_its_study_figures() {
    let robot = tightloop::Robot::default();
    for (rate, name) in controller::preset::TUNED_PRESETS {
        let preset = Preset::load(name, rate).unwrap();
        let record = preset.provenance.clone().unwrap_or_else(|| panic!("{name} has no provenance"));
        assert_eq!(record.rate_hz, rate);
        assert_eq!(record.study.len(), 6, "{name}: 3 cases x 2 laws");
        let figures = tightloop_study::tune::study_figures(&robot, &preset, rate, Some(record.duration_s)).unwrap();
        for shipped in &record.study {
            let now = figures.iter().find(|f| f.case == shipped.case && f.law == shipped.law).unwrap();
            for j in 0..2 {
                let (a, b) = (shipped.rmse_settled[j], now.rmse_settled[j]);
                // The law's surface terms are computed from two powers per joint instead of
                // five (Surface::terms), which differs from the textbook forms the presets
                // were tuned with by a few ulps; ten seconds of closed loop carry that to
                // 7.3e-8 relative in the settled RMSE at most (measured on both presets).
                // 1e-6 leaves room for that and still catches any change of the law or the
                // model, which moves these figures by far more.
                assert!(
                    (a - b).abs() <= 1e-6 * a,
                    "{name} case {} {} joint {}: {a} vs {b}",
                    shipped.case,
                    shipped.law,
                    j + 1
                );
            }
            assert_eq!(shipped.clamped_cycles, now.clamped_cycles, "{name} case {} {}", shipped.case, shipped.law);
        }
    }
}

#[test]
fn the_robust_check_reports_every_condition_for_both_laws() {
    let out = scratch("robust");
    let result =
        tightloop().args(["study", "--robust", "--no-plots", "--duration", "2", "--out"]).arg(&out).output().unwrap();
    let stdout = String::from_utf8_lossy(&result.stdout);
    assert!(result.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&result.stderr));
    assert!(stdout.contains("rate halved") && stdout.contains("model inertia +20 %"), "{stdout}");
    let report: Value = serde_json::from_str(&std::fs::read_to_string(out.join("robust.json")).unwrap()).unwrap();
    assert_eq!(report["preset"], "tuned-1khz", "the study's default is the tuned preset for its rate");
    let rows = report["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 10, "5 conditions x 2 laws");
    for row in rows {
        let ratio = row["ratio_to_nominal"].as_f64().unwrap();
        assert!(ratio.is_finite() && ratio > 0.0, "{row}");
        match row["label"].as_str().unwrap() {
            "nominal" => assert_eq!(ratio, 1.0),
            "rate halved" => assert!(row["cases"].as_array().unwrap().iter().all(|c| c["rate_hz"] == 500), "{row}"),
            "case 3 disturbance x2" => {
                assert_eq!(row["cases"].as_array().unwrap().len(), 1);
                assert!(ratio > 1.0, "a doubled disturbance must cost tracking: {row}");
            }
            _ => assert_eq!(row["cases"].as_array().unwrap().len(), 3),
        }
    }
}

#[test]
fn the_tuner_searches_on_a_scenario_of_the_users_with_its_schedule_applied() {
    let dir = scratch("tune_scenario");
    let stepped = tests::case1_scenario(&dir, "stepped.toml", 2.0, "\n[[schedule]]\nat_s = 1.2\npayload_kg = 5.0\n");
    let plain = tests::case1_scenario(&dir, "plain.toml", 2.0, "");
    let start_objective = |scenario: &std::path::Path, out: &str| {
        let out = dir.join(out);
        let tune = ["tune", "--law", "anftsmc", "--budget", "8", "--particles", "4", "--quiet", "--scenario"];
        tests::succeeds(tightloop().args(tune).arg(scenario).arg("--out").arg(&out));
        let report: Value = serde_json::from_str(&std::fs::read_to_string(out.join("tune.json")).unwrap()).unwrap();
        // The record names the scenario it kept beside it.
        assert!(report.to_string().contains("--scenario scenario.toml"), "{report}");
        assert!(out.join("scenario.toml").exists());
        report["searches"][0]["start"]["objective"].as_f64().unwrap()
    };
    // The same start preset on the same case: only the payload step differs.
    let (with, without) = (start_objective(&stepped, "stepped"), start_objective(&plain, "plain"));
    assert!(with != without, "the step is in the objective: {with} {without}");
    let both = tightloop()
        .args(["tune", "--law", "anftsmc", "--cases", "1", "--scenario"])
        .arg(&plain)
        .arg("--out")
        .arg(dir.join("x"))
        .output()
        .unwrap();
    assert_eq!(both.status.code(), Some(2), "{}", String::from_utf8_lossy(&both.stderr));
}
