//! The simulated robot as a process, speaking the contract through the driver runtime. A
//! hardware driver is a binary like `tightloop-plant` with its own `Driver`.

use std::ffi::OsString;
use std::path::PathBuf;

use clap::Parser;
use tightloop_driver::{DriverArgs, SimulationArgs};

use crate::SimDriver;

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

/// The process, over its command line (`args[0]` is the program's name); `allocations`
/// counts the process's allocations, for the steady-loop check.
pub fn main<I, T>(args: I, allocations: Option<fn() -> u64>) -> u8
where
    I: IntoIterator<Item = T>,
    T: Into<OsString> + Clone,
{
    let args: Args = match tightloop::process::parse_command_line(args) {
        Ok(args) => args,
        Err(code) => return code,
    };
    let driver = tightloop::process::load_robot(args.robot.as_deref())
        .map_err(|e| e.to_string())
        .and_then(|robot| SimDriver::new(robot, args.scenario.as_deref()).map_err(|e| e.to_string()));
    match driver {
        Ok(mut driver) => {
            tightloop_driver::run_simulation("plant", &mut driver, &args.driver, &args.simulation, allocations).code()
        }
        Err(e) => {
            eprintln!("tightloop-plant: {e}");
            1
        }
    }
}
