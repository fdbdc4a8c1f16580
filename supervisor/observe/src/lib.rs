//! `tightloop observe`: any periodic thread's cycles explained from the kernel's record
//! alone, with no change to the program (docs/observe.md).
//!
//! - [`cycles`]: the record's events into each thread's cycles (due, woke, ran, blocked);
//! - [`account`]: the cycles judged against the period and deadline, into percentiles and
//!   episodes of bad cycles;
//! - [`explain`]: each episode explained by the run's own rule (`accounting::strongest`);
//! - [`observe`](mod@observe): the live loop around them, and observe.json.

pub mod account;
pub mod cycles;
pub mod explain;
pub mod observe;

pub use account::{Judgement, ThreadReport};
pub use observe::{observe, summary, ObserveOptions, ObserveReport, Target};
