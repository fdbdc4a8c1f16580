//! tightloop's shared library: the robot model, the configuration files, and the contract
//! that plant, controller and supervisor speak.

pub mod config;
pub mod contract;
pub mod process;
pub mod realtime;
pub mod robot;
pub mod scenario;

pub use config::ConfigError;
pub use robot::{Dynamics, JointTarget, KinematicsError, Mat2, Pose, Robot, RobotParams, Vec2};
pub use scenario::{LawKind, ReferenceDerivatives, Scenario, Uncertainty};
