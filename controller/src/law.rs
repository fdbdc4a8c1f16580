//! The law API: what a control law of the user's own implements to run in the controller
//! runtime ([`crate::run`]) beside the paper's two. The runtime computes the reference and the
//! nominal model, checks the state and the torque, clamps, and does everything of the
//! process; a law is a function of one cycle's input, with any state of its own.
//!
//! ```
//! use controller::law::{ControlLaw, LawInput, LawOutput, LawSetup};
//!
//! /// Computed torque with PD feedback on the nominal model.
//! struct Pd { kp: f64, kd: f64 }
//!
//! impl ControlLaw for Pd {
//!     fn name(&self) -> &str { "pd" }
//!     fn configure(&mut self, setup: &LawSetup) -> Result<(), String> {
//!         if setup.rate_hz < 100.0 { return Err(format!("{} Hz is too slow for PD", setup.rate_hz)); }
//!         Ok(())
//!     }
//!     fn torque(&mut self, x: &LawInput) -> Result<LawOutput, String> {
//!         let (e, de) = (x.q - x.target.q, x.dq - x.target.dq);
//!         let v = x.target.ddq - self.kp * e - self.kd * de;
//!         Ok(LawOutput::torque(x.model.m * v + x.model.c_dq + x.model.g))
//!     }
//! }
//! ```

pub use tightloop::{Dynamics, JointTarget, Mat2, Robot, Vec2};

use crate::LawTelemetry;

/// What a law is told once, before the first cycle; it may refuse the run
/// ([`ControlLaw::configure`] returns the reason, which the supervisor's report quotes).
#[derive(Debug, Clone, Copy)]
pub struct LawSetup<'a> {
    /// Control rate, Hz.
    pub rate_hz: f64,
    /// Control period, s.
    pub period_s: f64,
    /// Cycles in the run.
    pub cycles: u64,
    /// The actuators' torque limit, N m per joint: the runtime clamps the law's torque to it.
    pub torque_limit: Vec2,
    /// The nominal robot model: kinematics and dynamics, as the runtime evaluates them.
    pub robot: &'a Robot,
}

/// One cycle's input, computed by the runtime before the law is called.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LawInput {
    /// The cycle.
    pub k: u64,
    /// Its time, k × period, s.
    pub t: f64,
    /// The control period, s.
    pub dt: f64,
    /// The measured active joint angles q, rad, and rates q̇, rad/s (finite: the runtime
    /// refuses others before the law sees them).
    pub q: Vec2,
    pub dq: Vec2,
    /// The reference q_d, q̇_d, q̈_d at t (exact, or by backward differences as the scenario
    /// says).
    pub target: JointTarget,
    /// The nominal model's terms at (q, q̇): M(q), C(q, q̇) q̇, G(q).
    pub model: Dynamics,
}

/// A law's answer to one cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LawOutput {
    /// The torque before the clamp, N m. A non-finite one is a controller fault: the runtime
    /// sends none and flags the cycle.
    pub tau: Vec2,
    /// What the law shows besides (recorded on `/telemetry`); zeros where it has none.
    pub telemetry: LawTelemetry,
}

impl LawOutput {
    /// A torque and no telemetry.
    pub fn torque(tau: Vec2) -> Self {
        Self { tau, telemetry: LawTelemetry::default() }
    }
}

/// A control law the runtime can run. One call of [`ControlLaw::torque`] per answered state,
/// in cycle order, also for the states the runtime passes over (it answers only the newest,
/// but the law sees every one): a law whose state depends only on its inputs is
/// deterministic, which the hot standby and `tightloop replay` need.
pub trait ControlLaw {
    /// The law's name, as the report shows it.
    fn name(&self) -> &str;
    /// Takes the run, or refuses it in words.
    fn configure(&mut self, setup: &LawSetup) -> Result<(), String> {
        let _ = setup;
        Ok(())
    }
    /// The torque for one cycle. An error is a controller fault for this cycle, in the law's
    /// words; so is a panic.
    fn torque(&mut self, input: &LawInput) -> Result<LawOutput, String>;
}

impl ControlLaw for crate::Law {
    fn name(&self) -> &str {
        match self {
            crate::Law::Nftsmc(_) => "nftsmc",
            crate::Law::Anftsmc(_) => "anftsmc",
        }
    }

    fn torque(&mut self, x: &LawInput) -> Result<LawOutput, String> {
        let (tau, telemetry) = self.step(x.q - x.target.q, x.dq - x.target.dq, &x.target, &x.model, x.dt);
        Ok(LawOutput { tau, telemetry })
    }
}
