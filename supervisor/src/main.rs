//! `tightloop`: the one command a user runs.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use clap::{Parser, Subcommand};
use serde_json::json;
use supervisor::study::{self, StudyOptions};
use tightloop::Vec2;

#[derive(Parser)]
#[command(name = "tightloop", version, about = "Real-time ANFTSMC control of a five-bar parallel manipulator")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// The paper's study (section 5, Table 2): 3 cases x 2 laws in lockstep simulation.
    Study {
        /// Output folder for study.json, the CSV traces and the figures.
        #[arg(long)]
        out: PathBuf,
        /// Gain preset: a shipped name (`paper`) or a path to a preset .toml file.
        #[arg(long, default_value = "paper")]
        preset: String,
        /// Control rate, Hz (1000 to 10000); default: the scenarios' 1000.
        #[arg(long)]
        rate: Option<u32>,
        /// Seconds per run; default: the scenarios' 10.
        #[arg(long)]
        duration: Option<f64>,
        /// Robot description file; default: the shipped five-bar.
        #[arg(long)]
        robot: Option<PathBuf>,
        /// Skip the PNG figures.
        #[arg(long)]
        no_plots: bool,
    },
    /// Prints the nominal model at one state as JSON: M, C q̇, G, the end effector, φ.
    Model {
        /// Active joint angles θ1,θ2 in rad.
        #[arg(long, value_parser = parse_pair, allow_hyphen_values = true)]
        q: Vec2,
        /// Active joint rates θ̇1,θ̇2 in rad/s.
        #[arg(long, value_parser = parse_pair, allow_hyphen_values = true, default_value = "0,0")]
        dq: Vec2,
        /// Robot description file; default: the shipped five-bar.
        #[arg(long)]
        robot: Option<PathBuf>,
    },
}

fn parse_pair(text: &str) -> Result<Vec2, String> {
    let parts: Vec<&str> = text.split(',').map(str::trim).collect();
    if parts.len() != 2 {
        return Err(format!("expected two comma-separated numbers, got `{text}`"));
    }
    let mut v = Vec2::zeros();
    for (i, p) in parts.iter().enumerate() {
        v[i] = p.parse::<f64>().map_err(|_| format!("`{p}` is not a number"))?;
        if !v[i].is_finite() {
            return Err(format!("`{p}` is not finite"));
        }
    }
    Ok(v)
}

fn model(q: Vec2, dq: Vec2, robot: Option<PathBuf>) -> anyhow::Result<()> {
    let robot = supervisor::load_robot(robot.as_deref())?;
    let d = robot.dynamics(q, dq)?;
    let (ee, _) = robot.forward_kinematics(q)?;
    let out = json!({
        "robot": robot.params().name,
        "q": [q[0], q[1]],
        "dq": [dq[0], dq[1]],
        "M": [[d.m[(0, 0)], d.m[(0, 1)]], [d.m[(1, 0)], d.m[(1, 1)]]],
        "Cdq": [d.c_dq[0], d.c_dq[1]],
        "G": [d.g[0], d.g[1]],
        "ee": [ee[0], ee[1]],
        "phi": [d.phi[0], d.phi[1]],
        "dphi": [d.dphi[0], d.dphi[1]],
    });
    println!("{}", serde_json::to_string_pretty(&out)?);
    Ok(())
}

fn run_study(options: StudyOptions, robot: Option<PathBuf>, out: PathBuf) -> anyhow::Result<()> {
    let robot = supervisor::load_robot(robot.as_deref())?;
    let started = Instant::now();
    let report = study::study(&robot, &options, &out)?;
    print!("{}", study::table(&report));
    println!("wrote {}/study.json, traces and figures in {:.1} s", out.display(), started.elapsed().as_secs_f64());
    Ok(())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Study { out, preset, rate, duration, robot, no_plots } => {
            run_study(StudyOptions { preset, rate_hz: rate, duration_s: duration, plots: !no_plots }, robot, out)
        }
        Command::Model { q, dq, robot } => model(q, dq, robot),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
