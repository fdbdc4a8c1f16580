//! `tightloop study --robust`: a preset on conditions it was not tuned on, and how much each
//! law degrades. The conditions: the controller's model with masses and inertias off by
//! ±20 % (the plant keeps the true robot), the control rate halved (the same gains), and
//! case 3 with its disturbance doubled.

use std::fmt::Write as _;

use controller::Preset;
use serde::Serialize;
use tightloop::{LawKind, Robot, Scenario};

use crate::{lockstep, parallel};
use tightloop_record::indices::Indices;

/// A condition the gains meet in the field but were not tuned on.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Condition {
    /// The tuning conditions: the reference for the degradation.
    Nominal,
    /// The nominal model's masses and rotational inertias times this factor.
    ModelInertia(f64),
    /// The control rate halved, gains unchanged. May fall below the service's 1 kHz floor:
    /// this is a simulation of what the gains would do, not a supported rate.
    RateHalved,
    /// Case 3 only, its disturbance amplitude times this factor.
    Case3Disturbance(f64),
}

impl Condition {
    pub const CHECKS: [Condition; 5] = [
        Condition::Nominal,
        Condition::ModelInertia(1.2),
        Condition::ModelInertia(0.8),
        Condition::RateHalved,
        Condition::Case3Disturbance(2.0),
    ];

    pub fn label(self) -> String {
        match self {
            Condition::Nominal => "nominal".to_owned(),
            Condition::ModelInertia(f) => format!("model inertia {:+.0} %", (f - 1.0) * 100.0),
            Condition::RateHalved => "rate halved".to_owned(),
            Condition::Case3Disturbance(f) => format!("case 3 disturbance x{f}"),
        }
    }

    /// The scenarios of this condition, from the study's.
    fn scenarios(self, nominal: &[Scenario]) -> Vec<Scenario> {
        match self {
            Condition::Nominal | Condition::ModelInertia(_) => nominal.to_vec(),
            Condition::RateHalved => {
                nominal.iter().map(|s| Scenario { rate_hz: (s.rate_hz / 2).max(1), ..s.clone() }).collect()
            }
            Condition::Case3Disturbance(f) => nominal
                .iter()
                .filter(|s| s.case == 3)
                .map(|s| {
                    let mut u = s.uncertainty();
                    u.disturbance.amplitude *= f;
                    Scenario { uncertainty: Some(u), schedule: Vec::new(), ..s.clone() }
                })
                .collect(),
        }
    }

