//! `tightloop tune`: the paper's future work, "choose the optimal control parameters by
//! optimization algorithms". A particle swarm (argmin's) searches one law's gains in bounded,
//! log-scaled ranges around a start preset (Table 1 by default); every candidate is judged by
//! lockstep simulations of the shipped cases at the tuning rate, run on every core.
//!
//! Objective, in rad (smaller is better), averaged over the cases:
//!   J = mean settled RMSE over both joints
//!     + clamp_weight · fraction of cycles the torque clamp bound
//!     + chattering_weight · chattering index (total variation of τ per second, both joints' mean)
//! A candidate whose run diverged is rejected: J = REJECTED.

use std::fmt::Write as _;
use std::fs;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::Instant;

use anyhow::Context;
use argmin::core::{CostFunction, Executor};
use argmin::solver::particleswarm::{Particle, ParticleSwarm};
use argmin_math::ArgminRandom;
use controller::preset::{Provenance, ShippedFigure};
use controller::Preset;
use indicatif::{ProgressBar, ProgressStyle};
use rand::rngs::StdRng;
use rand::SeedableRng;
use serde::Serialize;
use tightloop::{LawKind, Robot, Scenario};

use crate::study::{self, StudyOptions};
use crate::{lockstep, parallel};
use figures::{self as plots, Panel, Series};
use tightloop_record::indices::Indices;

/// The objective of a candidate whose run diverged, rad: far above any tracking error.
pub const REJECTED: f64 = 1.0e3;

/// How far a log-scaled gain may move from its start value, as a factor either way
/// (the default of `--span`).
pub const LOG_SPAN: f64 = 1000.0;

/// A best gain within this fraction of its box's width from an edge is reported as on the bound.
pub const ON_BOUND: f64 = 0.01;

/// The surface exponents r = a/b the search may choose from: a, b odd, 1 < a/b < 2, sorted.
pub const SURFACE_RATIOS: [(u32, u32); 7] = [(11, 9), (9, 7), (7, 5), (13, 9), (11, 7), (5, 3), (9, 5)];

/// φ - a/b, the margin of φ over r (φ > a/b is the surface's validity rule).
const PHI_MARGIN: (f64, f64) = (0.02, 2.0);

/// How a gain is searched.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Scale {
    /// ln(value), within the span (a factor either way) of the start.
    Log,
    /// ln(value) within fixed bounds.
    LogBounded(f64, f64),
    /// The value itself within fixed bounds.
    Linear(f64, f64),
    /// An index into SURFACE_RATIOS.
    SurfaceRatio,
}

/// One searched coordinate.
#[derive(Debug, Clone, Serialize)]
pub struct Dimension {
    pub name: &'static str,
    pub scale: Scale,
    /// Bounds in the search coordinate (ln of the value for the log scales).
    pub lower: f64,
    pub upper: f64,
}

/// The searched gains of one law, in the order of their coordinates.
fn gain_names(law: LawKind) -> &'static [&'static str] {
    const SURFACE: [&str; 6] = ["ratio_a_b", "phi_margin", "alpha1", "alpha2", "beta1", "beta2"];
    match law {
        LawKind::Nftsmc => {
            const N: [&str; 9] =
                ["m0", "xi", "rho", SURFACE[0], SURFACE[1], SURFACE[2], SURFACE[3], SURFACE[4], SURFACE[5]];
            &N
        }
        LawKind::Anftsmc => {
            const A: [&str; 14] = [
                "kp", "kd", "lambda1", "lambda2", "delta1", "delta2", "c", "rho", SURFACE[0], SURFACE[1], SURFACE[2],
                SURFACE[3], SURFACE[4], SURFACE[5],
            ];
            &A
        }
    }
}

/// The box the search may move in.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SearchBox {
    /// Every log-scaled gain a factor `span` either way of the start (what the shipped presets
    /// were found in). It contains the adaptation's off-switches: λ1 or λ2 at 1, δ above every
    /// error, c near 0.
    #[default]
    Span,
    /// One that keeps eq. 14-17's adaptation on: λ1 < 1 < λ2, the δ floors below this robot's
    /// errors, c bounded away from 0, and the fixed switching gain capped at `switching_cap`
    /// rad/s²: k̂d for ANFTSMC (K̂d = k̂d max(|ė|, δ2)^(λ2-1) is below k̂d wherever |ė| < 1),
    /// and m0 + ξ for NFTSMC (each at half), so that what more a condition needs must come
    /// from m̂0 (eq. 17), which NFTSMC does not have.
    Adaptive { switching_cap: f64 },
}

/// The default cap on the fixed switching gain in the adaptive box, rad/s² (the gain
/// multiplies sat(s) inside the law's acceleration, which M turns into torque).
pub const SWITCHING_CAP: f64 = 20.0;

/// The caps `--switching-cap` accepts: above the gains' lower bound of 1e-3 (twice, for
/// m0 and ξ), and at most 10^4.
pub const SWITCHING_CAP_RANGE: (f64, f64) = (0.01, 1e4);

impl SearchBox {
    pub fn adaptive() -> Self {
        Self::Adaptive { switching_cap: SWITCHING_CAP }
    }
}

/// The adaptive box's bounds, where they replace the span's.
fn adaptive_scale(name: &str, switching_cap: f64) -> Option<Scale> {
    Some(match name {
        "lambda1" => Scale::Linear(0.3, 0.95),
        "lambda2" => Scale::Linear(1.05, 2.0),
        // This robot's settled errors go down to about 5e-6 rad and 5e-5 rad/s: the floors
        // stay below them, so that eqs. 15 and 16 keep their power laws.
        "delta1" => Scale::LogBounded(1e-8, 1e-6),
        "delta2" => Scale::LogBounded(1e-7, 1e-5),
        "c" => Scale::LogBounded(1e-1, 1e5),
        "kd" => Scale::LogBounded(1e-3, switching_cap),
        "m0" | "xi" => Scale::LogBounded(1e-3, switching_cap / 2.0),
        _ => return None,
    })
}

