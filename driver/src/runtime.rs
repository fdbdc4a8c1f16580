//! The plant runtime: the session with the supervisor, pacing by absolute deadlines, torque
//! acceptance by cycle number, hold and trip, commands, and a safe stop on every way out,
//! around a [`Driver`]. A hardware driver reuses all of this unchanged.

use std::time::{Duration, Instant};

use tightloop_contract::lock::PrefixLock;
use tightloop_contract::pacing::{wait_until, Pacing, Wait, WakeUp, HYBRID_MARGIN_NS};
use tightloop_contract::ports::{EventListener, PlantPorts, Subscriber};
use tightloop_contract::session::{PlantFault, Session, SessionReply};
use tightloop_contract::signals;
use tightloop_contract::{self as contract, command_kind, state_flags, torque_flags, StateSample, TorqueSample};

use crate::{Driver, DriverError, JointState, Simulation};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// Paced by the wall clock, with deadlines.
    Realtime(Pacing),
    /// Simulation only: each torque is awaited before the plant steps; no wall clock.
    Lockstep(Wait),
}

/// How long the plant keeps its ports open after the FINAL sample without a RELEASE.
const RELEASE_TIMEOUT: Duration = Duration::from_secs(3);
/// How often (in cycles) the plant checks that the supervisor is still there.
const SUPERVISOR_CHECK_CYCLES: u64 = 64;

/// The settings of one plant run that do not come from the session.
#[derive(Debug, Clone)]
pub struct RunConfig {
    /// Counts the process's allocations, for the check that the steady loop makes none.
    pub allocations: Option<fn() -> u64>,
    pub prefix: String,
    pub mode: Mode,
    /// How lockstep waits for a torque before it trips.
    pub lockstep_timeout: Duration,
    /// How long the plant waits for the session and then for START.
    pub start_timeout: Duration,
    /// The cycle after which the steady loop must not allocate (for the allocation count).
    pub steady_from: u64,
    /// Broken on purpose (conformance's own test only): never trip.
    #[cfg(feature = "broken-on-purpose")]
    pub never_trip: bool,
    /// Opens the session subscriber this long after the command subscriber (the
    /// supervisor's re-offer is tested against it); zero: in the contract's order.
    #[cfg(feature = "broken-on-purpose")]
    pub session_late: Duration,
}

impl RunConfig {
    /// A run under `prefix` in `mode`, with the runtime's defaults.
    pub fn new(prefix: &str, mode: Mode) -> Self {
        Self {
            allocations: None,
            prefix: prefix.to_owned(),
            mode,
            lockstep_timeout: Duration::from_secs(2),
            start_timeout: Duration::from_secs(120),
            steady_from: 100,
            #[cfg(feature = "broken-on-purpose")]
            never_trip: false,
            #[cfg(feature = "broken-on-purpose")]
            session_late: Duration::ZERO,
        }
    }

    fn session_late(&self) -> Duration {
        #[cfg(feature = "broken-on-purpose")]
        return self.session_late;
        #[cfg(not(feature = "broken-on-purpose"))]
        Duration::ZERO
    }

    fn never_trip(&self) -> bool {
        #[cfg(feature = "broken-on-purpose")]
        return self.never_trip;
        #[cfg(not(feature = "broken-on-purpose"))]
        false
    }
}

/// How a run ended.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct RunOutcome {
    pub last_k: u64,
    pub misses: u64,
    pub skipped: u64,
    pub rejected: u64,
    pub tripped: bool,
    pub stopped_by_command: bool,
    /// SIGTERM or SIGINT.
    pub stopped_by_signal: bool,
    /// The supervisor's command publisher disappeared.
    pub supervisor_gone: bool,
    pub fault: Option<String>,
    /// Safe stops made (one on every way out).
    pub safe_stops: u32,
    /// Allocations made after `steady_from` (counting allocator), if the binary counts them.
    pub steady_allocations: Option<u64>,
    /// Of those, the ones made inside iceoryx2's publish and notify calls.
    pub steady_allocations_in_iceoryx2_send: u64,
    /// The first state from which the standby's torques were applied (a takeover).
    pub took_over_at: Option<u64>,
}

