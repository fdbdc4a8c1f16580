//! The entry of a driver binary: its command line, the process set-up (pinning, SCHED_FIFO,
//! mlockall, signals), the run, and one JSON line of outcome. A driver's `main` is then:
//!
//! ```no_run
//! # use tightloop_driver::{Driver, DriverArgs, DriverError, Session};
//! # struct MyRobot;
//! # impl Driver for MyRobot {
//! #     fn configure(&mut self, _: &Session) -> Result<(), DriverError> { Ok(()) }
//! #     fn read(&mut self) -> Result<([f64; 2], [f64; 2]), DriverError> { Ok(([0.0; 2], [0.0; 2])) }
//! #     fn write(&mut self, _: [f64; 2]) -> Result<(), DriverError> { Ok(()) }
//! #     fn safe_stop(&mut self) {}
//! # }
//! use clap::Parser;
//! fn main() -> std::process::ExitCode {
//!     let args = DriverArgs::parse();
//!     tightloop_driver::entry::run("my-robot", MyRobot, &args)
//! }
//! ```

use std::process::ExitCode;
use std::time::Duration;

use tightloop_contract::realtime;

use crate::pacing::Pacing;
use crate::runtime::{self, Mode, RunConfig, RunOutcome, Wait};
use crate::Driver;

/// The command line every plant takes.
#[derive(Debug, Clone, clap::Parser)]
pub struct DriverArgs {
    /// Service prefix of this robot instance (the supervisor's `--prefix`).
    #[arg(long, default_value = "tightloop")]
    pub prefix: String,
    /// Pin to this core.
    #[arg(long)]
    pub core: Option<usize>,
    /// Ask for SCHED_FIFO at this priority.
    #[arg(long)]
    pub fifo_priority: Option<i32>,
    /// Hold /dev/cpu_dma_latency (PM QoS) at this many µs while the driver runs: the CPUs
    /// stay out of deep idle states, so a wake-up is not also a wake from idle.
    #[arg(long, value_name = "US")]
    pub cpu_dma_latency: Option<u32>,
    /// How the plant paces its cycles.
    #[arg(long, value_enum, default_value = "sleep")]
    pub pacing: Pacing,
    /// Simulation only: step when each torque has arrived (no wall clock).
    #[arg(long)]
    pub lockstep: bool,
    /// How lockstep waits for a torque.
    #[arg(long, value_enum, default_value = "event")]
    pub wait: Wait,
    /// Seconds to wait for the session and then for START.
    #[arg(long, default_value_t = 120.0)]
    pub start_timeout: f64,
    /// Die with the parent process (set by the supervisor for the plants it launches; a
    /// driver started on its own stops safely when the supervisor goes instead).
    #[arg(long)]
    pub die_with_parent: bool,
    /// A plant broken on purpose for the conformance tests: it never trips.
    #[arg(long, hide = true)]
    pub never_trip_broken_on_purpose: bool,
}

impl DriverArgs {
    pub fn mode(&self) -> Mode {
        if self.lockstep {
            Mode::Lockstep(self.wait)
        } else {
            Mode::Realtime(self.pacing)
        }
    }

    pub fn config(&self) -> RunConfig {
        RunConfig {
            prefix: self.prefix.clone(),
            mode: self.mode(),
            lockstep_timeout: Duration::from_secs(2),
            start_timeout: Duration::from_secs_f64(self.start_timeout.clamp(0.1, 86_400.0)),
            steady_from: 100,
            never_trip: self.never_trip_broken_on_purpose,
        }
    }
}

pub use tightloop_contract::report_line;

/// Sets the process up, runs `driver` under the contract, prints the outcome line and
/// returns the exit code: 0 for a run that ended normally or by command, 3 for a trip or a
/// fault, 1 for an error (refused session, no supervisor, iceoryx2).
pub fn run<D: Driver>(role: &str, mut driver: D, args: &DriverArgs) -> ExitCode {
    run_counting(role, &mut driver, args, None)
}

/// As [`run`], with an allocation counter for the steady-loop check.
pub fn run_counting<D: Driver>(
    role: &str,
    driver: &mut D,
    args: &DriverArgs,
    allocations: Option<fn() -> u64>,
) -> ExitCode {
    let report = realtime::set_up(role, args.core, args.fifo_priority, args.cpu_dma_latency, args.die_with_parent);
    report_line(&report);
    tightloop_contract::log::init();
    tracing::info!(event = "start", role, prefix = %args.prefix, core = ?report.core, pinning = %report.pinning,
        sched_fifo = %report.sched_fifo, mlockall = %report.mlockall);
    runtime::handle_termination_signals();
    match runtime::run(driver, &args.config(), allocations) {
        Ok(outcome) => {
            tracing::info!(
                event = "exit",
                last_k = outcome.last_k,
                misses = outcome.misses,
                skipped = outcome.skipped,
                tripped = outcome.tripped,
                stopped_by_command = outcome.stopped_by_command,
                stopped_by_signal = outcome.stopped_by_signal,
                supervisor_gone = outcome.supervisor_gone,
                fault = outcome.fault.as_deref().unwrap_or("")
            );
            exit_for(&outcome)
        }
        Err(e) => {
            tracing::error!(event = "exit", error = %e, "{role}: {e}");
            ExitCode::FAILURE
        }
    }
}

fn exit_for(outcome: &RunOutcome) -> ExitCode {
    report_line(outcome);
    if outcome.tripped || outcome.fault.is_some() {
        ExitCode::from(3)
    } else {
        ExitCode::SUCCESS
    }
}
