//! The supervised run: launch plant and controller, offer the session, inject drills, watch
//! the loop through the contract's services, account for every cycle's deadline, record
//! run.mcap, and write the report. `rebuild` makes the same report again from the recording.
//!
//! The phases of `run::run` in order: set up (scenario, ports, kernel record), launch,
//! handshake (session, START), the observed loop (accounting, drills, recording), the end
//! (FINAL, RELEASE, collection) and the report.

pub mod accounting;
pub mod analysis;
pub mod drills;
pub mod events;
pub mod launch;
pub mod rebuild;
pub mod recording;
pub mod report;
pub mod run;
pub mod standby;
