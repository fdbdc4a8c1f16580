//! The controller: the two sliding-mode laws of the paper as pure functions over nalgebra
//! fixed-size types, the law API a law of the user's own implements ([`law::ControlLaw`]),
//! and [`Controller`], which turns one state sample into one torque sample (reference,
//! nominal model, law, clamp). No IPC in any of it: [`process`] is the runtime around it,
//! which the shipped binary, a user's law binary and the Python package run ([`run`]).

pub mod anftsmc;
pub mod law;
pub mod nftsmc;
pub mod preset;
pub mod process;
pub mod surface;

use tightloop::{Dynamics, JointTarget, KinematicsError, LawKind, ReferenceDerivatives, Robot, Scenario, Vec2};

use law::{ControlLaw, LawInput};
pub use process::{run, ControllerArgs, Role};
/// Install it in a law's binary (`#[global_allocator]`) for the report's count of the steady
/// loop's allocations.
pub use tightloop::realtime::CountingAllocator;

pub use anftsmc::{Anftsmc, AnftsmcGains};
pub use nftsmc::NftsmcGains;
pub use preset::Preset;

/// What a law exposes each cycle besides its torque.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct LawTelemetry {
    /// The sliding variable s (eq. 9).
    pub s: Vec2,
    /// ANFTSMC: the adaptive bound m̂0 used for this torque (eq. 17). NFTSMC: its fixed m0.
    pub adaptive_bound: Vec2,
    /// K̂p (eq. 15); zero for NFTSMC.
    pub kp_hat: Vec2,
    /// K̂d (eq. 16); zero for NFTSMC.
    pub kd_hat: Vec2,
}

/// A law with its state.
#[derive(Debug, Clone, PartialEq)]
pub enum Law {
    Nftsmc(NftsmcGains),
    Anftsmc(Anftsmc),
}

impl Law {
    pub fn from_preset(kind: LawKind, preset: &Preset) -> Self {
        match kind {
            LawKind::Nftsmc => Law::Nftsmc(preset.nftsmc),
            LawKind::Anftsmc => Law::Anftsmc(Anftsmc::new(preset.anftsmc)),
        }
    }

    pub fn kind(&self) -> LawKind {
        match self {
            Law::Nftsmc(_) => LawKind::Nftsmc,
            Law::Anftsmc(_) => LawKind::Anftsmc,
        }
    }

    /// The unclamped torque for tracking errors e, ė; advances any adaptive state by `dt`.
    pub fn step(&mut self, e: Vec2, de: Vec2, target: &JointTarget, model: &Dynamics, dt: f64) -> (Vec2, LawTelemetry) {
        match self {
            Law::Nftsmc(gains) => nftsmc::torque(gains, e, de, target, model),
            Law::Anftsmc(law) => law.step(e, de, target, model, dt),
        }
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ControlError {
    #[error("the state sample is not finite")]
    StateNotFinite,
    #[error("the reference at t = {t:.6} s is not reachable: {source}")]
    Reference { t: f64, source: KinematicsError },
    #[error("the measured state is singular: {0}")]
    Model(KinematicsError),
    #[error("the law produced a non-finite torque")]
    TorqueNotFinite,
    /// The law's own error, in its words.
    #[error("the law: {0}")]
    Law(String),
    /// The law panicked (or, through a foreign runtime, raised): its message.
    #[error("the law panicked: {0}")]
    LawPanicked(String),
}

/// One controller cycle's result.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControlStep {
    /// The torque to apply, within the torque limit.
    pub tau: Vec2,
    /// The law's torque before the clamp.
    pub tau_unclamped: Vec2,
    /// Whether the clamp bound on either joint.
    pub clamped: bool,
    /// The reference q_a, q̇_a, q̈_a the law tracked.
    pub target: JointTarget,
    pub telemetry: LawTelemetry,
}

/// Reference, nominal model and law: one state sample in, one torque sample out. The law is
/// one of the paper's ([`Law`]) or any [`ControlLaw`].
#[derive(Debug, Clone)]
pub struct Controller<L = Law> {
    robot: Robot,
    scenario: Scenario,
    law: L,
    period: f64,
    torque_limit: Vec2,
    /// The reference of one cycle computed ahead ([`Controller::prepare`]).
    prepared: Option<(u64, Result<JointTarget, ControlError>)>,
}

impl<L: ControlLaw> Controller<L> {
    /// The actuators' torque limit the answers are clamped to, N m.
    pub fn torque_limit(&self) -> Vec2 {
        self.robot.torque_limit()
    }

