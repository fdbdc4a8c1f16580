//! The host a loop runs on: what the supervisor samples of it during a run (steal, run-queue
//! waits, context switches), and `doctor`, which measures it before one.

pub mod doctor;
pub mod host;
