//! The supervisor: the `tightloop` command. The study runs plant and controller in one
//! process; `run` (the three-process service) launches them as children.

pub mod accounting;
pub mod analysis;
pub mod conformance;
pub mod doctor;
pub mod drills;
pub mod events;
pub mod host;
pub mod indices;
pub mod launch;
pub mod lockstep;
pub mod parallel;
pub mod rebuild;
pub mod recording;
pub mod replay;
pub mod report;
pub mod robust;
pub mod run;
pub mod standby;
pub mod study;
pub mod tune;

pub use tightloop::process::load_robot;
