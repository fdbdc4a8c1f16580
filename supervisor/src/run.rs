//! `tightloop run`: the supervised three-process loop. Validates the configuration, cleans
//! stale iceoryx2 resources, launches controller and plant (or attaches to an external
//! plant), injects the case schedule, records every cycle while the host is sampled, and
//! hands the record to the accounting and the report.

use std::fs;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use iceoryx2::prelude::*;
use serde_json::{json, Value};
use tightloop::contract::{self, command_kind, Command, StateSample, Telemetry};
use tightloop::{Robot, Scenario};

use crate::accounting::{Accounting, RunFacts, Timeline};
use crate::host::{self, Watched};
use crate::launch::Launched;
use crate::record::Recorder;
use crate::report;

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
    /// Printed before the run and kept in the report (from `doctor`'s facts).
    pub warnings: Vec<String>,
}

/// Controller on core 0, plant on core 1 (the two cores of the latency benchmark); on a
/// one-core machine both share core 0.
fn cores() -> [usize; 2] {
    [0, if tightloop::realtime::online_cores() >= 2 { 1 } else { 0 }]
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

    let [controller_core, plant_core] = cores();
    let process = |core: usize| tightloop::process::ProcessArgs {
        scenario: scenario_path.clone(),
        robot: options.robot_file.clone(),
        prefix: prefix.to_owned(),
        core: Some(core),
        fifo_priority: options.fifo_priority,
    };
    let startup = Duration::from_secs(20);
    let mut controller_args = process(controller_core).to_args();
    controller_args.extend(["--wait".into(), options.wait.clone()]);
    let mut controller = Launched::start("tightloop-controller", &controller_args, startup)?;
    let mut plant = None;
    if options.plant == PlantKind::Sim {
        let mut plant_args = process(plant_core).to_args();
        plant_args.extend(["--pacing".into(), options.pacing.clone(), "--wait".into(), options.wait.clone()]);
        if options.lockstep {
            plant_args.push("--lockstep".into());
        }
        match Launched::start("tightloop-plant", &plant_args, startup) {
            Ok(p) => plant = Some(p),
            Err(e) => {
                controller.finish(Duration::ZERO);
                return Err(e);
            }
        }
    }
    let pids = json!({
        "supervisor": std::process::id(),
        "controller": controller.pid(),
        "plant": plant.as_ref().map(Launched::pid),
    });
    fs::write(options.out.join("pids.json"), pids.to_string())?;

    // Controller and plant (simulated or external) subscribe to commands once they are
    // ready; there is no history, so wait for both before the schedule and the start.
    let ready_by = Instant::now() + Duration::from_secs(if options.plant == PlantKind::External { 120 } else { 20 });
    while command_service.dynamic_config().number_of_subscribers() < 2 {
        if Instant::now() > ready_by {
            controller.finish(Duration::ZERO);
            if let Some(p) = plant.as_mut() {
                p.finish(Duration::ZERO);
            }
            bail!("no plant subscribed to {prefix}/command");
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    // The schedule goes to the plant stamped with its cycle, so the switch is cycle-exact.
    for (from_k, case) in scenario.switch_cycles() {
        command_pub.send_copy(Command { kind: command_kind::SET_CASE, case: u32::from(case), from_k })?;
    }
    // Every cycle's record, and room for the host's readings, allocated before the clock starts.
    let mut recorder = Recorder::new(scenario.cycles());
    let watched = Watched { pids: [Some(controller.pid()), plant.as_ref().map(Launched::pid)], cores: cores() };
    let expected_samples = (scenario.duration_s / host::SAMPLE_INTERVAL.as_secs_f64() * 1.2) as usize + 1000;
    let sampler = host::Sampler::start(watched, if options.lockstep { 1000 } else { expected_samples });
    command_pub.send_copy(Command { kind: command_kind::START, case: 0, from_k: 0 })?;

    let progress = options.progress.then(|| {
        let bar = indicatif::ProgressBar::new(scenario.cycles());
        bar.set_style(
            indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} cycles  {msg}")
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        bar
    });
    let mut interrupted = false;
    let started = Instant::now();
    let limit = Duration::from_secs_f64(scenario.duration_s * if options.lockstep { 50.0 } else { 2.0 } + 30.0);
    let mut plant_exit = None;
    let mut ended_by = None;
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
            bar.set_message(format!("misses {}  skipped {}  case {}", last.misses, last.skipped, last.case));
        }
        if let Some(p) = plant.as_mut() {
            if let Ok(Some(status)) = p.child.try_wait() {
                // A plant that exits without its FINAL sample (killed, crashed).
                plant_exit = status.code();
                ended_by = Some(match status.code() {
                    Some(code) => format!("the plant exited with code {code} before its final sample"),
                    None => "the plant was killed before its final sample".to_owned(),
                });
                recorder.drain(&state_sub, &telemetry_sub)?;
                break;
            }
        }
    }
    if recorder.final_state.is_none() && ended_by.is_none() && started.elapsed() >= limit {
        ended_by = Some(format!("no final sample within the time limit of {:.0} s", limit.as_secs_f64()));
    }
    if let Some(bar) = progress {
        bar.finish_and_clear();
    }
    // The controller publishes its last telemetry before the plant's FINAL sample; give it a
    // moment, take everything, then release the peers, which keep their ports open until now.
    std::thread::sleep(Duration::from_millis(20));
    recorder.drain(&state_sub, &telemetry_sub)?;
    let switches = [
        host::context_switches(controller.pid()).map(|(_, involuntary)| involuntary),
        plant.as_ref().and_then(|p| host::context_switches(p.pid())).map(|(_, involuntary)| involuntary),
    ];
    let host_samples = sampler.finish();
    command_pub.send_copy(Command { kind: command_kind::RELEASE, case: 0, from_k: 0 })?;
    let (controller_exit, controller_outcome) = controller.finish(Duration::from_secs(5));
    let (plant_code, plant_outcome) = plant.as_mut().map_or((None, Value::Null), |p| p.finish(Duration::from_secs(5)));
    plant_exit = plant_exit.or(plant_code);

    let (states, telemetry) = recorder.recorded();
    let period_ns = scenario.period_ns();
    let acc = Accounting::of(&Timeline { states, telemetry, host: &host_samples, period_ns });
    let last_k = recorder.newest.map_or(0, |s| s.k);
    let facts = RunFacts {
        planned_cycles: scenario.cycles(),
        completed: recorder.final_state.is_some_and(|s| s.flags & contract::state_flags::TRIPPED == 0)
            && last_k >= scenario.cycles(),
        interrupted,
        tripped_at: report::tripped(states),
        last_k,
        lockstep: options.lockstep,
        duplicates: recorder.duplicates,
        ended_by,
    };
    let mut reasons = crate::accounting::verdict(&acc, &facts, &scenario.deadline);
    if recorder.out_of_range > 0 {
        reasons.push(format!(
            "contract violation: {} samples with k beyond the run's {} cycles",
            recorder.out_of_range,
            scenario.cycles()
        ));
    }
    let host_report = host::HostReport::of(&host_samples, &watched, switches);
    let processes = json!({
        "stale_nodes_cleaned": cleaned,
        "controller": controller.report,
        "plant": plant.as_ref().map_or(Value::Null, |p| p.report.clone()),
        "controller_outcome": controller_outcome,
        "plant_outcome": plant_outcome,
        "controller_exit": controller_exit,
        "plant_exit": plant_exit,
    });
    let mut obtained = serde_json::Map::new();
    for (role, r) in [("controller", &controller.report), ("plant", plant.as_ref().map_or(&Value::Null, |p| &p.report))]
    {
        if !r.is_null() {
            obtained.insert(role.to_owned(), json!({"core": r["core"], "pinning": r["pinning"], "sched_fifo": r["sched_fifo"], "mlockall": r["mlockall"]}));
        }
    }

    // Files: trace, outcomes, histograms, figures, then the report.
    let out = &options.out;
    let cycles = report::cycle_records(scenario, states, telemetry);
    let records: Vec<_> = cycles.iter().map(|(_, c)| *c).collect();
    crate::study::write_trace(
        &out.join("trace.csv"),
        &crate::lockstep::RunRecord {
            law: scenario.controller.law,
            scenario: scenario.clone(),
            cycles: records.clone(),
            diverged: None,
        },
    )?;
    report::write_outcomes(&out.join("outcomes.csv"), &acc)?;
    for (name, h) in [("jitter", &acc.jitter), ("latency", &acc.latency), ("compute", &acc.compute)] {
        report::write_hgrm(&out.join(format!("{name}.hgrm")), h)?;
    }
    report::jitter_png(&out.join("jitter.png"), &acc.jitter, scenario.rate_hz, period_ns)?;
    let t0 = states.iter().flatten().find(|s| s.ideal_ns > 0).map(|s| s.ideal_ns - s.woke_for() * period_ns);
    report::timeline_png(
        &out.join("timeline.png"),
        &acc,
        &host_samples,
        t0,
        &scenario.switch_cycles().collect::<Vec<_>>(),
    )?;
    report::tracking_png(out, &records)?;

    let trip = facts.tripped_at.map(|k| {
        let last_good = (0..k as usize)
            .rev()
            .find(|&j| acc.outcomes.get(j).is_some_and(|o| *o == crate::accounting::Outcome::OnTime))
            .unwrap_or(0) as u64;
        json!({"at_k": k, "periods_after_last_good_torque": k - last_good})
    });
    let mut report = json!({
        "scenario": scenario.name,
        "law": scenario.controller.law,
        "preset": scenario.controller.preset,
        // What `preset` resolved to (`tuned` names one preset per rate).
        "preset_name": preset.name,
        "rate_hz": scenario.rate_hz,
        "duration_s": scenario.duration_s,
        "mode": if options.lockstep { "lockstep" } else { "realtime" },
        "wait": options.wait,
        "pacing": options.pacing,
        "fifo_priority": options.fifo_priority,
        "prefix": options.prefix,
        "planned_cycles": scenario.cycles(),
        "last_k": last_k,
        "lost_samples": acc.lost,
        "duplicate_samples": recorder.duplicates,
        "out_of_range_samples": recorder.out_of_range,
        "trips": u64::from(facts.tripped_at.is_some()),
        "trip": trip,
        "interrupted": interrupted,
        "verdict": if reasons.is_empty() { "pass" } else { "fail" },
        "verdict_reasons": reasons,
        "budget": budget_json(&scenario.deadline, period_ns),
        "host": host_report,
        "obtained": obtained,
        "per_case": report::per_case(scenario, &cycles)?,
        "warnings": options.warnings,
        "processes": processes,
    });
    if let (Some(map), Value::Object(acc_fields)) = (report.as_object_mut(), report::accounting_json(&acc, 200)) {
        map.extend(acc_fields);
    }
    fs::write(out.join("report.json"), serde_json::to_string_pretty(&report)? + "\n")?;
    Ok(report)
}

fn budget_json(b: &tightloop::scenario::DeadlineBudget, period_ns: u64) -> Value {
    json!({
        "max_miss_ratio": b.max_miss_ratio,
        "max_misses_in_a_row": b.max_misses_in_a_row,
        "max_skipped_ratio": b.max_skipped_ratio,
        "max_skipped_in_a_row": b.max_skipped_in_a_row,
        "trip_after_misses": b.trip_after_misses,
        "latency_percentile": b.latency_percentile,
        "latency_bound_ns": (b.latency_bound_fraction * period_ns as f64) as u64,
    })
}

pub use crate::report::summary;
