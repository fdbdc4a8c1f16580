//! Write a plant for tightloop: implement [`Driver`] for your robot (read the joints, write
//! the torques, stop safely) and hand it to [`run`]. The runtime does the rest of the
//! contract: the session with the supervisor, pacing by absolute deadlines, taking the torque
//! for each cycle, hold and trip, skipped cycles, commands, a hot standby's takeover, FINAL,
//! RELEASE, and a safe stop on every way out. The C ABI (`tightloop-capi`) runs the same
//! runtime over C callbacks.
//!
//! The simulated robot of `tightloop-plant` is one driver among others; it implements
//! [`Simulation`] as well, for what only a simulation knows (the uncertainty F, the
//! disturbance case). A driver crate needs this crate only, not the simulator.

mod entry;
mod runtime;

pub use entry::{run, run_simulation, run_to_outcome, DriverArgs, Exit, SimulationArgs};
pub use runtime::{request_stop, serve, serve_simulation, Mode, RunConfig, RunError, RunOutcome};
pub use tightloop_contract::pacing::{Pacing, Wait};
pub use tightloop_contract::session::Session;

/// What can go wrong in a driver.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DriverError {
    /// The driver cannot run this session (another rate, a torque limit it cannot meet).
    #[error("refused: {0}")]
    Refused(String),
    /// The device did not answer in time.
    #[error("device timeout: {0}")]
    Timeout(String),
    /// The device reported a fault or sent something malformed.
    #[error("device fault: {0}")]
    Fault(String),
    /// Talking to the device failed.
    #[error("device I/O: {0}")]
    Io(String),
}

/// The active joints' state: what a driver reads off its encoders.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct JointState {
    /// Angles q, rad.
    pub q: [f64; 2],
    /// Rates q̇, rad/s.
    pub dq: [f64; 2],
}

/// A plant: the simulated robot or a hardware driver. The runtime calls, in order:
/// `configure` (once, with the session), `position` (where the robot is, for the
/// supervisor's check), `activate`, then each cycle `read` and `write`, then `deactivate` at
/// the end; `safe_stop` exactly once on every way out (end, STOP, trip, error, panic,
/// SIGTERM/SIGINT, supervisor gone).
pub trait Driver {
    /// Takes the session, or refuses it with [`DriverError::Refused`].
    fn configure(&mut self, session: &Session) -> Result<(), DriverError>;
    /// Where the robot is before it is driven. By default, a `read`.
    fn position(&mut self) -> Result<JointState, DriverError> {
        self.read()
    }
    /// Powers the drives (brakes off, torque mode on).
    fn activate(&mut self) -> Result<(), DriverError> {
        Ok(())
    }
    /// The joint state now.
    fn read(&mut self) -> Result<JointState, DriverError>;
    /// Applies τ (N m) for the coming period.
    fn write(&mut self, tau: [f64; 2]) -> Result<(), DriverError>;
    /// The end of a run that went well, before `safe_stop`.
    fn deactivate(&mut self) -> Result<(), DriverError> {
        Ok(())
    }
    /// Zero torque, or a brake. Must not fail: do what can be done.
    fn safe_stop(&mut self);
}

/// What only a simulated plant knows and does: the runtime publishes the uncertainty and
/// the case with each state, and switches the case on the supervisor's command. A hardware
/// driver does not implement this.
pub trait Simulation: Driver {
    /// The total uncertainty F under the torque last written.
    fn uncertainty(&self) -> Option<[f64; 2]>;
    /// Switches the disturbance case. Returns whether it did.
    fn set_case(&mut self, case: u32) -> bool;
    /// The case in force.
    fn case(&self) -> u32;
}