fn scale_of(name: &str) -> Scale {
    match name {
        // Remark 2: a large gain for small errors (λ1 < 1), for large error rates (λ2 > 1).
        "lambda1" => Scale::Linear(0.3, 1.0),
        "lambda2" => Scale::Linear(1.0, 2.0),
        "ratio_a_b" => Scale::SurfaceRatio,
        "phi_margin" => Scale::LogBounded(PHI_MARGIN.0, PHI_MARGIN.1),
        _ => Scale::Log,
    }
}

fn ratio_index(a: u32, b: u32) -> usize {
    let r = f64::from(a) / f64::from(b);
    let distance = |&(x, y): &(u32, u32)| (f64::from(x) / f64::from(y) - r).abs();
    (0..SURFACE_RATIOS.len())
        .min_by(|&i, &j| distance(&SURFACE_RATIOS[i]).total_cmp(&distance(&SURFACE_RATIOS[j])))
        .unwrap_or(0)
}

/// The gains of `law` in `preset`, in natural units, in the order of `gain_names`.
pub fn gains_of(law: LawKind, preset: &Preset) -> Vec<f64> {
    let surface = |s: &controller::surface::Surface| {
        [ratio_index(s.a, s.b) as f64, s.phi - s.r(), s.alpha[0], s.alpha[1], s.beta[0], s.beta[1]]
    };
    match law {
        LawKind::Nftsmc => {
            let g = &preset.nftsmc;
            [g.m0, g.xi, g.rho].into_iter().chain(surface(&g.surface)).collect()
        }
        LawKind::Anftsmc => {
            let g = &preset.anftsmc;
            [g.kp, g.kd, g.lambda1, g.lambda2, g.delta1, g.delta2, g.c, g.rho]
                .into_iter()
                .chain(surface(&g.surface))
                .collect()
        }
    }
}

/// `base` with the gains of `law` replaced by `values` (natural units, `gains_of` order).
pub fn with_gains(law: LawKind, base: &Preset, values: &[f64]) -> Preset {
    let set_surface = |s: &mut controller::surface::Surface, v: &[f64]| {
        let (a, b) = SURFACE_RATIOS[(v[0] as usize).min(SURFACE_RATIOS.len() - 1)];
        s.a = a;
        s.b = b;
        s.phi = s.r() + v[1];
        s.alpha = [v[2], v[3]];
        s.beta = [v[4], v[5]];
    };
    let mut p = base.clone();
    match law {
        LawKind::Nftsmc => {
            let g = &mut p.nftsmc;
            (g.m0, g.xi, g.rho) = (values[0], values[1], values[2]);
            set_surface(&mut g.surface, &values[3..9]);
        }
        LawKind::Anftsmc => {
            let g = &mut p.anftsmc;
            (g.kp, g.kd, g.lambda1, g.lambda2) = (values[0], values[1], values[2], values[3]);
            (g.delta1, g.delta2, g.c, g.rho) = (values[4], values[5], values[6], values[7]);
            set_surface(&mut g.surface, &values[8..14]);
        }
    }
    p
}

/// The search box of one law around a start preset, and the maps between gains and coordinates.
#[derive(Debug, Clone, Serialize)]
pub struct SearchSpace {
    pub law: LawKind,
    pub dimensions: Vec<Dimension>,
}

impl SearchSpace {
    /// The box around `start`; log-scaled gains may move a factor `span` either way.
    pub fn around(law: LawKind, start: &Preset, span: f64) -> Self {
        Self::boxed(law, start, span, SearchBox::Span)
    }

    /// The box `search_box` around `start`.
    pub fn boxed(law: LawKind, start: &Preset, span: f64, search_box: SearchBox) -> Self {
        let dimensions = gain_names(law)
            .iter()
            .zip(gains_of(law, start))
            .map(|(&name, value)| {
                let scale = match search_box {
                    SearchBox::Adaptive { switching_cap } => {
                        adaptive_scale(name, switching_cap).unwrap_or_else(|| scale_of(name))
                    }
                    SearchBox::Span => scale_of(name),
                };
                let (lower, upper) = match scale {
                    Scale::Log => {
                        let centre = value.max(1e-9).ln();
                        (centre - span.ln(), centre + span.ln())
                    }
                    Scale::LogBounded(lo, hi) => (lo.ln(), hi.ln()),
                    Scale::Linear(lo, hi) => (lo, hi),
                    // The upper end is open: floor(x) indexes the list.
                    Scale::SurfaceRatio => (0.0, SURFACE_RATIOS.len() as f64 - 1e-9),
                };
                Dimension { name, scale, lower, upper }
            })
            .collect();
        Self { law, dimensions }
    }

    /// The names of the gains of `gains` (natural units) that sit within ON_BOUND of an edge
    /// of the box, with the edge: a best on a bound says the box, not the law, may have set it.
    pub fn on_bound(&self, gains: &[f64]) -> Vec<String> {
        let x = self.encode(gains);
        self.dimensions
            .iter()
            .zip(x)
            .filter(|(d, _)| d.scale != Scale::SurfaceRatio)
            .filter_map(|(d, x)| {
                let margin = ON_BOUND * (d.upper - d.lower);
                if x <= d.lower + margin {
                    Some(format!("{} (lower)", d.name))
                } else if x >= d.upper - margin {
                    Some(format!("{} (upper)", d.name))
                } else {
                    None
                }
            })
            .collect()
    }

