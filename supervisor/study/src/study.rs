//! `tightloop study`: the paper's section 5 on the default robot. Three cases times two
//! laws in lockstep, the Table 2 indices, one CSV trace per run and the figures; or one
//! scenario of the user's with its schedule, and each step's windows. A law of the user's own
//! ([`OwnLaw`]) joins the paper's on the same cases, run by its command.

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

/// A law of the study: one of the paper's, run in process, or the user's own, named as it
/// declared itself and run by its command.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
#[serde(untagged)]
pub enum StudyLaw {
    Paper(LawKind),
    Own(String),
}

impl StudyLaw {
    /// How tables and figures name it: the paper's in capitals, the user's as declared.
    pub fn label(&self) -> String {
        match self {
            Self::Paper(law) => law.name().to_uppercase(),
            Self::Own(name) => name.clone(),
        }
    }
}

/// A law of the user's own in the study: its command, and how one case is run with it (the
/// caller's: a supervised lockstep run, so that the study needs no processes of its own).
pub struct OwnLaw<'a> {
    pub cmd: String,
    /// Runs `scenario` with the law, its files in the folder given; the run's cycles.
    pub run: &'a dyn Fn(&Scenario, &Path) -> anyhow::Result<OwnRun>,
}

/// One case run with the user's law.
pub struct OwnRun {
    /// The law as it declared itself.
    pub law: String,
    pub cycles: Vec<tightloop_record::CycleRecord>,
    /// Why the run ended before its last cycle, if it did.
    pub diverged_reason: Option<String>,
    /// Cycles the law could not answer (its error, panic or non-finite torque: the plant held
    /// the torque before), and the first one in words.
    pub controller_faults: u64,
    pub first_fault: Option<String>,
}

#[derive(Debug, Clone, Serialize)]
pub struct RunSummary {
    pub case: u8,
    pub law: StudyLaw,
    /// The user's law's command; absent for the paper's (a law of the user's may declare a
    /// paper law's name: select on this field, not the name).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub controller_cmd: Option<String>,
    #[serde(flatten)]
    pub indices: Indices,
    pub diverged: bool,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub diverged_reason: Option<String>,
    /// The user's law only: its run's controller faults (cycles it did not compute a torque
    /// for), and the first in words.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub controller_faults: Option<u64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub first_fault: Option<String>,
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
    /// The user's law against NFTSMC, the same way, where the study ran one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub own_rmse_change_percent: Option<[f64; 2]>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub own_rmse_settled_change_percent: Option<[f64; 2]>,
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

fn law_color(law: &StudyLaw) -> plots::RGBColor {
    match law {
        StudyLaw::Paper(LawKind::Nftsmc) => plots::RED,
        StudyLaw::Paper(LawKind::Anftsmc) => plots::BLUE,
        StudyLaw::Own(_) => plots::GREEN,
    }
}

/// One law's run of a case, to draw.
pub struct Drawn<'a> {
    pub law: StudyLaw,
    pub cycles: &'a [lockstep::CycleRecord],
}

/// Figures like the paper's Figs. 3-14: per case torques, position errors, velocity errors
/// and the total uncertainty F, the laws overlaid, one panel per joint.
pub fn write_figures(dir: &Path, case: u8, runs: &[Drawn]) -> anyhow::Result<Vec<PathBuf>> {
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
                        label: r.law.label(),
                        color: law_color(&r.law),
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

/// The Table 2 style text table, then each run's effort (clamped share, chattering).
pub fn table(report: &StudyReport) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "preset `{}`, {} Hz, {} s per run, settled after {} s; RMSE in rad",
        report.preset, report.rate_hz, report.duration_s, report.settle_s
    );
    let own = report.runs.iter().find_map(|r| match &r.law {
        StudyLaw::Own(name) => Some(name.clone()),
        StudyLaw::Paper(_) => None,
    });
    let _ = write!(
        out,
        "{:<5} {:<5} {:>11} {:>11} {:>8}   {:>11} {:>11} {:>8}",
        "case", "joint", "NFTSMC", "ANFTSMC", "change", "NFTSMC set", "ANFTSMC set", "change"
    );
    if let Some(name) = &own {
        let short: String = name.chars().take(11).collect();
        let _ = write!(out, "   {short:>11} {:>8} {:>11} {:>8}", "change", "settled", "change");
    }
    let _ = writeln!(out);
    for cmp in &report.comparison {
        let find = |law: StudyLaw| report.runs.iter().find(|r| r.case == cmp.case && r.law == law);
        let (Some(n), Some(a)) = (find(StudyLaw::Paper(LawKind::Nftsmc)), find(StudyLaw::Paper(LawKind::Anftsmc)))
        else {
            continue;
        };
        let o = report.runs.iter().find(|r| r.case == cmp.case && matches!(r.law, StudyLaw::Own(_)));
        for j in 0..2 {
            let _ = write!(
                out,
                "{:<5} {:<5} {:>11.3e} {:>11.3e} {:>+7.1}%   {:>11.3e} {:>11.3e} {:>+7.1}%",
                cmp.case,
                j + 1,
                n.indices.rmse[j],
                a.indices.rmse[j],
                cmp.rmse_change_percent[j],
                n.indices.rmse_settled[j],
                a.indices.rmse_settled[j],
                cmp.rmse_settled_change_percent[j],
            );
            if let (Some(o), Some(whole), Some(settled)) =
                (o, cmp.own_rmse_change_percent, cmp.own_rmse_settled_change_percent)
            {
                let _ = write!(
                    out,
                    "   {:>11.3e} {:>+7.1}% {:>11.3e} {:>+7.1}%",
                    o.indices.rmse[j], whole[j], o.indices.rmse_settled[j], settled[j]
                );
            }
            let _ = writeln!(out);
        }
    }
    if own.is_some() {
        let _ = writeln!(out, "(the changes are against NFTSMC, the paper's baseline)");
    }
    let _ = writeln!(
        out,
        "\neffort: the share of cycles clamped, and chattering (total variation of tau per second, N m/s)"
    );
    let _ = writeln!(out, "{:<5} {:<24} {:>8} {:>12} {:>12}", "case", "law", "clamped", "chatter 1", "chatter 2");
    for r in &report.runs {
        let share = r.indices.clamped_cycles as f64 / r.indices.cycles.max(1) as f64;
        let label: String = r.law.label().chars().take(24).collect();
        let _ = writeln!(
            out,
            "{:<5} {:<24} {:>7.1}% {:>12.1} {:>12.1}",
            r.case,
            label,
            100.0 * share,
            r.indices.chattering[0],
            r.indices.chattering[1]
        );
    }
    for r in report.runs.iter().filter(|r| r.controller_faults.is_some_and(|n| n > 0)) {
        let _ = writeln!(
            out,
            "case {} {}: {} controller fault(s), the first: {}",
            r.case,
            r.law.label(),
            r.controller_faults.unwrap_or(0),
            r.first_fault.as_deref().unwrap_or("no words recorded")
        );
    }
    for r in report.runs.iter().filter(|r| r.diverged) {
        let _ = writeln!(
            out,
            "case {} {}: DIVERGED ({})",
            r.case,
            r.law.label(),
            r.diverged_reason.as_deref().unwrap_or("no reason recorded")
        );
    }
    out
}

