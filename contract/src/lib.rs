//! The IPC contract: what plant, controller and supervisor (or a hardware driver in their
//! place) exchange over iceoryx2 publish-subscribe services under one prefix per robot.
//!
//! Every payload is `#[repr(C)]`, fixed-size and `ZeroCopySend`, with a type name that
//! carries its layout version: a peer built against another layout is refused by iceoryx2
//! when it opens the service, instead of misreading bytes. Times are CLOCK_MONOTONIC
//! nanoseconds. docs/contract.md spells the fields out for drivers written in C or C++.

pub mod files;
pub mod lock;
pub mod log;
pub mod pacing;
pub mod ports;
pub mod realtime;
pub mod session;
pub mod signals;
pub mod text;

use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{event, publish_subscribe};

/// The iceoryx2 release this contract is built and tested with; peers must use the same.
pub const ICEORYX2_VERSION: &str = "0.10";

/// Services and the largest subscriber buffer they allow. The supervisor drains its buffers
/// every few milliseconds; 8192 samples are 0.8 s at 10 kHz.
pub const MAX_BUFFER: usize = 8192;

/// The topics under a prefix.
pub mod topic {
    pub const STATE: &str = "state";
    pub const TORQUE: &str = "torque";
    pub const TELEMETRY: &str = "telemetry";
    pub const COMMAND: &str = "command";
    /// The session, supervisor -> plant, before START.
    pub const SESSION: &str = "session";
    /// The plant's acceptance or refusal of the session.
    pub const SESSION_REPLY: &str = "session-reply";
    /// Why the plant faulted, in its driver's words, before its last state.
    pub const FAULT: &str = "fault";
    /// Event: the plant published a state sample.
    pub const STATE_READY: &str = "state-ready";
    /// Event: the controller published a torque sample.
    pub const TORQUE_READY: &str = "torque-ready";
}

/// Bits of [`StateSample::flags`].
pub mod state_flags {
    /// The torque answering the previous state did not arrive in time; the last good torque
    /// was held over the period that just ended.
    pub const MISSED: u32 = 1 << 0;
    /// The plant tripped (N misses in a row, or a fault): safe stop, zero torque, last sample.
    pub const TRIPPED: u32 = 1 << 1;
    /// The last sample of a run that ended normally or by command.
    pub const FINAL: u32 = 1 << 2;
    /// The torque received for the previous state was not finite or exceeded the limit and
    /// was rejected.
    pub const REJECTED: u32 = 1 << 3;
    /// The simulation met a singular configuration or left the workspace.
    pub const FAULT: u32 = 1 << 4;
    /// The standby controller is the active one: the plant took it over after the primary
    /// was silent for the session's `takeover_after_misses`, and from this state on accepts
    /// torques from [`sender::STANDBY`] only.
    pub const STANDBY_ACTIVE: u32 = 1 << 5;
    /// Set with FINAL on a run the plant ended early on its own side: a termination signal
    /// (SIGTERM, SIGINT), or the supervisor found gone. The run did not complete, but the
    /// plant kept the contract.
    pub const ENDED_BY_PLANT: u32 = 1 << 6;
}

/// Who sent a torque or telemetry sample ([`TorqueSample::sender`], [`Telemetry::sender`]).
pub mod sender {
    /// The controller a run starts with: the plant accepts its torques until a takeover.
    pub const PRIMARY: u32 = 1;
    /// The hot standby: it shadows the primary on the same states, and its torques are
    /// applied only after a takeover.
    pub const STANDBY: u32 = 2;
}

