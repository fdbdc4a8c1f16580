//! The entry of a driver binary: its command line, the process set-up (pinning, SCHED_FIFO,
//! mlockall, PM QoS, signals), the run, and one JSON line of outcome. A driver's `main` is
//! then:
//!
//! ```no_run
//! # use tightloop_driver::{Driver, DriverArgs, DriverError, JointState, Session};
//! # struct MyRobot;
//! # impl Driver for MyRobot {
//! #     fn configure(&mut self, _: &Session) -> Result<(), DriverError> { Ok(()) }
//! #     fn read(&mut self) -> Result<JointState, DriverError> { Ok(JointState::default()) }
//! #     fn write(&mut self, _: [f64; 2]) -> Result<(), DriverError> { Ok(()) }
//! #     fn safe_stop(&mut self) {}
//! # }
//! use clap::Parser;
//! fn main() -> std::process::ExitCode {
//!     let args = DriverArgs::parse();
//!     tightloop_driver::run("my-robot", &mut MyRobot, &args).into()
//! }
//! ```

use std::time::Duration;

use tightloop_contract::pacing::Wait;
use tightloop_contract::realtime::InstanceArgs;
use tightloop_contract::report_line;

use crate::runtime::{self, Mode, RunConfig, RunOutcome};
use crate::{Driver, Pacing, Simulation};

/// The command line every plant takes: what the supervisor passes to a plant it launches,
/// and what a driver started on its own is given by hand.
#[derive(Debug, Clone, clap::Parser)]
pub struct DriverArgs {
    #[command(flatten)]
    pub instance: InstanceArgs,
    /// How the plant paces its cycles.
    #[arg(long, value_enum, default_value = "sleep")]
    pub pacing: Pacing,
    /// Seconds to wait for the session and then for START.
    #[arg(long, default_value_t = 120.0)]
    pub start_timeout: f64,
    /// Die with the parent process (set by the supervisor for the plants it launches; a
    /// driver started on its own stops safely when the supervisor goes instead).
    #[arg(long)]
    pub die_with_parent: bool,
}

/// What a simulated plant takes besides [`DriverArgs`]: a hardware driver has no lockstep.
#[derive(Debug, Clone, clap::Args)]
pub struct SimulationArgs {
    /// Step when each torque has arrived (no wall clock).
    #[arg(long)]
    pub lockstep: bool,
    /// How lockstep waits for a torque: spin or event (predictive needs a clock, which
    /// lockstep has not).
    #[arg(long, value_enum, default_value = "event")]
    pub wait: Wait,
    /// A plant broken on purpose for conformance's own test: it never trips.
    #[cfg(feature = "broken-on-purpose")]
    #[arg(long, hide = true)]
    pub never_trip_broken_on_purpose: bool,
    /// A plant that subscribes to the session this many ms after commands, for the test of
    /// the supervisor's re-offer.
    #[cfg(feature = "broken-on-purpose")]
    #[arg(long, hide = true, default_value_t = 0)]
    pub session_late_ms: u64,
}

impl DriverArgs {
    /// The run these arguments ask for, on the wall clock.
    pub fn config(&self) -> RunConfig {
        let mut config = RunConfig::new(&self.instance.prefix, Mode::Realtime(self.pacing));
        config.start_timeout = Duration::from_secs_f64(self.start_timeout.clamp(0.1, 86_400.0));
        config
    }
}

impl SimulationArgs {
    /// `driver`'s run, in lockstep where asked.
    pub fn config(&self, driver: &DriverArgs) -> RunConfig {
        let mut config = driver.config();
        if self.lockstep {
            config.mode = Mode::Lockstep(self.wait);
        }
        #[cfg(feature = "broken-on-purpose")]
        {
            config.never_trip = self.never_trip_broken_on_purpose;
            config.session_late = Duration::from_millis(self.session_late_ms);
        }
        config
    }
}

/// How a driver process ends: its exit status.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Exit {
    /// The run ended normally or by command (0).
    Done,
    /// A trip or a fault (3).
    Tripped,
    /// An error: a refused session, no supervisor, iceoryx2 (1).
    Failed,
}

impl Exit {
    pub fn code(self) -> u8 {
        match self {
            Exit::Done => 0,
            Exit::Tripped => 3,
            Exit::Failed => 1,
        }
    }
}

impl From<Exit> for std::process::ExitCode {
    fn from(exit: Exit) -> Self {
        std::process::ExitCode::from(exit.code())
    }
}

/// Sets the process up, runs `driver` under the contract, prints the outcome line and
/// returns how the process ends.
pub fn run<D: Driver>(role: &str, driver: &mut D, args: &DriverArgs) -> Exit {
    run_to_outcome(role, driver, args).0
}

/// As [`run`], with what the run came to besides: its outcome, or why there was none (for a
/// driver host that hands it on, such as the Python package).
pub fn run_to_outcome<D: Driver>(
    role: &str,
    driver: &mut D,
    args: &DriverArgs,
) -> (Exit, Result<RunOutcome, runtime::RunError>) {
    let config = set_up(role, args, args.config());
    let result = runtime::serve(driver, &config);
    (finish(role, &result), result)
}

/// As [`run`], for a simulated plant, with its lockstep and an allocation counter for the
/// steady-loop check.
pub fn run_simulation<S: Simulation>(
    role: &str,
    sim: &mut S,
    args: &DriverArgs,
    simulation: &SimulationArgs,
    allocations: Option<fn() -> u64>,
) -> Exit {
    if simulation.lockstep && simulation.wait == Wait::Predictive {
        eprintln!(
            "{role}: --wait predictive: it predicts from the clock, and a lockstep run has none; use spin or event"
        );
        return Exit::Failed;
    }
    let mut config = set_up(role, args, simulation.config(args));
    config.allocations = allocations;
    finish(role, &runtime::serve_simulation(sim, &config))
}

fn set_up(role: &str, args: &DriverArgs, config: RunConfig) -> RunConfig {
    let report = args.instance.set_up(role, args.die_with_parent);
    report_line(&report);
    tightloop_contract::log::init();
    tracing::info!(event = "start", role, prefix = %args.instance.prefix, core = ?report.core, pinning = %report.pinning,
        sched_fifo = %report.sched_fifo, mlockall = %report.mlockall);
    runtime::handle_termination_signals();
    config
}

fn finish(role: &str, result: &Result<RunOutcome, runtime::RunError>) -> Exit {
    match result {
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
            report_line(outcome);
            if outcome.tripped || outcome.fault.is_some() {
                Exit::Tripped
            } else {
                Exit::Done
            }
        }
        Err(e) => {
            tracing::error!(event = "exit", error = %e, "{role}: {e}");
            Exit::Failed
        }
    }
}