/// Why a run could not be done.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error("iceoryx2: {0}")]
    Ipc(String),
    /// Another plant runs under this prefix.
    #[error("{0}")]
    PrefixInUse(String),
    #[error("no session from the supervisor within {0:?}")]
    NoSession(Duration),
    #[error("the session was refused: {0}")]
    Refused(String),
    #[error("no start command from the supervisor within {0:?}")]
    NoStart(Duration),
    #[error(transparent)]
    Driver(#[from] DriverError),
}

impl From<Box<dyn core::error::Error>> for RunError {
    fn from(e: Box<dyn core::error::Error>) -> Self {
        RunError::Ipc(e.to_string())
    }
}

macro_rules! ipc {
    ($e:expr) => {
        $e.map_err(|e| RunError::Ipc(format!("{e:?}")))
    };
}

/// Asks a running plant to stop safely, as SIGTERM and SIGINT do.
pub fn request_stop() {
    signals::request();
}

/// SIGTERM and SIGINT then end the run with a safe stop and a FINAL sample.
pub(crate) fn handle_termination_signals() {
    signals::catch();
}

/// What the runtime drives: a driver, and for a simulated plant what only a simulation
/// knows. A hardware driver has no uncertainty to report and no case to switch. The driver's
/// type stays known, so that its calls in the loop are static.
trait Device {
    type Driver: Driver;
    fn driver(&mut self) -> &mut Self::Driver;
    fn uncertainty(&self) -> Option<[f64; 2]> {
        None
    }
    fn set_case(&mut self, _case: u32) -> bool {
        false
    }
    fn case(&self) -> u32 {
        0
    }
}

struct Hardware<'a, D: Driver>(&'a mut D);

impl<D: Driver> Device for Hardware<'_, D> {
    type Driver = D;
    fn driver(&mut self) -> &mut D {
        self.0
    }
}

struct Simulated<'a, S: Simulation>(&'a mut S);

impl<S: Simulation> Device for Simulated<'_, S> {
    type Driver = S;
    fn driver(&mut self) -> &mut S {
        self.0
    }
    fn uncertainty(&self) -> Option<[f64; 2]> {
        self.0.uncertainty()
    }
    fn set_case(&mut self, case: u32) -> bool {
        self.0.set_case(case)
    }
    fn case(&self) -> u32 {
        self.0.case()
    }
}

/// Holds the device and stops it safely exactly once: when asked, or when dropped (an early
/// return, an error, a panic unwinding through the runtime).
struct SafeStop<P: Device> {
    device: P,
    stops: u32,
}

impl<P: Device> SafeStop<P> {
    fn driver(&mut self) -> &mut P::Driver {
        self.device.driver()
    }

    fn stop(&mut self) {
        if self.stops == 0 {
            // Counted first: a safe_stop that panics is not called again while unwinding.
            self.stops = 1;
            self.device.driver().safe_stop();
        }
    }

    fn stopped(&self) -> bool {
        self.stops > 0
    }
}

impl<P: Device> Drop for SafeStop<P> {
    fn drop(&mut self) {
        self.stop();
    }
}

/// Runs a hardware plant: session, start, the loop until the last cycle, a stop, a trip or
/// a fault. The driver is stopped safely exactly once on every way out.
pub fn serve<D: Driver>(driver: &mut D, config: &RunConfig) -> Result<RunOutcome, RunError> {
    serve_device(Hardware(driver), config)
}

/// As [`serve`], for a simulated plant: its uncertainty and case go out with each state, and
/// the supervisor's case switches reach it.
pub fn serve_simulation<S: Simulation>(sim: &mut S, config: &RunConfig) -> Result<RunOutcome, RunError> {
    serve_device(Simulated(sim), config)
}

