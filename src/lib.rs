//! tightloop's shared library: the robot model, the configuration files, and the contract
//! that plant, controller and supervisor speak.

pub mod config;
/// The IPC contract (its own crate, so that a driver depends on it without the model).
pub use tightloop_contract as contract;
pub use tightloop_contract::realtime;
pub mod process;
pub mod robot;
pub mod scenario;
pub mod session;

pub use config::ConfigError;
pub use robot::{Dynamics, JointTarget, KinematicsError, Mat2, Pose, Robot, RobotParams, Vec2};
pub use scenario::{LawKind, ReferenceDerivatives, Scenario, Uncertainty};
