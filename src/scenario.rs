//! A scenario file: what to track, against which true robot, with which law, how fast and
//! for how long (robot-model.md, "The true robot and the three cases"; control-laws.md).

use std::f64::consts::TAU;

use serde::{Deserialize, Serialize};

use crate::config::{require_finite, require_non_negative, require_positive, ConfigError, Validate};
use crate::robot::{JointTarget, KinematicsError, Robot, Vec2};

/// The scenarios shipped in the repository, by name.
pub const SHIPPED_SCENARIOS: [(&str, &str); 4] = [
    ("default", include_str!("../config/scenarios/default.toml")),
    ("case1", include_str!("../config/scenarios/case1.toml")),
    ("case2", include_str!("../config/scenarios/case2.toml")),
    ("case3", include_str!("../config/scenarios/case3.toml")),
];

/// The control rates the service supports, Hz.
pub const RATE_RANGE_HZ: std::ops::RangeInclusive<u32> = 1_000..=10_000;
/// The longest run a scenario may ask for, s (11.6 days; at 10 kHz, 10^10 cycles).
pub const MAX_DURATION_S: f64 = 1e6;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Hash, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum LawKind {
    /// The baseline, paper eq. 12.
    Nftsmc,
    /// The proposed adaptive law, paper eqs. 14-17.
    Anftsmc,
}

impl LawKind {
    pub const ALL: [LawKind; 2] = [LawKind::Nftsmc, LawKind::Anftsmc];

    pub fn name(self) -> &'static str {
        match self {
            LawKind::Nftsmc => "nftsmc",
            LawKind::Anftsmc => "anftsmc",
        }
    }
}

impl std::fmt::Display for LawKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// How the controller obtains q̇_a and q̈_a.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ReferenceDerivatives {
    /// From the exact velocity and acceleration relations of the kinematics.
    #[default]
    Exact,
    /// Backward differences over L control periods (paper Remark 6).
    BackwardDifference(u32),
}

/// The end-effector path: E(t) = center + radius (cos ωt, sin ωt).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CirclePath {
    #[serde(deserialize_with = "crate::config::pair")]
    pub center: [f64; 2],
    pub radius: f64,
    /// rad/s
    pub omega: f64,
}

impl CirclePath {
    /// E, Ė, Ë at time t.
    pub fn point(&self, t: f64) -> (Vec2, Vec2, Vec2) {
        let (s, c) = (self.omega * t).sin_cos();
        let r = self.radius;
        let w = self.omega;
        (
            Vec2::new(self.center[0] + r * c, self.center[1] + r * s),
            Vec2::new(-r * w * s, r * w * c),
            Vec2::new(-r * w * w * c, -r * w * w * s),
        )
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Initial {
    /// Added to q_a(0), rad.
    #[serde(default)]
    #[serde(deserialize_with = "crate::config::pair")]
    pub offset: [f64; 2],
    /// q̇(0), rad/s. The paper starts at rest, hence with a velocity error.
    #[serde(default)]
    #[serde(deserialize_with = "crate::config::pair")]
    pub velocity: [f64; 2],
    /// How far (rad, each joint) a hardware plant may be from q(0) for the run to start.
    #[serde(default = "default_start_tolerance")]
    pub tolerance: f64,
}

fn default_start_tolerance() -> f64 {
    0.05
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Wave {
    Sin,
    Cos,
}

/// One joint's disturbance term: wave(frequency t) + bias + velocity_gain q̇_i.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DisturbanceTerm {
    pub wave: Wave,
    /// rad/s
    pub frequency: f64,
    pub bias: f64,
    pub velocity_gain: f64,
}

/// d(t, q̇) = amplitude [term_1, term_2] (paper eqs. 29, 30).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Disturbance {
    pub amplitude: f64,
    #[serde(deserialize_with = "crate::config::pair")]
    pub joints: [DisturbanceTerm; 2],
}

impl Disturbance {
    pub fn at(&self, t: f64, dq: Vec2) -> Vec2 {
        Vec2::from_fn(|i, _| {
            let term = &self.joints[i];
            let wave = match term.wave {
                Wave::Sin => (term.frequency * t).sin(),
                Wave::Cos => (term.frequency * t).cos(),
            };
            self.amplitude * (wave + term.bias + term.velocity_gain * dq[i])
        })
    }
}

/// What the true robot has that the nominal model lacks (paper eq. 2, eqs. 27-30).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Uncertainty {
    /// ΔM = mass_scale M (eq. 27).
    pub mass_scale: f64,
    /// ΔC = coriolis_scale C (eq. 27).
    pub coriolis_scale: f64,
    /// Coulomb friction per joint, N m (eq. 28).
    #[serde(deserialize_with = "crate::config::pair")]
    pub coulomb: [f64; 2],
    /// Viscous friction per joint, N m s/rad (eq. 28).
    #[serde(deserialize_with = "crate::config::pair")]
    pub viscous: [f64; 2],
    pub disturbance: Disturbance,
    /// A point mass carried at the end effector, kg: the controller's model does not have it.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub payload_kg: f64,
}

