//! The simulated plant: the true-robot simulator, and the simulator as a driver of the
//! plant runtime (`tightloop-driver`). [`process`] joins the two into the plant process, which
//! the binary and the Python package run.

pub mod process;
pub mod sim_driver;
pub mod simulator;

pub use sim_driver::SimDriver;
pub use simulator::{SimError, Simulator, TrueRobot};