    pub fn bounds(&self) -> (Vec<f64>, Vec<f64>) {
        (self.dimensions.iter().map(|d| d.lower).collect(), self.dimensions.iter().map(|d| d.upper).collect())
    }

    /// Natural gains to coordinates, clamped into the box.
    pub fn encode(&self, gains: &[f64]) -> Vec<f64> {
        self.dimensions
            .iter()
            .zip(gains)
            .map(|(d, &v)| {
                let x = match d.scale {
                    Scale::Log | Scale::LogBounded(..) => v.max(1e-12).ln(),
                    Scale::Linear(..) => v,
                    Scale::SurfaceRatio => v + 0.5,
                };
                x.clamp(d.lower, d.upper)
            })
            .collect()
    }

    /// Coordinates to natural gains.
    pub fn decode(&self, x: &[f64]) -> Vec<f64> {
        self.dimensions
            .iter()
            .zip(x)
            .map(|(d, &x)| {
                let x = x.clamp(d.lower, d.upper);
                match d.scale {
                    Scale::Log | Scale::LogBounded(..) => x.exp(),
                    Scale::Linear(..) => x,
                    Scale::SurfaceRatio => x.floor(),
                }
            })
            .collect()
    }
}

/// Penalty weights of the objective.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Weights {
    /// rad per unit fraction of clamped cycles: 0.1 makes 1 % of cycles cost 1 mrad.
    pub clamp: f64,
    /// rad per N m/s of chattering index: 1e-7 makes 10^4 N m/s cost 1 mrad.
    pub chattering: f64,
}

impl Default for Weights {
    fn default() -> Self {
        Self { clamp: 0.1, chattering: 1e-7 }
    }
}

/// One case of one candidate.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CaseScore {
    pub case: u8,
    pub rmse_settled: [f64; 2],
    pub clamped_fraction: f64,
    /// Mean of both joints' chattering index, N m/s.
    pub chattering: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub diverged: Option<String>,
}

impl CaseScore {
    pub fn of(record: &lockstep::RunRecord) -> Self {
        let scenario = &record.scenario;
        let indices = Indices::of(&record.cycles, scenario.settle_s, scenario.period_s());
        Self {
            case: scenario.case,
            rmse_settled: indices.rmse_settled,
            clamped_fraction: indices.clamped_cycles as f64 / scenario.cycles().max(1) as f64,
            chattering: 0.5 * (indices.chattering[0] + indices.chattering[1]),
            diverged: record.diverged.clone(),
        }
    }

    /// This case's share of the objective (before averaging over the cases).
    pub fn objective(&self, w: &Weights) -> f64 {
        let rmse = 0.5 * (self.rmse_settled[0] + self.rmse_settled[1]);
        if self.diverged.is_some() || !rmse.is_finite() {
            return REJECTED;
        }
        rmse + w.clamp * self.clamped_fraction + w.chattering * self.chattering
    }
}

/// The objective's other form: the settled RMSE alone, with clamping and chattering as
/// constraints instead of penalties.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Constraints {
    /// The largest fraction of cycles the torque clamp may bind.
    pub max_clamped: f64,
    /// The largest chattering index, N m/s.
    pub max_chattering: f64,
}

/// A candidate that breaks a constraint scores this much above its RMSE, rad: worse than any
/// candidate that keeps them, better than a diverged one, and still ordered by its RMSE.
pub const CONSTRAINT_BROKEN: f64 = 1.0;

impl CaseScore {
    /// This case's share of the constrained objective.
    pub fn constrained(&self, c: &Constraints) -> f64 {
        let rmse = 0.5 * (self.rmse_settled[0] + self.rmse_settled[1]);
        if self.diverged.is_some() || !rmse.is_finite() {
            return REJECTED;
        }
        let broken = self.clamped_fraction > c.max_clamped || self.chattering > c.max_chattering;
        rmse + if broken { CONSTRAINT_BROKEN } else { 0.0 }
    }
}

/// J over the cases: penalised (`constraints` None) or the RMSE under constraints; REJECTED
/// if any case diverged.
pub fn objective_of(cases: &[CaseScore], w: &Weights, constraints: Option<&Constraints>) -> f64 {
    match constraints {
        None => objective(cases, w),
        Some(c) => mean_unless_rejected(cases.iter().map(|s| s.constrained(c)).collect()),
    }
}

fn mean_unless_rejected(per_case: Vec<f64>) -> f64 {
    if per_case.is_empty() || per_case.contains(&REJECTED) {
        return REJECTED;
    }
    per_case.iter().sum::<f64>() / per_case.len() as f64
}

/// J over the cases; REJECTED if any case diverged.
pub fn objective(cases: &[CaseScore], w: &Weights) -> f64 {
    mean_unless_rejected(cases.iter().map(|c| c.objective(w)).collect())
}

/// One evaluated candidate.
#[derive(Debug, Clone, Serialize)]
pub struct Evaluation {
    pub index: usize,
    /// 0 is the initial swarm (the start preset is its first particle).
    pub generation: usize,
    pub gains: Vec<f64>,
    pub cases: Vec<CaseScore>,
    pub objective: f64,
}

impl Evaluation {
    pub fn rejected(&self) -> bool {
        self.objective >= REJECTED
    }
}