/// One state sample per cycle, plant -> controller and supervisor.
///
/// v2 carries what the supervisor needs to account for every cycle on the one clock: the
/// wake-up of the cycle the plant woke for (uncapped, so a 30 ms stall shows as 30 ms), the
/// cycles it skipped before this one, when the applied torque was sent and taken, and the
/// longest gap the plant's own spin wait saw (the CPU taken away from it). v3 adds the time
/// the driver's own callbacks took, so that a slow device or driver is named as such.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, serde::Serialize, serde::Deserialize)]
#[type_name("tightloop.StateSample.v3")]
pub struct StateSample {
    /// Cycle number k, from 0.
    pub k: u64,
    /// When the sample was published.
    pub published_ns: u64,
    /// The ideal start t0 + j T of the cycle j = k - `skipped_before` the plant woke for;
    /// 0 before the clock starts (k = 0) and in lockstep.
    pub ideal_ns: u64,
    /// When the plant actually woke for that cycle; 0 where `ideal_ns` is 0.
    pub start_ns: u64,
    /// Active joint angles q, rad.
    #[serde(with = "pair")]
    pub q: [f64; 2],
    /// Active joint rates q̇, rad/s.
    #[serde(with = "pair")]
    pub dq: [f64; 2],
    /// The torque held over [t_k-1, t_k], N m.
    #[serde(with = "pair")]
    pub tau_applied: [f64; 2],
    /// Total uncertainty F acting at t_k (simulation; NaN where unknown), N m.
    #[serde(with = "pair")]
    pub uncertainty: [f64; 2],
    /// Deadline misses so far.
    pub misses: u64,
    /// Cycles skipped so far because the plant woke a period or more late.
    pub skipped: u64,
    /// `sent_ns` of the torque taken at this wake-up (the answer to cycle j - 1); 0 if none.
    pub torque_sent_ns: u64,
    /// When the plant took that torque off its subscriber; 0 if none was taken.
    pub torque_taken_ns: u64,
    /// The longest gap between two clock reads in the plant's spin wait before this wake-up
    /// (0 when it slept the whole wait): time the CPU was taken from a running plant.
    pub wait_gap_ns: u64,
    /// Current run of consecutive misses.
    pub misses_in_row: u32,
    /// [`state_flags`] bits.
    pub flags: u32,
    /// The disturbance case in force.
    pub case: u32,
    /// Cycles skipped just before this one: states k - skipped_before .. k - 1 were never
    /// published.
    pub skipped_before: u32,
    /// The time the driver's callbacks (its `read` for this sample and its `write`s since
    /// the last one) took, ns: the user's own code on the plant's path. 0 in recordings made
    /// before it was kept.
    #[serde(default)]
    pub callback_ns: u64,
}

impl StateSample {
    /// The cycle the plant woke for when it published this sample.
    pub fn woke_for(&self) -> u64 {
        self.k.saturating_sub(u64::from(self.skipped_before))
    }
}

/// Bits of [`TorqueSample::flags`].
pub mod torque_flags {
    /// The law's torque exceeded the limit and was clamped.
    pub const CLAMPED: u32 = 1 << 0;
    /// The controller could not compute a torque (singular state, non-finite input);
    /// `tau` is zero and the plant should treat it as a fault.
    pub const FAULT: u32 = 1 << 1;
}

/// One torque sample per state sample and controller, controller -> plant. v2 names its
/// sender: with a hot standby, two controllers answer each state and the plant applies the
/// active one's answer only.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("tightloop.TorqueSample.v2")]
pub struct TorqueSample {
    /// The k of the state sample this torque answers.
    pub k: u64,
    /// When the controller published it.
    pub sent_ns: u64,
    /// Commanded torque, within the torque limit, N m.
    pub tau: [f64; 2],
    /// [`torque_flags`] bits.
    pub flags: u32,
    /// [`sender`]: which controller answered.
    pub sender: u32,
}

/// What the controller computed for one state sample, controller -> supervisor. v3 names
/// its sender, so that the supervisor can compare a standby's adaptive state with the
/// primary's.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, serde::Serialize, serde::Deserialize)]
#[type_name("tightloop.Telemetry.v3")]
pub struct Telemetry {
    pub k: u64,
    /// The state sample's `published_ns`.
    pub state_ns: u64,
    /// When the controller took the state sample.
    pub received_ns: u64,
    /// When it published the torque.
    pub sent_ns: u64,
    /// Time spent in the law (reference, model, law, clamp).
    pub compute_ns: u64,
    #[serde(with = "pair")]
    pub tau: [f64; 2],
    #[serde(with = "pair")]
    pub q_a: [f64; 2],
    #[serde(with = "pair")]
    pub dq_a: [f64; 2],
    /// Sliding variable s (eq. 9).
    #[serde(with = "pair")]
    pub s: [f64; 2],
    /// m̂0 (eq. 17); NFTSMC: its fixed m0.
    #[serde(with = "pair")]
    pub adaptive_bound: [f64; 2],
    #[serde(with = "pair")]
    pub kp_hat: [f64; 2],
    #[serde(with = "pair")]
    pub kd_hat: [f64; 2],
    /// The longest gap between two polls while the controller spun for this state (0 with
    /// event wait): time the CPU was taken from a running controller.
    pub wait_gap_ns: u64,
    /// [`torque_flags`] bits.
    pub flags: u32,
    /// [`sender`]: which controller computed it.
    pub sender: u32,
}

