//! `cargo run --release -p bench -- all --out DIR`: every benchmark in one run, side by side.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use anyhow::Context;
use bench::report::{BenchReport, Machine, Settings};
use bench::round_trip::{self, RoundTripSettings, Transport};
use bench::{compute, convergence, cross_host, soak, sweep, timing};
use clap::{Args, Parser, Subcommand};

#[derive(Parser)]
#[command(name = "bench", about = "tightloop's latency benchmarks on two pinned cores")]
struct Cli {
    #[command(subcommand)]
    command: Part,
}

#[derive(Args, Clone)]
struct Common {
    /// Output folder for bench.json, bench.md and the plots.
    #[arg(long)]
    out: PathBuf,
    /// Core of the measuring side (the plant's role).
    #[arg(long, default_value_t = 1)]
    measuring_core: usize,
    /// Core of the echo (the controller's role).
    #[arg(long, default_value_t = 0)]
    echo_core: usize,
    /// Timed round trips per transport.
    #[arg(long, default_value_t = 100_000)]
    round_trips: u64,
    /// Round trips before the timed ones.
    #[arg(long, default_value_t = 10_000)]
    warmup: u64,
    /// Seconds per (method, rate, other core's load) cell of the timer floor.
    #[arg(long, default_value_t = 2.0)]
    floor_seconds: f64,
    /// Seconds per full-loop run.
    #[arg(long, default_value_t = 10.0)]
    loop_seconds: f64,
    /// criterion's measurement time per benchmark, s.
    #[arg(long, default_value_t = 3.0)]
    compute_seconds: f64,
    /// Only these transports (comma-separated); default all.
    #[arg(long, value_enum, value_delimiter = ',')]
    transports: Vec<Transport>,
    /// Also measure the contract rows with this controller binary, each right after this
    /// build's (one built from an earlier commit: the before of a before-and-after).
    #[arg(long, value_name = "PATH")]
    baseline_controller: Option<PathBuf>,
}