fn serve_device<P: Device>(device: P, config: &RunConfig) -> Result<RunOutcome, RunError> {
    let mut guard = SafeStop { device, stops: 0 };
    let result = run_guarded(&mut guard, config);
    // A stop request belongs to this run only.
    signals::clear();
    result
}

fn run_guarded<P: Device>(guard: &mut SafeStop<P>, config: &RunConfig) -> Result<RunOutcome, RunError> {
    let allocations = config.allocations;
    // A listener only where the plant blocks on torques: a spinning plant polls, and the
    // controller then notifies nobody.
    let blocks = matches!(config.mode, Mode::Realtime(Pacing::Sleep | Pacing::Hybrid) | Mode::Lockstep(Wait::Event));
    // One plant per prefix, before any port: a second one would take the first one's torques.
    let _lock = PrefixLock::take(&config.prefix, tightloop_contract::lock::LockRole::Plant)
        .map_err(|e| RunError::PrefixInUse(e.to_string()))?;
    let ports = PlantPorts::open_subscribing(&config.prefix, blocks, config.session_late())
        .map_err(|e| RunError::Ipc(e.to_string()))?;
    let PlantPorts {
        states: state_pub,
        torques: torque_sub,
        sessions: session_sub,
        replies: reply_pub,
        commands: command_sub,
        state_ready,
        ..
    } = &ports;
    let torque_ready = ports.torque_ready.as_ref();
    let first_wait = if blocks { Wait::Event } else { Wait::Spin };

    let mut outcome = RunOutcome::default();
    let mut released = false;

    // The session: what the run is. Refused sessions get their reason back.
    let by = Instant::now() + config.start_timeout;
    let session = loop {
        if let Some(s) = ipc!(session_sub.receive())? {
            break *s;
        }
        // A supervisor that ends before its session (interrupted, its plant missing) stops
        // the plant here too, and releases it.
        while let Some(cmd) = ipc!(command_sub.receive())? {
            match cmd.kind {
                command_kind::STOP => outcome.stopped_by_command = true,
                command_kind::RELEASE => released = true,
                _ => {}
            }
        }
        if outcome.stopped_by_command {
            if !released {
                contract::await_release(command_sub, RELEASE_TIMEOUT);
            }
            return Ok(finish(guard, outcome));
        }
        if signals::requested() {
            outcome.stopped_by_signal = true;
            return Ok(finish(guard, outcome));
        }
        if Instant::now() > by {
            return Err(RunError::NoSession(config.start_timeout));
        }
        std::thread::sleep(Duration::from_millis(1));
    };
    let accepted = session.check().map_err(DriverError::Refused).and_then(|()| {
        guard.driver().configure(&session)?;
        guard.driver().position()
    });
    match accepted {
        Ok(JointState { q, dq }) => {
            tracing::info!(
                event = "session",
                accepted = true,
                period_ns = session.period_ns,
                cycles = session.cycles,
                trip_after_misses = session.trip_after_misses
            );
            ipc!(reply_pub.send_copy(SessionReply::accept(session.session_id, q, dq)))?;
        }
        Err(e) => {
            let reason = match &e {
                DriverError::Refused(r) => r.clone(),
                other => other.to_string(),
            };
            tracing::warn!(event = "session", accepted = false, reason = %reason);
            ipc!(reply_pub.send_copy(SessionReply::refuse(session.session_id, &reason)))?;
            contract::await_release(command_sub, RELEASE_TIMEOUT);
            return Err(RunError::Refused(reason));
        }
    }
    let mut pending_cases = [(u64::MAX, 0u32); 32];
    for s in session.switches() {
        queue_case(&mut pending_cases, s.from_k, s.case);
    }
    if session.initial_case != 0 {
        guard.device.set_case(session.initial_case);
    }

    // START: every peer is connected.
    loop {
        let mut started = false;
        while let Some(cmd) = ipc!(command_sub.receive())? {
            match cmd.kind {
                command_kind::START => started = true,
                command_kind::STOP => {
                    outcome.stopped_by_command = true;
                    return Ok(finish(guard, outcome));
                }
                command_kind::SET_CASE => queue_case(&mut pending_cases, cmd.from_k, cmd.case),
                command_kind::RELEASE => released = true,
                _ => {}
            }
        }
        if started {
            break;
        }
        if signals::requested() {
            outcome.stopped_by_signal = true;
            return Ok(finish(guard, outcome));
        }
        if Instant::now() > by {
            return Err(RunError::NoStart(config.start_timeout));
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    guard.driver().activate()?;
    tracing::info!(event = "started");

    let period_ns = session.period_ns;
    let cycles = session.cycles;
    let limit = session.torque_limit;
    let mut held = [0.0; 2];
    let mut misses_in_row = 0u32;
    // The clock starts once the loop is closed: after the first torque has come back, so
    // that the peers' first-touch costs (page faults, connections) are not counted as misses.
    let mut t0 = 0u64;
    let mut steady_base = None;
    let mut k = 0u64;
    let mut flags = 0u32;
    // The wake-up that led to the state about to be published (all zero before the clock).
    let mut wake = WakeUp { at_ns: 0, spin_gap_ns: 0 };
    let mut ideal_ns = 0u64;
    let mut skipped_before = 0u32;
    // The driver's own time since the last state (its read and writes), sent with the next.
    let mut callback_ns = 0u64;
    let mut taken: Option<Taken> = None;
    let mut next_supervisor_check = 0u64;
    let mut arbiter = Arbiter::new(&session);
    loop {
        // Commands: stop, or a case switch from a given cycle; a signal; a supervisor gone.
        let mut stop = false;
        while let Some(cmd) = ipc!(command_sub.receive())? {
            match cmd.kind {
                command_kind::STOP => {
                    stop = true;
                    outcome.stopped_by_command = true;
                }
                command_kind::SET_CASE => queue_case(&mut pending_cases, cmd.from_k, cmd.case),
                command_kind::RELEASE => released = true,
                _ => {}
            }
        }
        if signals::requested() {
            stop = true;
            outcome.stopped_by_signal = true;
        }
        if k >= next_supervisor_check {
            next_supervisor_check = k + SUPERVISOR_CHECK_CYCLES;
            if !ports.supervisor_present() {
                stop = true;
                outcome.supervisor_gone = true;
            }
        }
        // Due case switches in the order of their cycles, so that the latest one holds.
        while let Some(slot) = pending_cases.iter_mut().filter(|s| s.0 <= k).min_by_key(|s| s.0) {
            tracing::info!(event = "case_switch", k, case = slot.1);
            guard.device.set_case(slot.1);
            *slot = (u64::MAX, 0);
        }
        // A device that faulted on its write is stopped: it is not read again, and the first
        // fault is the one reported.
        let read = if flags & state_flags::FAULT != 0 {
            Err(DriverError::Fault("stopped after a fault".into()))
        } else {
            timed(&mut callback_ns, || guard.driver().read())
        };
        let JointState { q, dq } = match read {
            Ok(state) => state,
            Err(e) => {
                // The last sample still goes out, flagged, so that the supervisor knows why.
                guard.stop();
                outcome.fault.get_or_insert(e.to_string());
                flags |= state_flags::FAULT;
                JointState { q: [f64::NAN; 2], dq: [f64::NAN; 2] }
            }
        };
        let last = k >= cycles || stop || flags & (state_flags::TRIPPED | state_flags::FAULT) != 0;
        // F under the last torque, taken before a safe stop clears it.
        let uncertainty = guard.device.uncertainty().unwrap_or([f64::NAN; 2]);
        if last {
            flags |= state_flags::FINAL;
            if outcome.stopped_by_signal || outcome.supervisor_gone {
                flags |= state_flags::ENDED_BY_PLANT;
            }
            if !guard.stopped() {
                if let Err(e) = guard.driver().deactivate() {
                    outcome.fault.get_or_insert(e.to_string());
                    flags |= state_flags::FAULT;
                }
                guard.stop();
            }
        }
        let sample = StateSample {
            k,
            published_ns: contract::monotonic_ns(),
            ideal_ns,
            start_ns: wake.at_ns,
            q,
            dq,
            tau_applied: held,
            uncertainty,
            misses: outcome.misses,
            skipped: outcome.skipped,
            torque_sent_ns: taken.map_or(0, |t| t.sample.sent_ns),
            torque_taken_ns: taken.map_or(0, |t| t.at_ns),
            wait_gap_ns: wake.spin_gap_ns,
            misses_in_row,
            flags,
            case: guard.device.case(),
            skipped_before,
            callback_ns: std::mem::take(&mut callback_ns),
        };
        if let (true, Some(fault)) = (last, &outcome.fault) {
            // The words before the flag, so that a supervisor that sees FAULT has them. A note
            // that cannot be sent must not keep the FINAL state from going out.
            let _ = ports.faults.send_copy(PlantFault::new(session.session_id, k, fault));
        }
        let before_send = allocations.map(|count| count());
        ipc!(state_pub.send_copy(sample))?;
        state_ready.notify()?;
        if let (Some(_), Some(before), Some(count)) = (steady_base, before_send, allocations) {
            outcome.steady_allocations_in_iceoryx2_send += count() - before;
        }
        outcome.last_k = k;
        if last {
            // Counted before the shut-down's own allocations (its log lines among them).
            if let (Some(base), Some(count)) = (steady_base, allocations) {
                outcome.steady_allocations = Some(count() - base);
            }
            tracing::info!(
                event = "final",
                k,
                tripped = outcome.tripped,
                stopped_by_command = outcome.stopped_by_command,
                stopped_by_signal = outcome.stopped_by_signal,
                supervisor_gone = outcome.supervisor_gone
            );
            if !outcome.supervisor_gone && !released {
                released = contract::await_release(command_sub, RELEASE_TIMEOUT);
            }
            tracing::info!(event = "release", released);
            break;
        }
        if k == config.steady_from {
            steady_base = allocations.map(|count| count());
        }

        // Cycle k+1 starts: take the torque that answers k, if it is in time.
        taken = match config.mode {
            Mode::Realtime(_) if k == 0 => {
                let first =
                    lockstep_answer(torque_sub, torque_ready, first_wait, 0, config.start_timeout, &mut arbiter)?;
                t0 = contract::monotonic_ns();
                ideal_ns = t0 + period_ns;
                wake = wait_until(Pacing::Sleep, ideal_ns, period_ns);
                first
            }
            Mode::Realtime(pacing) => {
                ideal_ns = t0 + (k + 1) * period_ns;
                let (woke, answer) =
                    await_cycle(pacing, ideal_ns, period_ns, torque_sub, torque_ready, k, &mut arbiter)?;
                wake = woke;
                answer
            }
            Mode::Lockstep(wait) => {
                lockstep_answer(torque_sub, torque_ready, wait, k, config.lockstep_timeout, &mut arbiter)?
            }
        };
        flags = 0;
        skipped_before = 0;
        match taken {
            Some(t) if valid(&t.sample, limit) => {
                held = t.sample.tau;
                misses_in_row = 0;
            }
            Some(_) => {
                outcome.rejected += 1;
                misses_in_row += 1;
                outcome.misses += 1;
                flags |= state_flags::REJECTED | state_flags::MISSED;
            }
            // A stop requested while waiting is a stop, not a miss.
            None if signals::requested() => {}
            None => {
                // In lockstep a missing torque means the controller is gone: trip at once.
                misses_in_row = if matches!(config.mode, Mode::Lockstep(_)) {
                    session.trip_after_misses
                } else {
                    misses_in_row + 1
                };
                outcome.misses += 1;
                flags |= state_flags::MISSED;
            }
        }
        // A missing answer and a rejected one both count towards the takeover (lockstep has
        // no deadline to miss, and refuses a standby).
        if flags & state_flags::MISSED != 0
            && matches!(config.mode, Mode::Realtime(_))
            && arbiter.after_miss(k, misses_in_row)
        {
            outcome.took_over_at = Some(k + 1);
            tracing::warn!(event = "takeover", k = k + 1, misses_in_row, "the standby controller takes over");
        }
        if arbiter.standby_active() {
            flags |= state_flags::STANDBY_ACTIVE;
        }
        if misses_in_row >= session.trip_after_misses && !config.never_trip() {
            tracing::error!(event = "trip", k, misses_in_row);
            guard.stop();
            held = [0.0; 2];
            outcome.tripped = true;
            flags |= state_flags::TRIPPED;
        } else if let Err(e) = timed(&mut callback_ns, || guard.driver().write(held)) {
            guard.stop();
            outcome.fault = Some(e.to_string());
            flags |= state_flags::FAULT;
        }
        k += 1;
        // Woke a whole period late or more: those cycles are skipped, not replayed; the
        // world moved on under the held torque. The next sample keeps the ideal start and the
        // wake-up of the cycle the plant woke for, so its lateness is reported in full.
        if let Mode::Realtime(_) = config.mode {
            while flags & (state_flags::TRIPPED | state_flags::FAULT) == 0
                && k < cycles
                && contract::monotonic_ns() >= t0 + (k + 1) * period_ns
            {
                if let Err(e) = timed(&mut callback_ns, || guard.driver().write(held)) {
                    guard.stop();
                    outcome.fault = Some(e.to_string());
                    flags |= state_flags::FAULT;
                }
                outcome.skipped += 1;
                skipped_before += 1;
                k += 1;
            }
        }
    }
    Ok(finish(guard, outcome))
}

/// Runs a driver callback, adding its time to `total`.
fn timed<T>(total: &mut u64, f: impl FnOnce() -> T) -> T {
    let before = contract::monotonic_ns();
    let out = f();
    *total += contract::monotonic_ns().saturating_sub(before);
    out
}

fn finish<P: Device>(guard: &mut SafeStop<P>, mut outcome: RunOutcome) -> RunOutcome {
    guard.stop();
    outcome.safe_stops = guard.stops;
    outcome
}

/// A torque sample and when the plant took it.
#[derive(Debug, Clone, Copy)]
struct Taken {
    sample: TorqueSample,
    at_ns: u64,
}

fn queue_case(pending: &mut [(u64, u32); 32], from_k: u64, case: u32) {
    if let Some(slot) = pending.iter_mut().find(|s| s.0 == u64::MAX) {
        *slot = (from_k, case);
    }
}

fn valid(t: &TorqueSample, limit: [f64; 2]) -> bool {
    t.flags & torque_flags::FAULT == 0 && (0..2).all(|i| t.tau[i].is_finite() && t.tau[i].abs() <= limit[i])
}

/// Which controller's torques the plant applies. With a hot standby in the session, both
/// controllers answer every state; the plant applies the primary's until the primary has
/// missed `takeover_after_misses` cycles in a row while the standby answers, then the
/// standby's for the rest of the run.
#[derive(Debug, Clone, Copy)]
struct Arbiter {
    active: u32,
    takeover_after_misses: u32,
    /// The newest k the standby answered (it is alive when it answered recently).
    standby_newest: Option<u64>,
}

impl Arbiter {
    fn new(session: &Session) -> Self {
        Self {
            active: contract::sender::PRIMARY,
            takeover_after_misses: session.takeover_after_misses,
            standby_newest: None,
        }
    }

    fn standby_active(&self) -> bool {
        self.active == contract::sender::STANDBY
    }

    /// After the answer to k was missed `misses_in_row` times in a row: take the standby
    /// over if the session has one, the primary is the active one, and the standby answered
    /// a cycle of this silence. Returns whether it took over.
    fn after_miss(&mut self, k: u64, misses_in_row: u32) -> bool {
        let standby_alive = self.standby_newest.is_some_and(|n| n + u64::from(misses_in_row) > k);
        if self.takeover_after_misses > 0
            && self.active == contract::sender::PRIMARY
            && misses_in_row >= self.takeover_after_misses
            && standby_alive
        {
            self.active = contract::sender::STANDBY;
            return true;
        }
        false
    }
}

/// Drains the torque buffer; returns the active controller's sample answering k, if there
/// is one, with the time it was taken. Older answers arrived too late and are dropped, and
/// the other controller's are only noted (the standby's newest k).
fn take_answer(sub: &Subscriber<TorqueSample>, k: u64, arbiter: &mut Arbiter) -> Result<Option<Taken>, RunError> {
    let mut answer = None;
    while let Some(sample) = ipc!(sub.receive())? {
        if sample.sender == contract::sender::STANDBY {
            arbiter.standby_newest = Some(arbiter.standby_newest.map_or(sample.k, |n| n.max(sample.k)));
        }
        if sample.k == k && sample.sender == arbiter.active {
            answer = Some(Taken { sample: *sample, at_ns: contract::monotonic_ns() });
        }
    }
    Ok(answer)
}

/// Waits for cycle k+1's start at `deadline_ns`, taking the torque that answers k as soon
/// as it arrives (so that its taken stamp is the real arrival, not the next wake-up): on the
/// torque event (sleep, hybrid) or by polling (spin) until shortly before the deadline, then
/// the pacing's own precise wait. The torque is applied at the deadline either way.
fn await_cycle(
    pacing: Pacing,
    deadline_ns: u64,
    period_ns: u64,
    sub: &Subscriber<TorqueSample>,
    listener: Option<&EventListener>,
    k: u64,
    arbiter: &mut Arbiter,
) -> Result<(WakeUp, Option<Taken>), RunError> {
    let early_ns = deadline_ns.saturating_sub(HYBRID_MARGIN_NS.min(period_ns / 2));
    let mut taken;
    loop {
        // A torque sent after the deadline is late even if the plant, stalled itself, takes it
        // only now.
        taken = take_answer(sub, k, arbiter)?.filter(|t| t.sample.sent_ns <= deadline_ns);
        let now = contract::monotonic_ns();
        if taken.is_some() || now >= early_ns {
            break;
        }
        match (pacing, listener) {
            (Pacing::Sleep | Pacing::Hybrid, Some(listener)) => {
                contract::wait_event_until(listener, early_ns)?;
            }
            _ => std::hint::spin_loop(),
        }
    }
    let wake = wait_until(pacing, deadline_ns, period_ns);
    if taken.is_none() {
        // It may have come in the last moments before the deadline. One sent after the
        // deadline (the plant itself woke late) is late, whatever the plant's wake-up.
        taken = take_answer(sub, k, arbiter)?.filter(|t| t.sample.sent_ns <= deadline_ns);
    }
    Ok((wake, taken))
}

fn lockstep_answer(
    sub: &Subscriber<TorqueSample>,
    listener: Option<&EventListener>,
    wait: Wait,
    k: u64,
    timeout: Duration,
    arbiter: &mut Arbiter,
) -> Result<Option<Taken>, RunError> {
    let deadline = Instant::now() + timeout;
    loop {
        if let Some(answer) = take_answer(sub, k, arbiter)? {
            return Ok(Some(answer));
        }
        if Instant::now() > deadline || signals::requested() {
            return Ok(None);
        }
        match (wait, listener) {
            (Wait::Event, Some(listener)) => {
                contract::wait_event_until(listener, contract::monotonic_ns() + 10_000_000)?;
            }
            _ => std::hint::spin_loop(),
        }
    }
}
