//! Write a plant for tightloop: implement [`Driver`] for your robot (read the joints, write
//! the torques, stop safely) and hand it to [`entry::run`]. The runtime does the rest of the
//! contract: the session with the supervisor, pacing by absolute deadlines, taking the torque
//! for each cycle, hold and trip, commands, and a safe stop on every way out.
//!
//! The simulated robot of `tightloop-plant` is one driver among others; a driver crate needs
//! this crate only, not the simulator.

pub mod entry;
pub mod pacing;
pub mod runtime;

pub use entry::DriverArgs;
pub use pacing::Pacing;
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

/// A plant: the simulated robot or a hardware driver. The runtime calls, in order:
/// `configure` (once, with the session), `position` (where the robot is, for the
/// supervisor's check), `activate`, then each cycle `read` and `write`, then `deactivate` at
/// the end; `safe_stop` exactly once on every way out (end, STOP, trip, error, panic,
/// SIGTERM/SIGINT, supervisor gone).
pub trait Driver {
    /// Takes the session, or refuses it with [`DriverError::Refused`].
    fn configure(&mut self, session: &Session) -> Result<(), DriverError>;
    /// Where the robot is before it is driven (q, q̇). By default, a `read`.
    fn position(&mut self) -> Result<([f64; 2], [f64; 2]), DriverError> {
        self.read()
    }
    /// Powers the drives (brakes off, torque mode on).
    fn activate(&mut self) -> Result<(), DriverError> {
        Ok(())
    }
    /// The joint state (q rad, q̇ rad/s) now.
    fn read(&mut self) -> Result<([f64; 2], [f64; 2]), DriverError>;
    /// Applies τ (N m) for the coming period.
    fn write(&mut self, tau: [f64; 2]) -> Result<(), DriverError>;
    /// The end of a run that went well, before `safe_stop`.
    fn deactivate(&mut self) -> Result<(), DriverError> {
        Ok(())
    }
    /// Zero torque, or a brake. Must not fail: do what can be done.
    fn safe_stop(&mut self);
    /// The total uncertainty F under the torque last written, where the driver knows it.
    fn uncertainty(&self) -> Option<[f64; 2]> {
        None
    }
    /// Switches the disturbance case (simulation only). Returns whether it did.
    fn set_case(&mut self, _case: u32) -> bool {
        false
    }
    /// The case in force (simulation only).
    fn case(&self) -> u32 {
        0
    }
}