/// What the command line sets.
#[derive(Debug, Clone)]
pub struct TuneOptions {
    pub laws: Vec<LawKind>,
    pub cases: Vec<u8>,
    /// One scenario, schedule and all, instead of the shipped cases (`cases` is then its).
    pub scenario: Option<Scenario>,
    pub rate_hz: u32,
    pub budget: usize,
    pub seed: u64,
    pub particles: usize,
    pub start: String,
    pub name: Option<String>,
    pub duration_s: Option<f64>,
    /// RK4 steps per control period in the searched simulations; None keeps the scenarios'.
    pub substeps: Option<u32>,
    /// The factor either way a log-scaled gain may move from the start.
    pub span: f64,
    /// Stop each law's search before a generation once it has used this many CPU seconds
    /// (all threads together). CPU time, not wall-clock, so that two laws searched on a
    /// shared machine get the same compute whatever else ran beside them.
    pub cpu_budget_s: Option<f64>,
    pub weights: Weights,
    /// The RMSE alone under these constraints, instead of the penalised objective.
    pub constraints: Option<Constraints>,
    pub search_box: SearchBox,
    pub progress: bool,
}

impl TuneOptions {
    /// Checks what the scenarios do not: refused before any simulation runs.
    pub fn validate(&self) -> anyhow::Result<()> {
        anyhow::ensure!(self.budget >= 2, "--budget must be at least 2 evaluations, got {}", self.budget);
        anyhow::ensure!(self.particles >= 2, "--particles must be at least 2, got {}", self.particles);
        anyhow::ensure!(!self.cases.is_empty(), "--cases must name at least one case");
        anyhow::ensure!(self.span.is_finite() && self.span > 1.0, "--span must be a factor above 1, got {}", self.span);
        if let Some(w) = self.cpu_budget_s {
            anyhow::ensure!(w.is_finite() && w > 0.0, "--cpu-budget must be a positive number of seconds, got {w}");
            // The record's --budget then reproduces the search, which needs one law per run.
            anyhow::ensure!(self.laws.len() == 1, "--cpu-budget tunes one law per run: use --law nftsmc or anftsmc");
        }
        if let Some(n) = self.substeps {
            anyhow::ensure!((1..=1000).contains(&n), "--substeps must be between 1 and 1000, got {n}");
        }
        if let Some(c) = self.constraints {
            anyhow::ensure!(
                (0.0..=1.0).contains(&c.max_clamped),
                "--max-clamped must be a fraction from 0 to 1, got {}",
                c.max_clamped
            );
            anyhow::ensure!(
                c.max_chattering.is_finite() && c.max_chattering > 0.0,
                "--max-chattering must be a positive number of N m/s, got {}",
                c.max_chattering
            );
        }
        if let SearchBox::Adaptive { switching_cap } = self.search_box {
            let (lo, hi) = SWITCHING_CAP_RANGE;
            anyhow::ensure!(
                (lo..=hi).contains(&switching_cap),
                "--switching-cap must be from {lo} to {hi} rad/s², got {switching_cap}"
            );
        }
        for &c in &self.cases {
            anyhow::ensure!((1..=3).contains(&c), "--cases: case {c} does not exist; the cases are 1, 2, 3");
        }
        for (name, w) in [("--clamp-weight", self.weights.clamp), ("--chattering-weight", self.weights.chattering)] {
            anyhow::ensure!(w.is_finite() && w >= 0.0, "{name} must be zero or positive, got {w}");
        }
        Ok(())
    }

    /// The swarm size and the number of generations after the initial one, within the budget.
    pub fn swarm(&self) -> (usize, u64) {
        let particles = self.particles.min(self.budget);
        (particles, (self.budget / particles).saturating_sub(1) as u64)
    }

    fn preset_name(&self) -> String {
        self.name.clone().unwrap_or_else(|| match self.rate_hz {
            r if r % 1000 == 0 => format!("tuned-{}khz", r / 1000),
            r => format!("tuned-{r}hz"),
        })
    }

    /// The command line that reproduces this search.
    pub fn command(&self) -> String {
        let laws = if self.laws.len() == 2 { "both".to_owned() } else { self.laws[0].to_string() };
        // A scenario of the user's is kept beside the record as scenario.toml.
        let objective = match &self.scenario {
            Some(_) => "--scenario scenario.toml".to_owned(),
            None => format!("--cases {}", self.cases.iter().map(u8::to_string).collect::<Vec<_>>().join(",")),
        };
        let mut cmd = format!(
            "tightloop tune --law {laws} {objective} --rate {} --budget {} --seed {} --particles {} --start {}",
            self.rate_hz, self.budget, self.seed, self.particles, self.start
        );
        if let Some(d) = self.duration_s {
            let _ = write!(cmd, " --duration {d}");
        }
        if let Some(n) = self.substeps {
            let _ = write!(cmd, " --substeps {n}");
        }
        if self.span != LOG_SPAN {
            let _ = write!(cmd, " --span {}", self.span);
        }
        match self.search_box {
            SearchBox::Span => {}
            SearchBox::Adaptive { switching_cap } if switching_cap == SWITCHING_CAP => {
                let _ = write!(cmd, " --box adaptive");
            }
            SearchBox::Adaptive { switching_cap } => {
                let _ = write!(cmd, " --box adaptive --switching-cap {switching_cap}");
            }
        }
        if let Some(c) = self.constraints {
            let _ =
                write!(cmd, " --objective rmse --max-clamped {} --max-chattering {}", c.max_clamped, c.max_chattering);
        }
        let w = self.weights;
        if w != Weights::default() {
            let _ = write!(cmd, " --clamp-weight {} --chattering-weight {}", w.clamp, w.chattering);
        }
        cmd
    }
}

