//! `tightloop study`: the paper's section 5 on the default robot. Three cases times two
//! laws in lockstep, the Table 2 indices, one CSV trace per run and the figures; or one
//! scenario of the user's with its schedule, and each step's windows.

use std::fmt::Write as _;
use std::fs;
use std::path::{Path, PathBuf};

use anyhow::Context;
use controller::Preset;
use serde::Serialize;
use tightloop::{LawKind, Robot, Scenario};

use tightloop_record::indices::Indices;
use tightloop_record::trace::TraceWriter;

use crate::lockstep::{self, RunRecord};
use crate::parallel;
use figures::{self as plots, Panel, Series};

/// What the command line may override in each shipped case.
#[derive(Debug, Clone)]
pub struct StudyOptions {
    /// One scenario of the user's, schedule and all, instead of the paper's three cases.
    pub scenario: Option<Scenario>,
    pub preset: String,
    pub rate_hz: Option<u32>,
    pub duration_s: Option<f64>,
    pub plots: bool,
}

#[derive(Debug, Clone, Serialize)]
pub struct RunSummary {
    pub case: u8,
    pub law: LawKind,
    #[serde(flatten)]
    pub indices: Indices,
    pub diverged: bool,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub diverged_reason: Option<String>,
    pub trace: String,
    /// The schedule's steps as this run met them: RMSE before and after, peaks, recovery.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub steps: Vec<crate::steps::StepWindow>,
    /// ANFTSMC only: how often the floors δ1 and δ2 bound in the settled window.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub floors_binding: Option<crate::floors::FloorsBinding>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Comparison {
    pub case: u8,
    /// (ANFTSMC - NFTSMC) / NFTSMC of the whole-run RMSE per joint, percent.
    pub rmse_change_percent: [f64; 2],
    pub rmse_settled_change_percent: [f64; 2],
}

#[derive(Debug, Clone, Serialize)]
pub struct StudyReport {
    pub robot: String,
    pub preset: String,
    pub rate_hz: u32,
    pub duration_s: f64,
    pub substeps: u32,
    pub settle_s: f64,
    pub runs: Vec<RunSummary>,
    pub comparison: Vec<Comparison>,
}

/// The three shipped cases, or the user's one scenario, with the options applied and checked
/// against the robot.
pub fn scenarios(robot: &Robot, options: &StudyOptions) -> anyhow::Result<Vec<Scenario>> {
    let mut out = Vec::new();
    let given: Vec<Scenario> = match &options.scenario {
        Some(s) => vec![s.clone()],
        None => (1..=3).map(|case| Scenario::shipped(&format!("case{case}"))).collect::<Result<_, _>>()?,
    };
    for mut scenario in given {
        scenario.controller.preset = options.preset.clone();
        if let Some(rate) = options.rate_hz {
            scenario.rate_hz = rate;
        }
        if let Some(duration) = options.duration_s {
            scenario.duration_s = duration;
            scenario.settle_s = scenario.settle_s.min(duration / 2.0);
        }
        tightloop::config::Validate::validate(&scenario).context("--rate and --duration make an invalid scenario")?;
        scenario.check_workspace(robot)?;
        out.push(scenario);
    }
    // Every run of the study (3 cases, 2 laws) is kept until its figures are drawn.
    let longest = out.iter().map(Scenario::cycles).max().unwrap_or(0);
    lockstep::check_memory(longest, 3 * LawKind::ALL.len() as u64)?;
    Ok(out)
}

/// Runs every (case, law) pair on up to `available_parallelism` threads.
pub fn run_all(robot: &Robot, scenarios: &[Scenario], preset: &Preset) -> anyhow::Result<Vec<RunRecord>> {
    let jobs: Vec<(usize, LawKind)> =
        (0..scenarios.len()).flat_map(|i| LawKind::ALL.into_iter().map(move |law| (i, law))).collect();
    parallel::map(&jobs, |&(i, law)| lockstep::run(robot, &scenarios[i], law, preset)).into_iter().collect()
}

fn change_percent(baseline: [f64; 2], proposed: [f64; 2]) -> [f64; 2] {
    [0, 1].map(|j| 100.0 * (proposed[j] - baseline[j]) / baseline[j])
}

/// Writes one run's trace: time, q, q̇, q_a, e, ė, τ, s, m̂0, F per cycle (floats in their
/// shortest exact form, so that `replay` reads back the very bits).
pub fn write_trace(path: &Path, run: &RunRecord) -> anyhow::Result<()> {
    let mut w = TraceWriter::create(path)?;
    for c in &run.cycles {
        w.push(c, true)?;
    }
    w.finish()
}

fn law_color(law: LawKind) -> plots::RGBColor {
    match law {
        LawKind::Nftsmc => plots::RED,
        LawKind::Anftsmc => plots::BLUE,
    }
}