/// Command kinds.
pub mod command_kind {
    /// Stop the run: safe stop, last sample flagged FINAL.
    pub const STOP: u32 = 1;
    /// Switch the disturbance case from cycle `from_k` on.
    pub const SET_CASE: u32 = 2;
    /// Start cycling: every peer is connected. A plant waits for it before cycle 0.
    pub const START: u32 = 3;
    /// The supervisor has recorded the FINAL sample: peers may now close their ports. Until
    /// then they keep them open, since the samples of a publisher that is gone can no
    /// longer be read.
    pub const RELEASE: u32 = 4;
    /// Drill, for the controller (a plant ignores it): wait `case` µs before answering each
    /// state from cycle `from_k` on, until a `DRILL_DELAY_END`.
    pub const DRILL_DELAY: u32 = 5;
    /// Drill: answer normally again from cycle `from_k` on.
    pub const DRILL_DELAY_END: u32 = 6;
    /// Drill: answer cycle `from_k` with a NaN torque (unflagged: the plant must reject it).
    pub const DRILL_NAN_TORQUE: u32 = 7;
    /// Drill: answer cycle `from_k` with twice the torque limit (unflagged).
    pub const DRILL_LIMIT_TORQUE: u32 = 8;
}

/// Supervisor -> plant.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("tightloop.Command.v1")]
pub struct Command {
    pub kind: u32,
    pub case: u32,
    /// The first cycle the command applies to (0: at once).
    pub from_k: u64,
}

pub type Ipc = ipc::Service;

/// `<prefix>/<topic>`.
pub fn service_name(prefix: &str, topic: &str) -> Result<ServiceName, Box<dyn core::error::Error>> {
    Ok(format!("{prefix}/{topic}").as_str().try_into()?)
}

/// Checks that `prefix` makes a service name for every topic (iceoryx2's rules), for
/// `--prefix`: an error names the prefix and why, instead of iceoryx2's own words later.
pub fn parse_prefix(prefix: &str) -> Result<String, String> {
    if prefix.is_empty() {
        return Err("the prefix is empty".into());
    }
    for topic in [topic::SESSION_REPLY, topic::STATE_READY, topic::TORQUE_READY, topic::TELEMETRY] {
        service_name(prefix, topic)
            .map_err(|e| format!("`{prefix}` does not make an iceoryx2 service name (`{prefix}/{topic}`: {e})"))?;
    }
    Ok(prefix.to_owned())
}

/// A node for one process, named after its role; signal handling is left to the caller.
pub fn node(role: &str) -> Result<Node<Ipc>, Box<dyn core::error::Error>> {
    quiet_logs();
    Ok(NodeBuilder::new().name(&role.try_into()?).signal_handling_mode(SignalHandlingMode::Disabled).create::<Ipc>()?)
}

/// iceoryx2 warns that it runs on its default configuration, which is what we want.
pub fn quiet_logs() {
    set_log_level_from_env_or(LogLevel::Error);
}

/// Opens (or creates) a publish-subscribe service of the contract with the same QoS in
/// every process: safe overflow (publishers never block; the newest sample wins in a full
/// buffer, and gaps in k tell that it happened), no history.
pub(crate) fn pubsub<T: ZeroCopySend + core::fmt::Debug + 'static>(
    node: &Node<Ipc>,
    prefix: &str,
    topic: &str,
) -> Result<publish_subscribe::PortFactory<Ipc, T, ()>, Box<dyn core::error::Error>> {
    pubsub_buffered(node, prefix, topic, MAX_BUFFER)
}

/// Sends once or a few times per run (`fault`): a publisher reserves its subscribers'
/// whole buffers, and 2 KiB notes in buffers of 8192 would be 68 MB of shared memory.
pub const SMALL_BUFFER: usize = 4;

/// As [`pubsub`], with subscribers' buffers of at most `buffer` samples.
pub(crate) fn pubsub_buffered<T: ZeroCopySend + core::fmt::Debug + 'static>(
    node: &Node<Ipc>,
    prefix: &str,
    topic: &str,
    buffer: usize,
) -> Result<publish_subscribe::PortFactory<Ipc, T, ()>, Box<dyn core::error::Error>> {
    let name = service_name(prefix, topic)?;
    Ok(node
        .service_builder(&name)
        .publish_subscribe::<T>()
        .enable_safe_overflow(true)
        .history_size(0)
        .subscriber_max_buffer_size(buffer)
        .subscriber_max_borrowed_samples(4)
        .max_publishers(2)
        .max_subscribers(4)
        .max_nodes(6)
        .open_or_create()
        .map_err(|e| format!("service {name}: {e:?}"))?)
}

