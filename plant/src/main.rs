//! `tightloop-plant`: the simulated robot as a process, speaking the contract through the
//! driver runtime. A hardware driver is a binary like this one with its own `Driver`.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;
use plant::SimDriver;
use tightloop::realtime::CountingAllocator;
use tightloop_driver::{DriverArgs, SimulationArgs};

#[global_allocator]
static ALLOCATOR: CountingAllocator = CountingAllocator;

#[derive(Parser)]
#[command(name = "tightloop-plant", about = "The simulated five-bar robot as a tightloop plant process")]
struct Args {
    #[command(flatten)]
    driver: DriverArgs,
    #[command(flatten)]
    simulation: SimulationArgs,
    /// Scenario file whose true robot to simulate; the run is checked against the session.
    /// Without one, the run is the session's and the true robot the default scenario's.
    #[arg(long)]
    scenario: Option<PathBuf>,
    /// Robot description file; default: the shipped five-bar.
    #[arg(long)]
    robot: Option<PathBuf>,
}

fn main() -> ExitCode {
    let args = Args::parse();
    let driver = tightloop::process::load_robot(args.robot.as_deref())
        .map_err(|e| e.to_string())
        .and_then(|robot| SimDriver::new(robot, args.scenario.as_deref()).map_err(|e| e.to_string()));
    match driver {
        Ok(mut driver) => {
            let allocations = Some(CountingAllocator::count as fn() -> u64);
            tightloop_driver::run_simulation("plant", &mut driver, &args.driver, &args.simulation, allocations).into()
        }
        Err(e) => {
            eprintln!("tightloop-plant: {e}");
            ExitCode::FAILURE
        }
    }
}