    /// The law is used as it is: [`law::ControlLaw::configure`] is the runtime's to call.
    pub fn new(robot: Robot, scenario: Scenario, law: L) -> Self {
        let period = scenario.period_s();
        let torque_limit = robot.torque_limit();
        Self { robot, scenario, law, period, torque_limit, prepared: None }
    }

    /// Computes the reference of cycle k ahead of its state: the reference depends on k
    /// alone, so the process prepares k + 1 once torque k is published, and the inverse
    /// kinematics leave the critical path. [`Controller::step`] uses it if k matches; the
    /// result is the same bits either way.
    pub fn prepare(&mut self, k: u64) {
        if self.prepared.as_ref().is_none_or(|(at, _)| *at != k) {
            self.prepared = Some((k, self.target(k)));
        }
    }

    pub fn law(&self) -> &L {
        &self.law
    }

    /// Tells the law the run: its refusal, in its words.
    pub fn configure_law(&mut self) -> Result<(), String> {
        let setup = law::LawSetup {
            rate_hz: f64::from(self.scenario.rate_hz),
            period_s: self.period,
            cycles: self.scenario.cycles(),
            torque_limit: self.torque_limit,
            robot: &self.robot,
        };
        self.law.configure(&setup)
    }

    /// The reference the law tracks at cycle k: exact, or by backward differences of q_a
    /// over L periods (Remark 6).
    pub fn target(&self, k: u64) -> Result<JointTarget, ControlError> {
        let t = k as f64 * self.period;
        let exact =
            self.scenario.joint_target(&self.robot, t).map_err(|source| ControlError::Reference { t, source })?;
        match self.scenario.controller.reference_derivatives {
            ReferenceDerivatives::Exact => Ok(exact),
            ReferenceDerivatives::BackwardDifference(lag) => {
                let l = f64::from(lag) * self.period;
                let at = |t: f64| {
                    self.scenario
                        .joint_target(&self.robot, t)
                        .map(|j| j.q)
                        .map_err(|source| ControlError::Reference { t, source })
                };
                let q1 = at(t - l)?;
                let q2 = at(t - 2.0 * l)?;
                Ok(JointTarget { q: exact.q, dq: (exact.q - q1) / l, ddq: (exact.q - 2.0 * q1 + q2) / (l * l) })
            }
        }
    }

    /// One cycle for the state (q, q̇) sampled at cycle k.
    pub fn step(&mut self, k: u64, q: Vec2, dq: Vec2) -> Result<ControlStep, ControlError> {
        if !(q.iter().all(|x| x.is_finite()) && dq.iter().all(|x| x.is_finite())) {
            return Err(ControlError::StateNotFinite);
        }
        let target = match self.prepared.take() {
            Some((at, target)) if at == k => target?,
            _ => self.target(k)?,
        };
        let model = self.robot.dynamics(q, dq).map_err(ControlError::Model)?;
        let input = LawInput { k, t: k as f64 * self.period, dt: self.period, q, dq, target, model };
        let law = &mut self.law;
        // A law's panic is this cycle's fault, not the process's end: the runtime reports it
        // in the law's words and the plant holds, as for any fault. (No cost without a panic.)
        let output = match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| law.torque(&input))) {
            Ok(Ok(output)) => output,
            Ok(Err(words)) => return Err(ControlError::Law(words)),
            Err(panic) => return Err(ControlError::LawPanicked(panic_words(panic.as_ref()))),
        };
        let (tau_unclamped, telemetry) = (output.tau, output.telemetry);
        if !tau_unclamped.iter().all(|x| x.is_finite()) {
            return Err(ControlError::TorqueNotFinite);
        }
        let tau = Vec2::from_fn(|i, _| tau_unclamped[i].clamp(-self.torque_limit[i], self.torque_limit[i]));
        Ok(ControlStep { tau, tau_unclamped, clamped: tau != tau_unclamped, target, telemetry })
    }
}

/// A panic's message, where it has one.
fn panic_words(panic: &(dyn std::any::Any + Send)) -> String {
    match (panic.downcast_ref::<&str>(), panic.downcast_ref::<String>()) {
        (Some(s), _) => (*s).to_owned(),
        (_, Some(s)) => s.clone(),
        _ => "(no message)".to_owned(),
    }
}