/// Opens (or creates) an event service of the contract.
pub(crate) fn event(
    node: &Node<Ipc>,
    prefix: &str,
    topic: &str,
) -> Result<event::PortFactory<Ipc>, Box<dyn core::error::Error>> {
    let name = service_name(prefix, topic)?;
    Ok(node
        .service_builder(&name)
        .event()
        .max_notifiers(4)
        .max_listeners(4)
        .max_nodes(6)
        .open_or_create()
        .map_err(|e| format!("service {name}: {e:?}"))?)
}

/// The notifier of an event that notifies only where a listener waits. A peer that spins
/// creates no listener, and a notification nobody reads is still a system call per cycle
/// on the critical path; `always` keeps the old behaviour (for the benchmark's comparison).
pub struct Wake {
    factory: event::PortFactory<Ipc>,
    notifier: iceoryx2::port::notifier::Notifier<Ipc>,
    always: bool,
}

impl Wake {
    pub(crate) fn new(
        node: &Node<Ipc>,
        prefix: &str,
        topic: &str,
        always: bool,
    ) -> Result<Self, Box<dyn core::error::Error>> {
        let factory = self::event(node, prefix, topic)?;
        let notifier = factory.notifier_builder().create().map_err(|e| format!("notifier {prefix}/{topic}: {e:?}"))?;
        Ok(Self { factory, notifier, always })
    }

    /// Notifies on every call, listener or not (the benchmark's old behaviour).
    pub fn notify_always(&mut self, always: bool) {
        self.always = always;
    }

    /// Notifies if a listener is connected (one shared-memory read); returns whether it did.
    pub fn notify(&self) -> Result<bool, Box<dyn core::error::Error>> {
        use iceoryx2::service::port_factory::PortFactory as _;
        if self.always || self.factory.dynamic_config().number_of_listeners() > 0 {
            self.notifier.notify().map_err(|e| format!("notify: {e:?}"))?;
            return Ok(true);
        }
        Ok(false)
    }
}

/// Removes what killed processes left behind (dead nodes and their ports). Returns how
/// many dead nodes were cleaned.
pub fn clean_stale_resources() -> usize {
    let mut cleaned = 0;
    let _ = Node::<Ipc>::list(Config::global_config(), |state| {
        if let NodeState::<Ipc>::Dead(view) = state {
            if view.try_remove_stale_resources().is_ok() {
                cleaned += 1;
            }
        }
        CallbackProgression::Continue
    });
    cleaned
}

/// After its FINAL sample a peer waits for the supervisor's RELEASE (or `timeout`, for a
/// supervisor that has gone) before it drops its ports. Returns whether RELEASE came.
pub fn await_release(
    commands: &iceoryx2::port::subscriber::Subscriber<Ipc, Command, ()>,
    timeout: core::time::Duration,
) -> bool {
    let until = std::time::Instant::now() + timeout;
    while std::time::Instant::now() < until {
        while let Ok(Some(cmd)) = commands.receive() {
            if cmd.kind == command_kind::RELEASE {
                return true;
            }
        }
        std::thread::sleep(core::time::Duration::from_millis(1));
    }
    false
}

/// Blocks until `listener` has an event or CLOCK_MONOTONIC reaches `until_ns`, then takes
/// the pending events. Returns whether an event came.
///
/// iceoryx2 0.10's own `timed_wait` times out through SO_RCVTIMEO, which the kernel rounds
/// to jiffies: a wait meant to end before a 1 ms deadline could end several ms late. This
/// polls the listener's descriptor with ppoll, a high-resolution timer, instead. A signal
/// (SIGSTOP/SIGCONT, a debugger) ends the wait early rather than failing it.
pub fn wait_event_until(listener: &ports::EventListener, until_ns: u64) -> Result<bool, Box<dyn core::error::Error>> {
    let now = monotonic_ns();
    if now >= until_ns {
        return Ok(false);
    }
    let rest = until_ns - now;
    let timeout = libc::timespec { tv_sec: (rest / 1_000_000_000) as _, tv_nsec: (rest % 1_000_000_000) as _ };
    // SAFETY: the descriptor belongs to the listener, which outlives this call.
    let fd = unsafe { listener.file_descriptor().native_handle() };
    let mut poll = libc::pollfd { fd, events: libc::POLLIN, revents: 0 };
    // SAFETY: one valid pollfd, a valid timeout, no signal mask change.
    let ready = unsafe { libc::ppoll(&mut poll, 1, &timeout, std::ptr::null()) };
    if ready > 0 {
        listener.try_wait(|_| {}).map_err(|e| format!("listener: {e:?}"))?;
        return Ok(true);
    }
    Ok(false)
}

