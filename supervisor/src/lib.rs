//! `tightloop`: the one command a user runs. This file parses the command line, validates
//! it into typed options and calls the crate of the verb: `tightloop-run` (run, report),
//! `tightloop-study` (study, tune), `tightloop-host` (doctor), `tightloop-conformance`,
//! `tightloop-record` (replay), the robot model (model). The binary and the Python package's
//! `tightloop` command both call [`main`].

use std::ffi::OsString;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::{Parser, Subcommand};
use serde_json::json;
use tightloop::contract::pacing::{Pacing, Wait};
use tightloop::contract::signals;
use tightloop::contract::text::{printable, printable_lines};
use tightloop::scenario::Drill;
use tightloop::{LawKind, Scenario, Vec2};
use tightloop_fleet::{CommandKind, Loop, ZenohArgs};
use tightloop_run::run::{PlantKind, RunOptions};
use tightloop_study::study::{self, StudyOptions};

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
        /// One scenario (a .toml file or a shipped name) instead of the paper's three cases:
        /// both laws on it, its `[[schedule]]` applied, and each step's windows in study.json.
        #[arg(long)]
        scenario: Option<String>,
        /// Gain preset: `tuned` (the tuned preset for the rate), `paper` (Table 1), a shipped
        /// name (`tuned-1khz`, `tuned-10khz`) or a path to a preset .toml file.
        #[arg(long, default_value = "tuned")]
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
        /// Also run the preset on conditions it was not tuned on (model inertia ±20 %, rate
        /// halved, case 3 disturbance doubled) and write robust.json.
        #[arg(long)]
        robust: bool,
        /// A law of your own beside the paper's: its program and arguments, as for `run
        /// --controller-cmd`. Each case is a supervised lockstep run of it (DIR/caseN_own/).
        #[arg(long, value_name = "CMD", value_parser = parse_controller_cmd)]
        controller_cmd: Option<String>,
    },
    /// Searches a law's gains by particle swarm over lockstep simulations of the cases;
    /// writes the tuned preset, every evaluation, tune.json and objective.png.
    Tune(TuneArgs),
    /// A supervised run: plant and controller as separate processes over iceoryx2.
    Run(RunArgs),
    /// Is this host ready for a real-time loop? Kernel and limits, a gap sampler on each loop
    /// core alone and on both at once, a wake-up test per pacing, and a verdict per rate.
    Doctor {
        /// Seconds per measurement (the whole check takes about 4.5 times this).
        #[arg(long, default_value_t = 3.0, allow_negative_numbers = true)]
        seconds: f64,
        /// Print the report as JSON on stdout instead of the tables.
        #[arg(long)]
        json: bool,
        /// Also write DIR/doctor.json.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Does a plant speak the contract? Runs it (through the shell, `{prefix}` replaced)
    /// against a harness that plays supervisor and controller; or a controller, against one
    /// that plays plant and supervisor. Writes DIR/conformance.json.
    Conformance {
        /// The plant's command line, e.g. 'target/release/tightloop-plant --prefix {prefix}'.
        #[arg(long, required_unless_present = "controller_cmd", conflicts_with = "controller_cmd")]
        plant_cmd: Option<String>,
        /// Or a controller's: a law's program and its arguments, to which the controller's
        /// arguments are appended as `run --controller-cmd` does; the harness plays plant and
        /// supervisor (docs/law.md).
        #[arg(long, value_name = "CMD", value_parser = parse_controller_cmd)]
        controller_cmd: Option<String>,
        #[arg(long)]
        out: PathBuf,
    },
    /// Rebuilds a run's report.json, summary, trace, outcomes and figures from its recording
    /// (run.mcap), with this tightloop's accounting.
    Report {
        /// The run's output folder.
        dir: PathBuf,
        /// Where to write the rebuilt files (default: the run folder itself; run.mcap is never
        /// touched).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Feeds a recorded run's states through the controller offline and compares each torque
    /// with the recorded one, bit for bit; prints the first cycle that differs.
    Replay {
        /// The run's output folder (scenario.toml, trace.csv, report.json).
        dir: PathBuf,
        /// Replay through this law's command instead (a run of `--controller-cmd`): it is
        /// launched against a fake plant fed the recorded states. A recording's own command is
        /// never run unless given here.
        #[arg(long, value_name = "CMD", value_parser = parse_controller_cmd)]
        controller_cmd: Option<String>,
    },
    /// Every live loop this host can see on Zenoh: a table refreshed in place, or one JSON
    /// line per loop per second; a loop whose status stops is marked stale (docs/fleet.md).
    Watch {
        /// One JSON line per loop per second instead of the table.
        #[arg(long)]
        json: bool,
        /// End after this many seconds (default: until Ctrl-C).
        #[arg(long)]
        seconds: Option<f64>,
        #[command(flatten)]
        zenoh: ZenohArgs,
    },
    /// Sends a running loop a command over Zenoh, as USER; its access control decides.
    #[command(name = "command")]
    Remote {
        /// The loop, HOST/PREFIX as `tightloop watch` names it.
        #[arg(long, value_parser = Loop::parse)]
        to: Loop,
        /// Who sends it: the user of your Zenoh credentials (the key it goes on says so).
        #[arg(long = "as", value_name = "USER")]
        user: String,
        #[command(subcommand)]
        command: RemoteVerb,
        /// Seconds to wait for the loop's answer.
        #[arg(long, default_value_t = 3.0)]
        timeout: f64,
        #[command(flatten)]
        zenoh: ZenohArgs,
    },
    /// Explains any periodic thread's cycles from the kernel's record alone (root): each
    /// cycle's due time, wake-up, time on CPU, on time or late, and each episode of bad cycles
    /// with its cause. Writes DIR/observe.json (docs/observe.md).
    Observe {
        /// A running process: all its threads, and those it creates while observed.
        #[arg(long, conflicts_with_all = ["tid", "command"], required_unless_present_any = ["tid", "command"])]
        pid: Option<u32>,
        /// One thread of a process.
        #[arg(long, conflicts_with = "command")]
        tid: Option<u32>,
        /// The loop's period (e.g. 1ms, 100us); default: inferred per thread from its cycles.
        #[arg(long, value_parser = parse_duration_ns)]
        period: Option<u64>,
        /// The deadline from each cycle's due time; default: the period.
        #[arg(long, value_parser = parse_duration_ns)]
        deadline: Option<u64>,
        /// Wake-up latencies over this are counted per thread (cyclictest's threshold).
        #[arg(long, value_parser = parse_duration_ns, default_value = "100us")]
        threshold: u64,
        /// End after this many seconds (default: when the program ends, or on Ctrl-C).
        #[arg(long)]
        seconds: Option<f64>,
        /// Output folder for observe.json (and cycles.csv).
        #[arg(long, default_value = "out/observe")]
        out: PathBuf,
        /// Also write every cycle to DIR/cycles.csv.
        #[arg(long)]
        cycles_csv: bool,
        /// No line every second while observing.
        #[arg(long)]
        quiet: bool,
        /// A program to launch and observe from its start: `-- PROGRAM ARGS...`.
        #[arg(last = true, value_name = "PROGRAM")]
        command: Vec<String>,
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

/// What `tightloop command` asks of a loop.
#[derive(Subcommand, Clone, Copy)]
enum RemoteVerb {
    /// Stop now: the plant stops safely, and the report names who stopped it.
    Stop,
    /// Switch the disturbance case from the next cycle on.
    SetCase {
        #[arg(value_parser = clap::value_parser!(u32).range(1..=3))]
        case: u32,
    },
    /// Start a drill now, as KIND[:ARG] (e.g. stop-controller:10, delay-controller:800x5);
    /// the report tracks it as it tracks the scenario's.
    Drill {
        #[arg(value_parser = parse_drill_now)]
        drill: Drill,
    },
}

fn parse_drill_now(text: &str) -> Result<Drill, String> {
    Drill::parse_now(text)
}

/// `tightloop tune --box`: which search box (the adaptive one takes `--switching-cap`).
#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum BoxKind {
    Span,
    Adaptive,
}

/// What `tightloop tune` minimises.
#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum ObjectiveKind {
    Penalised,
    Rmse,
}

/// The flags of `tightloop run`.
#[derive(clap::Args)]
struct RunArgs {
    /// Scenario file, or a shipped name (default, case1, case2, case3).
    #[arg(long, default_value = "default")]
    scenario: String,
    /// Run one case throughout (drops the scenario's schedule).
    #[arg(long)]
    case: Option<u8>,
    /// Control rate, Hz (1000 to 10000).
    #[arg(long)]
    rate: Option<u32>,
    /// Seconds.
    #[arg(long)]
    duration: Option<f64>,
    /// The control law (default: the scenario's).
    #[arg(long, value_enum)]
    law: Option<LawKind>,
    /// Gain preset name or file.
    #[arg(long)]
    preset: Option<String>,
    /// A control law of your own where the shipped controller would go: CMD is its program
    /// and own arguments, run by /bin/sh, to which the supervisor appends the controller's
    /// arguments (--scenario, --prefix, --core, ...; docs/law.md). It is pinned, FIFO and
    /// PM QoS as the shipped one; --standby launches a second one.
    #[arg(long, value_name = "CMD", conflicts_with_all = ["law", "preset"], value_parser = parse_controller_cmd)]
    controller_cmd: Option<String>,
    /// How the controller waits for a state sample (and lockstep for a torque):
    /// `predictive` sleeps until shortly before the next state is due, then spins. By
    /// default predictive on the clock (docs/deadline.md, "The controller's wait") and
    /// event in lockstep, which has no clock to predict from.
    #[arg(long, value_enum)]
    wait: Option<Wait>,
    /// How the plant paces its cycles. `sleep` by default: on a shared VM a spinning
    /// process loses more to the host (docs/performance.md, "Defaults from evidence").
    #[arg(long, value_enum, default_value = "sleep")]
    pacing: Pacing,
    /// Simulation only: the plant steps when each torque arrives, with no wall clock.
    #[arg(long)]
    lockstep: bool,
    /// `sim` launches the simulated plant; `external` attaches to a plant started elsewhere
    /// (a hardware driver) under the same prefix.
    #[arg(long, value_enum, default_value = "sim")]
    plant: PlantKind,
    /// Service prefix of this robot instance.
    #[arg(long, default_value = "tightloop", value_parser = tightloop::contract::parse_prefix)]
    prefix: String,
    /// SCHED_FIFO priority for plant and controller; 0 for none. On by default: with the
    /// defaults (a predictive wait, asleep but for about 50 µs a period; sleep pacing) FIFO
    /// keeps other tasks, the supervisor included, from preempting the loop. Where it is
    /// refused the report says so. Avoid it with spinning waits on two cores: RT throttling
    /// then stalls the spinner.
    #[arg(long, default_value_t = 50, value_parser = clap::value_parser!(i32).range(0..=99))]
    fifo_priority: i32,
    /// Robot description file; default: the shipped five-bar.
    #[arg(long)]
    robot: Option<PathBuf>,
    /// A fault on purpose, KIND@T[:ARG], repeatable: kill-controller@T,
    /// stop-controller@T:MS, delay-controller@T:US[xN], nan-torque@T, limit-torque@T,
    /// kill-plant@T, stop-supervisor@T:MS, hog-controller-core@T:MS (also `[[drill]]` in a
    /// scenario).
    #[arg(long = "drill", value_name = "KIND@T[:ARG]", value_parser = parse_drill)]
    drills: Vec<Drill>,
    /// A hot-standby controller beside the primary (also `[standby]` in a scenario): it
    /// answers the same states, its law state is checked against the primary's on every
    /// cycle, and the plant takes it over when the primary misses M cycles in a row.
    #[arg(long)]
    standby: bool,
    /// M, the primary's misses in a row before the takeover (implies --standby); below
    /// the trip rule's N.
    #[arg(long, value_name = "M")]
    takeover_after: Option<u32>,
    /// Check the scenario with the flags and the robot, print what would run, and exit
    /// (nothing is launched, nothing written).
    #[arg(long)]
    dry_run: bool,
    /// Output folder.
    #[arg(long, default_value = "out/run")]
    out: PathBuf,
    /// No live status block: a plain line every 10 s instead (as without a terminal).
    #[arg(long)]
    quiet: bool,
    /// Serve the run live on Foxglove's WebSocket protocol (Foxglove: Open connection,
    /// ws://ADDR:PORT); the address defaults to 127.0.0.1:8765.
    #[arg(long, value_name = "ADDR:PORT", num_args = 0..=1, default_missing_value = "127.0.0.1:8765")]
    foxglove: Option<String>,
    /// The most Foxglove clients served at once; one more is refused (HTTP 503).
    #[arg(long, value_name = "N", default_value_t = tightloop_live::DEFAULT_MAX_CLIENTS as u16,
        value_parser = clap::value_parser!(u16).range(1..=tightloop_live::MAX_CLIENTS_LIMIT as i64))]
    foxglove_max_clients: u16,
    #[command(flatten)]
    host: HostSetupArgs,
    #[command(flatten)]
    zenoh: ZenohArgs,
}