/// Figures like the paper's Figs. 3-14: per case torques, position errors, velocity errors
/// and the total uncertainty F, both laws overlaid, one panel per joint.
pub fn write_figures(dir: &Path, case: u8, runs: &[&RunRecord]) -> anyhow::Result<Vec<PathBuf>> {
    type Pick = fn(&lockstep::CycleRecord) -> nalgebra::Vector2<f64>;
    let figures: [(&str, &str, &str, Pick); 4] = [
        ("torque", "control torque", "tau (N m)", |c| c.tau),
        ("position_error", "position tracking error", "e (rad)", |c| c.e()),
        ("velocity_error", "velocity tracking error", "de (rad/s)", |c| c.de()),
        ("uncertainty", "total uncertainty F", "F (N m)", |c| c.uncertainty),
    ];
    let mut written = Vec::new();
    for (file, what, unit, pick) in figures {
        let panels: Vec<Panel> = (0..2)
            .map(|j| Panel {
                y_label: format!("joint {}: {unit}", j + 1),
                series: runs
                    .iter()
                    .map(|r| Series {
                        label: r.law.name().to_uppercase(),
                        color: law_color(r.law),
                        points: r.cycles.iter().map(|c| (c.t, pick(c)[j])).collect(),
                    })
                    .collect(),
            })
            .collect();
        let path = dir.join(format!("case{case}_{file}.png"));
        plots::time_panels(&path, &format!("Case {case}: {what}"), "t (s)", &panels)?;
        written.push(path);
    }
    Ok(written)
}

/// The Table 2 style text table.
pub fn table(report: &StudyReport) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "preset `{}`, {} Hz, {} s per run, settled after {} s; RMSE in rad",
        report.preset, report.rate_hz, report.duration_s, report.settle_s
    );
    let _ = writeln!(
        out,
        "{:<5} {:<5} {:>11} {:>11} {:>8}   {:>11} {:>11} {:>8}   {:>7} {:>7}",
        "case", "joint", "NFTSMC", "ANFTSMC", "change", "NFTSMC set", "ANFTSMC set", "change", "clampN", "clampA"
    );
    for cmp in &report.comparison {
        let find = |law| report.runs.iter().find(|r| r.case == cmp.case && r.law == law);
        let (Some(n), Some(a)) = (find(LawKind::Nftsmc), find(LawKind::Anftsmc)) else { continue };
        for j in 0..2 {
            let _ = writeln!(
                out,
                "{:<5} {:<5} {:>11.3e} {:>11.3e} {:>+7.1}%   {:>11.3e} {:>11.3e} {:>+7.1}%   {:>7} {:>7}",
                cmp.case,
                j + 1,
                n.indices.rmse[j],
                a.indices.rmse[j],
                cmp.rmse_change_percent[j],
                n.indices.rmse_settled[j],
                a.indices.rmse_settled[j],
                cmp.rmse_settled_change_percent[j],
                n.indices.clamped_cycles,
                a.indices.clamped_cycles,
            );
        }
    }
    for r in report.runs.iter().filter(|r| r.diverged) {
        let _ = writeln!(
            out,
            "case {} {}: DIVERGED ({})",
            r.case,
            r.law,
            r.diverged_reason.as_deref().unwrap_or("no reason recorded")
        );
    }
    out
}

/// The whole study: runs, writes DIR/study.json, traces and figures, returns the report.
pub fn study(robot: &Robot, options: &StudyOptions, out: &Path) -> anyhow::Result<StudyReport> {
    let scenarios = scenarios(robot, options)?;
    let preset = Preset::load(&options.preset, scenarios[0].rate_hz)?;
    fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let records = run_all(robot, &scenarios, &preset)?;
    let mut runs = Vec::new();
    for r in &records {
        let trace = format!("case{}_{}.csv", r.scenario.case, r.law);
        write_trace(&out.join(&trace), r)?;
        runs.push(RunSummary {
            steps: crate::steps::windows(&r.scenario, &r.cycles),
            case: r.scenario.case,
            law: r.law,
            indices: Indices::of(&r.cycles, r.scenario.settle_s, r.scenario.period_s()),
            diverged: r.diverged.is_some(),
            diverged_reason: r.diverged.clone(),
            trace,
            floors_binding: (r.law == LawKind::Anftsmc)
                .then(|| crate::floors::FloorsBinding::of(&preset.anftsmc, &r.cycles, r.scenario.settle_s)),
        });
    }
    let mut comparison = Vec::new();
    for s in &scenarios {
        let find = |law| runs.iter().find(|r| r.case == s.case && r.law == law);
        if let (Some(n), Some(a)) = (find(LawKind::Nftsmc), find(LawKind::Anftsmc)) {
            comparison.push(Comparison {
                case: s.case,
                rmse_change_percent: change_percent(n.indices.rmse, a.indices.rmse),
                rmse_settled_change_percent: change_percent(n.indices.rmse_settled, a.indices.rmse_settled),
            });
        }
        if options.plots {
            let pair: Vec<&RunRecord> = records.iter().filter(|r| r.scenario.case == s.case).collect();
            write_figures(out, s.case, &pair)?;
        }
    }
    let first = &scenarios[0];
    let report = StudyReport {
        robot: robot.params().name.clone(),
        preset: preset.name.clone(),
        rate_hz: first.rate_hz,
        duration_s: first.duration_s,
        substeps: first.substeps,
        settle_s: first.settle_s,
        runs,
        comparison,
    };
    let json = serde_json::to_string_pretty(&report)?;
    fs::write(out.join("study.json"), json + "\n").with_context(|| format!("writing {}/study.json", out.display()))?;
    Ok(report)
}