fn is_zero(v: &f64) -> bool {
    *v == 0.0
}

impl Uncertainty {
    /// The paper's true robot for case 1, 2 or 3 (section 5).
    pub fn paper_case(case: u8) -> Option<Self> {
        let disturbance = match case {
            1 | 2 => Disturbance {
                amplitude: 0.1,
                joints: [
                    DisturbanceTerm { wave: Wave::Sin, frequency: 0.2, bias: 1.0, velocity_gain: 0.8 },
                    DisturbanceTerm { wave: Wave::Cos, frequency: 0.3, bias: 0.0, velocity_gain: 0.8 },
                ],
            },
            3 => Disturbance {
                amplitude: 1.0,
                joints: [
                    DisturbanceTerm { wave: Wave::Sin, frequency: 2.0, bias: 1.0, velocity_gain: 1.0 },
                    DisturbanceTerm { wave: Wave::Cos, frequency: 3.0, bias: 0.0, velocity_gain: 1.2 },
                ],
            },
            _ => return None,
        };
        Some(Self {
            mass_scale: 0.25,
            coriolis_scale: 0.25,
            coulomb: [0.4976, 0.4570],
            viscous: [2.9936, 2.7617],
            disturbance,
            payload_kg: 0.0,
        })
    }

    /// f(q̇) = diag(coulomb) sign(q̇) + diag(viscous) q̇, with sign(0) = 0 (eq. 28).
    pub fn friction(&self, dq: Vec2) -> Vec2 {
        Vec2::from_fn(|i, _| {
            let sign = if dq[i] > 0.0 {
                1.0
            } else if dq[i] < 0.0 {
                -1.0
            } else {
                0.0
            };
            self.coulomb[i] * sign + self.viscous[i] * dq[i]
        })
    }
}

impl Validate for Uncertainty {
    fn validate(&self) -> Result<(), ConfigError> {
        require_finite("uncertainty.mass_scale", &[self.mass_scale])?;
        if self.mass_scale <= -1.0 {
            return Err(ConfigError::field(
                "uncertainty.mass_scale",
                format!("must be above -1 so that the true inertia stays positive, got {}", self.mass_scale),
            ));
        }
        require_finite("uncertainty.coriolis_scale", &[self.coriolis_scale])?;
        require_non_negative("uncertainty.coulomb", &self.coulomb)?;
        require_non_negative("uncertainty.viscous", &self.viscous)?;
        require_finite("uncertainty.disturbance.amplitude", &[self.disturbance.amplitude])?;
        if !(self.payload_kg.is_finite() && (0.0..=MAX_PAYLOAD_KG).contains(&self.payload_kg)) {
            return Err(ConfigError::field(
                "uncertainty.payload_kg",
                format!("must be between 0 and {MAX_PAYLOAD_KG} kg, got {}", self.payload_kg),
            ));
        }
        for (n, j) in self.disturbance.joints.iter().enumerate() {
            require_finite(&format!("uncertainty.disturbance.joints[{n}]"), &[j.frequency, j.bias, j.velocity_gain])?;
        }
        Ok(())
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControllerConfig {
    pub law: LawKind,
    /// A gain preset name (`paper`, ...) or a path to a preset file.
    pub preset: String,
    #[serde(default)]
    pub reference_derivatives: ReferenceDerivatives,
}

/// A scenario file (TOML).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    pub name: String,
    /// The paper's case (1, 2 or 3): picks the true robot unless `uncertainty` is given.
    pub case: u8,
    pub duration_s: f64,
    pub rate_hz: u32,
    /// RK4 steps per control period.
    pub substeps: u32,
    /// The performance indices' settling window, s (control-laws.md).
    pub settle_s: f64,
    /// A run whose |e| exceeds this on any joint has diverged, rad.
    pub divergence_limit: f64,
    pub reference: CirclePath,
    pub initial: Initial,
    pub controller: ControllerConfig,
    pub uncertainty: Option<Uncertainty>,
    /// The deadline budget a supervised run must meet.
    #[serde(default)]
    pub deadline: DeadlineBudget,
    /// Disturbance cases injected during a run, in time order.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub schedule: Vec<ScheduleStep>,
    /// Faults injected on purpose during a supervised run (`[[drill]]`, or `--drill`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub drill: Vec<Drill>,
    /// A hot-standby controller (`[standby]`, or `--standby`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub standby: Option<Standby>,
}

/// A second controller that shadows the primary on the same states; the plant takes it over
/// once the primary has missed `takeover_after_misses` cycles in a row.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Standby {
    /// M: below `deadline.trip_after_misses`, so that the takeover comes before the trip.
    #[serde(default = "Standby::default_takeover")]
    pub takeover_after_misses: u32,
}

