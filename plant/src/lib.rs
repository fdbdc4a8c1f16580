//! The plant: the true-robot simulator, and the runtime that paces a [`runtime::Driver`]
//! and speaks the contract. The process binary joins the two.

pub mod runtime;
pub mod simulator;

pub use simulator::{SimError, Simulator, TrueRobot};
