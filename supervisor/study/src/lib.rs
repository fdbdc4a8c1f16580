//! The study: the paper's cases in lockstep simulation (plant and controller in one
//! process, no clock), the tuner's particle swarm over it, and the robustness check on
//! conditions the preset was not tuned on.

pub mod floors;
pub mod lockstep;
pub mod parallel;
pub mod robust;
pub mod steps;
pub mod study;
pub mod tune;