/// One JSON line to the supervisor on stdout (a process's start-up report, its outcome). A
/// supervisor that has gone is not an error for the child, so a closed pipe is ignored.
pub fn report_line<T: serde::Serialize>(value: &T) {
    use std::io::Write;
    let line = serde_json::to_string(value).unwrap_or_default();
    let mut out = std::io::stdout().lock();
    let _ = writeln!(out, "{line}");
    let _ = out.flush();
}

/// CLOCK_MONOTONIC now, ns: one clock for all processes on the host.
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: clock_gettime writes into the timespec we own; CLOCK_MONOTONIC always exists.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn payloads_have_versioned_type_names_and_fixed_layouts() {
        // SAFETY: type_name only returns the attribute's string.
        unsafe {
            assert_eq!(StateSample::type_name(), "tightloop.StateSample.v3");
            assert_eq!(TorqueSample::type_name(), "tightloop.TorqueSample.v2");
            assert_eq!(Telemetry::type_name(), "tightloop.Telemetry.v3");
            assert_eq!(Command::type_name(), "tightloop.Command.v1");
        }
        // docs/contract.md documents these sizes for drivers in other languages.
        assert_eq!(std::mem::size_of::<StateSample>(), 160);
        assert_eq!(std::mem::size_of::<TorqueSample>(), 40);
        assert_eq!(std::mem::size_of::<Telemetry>(), 168);
        assert_eq!(std::mem::size_of::<Command>(), 16);
        // docs/contract.md gives these sizes and the offsets behind them.
        assert_eq!(std::mem::size_of::<session::Session>(), 368);
        assert_eq!(std::mem::offset_of!(TorqueSample, sender), 36);
        assert_eq!(std::mem::offset_of!(Telemetry, sender), 164);
        assert_eq!(std::mem::offset_of!(session::Session, takeover_after_misses), 360);
        assert_eq!(std::mem::size_of::<session::SessionReply>(), 240);
        assert_eq!(std::mem::offset_of!(StateSample, skipped_before), 148);
        assert_eq!(std::mem::offset_of!(StateSample, callback_ns), 152);
        assert_eq!(std::mem::offset_of!(Telemetry, wait_gap_ns), 152);
        assert_eq!(std::mem::offset_of!(session::Session, schedule), 104);
    }
}

/// A pair of f64 in JSON (the run's recording): a number where finite, else the string
/// "NaN", "inf" or "-inf", so that an unknown F (NaN) or a faulted state survives the trip
/// bit for bit in value.
mod pair {
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    #[derive(Serialize, Deserialize)]
    #[serde(untagged)]
    enum Value {
        Number(f64),
        Word(String),
    }

    fn to_value(v: f64) -> Value {
        if v.is_finite() {
            Value::Number(v)
        } else if v.is_nan() {
            Value::Word("NaN".into())
        } else if v > 0.0 {
            Value::Word("inf".into())
        } else {
            Value::Word("-inf".into())
        }
    }

    pub fn serialize<S: Serializer>(v: &[f64; 2], s: S) -> Result<S::Ok, S::Error> {
        [to_value(v[0]), to_value(v[1])].serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<[f64; 2], D::Error> {
        let [a, b] = <[Value; 2]>::deserialize(d)?;
        let f = |v: Value| match v {
            Value::Number(x) => Ok(x),
            Value::Word(w) => match w.as_str() {
                "NaN" => Ok(f64::NAN),
                "inf" => Ok(f64::INFINITY),
                "-inf" => Ok(f64::NEG_INFINITY),
                other => Err(serde::de::Error::custom(format!("`{other}` is not a number"))),
            },
        };
        Ok([f(a)?, f(b)?])
    }
}
