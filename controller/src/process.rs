//! The controller runtime around a law: waits for each state sample, computes the law,
//! publishes the torque and its telemetry; the session's rate, the wait, the roles (primary,
//! hot standby), drills, the clamp and the faults. The steady loop allocates nothing (the
//! process's global allocator counts: the binary's, or the Python package's). The IPC goes
//! through the contract crate's ports; the laws know none of it.
//!
//! A law of the user's own runs on it as the paper's do: a binary whose `main` is
//!
//! ```no_run
//! # use controller::law::{ControlLaw, LawInput, LawOutput};
//! # struct MyLaw;
//! # impl ControlLaw for MyLaw {
//! #     fn name(&self) -> &str { "mine" }
//! #     fn torque(&mut self, x: &LawInput) -> Result<LawOutput, String> { Ok(LawOutput::torque(x.model.g)) }
//! # }
//! use clap::Parser;
//! #[derive(Parser)]
//! struct Args {
//!     #[command(flatten)]
//!     controller: controller::ControllerArgs,
//! }
//! fn main() -> std::process::ExitCode {
//!     let args = Args::parse();
//!     controller::run(MyLaw, &args.controller).into()
//! }
//! ```

use std::ffi::OsString;
use std::time::{Duration, Instant};

use clap::{Parser, ValueEnum};

use crate::law::ControlLaw;
use crate::{Controller, Law, Preset};
use tightloop::contract::pacing::Wait;
use tightloop::contract::ports::ControllerPorts;
use tightloop::contract::{
    self, command_kind, state_flags, torque_flags, Command, StateSample, Telemetry, TorqueSample,
};
use tightloop::process::{report_line, ProcessArgs};
use tightloop::realtime::CountingAllocator;
use tightloop::{Robot, Scenario, Vec2};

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

/// The command line of every controller, the shipped one's and a law's of the user's own: what
/// the supervisor passes to a controller it launches (`--controller-cmd` appends it to the
/// command), and what one started on its own is given by hand.
#[derive(Debug, Clone, clap::Args)]
pub struct ControllerArgs {
    #[command(flatten)]
    pub process: ProcessArgs,
    #[arg(long, value_enum, default_value = "event")]
    pub wait: Wait,
    /// Exit when no state sample came for this long, s.
    #[arg(long, default_value_t = 30.0)]
    pub idle_timeout: f64,
    /// Who this controller is: `primary`, or the hot `standby` that shadows it on the same
    /// states (its torques are applied only after the plant takes it over). Drills act on
    /// the primary only.
    #[arg(long, value_enum, default_value = "primary")]
    pub role: Role,
    /// Benchmark only: notify torque-ready every cycle, even with no listener (the old
    /// behaviour, for the round trip's before-and-after).
    #[arg(long, hide = true)]
    pub notify_always: bool,
}

#[derive(Parser)]
#[command(name = "tightloop-controller", about = "The NFTSMC/ANFTSMC controller as a tightloop process")]
struct ShippedArgs {
    #[command(flatten)]
    controller: ControllerArgs,
}

impl ControllerArgs {
    /// A controller's whole command line (`argv[0]` the program's name), for a law's host
    /// that has no flags of its own (the C ABI, the Python package).
    pub fn try_parse_from<I, T>(argv: I) -> Result<Self, clap::Error>
    where
        I: IntoIterator<Item = T>,
        T: Into<OsString> + Clone,
    {
        ShippedArgs::try_parse_from(argv).map(|a| a.controller)
    }
}

/// A controller's role in the run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Role {
    Primary,
    Standby,
}

impl Role {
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

/// The first line a controller prints: what it obtained, and the law as it declared itself.
#[derive(serde::Serialize)]
struct Ready<'a> {
    #[serde(flatten)]
    obtained: &'a tightloop::realtime::RealtimeReport,
    law: &'a str,
}

#[derive(serde::Serialize, Default)]
struct Outcome {
    answered: u64,
    /// States integrated but not answered, because a newer one was waiting.
    passed_over: u64,
    faults: u64,
    /// CPU time the process used, ns (/proc/self/schedstat, read at the end).
    cpu_ns: u64,
    /// Allocations after the 100th answered cycle (counting allocator), all of them; None
    /// where the process's allocator does not count (a law's binary that did not install it).
    steady_allocations: Option<u64>,
    /// Of those, the ones made inside iceoryx2's publish and notify calls.
    steady_allocations_in_iceoryx2_send: u64,
    ended_by: String,
    /// The first fault: its cycle and the words of the law or the runtime.
    fault: Option<String>,
}

