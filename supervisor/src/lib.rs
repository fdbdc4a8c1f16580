//! The supervisor: the `tightloop` command. The study runs plant and controller in one
//! process; `run` (the three-process service) launches them as children.

pub mod indices;
pub mod lockstep;
pub mod plots;
pub mod run;
pub mod study;

use std::path::Path;

use tightloop::{Robot, RobotParams};

/// The robot of a description file, or the shipped default.
pub fn load_robot(path: Option<&Path>) -> anyhow::Result<Robot> {
    let params: RobotParams = match path {
        Some(p) => tightloop::config::from_toml_file(p)?,
        None => RobotParams::default(),
    };
    Ok(Robot::new(params)?)
}
