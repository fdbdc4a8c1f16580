//! The plant runtime: pacing by absolute deadlines, torque acceptance by cycle number, hold
//! and trip, safe stop and commands, around a [`Driver`]. A hardware driver implements
//! `Driver` and reuses all of this unchanged.

use std::time::Duration;

use iceoryx2::port::subscriber::Subscriber;

use tightloop::contract::{self, command_kind, state_flags, torque_flags, Command, Ipc, StateSample, TorqueSample};
use tightloop::Vec2;

/// What a plant is: read the joints, write the torques. The simulator and any hardware
/// driver implement it.
pub trait Driver {
    /// The joint state (q, q̇) now.
    fn read(&mut self) -> Result<(Vec2, Vec2), String>;
    /// Applies τ for the coming period. The simulator integrates the period here.
    fn write(&mut self, tau: Vec2) -> Result<(), String>;
    /// Zero torque, or a brake.
    fn safe_stop(&mut self);
    /// The total uncertainty F under the torque last written, where the driver knows it.
    fn uncertainty(&self) -> Option<Vec2> {
        None
    }
    /// Switches the disturbance case (simulation only). Returns whether it did.
    fn set_case(&mut self, _case: u32) -> bool {
        false
    }
    /// The case in force (simulation only).
    fn case(&self) -> u32 {
        0
    }
}

/// How the plant waits for the next cycle's absolute deadline.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pacing {
    /// clock_nanosleep(TIMER_ABSTIME) to the deadline.
    Sleep,
    /// Sleep to a margin before the deadline, then spin on the clock.
    Hybrid,
    /// Spin on the clock.
    Spin,
}

/// How the plant waits for a torque in lockstep mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Wait {
    Spin,
    Event,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// Paced by the wall clock, with deadlines.
    Realtime(Pacing),
    /// Simulation only: each torque is awaited before the plant steps; no wall clock.
    Lockstep(Wait),
}

fn sleep_until(deadline_ns: u64) {
    let ts = libc::timespec { tv_sec: (deadline_ns / 1_000_000_000) as _, tv_nsec: (deadline_ns % 1_000_000_000) as _ };
    // SAFETY: an absolute sleep on CLOCK_MONOTONIC with a valid timespec; EINTR just returns early.
    unsafe { libc::clock_nanosleep(libc::CLOCK_MONOTONIC, libc::TIMER_ABSTIME, &ts, std::ptr::null_mut()) };
}

/// The spin margin of hybrid pacing: long enough to absorb a timer's wake-up latency.
const HYBRID_MARGIN_NS: u64 = 80_000;

/// Spins on the clock until `deadline_ns`; returns the longest gap between two clock reads,
/// which is time the CPU was taken from the spinning plant (host steal, an interrupt, another
/// task on the core).
fn spin_until(deadline_ns: u64) -> u64 {
    let mut last = contract::monotonic_ns();
    let mut longest = 0;
    while last < deadline_ns {
        std::hint::spin_loop();
        let now = contract::monotonic_ns();
        longest = longest.max(now - last);
        last = now;
    }
    longest
}

/// One wake-up at an absolute deadline.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WakeUp {
    /// When the wait returned (CLOCK_MONOTONIC ns).
    pub at_ns: u64,
    /// The longest gap the spin part of the wait saw; 0 when it only slept.
    pub spin_gap_ns: u64,
}

/// Waits until `deadline_ns` (CLOCK_MONOTONIC).
pub fn wait_until(pacing: Pacing, deadline_ns: u64, period_ns: u64) -> WakeUp {
    let spin_gap_ns = match pacing {
        Pacing::Sleep => {
            sleep_until(deadline_ns);
            0
        }
        Pacing::Hybrid => {
            let margin = HYBRID_MARGIN_NS.min(period_ns / 2);
            if contract::monotonic_ns() + margin < deadline_ns {
                sleep_until(deadline_ns - margin);
            }
            spin_until(deadline_ns)
        }
        Pacing::Spin => spin_until(deadline_ns),
    };
    loop {
        let now = contract::monotonic_ns();
        if now >= deadline_ns {
            return WakeUp { at_ns: now, spin_gap_ns };
        }
        // clock_nanosleep can return early on a signal.
        sleep_until(deadline_ns);
    }
}

/// How long the plant keeps its ports open after the FINAL sample without a RELEASE.
const RELEASE_TIMEOUT: Duration = Duration::from_secs(3);

/// The settings of one plant run.
#[derive(Debug, Clone)]
pub struct RunConfig {
    pub prefix: String,
    pub mode: Mode,
    pub period_ns: u64,
    /// States published are k = 0 ..= cycles (the last flagged FINAL and not answered).
    pub cycles: u64,
    pub trip_after_misses: u32,
    pub torque_limit: Vec2,
    /// How long lockstep waits for a torque before it trips.
    pub lockstep_timeout: Duration,
    /// How long the plant waits for the supervisor's start command.
    pub start_timeout: Duration,
    /// The cycle after which the steady loop must not allocate (for the allocation count).
    pub steady_from: u64,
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
    pub fault: Option<String>,
    /// Allocations made after `steady_from` (counting allocator), if the binary counts them.
    pub steady_allocations: Option<u64>,
    /// Of those, the ones made inside iceoryx2's publish and notify calls.
    pub steady_allocations_in_iceoryx2_send: u64,
}

