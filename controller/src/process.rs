//! The controller process around the laws: waits for each state sample, computes the law,
//! publishes the torque and its telemetry. The steady loop allocates nothing (the process's
//! global allocator counts: the binary's, or the Python package's). The IPC goes through the
//! contract crate's ports; the laws above this module know none of it.

use std::ffi::OsString;
use std::time::{Duration, Instant};

use clap::{Parser, ValueEnum};

use crate::{Controller, Law, Preset};
use tightloop::contract::pacing::Wait;
use tightloop::contract::ports::ControllerPorts;
use tightloop::contract::{
    self, command_kind, state_flags, torque_flags, Command, StateSample, Telemetry, TorqueSample,
};
use tightloop::process::{report_line, ProcessArgs};
use tightloop::realtime::CountingAllocator;
use tightloop::Vec2;

/// States the subscriber holds: a stall shorter than this many periods loses none.
const STATE_BUFFER: usize = 64;

/// How long before the next state is due a predictive wait stops sleeping and spins: the
/// timer's own wake-up latency on a VM with PM QoS held (doctor's `wake_up`, sleep pacing).
const PREDICT_MARGIN_NS: u64 = 50_000;
/// Past its due time by this much, a predictive wait stops spinning and sleeps in short
/// steps: the plant is stalled, and a spinner would take the CPU from everyone for it.
const PREDICT_SPIN_AFTER_DUE_NS: u64 = 200_000;
/// The step of that sleep.
const PREDICT_POLL_NS: u64 = 20_000;

#[derive(Parser)]
#[command(name = "tightloop-controller", about = "The NFTSMC/ANFTSMC controller as a tightloop process")]
struct Args {
    #[command(flatten)]
    process: ProcessArgs,
    #[arg(long, value_enum, default_value = "event")]
    wait: Wait,
    /// Exit when no state sample came for this long, s.
    #[arg(long, default_value_t = 30.0)]
    idle_timeout: f64,
    /// Who this controller is: `primary`, or the hot `standby` that shadows it on the same
    /// states (its torques are applied only after the plant takes it over). Drills act on
    /// the primary only.
    #[arg(long, value_enum, default_value = "primary")]
    role: RoleArg,
    /// Benchmark only: notify torque-ready every cycle, even with no listener (the old
    /// behaviour, for the round trip's before-and-after).
    #[arg(long, hide = true)]
    notify_always: bool,
}

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum RoleArg {
    Primary,
    Standby,
}

impl RoleArg {
    fn sender(self) -> u32 {
        match self {
            Self::Primary => contract::sender::PRIMARY,
            Self::Standby => contract::sender::STANDBY,
        }
    }

    fn lock(self) -> contract::lock::LockRole {
        match self {
            Self::Primary => contract::lock::LockRole::Controller,
            Self::Standby => contract::lock::LockRole::Standby,
        }
    }

    fn name(self) -> &'static str {
        self.lock().name()
    }
}

#[derive(serde::Serialize, Default)]
struct Outcome {
    answered: u64,
    /// States integrated but not answered, because a newer one was waiting.
    passed_over: u64,
    faults: u64,
    /// CPU time the process used, ns (/proc/self/schedstat, read at the end).
    cpu_ns: u64,
    /// Allocations after the 100th answered cycle (counting allocator), all of them.
    steady_allocations: u64,
    /// Of those, the ones made inside iceoryx2's publish and notify calls.
    steady_allocations_in_iceoryx2_send: u64,
    ended_by: String,
}

/// The process, over its command line (`args[0]` is the program's name): its exit status.
pub fn main<I, T>(args: I) -> u8
where
    I: IntoIterator<Item = T>,
    T: Into<OsString> + Clone,
{
    let args: Args = match tightloop::process::parse_command_line(args) {
        Ok(args) => args,
        Err(code) => return code,
    };
    let report = args.process.instance.set_up(args.role.name(), true);
    tightloop::contract::log::init();
    match run(&args, &report) {
        Ok(mut outcome) => {
            outcome.cpu_ns = own_cpu_ns();
            tracing::info!(event = "exit", answered = outcome.answered, faults = outcome.faults, ended_by = %outcome.ended_by);
            report_line(&outcome);
            0
        }
        Err(e) => {
            tracing::error!(event = "exit", error = %e, "tightloop-controller: {e}");
            1
        }
    }
}

/// This process's time on CPU so far (the first field of /proc/self/schedstat), ns.
fn own_cpu_ns() -> u64 {
    std::fs::read_to_string("/proc/self/schedstat")
        .ok()
        .and_then(|s| s.split_ascii_whitespace().next()?.parse().ok())
        .unwrap_or(0)
}