/// A duration with its unit: `1ms`, `100us` (or `100µs`), `250ns`, `0.5s`; in ns, above 0.
fn parse_duration_ns(text: &str) -> Result<u64, String> {
    let t = text.trim();
    let (number, scale) = [("ns", 1.0), ("us", 1e3), ("µs", 1e3), ("ms", 1e6), ("s", 1e9)]
        .iter()
        .find_map(|(unit, scale)| t.strip_suffix(unit).map(|n| (n, *scale)))
        .ok_or_else(|| format!("{text:?}: a duration with its unit, e.g. 1ms, 100us, 250ns or 0.5s"))?;
    let value: f64 = number.trim().parse().map_err(|_| format!("{text:?}: {number:?} is not a number"))?;
    let ns = value * scale;
    if !(ns.is_finite() && (1.0..=3.6e12).contains(&ns)) {
        return Err(format!("{text:?}: from 1 ns to one hour"));
    }
    Ok(ns.round() as u64)
}

/// `tightloop observe`.
#[allow(clippy::too_many_arguments)]
fn observe(
    pid: Option<u32>,
    tid: Option<u32>,
    command: Vec<String>,
    judgement: tightloop_observe::Judgement,
    seconds: Option<f64>,
    out: PathBuf,
    cycles_csv: bool,
    quiet: bool,
) -> anyhow::Result<()> {
    use tightloop_observe::Target;
    if seconds.is_some_and(|s| !(s.is_finite() && s > 0.0)) {
        anyhow::bail!("--seconds must be a number of seconds above 0");
    }
    let target = match (pid, tid) {
        (Some(p), _) => Target::Pid(p),
        (_, Some(t)) => Target::Tid(t),
        _ => Target::Launch(command),
    };
    let options = tightloop_observe::ObserveOptions { target, judgement, seconds, out, cycles_csv, quiet };
    let report = tightloop_observe::observe(&options, &signals::requested)?;
    eprint!("{}", printable_lines(&tightloop_observe::summary(&report)));
    eprintln!("wrote {}", options.out.join("observe.json").display());
    Ok(())
}

