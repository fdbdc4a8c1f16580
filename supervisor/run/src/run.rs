//! `tightloop run`: the supervised three-process loop, in phases that each fit a screen:
//! prepare (the scenario for the peers, the session, the ports, stale resources cleaned),
//! launch (controller, standby, plant), handshake (every peer up, the session accepted at the
//! reference's start), start (the kernel's record, the recording's header, the host's sampler,
//! START, the drills), observe (every cycle recorded and accounted while it runs), and end
//! (RELEASE, the peers collected, the report).

use std::fs;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context;
use serde_json::{json, Value};
use tightloop::contract::lock::PrefixLock;
use tightloop::contract::pacing::{Pacing, Wait};
use tightloop::contract::ports::SupervisorPorts;
use tightloop::contract::session::{fnv1a, Session, SessionReply};
use tightloop::contract::signals;
use tightloop::contract::{self, command_kind, Command, StateSample, Telemetry};
use tightloop::{Robot, Scenario};

use crate::analysis::Analysis;
use crate::launch::{Launched, Program};
use crate::recording::{Item, Writer};
use crate::report;
use tightloop_fleet::{Beacon, CommandKind, RemoteCommand};
use tightloop_host::host::{self, Watched};

/// What a run writes per cycle, bytes, rounded up: run.mcap about 425, trace.csv about 480,
/// outcomes.csv about 16 (a 10^6-cycle run at 1 kHz, 2026-12-17).
pub const RECORD_BYTES_PER_CYCLE: u64 = 1024;

/// How often the recording's chunk is closed and handed to the file: a killed supervisor
/// loses at most this much of its record.
const RECORDING_FLUSH: Duration = Duration::from_secs(1);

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
    /// What runs as the controller (and the standby): the shipped `tightloop-controller`,
    /// or a law of the user's own (`--controller-cmd`).
    pub controller: Program,
    pub prefix: String,
    pub out: PathBuf,
    pub fifo_priority: Option<i32>,
    /// How the terminal shows the run while it goes.
    pub view: tightloop_live::terminal::View,
    /// Serve the run live on Foxglove's WebSocket protocol at HOST:PORT; None: not.
    pub foxglove: Option<String>,
    /// The most Foxglove clients served at once.
    pub foxglove_max_clients: usize,
    /// Record the kernel's scheduling, timer and interrupt events of the loop's cores, to
    /// explain each miss, read the way given (needs root; where it cannot be opened the
    /// report says why); None: not.
    pub kernel_record: Option<tightloop_kernel::Reader>,
    /// Plant and controller hold PM QoS (/dev/cpu_dma_latency) at this many µs; None: not.
    pub cpu_dma_latency_us: Option<u32>,
    /// The fleet: status, events and report on Zenoh, and remote commands (off unless given).
    pub zenoh: tightloop_fleet::ZenohArgs,
    /// Printed before the run and kept in the report (from `doctor`'s facts).
    pub warnings: Vec<String>,
}

/// Controller on core 0, plant on core 1 (the two cores of the latency benchmark); on a
/// one-core machine both share core 0.
fn cores() -> [usize; 2] {
    [0, if tightloop::realtime::online_cores() >= 2 { 1 } else { 0 }]
}

/// The supervised run, in its phases: prepare, launch, handshake, record, observe, end. Returns
/// the report (also written to DIR/report.json).
pub fn run(options: &RunOptions) -> anyhow::Result<Value> {
    // An interrupt (SIGINT, SIGTERM) at any moment ends the run in the phase it reached, with
    // a report that says so; what the run created is closed on the way out.
    let interrupted = |phase: &str| {
        fs::create_dir_all(&options.out).with_context(|| format!("creating {}", options.out.display()))?;
        let reason = format!("interrupted in phase `{phase}`, before the loop started");
        early_report(options, &options.scenario.controller.preset, None, phase, reason, true, Value::Null)
    };
    if signals::requested() {
        return interrupted("start");
    }
    let prepared = Prepared::new(options)?;
    if signals::requested() {
        return interrupted("prepare");
    }
    let mut events = crate::events::Events::default();
    let mut peers = Peers::launch(options, &prepared, &mut events)?;
    let reply = match peers.handshake(options, &prepared, &mut events)? {
        Handshake::Accepted(reply) => reply,
        Handshake::Ended(report) => return Ok(report),
    };
    let mut live = Live::start(options, &prepared, &peers, &reply, &mut events)?;
    let ending = live.observe(options, &prepared, &mut peers, &mut events)?;
    if let Some(why) = ending.record_failed {
        return live.abandon(options, &prepared, peers, why);
    }
    live.end(options, &prepared, peers, ending, &mut events)
}

/// What the run is before anything is launched: the scenario as written for the peers, the
/// session, and the supervisor's ports (which create every service of the prefix).
struct Prepared {
    /// The shipped law's preset; None for a law of the user's own, which has its own gains.
    preset: Option<controller::Preset>,
    scenario_path: PathBuf,
    scenario_text: String,
    session: Session,
    stale_nodes_cleaned: usize,
    ports: SupervisorPorts,
    /// Controller, plant.
    cores: [usize; 2],
    /// How long the supervisor waits for a plant to subscribe and answer the session; the
    /// controller's idle timeout and the plant's start timeout are set to agree with it.
    plant_wait: Duration,
    /// The run on Zenoh, where asked for.
    beacon: Option<Beacon>,
    /// The run served live to Foxglove, where asked for.
    foxglove: Option<std::sync::Arc<tightloop_live::Foxglove>>,
    /// Last, so that the prefix is free only once everything above is closed.
    _lock: PrefixLock,
}