impl Standby {
    pub const DEFAULT_TAKEOVER: u32 = 3;

    fn default_takeover() -> u32 {
        Self::DEFAULT_TAKEOVER
    }
}

impl Default for Standby {
    fn default() -> Self {
        Self { takeover_after_misses: Self::DEFAULT_TAKEOVER }
    }
}

/// What a drill does.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DrillKind {
    /// SIGKILL the primary controller.
    KillController,
    /// SIGSTOP the primary controller for ms, then SIGCONT.
    StopController,
    /// The primary answers µs late, on one cycle or on N.
    DelayController,
    /// The primary answers one cycle with a NaN torque (unflagged).
    NanTorque,
    /// The primary answers one cycle with twice the torque limit (unflagged).
    LimitTorque,
    /// SIGKILL the plant.
    KillPlant,
    /// The supervisor stops itself for ms.
    StopSupervisor,
    /// A foreign busy loop at SCHED_FIFO 90 on the controller's core, for ms.
    HogControllerCore,
}

impl DrillKind {
    pub const ALL: [DrillKind; 8] = [
        DrillKind::KillController,
        DrillKind::StopController,
        DrillKind::DelayController,
        DrillKind::NanTorque,
        DrillKind::LimitTorque,
        DrillKind::KillPlant,
        DrillKind::StopSupervisor,
        DrillKind::HogControllerCore,
    ];

    /// The name in a scenario and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            DrillKind::KillController => "kill-controller",
            DrillKind::StopController => "stop-controller",
            DrillKind::DelayController => "delay-controller",
            DrillKind::NanTorque => "nan-torque",
            DrillKind::LimitTorque => "limit-torque",
            DrillKind::KillPlant => "kill-plant",
            DrillKind::StopSupervisor => "stop-supervisor",
            DrillKind::HogControllerCore => "hog-controller-core",
        }
    }

    /// The unit of the argument it needs; None: it takes none.
    pub fn unit(self) -> Option<&'static str> {
        match self {
            DrillKind::StopController | DrillKind::StopSupervisor | DrillKind::HogControllerCore => Some("ms"),
            DrillKind::DelayController => Some("us"),
            _ => None,
        }
    }

    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|k| k.name() == name)
    }
}

impl std::fmt::Display for DrillKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// A fault injected on purpose at `at_s` (a drill), to rehearse how the loop meets it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Drill {
    pub kind: DrillKind,
    pub at_s: f64,
    /// `stop-controller` and `stop-supervisor`: ms stopped; `delay-controller`: µs of delay.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub arg: Option<f64>,
    /// `delay-controller`: how many cycles are delayed (1 if not given).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cycles: Option<u32>,
}

/// The longest stop a drill may inject, ms.
pub const MAX_STOP_MS: f64 = 60_000.0;

impl Drill {
    /// `KIND@T[:ARG]`, e.g. `stop-controller@2:10` (10 ms at t = 2 s) or
    /// `delay-controller@1.5:800x5` (800 µs on 5 cycles).
    pub fn parse(text: &str) -> Result<Self, ConfigError> {
        let bad = |why: String| ConfigError::field("--drill", format!("`{text}`: {why}"));
        let (kind, rest) = text.split_once('@').ok_or_else(|| bad("expected KIND@T[:ARG]".into()))?;
        let (at, arg) = match rest.split_once(':') {
            Some((at, arg)) => (at, Some(arg)),
            None => (rest, None),
        };
        let at_s: f64 = at.parse().map_err(|_| bad(format!("`{at}` is not a time in s")))?;
        Self::parse_parts(kind, arg, at_s).map_err(bad)
    }

    /// `KIND[:ARG]`, a drill for now: what a remote command asks for. Its `at_s` is the
    /// run's to set, to the cycle it is injected at; here it is a placeholder of 1 s.
    pub fn parse_now(text: &str) -> Result<Self, String> {
        let (kind, arg) = match text.split_once(':') {
            Some((kind, arg)) => (kind, Some(arg)),
            None => (text, None),
        };
        Self::parse_parts(kind, arg, 1.0).map_err(|why| format!("drill `{text}`: {why}"))
    }

