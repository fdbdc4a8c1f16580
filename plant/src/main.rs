//! `tightloop-plant`: the simulated robot as a process, speaking the contract. The
//! supervisor launches it; a hardware driver would be a binary like this one with its own
//! [`plant::runtime::Driver`].

use std::process::ExitCode;
use std::time::Duration;

use clap::{Parser, ValueEnum};
use plant::runtime::{self, Driver, Mode, Pacing, RunConfig, Wait};
use plant::{Simulator, TrueRobot};
use tightloop::process::{report_line, ProcessArgs};
use tightloop::realtime::CountingAllocator;
use tightloop::{Scenario, Vec2};

#[global_allocator]
static ALLOCATOR: CountingAllocator = CountingAllocator;

#[derive(Clone, Copy, ValueEnum)]
enum PacingArg {
    Sleep,
    Hybrid,
    Spin,
}

#[derive(Clone, Copy, ValueEnum)]
enum WaitArg {
    Spin,
    Event,
}

#[derive(Parser)]
#[command(name = "tightloop-plant", about = "The simulated five-bar robot as a tightloop plant process")]
struct Args {
    #[command(flatten)]
    process: ProcessArgs,
    #[arg(long, value_enum, default_value = "hybrid")]
    pacing: PacingArg,
    /// Step only when the torque for each state has arrived (no wall clock).
    #[arg(long)]
    lockstep: bool,
    /// How lockstep waits for a torque.
    #[arg(long, value_enum, default_value = "event")]
    wait: WaitArg,
}

struct SimDriver {
    sim: Simulator,
    scenario: Scenario,
    case: u32,
    last_uncertainty: Option<Vec2>,
}

impl Driver for SimDriver {
    fn read(&mut self) -> Result<(Vec2, Vec2), String> {
        Ok(self.sim.state())
    }

    fn write(&mut self, tau: Vec2) -> Result<(), String> {
        self.last_uncertainty = self.sim.total_uncertainty(tau).ok();
        self.sim.advance(tau).map_err(|e| e.to_string())
    }

    fn safe_stop(&mut self) {
        // Zero torque: the simulation simply stops being driven.
        self.last_uncertainty = None;
    }

    fn uncertainty(&self) -> Option<Vec2> {
        self.last_uncertainty
    }

    fn set_case(&mut self, case: u32) -> bool {
        match u8::try_from(case).ok().and_then(|c| self.scenario.uncertainty_for(c)) {
            Some(u) => {
                self.sim.set_uncertainty(u);
                self.case = case;
                true
            }
            None => false,
        }
    }

    fn case(&self) -> u32 {
        self.case
    }
}

fn main() -> ExitCode {
    let args = Args::parse();
    let report = tightloop::realtime::set_up("plant", args.process.core, args.process.fifo_priority);
    report_line(&report);
    match run(&args) {
        Ok(outcome) => {
            report_line(&outcome);
            if outcome.tripped || outcome.fault.is_some() {
                ExitCode::from(3)
            } else {
                ExitCode::SUCCESS
            }
        }
        Err(e) => {
            eprintln!("tightloop-plant: {e}");
            ExitCode::FAILURE
        }
    }
}

fn run(args: &Args) -> Result<runtime::RunOutcome, Box<dyn std::error::Error>> {
    let (scenario, robot) = args.process.load()?;
    let (q0, dq0) = scenario.initial_state(&robot)?;
    let true_robot = TrueRobot { robot: robot.clone(), uncertainty: scenario.uncertainty() };
    let sim = Simulator::new(true_robot, q0, dq0, scenario.period_s(), scenario.substeps);
    let mut driver =
        SimDriver { sim, case: u32::from(scenario.case), scenario: scenario.clone(), last_uncertainty: None };
    let mode = if args.lockstep {
        Mode::Lockstep(match args.wait {
            WaitArg::Spin => Wait::Spin,
            WaitArg::Event => Wait::Event,
        })
    } else {
        Mode::Realtime(match args.pacing {
            PacingArg::Sleep => Pacing::Sleep,
            PacingArg::Hybrid => Pacing::Hybrid,
            PacingArg::Spin => Pacing::Spin,
        })
    };
    let config = RunConfig {
        prefix: args.process.prefix.clone(),
        mode,
        period_ns: scenario.period_ns(),
        cycles: scenario.cycles(),
        trip_after_misses: scenario.deadline.trip_after_misses,
        torque_limit: robot.torque_limit(),
        lockstep_timeout: Duration::from_secs(2),
        start_timeout: Duration::from_secs(20),
        steady_from: 100.min(scenario.cycles() / 2),
    };
    runtime::run(&mut driver, &config, Some(CountingAllocator::count))
}
