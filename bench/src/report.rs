//! bench.json (the machine, the settings and every figure, so two runs can be compared),
//! bench.md (the tables) and the PNG plots.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::Context;
use figures::{self as plots, Panel, Series};
use serde::Serialize;

use crate::compute::ComputeRow;
use crate::round_trip::{RoundTripRow, Transport};
use crate::timing::{LoopRow, OtherCore, TimerFloorRow, LOOP_METHOD, METHODS};

#[derive(Debug, Clone, Serialize)]
pub struct Machine {
    pub cores: usize,
    pub kernel: String,
    pub cpu_model: String,
    pub realtime_kernel: bool,
}

impl Machine {
    pub fn read() -> Self {
        let kernel = std::fs::read_to_string("/proc/sys/kernel/osrelease").unwrap_or_default().trim().to_owned();
        let version = std::fs::read_to_string("/proc/sys/kernel/version").unwrap_or_default();
        let cpu_model = std::fs::read_to_string("/proc/cpuinfo")
            .unwrap_or_default()
            .lines()
            .find_map(|l| l.strip_prefix("model name").map(|r| r.trim_start_matches([' ', '\t', ':']).to_owned()))
            .unwrap_or_else(|| "unknown".to_owned());
        Self {
            cores: tightloop::realtime::online_cores(),
            realtime_kernel: version.contains("PREEMPT_RT") || kernel.contains("-rt"),
            kernel,
            cpu_model,
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct Settings {
    pub measuring_core: usize,
    pub echo_core: usize,
    /// Both sides pinned (the bench refuses to measure otherwise).
    pub pinned: bool,
    /// The scheduler the measuring side ran under (SCHED_FIFO is not requested: on two
    /// cores, two spinning FIFO tasks starve the rest of the machine).
    pub scheduler: String,
    pub round_trips: u64,
    pub warmup: u64,
    pub timer_floor_seconds: f64,
    pub loop_seconds: f64,
    pub compute_seconds: f64,
}

/// A target of the issue, measured and compared.
#[derive(Debug, Clone, Serialize)]
pub struct Target {
    pub target: String,
    pub measured: String,
    pub met: bool,
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct BenchReport {
    pub command: String,
    pub date_utc: String,
    pub machine: Option<Machine>,
    pub settings: Option<Settings>,
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub round_trip: Vec<RoundTripRow>,
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub timer_floor: Vec<TimerFloorRow>,
    #[serde(rename = "loop", skip_serializing_if = "Vec::is_empty")]
    pub full_loop: Vec<LoopRow>,
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub compute: Vec<ComputeRow>,
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub payload_sweep: Vec<crate::sweep::SweepRow>,
    pub targets: Vec<Target>,
}

fn us(ns: u64) -> String {
    format!("{:.1}", ns as f64 / 1000.0)
}

impl BenchReport {
    /// The targets that this report has the figures for.
    pub fn evaluate_targets(&mut self) {
        let mut targets = Vec::new();
        let rt = |t: Transport| self.round_trip.iter().find(|r| r.transport == t && r.controller.is_none());
        if let (Some(busy), Some(bare)) = (rt(Transport::Iceoryx2Busy), rt(Transport::Iceoryx2Bare)) {
            let ratio = busy.p50_ns as f64 / bare.p50_ns as f64;
            targets.push(Target {
                target: "contract busy-poll round trip p50 within 1.5x of the bare iceoryx2 ping-pong".into(),
                measured: format!("{} µs / {} µs = {ratio:.2}x", us(busy.p50_ns), us(bare.p50_ns)),
                met: ratio <= 1.5,
            });
        }
        if let (Some(busy), Some(udp)) = (rt(Transport::Iceoryx2Busy), rt(Transport::UdpLoopback)) {
            let ratio = udp.p50_ns as f64 / busy.p50_ns as f64;
            targets.push(Target {
                target: "contract busy-poll round trip p50 at least 10x below UDP loopback (busy-poll)".into(),
                measured: format!("{} µs vs {} µs: UDP is {ratio:.1}x", us(busy.p50_ns), us(udp.p50_ns)),
                met: ratio >= 10.0,
            });
        }
        let loop_1k = self.full_loop.iter().filter(|l| l.rate_hz == 1000).min_by_key(|l| l.jitter_p99_ns);
        if let Some(l) = loop_1k {
            targets.push(Target {
                target: format!(
                    "1 kHz loop jitter p99 within 1.5x of the timer floor's p99 ({LOOP_METHOD}, other core loaded as the wait loads it)"
                ),
                measured: format!(
                    "{} µs / {} µs = {:.2}x (best wait: {})",
                    us(l.jitter_p99_ns),
                    us(l.floor_p99_ns),
                    l.jitter_p99_over_floor,
                    l.wait
                ),
                met: l.jitter_p99_over_floor <= 1.5,
            });
        }
        if let Some(step) = self
            .compute
            .iter()
            .filter(|c| c.what.starts_with("controller_step"))
            .max_by(|a, b| a.median_ns.total_cmp(&b.median_ns))
        {
            let at_10k = step.median_ns * 10_000.0 / 1e9;
            targets.push(Target {
                target: "controller step under 1 % of the period at 10 kHz".into(),
                measured: format!("{}: {:.0} ns = {:.2} % of 100 µs", step.what, step.median_ns, at_10k * 100.0),
                met: at_10k < 0.01,
            });
        }
        // Issue 13's targets.
        let compute = |what: &str| self.compute.iter().find(|c| c.what == what).map(|c| c.median_ns);
        if let Some(critical) = compute("controller_critical_path/anftsmc") {
            let derived =
                compute("controller_step/anftsmc").zip(compute("controller_parts/reference")).map(|(s, r)| s - r);
            targets.push(Target {
                target: "ANFTSMC controller step, model included, at most 250 ns on the critical path (reference prepared ahead)".into(),
                measured: format!(
                    "{critical:.0} ns (on copies prepared outside the timing){}",
                    derived.map(|d| format!("; full step - reference = {d:.0} ns")).unwrap_or_default()
                ),
                met: critical <= 250.0,
            });
        }
        if let (Some(busy), Some(bare), Some(step)) =
            (rt(Transport::Iceoryx2Busy), rt(Transport::Iceoryx2Bare), compute("controller_critical_path/anftsmc"))
        {
            let bound = bare.p50_ns as f64 + step + 300.0;
            targets.push(Target {
                target: "contract busy round trip p50 within bare + controller step + 0.3 µs".into(),
                measured: format!(
                    "{} µs against {} + {:.2} + 0.3 = {:.2} µs{}",
                    us(busy.p50_ns),
                    us(bare.p50_ns),
                    step / 1000.0,
                    bound / 1000.0,
                    rt(Transport::Iceoryx2BusyNotifyAlways)
                        .map(|b| format!(" (notifying always, as before: {} µs)", us(b.p50_ns)))
                        .unwrap_or_default()
                ),
                met: (busy.p50_ns as f64) <= bound,
            });
        }
        self.targets = targets;
    }

    pub fn markdown(&self) -> String {
        let mut md = String::new();
        let _ = writeln!(md, "# tightloop benchmarks\n\n`{}`, {}\n", self.command, self.date_utc);
        if let Some(m) = &self.machine {
            let _ = writeln!(
                md,
                "Machine: {} cores, {}, kernel {}{}.",
                m.cores,
                m.cpu_model,
                m.kernel,
                if m.realtime_kernel { " (PREEMPT_RT)" } else { " (not a real-time kernel)" }
            );
        }
        if let Some(s) = &self.settings {
            let _ = writeln!(
                md,
                "Settings: measuring side on core {}, echo on core {} (pinned: {}), scheduler {}; {} round trips after {} of warm-up; timer floor {} s per cell; loop {} s per run.\n",
                s.measuring_core, s.echo_core, s.pinned, s.scheduler, s.round_trips, s.warmup, s.timer_floor_seconds, s.loop_seconds
            );
        }
        if !self.round_trip.is_empty() {
            let _ = writeln!(md, "## Round trip state -> controller -> torque, two processes on two cores (µs)\n");
            let _ = writeln!(
                md,
                "| transport | wait | controller step | p50 | p90 | p99 | p99.9 | max | p50 / iceoryx2-busy | step p50 / p99 |"
            );
            let _ = writeln!(md, "|---|---|---|---:|---:|---:|---:|---:|---:|---:|");
            for r in &self.round_trip {
                let _ = writeln!(
                    md,
                    "| {}{} | {} | {} | {} | {} | {} | {} | {} | {:.2} | {} |",
                    r.transport.name(),
                    r.controller.as_ref().map_or(String::new(), |c| format!(" (baseline `{c}`)")),
                    r.wait,
                    if r.controller_step_in_echo { "yes" } else { "no (floor)" },
                    us(r.p50_ns),
                    us(r.p90_ns),
                    us(r.p99_ns),
                    us(r.p999_ns),
                    us(r.max_ns),
                    r.ratio_to_iceoryx2_busy,
                    r.step.map_or("-".to_owned(), |p| format!("{} / {}", us(p.p50_ns), us(p.p99_ns)))
                );
            }
            let _ = writeln!(md);
        }
        if !self.timer_floor.is_empty() {
            let _ = writeln!(md, "## Timer floor: wake-up latency after an absolute deadline (µs)\n");
            let _ = writeln!(md, "| method | rate | other core | p50 | p99 | p99.9 | max |");
            let _ = writeln!(md, "|---|---:|---|---:|---:|---:|---:|");
            for r in &self.timer_floor {
                let _ = writeln!(
                    md,
                    "| {} | {} Hz | {} | {} | {} | {} | {} |",
                    r.method,
                    r.rate_hz,
                    r.other_core.name(),
                    us(r.p50_ns),
                    us(r.p99_ns),
                    us(r.p999_ns),
                    us(r.max_ns)
                );
            }
            let _ = writeln!(md);
        }
        if !self.full_loop.is_empty() {
            let _ = writeln!(md, "## The full loop (tightloop run, case 1, hybrid pacing): cycle-start jitter (µs)\n");
            let _ = writeln!(
                md,
                "| rate | controller wait | verdict | cycles | jitter p99 | p99.9 | max | miss ratio | floor p99 (other core) | jitter p99 / floor p99 | latency p50 |"
            );
            let _ = writeln!(md, "|---:|---|---|---:|---:|---:|---:|---:|---:|---:|---:|");
            for r in &self.full_loop {
                let _ = writeln!(
                    md,
                    "| {} Hz | {} | {}{} | {} | {} | {} | {} | {:.2e} | {} ({}) | {:.2} | {} |",
                    r.rate_hz,
                    r.wait,
                    r.verdict,
                    if r.tripped { " (tripped)" } else { "" },
                    r.cycles,
                    us(r.jitter_p99_ns),
                    us(r.jitter_p999_ns),
                    us(r.jitter_max_ns),
                    r.miss_ratio,
                    us(r.floor_p99_ns),
                    r.floor_other_core.name(),
                    r.jitter_p99_over_floor,
                    us(r.latency_p50_ns)
                );
            }
            let _ = writeln!(md);
        }
        if !self.compute.is_empty() {
            let _ = writeln!(md, "## Compute budget (criterion medians) as a fraction of the period\n");
            let rates: Vec<u32> = self.compute[0].fraction_of_period.iter().map(|(r, _)| *r).collect();
            let _ = writeln!(
                md,
                "| what | median | {} |",
                rates.iter().map(|r| format!("{} kHz", r / 1000)).collect::<Vec<_>>().join(" | ")
            );
            let _ = writeln!(md, "|---|---:|{}", "---:|".repeat(rates.len()));
            for c in &self.compute {
                let _ = writeln!(
                    md,
                    "| {} | {:.2} µs | {} |",
                    c.what,
                    c.median_ns / 1000.0,
                    c.fraction_of_period
                        .iter()
                        .map(|(_, f)| format!("{:.2} %", f * 100.0))
                        .collect::<Vec<_>>()
                        .join(" | ")
                );
            }
            let _ = writeln!(md);
        }
        if !self.targets.is_empty() {
            let _ = writeln!(md, "## Targets\n\n| target | measured | met |\n|---|---|---|");
            for t in &self.targets {
                let _ = writeln!(md, "| {} | {} | {} |", t.target, t.measured, if t.met { "yes" } else { "no" });
            }
        }
        if !self.payload_sweep.is_empty() {
            let _ = writeln!(md, "## Payload sweep (round trip of N bytes each way)\n");
            let _ = writeln!(md, "| transport | bytes | p50 µs | p90 µs | p99 µs | max µs | p50 / iceoryx2 |");
            let _ = writeln!(md, "|---|---|---|---|---|---|---|");
            for r in &self.payload_sweep {
                let v = |x: Option<u64>| x.map_or_else(|| "-".to_owned(), us);
                let _ = writeln!(
                    md,
                    "| {} | {} | {} | {} | {} | {} | {} |",
                    r.transport.name(),
                    r.bytes,
                    v(r.p50_ns),
                    v(r.p90_ns),
                    v(r.p99_ns),
                    v(r.max_ns),
                    r.p50_over_iceoryx2.map_or_else(|| r.note.clone().unwrap_or_default(), |x| format!("{x:.2}"))
                );
            }
            let _ = writeln!(md);
        }
        md
    }

    /// Writes bench.json, bench.md and the plots the report has data for.
    pub fn write(&self, out: &Path) -> anyhow::Result<Vec<String>> {
        std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
        std::fs::write(out.join("bench.json"), serde_json::to_string_pretty(self)? + "\n")?;
        std::fs::write(out.join("bench.md"), self.markdown())?;
        let mut written = vec!["bench.json".to_owned(), "bench.md".to_owned()];
        if !self.round_trip.is_empty() {
            round_trip_plot(&out.join("round_trip.png"), &self.round_trip)?;
            written.push("round_trip.png".into());
        }
        if !self.timer_floor.is_empty() {
            timing_plot(&out.join("timer_floor.png"), &self.timer_floor, &self.full_loop)?;
            written.push("timer_floor.png".into());
        }
        if !self.payload_sweep.is_empty() {
            sweep_plot(&out.join("payload_sweep.png"), &self.payload_sweep)?;
            written.push("payload_sweep.png".into());
        }
        Ok(written)
    }
}

/// Eight distinguishable colours (the tab10 palette's first eight).
const COLORS: [plots::RGBColor; 8] = [
    plots::BLUE,
    plots::RED,
    plots::GREEN,
    plots::ORANGE,
    plots::RGBColor(148, 103, 189),
    plots::RGBColor(140, 86, 75),
    plots::RGBColor(227, 119, 194),
    plots::RGBColor(127, 127, 127),
];

/// p50 round trip against payload size, both on log10 axes.
fn sweep_plot(path: &Path, rows: &[crate::sweep::SweepRow]) -> anyhow::Result<()> {
    let series = crate::sweep::SweepTransport::ALL
        .iter()
        .enumerate()
        .map(|(i, &t)| Series {
            label: t.name().to_owned(),
            color: COLORS[i % COLORS.len()],
            points: rows
                .iter()
                .filter(|r| r.transport == t)
                .filter_map(|r| Some(((r.bytes as f64).log10(), (r.p50_ns? as f64 / 1000.0).log10())))
                .collect(),
        })
        .collect();
    plots::time_panels(
        path,
        "Round trip of N bytes each way, p50 (UDP ends at its 64 KB datagram limit)",
        "log10 payload (bytes)",
        &[Panel { y_label: "log10 p50 (µs)".into(), series }],
    )
}

/// Latency against percentile, the percentile axis in "nines": 1 = p90, 2 = p99, 3 = p99.9.
fn round_trip_plot(path: &Path, rows: &[RoundTripRow]) -> anyhow::Result<()> {
    let nines = [0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0];
    let series = rows
        .iter()
        .enumerate()
        .filter_map(|(i, r)| {
            let h = r.histogram.as_ref()?;
            Some(Series {
                label: r.transport.name().to_owned(),
                color: COLORS[i % COLORS.len()],
                points: nines
                    .iter()
                    .map(|&n| (n, (h.value_at_quantile(1.0 - 10f64.powf(-n)) as f64 / 1000.0).log10()))
                    .collect(),
            })
        })
        .collect();
    plots::time_panels(
        path,
        "Round trip state -> torque by transport (0 = p0, 1 = p90, 2 = p99, 3 = p99.9, 4 = p99.99)",
        "percentile (nines)",
        &[Panel { y_label: "log10 round trip (µs)".into(), series }],
    )
}

/// p99 wake-up latency against rate per pacing method, with the loop's p99 jitter.
fn timing_plot(path: &Path, floor: &[TimerFloorRow], full_loop: &[LoopRow]) -> anyhow::Result<()> {
    let mut series = Vec::new();
    for (l, load) in [OtherCore::Idle, OtherCore::Busy].into_iter().enumerate() {
        for (i, (method, _)) in METHODS.iter().enumerate() {
            series.push(Series {
                label: format!("floor p99: {method}, other core {}", load.name()),
                color: COLORS[i + 3 * l],
                points: floor
                    .iter()
                    .filter(|r| r.method == *method && r.other_core == load)
                    .map(|r| (f64::from(r.rate_hz) / 1000.0, (r.p99_ns as f64 / 1000.0).log10()))
                    .collect(),
            });
        }
    }
    for wait in ["spin", "event"] {
        let points: Vec<(f64, f64)> = full_loop
            .iter()
            .filter(|r| r.wait == wait)
            .map(|r| (f64::from(r.rate_hz) / 1000.0, (r.jitter_p99_ns as f64 / 1000.0).log10()))
            .collect();
        if !points.is_empty() {
            series.push(Series {
                label: format!("loop jitter p99, controller {wait}"),
                color: if wait == "spin" { plots::RGBColor(0, 0, 0) } else { COLORS[7] },
                points,
            });
        }
    }
    plots::time_panels(
        path,
        "Timer floor and loop jitter (p99)",
        "rate (kHz)",
        &[Panel { y_label: "log10 p99 (µs)".into(), series }],
    )
}