/// The cost function argmin sees: each bulk call is one generation of the swarm.
struct Candidates<'a> {
    robot: &'a Robot,
    scenarios: &'a [Scenario],
    space: &'a SearchSpace,
    base: &'a Preset,
    weights: Weights,
    constraints: Option<Constraints>,
    log: &'a Mutex<Vec<Evaluation>>,
    generation: AtomicUsize,
    bar: &'a ProgressBar,
    /// The process CPU time at which no further generation starts.
    cpu_limit_s: Option<f64>,
}

/// The error a generation returns instead of starting once the CPU budget is spent.
#[derive(Debug)]
struct CpuBudgetSpent;

impl std::fmt::Display for CpuBudgetSpent {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("the CPU budget is spent")
    }
}

impl std::error::Error for CpuBudgetSpent {}

/// CPU seconds this process has used, all threads together.
pub fn process_cpu_s() -> f64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: a valid clock id and a valid pointer to a timespec.
    unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut ts) };
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

impl Candidates<'_> {
    /// Simulates every (candidate, case) pair in parallel and logs the candidates in order.
    fn evaluate(&self, xs: &[Vec<f64>]) -> Vec<f64> {
        let gains: Vec<Vec<f64>> = xs.iter().map(|x| self.space.decode(x)).collect();
        let presets: Vec<Preset> = gains.iter().map(|g| with_gains(self.space.law, self.base, g)).collect();
        let jobs: Vec<(usize, usize)> =
            (0..presets.len()).flat_map(|p| (0..self.scenarios.len()).map(move |s| (p, s))).collect();
        let law = self.space.law;
        let scores = parallel::map(&jobs, |&(p, s)| {
            let score = match lockstep::run(self.robot, &self.scenarios[s], law, &presets[p]) {
                Ok(record) => CaseScore::of(&record),
                Err(e) => CaseScore {
                    case: self.scenarios[s].case,
                    rmse_settled: [f64::NAN; 2],
                    clamped_fraction: 0.0,
                    chattering: 0.0,
                    diverged: Some(format!("{e:#}")),
                },
            };
            self.bar.inc(1);
            score
        });
        let generation = self.generation.fetch_add(1, Ordering::Relaxed);
        let mut log = self.log.lock().unwrap_or_else(|p| p.into_inner());
        let mut costs = Vec::with_capacity(presets.len());
        for (p, g) in gains.into_iter().enumerate() {
            let n = self.scenarios.len();
            let cases = scores[p * n..(p + 1) * n].to_vec();
            let objective = objective_of(&cases, &self.weights, self.constraints.as_ref());
            costs.push(objective);
            let index = log.len();
            log.push(Evaluation { index, generation, gains: g, cases, objective });
        }
        let best = log.iter().map(|e| e.objective).fold(f64::INFINITY, f64::min);
        self.bar.set_message(format!("{law}: best J {best:.4e} rad"));
        costs
    }
}

impl CostFunction for Candidates<'_> {
    type Param = Vec<f64>;
    type Output = f64;

    fn cost(&self, x: &Vec<f64>) -> Result<f64, argmin::core::Error> {
        Ok(self.evaluate(std::slice::from_ref(x))[0])
    }

    // One generation at a time, so that all cores are busy and the log keeps the
    // swarm's order whatever the threads do.
    fn bulk_cost<P>(&self, params: &[P]) -> Result<Vec<f64>, argmin::core::Error>
    where
        P: std::borrow::Borrow<Vec<f64>> + argmin::core::SyncAlias,
        f64: argmin::core::SendAlias,
        Self: argmin::core::SyncAlias,
    {
        if self.cpu_limit_s.is_some_and(|limit| process_cpu_s() >= limit) {
            return Err(CpuBudgetSpent.into());
        }
        let xs: Vec<Vec<f64>> = params.iter().map(|p| p.borrow().clone()).collect();
        Ok(self.evaluate(&xs))
    }
}

/// The result of one law's search.
#[derive(Debug, Clone, Serialize)]
pub struct LawSearch {
    pub law: LawKind,
    pub space: SearchSpace,
    pub start: Evaluation,
    pub best: Evaluation,
    /// Gains of the best that sit on an edge of the box (see ON_BOUND).
    pub best_on_bound: Vec<String>,
    /// Evaluations made (whole generations), and what ended the search: `budget` or `cpu_budget`.
    pub evaluated: usize,
    pub stopped_by: &'static str,
    /// CPU seconds the search used, all threads together.
    pub cpu_s: f64,
    #[serde(skip)]
    pub evaluations: Vec<Evaluation>,
    pub elapsed_s: f64,
}