/// Runs the plant loop until the last cycle, a stop command, a trip or a fault.
pub fn run<D: Driver>(
    driver: &mut D,
    config: &RunConfig,
    allocations: Option<fn() -> u64>,
) -> Result<RunOutcome, Box<dyn core::error::Error>> {
    let node = contract::node("plant")?;
    let state_pub =
        contract::pubsub::<StateSample>(&node, &config.prefix, contract::topic::STATE)?.publisher_builder().create()?;
    let torque_service = contract::pubsub::<TorqueSample>(&node, &config.prefix, contract::topic::TORQUE)?;
    let torque_sub = torque_service.subscriber_builder().buffer_size(16).create()?;
    let command_sub = contract::pubsub::<Command>(&node, &config.prefix, contract::topic::COMMAND)?
        .subscriber_builder()
        .buffer_size(64)
        .create()?;
    let state_ready =
        contract::event(&node, &config.prefix, contract::topic::STATE_READY)?.notifier_builder().create()?;
    let torque_ready =
        contract::event(&node, &config.prefix, contract::topic::TORQUE_READY)?.listener_builder().create()?;

    // Wait for the supervisor's start: it knows when everyone is subscribed.
    let start_by = std::time::Instant::now() + config.start_timeout;
    let mut pending_cases: [(u64, u32); 16] = [(u64::MAX, 0); 16];
    'start: loop {
        while let Some(cmd) = command_sub.receive()? {
            match cmd.kind {
                command_kind::START => break 'start,
                command_kind::STOP => return Ok(RunOutcome { stopped_by_command: true, ..RunOutcome::default() }),
                command_kind::SET_CASE => queue_case(&mut pending_cases, &cmd),
                _ => {}
            }
        }
        if std::time::Instant::now() > start_by {
            return Err("no start command from the supervisor".into());
        }
        std::thread::sleep(Duration::from_millis(1));
    }

    let mut outcome = RunOutcome::default();
    let mut held = Vec2::zeros();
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
    let mut taken: Option<Taken> = None;
    loop {
        // Commands: stop, or a case switch from a given cycle.
        let mut stop = false;
        while let Some(cmd) = command_sub.receive()? {
            match cmd.kind {
                command_kind::STOP => stop = true,
                command_kind::SET_CASE => queue_case(&mut pending_cases, &cmd),
                _ => {}
            }
        }
        for slot in pending_cases.iter_mut() {
            if slot.0 <= k {
                driver.set_case(slot.1);
                *slot = (u64::MAX, 0);
            }
        }
        let (q, dq) = driver.read()?;
        let last = k >= config.cycles || stop || flags & (state_flags::TRIPPED | state_flags::FAULT) != 0;
        if last {
            flags |= state_flags::FINAL;
            outcome.stopped_by_command = stop;
        }
        let uncertainty = driver.uncertainty().unwrap_or(Vec2::repeat(f64::NAN));
        let sample = StateSample {
            k,
            published_ns: contract::monotonic_ns(),
            ideal_ns,
            start_ns: wake.at_ns,
            q: q.into(),
            dq: dq.into(),
            tau_applied: held.into(),
            uncertainty: uncertainty.into(),
            misses: outcome.misses,
            skipped: outcome.skipped,
            torque_sent_ns: taken.map_or(0, |t| t.sample.sent_ns),
            torque_taken_ns: taken.map_or(0, |t| t.at_ns),
            wait_gap_ns: wake.spin_gap_ns,
            misses_in_row,
            flags,
            case: driver.case(),
            skipped_before,
        };
        let before_send = allocations.map(|count| count());
        state_pub.send_copy(sample)?;
        state_ready.notify()?;
        if let (Some(_), Some(before), Some(count)) = (steady_base, before_send, allocations) {
            outcome.steady_allocations_in_iceoryx2_send += count() - before;
        }
        outcome.last_k = k;
        if last {
            contract::await_release(&command_sub, RELEASE_TIMEOUT);
            break;
        }
        if k == config.steady_from {
            steady_base = allocations.map(|count| count());
        }

        // Cycle k+1 starts: take the torque that answers k, if it is in time.
        taken = match config.mode {
            Mode::Realtime(_) if k == 0 => {
                let first = lockstep_answer(&torque_sub, &torque_ready, Wait::Event, 0, config.start_timeout)?;
                t0 = contract::monotonic_ns();
                ideal_ns = t0 + config.period_ns;
                wake = wait_until(Pacing::Sleep, ideal_ns, config.period_ns);
                first
            }
            Mode::Realtime(pacing) => {
                ideal_ns = t0 + (k + 1) * config.period_ns;
                let (woke, answer) = await_cycle(pacing, ideal_ns, config.period_ns, &torque_sub, &torque_ready, k)?;
                wake = woke;
                answer
            }
            Mode::Lockstep(wait) => lockstep_answer(&torque_sub, &torque_ready, wait, k, config.lockstep_timeout)?,
        };
        flags = 0;
        skipped_before = 0;
        match taken {
            Some(t) if valid(&t.sample, config.torque_limit) => {
                held = Vec2::from(t.sample.tau);
                misses_in_row = 0;
            }
            Some(_) => {
                outcome.rejected += 1;
                misses_in_row += 1;
                outcome.misses += 1;
                flags |= state_flags::REJECTED | state_flags::MISSED;
            }
            None => {
                // In lockstep a missing torque means the controller is gone: trip at once.
                misses_in_row =
                    if matches!(config.mode, Mode::Lockstep(_)) { config.trip_after_misses } else { misses_in_row + 1 };
                outcome.misses += 1;
                flags |= state_flags::MISSED;
            }
        }
        if misses_in_row >= config.trip_after_misses {
            driver.safe_stop();
            held = Vec2::zeros();
            outcome.tripped = true;
            flags |= state_flags::TRIPPED;
        } else if let Err(e) = driver.write(held) {
            driver.safe_stop();
            outcome.fault = Some(e);
            flags |= state_flags::FAULT;
        }
        k += 1;
        // Woke a whole period late or more: those cycles are skipped, not replayed; the
        // world moved on under the held torque. The next sample keeps the ideal start and the
        // wake-up of the cycle the plant woke for, so its lateness is reported in full.
        if let Mode::Realtime(_) = config.mode {
            while flags & (state_flags::TRIPPED | state_flags::FAULT) == 0
                && k < config.cycles
                && contract::monotonic_ns() >= t0 + (k + 1) * config.period_ns
            {
                if let Err(e) = driver.write(held) {
                    driver.safe_stop();
                    outcome.fault = Some(e);
                    flags |= state_flags::FAULT;
                }
                outcome.skipped += 1;
                skipped_before += 1;
                k += 1;
            }
        }
    }
    if let (Some(base), Some(count)) = (steady_base, allocations) {
        outcome.steady_allocations = Some(count() - base);
    }
    Ok(outcome)
}

