//! The plant: the true-robot simulator, and (in the process binary) the runtime that paces
//! it and speaks the contract.

pub mod simulator;

pub use simulator::{SimError, Simulator, TrueRobot};
