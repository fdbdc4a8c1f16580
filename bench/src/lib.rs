//! The benchmarks of tightloop: how close the loop is to this machine's limits, and what the
//! usual alternatives to iceoryx2 would give, measured in one run.
//!
//! - [`round_trip`]: state -> controller -> torque between two pinned processes, by transport;
//! - [`timing`]: the timer floor of each pacing method, and the full loop's jitter;
//! - [`compute`]: controller step and plant period (criterion);
//! - [`cross_host`]: the same round trip into another network namespace, by UDP and Zenoh;
//! - [`soak`]: one long run, the processes' memory, fds and /dev/shm sampled for trends;
//! - [`report`]: bench.json, bench.md and the plots.

pub mod compute;
pub mod convergence;
pub mod cross_host;
pub mod report;
pub mod round_trip;
pub mod soak;
pub mod sweep;
pub mod timing;