/// The whole study: runs, writes DIR/study.json, traces and figures, returns the report.
/// With `own`, the user's law runs each case too, after the paper's (its runs are
/// supervised ones, each in DIR/caseN_own/).
pub fn study(robot: &Robot, options: &StudyOptions, own: Option<&OwnLaw>, out: &Path) -> anyhow::Result<StudyReport> {
    let scenarios = scenarios(robot, options)?;
    if own.is_some() {
        // And the user's law's runs beside them.
        let longest = scenarios.iter().map(Scenario::cycles).max().unwrap_or(0);
        lockstep::check_memory(longest, 3 * (LawKind::ALL.len() as u64 + 1))?;
    }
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
            law: StudyLaw::Paper(r.law),
            controller_cmd: None,
            indices: Indices::of(&r.cycles, r.scenario.settle_s, r.scenario.period_s()),
            diverged: r.diverged.is_some(),
            diverged_reason: r.diverged.clone(),
            controller_faults: None,
            first_fault: None,
            trace,
            floors_binding: (r.law == LawKind::Anftsmc)
                .then(|| crate::floors::FloorsBinding::of(&preset.anftsmc, &r.cycles, r.scenario.settle_s)),
        });
    }
    let mut own_runs = Vec::new();
    if let Some(own) = own {
        for s in &scenarios {
            let dir = format!("case{}_own", s.case);
            let run =
                (own.run)(s, &out.join(&dir)).with_context(|| format!("case {}, the law `{}`", s.case, own.cmd))?;
            runs.push(RunSummary {
                steps: crate::steps::windows(s, &run.cycles),
                case: s.case,
                law: StudyLaw::Own(run.law.clone()),
                controller_cmd: Some(own.cmd.clone()),
                indices: Indices::of(&run.cycles, s.settle_s, s.period_s()),
                diverged: run.diverged_reason.is_some(),
                diverged_reason: run.diverged_reason.clone(),
                controller_faults: Some(run.controller_faults),
                first_fault: run.first_fault.clone(),
                trace: format!("{dir}/trace.csv"),
                floors_binding: None,
            });
            own_runs.push((s.case, run));
        }
    }
    let mut comparison = Vec::new();
    for s in &scenarios {
        let find = |law: LawKind| runs.iter().find(|r| r.case == s.case && r.law == StudyLaw::Paper(law));
        let own_run = runs.iter().find(|r| r.case == s.case && matches!(r.law, StudyLaw::Own(_)));
        if let (Some(n), Some(a)) = (find(LawKind::Nftsmc), find(LawKind::Anftsmc)) {
            comparison.push(Comparison {
                case: s.case,
                rmse_change_percent: change_percent(n.indices.rmse, a.indices.rmse),
                rmse_settled_change_percent: change_percent(n.indices.rmse_settled, a.indices.rmse_settled),
                own_rmse_change_percent: own_run.map(|o| change_percent(n.indices.rmse, o.indices.rmse)),
                own_rmse_settled_change_percent: own_run
                    .map(|o| change_percent(n.indices.rmse_settled, o.indices.rmse_settled)),
            });
        }
        if options.plots {
            let mut drawn: Vec<Drawn> = records
                .iter()
                .filter(|r| r.scenario.case == s.case)
                .map(|r| Drawn { law: StudyLaw::Paper(r.law), cycles: &r.cycles })
                .collect();
            drawn.extend(
                own_runs
                    .iter()
                    .filter(|(case, _)| *case == s.case)
                    .map(|(_, run)| Drawn { law: StudyLaw::Own(run.law.clone()), cycles: &run.cycles }),
            );
            write_figures(out, s.case, &drawn)?;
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
