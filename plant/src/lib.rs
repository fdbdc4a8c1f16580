//! The simulated plant: the true-robot simulator, and the simulator as a driver of the
//! plant runtime (`tightloop-driver`). The process binary joins the two.

pub mod sim_driver;
pub mod simulator;

pub use sim_driver::SimDriver;
pub use simulator::{SimError, Simulator, TrueRobot};