/// Particle swarm over one law's gains; the start preset is the first particle, so the
/// best found is never worse than the start.
pub fn search(
    robot: &Robot,
    scenarios: &[Scenario],
    law: LawKind,
    start: &Preset,
    options: &TuneOptions,
    bar: &ProgressBar,
) -> anyhow::Result<LawSearch> {
    let started = Instant::now();
    let cpu_at_start = process_cpu_s();
    let space = SearchSpace::boxed(law, start, options.span, options.search_box);
    let (lower, upper) = space.bounds();
    let (particles, generations) = options.swarm();
    let log = Mutex::new(Vec::new());
    let candidates = Candidates {
        robot,
        scenarios,
        space: &space,
        base: start,
        weights: options.weights,
        constraints: options.constraints,
        log: &log,
        generation: AtomicUsize::new(0),
        bar,
        cpu_limit_s: options.cpu_budget_s.map(|b| process_cpu_s() + b),
    };

    // The initial swarm: the start, then uniform draws in the box; velocities as argmin's own.
    let mut rng = StdRng::seed_from_u64(options.seed);
    let mut positions = vec![space.encode(&gains_of(law, start))];
    while positions.len() < particles {
        positions.push(Vec::<f64>::rand_from_range(&lower, &upper, &mut rng));
    }
    let span: Vec<f64> = lower.iter().zip(&upper).map(|(l, u)| u - l).collect();
    let neg_span: Vec<f64> = span.iter().map(|s| -s).collect();
    let costs = candidates.evaluate(&positions);
    let population: Vec<Particle<Vec<f64>, f64>> = positions
        .into_iter()
        .zip(costs)
        .map(|(p, c)| Particle::new(p, c, Vec::<f64>::rand_from_range(&neg_span, &span, &mut rng)))
        .collect();

    let solver = ParticleSwarm::new((lower, upper), particles)
        .with_rng_generator(StdRng::seed_from_u64(options.seed.wrapping_add(0x9e37_79b9_7f4a_7c15)));
    let result =
        Executor::new(candidates, solver).configure(|state| state.population(population).max_iters(generations)).run();
    let stopped_by = match result {
        Ok(_) => "budget",
        // The log holds every whole generation evaluated before the budget ran out.
        Err(e) if e.downcast_ref::<CpuBudgetSpent>().is_some() => "cpu_budget",
        Err(e) => anyhow::bail!("the particle swarm stopped: {e}"),
    };

    let evaluations = log.into_inner().unwrap_or_else(|p| p.into_inner());
    let best = evaluations
        .iter()
        .min_by(|a, b| a.objective.total_cmp(&b.objective).then(a.index.cmp(&b.index)))
        .cloned()
        .context("the search made no evaluation")?;
    let start_eval = evaluations[0].clone();
    let best_on_bound = space.on_bound(&best.gains);
    let evaluated = evaluations.len();
    Ok(LawSearch {
        law,
        space,
        start: start_eval,
        best,
        best_on_bound,
        evaluated,
        stopped_by,
        cpu_s: process_cpu_s() - cpu_at_start,
        evaluations,
        elapsed_s: started.elapsed().as_secs_f64(),
    })
}

fn write_evaluations(path: &Path, search: &LawSearch) -> anyhow::Result<()> {
    let file = fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
    let mut w = BufWriter::new(file);
    let mut header = String::from("eval,generation,objective,rejected");
    if let Some(first) = search.evaluations.first() {
        for c in &first.cases {
            let k = c.case;
            let _ = write!(header, ",case{k}_rmse1,case{k}_rmse2,case{k}_clamped_fraction,case{k}_chattering");
        }
    }
    for d in &search.space.dimensions {
        let _ = write!(header, ",{}", d.name);
    }
    writeln!(w, "{header}")?;
    for e in &search.evaluations {
        write!(w, "{},{},{:e},{}", e.index, e.generation, e.objective, u8::from(e.rejected()))?;
        for c in &e.cases {
            write!(w, ",{:e},{:e},{:e},{:e}", c.rmse_settled[0], c.rmse_settled[1], c.clamped_fraction, c.chattering)?;
        }
        for g in &e.gains {
            write!(w, ",{g:e}")?;
        }
        writeln!(w)?;
    }
    w.flush()?;
    Ok(())
}

fn write_objective_plot(path: &Path, searches: &[LawSearch]) -> anyhow::Result<()> {
    let color = |law| if law == LawKind::Nftsmc { plots::RED } else { plots::BLUE };
    let mut series = Vec::new();
    for s in searches {
        let accepted = s.evaluations.iter().filter(|e| !e.rejected());
        series.push(Series {
            label: format!("{} each evaluation", s.law.name().to_uppercase()),
            color: if s.law == LawKind::Nftsmc { plots::ORANGE } else { plots::GREEN },
            points: accepted.map(|e| (e.index as f64, e.objective.log10())).collect(),
        });
        let mut best = f64::INFINITY;
        series.push(Series {
            label: format!("{} best so far", s.law.name().to_uppercase()),
            color: color(s.law),
            points: s
                .evaluations
                .iter()
                .map(|e| {
                    best = best.min(e.objective);
                    (e.index as f64, best.log10())
                })
                .collect(),
        });
    }
    let panel = Panel { y_label: "log10 J (rad)".to_owned(), series };
    plots::time_panels(
        path,
        "Tuning objective over evaluations (rejected candidates not drawn)",
        "evaluation",
        &[panel],
    )
}

/// Everything `tune` wrote, for the caller to print.
#[derive(Debug, Clone, Serialize)]
pub struct TuneReport {
    pub command: String,
    pub robot: String,
    pub rate_hz: u32,
    pub cases: Vec<u8>,
    pub budget: usize,
    pub particles: usize,
    pub generations: u64,
    pub seed: u64,
    pub start_preset: String,
    pub weights: Weights,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub constraints: Option<Constraints>,
    pub search_box: SearchBox,
    pub searches: Vec<LawSearch>,
    /// The study with the tuned preset (all three cases, both laws, at the tuning rate).
    pub study: Vec<ShippedFigure>,
    pub preset_file: PathBuf,
}

/// The study figures of a preset at a rate, in the shape a preset records them.
pub fn study_figures(
    robot: &Robot,
    preset: &Preset,
    rate_hz: u32,
    duration_s: Option<f64>,
) -> anyhow::Result<Vec<ShippedFigure>> {
    let options =
        StudyOptions { scenario: None, preset: preset.name.clone(), rate_hz: Some(rate_hz), duration_s, plots: false };
    let scenarios = study::scenarios(robot, &options)?;
    let records = study::run_all(robot, &scenarios, preset)?;
    Ok(records
        .iter()
        .map(|r| {
            let indices = Indices::of(&r.cycles, r.scenario.settle_s, r.scenario.period_s());
            ShippedFigure {
                case: r.scenario.case,
                law: r.law,
                rmse_settled: indices.rmse_settled,
                clamped_cycles: indices.clamped_cycles,
            }
        })
        .collect())
}

