//! `tightloop run`: the supervised three-process loop. Validates the configuration, cleans
//! stale iceoryx2 resources, launches controller and plant (or attaches to an external
//! plant), injects the case schedule, records every cycle while the host is sampled, and
//! hands the record to the accounting and the report.

use std::fs;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context;
use iceoryx2::prelude::*;
use serde_json::{json, Value};
use tightloop::contract::pacing::{Pacing, Wait};
use tightloop::contract::ports::SupervisorPorts;
use tightloop::contract::session::fnv1a;
use tightloop::contract::{self, command_kind, Command};
use tightloop::{Robot, Scenario};

use crate::analysis::Analysis;
use crate::launch::Launched;
use crate::recording::{Item, Writer};
use crate::report;
use tightloop_host::host::{self, Watched};

/// Which plant the run has.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum PlantKind {
    /// The simulated robot, launched by the supervisor.
    Sim,
    /// A plant started elsewhere (a hardware driver) under the same prefix.
    External,
}

#[derive(Debug, Clone)]
pub struct RunOptions {
    pub scenario: Scenario,
    pub robot_file: Option<PathBuf>,
    pub robot: Robot,
    pub wait: Wait,
    pub pacing: Pacing,
    pub lockstep: bool,
    pub plant: PlantKind,
    pub prefix: String,
    pub out: PathBuf,
    pub fifo_priority: Option<i32>,
    pub progress: bool,
    /// Record the kernel's scheduling, timer and interrupt events of the loop's cores, to
    /// explain each miss (needs root; where it cannot be opened the report says why).
    pub kernel_record: bool,
    /// Plant and controller hold PM QoS (/dev/cpu_dma_latency) at this many µs; None: not.
    pub cpu_dma_latency_us: Option<u32>,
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
    let scenario_text = toml::to_string(scenario)?;
    fs::write(&scenario_path, &scenario_text)?;
    let session = tightloop::session::session_of(scenario, &options.robot, fnv1a(scenario_text.as_bytes()))
        .map_err(|e| anyhow::anyhow!("the session: {e}"))?;

    contract::quiet_logs();
    let cleaned = contract::clean_stale_resources();
    let node = NodeBuilder::new()
        .name(&"supervisor".try_into()?)
        .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
        .create::<contract::Ipc>()
        .map_err(|e| anyhow::anyhow!("iceoryx2 node: {e:?}"))?;
    let prefix = options.prefix.as_str();
    // It creates every service of the prefix, so that the peers open them with its QoS.
    let ports = SupervisorPorts::open(node, prefix, contract::MAX_BUFFER)?;
    let SupervisorPorts {
        states: state_sub,
        telemetry: telemetry_sub,
        commands: command_pub,
        sessions: session_pub,
        replies: reply_sub,
        node,
        ..
    } = &ports;