/// The shipped controller (`tightloop-controller`), over its command line (`args[0]` is the
/// program's name): the scenario's law with its preset. Its exit status.
pub fn main<I, T>(args: I) -> u8
where
    I: IntoIterator<Item = T>,
    T: Into<OsString> + Clone,
{
    let args: ShippedArgs = match tightloop::process::parse_command_line(args) {
        Ok(args) => args,
        Err(code) => return code,
    };
    run_with(&args.controller, |scenario| {
        let preset = Preset::load(&scenario.controller.preset, scenario.rate_hz)?;
        tracing::info!(event = "law", law = %scenario.controller.law, preset = %preset.name);
        Ok(Law::from_preset(scenario.controller.law, &preset))
    })
}

/// Runs `law` as a controller process: the set-up (pinning, SCHED_FIFO, mlockall, PM QoS),
/// the law told the run (it may refuse), then the loop until the run ends, and one JSON line
/// of outcome. The exit status: 0 when the run ended (faults of the law are the report's,
/// not the process's), 1 when it could not run.
pub fn run<L: ControlLaw>(law: L, args: &ControllerArgs) -> u8 {
    run_with(args, |_| Ok(law))
}

/// As [`run`], with the law made from the run's scenario.
pub fn run_with<L: ControlLaw>(
    args: &ControllerArgs,
    law: impl FnOnce(&Scenario) -> Result<L, Box<dyn std::error::Error>>,
) -> u8 {
    let report = args.process.instance.set_up(args.role.name(), true);
    tightloop::contract::log::init();
    match serve(args, &report, law) {
        Ok(mut outcome) => {
            outcome.cpu_ns = own_cpu_ns();
            tracing::info!(event = "exit", answered = outcome.answered, faults = outcome.faults, ended_by = %outcome.ended_by);
            report_line(&outcome);
            0
        }
        Err(e) => {
            let e = tightloop::contract::text::bounded(&e.to_string(), 4096);
            tracing::error!(event = "exit", error = %e, "controller: {e}");
            1
        }
    }
}

impl Outcome {
    /// Counts a fault; the first is kept in words, and logged (its words are allocated once).
    fn fault(&mut self, k: u64, e: &crate::ControlError) {
        if self.faults == 0 {
            let words = tightloop::contract::text::bounded(&tightloop::contract::text::printable(&e.to_string()), 1024);
            tracing::error!(event = "fault", k, error = %words, "the law could not compute a torque");
            self.fault = Some(format!("cycle {k}: {words}"));
        }
        self.faults += 1;
    }
}

/// This process's time on CPU so far (the first field of /proc/self/schedstat), ns.
fn own_cpu_ns() -> u64 {
    std::fs::read_to_string("/proc/self/schedstat")
        .ok()
        .and_then(|s| s.split_ascii_whitespace().next()?.parse().ok())
        .unwrap_or(0)
}

fn serve<L: ControlLaw>(
    args: &ControllerArgs,
    report: &tightloop::realtime::RealtimeReport,
    law: impl FnOnce(&Scenario) -> Result<L, Box<dyn std::error::Error>>,
) -> Result<Outcome, Box<dyn std::error::Error>> {
    let (scenario, robot): (Scenario, Robot) = args.process.load()?;
    let mut controller = Controller::new(robot, scenario.clone(), law(&scenario)?);
    // Before any port and the ready line: a law that refuses the run ends the process with
    // its words, which the supervisor quotes.
    let name = tightloop::contract::text::bounded(&tightloop::contract::text::printable(controller.law().name()), 64);
    controller.configure_law().map_err(|why| format!("the law `{name}` refused the run: {why}"))?;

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
    report_line(&Ready { obtained: report, law: &name });
    tracing::info!(event = "start", role = args.role.name(), prefix = %prefix, core = ?report.core, pinning = %report.pinning,
        sched_fifo = %report.sched_fifo, mlockall = %report.mlockall, law = %name);

    let idle = Duration::from_secs_f64(args.idle_timeout);
    let limit = controller.torque_limit();
    let mut drills = Drills::default();
    let mut outcome = Outcome::default();
    let mut last_seen = Instant::now();
    let mut steady_base = None;
    let counting = CountingAllocator::counting();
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
                        if let Err(e) = controller.step(older.k, Vec2::from(older.q), Vec2::from(older.dq)) {
                            outcome.fault(older.k, &e);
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
            outcome.steady_allocations =
                counting.then(|| steady_base.map_or(0, |base| CountingAllocator::count() - base));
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
                outcome.fault(state.k, &e);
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