    fn parse_parts(kind: &str, arg: Option<&str>, at_s: f64) -> Result<Self, String> {
        let (arg, cycles) = match arg {
            None => (None, None),
            Some(a) => {
                let (value, cycles) = match a.split_once('x') {
                    Some((v, n)) => (v, Some(n.parse::<u32>().map_err(|_| format!("`{n}` is not a cycle count"))?)),
                    None => (a, None),
                };
                (Some(value.parse::<f64>().map_err(|_| format!("`{value}` is not a number"))?), cycles)
            }
        };
        let Some(kind) = DrillKind::from_name(kind) else {
            let kinds: Vec<&str> = DrillKind::ALL.iter().map(|k| k.name()).collect();
            return Err(format!("unknown drill `{kind}` (one of {})", kinds.join(", ")));
        };
        let drill = Drill { kind, at_s, arg, cycles };
        drill.check()?;
        Ok(drill)
    }

    /// `KIND[:ARG]`, without the time: as a remote command names it.
    pub fn action(&self) -> String {
        let label = self.label();
        let (kind, rest) = label.split_once('@').unwrap_or((&label, ""));
        match rest.split_once(':') {
            Some((_, arg)) => format!("{kind}:{arg}"),
            None => kind.to_owned(),
        }
    }

    fn check(&self) -> Result<(), String> {
        let unit = self.kind.unit();
        if !(self.at_s.is_finite() && self.at_s > 0.0) {
            return Err(format!("the time must be a positive number of seconds, got {}", self.at_s));
        }
        match (unit, self.arg) {
            (None, Some(_)) => return Err(format!("`{}` takes no argument", self.kind)),
            (Some(unit), None) => return Err(format!("`{}` needs an argument in {unit}", self.kind)),
            (Some(unit), Some(a)) if !(a.is_finite() && a > 0.0 && a <= 1e7) => {
                return Err(format!("the argument must be between 0 and 1e7 {unit}, got {a}"))
            }
            // A stop is a fault of a moment: one that outlasts a minute is a hang, not a drill.
            (Some("ms"), Some(a)) if a > MAX_STOP_MS => {
                return Err(format!("`{}` stops for at most {MAX_STOP_MS} ms, got {a}", self.kind))
            }
            _ => {}
        }
        if self.cycles.is_some() && self.kind != DrillKind::DelayController {
            return Err(format!("only delay-controller takes a cycle count (`x N`), not `{}`", self.kind));
        }
        if self.cycles == Some(0) {
            return Err("the cycle count must be at least 1".into());
        }
        Ok(())
    }

    /// As on the command line.
    pub fn label(&self) -> String {
        let mut s = format!("{}@{}", self.kind, self.at_s);
        if let Some(a) = self.arg {
            s += &format!(":{a}");
        }
        if let Some(n) = self.cycles {
            s += &format!("x{n}");
        }
        s
    }
}

/// What a supervised run must meet to pass (architecture.md, "What the supervisor measures").
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DeadlineBudget {
    /// Largest fraction of cycles whose torque may miss its deadline.
    pub max_miss_ratio: f64,
    /// Largest run of consecutive misses.
    pub max_misses_in_a_row: u32,
    /// Largest fraction of cycles the plant may skip (it woke a period or more late, so the
    /// cycle never ran). As strict as misses by default.
    pub max_skipped_ratio: f64,
    /// Largest run of consecutive skipped cycles.
    pub max_skipped_in_a_row: u32,
    /// The plant trips after this many consecutive misses.
    pub trip_after_misses: u32,
    /// The latency percentile that is bounded, e.g. 99.0.
    pub latency_percentile: f64,
    /// Its bound as a fraction of the control period.
    pub latency_bound_fraction: f64,
}

impl Default for DeadlineBudget {
    fn default() -> Self {
        Self {
            max_miss_ratio: 1e-3,
            max_misses_in_a_row: 3,
            max_skipped_ratio: 1e-3,
            max_skipped_in_a_row: 3,
            trip_after_misses: 20,
            latency_percentile: 99.0,
            latency_bound_fraction: 0.5,
        }
    }
}