/// A torque sample and when the plant took it.
#[derive(Debug, Clone, Copy)]
struct Taken {
    sample: TorqueSample,
    at_ns: u64,
}

fn queue_case(pending: &mut [(u64, u32); 16], cmd: &Command) {
    if let Some(slot) = pending.iter_mut().find(|s| s.0 == u64::MAX) {
        *slot = (cmd.from_k, cmd.case);
    }
}

fn valid(t: &TorqueSample, limit: Vec2) -> bool {
    t.flags & torque_flags::FAULT == 0 && (0..2).all(|i| t.tau[i].is_finite() && t.tau[i].abs() <= limit[i])
}

/// Drains the torque buffer; returns the sample answering k, if there is one, with the time
/// it was taken. Older answers arrived too late and are dropped.
fn take_answer(sub: &Subscriber<Ipc, TorqueSample, ()>, k: u64) -> Result<Option<Taken>, Box<dyn core::error::Error>> {
    let mut answer = None;
    while let Some(sample) = sub.receive()? {
        if sample.k == k {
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
    sub: &Subscriber<Ipc, TorqueSample, ()>,
    listener: &iceoryx2::port::listener::Listener<Ipc>,
    k: u64,
) -> Result<(WakeUp, Option<Taken>), Box<dyn core::error::Error>> {
    let early_ns = deadline_ns.saturating_sub(HYBRID_MARGIN_NS.min(period_ns / 2));
    let mut taken;
    loop {
        taken = take_answer(sub, k)?;
        let now = contract::monotonic_ns();
        if taken.is_some() || now >= early_ns {
            break;
        }
        match pacing {
            Pacing::Spin => std::hint::spin_loop(),
            Pacing::Sleep | Pacing::Hybrid => {
                contract::wait_event_until(listener, early_ns)?;
            }
        }
    }
    let wake = wait_until(pacing, deadline_ns, period_ns);
    if taken.is_none() {
        // It may have come in the last moments before the deadline.
        taken = take_answer(sub, k)?;
    }
    Ok((wake, taken))
}

fn lockstep_answer(
    sub: &Subscriber<Ipc, TorqueSample, ()>,
    listener: &iceoryx2::port::listener::Listener<Ipc>,
    wait: Wait,
    k: u64,
    timeout: Duration,
) -> Result<Option<Taken>, Box<dyn core::error::Error>> {
    let deadline = std::time::Instant::now() + timeout;
    loop {
        if let Some(answer) = take_answer(sub, k)? {
            return Ok(Some(answer));
        }
        if std::time::Instant::now() > deadline {
            return Ok(None);
        }
        match wait {
            Wait::Spin => std::hint::spin_loop(),
            Wait::Event => {
                contract::wait_event_until(listener, contract::monotonic_ns() + 10_000_000)?;
            }
        }
    }
}
