//! The timer floor (cyclictest-style: how late each pacing method wakes for an absolute
//! deadline, nothing else running in the loop) and the full loop's cycle-start jitter and
//! miss ratio at the same rates, from real `tightloop run` processes.

use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::Context;
use hdrhistogram::Histogram;
use serde::Serialize;
use serde_json::Value;
use tightloop::contract;
use tightloop::contract::pacing::{wait_until, Pacing};

use crate::round_trip::histogram;

/// The rates of the timer floor and the loop table.
pub const RATES_HZ: [u32; 4] = [1_000, 2_000, 5_000, 10_000];

/// The pacing methods, named as in the table.
pub const METHODS: [(&str, Pacing); 3] =
    [("sleep", Pacing::Sleep), ("sleep-then-spin", Pacing::Hybrid), ("spin", Pacing::Spin)];

/// The name of the method the loop's plant uses by default (`--pacing hybrid`).
pub const LOOP_METHOD: &str = "sleep-then-spin";

/// What the other core does while the floor is measured. On a VM an idle vCPU halts and the
/// host may run something else on it; a busy one keeps the guest scheduled.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum OtherCore {
    Idle,
    /// A thread spins on it, as the controller does with `--wait spin`.
    Busy,
}

impl OtherCore {
    pub fn name(self) -> &'static str {
        match self {
            OtherCore::Idle => "idle",
            OtherCore::Busy => "busy",
        }
    }

    /// The load the loop's other core carries with this controller wait.
    pub fn of_wait(wait: &str) -> Self {
        if wait == "spin" {
            OtherCore::Busy
        } else {
            OtherCore::Idle
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct TimerFloorRow {
    pub method: &'static str,
    pub rate_hz: u32,
    pub other_core: OtherCore,
    pub count: u64,
    pub p50_ns: u64,
    pub p99_ns: u64,
    pub p999_ns: u64,
    pub max_ns: u64,
}

/// Wake-up latency of each method at each rate, `seconds` per cell, on `core`; first with
/// `other_core` idle, then with a thread spinning on it.
pub fn timer_floor(seconds: f64, core: usize, other_core: usize) -> anyhow::Result<Vec<TimerFloorRow>> {
    crate::round_trip::pin_current(core)?;
    let mut rows = Vec::new();
    for load in [OtherCore::Idle, OtherCore::Busy] {
        let stop = std::sync::atomic::AtomicBool::new(false);
        std::thread::scope(|scope| -> anyhow::Result<()> {
            if load == OtherCore::Busy {
                scope.spawn(|| {
                    if crate::round_trip::pin_current(other_core).is_ok() {
                        while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                            std::hint::spin_loop();
                        }
                    }
                });
            }
            let measured = (|| {
                for (method, pacing) in METHODS {
                    for rate in RATES_HZ {
                        let h = wake_up_latency(pacing, rate, seconds)?;
                        rows.push(TimerFloorRow {
                            method,
                            rate_hz: rate,
                            other_core: load,
                            count: h.len(),
                            p50_ns: h.value_at_quantile(0.5),
                            p99_ns: h.value_at_quantile(0.99),
                            p999_ns: h.value_at_quantile(0.999),
                            max_ns: h.max(),
                        });
                    }
                }
                Ok(())
            })();
            stop.store(true, std::sync::atomic::Ordering::Relaxed);
            measured
        })?;
    }
    Ok(rows)
}

/// Lateness of each wake-up after its absolute deadline t0 + k T. A late wake-up does not
/// move later deadlines (as in the plant, and as cyclictest does).
pub fn wake_up_latency(pacing: Pacing, rate_hz: u32, seconds: f64) -> anyhow::Result<Histogram<u64>> {
    let period = 1_000_000_000 / u64::from(rate_hz);
    let cycles = (seconds * f64::from(rate_hz)).ceil() as u64;
    let mut h = histogram();
    let t0 = contract::monotonic_ns() + 1_000_000;
    for k in 0..cycles {
        let deadline = t0 + k * period;
        let woke = wait_until(pacing, deadline, period).at_ns;
        h.record((woke - deadline).max(1))?;
    }
    Ok(h)
}

#[derive(Debug, Clone, Serialize)]
pub struct LoopRow {
    pub rate_hz: u32,
    pub wait: &'static str,
    pub pacing: &'static str,
    pub verdict: String,
    pub tripped: bool,
    pub cycles: u64,
    pub jitter_p50_ns: u64,
    pub jitter_p99_ns: u64,
    pub jitter_p999_ns: u64,
    pub jitter_max_ns: u64,
    pub miss_ratio: f64,
    pub latency_p50_ns: u64,
    pub latency_p99_ns: u64,
    /// The timer floor's p99 for the loop's pacing method at this rate, with the other core
    /// loaded as this wait loads it (spin: busy, event: idle).
    pub floor_p99_ns: u64,
    pub floor_other_core: OtherCore,
    /// jitter_p99_ns / floor_p99_ns.
    pub jitter_p99_over_floor: f64,
    pub report: PathBuf,
}

fn u64_at(v: &Value, path: &[&str]) -> u64 {
    path.iter().fold(v, |v, k| &v[*k]).as_u64().unwrap_or(0)
}

/// Runs the whole service (`tightloop run`) at each rate with each controller wait, one
/// at a time, and reads each run's report.
pub fn full_loop(
    tightloop_exe: &Path,
    seconds: f64,
    prefix: &str,
    out: &Path,
    floor: &[TimerFloorRow],
) -> anyhow::Result<Vec<LoopRow>> {
    let mut rows = Vec::new();
    for rate in RATES_HZ {
        for wait in ["spin", "event"] {
            let dir = out.join(format!("loop-{rate}hz-{wait}"));
            let status = Command::new(tightloop_exe)
                .args(["run", "--case", "1", "--rate", &rate.to_string(), "--wait", wait, "--pacing", "hybrid"])
                // The rows keep the settings of the earlier benchmark runs (no SCHED_FIFO),
                // so that they compare; a spinning FIFO wait would meet RT throttling.
                .args(["--fifo-priority", "0"])
                .args(["--duration", &seconds.to_string(), "--quiet", "--prefix", &format!("{prefix}-{rate}-{wait}")])
                .arg("--out")
                .arg(&dir)
                .stdout(std::process::Stdio::null())
                .status()
                .context("running tightloop run")?;
            // Exit 2 is a failed deadline budget: a result, not an error.
            anyhow::ensure!(
                matches!(status.code(), Some(0 | 2)),
                "tightloop run at {rate} Hz ({wait}) failed: {status}"
            );
            let path = dir.join("report.json");
            let report: Value = serde_json::from_str(
                &std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?,
            )?;
            let load = OtherCore::of_wait(wait);
            let floor_p99 = floor
                .iter()
                .find(|f| f.method == LOOP_METHOD && f.rate_hz == rate && f.other_core == load)
                .map_or(0, |f| f.p99_ns);
            let jitter_p99 = u64_at(&report, &["jitter_ns", "p99"]);
            rows.push(LoopRow {
                rate_hz: rate,
                wait,
                pacing: "hybrid",
                verdict: report["verdict"].as_str().unwrap_or("?").to_owned(),
                tripped: report["trips"].as_u64().unwrap_or(0) > 0,
                cycles: u64_at(&report, &["cycles"]),
                jitter_p50_ns: u64_at(&report, &["jitter_ns", "p50"]),
                jitter_p99_ns: jitter_p99,
                jitter_p999_ns: u64_at(&report, &["jitter_ns", "p999"]),
                jitter_max_ns: u64_at(&report, &["jitter_ns", "max"]),
                miss_ratio: report["miss_ratio"].as_f64().unwrap_or(f64::NAN),
                latency_p50_ns: u64_at(&report, &["latency_ns", "p50"]),
                latency_p99_ns: u64_at(&report, &["latency_ns", "p99"]),
                floor_p99_ns: floor_p99,
                floor_other_core: load,
                jitter_p99_over_floor: jitter_p99 as f64 / floor_p99.max(1) as f64,
                report: path,
            });
        }
    }
    Ok(rows)
}

/// A long run of the whole service with its defaults, read back as the deadline accounting
/// at scale: every cycle's outcome, the causes, what the host explains and what it does not.
pub fn deadline(tightloop_exe: &Path, out: &Path, cycles: u64, rate: u32) -> anyhow::Result<()> {
    anyhow::ensure!(cycles > 0, "--cycles must be positive");
    let run_dir = out.join("run");
    let duration = cycles as f64 / f64::from(rate);
    let started = std::time::Instant::now();
    eprintln!("bench: deadline, {cycles} cycles at {rate} Hz ({duration:.0} s); run nothing else meanwhile");
    let status = Command::new(tightloop_exe)
        .args(["run", "--rate", &rate.to_string(), "--duration", &duration.to_string(), "--quiet"])
        .args(["--prefix", &format!("tl-bench-deadline-{}", std::process::id()), "--out"])
        .arg(&run_dir)
        .status()
        .context("running tightloop run")?;
    anyhow::ensure!(matches!(status.code(), Some(0 | 2)), "tightloop run failed: {status}");
    let path = run_dir.join("report.json");
    let report: Value =
        serde_json::from_str(&std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?)?;
    let summary = serde_json::json!({
        "command": std::env::args().collect::<Vec<_>>().join(" "),
        "wall_s": started.elapsed().as_secs_f64(),
        "rate_hz": rate,
        "cycles": report["cycles"],
        "verdict": report["verdict"],
        "verdict_reasons": report["verdict_reasons"],
        "answered_on_time": report["answered_on_time"],
        "deadline_misses": report["deadline_misses"],
        "skipped_cycles": report["skipped_cycles"],
        "unexplained_misses": report["unexplained_misses"],
        "misses_by_cause": report["misses_by_cause"],
        "misses_by_explanation": report["misses_by_explanation"],
        "jitter_ns": report["jitter_ns"],
        "latency_ns": report["latency_ns"],
        "host": report["host"],
        "obtained": report["obtained"],
        "target_zero_unexplained_met": report["unexplained_misses"].as_u64() == Some(0),
    });
    std::fs::write(out.join("deadline.json"), serde_json::to_string_pretty(&summary)? + "\n")?;
    println!("{}", serde_json::to_string_pretty(&summary)?);
    Ok(())
}