#[derive(Subcommand)]
enum Part {
    /// Everything below, in one run.
    All(Common),
    /// Round trip by transport.
    RoundTrip(Common),
    /// Wake-up latency of each pacing method at 1, 2, 5, 10 kHz.
    TimerFloor(Common),
    /// The timer floor, then the full loop (`tightloop run`) at the same rates.
    Loop(Common),
    /// Controller step and plant period (criterion), as fractions of the period.
    Compute(Common),
    /// Round trip of 128 B to 4 MB each way: iceoryx2 loans, UDP, a Unix stream socket and
    /// in-process (bench.json `payload_sweep`, payload_sweep.png).
    PayloadSweep(Common),
    /// A long supervised run with the service's defaults (10^6 cycles at 1 kHz by default):
    /// the deadline accounting at scale, with the unexplained misses. Writes DIR/deadline.json.
    Deadline {
        /// Output folder (the run's own files go to DIR/run).
        #[arg(long)]
        out: PathBuf,
        /// Cycles to run.
        #[arg(long, default_value_t = 1_000_000)]
        cycles: u64,
        /// Control rate, Hz.
        #[arg(long, default_value_t = 1000)]
        rate: u32,
    },
    /// A long supervised run with the three processes' RSS, open fds and /dev/shm sampled once
    /// a second, and a trend per metric: flat or growing. Writes DIR/soak.csv, soak.json, soak.png.
    Soak {
        /// Output folder (the run's own files go to DIR/run).
        #[arg(long, default_value = "target/soak")]
        out: PathBuf,
        /// Seconds to run.
        #[arg(long, default_value_t = 3600.0, value_parser = positive_seconds)]
        duration: f64,
        /// Control rate, Hz (the range `tightloop run` accepts).
        #[arg(long, default_value_t = 1000, value_parser = clap::value_parser!(u32).range(1000..=10000))]
        rate: u32,
        /// The scenario the run uses (a file or a shipped name). The shipped bench/soak.toml
        /// trips after 1000 misses in a row instead of 20, so that a burst of host steal is
        /// counted and reported but does not end an hour of measuring memory.
        #[arg(long, default_value = "bench/soak.toml")]
        scenario: String,
    },
    /// Issue 14's tuning campaign (bench/convergence/run.sh) summarised: the best objective
    /// per law over seeds, the convergence curves, the settled RMSE per case and joint, and
    /// the paper's claim tested (exact Mann-Whitney U). Reads only; simulates nothing.
    Convergence {
        /// The campaign's folder.
        #[arg(default_value = "out/convergence")]
        dir: PathBuf,
        /// The summary to write.
        #[arg(long, default_value = "bench/results-convergence.json")]
        json: PathBuf,
        /// Where the figures go (convergence-1khz.png, convergence-10khz.png).
        #[arg(long, default_value = "docs/figures")]
        figures: PathBuf,
    },
    /// The round trip into another network namespace over a veth pair, by UDP and Zenoh,
    /// beside iceoryx2 and UDP on one host (root: it makes the namespace).
    CrossHost {
        /// The results file.
        #[arg(long, default_value = "bench/results-cross-host.json")]
        json: PathBuf,
        /// Timed round trips per row.
        #[arg(long, default_value_t = 20_000)]
        round_trips: u64,
        /// Round trips before the timed ones.
        #[arg(long, default_value_t = 2_000)]
        warmup: u64,
        /// Core of the measuring side.
        #[arg(long, default_value_t = 1)]
        measuring_core: usize,
        /// Core of the echo.
        #[arg(long, default_value_t = 0)]
        echo_core: usize,
    },
    /// Internal: the echo side of a Zenoh round trip.
    #[command(hide = true)]
    ZenohEcho {
        #[arg(long)]
        connect: String,
    },
    /// Internal: the echo side of a payload-sweep row.
    #[command(hide = true)]
    SweepEcho {
        #[arg(long, value_enum)]
        transport: sweep::SweepTransport,
        #[arg(long)]
        address: String,
        #[arg(long)]
        bytes: usize,
        #[arg(long)]
        core: usize,
    },
    /// Internal: the echo side of a socket or bare iceoryx2 round trip.
    #[command(hide = true)]
    Echo {
        #[arg(long, value_enum)]
        transport: Transport,
        #[arg(long)]
        address: String,
        #[arg(long)]
        core: usize,
    },
}

/// The service binaries live next to this one; build them (a no-op when up to date) so that
/// the benchmark never measures a stale controller.
fn service_binary(name: &str) -> anyhow::Result<PathBuf> {
    let exe = std::env::current_exe()?;
    let dir = exe.parent().context("the bench binary has a folder")?;
    let manifest = Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join("Cargo.toml");
    let mut cmd = std::process::Command::new(std::env::var("CARGO").unwrap_or_else(|_| "cargo".into()));
    cmd.args(["build", "--quiet", "--bins", "--manifest-path"]).arg(&manifest);
    if dir.file_name().is_some_and(|n| n == "release") {
        cmd.arg("--release");
    }
    let status = cmd.status().context("running cargo build for the service binaries")?;
    anyhow::ensure!(status.success(), "cargo build --bins failed: {status}");
    let path = dir.join(name);
    anyhow::ensure!(path.exists(), "{} was not built", path.display());
    Ok(path)
}

fn positive_seconds(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() && v > 0.0 => Ok(v),
        _ => Err(format!("{s:?} is not a positive number of seconds")),
    }
}

/// A service binary beside this one, as built: the soak must not rebuild the workspace
/// (another build may hold the target folder), so a missing one is an error.
fn binary_beside(name: &str) -> anyhow::Result<PathBuf> {
    let exe = std::env::current_exe()?;
    let path = exe.parent().context("the bench binary has a folder")?.join(name);
    anyhow::ensure!(
        path.exists(),
        "{} not found: build it with `cargo build --release -p supervisor -p controller -p plant`",
        path.display()
    );
    Ok(path)
}