/// `tightloop watch`: until `seconds` or Ctrl-C.
fn watch(zenoh: &ZenohArgs, json: bool, seconds: Option<f64>) -> anyhow::Result<()> {
    if !zenoh.enabled() {
        anyhow::bail!("watch needs Zenoh: --zenoh-connect ENDPOINT, --zenoh-listen ENDPOINT or --zenoh-config FILE");
    }
    if seconds.is_some_and(|s| !(s.is_finite() && s >= 0.0)) {
        anyhow::bail!("--seconds must be a number of seconds, 0 or more");
    }
    signals::catch();
    let options = tightloop_fleet::WatchOptions { json, seconds };
    tightloop_fleet::watch(zenoh, &options, &signals::requested)?;
    Ok(())
}

/// A command line of the user's: one program and its arguments, to which the supervisor
/// appends the controller's (`exec CMD "$@"`). What would lose or misroute those arguments, or
/// take the ready line from the supervisor, is refused by name: a pipe, a list, a redirection,
/// a comment, a trailing backslash, a leading `NAME=value` (exec would run it as a program).
fn parse_controller_cmd(text: &str) -> Result<String, String> {
    let wrap = "put it in a script and give the script";
    if text.trim().is_empty() {
        return Err("the command is empty: give the law's program, e.g. `./target/release/pd-law`".to_owned());
    }
    if text.contains(['\n', '\r', '\0']) {
        return Err("the command must be one line".to_owned());
    }
    if let Some(c) = text.chars().find(|c| matches!(c, ';' | '&' | '|' | '>' | '<' | '#')) {
        return Err(format!(
            "`{c}`: the command is one program and its arguments, and the controller's arguments are appended to it; {wrap}"
        ));
    }
    if text.trim_end().ends_with('\\') {
        return Err("the command ends with a backslash, which would glue the first appended argument to it".to_owned());
    }
    let first = text.split_whitespace().next().unwrap_or_default();
    if first
        .split_once('=')
        .is_some_and(|(name, _)| !name.is_empty() && name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_'))
    {
        return Err(format!("`{first}`: an environment assignment before the program is not run as one here; {wrap}, or export it before `tightloop run`"));
    }
    Ok(text.to_owned())
}

fn parse_drill(text: &str) -> Result<Drill, String> {
    Drill::parse(text).map_err(|e| e.to_string())
}

/// `--law` of `tune`: one law, or `both`.
#[derive(Debug, Clone)]
struct Laws(Vec<LawKind>);

fn parse_laws(text: &str) -> Result<Laws, String> {
    if text == "both" {
        return Ok(Laws(LawKind::ALL.to_vec()));
    }
    <LawKind as clap::ValueEnum>::from_str(text, false)
        .map(|law| Laws(vec![law]))
        .map_err(|_| format!("`{text}`: one of nftsmc, anftsmc, both"))
}

/// The flags of `tightloop tune`.
#[derive(clap::Args)]
struct TuneArgs {
    /// The law to tune, or `both` (one after the other, same budget and seed).
    #[arg(long, value_parser = parse_laws)]
    law: Laws,
    /// The cases the objective averages over.
    #[arg(long, value_delimiter = ',', default_value = "1,2,3", conflicts_with = "scenario")]
    cases: Vec<u8>,
    /// Tune on one scenario instead (a .toml file or a shipped name), its `[[schedule]]`
    /// applied: the objective is that scenario's alone.
    #[arg(long)]
    scenario: Option<String>,
    /// The search box: `span` (a factor --span either way of the start) or `adaptive` (one
    /// that keeps ANFTSMC's adaptation on and caps the fixed switching gain; docs/tuning.md).
    #[arg(long = "box", value_enum, default_value = "span")]
    search_box: BoxKind,
    /// With `--box adaptive`: the cap on the fixed switching gain, rad/s² (k̂d for ANFTSMC,
    /// m0 + ξ for NFTSMC).
    #[arg(long, value_name = "RAD_S2")]
    switching_cap: Option<f64>,
    /// The objective: `penalised` (RMSE plus the clamp and chattering penalties) or `rmse`
    /// (the settled RMSE alone, with --max-clamped and --max-chattering as constraints).
    #[arg(long, value_enum, default_value = "penalised")]
    objective: ObjectiveKind,
    /// With `--objective rmse`: the largest fraction of cycles the torque clamp may bind.
    #[arg(long, default_value_t = 0.01)]
    max_clamped: f64,
    /// With `--objective rmse`: the largest chattering index, N m/s.
    #[arg(long, default_value_t = 1e4)]
    max_chattering: f64,
    /// Control rate of the simulations, Hz (1000 to 10000).
    #[arg(long, default_value_t = 1000)]
    rate: u32,
    /// Evaluations per law (each one simulates every case), rounded down to whole
    /// generations of the swarm.
    #[arg(long, default_value_t = 360)]
    budget: usize,
    /// Seed of the swarm: the same seed gives the same search.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Swarm size.
    #[arg(long, default_value_t = 12)]
    particles: usize,
    /// The preset the search starts from and whose gains centre the ranges.
    #[arg(long, default_value = "paper")]
    start: String,
    /// Name written into the tuned preset; default tuned-<rate>.
    #[arg(long)]
    name: Option<String>,
    /// Seconds per simulation; default: the scenarios' 10.
    #[arg(long)]
    duration: Option<f64>,
    /// RK4 steps per control period in the searched simulations; default: the scenarios'
    /// (10). The study of the result always uses the scenarios' own.
    #[arg(long)]
    substeps: Option<u32>,
    /// The factor either way a log-scaled gain may move from the start preset.
    #[arg(long, default_value_t = tightloop_study::tune::LOG_SPAN)]
    span: f64,
    /// CPU seconds of search per law (all cores together): no generation starts after it
    /// is spent (whichever of this and --budget comes first). One law per run; the record
    /// says how many evaluations were made, so `--budget` reproduces the search.
    #[arg(long)]
    cpu_budget: Option<f64>,
    /// Objective penalty, rad per unit fraction of cycles the torque clamp bound.
    #[arg(long, default_value_t = tightloop_study::tune::Weights::default().clamp)]
    clamp_weight: f64,
    /// Objective penalty, rad per N m/s of chattering index.
    #[arg(long, default_value_t = tightloop_study::tune::Weights::default().chattering)]
    chattering_weight: f64,
    /// Robot description file; default: the shipped five-bar.
    #[arg(long)]
    robot: Option<PathBuf>,
    /// Output folder.
    #[arg(long)]
    out: PathBuf,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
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

fn doctor(seconds: f64, json: bool, out: Option<PathBuf>) -> anyhow::Result<()> {
    let report = tightloop_host::doctor::run(seconds, out.as_deref(), json)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", tightloop_host::doctor::table(&report));
    }
    Ok(())
}

fn model(q: Vec2, dq: Vec2, robot: Option<PathBuf>) -> anyhow::Result<()> {
    let robot = tightloop::process::load_robot(robot.as_deref())?;
    let d = robot.dynamics(q, dq)?;
    let (ee, phi) = robot.forward_kinematics(q)?;
    let out = json!({
        "robot": robot.params().name,
        "q": [q[0], q[1]],
        "dq": [dq[0], dq[1]],
        "M": [[d.m[(0, 0)], d.m[(0, 1)]], [d.m[(1, 0)], d.m[(1, 1)]]],
        "Cdq": [d.c_dq[0], d.c_dq[1]],
        "G": [d.g[0], d.g[1]],
        "ee": [ee[0], ee[1]],
        "phi": [phi[0], phi[1]],
        "dphi": [d.dphi[0], d.dphi[1]],
    });
    println!("{}", serde_json::to_string_pretty(&out)?);
    Ok(())
}

fn run_study(
    options: StudyOptions,
    robust: bool,
    robot_file: Option<PathBuf>,
    controller_cmd: Option<String>,
    out: PathBuf,
) -> anyhow::Result<()> {
    let robot = tightloop::process::load_robot(robot_file.as_deref())?;
    let started = Instant::now();
    let run_own = |scenario: &Scenario, dir: &std::path::Path| {
        own_law_case(controller_cmd.as_deref().unwrap_or_default(), robot_file.as_ref(), &robot, scenario, dir)
    };
    let own = controller_cmd.as_ref().map(|cmd| study::OwnLaw { cmd: cmd.clone(), run: &run_own });
    let report = study::study(&robot, &options, own.as_ref(), &out)?;
    print!("{}", study::table(&report));
    println!("wrote {}/study.json, traces and figures in {:.1} s", out.display(), started.elapsed().as_secs_f64());
    if robust {
        let started = Instant::now();
        let scenarios = study::scenarios(&robot, &options)?;
        let preset = controller::Preset::load(&options.preset, report.rate_hz)?;
        let check = tightloop_study::robust::check(&robot, &scenarios, &preset)?;
        print!("{}", tightloop_study::robust::table(&check));
        let path = out.join("robust.json");
        std::fs::write(&path, serde_json::to_string_pretty(&check)? + "\n")
            .with_context(|| format!("writing {}", path.display()))?;
        println!("wrote {} in {:.1} s", path.display(), started.elapsed().as_secs_f64());
    }
    Ok(())
}

/// One case of the study with the user's law: a supervised lockstep run (`tightloop run
/// --lockstep --controller-cmd CMD`) into `dir`, its cycles read back from its trace. A run
/// that ended early, or whose error left the divergence limit, is cut there, as the study's
/// own lockstep runs are.
fn own_law_case(
    cmd: &str,
    robot_file: Option<&PathBuf>,
    robot: &tightloop::Robot,
    scenario: &Scenario,
    dir: &std::path::Path,
) -> anyhow::Result<study::OwnRun> {
    let options = RunOptions {
        scenario: scenario.clone(),
        robot_file: robot_file.cloned(),
        robot: robot.clone(),
        wait: Wait::Event,
        pacing: Pacing::Sleep,
        lockstep: true,
        plant: PlantKind::Sim,
        controller: tightloop_run::launch::Program::Command(cmd.to_owned()),
        prefix: format!("tl-study-{}-case{}", std::process::id(), scenario.case),
        out: dir.to_owned(),
        fifo_priority: None,
        view: tightloop_live::terminal::View::Lines,
        foxglove: None,
        foxglove_max_clients: 1,
        kernel_record: None,
        cpu_dma_latency_us: None,
        zenoh: ZenohArgs::default(),
        warnings: Vec::new(),
    };
    let report = tightloop_run::run::run(&options)?;
    let law = report["law"].as_str().unwrap_or("own law").to_owned();
    let read = tightloop_record::replay::read_cycles(&dir.join("trace.csv"))?;
    let mut cycles = read.cycles;
    let mut diverged = None;
    if let Some(i) = cycles.iter().position(|c| tightloop_study::lockstep::diverges(scenario, c).is_some()) {
        diverged = tightloop_study::lockstep::diverges(scenario, &cycles[i]);
        cycles.truncate(i + 1);
    } else if let Some(k) = read.first_unanswered {
        diverged = Some(format!("cycle {k}: the law did not answer it (the record stops there)"));
    } else if (cycles.len() as u64) < scenario.cycles() {
        let reasons: Vec<&str> =
            report["verdict_reasons"].as_array().into_iter().flatten().filter_map(|r| r.as_str()).collect();
        diverged = Some(format!(
            "the run ended after {} of {} cycles: {}",
            cycles.len(),
            scenario.cycles(),
            reasons.join("; ")
        ));
    }
    println!(
        "case {}, the law `{law}`: a supervised lockstep run of {} cycles in {} (verdict {})",
        scenario.case,
        cycles.len(),
        dir.display(),
        report["verdict"].as_str().unwrap_or("none")
    );
    let first_fault = report["processes"]["controller_outcome"]["fault"].as_str().map(str::to_owned);
    Ok(study::OwnRun {
        law,
        cycles,
        diverged_reason: diverged,
        controller_faults: report["controller_faults"].as_u64().unwrap_or(0),
        first_fault,
    })
}

fn run_tune(args: TuneArgs) -> anyhow::Result<()> {
    let robot = tightloop::process::load_robot(args.robot.as_deref())?;
    let scenario = args.scenario.as_deref().map(load_scenario).transpose()?;
    let options = tightloop_study::tune::TuneOptions {
        laws: args.law.0,
        cases: scenario.as_ref().map_or(args.cases, |s| vec![s.case]),
        scenario,
        rate_hz: args.rate,
        budget: args.budget,
        seed: args.seed,
        particles: args.particles,
        start: args.start,
        name: args.name,
        duration_s: args.duration,
        substeps: args.substeps,
        span: args.span,
        cpu_budget_s: args.cpu_budget,
        weights: tightloop_study::tune::Weights { clamp: args.clamp_weight, chattering: args.chattering_weight },
        constraints: (args.objective == ObjectiveKind::Rmse).then_some(tightloop_study::tune::Constraints {
            max_clamped: args.max_clamped,
            max_chattering: args.max_chattering,
        }),
        search_box: match (args.search_box, args.switching_cap) {
            (BoxKind::Span, None) => tightloop_study::tune::SearchBox::Span,
            (BoxKind::Span, Some(_)) => anyhow::bail!("--switching-cap bounds the adaptive box: add --box adaptive"),
            (BoxKind::Adaptive, cap) => tightloop_study::tune::SearchBox::Adaptive {
                switching_cap: cap.unwrap_or(tightloop_study::tune::SWITCHING_CAP),
            },
        },
        progress: !args.quiet && std::io::IsTerminal::is_terminal(&std::io::stderr()),
    };
    let out = args.out;
    let report = tightloop_study::tune::tune(&robot, &options, &out)?;
    print!("{}", tightloop_study::tune::summary(&report));
    println!(
        "wrote {}, evaluations_*.csv, tune.json and objective.png in {}",
        report.preset_file.display(),
        out.display()
    );
    Ok(())
}

/// How the run sets up and watches the host.
#[derive(Debug, Clone, Copy, clap::Args)]
struct HostSetupArgs {
    /// Do not record the kernel's scheduling, timer and interrupt events of the loop's cores
    /// (by default they are, where tracefs can be opened, to name each miss's cause).
    #[arg(long)]
    no_kernel_record: bool,
    /// How the kernel's record is read: its binary pages (the kernel only copies them), or
    /// its text, which the kernel formats on the loop's cores (to measure the difference).
    #[arg(long, value_enum, default_value = "binary", conflicts_with = "no_kernel_record")]
    kernel_reader: tightloop_kernel::Reader,
    /// Plant and controller hold PM QoS (/dev/cpu_dma_latency) at this many µs for the
    /// run, so that a wake-up is not also a wake from a deep idle state (0: the CPUs poll,
    /// as cyclictest sets them).
    #[arg(long, value_name = "US", default_value_t = 0, conflicts_with = "no_pm_qos")]
    cpu_dma_latency: u32,
    /// Leave PM QoS alone (the CPUs may enter any idle state between cycles).
    #[arg(long)]
    no_pm_qos: bool,
}

/// A scenario file (`.toml`) or a shipped name.
fn load_scenario(name: &str) -> anyhow::Result<Scenario> {
    Ok(if name.ends_with(".toml") {
        tightloop::config::from_toml_file::<Scenario>(std::path::Path::new(name))?
    } else {
        Scenario::shipped(name)?
    })
}

/// The scenario the flags make of `args.scenario`: overrides applied, then validated.
fn scenario_of(args: &RunArgs) -> anyhow::Result<Scenario> {
    use tightloop::config::Validate;
    let mut s = load_scenario(&args.scenario)?;
    if let Some(case) = args.case {
        s.case = case;
        s.uncertainty = None;
        s.schedule.clear();
    }
    if let Some(rate) = args.rate {
        s.rate_hz = rate;
    }
    if let Some(d) = args.duration {
        s.duration_s = d;
        s.settle_s = s.settle_s.min(d / 2.0);
    }
    if let Some(law) = args.law {
        s.controller.law = law;
    }
    if let Some(p) = &args.preset {
        s.controller.preset = p.clone();
    }
    s.drill.extend(args.drills.iter().cloned());
    if args.lockstep && !s.drill.is_empty() {
        anyhow::bail!("--drill: drills need the clock; a lockstep run has none");
    }
    if args.standby || args.takeover_after.is_some() {
        let mut standby = s.standby.unwrap_or_default();
        if let Some(m) = args.takeover_after {
            standby.takeover_after_misses = m;
        }
        s.standby = Some(standby);
    }
    s.validate().map_err(|e| anyhow::anyhow!("{e}")).with_context(|| format!("the scenario {}", flags_given(args)))?;
    Ok(s)
}

/// "`default` with --rate 10000 --duration 5", as the user gave it.
fn flags_given(args: &RunArgs) -> String {
    let mut given = Vec::new();
    if let Some(case) = args.case {
        given.push(format!("--case {case}"));
    }
    if let Some(rate) = args.rate {
        given.push(format!("--rate {rate}"));
    }
    if let Some(d) = args.duration {
        // As typed, near enough: 0.5, 10, 1e-9, 1e19.
        let text = if (1e-3..1e7).contains(&d.abs()) { format!("{d}") } else { format!("{d:e}") };
        given.push(format!("--duration {text}"));
    }
    given.extend(args.drills.iter().map(|d| format!("--drill {}", d.label())));
    if let Some(m) = args.takeover_after {
        given.push(format!("--takeover-after {m}"));
    }
    match given.is_empty() {
        true => format!("`{}`", args.scenario),
        false => format!("`{}` with {}", args.scenario, given.join(" ")),
    }
}

/// The run's record must fit where it goes: refused before launch, with the numbers.
fn check_disk(s: &Scenario, args: &RunArgs) -> anyhow::Result<()> {
    let need = s.cycles().saturating_mul(tightloop_run::run::RECORD_BYTES_PER_CYCLE);
    let Some(free) = tightloop::process::disk_free_bytes(&args.out) else { return Ok(()) };
    anyhow::ensure!(
        need <= free,
        "the scenario {}: {} cycles; their record (run.mcap, trace.csv, outcomes.csv, about {} bytes a cycle) needs {}, and {} has {} free",
        flags_given(args),
        s.cycles(),
        tightloop_run::run::RECORD_BYTES_PER_CYCLE,
        tightloop::process::fmt_bytes(need),
        args.out.display(),
        tightloop::process::fmt_bytes(free)
    );
    Ok(())
}

/// The controller's wait: the flag's, or the default for the run's clock, checked against
/// the rest of the run.
fn wait_of(args: &RunArgs, s: &Scenario) -> anyhow::Result<Wait> {
    let wait = args.wait.unwrap_or(if args.lockstep { Wait::Event } else { Wait::Predictive });
    if args.lockstep && wait == Wait::Predictive {
        anyhow::bail!("--wait predictive: it predicts when the next state is due from the clock, and a lockstep run has none; use spin or event");
    }
    if args.lockstep && s.standby.is_some() {
        anyhow::bail!("--standby: a takeover is decided by missed deadlines, and a lockstep run has none");
    }
    // The standby shares the primary's core one FIFO priority below it: it runs in the rest
    // of the period only if the primary blocks, and below it only if there is a below.
    if s.standby.is_some() && args.fifo_priority > 0 {
        if wait == Wait::Spin {
            anyhow::bail!("--standby with --wait spin and SCHED_FIFO: a spinning primary would starve the standby on their shared core; use --wait event or --fifo-priority 0");
        }
        if args.fifo_priority < 2 {
            anyhow::bail!("--standby needs --fifo-priority 2 or more (the standby runs one below the primary), or 0");
        }
    }
    Ok(wait)
}

fn dry_run(s: &Scenario, robot: &tightloop::Robot, controller_cmd: Option<&str>) -> anyhow::Result<()> {
    s.check_workspace(robot)?;
    // A law of the user's own takes no preset of ours: it is checked when it is launched.
    let law = match controller_cmd {
        Some(cmd) => format!("the law of `{}`", printable(cmd)),
        None => {
            controller::Preset::load(&s.controller.preset, s.rate_hz)?;
            format!("law {}, preset {}", s.controller.law, printable(&s.controller.preset))
        }
    };
    // The session carries the case switches within the run; steps after its end never apply.
    let after_end = s.step_cycles().filter(|&(k, _)| k > s.cycles()).count();
    println!(
        "ok: {} at {} Hz for {} s ({} cycles), case {}, {}, {} case switches, {} parameter steps{}, {} drills{}",
        printable(&s.name),
        s.rate_hz,
        s.duration_s,
        s.cycles(),
        s.case,
        law,
        s.switch_cycles().count(),
        s.schedule.iter().filter(|st| st.steps_parameters()).count(),
        if after_end > 0 {
            format!(" ({after_end} steps after the run's end, which never apply)")
        } else {
            String::new()
        },
        s.drill.len(),
        s.standby.map(|st| format!(", standby after {} misses", st.takeover_after_misses)).unwrap_or_default()
    );
    Ok(())
}

/// `tightloop run`: parse into typed options, then the supervised run. Returns whether the
/// verdict was pass.
fn run_supervised(args: RunArgs) -> anyhow::Result<bool> {
    let s = scenario_of(&args)?;
    let wait = wait_of(&args, &s)?;
    check_disk(&s, &args)?;
    let robot = tightloop::process::load_robot(args.robot.as_deref())?;
    // A bad or busy --foxglove address is one error before anything is taken or written.
    if let Some(addr) = &args.foxglove {
        tightloop_live::check_address(addr)?;
    }
    if args.dry_run {
        dry_run(&s, &robot, args.controller_cmd.as_deref())?;
        return Ok(true);
    }
    let warnings =
        if args.lockstep { Vec::new() } else { tightloop_host::doctor::warnings_for(s.rate_hz, &s.deadline) };
    let out = args.out.clone();
    let options = RunOptions {
        scenario: s,
        robot_file: args.robot,
        robot,
        wait,
        pacing: args.pacing,
        lockstep: args.lockstep,
        plant: args.plant,
        controller: match args.controller_cmd {
            Some(cmd) => tightloop_run::launch::Program::Command(cmd),
            None => tightloop_run::launch::Program::Beside("tightloop-controller"),
        },
        prefix: args.prefix,
        out: args.out,
        fifo_priority: (args.fifo_priority > 0).then_some(args.fifo_priority),
        view: if !args.quiet && std::io::IsTerminal::is_terminal(&std::io::stderr()) {
            tightloop_live::terminal::View::Block
        } else {
            tightloop_live::terminal::View::Lines
        },
        foxglove: args.foxglove,
        foxglove_max_clients: usize::from(args.foxglove_max_clients),
        kernel_record: (!args.host.no_kernel_record).then_some(args.host.kernel_reader),
        cpu_dma_latency_us: (!args.host.no_pm_qos).then_some(args.host.cpu_dma_latency),
        zenoh: args.zenoh,
        warnings,
    };
    for w in &options.warnings {
        eprintln!("warning: {w}");
    }
    let report = tightloop_run::run::run(&options)?;
    print!("{}", printable_lines(&tightloop_run::run::summary(&report)));
    println!(
        "wrote {}/report.json, trace.csv, outcomes.csv, *.hgrm, jitter.png, timeline.png, tracking.png",
        out.display()
    );
    Ok(report["verdict"] == "pass")
}

/// The command, over its command line (`args[0]` is the program's name): its exit status.
pub fn main<I, T>(args: I) -> u8
where
    I: IntoIterator<Item = T>,
    T: Into<OsString> + Clone,
{
    // SIGINT and SIGTERM wait until the run can stop safely on them (a run that is
    // interrupted at any moment writes its report and leaves no IPC files behind); every
    // other command takes them as usual.
    signals::block();
    let cli: Cli = match tightloop::process::parse_command_line(args) {
        Ok(cli) => cli,
        Err(code) => {
            signals::unblock();
            return code;
        }
    };
    match cli.command {
        // A rebuild stops on Ctrl-C between two samples and removes its scratch folder.
        Command::Run(_) | Command::Report { .. } | Command::Observe { .. } => signals::catch(),
        _ => signals::unblock(),
    }
    // The terminal shows warnings and errors as they happen; RUST_LOG chooses otherwise.
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn"));
    // Zenoh says a failed login only in its own log: a second layer counts those lines.
    {
        use tracing_subscriber::{layer::SubscriberExt as _, util::SubscriberInitExt as _, Layer as _};
        let _ = tracing_subscriber::registry()
            .with(
                tracing_subscriber::fmt::layer()
                    .with_target(false)
                    .with_writer(tightloop_live::terminal::LogWriter::default)
                    .with_filter(filter),
            )
            .with(tightloop_fleet::LoginFailureLayer.with_filter(tightloop_fleet::LoginFailureLayer::filter()))
            .try_init();
    }
    let result = match cli.command {
        Command::Study { out, scenario, preset, rate, duration, robot, no_plots, robust, controller_cmd } => {
            match scenario.as_deref().map(load_scenario).transpose() {
                Ok(scenario) => run_study(
                    StudyOptions { scenario, preset, rate_hz: rate, duration_s: duration, plots: !no_plots },
                    robust,
                    robot,
                    controller_cmd,
                    out,
                ),
                Err(e) => Err(e),
            }
        }
        Command::Tune(args) => run_tune(args),
        Command::Model { q, dq, robot } => model(q, dq, robot),
        Command::Watch { json, seconds, zenoh } => watch(&zenoh, json, seconds),
        Command::Remote { to, user, command, timeout, zenoh } => {
            let kind = match command {
                RemoteVerb::Stop => CommandKind::Stop,
                RemoteVerb::SetCase { case } => CommandKind::SetCase(case),
                RemoteVerb::Drill { drill } => CommandKind::Drill(drill),
            };
            if !(timeout.is_finite() && (0.1..=600.0).contains(&timeout)) {
                eprintln!("error: --timeout {timeout}: a number of seconds from 0.1 to 600");
                return 2;
            }
            match tightloop_fleet::command(&zenoh, &to, &user, kind, Duration::from_secs_f64(timeout)) {
                Ok(answer) if answer["accepted"] == true => {
                    println!("{answer}");
                    Ok(())
                }
                Ok(answer) => {
                    println!("{answer}");
                    return 2;
                }
                Err(e) => {
                    eprintln!("error: {}", printable_lines(&format!("{e:#}")));
                    return 2;
                }
            }
        }
        Command::Doctor { seconds, json, out } => doctor(seconds, json, out),
        Command::Observe { pid, tid, period, deadline, threshold, seconds, out, cycles_csv, quiet, command } => {
            observe(
                pid,
                tid,
                command,
                tightloop_observe::Judgement { period_ns: period, deadline_ns: deadline, threshold_ns: threshold },
                seconds,
                out,
                cycles_csv,
                quiet,
            )
        }
        Command::Report { dir, out } => match tightloop_run::rebuild::rebuild(&dir, out.as_deref()) {
            Ok(report) => {
                print!("{}", printable_lines(&tightloop_run::run::summary(&report)));
                println!("rebuilt from {}/{}", dir.display(), tightloop_run::recording::FILE);
                Ok(())
            }
            Err(e) => Err(e),
        },
        Command::Replay { dir, controller_cmd } => match match &controller_cmd {
            Some(cmd) => tightloop_conformance::controller_checks::replay_command(&dir, cmd),
            None => tightloop_record::replay::replay(&dir),
        } {
            Ok(r) => match r.first_difference {
                None => {
                    println!("replayed {} cycles of {}: every torque identical, bit for bit", r.cycles, dir.display());
                    Ok(())
                }
                Some((k, recorded, replayed)) => {
                    println!(
                        "replayed {} cycles of {}: first difference at cycle {k}: recorded tau = [{:e}, {:e}], replayed tau = [{:e}, {:e}]",
                        r.cycles,
                        dir.display(),
                        recorded[0],
                        recorded[1],
                        replayed[0],
                        replayed[1]
                    );
                    return 2;
                }
            },
            Err(e) => Err(e),
        },
        Command::Conformance { plant_cmd, controller_cmd, out } => match match &controller_cmd {
            Some(cmd) => tightloop_conformance::controller_checks::run(cmd, &out),
            // clap requires one of the two.
            None => tightloop_conformance::run(plant_cmd.as_deref().unwrap_or_default(), &out),
        } {
            Ok(c) => {
                print!("{}", tightloop_conformance::table(&c));
                if c.passed {
                    Ok(())
                } else {
                    return 2;
                }
            }
            Err(e) => Err(e),
        },
        Command::Run(args) => match run_supervised(args) {
            Ok(true) => Ok(()),
            Ok(false) => return 2,
            Err(e) => Err(e),
        },
    };
    match result {
        Ok(()) => 0,
        Err(e) => {
            // An error may quote a file or a peer: its words are shown, not sent to the terminal.
            eprintln!("error: {}", printable_lines(&format!("{e:#}")));
            1
        }
    }
}
