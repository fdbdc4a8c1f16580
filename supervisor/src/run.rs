//! `tightloop run`: the supervised three-process loop. Validates the configuration, cleans
//! stale iceoryx2 resources, launches controller and plant (or attaches to an external
//! plant), injects the case schedule, records every cycle, and verifies the deadline budget.

use std::fs;
use std::io::{BufRead, BufReader, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command as Process, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use hdrhistogram::Histogram;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use serde::Serialize;
use serde_json::{json, Value};
use tightloop::contract::{self, command_kind, state_flags, torque_flags, Command, StateSample, Telemetry};
use tightloop::{Robot, Scenario, Vec2};

use crate::indices::Indices;
use crate::lockstep::CycleRecord;
use crate::plots;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PlantKind {
    Sim,
    External,
}

#[derive(Debug, Clone)]
pub struct RunOptions {
    pub scenario: Scenario,
    pub robot_file: Option<PathBuf>,
    pub robot: Robot,
    pub wait: String,
    pub pacing: String,
    pub lockstep: bool,
    pub plant: PlantKind,
    pub prefix: String,
    pub out: PathBuf,
    pub fifo_priority: Option<i32>,
    pub progress: bool,
}

/// A percentile summary of one timing, ns.
#[derive(Debug, Clone, Serialize)]
pub struct Percentiles {
    pub count: u64,
    pub p50: u64,
    pub p90: u64,
    pub p99: u64,
    pub p999: u64,
    pub max: u64,
}

fn percentiles(h: &Histogram<u64>) -> Percentiles {
    Percentiles {
        count: h.len(),
        p50: h.value_at_quantile(0.5),
        p90: h.value_at_quantile(0.9),
        p99: h.value_at_quantile(0.99),
        p999: h.value_at_quantile(0.999),
        max: h.max(),
    }
}

/// HdrHistogram's percentile-distribution text (.hgrm), values in µs.
fn write_hgrm(path: &Path, h: &Histogram<u64>) -> anyhow::Result<()> {
    let mut w = BufWriter::new(fs::File::create(path)?);
    writeln!(w, "{:>12} {:>14} {:>10} {:>14}\n", "Value", "Percentile", "TotalCount", "1/(1-Percentile)")?;
    for v in h.iter_quantiles(1) {
        let p = v.quantile_iterated_to();
        let inv = if p < 1.0 { format!("{:.2}", 1.0 / (1.0 - p)) } else { "inf".into() };
        writeln!(
            w,
            "{:>12.3} {:>14.12} {:>10} {:>14}",
            v.value_iterated_to() as f64 / 1e3,
            p,
            v.count_since_last_iteration(),
            inv
        )?;
    }
    writeln!(w, "#[Mean = {:.3}, StdDeviation = {:.3}]", h.mean() / 1e3, h.stdev() / 1e3)?;
    writeln!(w, "#[Max = {:.3}, Total count = {}]", h.max() as f64 / 1e3, h.len())?;
    Ok(())
}

fn histogram() -> Histogram<u64> {
    Histogram::new_with_bounds(1, 60_000_000_000, 3).expect("valid histogram bounds")
}

fn spawn(bin: &str, args: &[String]) -> anyhow::Result<Child> {
    let exe = std::env::current_exe()?;
    let path = exe.parent().context("the executable has a folder")?.join(bin);
    if !path.exists() {
        bail!("{} is missing: build the workspace with `cargo build --release`", path.display());
    }
    let mut cmd = Process::new(&path);
    cmd.args(args).stdout(Stdio::piped()).stderr(Stdio::inherit()).stdin(Stdio::null());
    // Own process group: a Ctrl-C reaches the supervisor only, which then stops the plant
    // safely by command.
    std::os::unix::process::CommandExt::process_group(&mut cmd, 0);
    cmd.spawn().with_context(|| format!("launching {}", path.display()))
}

/// Reads a child's stdout lines on a thread: its start-up report, and its outcome.
fn read_lines(child: &mut Child) -> std::sync::mpsc::Receiver<String> {
    let (tx, rx) = std::sync::mpsc::channel();
    if let Some(out) = child.stdout.take() {
        std::thread::spawn(move || {
            for line in BufReader::new(out).lines().map_while(Result::ok) {
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
    }
    rx
}

/// Waits up to `grace` for a child to exit, then kills it. Returns its exit code (None when
/// it was killed or died by a signal).
pub fn stop_child(child: &mut Child, grace: Duration) -> Option<i32> {
    let until = Instant::now() + grace;
    loop {
        match child.try_wait() {
            Ok(Some(status)) => return status.code(),
            Ok(None) if Instant::now() < until => std::thread::sleep(Duration::from_millis(5)),
            _ => {
                let _ = child.kill();
                return child.wait().ok().and_then(|s| s.code());
            }
        }
    }
}

/// The supervised run. Returns the report (also written to DIR/report.json).
pub fn run(options: &RunOptions) -> anyhow::Result<Value> {
    let scenario = &options.scenario;
    let preset = controller::Preset::load(&scenario.controller.preset, scenario.rate_hz)?;
    scenario.check_workspace(&options.robot)?;
    fs::create_dir_all(&options.out).with_context(|| format!("creating {}", options.out.display()))?;
    let scenario_path = options.out.join("scenario.toml");
    fs::write(&scenario_path, toml::to_string(scenario)?)?;

    contract::quiet_logs();
    let cleaned = contract::clean_stale_resources();
    let node = NodeBuilder::new()
        .name(&"supervisor".try_into()?)
        .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
        .create::<contract::Ipc>()
        .map_err(|e| anyhow::anyhow!("iceoryx2 node: {e:?}"))?;
    let ipc = |e: Box<dyn std::error::Error>| anyhow::anyhow!("{e}");
    let prefix = options.prefix.as_str();
    let state_sub = contract::pubsub::<StateSample>(&node, prefix, contract::topic::STATE)
        .map_err(ipc)?
        .subscriber_builder()
        .buffer_size(contract::MAX_BUFFER)
        .create()?;
    let telemetry_sub = contract::pubsub::<Telemetry>(&node, prefix, contract::topic::TELEMETRY)
        .map_err(ipc)?
        .subscriber_builder()
        .buffer_size(contract::MAX_BUFFER)
        .create()?;
    let command_service = contract::pubsub::<Command>(&node, prefix, contract::topic::COMMAND).map_err(ipc)?;
    let command_pub = command_service.publisher_builder().create()?;
    // Create the remaining services here too, so that peers open them with our QoS.
    contract::pubsub::<tightloop::contract::TorqueSample>(&node, prefix, contract::topic::TORQUE).map_err(ipc)?;
    contract::event(&node, prefix, contract::topic::STATE_READY).map_err(ipc)?;
    contract::event(&node, prefix, contract::topic::TORQUE_READY).map_err(ipc)?;

    // Controller on core 0, plant on core 1 (the two cores of the latency benchmark); on a
    // one-core machine both share core 0.
    let process = |core: usize| tightloop::process::ProcessArgs {
        scenario: scenario_path.clone(),
        robot: options.robot_file.clone(),
        prefix: prefix.to_owned(),
        core: Some(core),
        fifo_priority: options.fifo_priority,
    };
    let plant_core = if core_count() >= 2 { 1 } else { 0 };
    let mut controller_args = process(0).to_args();
    controller_args.extend(["--wait".into(), options.wait.clone()]);
    let mut controller = spawn("tightloop-controller", &controller_args)?;
    let controller_lines = read_lines(&mut controller);
    let controller_report = controller_lines.recv_timeout(Duration::from_secs(20)).unwrap_or_default();
    if controller_report.is_empty() {
        stop_child(&mut controller, Duration::ZERO);
        bail!("the controller did not start");
    }

    let mut plant = None;
    let mut plant_lines = None;
    let mut plant_report = String::new();
    if options.plant == PlantKind::Sim {
        let mut plant_args = process(plant_core).to_args();
        plant_args.extend(["--pacing".into(), options.pacing.clone(), "--wait".into(), options.wait.clone()]);
        if options.lockstep {
            plant_args.push("--lockstep".into());
        }
        let mut child = spawn("tightloop-plant", &plant_args)?;
        let lines = read_lines(&mut child);
        plant_report = lines.recv_timeout(Duration::from_secs(20)).unwrap_or_default();
        plant = Some(child);
        plant_lines = Some(lines);
    }
    let pids = json!({
        "supervisor": std::process::id(),
        "controller": controller.id(),
        "plant": plant.as_ref().map(|p| p.id()),
    });
    fs::write(options.out.join("pids.json"), pids.to_string())?;

    // Controller and plant (simulated or external) subscribe to commands once they are
    // ready; there is no history, so wait for both before the schedule and the start.
    let ready_by = Instant::now() + Duration::from_secs(if options.plant == PlantKind::External { 120 } else { 20 });
    while command_service.dynamic_config().number_of_subscribers() < 2 {
        if Instant::now() > ready_by {
            stop_child(&mut controller, Duration::ZERO);
            if let Some(p) = plant.as_mut() {
                stop_child(p, Duration::ZERO);
            }
            bail!("no plant subscribed to {prefix}/command");
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    // The schedule goes to the plant stamped with its cycle, so the switch is cycle-exact.
    for (from_k, case) in scenario.switch_cycles() {
        command_pub.send_copy(Command { kind: command_kind::SET_CASE, case: u32::from(case), from_k })?;
    }
    // Every cycle's record is allocated before the clock starts.
    let mut recorder = Recorder::new(scenario.cycles());
    command_pub.send_copy(Command { kind: command_kind::START, case: 0, from_k: 0 })?;

    let progress = if options.progress {
        let bar = indicatif::ProgressBar::new(recorder.states.len() as u64 - 1);
        bar.set_style(
            indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} cycles  {msg}")
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        Some(bar)
    } else {
        None
    };
    let mut interrupted = false;
    let started = Instant::now();
    let limit = Duration::from_secs_f64(scenario.duration_s * if options.lockstep { 50.0 } else { 2.0 } + 30.0);
    let mut plant_exit = None;
    while recorder.final_state.is_none() && started.elapsed() < limit {
        if node.wait(Duration::from_millis(5)).is_err() {
            // Ctrl-C or SIGTERM: stop the plant by command, keep recording until its FINAL.
            if !interrupted {
                interrupted = true;
                command_pub.send_copy(Command { kind: command_kind::STOP, case: 0, from_k: 0 })?;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        recorder.drain(&state_sub, &telemetry_sub)?;
        if let (Some(bar), Some(last)) = (&progress, recorder.newest) {
            bar.set_position(last.k);
            bar.set_message(format!("misses {}  case {}", last.misses, last.case));
        }
        if let Some(p) = plant.as_mut() {
            if let Ok(Some(status)) = p.try_wait() {
                // A plant that exits without its FINAL sample (killed, crashed).
                plant_exit = status.code();
                recorder.drain(&state_sub, &telemetry_sub)?;
                break;
            }
        }
    }
    if let Some(bar) = progress {
        bar.finish_and_clear();
    }
    // The controller publishes its last telemetry before the plant's FINAL sample; give it a
    // moment, take everything, then release the peers, which keep their ports open until now.
    std::thread::sleep(Duration::from_millis(20));
    recorder.drain(&state_sub, &telemetry_sub)?;
    command_pub.send_copy(Command { kind: command_kind::RELEASE, case: 0, from_k: 0 })?;
    let controller_exit = stop_child(&mut controller, Duration::from_secs(5));
    if let Some(p) = plant.as_mut() {
        let code = stop_child(p, Duration::from_secs(5));
        plant_exit = plant_exit.or(code);
    }
    let controller_outcome = controller_lines.try_iter().last().unwrap_or_default();
    let plant_outcome = plant_lines.map(|l| l.try_iter().last().unwrap_or_default()).unwrap_or_default();

    let report = analyse(
        options,
        &preset.name,
        &recorder,
        interrupted,
        json!({
            "stale_nodes_cleaned": cleaned,
            "controller": parse(&controller_report),
            "plant": parse(&plant_report),
            "controller_outcome": parse(&controller_outcome),
            "plant_outcome": parse(&plant_outcome),
            "controller_exit": controller_exit,
            "plant_exit": plant_exit,
        }),
    )?;
    Ok(report)
}

/// Every cycle's state and telemetry sample, indexed by k, as they arrive.
struct Recorder {
    states: Vec<Option<StateSample>>,
    telemetry: Vec<Option<Telemetry>>,
    /// Samples whose k had already arrived.
    duplicates: u64,
    /// The state sample with the highest k so far.
    newest: Option<StateSample>,
    final_state: Option<StateSample>,
}

impl Recorder {
    /// Room for states k = 0 ..= cycles.
    fn new(cycles: u64) -> Self {
        let n = cycles as usize + 1;
        Self { states: vec![None; n], telemetry: vec![None; n], duplicates: 0, newest: None, final_state: None }
    }

    /// Takes everything buffered in the two subscribers.
    fn drain(
        &mut self,
        states: &Subscriber<contract::Ipc, StateSample, ()>,
        telemetry: &Subscriber<contract::Ipc, Telemetry, ()>,
    ) -> anyhow::Result<()> {
        while let Some(s) = states.receive()? {
            if let Some(slot) = self.states.get_mut(s.k as usize) {
                self.duplicates += u64::from(slot.is_some());
                *slot = Some(*s);
            }
            if self.newest.is_none_or(|n| s.k > n.k) {
                self.newest = Some(*s);
            }
            if s.flags & state_flags::FINAL != 0 {
                self.final_state = Some(*s);
            }
        }
        while let Some(t) = telemetry.receive()? {
            if let Some(slot) = self.telemetry.get_mut(t.k as usize) {
                self.duplicates += u64::from(slot.is_some());
                *slot = Some(*t);
            }
        }
        Ok(())
    }
}

fn parse(line: &str) -> Value {
    serde_json::from_str(line).unwrap_or(Value::Null)
}

fn core_count() -> usize {
    tightloop::realtime::online_cores()
}

fn analyse(
    options: &RunOptions,
    preset_name: &str,
    recorder: &Recorder,
    interrupted: bool,
    processes: Value,
) -> anyhow::Result<Value> {
    let (states, telemetry, duplicates) = (&recorder.states, &recorder.telemetry, recorder.duplicates);
    let scenario = &options.scenario;
    let out = &options.out;
    let period_ns = 1e9 / f64::from(scenario.rate_hz);
    let last = recorder.newest;
    let last_k = last.map_or(0, |s| s.k);
    let skipped = last.map_or(0, |s| s.skipped);
    let received = states.iter().take(last_k as usize + 1).filter(|s| s.is_some()).count() as u64;
    let lost_samples = (last_k + 1).saturating_sub(received + skipped);
    let tripped = states.iter().flatten().any(|s| s.flags & state_flags::TRIPPED != 0);
    let misses = last.map_or(0, |s| s.misses);
    let max_in_row = states.iter().flatten().map(|s| s.misses_in_row).max().unwrap_or(0);

    let (mut jitter, mut latency, mut compute) = (histogram(), histogram(), histogram());
    let mut cycles = Vec::new();
    let mut last_good_k = 0;
    for k in 0..last_k as usize {
        let (Some(s), Some(t)) = (states[k], telemetry[k]) else { continue };
        if s.flags & state_flags::MISSED == 0 {
            last_good_k = k as u64;
        }
        if s.ideal_ns > 0 {
            jitter.record(s.start_ns.saturating_sub(s.ideal_ns).max(1))?;
        }
        latency.record(t.sent_ns.saturating_sub(s.published_ns).max(1))?;
        compute.record(t.compute_ns.max(1))?;
        // F and the applied torque of cycle k travel with state k+1.
        let next = states.get(k + 1).copied().flatten();
        cycles.push((
            s.case,
            CycleRecord {
                k: s.k,
                t: s.k as f64 * scenario.period_s(),
                q: Vec2::from(s.q),
                dq: Vec2::from(s.dq),
                q_a: Vec2::from(t.q_a),
                dq_a: Vec2::from(t.dq_a),
                tau: Vec2::from(t.tau),
                s: Vec2::from(t.s),
                adaptive_bound: Vec2::from(t.adaptive_bound),
                kp_hat: Vec2::from(t.kp_hat),
                kd_hat: Vec2::from(t.kd_hat),
                uncertainty: next.map_or(Vec2::repeat(f64::NAN), |n| Vec2::from(n.uncertainty)),
                clamped: t.flags & torque_flags::CLAMPED != 0,
            },
        ));
    }
    let records: Vec<CycleRecord> = cycles.iter().map(|(_, c)| *c).collect();
    crate::study::write_trace(
        &out.join("trace.csv"),
        &crate::lockstep::RunRecord {
            law: scenario.controller.law,
            scenario: scenario.clone(),
            cycles: records.clone(),
            diverged: None,
        },
    )?;
    let mut per_case = serde_json::Map::new();
    let mut cases: Vec<u32> = cycles.iter().map(|(c, _)| *c).collect();
    cases.sort_unstable();
    cases.dedup();
    for case in cases {
        let segment: Vec<CycleRecord> = cycles.iter().filter(|(c, _)| *c == case).map(|(_, r)| *r).collect();
        let settle = segment.first().map_or(0.0, |c| c.t) + scenario.settle_s;
        per_case.insert(
            case.to_string(),
            serde_json::to_value(Indices::of(&segment, settle, 1.0 / f64::from(scenario.rate_hz)))?,
        );
    }

    let budget = &scenario.deadline;
    let answered = records.len() as u64;
    let miss_ratio = if answered > 0 { misses as f64 / answered as f64 } else { 1.0 };
    let latency_bound = (budget.latency_bound_fraction * period_ns) as u64;
    let latency_at = latency.value_at_quantile(budget.latency_percentile / 100.0);
    let completed =
        recorder.final_state.is_some_and(|s| s.flags & state_flags::TRIPPED == 0) && last_k >= scenario.cycles();
    let mut reasons = Vec::new();
    if !completed {
        reasons.push(if interrupted {
            "interrupted".to_owned()
        } else {
            format!("ended at cycle {last_k} of {}", scenario.cycles())
        });
    }
    if tripped {
        reasons.push(format!("the plant tripped at cycle {last_k}"));
    }
    if miss_ratio > budget.max_miss_ratio {
        reasons.push(format!("miss ratio {miss_ratio:.2e} > {:.2e}", budget.max_miss_ratio));
    }
    if max_in_row > budget.max_misses_in_a_row {
        reasons.push(format!("{max_in_row} misses in a row > {}", budget.max_misses_in_a_row));
    }
    if !options.lockstep && latency_at > latency_bound {
        reasons.push(format!("latency p{} {latency_at} ns > {latency_bound} ns", budget.latency_percentile));
    }
    if lost_samples > 0 {
        reasons.push(format!("{lost_samples} state samples lost"));
    }
    if duplicates > 0 {
        reasons.push(format!("{duplicates} samples arrived twice"));
    }
    let verdict = if reasons.is_empty() { "pass" } else { "fail" };

    for (name, h) in [("jitter", &jitter), ("latency", &latency), ("compute", &compute)] {
        write_hgrm(&out.join(format!("{name}.hgrm")), h)?;
    }
    jitter_png(&out.join("jitter.png"), &jitter, scenario.rate_hz)?;
    tracking_png(out, &records)?;

    let report = json!({
        "scenario": scenario.name,
        "law": scenario.controller.law,
        "preset": scenario.controller.preset,
        // What `preset` resolved to (`tuned` names one preset per rate).
        "preset_name": preset_name,
        "rate_hz": scenario.rate_hz,
        "duration_s": scenario.duration_s,
        "mode": if options.lockstep { "lockstep" } else { "realtime" },
        "wait": options.wait,
        "pacing": options.pacing,
        "prefix": options.prefix,
        "cycles": answered,
        "last_k": last_k,
        "deadline_misses": misses,
        "miss_ratio": miss_ratio,
        "max_misses_in_a_row": max_in_row,
        "skipped_cycles": skipped,
        "lost_samples": lost_samples,
        "duplicate_samples": duplicates,
        "trips": u64::from(tripped),
        "trip": if tripped { json!({"at_k": last_k, "periods_after_last_good_torque": last_k - last_good_k}) } else { Value::Null },
        "interrupted": interrupted,
        "verdict": verdict,
        "verdict_reasons": reasons,
        "budget": budget_json(budget, latency_bound),
        "latency_ns": percentiles(&latency),
        "jitter_ns": percentiles(&jitter),
        "compute_ns": percentiles(&compute),
        "per_case": per_case,
        "processes": processes,
    });
    fs::write(out.join("report.json"), serde_json::to_string_pretty(&report)? + "\n")?;
    Ok(report)
}

fn budget_json(b: &tightloop::scenario::DeadlineBudget, latency_bound: u64) -> Value {
    json!({
        "max_miss_ratio": b.max_miss_ratio,
        "max_misses_in_a_row": b.max_misses_in_a_row,
        "trip_after_misses": b.trip_after_misses,
        "latency_percentile": b.latency_percentile,
        "latency_bound_ns": latency_bound,
    })
}

fn jitter_png(path: &Path, h: &Histogram<u64>, rate: u32) -> anyhow::Result<()> {
    let max_us = (h.max() as f64 / 1e3).max(1.0);
    let width = (max_us / 60.0).max(0.5);
    let mut bins: Vec<(f64, f64, u64)> = (0..60).map(|i| (i as f64 * width, (i + 1) as f64 * width, 0)).collect();
    for v in h.iter_recorded() {
        let us = v.value_iterated_to() as f64 / 1e3;
        let i = ((us / width) as usize).min(bins.len() - 1);
        bins[i].2 += v.count_at_value();
    }
    plots::log_histogram(path, &format!("Cycle start jitter at {rate} Hz"), "jitter (µs)", &bins)
}

fn tracking_png(out: &Path, records: &[CycleRecord]) -> anyhow::Result<()> {
    let series = |pick: fn(&CycleRecord) -> Vec2, j: usize, color| plots::Series {
        label: format!("joint {}", j + 1),
        color,
        points: records.iter().map(|c| (c.t, pick(c)[j])).collect(),
    };
    let panels = vec![
        plots::Panel {
            y_label: "e (rad)".into(),
            series: vec![series(|c| c.e(), 0, plots::BLUE), series(|c| c.e(), 1, plots::RED)],
        },
        plots::Panel {
            y_label: "tau (N m)".into(),
            series: vec![series(|c| c.tau, 0, plots::BLUE), series(|c| c.tau, 1, plots::RED)],
        },
        plots::Panel {
            y_label: "F (N m)".into(),
            series: vec![series(|c| c.uncertainty, 0, plots::BLUE), series(|c| c.uncertainty, 1, plots::RED)],
        },
    ];
    plots::time_panels(
        &out.join("tracking.png"),
        "Supervised run: tracking error, torque, uncertainty",
        "t (s)",
        &panels,
    )
}

/// The text summary printed at the end.
pub fn summary(report: &Value) -> String {
    let p = |key: &str| {
        let v = &report[key];
        format!(
            "p50 {:.1}  p90 {:.1}  p99 {:.1}  p99.9 {:.1}  max {:.1} µs",
            v["p50"].as_f64().unwrap_or(0.0) / 1e3,
            v["p90"].as_f64().unwrap_or(0.0) / 1e3,
            v["p99"].as_f64().unwrap_or(0.0) / 1e3,
            v["p999"].as_f64().unwrap_or(0.0) / 1e3,
            v["max"].as_f64().unwrap_or(0.0) / 1e3
        )
    };
    let mut s = format!(
        "{} ({} {} Hz, {} s, wait {}, pacing {}): {}\n  cycles {}  misses {} (max {} in a row)  skipped {}  lost {}  trips {}\n",
        report["scenario"].as_str().unwrap_or(""),
        report["mode"].as_str().unwrap_or(""),
        report["rate_hz"],
        report["duration_s"],
        report["wait"].as_str().unwrap_or(""),
        report["pacing"].as_str().unwrap_or(""),
        report["verdict"].as_str().unwrap_or("").to_uppercase(),
        report["cycles"],
        report["deadline_misses"],
        report["max_misses_in_a_row"],
        report["skipped_cycles"],
        report["lost_samples"],
        report["trips"],
    );
    s += &format!("  latency {}\n  jitter  {}\n  compute {}\n", p("latency_ns"), p("jitter_ns"), p("compute_ns"));
    if let Some(cases) = report["per_case"].as_object() {
        for (case, idx) in cases {
            let pair = |v: &Value| {
                format!("{:.3e}, {:.3e}", v[0].as_f64().unwrap_or(f64::NAN), v[1].as_f64().unwrap_or(f64::NAN))
            };
            s += &format!(
                "  case {case}: RMSE [{}] rad, settled [{}] rad\n",
                pair(&idx["rmse"]),
                pair(&idx["rmse_settled"])
            );
        }
    }
    if let Some(reasons) = report["verdict_reasons"].as_array() {
        for r in reasons {
            s += &format!("  fail: {}\n", r.as_str().unwrap_or(""));
        }
    }
    s
}