/// From `at_s` on, the true robot changes (`[[schedule]]`): to the uncertainty of `case` where
/// one is given, then each parameter given replaces its value. A step of a parameter is a
/// simulation's: a hardware driver follows only the case switches (the session carries those).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScheduleStep {
    pub at_s: f64,
    /// The paper's case (1, 2 or 3): its true robot from here on.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub case: Option<u8>,
    /// ΔM = mass_scale M (eq. 27).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mass_scale: Option<f64>,
    /// ΔC = coriolis_scale C (eq. 27).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub coriolis_scale: Option<f64>,
    /// Coulomb friction per joint, N m (eq. 28).
    #[serde(default, skip_serializing_if = "Option::is_none", deserialize_with = "crate::config::optional_pair")]
    pub coulomb: Option<[f64; 2]>,
    /// Viscous friction per joint, N m s/rad (eq. 28).
    #[serde(default, skip_serializing_if = "Option::is_none", deserialize_with = "crate::config::optional_pair")]
    pub viscous: Option<[f64; 2]>,
    /// The disturbance's amplitude (eq. 29).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub disturbance_amplitude: Option<f64>,
    /// A point mass carried at the end effector, kg (0 puts it down).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub payload_kg: Option<f64>,
}

impl ScheduleStep {
    /// Whether it changes more than the case: what only a simulated plant can follow.
    pub fn steps_parameters(&self) -> bool {
        self.mass_scale.is_some()
            || self.coriolis_scale.is_some()
            || self.coulomb.is_some()
            || self.viscous.is_some()
            || self.disturbance_amplitude.is_some()
            || self.payload_kg.is_some()
    }

    /// The true robot from this step on, given the one before it: the case's (the file's own
    /// for the scenario's case), then the parameters given.
    pub fn apply(&self, scenario: &Scenario, before: Uncertainty) -> Uncertainty {
        let mut u = self.case.and_then(|c| scenario.uncertainty_for(c)).unwrap_or(before);
        self.apply_parameters(&mut u);
        u
    }

    /// Only the parameters given, on `u`.
    pub fn apply_parameters(&self, u: &mut Uncertainty) {
        if let Some(v) = self.mass_scale {
            u.mass_scale = v;
        }
        if let Some(v) = self.coriolis_scale {
            u.coriolis_scale = v;
        }
        if let Some(v) = self.coulomb {
            u.coulomb = v;
        }
        if let Some(v) = self.viscous {
            u.viscous = v;
        }
        if let Some(v) = self.disturbance_amplitude {
            u.disturbance.amplitude = v;
        }
        if let Some(v) = self.payload_kg {
            u.payload_kg = v;
        }
    }

    /// What it changes, in words: `case 3, payload 0.5 kg`.
    pub fn describe(&self) -> String {
        let mut parts = Vec::new();
        if let Some(c) = self.case {
            parts.push(format!("case {c}"));
        }
        let pair = |v: [f64; 2]| format!("[{}, {}]", v[0], v[1]);
        let fields: [(&str, Option<String>); 6] = [
            ("mass_scale", self.mass_scale.map(|v| v.to_string())),
            ("coriolis_scale", self.coriolis_scale.map(|v| v.to_string())),
            ("coulomb", self.coulomb.map(pair)),
            ("viscous", self.viscous.map(pair)),
            ("disturbance_amplitude", self.disturbance_amplitude.map(|v| v.to_string())),
            ("payload", self.payload_kg.map(|v| format!("{v} kg"))),
        ];
        for (name, value) in fields {
            if let Some(v) = value {
                parts.push(format!("{name} {v}"));
            }
        }
        parts.join(", ")
    }

    fn check(&self, n: usize) -> Result<(), ConfigError> {
        let field = |f: &str| format!("schedule[{n}].{f}");
        if let Some(c) = self.case {
            if Uncertainty::paper_case(c).is_none() {
                return Err(ConfigError::field(field("case"), format!("must be 1, 2 or 3, got {c}")));
            }
        }
        if self.case.is_none() && !self.steps_parameters() {
            return Err(ConfigError::field(
                format!("schedule[{n}]"),
                "changes nothing: give a case or a parameter (mass_scale, coriolis_scale, coulomb, viscous, disturbance_amplitude, payload_kg)",
            ));
        }
        if let Some(v) = self.mass_scale {
            if !(v.is_finite() && v > -1.0) {
                return Err(ConfigError::field(field("mass_scale"), format!("must be above -1, got {v}")));
            }
        }
        if let Some(v) = self.coriolis_scale {
            require_finite(&field("coriolis_scale"), &[v])?;
        }
        if let Some(v) = self.coulomb {
            require_non_negative(&field("coulomb"), &v)?;
        }
        if let Some(v) = self.viscous {
            require_non_negative(&field("viscous"), &v)?;
        }
        if let Some(v) = self.disturbance_amplitude {
            require_finite(&field("disturbance_amplitude"), &[v])?;
        }
        if let Some(v) = self.payload_kg {
            if !(v.is_finite() && (0.0..=MAX_PAYLOAD_KG).contains(&v)) {
                return Err(ConfigError::field(
                    field("payload_kg"),
                    format!("must be between 0 and {MAX_PAYLOAD_KG} kg, got {v}"),
                ));
            }
        }
        Ok(())
    }
}