fn run(args: &Args, report: &tightloop::realtime::RealtimeReport) -> Result<Outcome, Box<dyn std::error::Error>> {
    let (scenario, robot) = args.process.load()?;
    let preset = Preset::load(&scenario.controller.preset, scenario.rate_hz)?;
    let mut controller = Controller::new(robot, scenario.clone(), Law::from_preset(scenario.controller.law, &preset));

    let sender = args.role.sender();
    let prefix = &args.process.instance.prefix;
    // One controller per role and prefix, before any port: a second primary would answer
    // every state twice.
    let _lock = contract::lock::PrefixLock::take(prefix, args.role.lock())?;
    // 64 periods of states: a controller stalled for less than that integrates every one. A
    // listener only where this process blocks on it; the plant notifies only where one is
    // (--notify-always also keeps the listener a spinning controller used to create).
    let listens = args.wait == Wait::Event || args.notify_always;
    let ports = ControllerPorts::open(args.role.name(), prefix, STATE_BUFFER, listens, args.notify_always)?;
    let ControllerPorts {
        states: state_sub,
        torques: torque_pub,
        telemetry: telemetry_pub,
        commands,
        state_ready,
        torque_ready,
        ..
    } = &ports;
    // Ready: the supervisor reads this line, then starts the plant's clock.
    report_line(report);
    tracing::info!(event = "start", role = args.role.name(), prefix = %prefix, core = ?report.core, pinning = %report.pinning,
        sched_fifo = %report.sched_fifo, mlockall = %report.mlockall, law = %scenario.controller.law, preset = %preset.name);

    let idle = Duration::from_secs_f64(args.idle_timeout);
    let limit = controller.torque_limit();
    let mut drills = Drills::default();
    let mut outcome = Outcome::default();
    let mut last_seen = Instant::now();
    let mut steady_base = None;
    let period_ns = scenario.period_ns();
    // When the next state is due (predictive wait): the last answered state's ideal start
    // plus a period; None before the plant's clock started.
    let mut due_ns: Option<u64> = None;
    loop {
        // Wait for a state sample; answer the newest one.
        let mut newest: Option<StateSample> = None;
        let mut polls = 0u32;
        // The longest gap between two polls of a spinning wait: time the CPU was taken from us.
        let mut wait_gap_ns = 0u64;
        let mut last_poll = contract::monotonic_ns();
        while newest.is_none() {
            while let Some(sample) = state_sub.receive()? {
                // A state passed over (this process woke late) is still integrated, in order,
                // so that the adaptive state has seen every sample the plant published, as in
                // lockstep, and a standby that shadows the primary stays bit-identical to it.
                // Only the newest is answered: an answer to an older one would come too late.
                if let Some(older) = newest.replace(*sample) {
                    if older.flags & (state_flags::FINAL | state_flags::TRIPPED) == 0 {
                        // A state the law cannot compute is a fault, answered or not.
                        if controller.step(older.k, Vec2::from(older.q), Vec2::from(older.dq)).is_err() {
                            outcome.faults += 1;
                        }
                        outcome.passed_over += 1;
                    }
                }
            }
            if newest.is_some() {
                break;
            }
            match args.wait {
                Wait::Spin => {
                    std::hint::spin_loop();
                    let now = contract::monotonic_ns();
                    wait_gap_ns = wait_gap_ns.max(now - last_poll);
                    last_poll = now;
                    polls += 1;
                }
                Wait::Event => {
                    if let Some(listener) = &state_ready {
                        contract::wait_event_until(listener, contract::monotonic_ns() + 50_000_000)?;
                    }
                    polls = 4096;
                }
                Wait::Predictive => {
                    let now = contract::monotonic_ns();
                    match due_ns {
                        Some(due) if now + PREDICT_MARGIN_NS < due => {
                            std::thread::sleep(Duration::from_nanos(due - PREDICT_MARGIN_NS - now));
                            last_poll = contract::monotonic_ns();
                            polls = 4096;
                        }
                        Some(due) if now < due + PREDICT_SPIN_AFTER_DUE_NS => {
                            std::hint::spin_loop();
                            wait_gap_ns = wait_gap_ns.max(now - last_poll);
                            last_poll = now;
                            polls += 1;
                        }
                        _ => {
                            std::thread::sleep(Duration::from_nanos(PREDICT_POLL_NS));
                            last_poll = contract::monotonic_ns();
                            polls += 64;
                        }
                    }
                }
            }
            if polls >= 4096 {
                polls = 0;
                if last_seen.elapsed() > idle {
                    outcome.ended_by = "idle timeout: no state sample".into();
                    return Ok(outcome);
                }
                // The supervisor releases the peers once it has recorded everything, also
                // when the plant is gone and no FINAL state will come.
                while let Some(cmd) = commands.receive()? {
                    if cmd.kind == command_kind::RELEASE {
                        outcome.ended_by = "stopped by the supervisor".into();
                        return Ok(outcome);
                    }
                    if sender == contract::sender::PRIMARY {
                        drills.take(&cmd);
                    }
                }
            }
        }
        let state = newest.expect("loop exits with a sample");
        let received_ns = contract::monotonic_ns();
        // `ideal_ns` is the ideal start of the cycle the plant woke for, `skipped_before`
        // cycles before k: the next state is due a period after k's.
        due_ns = (state.ideal_ns > 0)
            .then(|| state.ideal_ns.saturating_add((u64::from(state.skipped_before) + 1).saturating_mul(period_ns)));
        last_seen = Instant::now();
        if state.flags & (state_flags::FINAL | state_flags::TRIPPED) != 0 {
            // Counted before anything of the shut-down allocates.
            outcome.steady_allocations = steady_base.map_or(0, |base| CountingAllocator::count() - base);
            outcome.ended_by =
                if state.flags & state_flags::TRIPPED != 0 { "plant tripped" } else { "final state" }.into();
            // Keep the telemetry readable until the supervisor has it.
            contract::await_release(commands, Duration::from_secs(3));
            return Ok(outcome);
        }
        let started = contract::monotonic_ns();
        let result = controller.step(state.k, Vec2::from(state.q), Vec2::from(state.dq));
        let compute_ns = contract::monotonic_ns() - started;
        let (tau, flags, telemetry) = match result {
            Ok(step) => (step.tau, if step.clamped { torque_flags::CLAMPED } else { 0 }, Some(step)),
            Err(e) => {
                if outcome.faults == 0 {
                    tracing::error!(event = "fault", k = state.k, error = %e, "the law could not compute a torque");
                }
                outcome.faults += 1;
                (Vec2::zeros(), torque_flags::FAULT, None)
            }
        };
        // A drill the supervisor scheduled for this cycle: a late answer, or a bad torque.
        let tau = drills.apply(state.k, tau, limit);
        let sent_ns = contract::monotonic_ns();
        let before_sends = CountingAllocator::count();
        torque_pub
            .loan_uninit()?
            .write_payload(TorqueSample { k: state.k, sent_ns, tau: tau.into(), flags, sender })
            .send()?;
        torque_ready.notify()?;
        let zero = [0.0; 2];
        telemetry_pub.send_copy(Telemetry {
            k: state.k,
            state_ns: state.published_ns,
            received_ns,
            sent_ns,
            compute_ns,
            tau: tau.into(),
            q_a: telemetry.map_or(zero, |s| s.target.q.into()),
            dq_a: telemetry.map_or(zero, |s| s.target.dq.into()),
            s: telemetry.map_or(zero, |s| s.telemetry.s.into()),
            adaptive_bound: telemetry.map_or(zero, |s| s.telemetry.adaptive_bound.into()),
            kp_hat: telemetry.map_or(zero, |s| s.telemetry.kp_hat.into()),
            kd_hat: telemetry.map_or(zero, |s| s.telemetry.kd_hat.into()),
            wait_gap_ns,
            flags,
            sender,
        })?;
        if steady_base.is_some() {
            outcome.steady_allocations_in_iceoryx2_send += CountingAllocator::count() - before_sends;
        }
        // The next cycle's reference, while the plant applies this torque.
        controller.prepare(state.k + 1);
        outcome.answered += 1;
        if outcome.answered == 100 {
            steady_base = Some(CountingAllocator::count());
        }
    }
}