impl Prepared {
    fn new(options: &RunOptions) -> anyhow::Result<Self> {
        // One run per prefix, before anything is written or opened: a second supervisor
        // would record the first one's samples as its own.
        let lock = PrefixLock::take(&options.prefix, tightloop::contract::lock::LockRole::Supervisor)?;
        let scenario = &options.scenario;
        let preset = match options.controller {
            Program::Beside(_) => Some(controller::Preset::load(&scenario.controller.preset, scenario.rate_hz)?),
            Program::Command(_) => None,
        };
        scenario.check_workspace(&options.robot)?;
        fs::create_dir_all(&options.out).with_context(|| format!("creating {}", options.out.display()))?;
        let scenario_path = options.out.join("scenario.toml");
        let scenario_text = toml::to_string(scenario)?;
        fs::write(&scenario_path, &scenario_text)?;
        let session = tightloop::session::session_of(scenario, &options.robot, fnv1a(scenario_text.as_bytes()))
            .map_err(|e| anyhow::anyhow!("the session: {e}"))?;
        contract::quiet_logs();
        let stale_nodes_cleaned = contract::clean_stale_resources();
        // The process's own handler (contract::signals) sees SIGINT and SIGTERM from its first
        // instruction; iceoryx2's would only from here on.
        let node = contract::node("supervisor").map_err(|e| anyhow::anyhow!("iceoryx2 node: {e}"))?;
        let ports = SupervisorPorts::open(node, &options.prefix, contract::MAX_BUFFER)?;
        let plant_wait = Duration::from_secs(if options.plant == PlantKind::External { 120 } else { 20 });
        // A bad Zenoh flag is one error before anything is launched; the network itself is
        // met on the beacon's own thread.
        let beacon = options.zenoh.enabled().then(|| Beacon::start(&options.zenoh, &options.prefix)).transpose()?;
        let foxglove = match &options.foxglove {
            Some(addr) => {
                let name = format!("tightloop {}", options.prefix);
                let server = tightloop_live::Foxglove::start_limited(
                    addr,
                    &name,
                    &crate::recording::live_topics(),
                    options.foxglove_max_clients,
                )?;
                tightloop_live::terminal::say(format!(
                    "foxglove: serving the run live on ws://{} (Foxglove: Open connection)",
                    server.addr
                ));
                Some(std::sync::Arc::new(server))
            }
            None => None,
        };
        Ok(Self {
            preset,
            scenario_path,
            scenario_text,
            session,
            stale_nodes_cleaned,
            ports,
            cores: cores(),
            plant_wait,
            beacon,
            foxglove,
            _lock: lock,
        })
    }

    fn command(&self, kind: u32) -> anyhow::Result<()> {
        self.ports.commands.send_copy(Command { kind, case: 0, from_k: 0 })?;
        Ok(())
    }

    /// Waits up to `timeout` (a signal ends it early); false once Ctrl-C or SIGTERM came.
    fn wait(&self, timeout: Duration) -> bool {
        let _ = self.ports.node.wait(timeout);
        !signals::requested()
    }
}

/// The processes the supervisor launched.
struct Peers {
    controller: Launched,
    standby: Option<Launched>,
    /// None for an external plant.
    plant: Option<Launched>,
}

/// How the handshake ended: a session the plant accepted at the reference's start, or the
/// report of a run that ended before its loop.
enum Handshake {
    Accepted(Box<SessionReply>),
    Ended(Value),
}