/// Steps a schedule may hold: each is applied at its cycle, and a run of hours needs few.
pub const MAX_SCHEDULE_STEPS: usize = 1024;

/// The largest payload a schedule may put on the end effector, kg.
pub const MAX_PAYLOAD_KG: f64 = 10.0;

impl Validate for Scenario {
    fn validate(&self) -> Result<(), ConfigError> {
        if Uncertainty::paper_case(self.case).is_none() {
            return Err(ConfigError::field("case", format!("must be 1, 2 or 3, got {}", self.case)));
        }
        require_positive("duration_s", &[self.duration_s])?;
        if self.duration_s > MAX_DURATION_S {
            return Err(ConfigError::field(
                "duration_s",
                format!("must be at most {MAX_DURATION_S:e} s, got {:e}", self.duration_s),
            ));
        }
        if !RATE_RANGE_HZ.contains(&self.rate_hz) {
            return Err(ConfigError::field(
                "rate_hz",
                format!(
                    "must be between {} and {} Hz, got {}",
                    RATE_RANGE_HZ.start(),
                    RATE_RANGE_HZ.end(),
                    self.rate_hz
                ),
            ));
        }
        if !(1..=1000).contains(&self.substeps) {
            return Err(ConfigError::field("substeps", format!("must be between 1 and 1000, got {}", self.substeps)));
        }
        if self.cycles() == 0 {
            return Err(ConfigError::field(
                "duration_s",
                format!("{:e} s at {} Hz is less than one cycle", self.duration_s, self.rate_hz),
            ));
        }
        require_non_negative("settle_s", &[self.settle_s])?;
        if self.settle_s >= self.duration_s {
            return Err(ConfigError::field(
                "settle_s",
                format!("{} s leaves nothing of a {} s run", self.settle_s, self.duration_s),
            ));
        }
        require_positive("divergence_limit", &[self.divergence_limit])?;
        require_finite("reference.center", &self.reference.center)?;
        require_positive("reference.radius", &[self.reference.radius])?;
        require_finite("reference.omega", &[self.reference.omega])?;
        require_finite("initial.offset", &self.initial.offset)?;
        require_finite("initial.velocity", &self.initial.velocity)?;
        if !(self.initial.tolerance.is_finite() && self.initial.tolerance > 0.0) {
            return Err(ConfigError::field(
                "initial.tolerance",
                format!("must be positive and finite, got {}", self.initial.tolerance),
            ));
        }
        if let ReferenceDerivatives::BackwardDifference(0) = self.controller.reference_derivatives {
            return Err(ConfigError::field(
                "controller.reference_derivatives.backward_difference",
                "the lag must be at least one period",
            ));
        }
        if let Some(u) = &self.uncertainty {
            u.validate()?;
        }
        let d = &self.deadline;
        if !(0.0..=1.0).contains(&d.max_miss_ratio) {
            return Err(ConfigError::field(
                "deadline.max_miss_ratio",
                format!("must lie in [0, 1], got {}", d.max_miss_ratio),
            ));
        }
        if !(0.0..=1.0).contains(&d.max_skipped_ratio) {
            return Err(ConfigError::field(
                "deadline.max_skipped_ratio",
                format!("must lie in [0, 1], got {}", d.max_skipped_ratio),
            ));
        }
        if d.trip_after_misses == 0 {
            return Err(ConfigError::field("deadline.trip_after_misses", "must be at least 1"));
        }
        if !(d.latency_percentile > 0.0 && d.latency_percentile <= 100.0) {
            return Err(ConfigError::field(
                "deadline.latency_percentile",
                format!("must lie in (0, 100], got {}", d.latency_percentile),
            ));
        }
        require_positive("deadline.latency_bound_fraction", &[d.latency_bound_fraction])?;
        if self.schedule.len() > MAX_SCHEDULE_STEPS {
            return Err(ConfigError::field(
                "schedule",
                format!("{} steps, at most {MAX_SCHEDULE_STEPS}", self.schedule.len()),
            ));
        }
        // Steps after the run's end (a scenario shortened with --duration) never reach the
        // session; the rest must fit in it.
        let cases = self.switch_cycles().filter(|&(k, _)| k <= self.cycles()).count();
        if cases > crate::contract::session::MAX_SCHEDULE {
            return Err(ConfigError::field(
                "schedule",
                format!(
                    "{cases} steps with a case within the run, at most {} (what a session carries to the plant)",
                    crate::contract::session::MAX_SCHEDULE
                ),
            ));
        }
        let mut last = 0.0;
        for (n, switch) in self.schedule.iter().enumerate() {
            if !(switch.at_s.is_finite() && switch.at_s >= last) {
                return Err(ConfigError::field(
                    format!("schedule[{n}].at_s"),
                    "times must be finite, non-negative and in order",
                ));
            }
            switch.check(n)?;
            last = switch.at_s;
        }
        for (n, drill) in self.drill.iter().enumerate() {
            drill.check().map_err(|why| ConfigError::field(format!("drill[{n}]"), why))?;
            if drill.at_s >= self.duration_s {
                return Err(ConfigError::field(
                    format!("drill[{n}].at_s"),
                    format!("{} s is not within the {} s run", drill.at_s, self.duration_s),
                ));
            }
        }
        if let Some(standby) = self.standby {
            let (m, trip) = (standby.takeover_after_misses, self.deadline.trip_after_misses);
            if m == 0 || m >= trip {
                return Err(ConfigError::field(
                    "standby.takeover_after_misses",
                    format!("must be at least 1 and below deadline.trip_after_misses ({trip}), got {m}"),
                ));
            }
        }
        Ok(())
    }
}