/// The whole command: searches, DIR/preset.toml, DIR/evaluations_<law>.csv, DIR/tune.json,
/// DIR/objective.png.
pub fn tune(robot: &Robot, options: &TuneOptions, out: &Path) -> anyhow::Result<TuneReport> {
    options.validate()?;
    let start = Preset::load(&options.start, options.rate_hz)?;
    let study_options = StudyOptions {
        scenario: options.scenario.clone(),
        preset: options.start.clone(),
        rate_hz: Some(options.rate_hz),
        duration_s: options.duration_s,
        plots: false,
    };
    let scenarios: Vec<Scenario> = study::scenarios(robot, &study_options)?
        .into_iter()
        .filter(|s| options.cases.contains(&s.case))
        .map(|mut s| {
            if let Some(n) = options.substeps {
                s.substeps = n;
            }
            s
        })
        .collect();
    fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    if let Some(s) = &options.scenario {
        let path = out.join("scenario.toml");
        fs::write(&path, toml::to_string(s)?).with_context(|| format!("writing {}", path.display()))?;
    }

    let runs_per_law = options.swarm().0 as u64 * (options.swarm().1 + 1) * scenarios.len() as u64;
    let bar = if options.progress {
        let bar = ProgressBar::new(runs_per_law * options.laws.len() as u64);
        bar.set_style(
            ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} simulations, eta {eta} {msg}")
                .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        bar
    } else {
        ProgressBar::hidden()
    };
    let mut tuned = start.clone();
    tuned.name = options.preset_name();
    let mut searches = Vec::new();
    for &law in &options.laws {
        let found = search(robot, &scenarios, law, &start, options, &bar)?;
        tuned = with_gains(law, &tuned, &found.best.gains);
        write_evaluations(&out.join(format!("evaluations_{law}.csv")), &found)?;
        searches.push(found);
    }
    bar.finish_and_clear();
    tightloop::config::Validate::validate(&tuned).map_err(|e| anyhow::anyhow!("the tuned preset is invalid: {e}"))?;

    // A search stopped by the clock is reproduced by its evaluation count.
    let mut options = options.clone();
    if options.cpu_budget_s.is_some() {
        options.budget = searches.iter().map(|s| s.evaluated).max().unwrap_or(options.budget);
        options.cpu_budget_s = None;
    }
    let options = &options;
    let study = study_figures(robot, &tuned, options.rate_hz, options.duration_s)?;
    tuned.provenance = Some(Provenance {
        command: options.command(),
        rate_hz: options.rate_hz,
        duration_s: scenarios[0].duration_s,
        budget: options.budget,
        seed: options.seed,
        cases: options.cases.clone(),
        study: study.clone(),
    });
    let preset_file = out.join("preset.toml");
    let header = format!(
        "# Found by `{}` on the robot `{}`.\n# Laws tuned: {}; the others are the start preset `{}`.\n",
        options.command(),
        robot.params().name,
        options.laws.iter().map(|l| l.name()).collect::<Vec<_>>().join(", "),
        options.start
    );
    fs::write(&preset_file, header + &toml::to_string(&tuned)?)
        .with_context(|| format!("writing {}", preset_file.display()))?;
    write_objective_plot(&out.join("objective.png"), &searches)?;

    let (particles, generations) = options.swarm();
    let report = TuneReport {
        command: options.command(),
        robot: robot.params().name.clone(),
        rate_hz: options.rate_hz,
        cases: options.cases.clone(),
        budget: options.budget,
        particles,
        generations,
        seed: options.seed,
        start_preset: start.name.clone(),
        weights: options.weights,
        constraints: options.constraints,
        search_box: options.search_box,
        searches,
        study,
        preset_file,
    };
    fs::write(out.join("tune.json"), serde_json::to_string_pretty(&report)? + "\n")
        .with_context(|| format!("writing {}/tune.json", out.display()))?;
    Ok(report)
}