    /// The controller's nominal model under this condition.
    fn model(self, robot: &Robot) -> anyhow::Result<Robot> {
        match self {
            Condition::ModelInertia(f) => {
                let mut params = robot.params().clone();
                let i = &mut params.inertia;
                (i.m1, i.m2, i.j1, i.j2, i.jr) = (i.m1 * f, i.m2 * f, i.j1 * f, i.j2 * f, i.jr * f);
                Ok(Robot::new(params)?)
            }
            _ => Ok(robot.clone()),
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct RobustCase {
    pub case: u8,
    pub rate_hz: u32,
    pub rmse_settled: [f64; 2],
    pub clamped_cycles: u64,
    pub cycles: u64,
    pub diverged: bool,
}

#[derive(Debug, Clone, Serialize)]
pub struct RobustRow {
    pub condition: Condition,
    pub label: String,
    pub law: LawKind,
    pub cases: Vec<RobustCase>,
    /// Settled RMSE averaged over the cases and both joints, rad.
    pub mean_rmse_settled: f64,
    /// mean_rmse_settled over the nominal condition's on the same cases: the degradation.
    pub ratio_to_nominal: f64,
    pub diverged: bool,
}

#[derive(Debug, Clone, Serialize)]
pub struct RobustReport {
    pub preset: String,
    pub rate_hz: u32,
    pub rows: Vec<RobustRow>,
}

/// Runs every condition for both laws with one preset.
pub fn check(robot: &Robot, nominal: &[Scenario], preset: &Preset) -> anyhow::Result<RobustReport> {
    let mut jobs = Vec::new();
    for condition in Condition::CHECKS {
        let model = condition.model(robot)?;
        for law in LawKind::ALL {
            for scenario in condition.scenarios(nominal) {
                jobs.push((condition, law, model.clone(), scenario));
            }
        }
    }
    let records = parallel::map(&jobs, |(_, law, model, scenario)| {
        lockstep::run_with_model(robot, model, scenario, *law, preset)
    });
    let mut rows: Vec<RobustRow> = Vec::new();
    for ((condition, law, _, scenario), record) in jobs.iter().zip(records) {
        let record = record?;
        let indices = Indices::of(&record.cycles, scenario.settle_s, scenario.period_s());
        let case = RobustCase {
            case: scenario.case,
            rate_hz: scenario.rate_hz,
            rmse_settled: indices.rmse_settled,
            clamped_cycles: indices.clamped_cycles,
            cycles: indices.cycles,
            diverged: record.diverged.is_some(),
        };
        match rows.iter_mut().find(|r| r.condition == *condition && r.law == *law) {
            Some(row) => row.cases.push(case),
            None => rows.push(RobustRow {
                condition: *condition,
                label: condition.label(),
                law: *law,
                cases: vec![case],
                mean_rmse_settled: f64::NAN,
                ratio_to_nominal: f64::NAN,
                diverged: false,
            }),
        }
    }
    let mean = |cases: &[&RobustCase]| {
        cases.iter().map(|c| 0.5 * (c.rmse_settled[0] + c.rmse_settled[1])).sum::<f64>() / cases.len().max(1) as f64
    };
    let nominal_rows: Vec<(LawKind, Vec<RobustCase>)> =
        rows.iter().filter(|r| r.condition == Condition::Nominal).map(|r| (r.law, r.cases.clone())).collect();
    for row in &mut rows {
        row.diverged = row.cases.iter().any(|c| c.diverged);
        row.mean_rmse_settled = mean(&row.cases.iter().collect::<Vec<_>>());
        let reference: Vec<&RobustCase> = nominal_rows
            .iter()
            .filter(|(law, _)| *law == row.law)
            .flat_map(|(_, cases)| cases.iter())
            .filter(|n| row.cases.iter().any(|c| c.case == n.case))
            .collect();
        row.ratio_to_nominal = row.mean_rmse_settled / mean(&reference);
    }
    Ok(RobustReport { preset: preset.name.clone(), rate_hz: nominal.first().map_or(0, |s| s.rate_hz), rows })
}

/// The text table: one line per condition, both laws side by side.
pub fn table(report: &RobustReport) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "robustness of preset `{}` at {} Hz: mean settled RMSE over cases and joints (rad), x nominal",
        report.preset, report.rate_hz
    );
    let _ = writeln!(out, "{:<28} {:>11} {:>8}   {:>11} {:>8}", "condition", "NFTSMC", "x nom", "ANFTSMC", "x nom");
    for condition in Condition::CHECKS {
        let find = |law| report.rows.iter().find(|r| r.condition == condition && r.law == law);
        let (Some(n), Some(a)) = (find(LawKind::Nftsmc), find(LawKind::Anftsmc)) else { continue };
        let value = |r: &RobustRow| format!("{:.3e}{}", r.mean_rmse_settled, if r.diverged { "!" } else { "" });
        let _ = writeln!(
            out,
            "{:<28} {:>11} {:>8.2}   {:>11} {:>8.2}",
            condition.label(),
            value(n),
            n.ratio_to_nominal,
            value(a),
            a.ratio_to_nominal,
        );
    }
    if report.rows.iter().any(|r| r.diverged) {
        let _ =
            writeln!(out, "! a run of this condition diverged and stopped early; its RMSE covers the cycles it ran");
    }
    out
}