impl Scenario {
    /// A shipped scenario by name (`case1`, `case2`, `case3`).
    pub fn shipped(name: &str) -> Result<Self, ConfigError> {
        let (_, text) = SHIPPED_SCENARIOS.iter().find(|(n, _)| *n == name).ok_or_else(|| ConfigError::Unknown {
            kind: "scenario",
            name: name.to_owned(),
            known: SHIPPED_SCENARIOS.iter().map(|(n, _)| *n).collect::<Vec<_>>().join(", "),
        })?;
        crate::config::from_toml_str(text, &format!("config/scenarios/{name}.toml"))
    }

    pub fn period_s(&self) -> f64 {
        1.0 / f64::from(self.rate_hz)
    }

    /// The control period in ns, as the plant paces it.
    pub fn period_ns(&self) -> u64 {
        (1e9 / f64::from(self.rate_hz)).round() as u64
    }

    /// Number of control cycles in the run.
    pub fn cycles(&self) -> u64 {
        (self.duration_s * f64::from(self.rate_hz)).round() as u64
    }

    /// The true robot's uncertainty: the file's, or the paper's for `case`.
    pub fn uncertainty(&self) -> Uncertainty {
        self.uncertainty.or_else(|| Uncertainty::paper_case(self.case)).expect("case validated at load")
    }

    /// The true robot's uncertainty for a case: the file's own for `self.case`, else the
    /// paper's.
    pub fn uncertainty_for(&self, case: u8) -> Option<Uncertainty> {
        if case == self.case {
            Some(self.uncertainty())
        } else {
            Uncertainty::paper_case(case)
        }
    }