/// The text the command prints.
pub fn summary(report: &TuneReport) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "{} Hz, cases {:?}, budget {} ({} particles x {} generations), seed {}",
        report.rate_hz,
        report.cases,
        report.budget,
        report.particles,
        report.generations + 1,
        report.seed
    );
    for s in &report.searches {
        let _ = writeln!(
            out,
            "{:<8} J start {:.4e} -> best {:.4e} rad (evaluation {} of {}, {:.0} s)",
            s.law.name().to_uppercase(),
            s.start.objective,
            s.best.objective,
            s.best.index,
            s.evaluations.len(),
            s.elapsed_s
        );
        for (d, g) in s.space.dimensions.iter().zip(&s.best.gains) {
            let _ = writeln!(out, "    {:<11} {g:.6e}", d.name);
        }
    }
    let _ = writeln!(out, "study with the tuned preset (settled RMSE, rad; clamped cycles):");
    for f in &report.study {
        let _ = writeln!(
            out,
            "  case {} {:<8} {:.3e} {:.3e}  {}",
            f.case,
            f.law.name().to_uppercase(),
            f.rmse_settled[0],
            f.rmse_settled[1],
            f.clamped_cycles
        );
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_adaptive_box_keeps_the_adaptation_on_and_caps_the_fixed_switching_gain() {
        let paper = Preset::load("paper", 1000).unwrap();
        let space = SearchSpace::boxed(LawKind::Anftsmc, &paper, LOG_SPAN, SearchBox::adaptive());
        let (lower, upper) = space.bounds();
        let at = |name: &str| space.dimensions.iter().position(|d| d.name == name).unwrap();
        // Every corner of the box decodes to λ1 < 1 < λ2, δ floors below the errors, c away
        // from 0 and K̂d at most the cap.
        for corner in [&lower, &upper] {
            let g = space.decode(corner);
            assert!(g[at("lambda1")] < 1.0 && g[at("lambda2")] > 1.0, "{g:?}");
            assert!(g[at("delta1")] <= 1e-6 + 1e-18 && g[at("delta2")] <= 1e-5 + 1e-18, "{g:?}");
            assert!(g[at("c")] >= 0.1 - 1e-12, "{g:?}");
            assert!(g[at("kd")] <= SWITCHING_CAP * (1.0 + 1e-12), "{g:?}");
        }
        // The span box has them all open: its corners reach λ1 = 1 and tiny c.
        let span = SearchSpace::around(LawKind::Anftsmc, &paper, LOG_SPAN);
        let g = span.decode(&span.bounds().1);
        assert_eq!(g[at("lambda1")], 1.0);
        // NFTSMC's fixed gains get the same cap.
        let n = SearchSpace::boxed(LawKind::Nftsmc, &paper, LOG_SPAN, SearchBox::adaptive());
        let top = n.decode(&n.bounds().1);
        assert!(top[0] + top[1] <= SWITCHING_CAP * (1.0 + 1e-12), "m0 + ξ: {top:?}");
        // Another cap moves both laws' tops with it.
        let capped = |law| {
            let space = SearchSpace::boxed(law, &paper, LOG_SPAN, SearchBox::Adaptive { switching_cap: 80.0 });
            space.decode(&space.bounds().1)
        };
        assert!((capped(LawKind::Anftsmc)[at("kd")] - 80.0).abs() < 1e-9);
        let top = capped(LawKind::Nftsmc);
        assert!((top[0] + top[1] - 80.0).abs() < 1e-9, "m0 + ξ: {top:?}");
    }

    #[test]
    fn the_constrained_objective_is_the_rmse_unless_a_constraint_breaks() {
        let score = |rmse: f64, clamped: f64, chattering: f64| CaseScore {
            case: 1,
            rmse_settled: [rmse, rmse],
            clamped_fraction: clamped,
            chattering,
            diverged: None,
        };
        let c = Constraints { max_clamped: 0.01, max_chattering: 1e4 };
        let w = Weights::default();
        assert_eq!(objective_of(&[score(1e-4, 0.0, 10.0)], &w, Some(&c)), 1e-4);
        // Penalties do not enter it; a broken constraint ranks below every kept one.
        assert_eq!(objective_of(&[score(1e-4, 0.005, 9e3)], &w, Some(&c)), 1e-4);
        let broken = objective_of(&[score(1e-5, 0.02, 10.0)], &w, Some(&c));
        assert!(broken > 1e-4 && broken < REJECTED, "{broken}");
        assert!(objective_of(&[score(1e-5, 0.0, 2e4)], &w, Some(&c)) > 1e-4);
        // The penalised form is unchanged.
        assert_eq!(objective_of(&[score(1e-4, 0.0, 0.0)], &w, None), objective(&[score(1e-4, 0.0, 0.0)], &w));
    }

    #[test]
    fn coordinates_round_trip_the_start_gains_for_both_laws() {
        let paper = Preset::load("paper", 1000).expect("shipped");
        for law in LawKind::ALL {
            let space = SearchSpace::around(law, &paper, LOG_SPAN);
            let gains = gains_of(law, &paper);
            assert_eq!(space.dimensions.len(), gains.len());
            let back = space.decode(&space.encode(&gains));
            for ((d, a), b) in space.dimensions.iter().zip(&gains).zip(&back) {
                assert!((a - b).abs() <= 1e-12 * a.abs().max(1.0), "{law} {}: {a} -> {b}", d.name);
            }
            let again = gains_of(law, &with_gains(law, &paper, &back));
            for (a, b) in gains.iter().zip(&again) {
                assert!((a - b).abs() <= 1e-12 * a.abs().max(1.0), "{law}: {gains:?} -> {again:?}");
            }
        }
    }

    #[test]
    fn every_point_of_the_box_is_a_valid_preset() {
        let paper = Preset::load("paper", 1000).expect("shipped");
        for law in LawKind::ALL {
            let space = SearchSpace::around(law, &paper, LOG_SPAN);
            let (lower, upper) = space.bounds();
            for corner in [&lower, &upper] {
                let p = with_gains(law, &paper, &space.decode(corner));
                tightloop::config::Validate::validate(&p).unwrap_or_else(|e| panic!("{law} corner: {e}"));
            }
        }
    }

    #[test]
    fn a_diverged_case_rejects_the_candidate_and_penalties_add() {
        let w = Weights::default();
        let ok =
            CaseScore { case: 1, rmse_settled: [1e-3, 3e-3], clamped_fraction: 0.01, chattering: 1e4, diverged: None };
        assert!((ok.objective(&w) - (2e-3 + 1e-3 + 1e-3)).abs() < 1e-15);
        let bad = CaseScore { diverged: Some("left the workspace".into()), ..ok.clone() };
        assert_eq!(objective(&[ok.clone(), bad], &w), REJECTED);
        assert!((objective(&[ok.clone(), ok], &w) - 4e-3).abs() < 1e-15);
    }
}