/// Drills the supervisor scheduled (command kinds DRILL_*): real behaviour of this process,
/// so that a user can rehearse how the plant and the supervisor meet a slow or a wrong answer.
#[derive(Default)]
struct Drills {
    /// (from k, until k (exclusive), delay µs).
    delays: Vec<(u64, u64, u32)>,
    nan_at: Vec<u64>,
    limit_at: Vec<u64>,
}

impl Drills {
    fn take(&mut self, cmd: &Command) {
        match cmd.kind {
            command_kind::DRILL_DELAY => self.delays.push((cmd.from_k, u64::MAX, cmd.case)),
            command_kind::DRILL_DELAY_END => {
                for d in self.delays.iter_mut().filter(|d| d.0 < cmd.from_k && d.1 == u64::MAX) {
                    d.1 = cmd.from_k;
                }
            }
            command_kind::DRILL_NAN_TORQUE => self.nan_at.push(cmd.from_k),
            command_kind::DRILL_LIMIT_TORQUE => self.limit_at.push(cmd.from_k),
            _ => {}
        }
    }

    fn apply(&mut self, k: u64, tau: Vec2, limit: Vec2) -> Vec2 {
        if let Some(&(_, _, us)) = self.delays.iter().find(|d| d.0 <= k && k < d.1) {
            // Spin, not sleep: the delay is what the drill says, not what the timer gives.
            let until = contract::monotonic_ns() + u64::from(us) * 1000;
            while contract::monotonic_ns() < until {
                std::hint::spin_loop();
            }
        }
        // At the drill's cycle, or the first answered after it (the controller answers the
        // newest state, so it may pass over one), once.
        if let Some(i) = self.nan_at.iter().position(|&at| at <= k) {
            self.nan_at.swap_remove(i);
            tracing::warn!(event = "drill", drill = "nan-torque", k);
            return Vec2::repeat(f64::NAN);
        }
        if let Some(i) = self.limit_at.iter().position(|&at| at <= k) {
            self.limit_at.swap_remove(i);
            tracing::warn!(event = "drill", drill = "limit-torque", k);
            return limit * 2.0;
        }
        tau
    }
}