    /// The case switches as (first cycle, case): the steps that name a case.
    pub fn switch_cycles(&self) -> impl Iterator<Item = (u64, u8)> + '_ {
        self.step_cycles().filter_map(|(k, s)| s.case.map(|c| (k, c)))
    }

    /// Every step of the schedule with its first cycle.
    pub fn step_cycles(&self) -> impl Iterator<Item = (u64, &ScheduleStep)> + '_ {
        self.schedule.iter().map(|s| ((s.at_s * f64::from(self.rate_hz)).round() as u64, s))
    }

    /// The exact joint reference q_a, q̇_a, q̈_a at time t.
    pub fn joint_target(&self, robot: &Robot, t: f64) -> Result<JointTarget, KinematicsError> {
        let (e, de, dde) = self.reference.point(t);
        robot.joint_target(e, de, dde)
    }

    /// The initial state (q(0), q̇(0)) of the plant.
    pub fn initial_state(&self, robot: &Robot) -> Result<(Vec2, Vec2), KinematicsError> {
        let target = self.joint_target(robot, 0.0)?;
        Ok((target.q + Vec2::from(self.initial.offset), Vec2::from(self.initial.velocity)))
    }

    /// Checks that the robot's workspace contains the whole reference path, away from
    /// singular configurations, and that the initial pose closes the loop.
    pub fn check_workspace(&self, robot: &Robot) -> Result<(), ConfigError> {
        const SAMPLES: usize = 720;
        for n in 0..SAMPLES {
            let angle = TAU * n as f64 / SAMPLES as f64;
            let t = if self.reference.omega == 0.0 { 0.0 } else { angle / self.reference.omega };
            if let Err(e) = self.joint_target(robot, t) {
                return Err(ConfigError::field(
                    "reference",
                    format!(
                        "the circle leaves the workspace of robot `{}` at angle {angle:.3} rad: {e}",
                        robot.params().name
                    ),
                ));
            }
        }
        let (q0, _) = self.initial_state(robot).map_err(|e| ConfigError::field("initial", e.to_string()))?;
        robot.forward_kinematics(q0).map_err(|e| {
            ConfigError::field("initial.offset", format!("the initial pose does not close the loop: {e}"))
        })?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::from_toml_str;

    #[test]
    fn a_drill_for_now_reads_as_the_timed_one_does_and_says_what_is_wrong() {
        let d = Drill::parse_now("delay-controller:800x5").unwrap();
        assert_eq!((d.kind, d.arg, d.cycles), (DrillKind::DelayController, Some(800.0), Some(5)));
        assert_eq!(d.action(), "delay-controller:800x5");
        assert_eq!(Drill::parse_now(&Drill::parse("stop-controller@2:10").unwrap().action()).unwrap().arg, Some(10.0));
        assert_eq!(Drill::parse_now("kill-plant").unwrap().action(), "kill-plant");
        for (text, says) in [
            ("stop-controller", "needs an argument in ms"),
            ("nan-torque:3", "takes no argument"),
            ("reboot", "unknown drill `reboot`"),
            ("stop-controller:99999999", "between 0 and 1e7"),
        ] {
            let e = Drill::parse_now(text).unwrap_err();
            assert!(e.contains(says) && e.contains(text), "{text}: {e}");
        }
    }

    #[test]
    fn shipped_scenarios_load_and_fit_the_default_robot() {
        let robot = Robot::default();
        for (name, _) in SHIPPED_SCENARIOS {
            let s = Scenario::shipped(name).unwrap();
            s.check_workspace(&robot).unwrap();
            assert_eq!(s.uncertainty(), Uncertainty::paper_case(s.case).unwrap(), "{name} writes out the paper's case");
        }
    }

    #[test]
    fn bad_scenario_fields_are_named() {
        let text = SHIPPED_SCENARIOS[0].1;
        for (from, to, field) in [
            ("rate_hz = 1000", "rate_hz = 20000", "rate_hz"),
            ("case = 1", "case = 4", "case"),
            ("radius = 0.02", "radius = -0.02", "reference.radius"),
            ("law = \"anftsmc\"", "law = \"pid\"", "law"),
            ("coulomb = [0.4976, 0.4570]", "coulomb = [-0.4976, 0.4570]", "uncertainty.coulomb[0]"),
        ] {
            let err = from_toml_str::<Scenario>(&text.replace(from, to), "s.toml").unwrap_err().to_string();
            assert!(err.contains(field) && err.contains("s.toml"), "{from} -> {to}: {err}");
        }
    }

    #[test]
    fn a_path_outside_the_workspace_is_refused() {
        let mut s = Scenario::shipped("case1").unwrap();
        s.reference.center = [0.0, 0.5];
        let err = s.check_workspace(&Robot::default()).unwrap_err().to_string();
        assert!(err.contains("reference") && err.contains("workspace"), "{err}");
    }

    #[test]
    fn friction_sign_of_zero_is_zero() {
        let u = Uncertainty::paper_case(1).unwrap();
        assert_eq!(u.friction(Vec2::zeros()), Vec2::zeros());
        let f = u.friction(Vec2::new(1.0, -2.0));
        assert_eq!(f, Vec2::new(0.4976 + 2.9936, -0.4570 - 2.0 * 2.7617));
    }

    #[test]
    fn disturbance_matches_eqs_29_and_30() {
        let dq = Vec2::new(0.5, -1.0);
        let t = 1.3;
        let d1 = Uncertainty::paper_case(1).unwrap().disturbance.at(t, dq);
        let expected1 = 0.1 * Vec2::new((0.2 * t).sin() + 1.0 + 0.8 * 0.5, (0.3 * t).cos() + -0.8 * 1.0);
        assert!((d1 - expected1).amax() < 1e-15);
        let d3 = Uncertainty::paper_case(3).unwrap().disturbance.at(t, dq);
        let expected3 = Vec2::new((2.0 * t).sin() + 1.0 + 0.5, (3.0 * t).cos() + -1.2 * 1.0);
        assert!((d3 - expected3).amax() < 1e-15);
    }
}