fn validate(c: &Common) -> anyhow::Result<()> {
    let cores = tightloop::realtime::online_cores();
    for (flag, core) in [("--measuring-core", c.measuring_core), ("--echo-core", c.echo_core)] {
        anyhow::ensure!(core < cores, "{flag} {core}: this machine has cores 0 to {}", cores - 1);
    }
    anyhow::ensure!(c.measuring_core != c.echo_core, "--measuring-core and --echo-core must differ");
    anyhow::ensure!(c.round_trips > 0, "--round-trips must be positive");
    for (flag, s) in [
        ("--floor-seconds", c.floor_seconds),
        ("--loop-seconds", c.loop_seconds),
        ("--compute-seconds", c.compute_seconds),
    ] {
        anyhow::ensure!(s.is_finite() && s > 0.0, "{flag} must be a positive number of seconds, got {s}");
    }
    Ok(())
}

fn run(part: &Part, c: &Common) -> anyhow::Result<BenchReport> {
    validate(c)?;
    let started = Instant::now();
    let (round, floor, full_loop, compute) = match part {
        Part::All(_) => (true, true, true, true),
        Part::RoundTrip(_) => (true, false, false, false),
        Part::TimerFloor(_) => (false, true, false, false),
        Part::Loop(_) => (false, true, true, false),
        Part::Compute(_) | Part::PayloadSweep(_) => (false, false, false, matches!(part, Part::Compute(_))),
        Part::Echo { .. }
        | Part::SweepEcho { .. }
        | Part::Deadline { .. }
        | Part::Soak { .. }
        | Part::CrossHost { .. }
        | Part::ZenohEcho { .. }
        | Part::Convergence { .. } => {
            unreachable!("no benchmark report")
        }
    };
    let payload_sweep = matches!(part, Part::All(_) | Part::PayloadSweep(_));
    let prefix = format!("tl-bench-{}", std::process::id());
    tightloop::contract::quiet_logs();
    tightloop::contract::clean_stale_resources();
    let mut report = BenchReport {
        command: std::env::args().collect::<Vec<_>>().join(" "),
        date_utc: String::from_utf8_lossy(&std::process::Command::new("date").args(["-u", "+%F %T"]).output()?.stdout)
            .trim()
            .to_owned(),
        machine: Some(Machine::read()),
        ..Default::default()
    };
    round_trip::pin_current(c.measuring_core)?;
    report.settings = Some(Settings {
        measuring_core: c.measuring_core,
        echo_core: c.echo_core,
        pinned: true,
        scheduler: "SCHED_OTHER (SCHED_FIFO not requested)".into(),
        round_trips: c.round_trips,
        warmup: c.warmup,
        timer_floor_seconds: c.floor_seconds,
        loop_seconds: c.loop_seconds,
        compute_seconds: c.compute_seconds,
    });
    let mut settings = RoundTripSettings {
        round_trips: c.round_trips,
        warmup: c.warmup,
        cores: (c.measuring_core, c.echo_core),
        work: c.out.join("work"),
        bench_exe: std::env::current_exe()?,
        controller_exe: PathBuf::new(),
        baseline_controller: c.baseline_controller.clone(),
        prefix: prefix.clone(),
        link: round_trip::Link::Loopback,
    };
    if round {
        eprintln!("bench: round trips ({} per transport)", c.round_trips);
        settings.controller_exe = service_binary("tightloop-controller")?;
        let transports = if c.transports.is_empty() { Transport::ALL.to_vec() } else { c.transports.clone() };
        report.round_trip = round_trip::measure(&settings, &transports)?;
    }
    if payload_sweep {
        eprintln!(
            "bench: payload sweep ({} sizes x {} transports)",
            sweep::SIZES.len(),
            sweep::SweepTransport::ALL.len()
        );
        report.payload_sweep = sweep::measure(&settings, &sweep::SweepTransport::ALL)?;
    }
    if floor {
        eprintln!("bench: timer floor ({} s per cell)", c.floor_seconds);
        report.timer_floor = timing::timer_floor(c.floor_seconds, c.measuring_core, c.echo_core)?;
    }
    if full_loop {
        eprintln!("bench: full loop ({} s per run)", c.loop_seconds);
        // `tightloop run` pins its own children; it must not inherit this thread's mask.
        tightloop::realtime::unpin_current_thread().map_err(|e| anyhow::anyhow!(e))?;
        let exe = service_binary("tightloop")?;
        report.full_loop = timing::full_loop(&exe, c.loop_seconds, &prefix, &c.out, &report.timer_floor)?;
    }
    if compute {
        eprintln!("bench: compute (criterion)");
        report.compute = compute::measure(&c.out, c.compute_seconds)?;
    }
    report.evaluate_targets();
    let written = report.write(&c.out)?;
    eprintln!(
        "bench: wrote {} in {}/ in {:.0} s",
        written.join(", "),
        c.out.display(),
        started.elapsed().as_secs_f64()
    );
    Ok(report)
}