impl Peers {
    /// Launches the controller, the standby and the simulated plant, and writes pids.json.
    fn launch(options: &RunOptions, prepared: &Prepared, events: &mut crate::events::Events) -> anyhow::Result<Self> {
        let scenario = &options.scenario;
        let [controller_core, plant_core] = prepared.cores;
        let process = |core: usize| tightloop::process::ProcessArgs {
            scenario: prepared.scenario_path.clone(),
            robot: options.robot_file.clone(),
            instance: tightloop::process::InstanceArgs {
                prefix: options.prefix.clone(),
                core: Some(core),
                fifo_priority: options.fifo_priority,
                cpu_dma_latency: options.cpu_dma_latency_us,
            },
        };
        let startup = Duration::from_secs(20);
        let patience = (prepared.plant_wait + Duration::from_secs(10)).as_secs_f64().to_string();
        let mut controller_args = process(controller_core).to_args();
        controller_args.extend(["--wait".into(), options.wait.to_string(), "--idle-timeout".into(), patience.clone()]);
        events.push("INFO", "start", json!({"prefix": options.prefix, "rate_hz": scenario.rate_hz, "cycles": scenario.cycles(),
            "wait": options.wait, "pacing": options.pacing, "fifo_priority": options.fifo_priority, "plant": format!("{:?}", options.plant)}));
        let mut controller = Launched::start("controller", &options.controller, &controller_args, startup, events)?;
        // The standby shares the primary's core one FIFO priority below it, so that the primary
        // always answers first and the standby computes in the rest of the period.
        let mut standby = None;
        if scenario.standby.is_some() {
            let mut standby_process = process(controller_core);
            standby_process.instance.fifo_priority = options.fifo_priority.map(|p| (p - 1).max(1));
            let mut args = standby_process.to_args();
            args.extend(["--wait".into(), options.wait.to_string(), "--idle-timeout".into(), patience.clone()]);
            args.extend(["--role".into(), "standby".into()]);
            match Launched::start("standby", &options.controller, &args, startup, events) {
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
            // The plant's --wait is how lockstep waits for a torque: spin, or else event (a
            // lockstep run refuses a predictive controller; on the clock the plant ignores it).
            let lockstep_wait = if options.wait == Wait::Spin { Wait::Spin } else { Wait::Event };
            plant_args.extend([
                "--pacing".into(),
                options.pacing.to_string(),
                "--wait".into(),
                lockstep_wait.to_string(),
            ]);
            plant_args.extend(["--die-with-parent".into(), "--start-timeout".into(), patience]);
            if options.lockstep {
                plant_args.push("--lockstep".into());
            }
            match Launched::start("plant", &Program::Beside("tightloop-plant"), &plant_args, startup, events) {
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
        Ok(Self { controller, standby, plant })
    }

    /// Controller and plant (simulated or external) subscribe to commands once they are
    /// ready; there is no history, so wait for both before the session. Then the session:
    /// the plant accepts what the run is, or refuses it with its reason, and the robot must
    /// be where the reference starts. A Ctrl-C or SIGTERM ends every wait, and the report
    /// says how far the run came.
    fn handshake(
        &mut self,
        options: &RunOptions,
        prepared: &Prepared,
        events: &mut crate::events::Events,
    ) -> anyhow::Result<Handshake> {
        let (prefix, session, ports) = (&options.prefix, prepared.session, &prepared.ports);
        let waiting = format!("waiting for a plant on {prefix}/command");
        let ready_by = Instant::now() + prepared.plant_wait;
        let peers = 2 + usize::from(self.standby.is_some());
        while ports.command_service.subscribers() < peers {
            if !prepared.wait(Duration::from_millis(2)) {
                return self.end_early(options, prepared, &waiting, format!("interrupted while {waiting}"), true);
            }
            // A peer that died is named at once, not after the wait.
            if let Some(why) = self.exited() {
                return self.end_early(options, prepared, &waiting, format!("{why}, while {waiting}"), false);
            }
            if Instant::now() > ready_by {
                let reason =
                    format!("no plant subscribed to {prefix}/command within {} s", prepared.plant_wait.as_secs());
                return self.end_early(options, prepared, &waiting, reason, false);
            }
        }
        // The session service keeps no history: a plant that subscribes to it after its command
        // subscriber (the order is the plant author's) would miss a single offer. The same
        // session is offered again until it is answered; a plant answers each id once.
        ports.sessions.send_copy(session)?;
        let mut offered = Instant::now();
        let reply = loop {
            if let Some(r) = ports.replies.receive()? {
                if r.session_id == session.session_id {
                    break *r;
                }
            }
            if offered.elapsed() >= tightloop::contract::ports::SESSION_REOFFER {
                ports.sessions.send_copy(session)?;
                offered = Instant::now();
            }
            if !prepared.wait(Duration::from_millis(2)) {
                let reason = "interrupted while waiting for the plant's answer to the session".to_owned();
                return self.end_early(options, prepared, "session", reason, true);
            }
            if let Some(why) = self.exited() {
                let reason = format!("{why}, while waiting for the plant's answer to the session");
                return self.end_early(options, prepared, "session", reason, false);
            }
            if Instant::now() > ready_by + Duration::from_secs(5) {
                let reason = "the plant did not answer the session (a plant of an older contract?)".to_owned();
                return self.end_early(options, prepared, "session", reason, false);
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
            return self.end_early(options, prepared, "session", reason, false);
        }
        // A NaN position fails the check too.
        let at_start = (0..2).all(|i| (reply.q[i] - session.q0[i]).abs() <= session.q0_tolerance);
        if !at_start {
            let reason = format!(
                "the robot is at q = [{:.4}, {:.4}] rad; the reference starts at q0 = [{:.4}, {:.4}] rad (tolerance {} rad): move it there first",
                reply.q[0], reply.q[1], session.q0[0], session.q0[1], session.q0_tolerance
            );
            eprintln!("error: {reason}");
            return self.end_early(options, prepared, "session", reason, false);
        }
        Ok(Handshake::Accepted(Box::new(reply)))
    }

    /// The first launched peer found to have exited, said in one sentence.
    fn exited(&mut self) -> Option<String> {
        if let Some(why) = self.controller.exited() {
            return Some(why);
        }
        if let Some(why) = self.standby.as_mut().and_then(Launched::exited) {
            return Some(why);
        }
        self.plant.as_mut().and_then(Launched::exited)
    }

    /// Stops and releases the peers of a run that ends before its loop, and writes its report.
    fn end_early(
        &mut self,
        options: &RunOptions,
        prepared: &Prepared,
        phase: &str,
        reason: String,
        interrupted: bool,
    ) -> anyhow::Result<Handshake> {
        let _ = prepared.command(command_kind::STOP);
        std::thread::sleep(Duration::from_millis(20));
        let _ = prepared.command(command_kind::RELEASE);
        let (controller_exit, _) = self.controller.finish(Duration::from_secs(2));
        if let Some(s) = self.standby.as_mut() {
            s.finish(Duration::from_secs(2));
        }
        let plant_exit = self.plant.as_mut().map(|p| p.finish(Duration::from_secs(2)).0);
        let processes = json!({"controller_exit": controller_exit, "plant_exit": plant_exit,
            "controller_ended": self.controller.ended(), "plant_ended": self.plant.as_mut().and_then(Launched::ended)});
        let preset_name = prepared.preset.as_ref().map_or("", |p| p.name.as_str());
        early_report(options, preset_name, self.controller.law(), phase, reason, interrupted, processes)
            .map(Handshake::Ended)
    }
}

/// The run's record while it goes: run.mcap, the analysis that accounts for every cycle,
/// the event log, and the buffers a drain fills. Everything taken goes to the recording
/// first, then to the analysis, so that `tightloop report` rebuilds the same report.
struct Recorder {
    recording: Writer,
    analysis: Analysis,
    event_log: crate::events::EventLog,
    states: Vec<StateSample>,
    answers: Vec<Telemetry>,
}

impl Recorder {
    fn take(&mut self, item: Item) -> anyhow::Result<()> {
        self.recording.item(&item)?;
        self.analysis.push(&item)
    }

    fn log(&mut self, events: &mut crate::events::Events, beacon: Option<&Beacon>) -> anyhow::Result<()> {
        for e in events.take() {
            self.recording.event(&e)?;
            self.event_log.write(&e)?;
            if let Some(b) = beacon {
                b.event(&e);
            }
        }
        Ok(())
    }

    fn drill(&mut self, events: &mut crate::events::Events, m: crate::drills::DrillMark) -> anyhow::Result<()> {
        self.take(Item::Drill(m))?;
        let spec = self.analysis.drills().label(m.index);
        events.push("WARN", "drill", json!({"drill": spec, "mark": m.mark, "k": m.k}));
        Ok(())
    }

    /// Everything the subscribers, the sampler and the kernel's record hold, states and
    /// telemetry merged by k (state k, its telemetry, state k+1, ...), then the host's
    /// readings: however far the supervisor fell behind (lockstep runs faster than the clock),
    /// a cycle's telemetry is taken before the states that would have it accounted without it.
    fn drain(&mut self, ports: &SupervisorPorts, sampler: &host::Sampler, tracer: &Tracer) -> anyhow::Result<()> {
        self.states.clear();
        self.answers.clear();
        while let Some(s) = ports.states.receive()? {
            self.states.push(*s);
        }
        while let Some(t) = ports.telemetry.receive()? {
            self.answers.push(*t);
        }
        let (mut s, mut t) = (0, 0);
        loop {
            let item = match (self.states.get(s), self.answers.get(t)) {
                (Some(a), Some(b)) if a.k <= b.k => {
                    s += 1;
                    Item::State(*a)
                }
                (_, Some(b)) => {
                    t += 1;
                    Item::Telemetry(*b)
                }
                (Some(a), None) => {
                    s += 1;
                    Item::State(*a)
                }
                (None, None) => break,
            };
            self.take(item)?;
        }
        for h in sampler.take() {
            self.take(Item::Host(h))?;
        }
        for k in tracer.iter().flat_map(|t| t.take()) {
            self.take(Item::Kernel(k))?;
        }
        Ok(())
    }
}

/// The kernel's record, or why there is none.
type Tracer = Result<tightloop_kernel::Tracer, String>;

/// The loop as it runs: the record, the host's sampler, the kernel's record and the drills.
struct Live {
    recorder: Recorder,
    run_header: report::RunHeader,
    sampler: host::Sampler,
    tracer: Tracer,
    drills: crate::drills::Runner,
    drill_pids: crate::drills::Pids,
    plant_pid: Option<u32>,
    /// What an external plant obtained, read off its process at the start.
    observed_plant: Option<Value>,
    cores: [usize; 2],
}

/// The observed loop's clocks: how long it may run, how long a plant may be silent, and
/// when it last moved, warned and flushed.
struct Watch {
    terminal: tightloop_live::terminal::Terminal,
    /// The case of the newest state, and the switches seen so far: (cycle, from, to).
    case: Option<u32>,
    switches: Vec<(u64, u32, u32)>,
    /// When the live server was last sent the deadline's counts.
    last_deadline: Instant,
    started: Instant,
    limit: Duration,
    /// A plant that stops publishing is gone: 100 ms of silence on the clock (a plant stalled
    /// that long is as good as gone for a 1 kHz loop), 3 s in lockstep (where it waits for each
    /// torque), and `plant_wait` before its first state.
    silence: Duration,
    last_progress: (Option<u64>, Instant),
    interrupted_at: Option<Instant>,
    warned: (u64, Instant),
    last_flush: Instant,
    /// A lockstep run goes as fast as the loop does, so how long it takes is known only once
    /// it runs: its pace is told once, after [`PACE_AFTER`] (the cycles still to come).
    pace_to_tell: Option<u64>,
    /// When the fleet was last told the run's status.
    last_status: Instant,
}

/// How often the live server is sent the deadline's running counts.
const DEADLINE_EVERY: Duration = Duration::from_millis(100);

/// How often the fleet and the live server are told the status.
const STATUS_EVERY: Duration = Duration::from_secs(1);

/// When a lockstep run tells its pace and how long it has to go.
const PACE_AFTER: Duration = Duration::from_secs(1);

impl Watch {
    fn new(options: &RunOptions) -> Self {
        let scenario = &options.scenario;
        let now = Instant::now();
        Self {
            terminal: tightloop_live::terminal::Terminal::new(options.view),
            case: None,
            switches: Vec::new(),
            last_deadline: now,
            started: now,
            limit: Duration::from_secs_f64(scenario.duration_s * if options.lockstep { 50.0 } else { 2.0 } + 30.0),
            silence: if options.lockstep { Duration::from_secs(3) } else { Duration::from_millis(100) },
            last_progress: (None, now),
            interrupted_at: None,
            warned: (0, now - Duration::from_secs(1)),
            last_flush: now,
            pace_to_tell: options.lockstep.then(|| scenario.cycles()),
            last_status: now,
        }
    }
}

/// How the observed loop ended.
#[derive(Default)]
struct Ending {
    interrupted: bool,
    /// The user whose remote command stopped the run.
    stopped_by: Option<String>,
    /// Why it ended without the plant's FINAL sample (None: it came).
    ended_by: Option<String>,
    plant_exit: Option<i32>,
    /// The record could not be written: the loop was stopped, and why.
    record_failed: Option<String>,
}

impl Live {
    /// Opens the kernel's record (before START, so that it covers cycle 0), writes what the
    /// run is first in the recording, starts the host's sampler, sends START and the
    /// controller's drills.
    fn start(
        options: &RunOptions,
        prepared: &Prepared,
        peers: &Peers,
        reply: &SessionReply,
        events: &mut crate::events::Events,
    ) -> anyhow::Result<Self> {
        let scenario = &options.scenario;
        let session = &prepared.session;
        let [controller_core, plant_core] = prepared.cores;
        let plant_pid = peers.plant.as_ref().map(Launched::pid).or(Some(reply.pid).filter(|&p| p != 0));
        // An external plant pinned itself (or not): sample the core it runs on, not ours, and
        // read off its process what it obtained (it prints its report where we cannot see).
        let plant_core = match peers.plant {
            Some(_) => plant_core,
            None => plant_pid.and_then(host::last_cpu).unwrap_or(plant_core),
        };
        let observed_plant = if peers.plant.is_none() { plant_pid.and_then(host::observe_process) } else { None };
        // Where the kernel's record cannot be opened, the run goes on and the report says why.
        let tracer = if options.lockstep {
            Err("a lockstep run has no deadlines to explain".to_owned())
        } else if let Some(reader) = options.kernel_record {
            use tightloop_kernel::{LoopTask, Role};
            let mut tasks = vec![LoopTask { role: Role::Controller, pid: peers.controller.pid() }];
            tasks.extend(plant_pid.map(|pid| LoopTask { role: Role::Plant, pid }));
            tasks.extend(peers.standby.as_ref().map(|s| LoopTask { role: Role::Standby, pid: s.pid() }));
            let mut cpus = vec![controller_core as u32, plant_core as u32];
            cpus.dedup();
            tightloop_kernel::Tracer::start(&tasks, &cpus, reader)
        } else {
            Err("turned off (--no-kernel-record)".to_owned())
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
            "scenario_toml": prepared.scenario_text,
            // A law of the user's own has no preset of ours; it names itself in its ready line.
            "preset_name": prepared.preset.as_ref().map(|p| p.name.clone()),
            "law": peers.controller.law(),
            "controller_cmd": options.controller.command(),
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
        if let Some(b) = &prepared.beacon {
            b.run_header(&header);
        }
        let run_header = report::RunHeader::from_json(&header)?;
        let mut recording =
            Writer::create(&options.out.join(crate::recording::FILE), &header, contract::monotonic_ns())?;
        if let Some(f) = &prepared.foxglove {
            recording.serve_live(f.clone());
            events.push("INFO", "foxglove", json!({"serving": format!("ws://{}", f.addr)}));
        }
        let mut analysis = Analysis::new(&run_header.scenario, &options.out)?;
        if let Some(cores) = run_header.kernel_cores {
            analysis.expect_kernel_record(cores);
        }
        let event_log = crate::events::EventLog::create(&options.out.join("events.jsonl"))?;
        let mut recorder = Recorder {
            recording,
            analysis,
            event_log,
            states: Vec::with_capacity(contract::MAX_BUFFER),
            answers: Vec::with_capacity(contract::MAX_BUFFER),
        };
        let watched = Watched {
            pids: [Some(peers.controller.pid()), plant_pid],
            cores: [controller_core, plant_core],
            standby: peers.standby.as_ref().map(Launched::pid),
        };
        let sampler = host::Sampler::start(watched);
        prepared.command(command_kind::START)?;
        events.push("INFO", "started", json!({}));
        // Drills: the controller's are commands it acts on at their cycle; signals go out as the
        // run reaches theirs.
        let drills = crate::drills::Runner::new(scenario);
        let drill_pids = crate::drills::Pids { controller: peers.controller.pid(), plant: plant_pid, controller_core };
        let (drill_commands, drill_marks) = drills.commands();
        for c in drill_commands {
            prepared.ports.commands.send_copy(c)?;
        }
        for m in drill_marks {
            recorder.drill(events, m)?;
        }
        Ok(Self {
            recorder,
            run_header,
            sampler,
            tracer,
            drills,
            drill_pids,
            plant_pid,
            observed_plant,
            cores: [controller_core, plant_core],
        })
    }

    fn drain(&mut self, prepared: &Prepared) -> anyhow::Result<()> {
        self.recorder.drain(&prepared.ports, &self.sampler, &self.tracer)
    }

    /// The observed loop: until the plant's FINAL sample, an interruption, a plant gone or
    /// the time limit. Each turn drains the record, logs events, closes a chunk each second,
    /// steps the drills and shows misses as they happen.
    fn observe(
        &mut self,
        options: &RunOptions,
        prepared: &Prepared,
        peers: &mut Peers,
        events: &mut crate::events::Events,
    ) -> anyhow::Result<Ending> {
        let mut watch = Watch::new(options);
        let mut ending = Ending::default();
        while self.recorder.analysis.seen.final_state.is_none() && watch.started.elapsed() < watch.limit {
            if !prepared.wait(Duration::from_millis(5)) {
                // Ctrl-C or SIGTERM: stop the plant by command, keep recording until its FINAL.
                if !ending.interrupted {
                    ending.interrupted = true;
                    watch.interrupted_at = Some(Instant::now());
                    events.push("WARN", "interrupted", json!({"at_k": self.recorder.analysis.newest().map(|s| s.k)}));
                    prepared.command(command_kind::STOP)?;
                }
                std::thread::sleep(Duration::from_millis(5));
            }
            if watch.interrupted_at.is_some_and(|at| at.elapsed() > Duration::from_secs(2)) {
                ending.ended_by = Some("no FINAL state within 2 s of the STOP that the interruption sent".into());
                break;
            }
            if let Err(e) = self.record_turn(prepared, events, &mut watch) {
                // The record cannot be kept (a full disk, say): the loop is stopped safely
                // rather than run on unrecorded.
                let _ = prepared.command(command_kind::STOP);
                ending.record_failed = Some(format!("{e:#}"));
                break;
            }
            self.step_drills(events)?;
            self.show(options, prepared, &mut watch, events);
            self.fleet(options, prepared, &mut watch, &mut ending, events)?;
            if let Some(why) = self.plant_gone(prepared, peers, &mut watch, &ending, events)? {
                ending.plant_exit = why.1;
                ending.ended_by = Some(why.0);
                break;
            }
        }
        if self.recorder.analysis.seen.final_state.is_none()
            && ending.ended_by.is_none()
            && watch.started.elapsed() >= watch.limit
        {
            ending.ended_by =
                Some(format!("no final sample within the time limit of {:.0} s", watch.limit.as_secs_f64()));
        }
        let glance = self.glance(options, prepared, &watch);
        watch.terminal.finish(&glance);
        Ok(ending)
    }

    /// One turn of the record: drain, log, and close a chunk each second.
    fn record_turn(
        &mut self,
        prepared: &Prepared,
        events: &mut crate::events::Events,
        watch: &mut Watch,
    ) -> anyhow::Result<()> {
        self.drain(prepared)?;
        self.recorder.log(events, prepared.beacon.as_ref())?;
        if watch.last_flush.elapsed() >= RECORDING_FLUSH {
            self.recorder.recording.flush()?;
            watch.last_flush = Instant::now();
        }
        Ok(())
    }

    /// The end of a run whose record could not be kept: the plant was sent STOP; the peers
    /// are released and collected, and the run ends with one error that says why, at which
    /// cycle, and where what was written is (run.mcap's complete chunks, which `report`
    /// recovers). No report is written: there is no room for one, or no trust in it.
    fn abandon(
        self,
        options: &RunOptions,
        prepared: &Prepared,
        mut peers: Peers,
        why: String,
    ) -> anyhow::Result<Value> {
        let at_k = self.recorder.analysis.newest().map(|n| n.k);
        std::thread::sleep(Duration::from_millis(20));
        let _ = prepared.command(command_kind::RELEASE);
        peers.controller.finish(Duration::from_secs(5));
        if let Some(s) = peers.standby.as_mut() {
            s.finish(Duration::from_secs(5));
        }
        if let Some(p) = peers.plant.as_mut() {
            p.finish(Duration::from_secs(5));
        }
        let Live { sampler, tracer, .. } = self;
        drop(sampler.finish());
        drop(tracer.map(tightloop_kernel::Tracer::finish));
        anyhow::bail!(
            "the run was stopped safely at cycle {}: its record could not be written ({why}); what was written stays in {} (`tightloop report {}` recovers run.mcap up to its last complete chunk)",
            at_k.map_or("?".to_owned(), |k| k.to_string()),
            options.out.display(),
            options.out.display()
        )
    }

    /// The drills that are due at the newest cycle, and the hogs they started.
    fn step_drills(&mut self, events: &mut crate::events::Events) -> anyhow::Result<()> {
        let Some(newest) = self.recorder.analysis.newest().map(|n| n.k) else { return Ok(()) };
        for m in self.drills.step(newest, &self.drill_pids) {
            self.recorder.drill(events, m)?;
        }
        for (index, hog) in self.drills.hogs.drain(..) {
            let (level, detail) = match hog {
                Ok(pid) => (
                    "WARN",
                    json!({"drill": index, "comm": crate::drills::HOG_NAME, "pid": pid, "core": self.cores[0], "fifo_priority": 90}),
                ),
                Err(why) => ("ERROR", json!({"drill": index, "error": why})),
            };
            events.push(level, "hog", detail);
        }
        Ok(())
    }

    /// The fleet: the status once a second, and the remote commands that came. A stop is
    /// sent as Ctrl-C's is (the plant stops safely, FINAL), and the report names its sender.
    fn fleet(
        &mut self,
        options: &RunOptions,
        prepared: &Prepared,
        watch: &mut Watch,
        ending: &mut Ending,
        events: &mut crate::events::Events,
    ) -> anyhow::Result<()> {
        if watch.last_status.elapsed() >= STATUS_EVERY && (prepared.beacon.is_some() || prepared.foxglove.is_some()) {
            watch.last_status = Instant::now();
            let status = self.status(prepared);
            if let Some(b) = &prepared.beacon {
                b.status(&status);
            }
            if let Some(f) = &prepared.foxglove {
                f.log(crate::recording::LIVE_STATUS, contract::monotonic_ns(), status.to_string().as_bytes());
            }
        }
        let Some(beacon) = &prepared.beacon else { return Ok(()) };
        for told in beacon.told() {
            let c = match told {
                tightloop_fleet::Told::Command(c) => c,
                tightloop_fleet::Told::Refused { command, by, refused, untracked } => {
                    events.push(
                        "WARN",
                        "remote_command",
                        json!({"command": command, "by_claimed": by, "accepted": false,
                            "why": "announced and never arrived: refused by the access control",
                            "refusals": refused, "untracked": untracked}),
                    );
                    continue;
                }
                tightloop_fleet::Told::LoginsFailed { since, total } => {
                    events.push("WARN", "zenoh", json!({"logins_failed": since, "logins_failed_total": total}));
                    continue;
                }
                // A run open to anyone who reaches its port says so once, first: on the
                // terminal (a `zenoh` warning is said above the status block) and in events.
                tightloop_fleet::Told::Open { warning } => {
                    events.push("WARN", "zenoh", json!({"access_control": false, "warning": warning}));
                    continue;
                }
            };
            match c {
                RemoteCommand::Accepted { kind: CommandKind::Stop, by } => {
                    events.push(
                        "WARN",
                        "remote_command",
                        json!({"command": "stop", "by": by, "accepted": true,
                        "at_k": self.recorder.analysis.newest().map(|s| s.k)}),
                    );
                    if !ending.interrupted {
                        ending.interrupted = true;
                        ending.stopped_by = Some(by);
                        watch.interrupted_at = Some(Instant::now());
                        prepared.command(command_kind::STOP)?;
                    }
                }
                RemoteCommand::Accepted { kind: CommandKind::SetCase(case), by } => {
                    let from_k = self.recorder.analysis.newest().map_or(0, |s| s.k + 1);
                    events.push(
                        "WARN",
                        "remote_command",
                        json!({"command": "set-case", "case": case, "by": by,
                        "accepted": true, "from_k": from_k}),
                    );
                    prepared.ports.commands.send_copy(Command { kind: command_kind::SET_CASE, case, from_k })?;
                }
                RemoteCommand::Accepted { kind: CommandKind::Drill(drill), by } => {
                    let newest = self.recorder.analysis.newest().map_or(0, |s| s.k);
                    let rate_hz = options.scenario.rate_hz;
                    let due = newest + crate::drills::lead_cycles(rate_hz);
                    // Queued is not done: a drill the run cannot inject is refused here, and
                    // the refusal is logged and said above the status block.
                    let refused = if options.lockstep {
                        Some("drills need the clock: a lockstep run has none")
                    } else if ending.interrupted || due >= prepared.session.cycles {
                        Some("the run is ending: no cycle is left to inject it at")
                    } else {
                        None
                    };
                    if let Some(why) = refused {
                        events.push(
                            "WARN",
                            "remote_command",
                            json!({"command": "drill", "drill": drill.action(), "by": by, "accepted": false, "why": why}),
                        );
                        continue;
                    }
                    let (commands, marks) = self.drills.add(drill, newest, rate_hz);
                    events.push(
                        "WARN",
                        "remote_command",
                        json!({"command": "drill", "drill": drill.action(), "by": by, "accepted": true, "at_k": newest}),
                    );
                    for c in commands {
                        prepared.ports.commands.send_copy(c)?;
                    }
                    for m in marks {
                        self.recorder.drill(events, m)?;
                    }
                }
                RemoteCommand::Unreachable(why) => {
                    events.push("WARN", "zenoh", json!({"status": "unreachable", "why": why}));
                }
                RemoteCommand::Refused { command, by } => {
                    events.push(
                        "WARN",
                        "remote_command",
                        json!({"command": command, "by_claimed": by,
                        "accepted": false, "why": "announced, then refused by the access control (it never arrived)"}),
                    );
                }
            }
        }
        Ok(())
    }

    /// The run so far, for the fleet: what `tightloop watch` shows.
    fn status(&self, prepared: &Prepared) -> Value {
        let a = &self.recorder.analysis;
        let acc = a.accounting();
        let steal_pct = self.steal_pct();
        json!({
            "t_ns": contract::monotonic_ns(),
            "phase": "loop",
            "k": a.newest().map(|s| s.k),
            "cycles": prepared.session.cycles,
            "on_time": acc.on_time,
            "misses": acc.deadline_misses(),
            "skipped": acc.skipped,
            "lost": acc.lost,
            "unexplained": acc.unexplained(),
            "jitter_p50_ns": acc.jitter.value_at_quantile(0.5),
            "jitter_p99_ns": acc.jitter.value_at_quantile(0.99),
            "latency_p50_ns": acc.latency.value_at_quantile(0.5),
            "latency_p99_ns": acc.latency.value_at_quantile(0.99),
            "steal_pct": steal_pct,
        })
    }

    /// Misses and skips as they happen (in the log at most once a second), the case switches,
    /// the terminal's view, and the deadline's running counts for the live server.
    fn show(&self, options: &RunOptions, prepared: &Prepared, watch: &mut Watch, events: &mut crate::events::Events) {
        let Some(n) = self.recorder.analysis.newest() else {
            // Waiting for the plant's first state: the block says so (cycle 0) from the start.
            if watch.terminal.due() {
                let glance = self.glance(options, prepared, watch);
                watch.terminal.show(&glance);
            }
            return;
        };
        if n.misses + n.skipped > watch.warned.0 && watch.warned.1.elapsed() >= Duration::from_secs(1) {
            events.push(
                "WARN",
                "misses",
                json!({"k": n.k, "misses": n.misses, "skipped": n.skipped, "misses_in_row": n.misses_in_row}),
            );
            watch.warned = (n.misses + n.skipped, Instant::now());
        }
        match watch.case {
            Some(c) if c != n.case => {
                watch.switches.push((n.k, c, n.case));
                events.push("INFO", "case", json!({"k": n.k, "from": c, "to": n.case}));
            }
            _ => {}
        }
        watch.case = Some(n.case);
        if let Some(cycles) = watch.pace_to_tell.filter(|_| watch.started.elapsed() >= PACE_AFTER) {
            let elapsed = watch.started.elapsed().as_secs_f64();
            let per_s = n.k as f64 / elapsed;
            let to_go_s = if per_s > 0.0 { cycles.saturating_sub(n.k) as f64 / per_s } else { f64::INFINITY };
            events.push(
                "INFO",
                "pace",
                json!({"k": n.k, "cycles": cycles, "cycles_per_s": per_s.round(),
                       "to_go_s": if to_go_s.is_finite() { json!(to_go_s.round()) } else { json!(null) }}),
            );
            if watch.terminal.view() == tightloop_live::terminal::View::Lines {
                // Without the block (no terminal), the one line that says how long.
                eprintln!("lockstep: {per_s:.0} cycles/s, {} of {cycles} cycles, about {to_go_s:.0} s to go", n.k);
            }
            watch.pace_to_tell = None;
        }
        if let Some(f) = prepared.foxglove.as_ref().filter(|_| watch.last_deadline.elapsed() >= DEADLINE_EVERY) {
            watch.last_deadline = Instant::now();
            let acc = self.recorder.analysis.accounting();
            let counts = json!({
                "t": self.recorder.recording.t(contract::monotonic_ns()),
                "k": n.k,
                "on_time": acc.on_time,
                "misses": acc.deadline_misses(),
                "skipped": acc.skipped,
                "lost": acc.lost,
                "unexplained": acc.unexplained(),
                "misses_in_row": n.misses_in_row,
                "longest_misses_in_a_row": acc.max_misses_in_a_row,
                "longest_skipped_in_a_row": acc.max_skipped_in_a_row,
            });
            f.log(crate::recording::LIVE_DEADLINE, contract::monotonic_ns(), counts.to_string().as_bytes());
        }
        if watch.terminal.due() {
            let glance = self.glance(options, prepared, watch);
            watch.terminal.show(&glance);
        }
    }

    /// The run at a glance, for the terminal.
    fn glance(&self, options: &RunOptions, prepared: &Prepared, watch: &Watch) -> tightloop_live::terminal::Glance {
        let a = &self.recorder.analysis;
        let acc = a.accounting();
        let n = a.newest();
        let scenario = &options.scenario;
        let elapsed_s = watch.started.elapsed().as_secs_f64();
        tightloop_live::terminal::Glance {
            title: format!(
                "{} at {} Hz, prefix {}{}",
                self.run_header.header["law"]
                    .as_str()
                    .map_or_else(|| scenario.controller.law.to_string(), str::to_owned),
                scenario.rate_hz,
                options.prefix,
                if options.lockstep { ", lockstep" } else { "" }
            ),
            k: n.map_or(0, |s| s.k),
            cycles: prepared.session.cycles,
            elapsed_s,
            on_time: acc.on_time,
            misses: acc.deadline_misses(),
            skipped: acc.skipped,
            lost: acc.lost,
            unexplained: acc.unexplained(),
            longest_misses_in_a_row: acc.max_misses_in_a_row,
            longest_skipped_in_a_row: acc.max_skipped_in_a_row,
            latest_episode: acc.episodes.last().map(|e| (e.cause.name().to_owned(), e.first_k, e.cycles)),
            on_time_now: n.is_none_or(|s| s.misses_in_row == 0),
            steal_pct: self.steal_pct(),
            jitter_p99_ns: acc.jitter.value_at_quantile(0.99),
            latency_p99_ns: acc.latency.value_at_quantile(0.99),
            case: n.map_or(u32::from(scenario.case), |s| s.case),
            switches: watch.switches.clone(),
            live_clients: prepared.foxglove.as_ref().map(|f| f.clients()),
            cycles_per_s: options.lockstep.then(|| n.map_or(0.0, |s| s.k as f64 / elapsed_s.max(1e-3))),
        }
    }

    /// The largest steal of the loop's two cores so far, % of the time.
    fn steal_pct(&self) -> Option<f64> {
        let a = &self.recorder.analysis;
        match (a.seen.host_first, a.seen.host_last) {
            (Some(first), Some(last)) if last.t_ns > first.t_ns => {
                let span = (last.t_ns - first.t_ns) as f64;
                let most = (0..2).map(|c| last.steal_ns[c].saturating_sub(first.steal_ns[c])).max().unwrap_or(0);
                Some((most as f64 / span * 1e4).round() / 100.0)
            }
            _ => None,
        }
    }

    /// Whether the plant is gone: silent for `watch.silence` (or no first state within the
    /// plant's wait), or exited without its FINAL sample. Returns why, and its exit code.
    fn plant_gone(
        &mut self,
        prepared: &Prepared,
        peers: &mut Peers,
        watch: &mut Watch,
        ending: &Ending,
        events: &mut crate::events::Events,
    ) -> anyhow::Result<Option<(String, Option<i32>)>> {
        let newest = self.recorder.analysis.newest().map(|n| n.k);
        if newest != watch.last_progress.0 {
            watch.last_progress = (newest, Instant::now());
        } else if let Some(k) =
            newest.filter(|_| watch.last_progress.1.elapsed() > watch.silence && !ending.interrupted)
        {
            for m in self.drills.plant_gone(k) {
                self.recorder.drill(events, m)?;
            }
            let why = format!("plant gone at cycle {k}: no state sample for {} ms", watch.silence.as_millis());
            return Ok(Some((why, None)));
        } else if newest.is_none() && watch.last_progress.1.elapsed() > prepared.plant_wait {
            let why = format!("the plant sent no state within {} s of START", prepared.plant_wait.as_secs());
            return Ok(Some((why, None)));
        }
        let Some(p) = peers.plant.as_mut() else { return Ok(None) };
        let Ok(Some(status)) = p.child.try_wait() else { return Ok(None) };
        // A plant that exits without its FINAL sample (killed, crashed).
        let why = match status.code() {
            Some(code) => format!("the plant exited with code {code} before its final sample"),
            None => "the plant was killed before its final sample".to_owned(),
        };
        self.drain(prepared)?;
        for m in self.drills.plant_gone(self.recorder.analysis.newest().map_or(0, |n| n.k)) {
            self.recorder.drill(events, m)?;
        }
        Ok(Some((why, status.code())))
    }

    /// The end: the last samples, RELEASE, the peers collected, and the report.
    fn end(
        mut self,
        options: &RunOptions,
        prepared: &Prepared,
        mut peers: Peers,
        ending: Ending,
        events: &mut crate::events::Events,
    ) -> anyhow::Result<Value> {
        // The controller publishes its last telemetry before the plant's FINAL sample; give it a
        // moment, take everything, then release the peers, which keep their ports open until now.
        std::thread::sleep(Duration::from_millis(20));
        self.drain(prepared)?;
        let switches = [
            host::context_switches(peers.controller.pid()).map(|(_, involuntary)| involuntary),
            self.plant_pid.and_then(host::context_switches).map(|(_, involuntary)| involuntary),
        ];
        if ending.ended_by.is_some() {
            // The plant is gone or hung: the controller is stopped, not left waiting.
            prepared.command(command_kind::STOP)?;
        }
        let Live { mut recorder, run_header, sampler, tracer, observed_plant, .. } = self;
        for h in sampler.finish() {
            recorder.take(Item::Host(h))?;
        }
        let kernel = tracer.map(tightloop_kernel::Tracer::finish).unwrap_or_default();
        for k in kernel.samples {
            recorder.take(Item::Kernel(k))?;
        }
        // A plant's fault in its own words, over the contract: the only account of it from a
        // plant this supervisor did not launch (its outcome line says the same of one it
        // did). Read before RELEASE: a sample goes with its publisher when the plant exits.
        let mut fault = None;
        while let Ok(Some(note)) = prepared.ports.faults.receive() {
            if note.session_id == prepared.session.session_id && fault.is_none() {
                events.push("ERROR", "plant_fault", json!({"k": note.k, "fault": note.text()}));
                fault = Some(*note);
            }
        }
        prepared.command(command_kind::RELEASE)?;
        let final_k = recorder.analysis.seen.final_state.map(|s| s.k);
        events.push("INFO", "release", json!({"final_k": final_k, "ended_by": ending.ended_by}));
        let (controller_exit, controller_outcome) = peers.controller.finish(Duration::from_secs(5));
        let (standby_exit, standby_outcome) =
            peers.standby.as_mut().map_or((None, Value::Null), |s| s.finish(Duration::from_secs(5)));
        let (plant_code, mut plant_outcome) =
            peers.plant.as_mut().map_or((None, Value::Null), |p| p.finish(Duration::from_secs(5)));
        if let (Some(note), true) = (fault, plant_outcome["fault"].is_null()) {
            if !plant_outcome.is_object() {
                plant_outcome = json!({});
            }
            plant_outcome["fault"] = Value::String(note.text());
        }
        let plant_exit = ending.plant_exit.or(plant_code);
        let Recorder { mut recording, analysis, mut event_log, .. } = recorder;
        let analysed = analysis.finish()?;

        let processes = json!({
            "stale_nodes_cleaned": prepared.stale_nodes_cleaned,
            "controller": peers.controller.report,
            "plant": peers.plant.as_ref().map(|p| p.report.clone()).or(observed_plant.clone()).unwrap_or(Value::Null),
            "controller_outcome": controller_outcome,
            "plant_outcome": plant_outcome,
            "controller_exit": controller_exit,
            "plant_exit": plant_exit,
            // How each ended in words: a killed process has no exit code.
            "controller_ended": peers.controller.ended(),
            "plant_ended": peers.plant.as_mut().and_then(Launched::ended),
            "standby_ended": peers.standby.as_mut().and_then(Launched::ended),
            "standby": peers.standby.as_ref().map_or(Value::Null, |s| s.report.clone()),
            "standby_outcome": standby_outcome,
            "standby_exit": standby_exit,
        });
        let mut obtained = serde_json::Map::new();
        let plant_report = peers.plant.as_ref().map(|p| &p.report).or(observed_plant.as_ref()).unwrap_or(&Value::Null);
        for (role, r) in [("controller", &peers.controller.report), ("plant", plant_report)] {
            if !r.is_null() {
                obtained.insert(role.to_owned(), json!({"core": r["core"], "pinning": r["pinning"], "sched_fifo": r["sched_fifo"], "mlockall": r["mlockall"], "pm_qos": r["pm_qos"]}));
            }
        }
        // How the run ended, last in the recording.
        let end = json!({
            "interrupted": ending.interrupted,
            "stopped_by": ending.stopped_by,
            "ended_by": ending.ended_by,
            "processes": processes,
            "obtained": obtained,
            "switches": switches,
            "supervisor_peak_rss_bytes": host::peak_rss_bytes(),
            "kernel_reader_cpu_ns": kernel.reader_cpu_ns,
        });
        let report = report::assemble(&run_header, &end, &analysed)?;
        events.add_episodes(&analysed.acc);
        if let Some(b) = &prepared.beacon {
            events.push("INFO", "zenoh", json!({"key": b.name.key("*"), "dropped": b.dropped()}));
        }
        events.push(
            "INFO",
            "exit",
            json!({"verdict": report["verdict"], "reasons": report["verdict_reasons"],
                "controller_exit": controller_exit, "plant_exit": plant_exit}),
        );
        for e in events.take() {
            recording.event(&e)?;
            event_log.write(&e)?;
            if let Some(b) = &prepared.beacon {
                b.event(&e);
            }
        }
        event_log.finish()?;
        recording.finish(&end, contract::monotonic_ns())?;
        report::write_files(&options.out, &run_header, &analysed, &report)?;
        if let Some(b) = &prepared.beacon {
            b.report(&report);
        }
        Ok(report)
    }
}

/// The report of a run that ended before its loop started (interrupted, no plant, a refused
/// session): it says which phase the run reached and why it ended there.
fn early_report(
    options: &RunOptions,
    preset_name: &str,
    declared_law: Option<String>,
    phase: &str,
    reason: String,
    interrupted: bool,
    processes: Value,
) -> anyhow::Result<Value> {
    let s = &options.scenario;
    let own_law = options.controller.command().is_some();
    let report = json!({
        "scenario": s.name,
        // A law of the user's own names itself once it is up (null before; `controller_cmd`
        // says what was launched).
        "law": if own_law { json!(declared_law) } else { json!(s.controller.law) },
        "controller_cmd": options.controller.command(),
        "preset": if own_law { Value::Null } else { json!(s.controller.preset) },
        "preset_name": if own_law { Value::Null } else { json!(preset_name) },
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