    let [controller_core, plant_core] = cores();
    let process = |core: usize| tightloop::process::ProcessArgs {
        scenario: scenario_path.clone(),
        robot: options.robot_file.clone(),
        prefix: prefix.to_owned(),
        core: Some(core),
        fifo_priority: options.fifo_priority,
        cpu_dma_latency: options.cpu_dma_latency_us,
    };
    let startup = Duration::from_secs(20);
    // How long the supervisor waits for a plant to subscribe and answer the session; the
    // controller's idle timeout and the plant's start timeout are set to agree with it.
    let plant_wait = Duration::from_secs(if options.plant == PlantKind::External { 120 } else { 20 });
    let patience = (plant_wait + Duration::from_secs(10)).as_secs_f64().to_string();
    let mut controller_args = process(controller_core).to_args();
    controller_args.extend(["--wait".into(), options.wait.to_string(), "--idle-timeout".into(), patience.clone()]);
    let mut events = crate::events::Events::default();
    events.push("INFO", "start", json!({"prefix": prefix, "rate_hz": scenario.rate_hz, "cycles": scenario.cycles(),
        "wait": options.wait, "pacing": options.pacing, "fifo_priority": options.fifo_priority, "plant": format!("{:?}", options.plant)}));
    let mut controller = Launched::start("controller", "tightloop-controller", &controller_args, startup, &events)?;
    // The standby shares the primary's core one FIFO priority below it, so that the primary
    // always answers first and the standby computes in the rest of the period.
    let mut standby = None;
    if scenario.standby.is_some() {
        let mut args = tightloop::process::ProcessArgs {
            fifo_priority: options.fifo_priority.map(|p| (p - 1).max(1)),
            ..process(controller_core)
        }
        .to_args();
        args.extend(["--wait".into(), options.wait.to_string(), "--idle-timeout".into(), patience.clone()]);
        args.extend(["--role".into(), "standby".into()]);
        match Launched::start("standby", "tightloop-controller", &args, startup, &events) {
            Ok(s) => standby = Some(s),
            Err(e) => {
                controller.finish(Duration::ZERO);
                return Err(e);
            }
        }
    }
    let mut plant = None;
    if options.plant == PlantKind::Sim {
        let mut plant_args = process(plant_core).to_args();
        // The plant's --wait is how lockstep waits for a torque (spin or event); a predictive
        // controller's plant waits as for event (there is no predictive lockstep).
        plant_args.extend(["--pacing".into(), options.pacing.to_string(), "--wait".into(), options.wait.to_string()]);
        plant_args.extend(["--die-with-parent".into(), "--start-timeout".into(), patience]);
        if options.lockstep {
            plant_args.push("--lockstep".into());
        }
        match Launched::start("plant", "tightloop-plant", &plant_args, startup, &events) {
            Ok(p) => plant = Some(p),
            Err(e) => {
                controller.finish(Duration::ZERO);
                if let Some(s) = standby.as_mut() {
                    s.finish(Duration::ZERO);
                }
                return Err(e);
            }
        }
    }
    let pids = json!({
        "supervisor": std::process::id(),
        "controller": controller.pid(),
        "standby": standby.as_ref().map(Launched::pid),
        "plant": plant.as_ref().map(Launched::pid),
    });
    fs::write(options.out.join("pids.json"), pids.to_string())?;