/// `bench cross-host`: the rows, on stdout as a table and in `json` with the machine.
fn cross_host(json: &Path, round_trips: u64, warmup: u64, cores: (usize, usize)) -> anyhow::Result<()> {
    anyhow::ensure!(round_trips > 0, "--round-trips must be positive");
    anyhow::ensure!(cores.0 != cores.1, "--measuring-core and --echo-core must differ");
    for core in [cores.0, cores.1] {
        anyhow::ensure!(core < tightloop::realtime::online_cores(), "no core {core} on this machine");
    }
    tightloop::contract::quiet_logs();
    tightloop::contract::clean_stale_resources();
    let work = std::env::temp_dir().join(format!("tl-cross-host-{}", std::process::id()));
    let settings = RoundTripSettings {
        round_trips,
        warmup,
        cores,
        work: work.clone(),
        bench_exe: std::env::current_exe()?,
        controller_exe: service_binary("tightloop-controller")?,
        baseline_controller: None,
        prefix: format!("tl-bench-{}", std::process::id()),
        link: round_trip::Link::Loopback,
    };
    let started = Instant::now();
    let rows = cross_host::measure(&settings)?;
    let _ = std::fs::remove_dir_all(&work);
    let report = serde_json::json!({
        "command": std::env::args().collect::<Vec<_>>().join(" "),
        "date_utc": String::from_utf8_lossy(&std::process::Command::new("date").args(["-u", "+%F %T"]).output()?.stdout).trim(),
        "machine": Machine::read(),
        "cores": {"measuring": cores.0, "echo": cores.1},
        "round_trips": round_trips,
        "warmup": warmup,
        "seconds": started.elapsed().as_secs_f64(),
        "rows": rows,
    });
    if let Some(dir) = json.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)?;
    }
    std::fs::write(json, serde_json::to_string_pretty(&report)? + "\n")
        .with_context(|| format!("writing {}", json.display()))?;
    print!("{}", cross_host::markdown(&rows));
    eprintln!("bench: wrote {}", json.display());
    Ok(())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match &cli.command {
        Part::Echo { transport, address, core } => round_trip::echo(*transport, address, *core),
        Part::SweepEcho { transport, address, bytes, core } => sweep::echo(*transport, address, *bytes, *core),
        Part::Deadline { out, cycles, rate } => {
            service_binary("tightloop").and_then(|exe| timing::deadline(&exe, out, *cycles, *rate))
        }
        Part::Soak { out, duration, rate, scenario } => binary_beside("tightloop").and_then(|exe| {
            soak::soak(&soak::SoakSettings {
                tightloop_exe: exe,
                out: out.clone(),
                duration_s: *duration,
                rate_hz: *rate,
                scenario: scenario.clone(),
            })
        }),
        Part::ZenohEcho { connect } => cross_host::zenoh_echo(connect),
        Part::CrossHost { json, round_trips, warmup, measuring_core, echo_core } => {
            cross_host(json, *round_trips, *warmup, (*measuring_core, *echo_core))
        }
        Part::Convergence { dir, json, figures } => convergence::run(dir, json, figures).map(|report| {
            println!("{}", serde_json::to_string_pretty(&report["rates"]).unwrap_or_default());
        }),
        Part::All(c)
        | Part::RoundTrip(c)
        | Part::TimerFloor(c)
        | Part::Loop(c)
        | Part::Compute(c)
        | Part::PayloadSweep(c) => run(&cli.command, c).map(|report| print!("{}", report.markdown())),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("bench: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