    // Controller and plant (simulated or external) subscribe to commands once they are
    // ready; there is no history, so wait for both before the session and the start. A
    // Ctrl-C or SIGTERM ends every wait, and the report says how far the run came.
    let early = |phase: &str,
                 reason: String,
                 interrupted: bool,
                 controller: &mut Launched,
                 plant: &mut Option<Launched>,
                 standby: &mut Option<Launched>| {
        let _ = command_pub.send_copy(Command { kind: command_kind::STOP, case: 0, from_k: 0 });
        std::thread::sleep(Duration::from_millis(20));
        let _ = command_pub.send_copy(Command { kind: command_kind::RELEASE, case: 0, from_k: 0 });
        let (controller_exit, _) = controller.finish(Duration::from_secs(2));
        if let Some(s) = standby.as_mut() {
            s.finish(Duration::from_secs(2));
        }
        let plant_exit = plant.as_mut().map(|p| p.finish(Duration::from_secs(2)).0);
        early_report(
            options,
            &preset.name,
            phase,
            reason,
            interrupted,
            json!({"controller_exit": controller_exit, "plant_exit": plant_exit}),
        )
    };
    let waiting = format!("waiting for a plant on {prefix}/command");
    let ready_by = Instant::now() + plant_wait;
    let peers = 2 + usize::from(standby.is_some());
    while ports.command_service.subscribers() < peers {
        if node.wait(Duration::from_millis(2)).is_err() {
            return early(
                &waiting,
                format!("interrupted while {waiting}"),
                true,
                &mut controller,
                &mut plant,
                &mut standby,
            );
        }
        if Instant::now() > ready_by {
            let reason = format!("no plant subscribed to {prefix}/command within {} s", plant_wait.as_secs());
            return early(&waiting, reason, false, &mut controller, &mut plant, &mut standby);
        }
    }
    // The session: the plant accepts what the run is, or refuses it with its reason.
    session_pub.send_copy(session)?;
    let reply = loop {
        if let Some(r) = reply_sub.receive()? {
            if r.session_id == session.session_id {
                break *r;
            }
        }
        if node.wait(Duration::from_millis(2)).is_err() {
            return early(
                "session",
                "interrupted while waiting for the plant's answer to the session".into(),
                true,
                &mut controller,
                &mut plant,
                &mut standby,
            );
        }
        if Instant::now() > ready_by + Duration::from_secs(5) {
            let reason = "the plant did not answer the session (a plant of an older contract?)".to_owned();
            return early("session", reason, false, &mut controller, &mut plant, &mut standby);
        }
    };
    events.push(
        if reply.accepted == 1 { "INFO" } else { "ERROR" },
        "session",
        json!({"accepted": reply.accepted == 1, "reason": reply.reason_text(), "q_plant": reply.q, "q0": session.q0}),
    );
    if reply.accepted != 1 {
        let reason = format!("the plant refused the session: {}", reply.reason_text());
        eprintln!("error: {reason}");
        return early("session", reason, false, &mut controller, &mut plant, &mut standby);
    }
    // A NaN position fails the check too.
    let at_start = (0..2).all(|i| (reply.q[i] - session.q0[i]).abs() <= session.q0_tolerance);
    if !at_start {
        let reason = format!(
            "the robot is at q = [{:.4}, {:.4}] rad; the reference starts at q0 = [{:.4}, {:.4}] rad (tolerance {} rad): move it there first",
            reply.q[0], reply.q[1], session.q0[0], session.q0[1], session.q0_tolerance
        );
        eprintln!("error: {reason}");
        return early("session", reason, false, &mut controller, &mut plant, &mut standby);
    }
    let plant_pid = plant.as_ref().map(Launched::pid).or(Some(reply.pid).filter(|&p| p != 0));
    // An external plant pinned itself (or not): sample the core it runs on, not ours.
    let plant_core = match plant {
        Some(_) => plant_core,
        None => plant_pid.and_then(host::last_cpu).unwrap_or(plant_core),
    };
    // The kernel's record of the loop's cores, opened before the start so that it covers
    // cycle 0; where it cannot be, the run goes on and the report says why.
    let tracer = if options.lockstep {
        Err("a lockstep run has no deadlines to explain".to_owned())
    } else if !options.kernel_record {
        Err("turned off (--no-kernel-record)".to_owned())
    } else {
        use tightloop_kernel::{LoopTask, Role};
        let mut tasks = vec![LoopTask { role: Role::Controller, pid: controller.pid() }];
        tasks.extend(plant_pid.map(|pid| LoopTask { role: Role::Plant, pid }));
        tasks.extend(standby.as_ref().map(|s| LoopTask { role: Role::Standby, pid: s.pid() }));
        let mut cpus = vec![controller_core as u32, plant_core as u32];
        cpus.dedup();
        tightloop_kernel::Tracer::start(&tasks, &cpus)
    };
    let kernel_evidence = match &tracer {
        Ok(t) => serde_json::to_value(t.status())?,
        Err(reason) => {
            events.push("WARN", "kernel_record", json!({"status": "unavailable", "reason": reason}));
            json!({"status": "unavailable", "reason": reason})
        }
    };
    // What the run is, first in the recording: `tightloop report` rebuilds the report from it.
    let header = json!({
        "kernel_evidence": kernel_evidence,
        "scenario_toml": scenario_text,
        "preset_name": preset.name,
        "mode": if options.lockstep { "lockstep" } else { "realtime" },
        "wait": options.wait,
        "pacing": options.pacing,
        "fifo_priority": options.fifo_priority,
        "robot_file": options.robot_file,
        "prefix": options.prefix,
        "warnings": options.warnings,
        "cores": [controller_core, plant_core],
        "session": {"accepted": true, "q_plant": reply.q, "q0": session.q0, "period_ns": session.period_ns,
            "cycles": session.cycles, "scenario_hash": format!("{:016x}", session.scenario_hash)},
    });
    let run_header = report::RunHeader::from_json(&header)?;
    let mut recording = Writer::create(&options.out.join(crate::recording::FILE), &header, contract::monotonic_ns())?;
    let mut analysis = Analysis::new(&run_header.scenario, &options.out)?;
    if let Some(cores) = run_header.kernel_cores {
        analysis.expect_kernel_record(cores);
    }
    let mut event_log = crate::events::EventLog::create(&options.out.join("events.jsonl"))?;
    let log_events = |events: &mut crate::events::Events, log: &mut crate::events::EventLog, recording: &mut Writer| {
        for e in events.take() {
            recording.event(&e)?;
            log.write(&e)?;
        }
        anyhow::Ok(())
    };
    let take = |item: Item, recording: &mut Writer, analysis: &mut Analysis| -> anyhow::Result<()> {
        recording.item(&item)?;
        analysis.push(&item)
    };
    let watched = Watched {
        pids: [Some(controller.pid()), plant_pid],
        cores: [controller_core, plant_core],
        standby: standby.as_ref().map(Launched::pid),
    };
    let sampler = host::Sampler::start(watched);
    command_pub.send_copy(Command { kind: command_kind::START, case: 0, from_k: 0 })?;
    events.push("INFO", "started", json!({}));
    // Drills: the controller's are commands it acts on at their cycle; signals go out as the
    // run reaches theirs.
    let mut drills = crate::drills::Runner::new(scenario);
    let drill_pids = crate::drills::Pids { controller: controller.pid(), plant: plant_pid, controller_core };
    let (drill_commands, drill_marks) = drills.commands();
    for c in drill_commands {
        command_pub.send_copy(c)?;
    }
    for m in drill_marks {
        drill_event(&mut events, scenario, &m);
        take(Item::Drill(m), &mut recording, &mut analysis)?;
    }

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
    // A plant that stops publishing is gone: 100 ms of silence on the clock (a plant stalled
    // that long is as good as gone for a 1 kHz loop), 3 s in lockstep (where it waits for each
    // torque), and `plant_wait` before its first state.
    let silence = if options.lockstep { Duration::from_secs(3) } else { Duration::from_millis(100) };
    let mut last_progress = (None, Instant::now());
    let mut interrupted_at = None;
    let mut warned = (0u64, Instant::now() - Duration::from_secs(1));
    // Everything the subscribers and the sampler hold, states and telemetry merged by k (state
    // k, its telemetry, state k+1, ...), then the host's readings: however far the supervisor
    // fell behind (lockstep runs faster than the clock), a cycle's telemetry is taken before
    // the states that would have it accounted without it.
    let (mut states, mut answers) =
        (Vec::with_capacity(contract::MAX_BUFFER), Vec::with_capacity(contract::MAX_BUFFER));
    let mut drain = |recording: &mut Writer, analysis: &mut Analysis| -> anyhow::Result<()> {
        states.clear();
        answers.clear();
        while let Some(s) = state_sub.receive()? {
            states.push(*s);
        }
        while let Some(t) = telemetry_sub.receive()? {
            answers.push(*t);
        }
        let (mut s, mut t) = (states.iter().peekable(), answers.iter().peekable());
        loop {
            let item = match (s.peek(), t.peek()) {
                (Some(a), Some(b)) if a.k <= b.k => Item::State(*s.next().expect("peeked")),
                (_, Some(_)) => Item::Telemetry(*t.next().expect("peeked")),
                (Some(_), None) => Item::State(*s.next().expect("peeked")),
                (None, None) => break,
            };
            take(item, recording, analysis)?;
        }
        for h in sampler.take() {
            take(Item::Host(h), recording, analysis)?;
        }
        for k in tracer.iter().flat_map(|t| t.take()) {
            take(Item::Kernel(k), recording, analysis)?;
        }
        Ok(())
    };
    while analysis.seen.final_state.is_none() && started.elapsed() < limit {
        if node.wait(Duration::from_millis(5)).is_err() {
            // Ctrl-C or SIGTERM: stop the plant by command, keep recording until its FINAL.
            if !interrupted {
                interrupted = true;
                interrupted_at = Some(Instant::now());
                events.push("WARN", "interrupted", json!({"at_k": analysis.newest().map(|s| s.k)}));
                command_pub.send_copy(Command { kind: command_kind::STOP, case: 0, from_k: 0 })?;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        if interrupted_at.is_some_and(|at| at.elapsed() > Duration::from_secs(2)) {
            ended_by = Some("no FINAL state within 2 s of the STOP that the interruption sent".into());
            break;
        }
        drain(&mut recording, &mut analysis)?;
        log_events(&mut events, &mut event_log, &mut recording)?;
        if let Some(newest) = analysis.newest() {
            for m in drills.step(newest.k, &drill_pids) {
                drill_event(&mut events, scenario, &m);
                take(Item::Drill(m), &mut recording, &mut analysis)?;
            }
            for (index, hog) in drills.hogs.drain(..) {
                let (level, detail) = match hog {
                    Ok(pid) => (
                        "WARN",
                        json!({"drill": index, "comm": crate::drills::HOG_NAME, "pid": pid, "core": controller_core, "fifo_priority": 90}),
                    ),
                    Err(why) => ("ERROR", json!({"drill": index, "error": why})),
                };
                events.push(level, "hog", detail);
            }
        }
        // Misses and skips are shown as they happen, at most once a second.
        if let Some(n) = analysis
            .newest()
            .filter(|n| n.misses + n.skipped > warned.0 && warned.1.elapsed() >= Duration::from_secs(1))
        {
            events.push(
                "WARN",
                "misses",
                json!({"k": n.k, "misses": n.misses, "skipped": n.skipped, "misses_in_row": n.misses_in_row}),
            );
            warned = (n.misses + n.skipped, Instant::now());
        }
        if let (Some(bar), Some(last)) = (&progress, analysis.newest()) {
            bar.set_position(last.k);
            bar.set_message(format!("misses {}  skipped {}  case {}", last.misses, last.skipped, last.case));
        }
        let newest = analysis.newest().map(|n| n.k);
        if newest != last_progress.0 {
            last_progress = (newest, Instant::now());
        } else if let Some(k) = newest.filter(|_| last_progress.1.elapsed() > silence && !interrupted) {
            ended_by = Some(format!("plant gone at cycle {k}: no state sample for {} ms", silence.as_millis()));
            for m in drills.plant_gone(k) {
                drill_event(&mut events, scenario, &m);
                take(Item::Drill(m), &mut recording, &mut analysis)?;
            }
            break;
        } else if newest.is_none() && last_progress.1.elapsed() > plant_wait {
            ended_by = Some(format!("the plant sent no state within {} s of START", plant_wait.as_secs()));
            break;
        }
        if let Some(p) = plant.as_mut() {
            if let Ok(Some(status)) = p.child.try_wait() {
                // A plant that exits without its FINAL sample (killed, crashed).
                plant_exit = status.code();
                ended_by = Some(match status.code() {
                    Some(code) => format!("the plant exited with code {code} before its final sample"),
                    None => "the plant was killed before its final sample".to_owned(),
                });
                drain(&mut recording, &mut analysis)?;
                for m in drills.plant_gone(analysis.newest().map_or(0, |n| n.k)) {
                    drill_event(&mut events, scenario, &m);
                    take(Item::Drill(m), &mut recording, &mut analysis)?;
                }
                break;
            }
        }
    }
    if analysis.seen.final_state.is_none() && ended_by.is_none() && started.elapsed() >= limit {
        ended_by = Some(format!("no final sample within the time limit of {:.0} s", limit.as_secs_f64()));
    }
    if let Some(bar) = progress {
        bar.finish_and_clear();
    }
    // The controller publishes its last telemetry before the plant's FINAL sample; give it a
    // moment, take everything, then release the peers, which keep their ports open until now.
    std::thread::sleep(Duration::from_millis(20));
    drain(&mut recording, &mut analysis)?;
    let switches = [
        host::context_switches(controller.pid()).map(|(_, involuntary)| involuntary),
        plant_pid.and_then(host::context_switches).map(|(_, involuntary)| involuntary),
    ];
    if ended_by.is_some() {
        // The plant is gone or hung: the controller is stopped, not left waiting.
        command_pub.send_copy(Command { kind: command_kind::STOP, case: 0, from_k: 0 })?;
    }
    for h in sampler.finish() {
        take(Item::Host(h), &mut recording, &mut analysis)?;
    }
    for k in tracer.map(tightloop_kernel::Tracer::finish).unwrap_or_default() {
        take(Item::Kernel(k), &mut recording, &mut analysis)?;
    }
    command_pub.send_copy(Command { kind: command_kind::RELEASE, case: 0, from_k: 0 })?;
    events.push("INFO", "release", json!({"final_k": analysis.seen.final_state.map(|s| s.k), "ended_by": ended_by}));
    let (controller_exit, controller_outcome) = controller.finish(Duration::from_secs(5));
    let (standby_exit, standby_outcome) =
        standby.as_mut().map_or((None, Value::Null), |s| s.finish(Duration::from_secs(5)));
    let (plant_code, plant_outcome) = plant.as_mut().map_or((None, Value::Null), |p| p.finish(Duration::from_secs(5)));
    plant_exit = plant_exit.or(plant_code);
    let analysed = analysis.finish()?;

    let processes = json!({
        "stale_nodes_cleaned": cleaned,
        "controller": controller.report,
        "plant": plant.as_ref().map_or(Value::Null, |p| p.report.clone()),
        "controller_outcome": controller_outcome,
        "plant_outcome": plant_outcome,
        "controller_exit": controller_exit,
        "plant_exit": plant_exit,
        "standby": standby.as_ref().map_or(Value::Null, |s| s.report.clone()),
        "standby_outcome": standby_outcome,
        "standby_exit": standby_exit,
    });
    let mut obtained = serde_json::Map::new();
    for (role, r) in [("controller", &controller.report), ("plant", plant.as_ref().map_or(&Value::Null, |p| &p.report))]
    {
        if !r.is_null() {
            obtained.insert(role.to_owned(), json!({"core": r["core"], "pinning": r["pinning"], "sched_fifo": r["sched_fifo"], "mlockall": r["mlockall"], "pm_qos": r["pm_qos"]}));
        }
    }
    // How the run ended, last in the recording.
    let end = json!({
        "interrupted": interrupted,
        "ended_by": ended_by,
        "processes": processes,
        "obtained": obtained,
        "switches": switches,
        "supervisor_peak_rss_bytes": host::peak_rss_bytes(),
    });
    let report = report::assemble(&run_header, &end, &analysed)?;
    events.add_episodes(&analysed.acc);
    events.push(
        "INFO",
        "exit",
        json!({"verdict": report["verdict"], "reasons": report["verdict_reasons"],
            "controller_exit": controller_exit, "plant_exit": plant_exit}),
    );
    log_events(&mut events, &mut event_log, &mut recording)?;
    event_log.finish()?;
    recording.finish(&end, contract::monotonic_ns())?;
    report::write_files(&options.out, &run_header, &analysed, &report)?;
    Ok(report)
}

/// A drill's injection or detection, in the event log and on the terminal.
fn drill_event(events: &mut crate::events::Events, scenario: &Scenario, m: &crate::drills::DrillMark) {
    let spec = scenario.drill.get(m.index as usize).map(|d| d.label());
    events.push("WARN", "drill", json!({"drill": spec, "mark": m.mark, "k": m.k}));
}

/// The report of a run that ended before its loop started (interrupted, no plant, a refused
/// session): it says which phase the run reached and why it ended there.
fn early_report(
    options: &RunOptions,
    preset_name: &str,
    phase: &str,
    reason: String,
    interrupted: bool,
    processes: Value,
) -> anyhow::Result<Value> {
    let s = &options.scenario;
    let report = json!({
        "scenario": s.name,
        "law": s.controller.law,
        "preset": s.controller.preset,
        "preset_name": preset_name,
        "rate_hz": s.rate_hz,
        "duration_s": s.duration_s,
        "mode": if options.lockstep { "lockstep" } else { "realtime" },
        "wait": options.wait,
        "pacing": options.pacing,
        "prefix": options.prefix,
        "phase": phase,
        "planned_cycles": s.cycles(),
        "cycles": 0,
        "interrupted": interrupted,
        "verdict": "fail",
        "verdict_reasons": [reason],
        "processes": processes,
    });
    fs::write(options.out.join("report.json"), serde_json::to_string_pretty(&report)? + "\n")?;
    Ok(report)
}

pub use crate::report::summary;
