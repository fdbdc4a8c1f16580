//! Round trip state -> controller -> torque between two processes pinned to two cores, over
//! iceoryx2 (the real contract and the real `tightloop-controller`) and over what a user
//! would pick instead, plus two floors.
//!
//! The measuring side (core 0) plays the plant: it stamps a state sample, sends it, waits
//! for the torque answering that cycle and records the difference. The echo side (core 1)
//! is the real controller binary for the iceoryx2 contract rows, and this binary's `echo`
//! role for the rest: the same 152-byte state and 40-byte torque, the same
//! `Controller::step` in between for the socket rows, nothing in between for the floors.

use std::io::{BufRead, BufReader};
use std::net::UdpSocket;
use std::os::unix::net::UnixDatagram;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use controller::{Controller, Law, Preset};
use hdrhistogram::Histogram;
use serde::Serialize;
use tightloop::contract::ports::PlantPorts;
use tightloop::contract::{self, command_kind, state_flags, StateSample, TorqueSample};
use tightloop::{Robot, Scenario, Vec2};

/// Bytes of a state sample and a torque sample on the wire, as in the contract.
pub const STATE_BYTES: usize = std::mem::size_of::<StateSample>();
pub const TORQUE_BYTES: usize = std::mem::size_of::<TorqueSample>();

/// The transports, in the order of the table.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, clap::ValueEnum)]
pub enum Transport {
    /// The contract, real controller, both sides busy-poll.
    #[value(name = "iceoryx2-busy")]
    #[serde(rename = "iceoryx2-busy")]
    Iceoryx2Busy,
    /// The same, notifying the events every cycle in both directions although nobody
    /// listens (the behaviour before issue 13): the before of the before-and-after.
    #[value(name = "iceoryx2-busy-notify-always")]
    #[serde(rename = "iceoryx2-busy-notify-always")]
    Iceoryx2BusyNotifyAlways,
    /// The contract, real controller, both sides block on iceoryx2 events.
    #[value(name = "iceoryx2-event")]
    #[serde(rename = "iceoryx2-event")]
    Iceoryx2Event,
    /// Floor: two plain publish-subscribe services, busy-poll, no contract, no compute.
    #[value(name = "iceoryx2-bare")]
    #[serde(rename = "iceoryx2-bare")]
    Iceoryx2Bare,
    /// UDP over loopback, non-blocking sockets polled in a loop, controller step in the echo.
    #[value(name = "udp-loopback")]
    #[serde(rename = "udp-loopback")]
    UdpLoopback,
    /// UDP over loopback with blocking receives (what most drivers do).
    #[value(name = "udp-loopback-blocking")]
    #[serde(rename = "udp-loopback-blocking")]
    UdpLoopbackBlocking,
    /// Unix datagram socket, polled, controller step in the echo.
    #[value(name = "unix-socket")]
    #[serde(rename = "unix-socket")]
    UnixSocket,
    /// Unix datagram socket with blocking receives.
    #[value(name = "unix-socket-blocking")]
    #[serde(rename = "unix-socket-blocking")]
    UnixSocketBlocking,
    /// Floor: two threads of one process over lock-free slots, busy-poll, no compute.
    #[value(name = "in-process")]
    #[serde(rename = "in-process")]
    InProcess,
}

impl Transport {
    pub const ALL: [Transport; 9] = [
        Transport::Iceoryx2Busy,
        Transport::Iceoryx2BusyNotifyAlways,
        Transport::Iceoryx2Event,
        Transport::Iceoryx2Bare,
        Transport::UdpLoopback,
        Transport::UdpLoopbackBlocking,
        Transport::UnixSocket,
        Transport::UnixSocketBlocking,
        Transport::InProcess,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Transport::Iceoryx2Busy => "iceoryx2-busy",
            Transport::Iceoryx2BusyNotifyAlways => "iceoryx2-busy-notify-always",
            Transport::Iceoryx2Event => "iceoryx2-event",
            Transport::Iceoryx2Bare => "iceoryx2-bare",
            Transport::UdpLoopback => "udp-loopback",
            Transport::UdpLoopbackBlocking => "udp-loopback-blocking",
            Transport::UnixSocket => "unix-socket",
            Transport::UnixSocketBlocking => "unix-socket-blocking",
            Transport::InProcess => "in-process",
        }
    }

    /// Whether the echo runs the controller step between state and torque.
    pub fn computes(self) -> bool {
        !matches!(self, Transport::Iceoryx2Bare | Transport::InProcess)
    }

    /// Whether both sides busy-poll (else they block in the kernel).
    pub fn busy(self) -> bool {
        !matches!(self, Transport::Iceoryx2Event | Transport::UdpLoopbackBlocking | Transport::UnixSocketBlocking)
    }
}

/// One row of the round-trip table.
#[derive(Debug, Clone, Serialize)]
pub struct RoundTripRow {
    pub transport: Transport,
    /// The controller binary of a contract row where it is not this build's (`--baseline-
    /// controller`: the before of a before-and-after); absent for this build's.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub controller: Option<String>,
    /// The controller's own step time (its telemetry's compute_ns) on the contract rows.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub step: Option<Percentiles>,
    pub wait: &'static str,
    pub controller_step_in_echo: bool,
    pub count: u64,
    pub p50_ns: u64,
    pub p90_ns: u64,
    pub p99_ns: u64,
    pub p999_ns: u64,
    pub max_ns: u64,
    /// p50 over iceoryx2-busy's p50 (filled in once every row is measured).
    pub ratio_to_iceoryx2_busy: f64,
    #[serde(skip)]
    pub histogram: Option<Histogram<u64>>,
}

/// Settings of the round-trip measurement.
#[derive(Debug, Clone)]
pub struct RoundTripSettings {
    pub round_trips: u64,
    pub warmup: u64,
    /// Cores of the measuring side and of the echo.
    pub cores: (usize, usize),
    /// Folder for the scenario file the controller reads.
    pub work: PathBuf,
    /// This binary, for the echo role.
    pub bench_exe: PathBuf,
    pub controller_exe: PathBuf,
    /// Another controller binary whose contract rows are measured beside this build's, each
    /// right after it (one built from an earlier commit: a before-and-after in one run).
    pub baseline_controller: Option<PathBuf>,
    pub prefix: String,
    /// Where the socket rows' echo runs: on this host's loopback, or in another network
    /// namespace across a veth pair (`bench cross-host`).
    pub link: Link,
}

/// The path between the measuring side and a socket row's echo.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Link {
    Loopback,
    /// The echo runs in `netns`; this side binds `here`, and the echo answers from the
    /// namespace's end of the veth pair.
    Veth {
        netns: String,
        here: std::net::IpAddr,
    },
}

pub fn histogram() -> Histogram<u64> {
    Histogram::new_with_bounds(1, 10_000_000_000, 3).expect("static histogram bounds are valid")
}

/// A histogram's count and the percentiles every table shows.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Percentiles {
    pub count: u64,
    pub p50_ns: u64,
    pub p90_ns: u64,
    pub p99_ns: u64,
    pub p999_ns: u64,
    pub max_ns: u64,
}

impl Percentiles {
    pub fn of(h: &Histogram<u64>) -> Self {
        Self {
            count: h.len(),
            p50_ns: h.value_at_quantile(0.5),
            p90_ns: h.value_at_quantile(0.9),
            p99_ns: h.value_at_quantile(0.99),
            p999_ns: h.value_at_quantile(0.999),
            max_ns: h.max(),
        }
    }
}

pub(crate) fn row(transport: Transport, h: Histogram<u64>) -> RoundTripRow {
    let Percentiles { count, p50_ns, p90_ns, p99_ns, p999_ns, max_ns } = Percentiles::of(&h);
    RoundTripRow {
        transport,
        controller: None,
        step: None,
        wait: if transport.busy() { "busy-poll" } else { "blocking" },
        controller_step_in_echo: transport.computes(),
        count,
        p50_ns,
        p90_ns,
        p99_ns,
        p999_ns,
        max_ns,
        ratio_to_iceoryx2_busy: f64::NAN,
        histogram: Some(h),
    }
}

/// The states the measuring side sends: the reference of case 1, cycle by cycle, so that
/// the controller computes on realistic inputs.
pub struct StateSource {
    states: Vec<(Vec2, Vec2)>,
}

impl StateSource {
    pub fn new(scenario: &Scenario, robot: &Robot) -> anyhow::Result<Self> {
        let states = (0..scenario.cycles().min(10_000))
            .map(|k| scenario.joint_target(robot, k as f64 * scenario.period_s()).map(|t| (t.q, t.dq)))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self { states })
    }

    pub fn sample(&self, k: u64) -> StateSample {
        let (q, dq) = self.states[(k as usize) % self.states.len()];
        StateSample {
            k,
            published_ns: contract::monotonic_ns(),
            ideal_ns: 0,
            start_ns: 0,
            q: q.into(),
            dq: dq.into(),
            tau_applied: [0.0; 2],
            uncertainty: [f64::NAN; 2],
            misses: 0,
            skipped: 0,
            torque_sent_ns: 0,
            torque_taken_ns: 0,
            wait_gap_ns: 0,
            misses_in_row: 0,
            flags: 0,
            case: 1,
            skipped_before: 0,
            callback_ns: 0,
        }
    }
}

/// The case-1 scenario at 1 kHz that the echo's controller runs (the reference is indexed
/// by cycle; only the compute matters here).
pub fn bench_scenario() -> anyhow::Result<Scenario> {
    let mut s = Scenario::shipped("case1")?;
    s.schedule.clear();
    Ok(s)
}

/// Wire format of the socket rows: the contract's fields that the controller reads, at the
/// contract's offsets, in a buffer of the contract's size.
pub fn encode_state(s: &StateSample, buf: &mut [u8; STATE_BYTES]) {
    buf[0..8].copy_from_slice(&s.k.to_le_bytes());
    buf[8..16].copy_from_slice(&s.published_ns.to_le_bytes());
    for (i, v) in s.q.iter().chain(s.dq.iter()).enumerate() {
        buf[32 + 8 * i..40 + 8 * i].copy_from_slice(&v.to_le_bytes());
    }
}

pub(crate) fn read_u64(buf: &[u8], at: usize) -> u64 {
    let mut b = [0u8; 8];
    b.copy_from_slice(&buf[at..at + 8]);
    u64::from_le_bytes(b)
}

fn read_f64(buf: &[u8], at: usize) -> f64 {
    f64::from_bits(read_u64(buf, at))
}

/// (k, q, q̇) of an encoded state.
pub fn decode_state(buf: &[u8]) -> (u64, Vec2, Vec2) {
    (read_u64(buf, 0), Vec2::new(read_f64(buf, 32), read_f64(buf, 40)), Vec2::new(read_f64(buf, 48), read_f64(buf, 56)))
}

pub fn encode_torque(k: u64, tau: Vec2, buf: &mut [u8; TORQUE_BYTES]) {
    buf[0..8].copy_from_slice(&k.to_le_bytes());
    buf[8..16].copy_from_slice(&contract::monotonic_ns().to_le_bytes());
    buf[16..24].copy_from_slice(&tau[0].to_le_bytes());
    buf[24..32].copy_from_slice(&tau[1].to_le_bytes());
}

/// Measures every transport in `transports`, in order.
pub fn measure(settings: &RoundTripSettings, transports: &[Transport]) -> anyhow::Result<Vec<RoundTripRow>> {
    pin_current(settings.cores.0)?;
    let robot = Robot::default();
    let scenario = bench_scenario()?;
    let source = StateSource::new(&scenario, &robot)?;
    let scenario_file = settings.work.join("round-trip-scenario.toml");
    std::fs::create_dir_all(&settings.work)?;
    std::fs::write(&scenario_file, toml::to_string(&scenario)?)?;
    let mut rows = Vec::new();
    for &t in transports {
        let h = match t {
            Transport::Iceoryx2Busy | Transport::Iceoryx2BusyNotifyAlways | Transport::Iceoryx2Event => {
                for exe in std::iter::once(&settings.controller_exe).chain(&settings.baseline_controller) {
                    let (h, step) = contract_round_trip(settings, exe, &scenario_file, &source, t)?;
                    let mut r = row(t, h);
                    r.step = Some(Percentiles::of(&step));
                    r.controller = (exe != &settings.controller_exe).then(|| exe.display().to_string());
                    rows.push(r);
                }
                continue;
            }
            Transport::Iceoryx2Bare => bare_round_trip(settings)?,
            Transport::UdpLoopback | Transport::UdpLoopbackBlocking => udp_round_trip(settings, &source, t)?,
            Transport::UnixSocket | Transport::UnixSocketBlocking => unix_round_trip(settings, &source, t)?,
            Transport::InProcess => in_process_round_trip(settings)?,
        };
        rows.push(row(t, h));
    }
    let busy =
        rows.iter().find(|r| r.transport == Transport::Iceoryx2Busy && r.controller.is_none()).map(|r| r.p50_ns as f64);
    for r in &mut rows {
        r.ratio_to_iceoryx2_busy = busy.map_or(f64::NAN, |b| r.p50_ns as f64 / b);
    }
    Ok(rows)
}

/// A child process that prints one ready line on stdout before it serves.
pub(crate) struct Echo {
    child: Child,
    pub(crate) ready: String,
    finished: bool,
}

impl Drop for Echo {
    /// A row that failed leaves no echo behind (spinning on a pinned core, or waiting).
    fn drop(&mut self) {
        if !self.finished {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

impl Echo {
    pub(crate) fn spawn(mut cmd: Command) -> anyhow::Result<Self> {
        let mut child = cmd.stdout(Stdio::piped()).stderr(Stdio::inherit()).spawn().context("starting the echo")?;
        let stdout = child.stdout.take().context("echo stdout")?;
        let mut line = String::new();
        BufReader::new(stdout).read_line(&mut line)?;
        if line.is_empty() {
            let status = child.wait()?;
            bail!("the echo exited before it was ready ({status})");
        }
        Ok(Self { child, ready: line, finished: false })
    }

    pub(crate) fn finish(mut self, grace: Duration) -> anyhow::Result<()> {
        self.finished = true;
        match tightloop::process::stop_child(&mut self.child, grace) {
            Some(0) => Ok(()),
            Some(code) => bail!("the echo failed with exit code {code}"),
            None => bail!("the echo did not stop within {grace:?} and was killed, or died by a signal"),
        }
    }
}

pub fn pin_current(core: usize) -> anyhow::Result<()> {
    tightloop::realtime::pin_current_thread(core).map_err(|e| anyhow::anyhow!("pinning to core {core}: {e}"))
}

/// Runs `once(k)` (one timed round trip) warm-up + N times on the measuring core.
pub(crate) fn timed(
    settings: &RoundTripSettings,
    once: impl FnMut(u64) -> anyhow::Result<()>,
) -> anyhow::Result<Histogram<u64>> {
    timed_then(settings, once, |_| Ok(()))
}

/// As [`timed`], with `after(k)` run after each round trip, off its clock.
pub(crate) fn timed_then(
    settings: &RoundTripSettings,
    mut once: impl FnMut(u64) -> anyhow::Result<()>,
    mut after: impl FnMut(u64) -> anyhow::Result<()>,
) -> anyhow::Result<Histogram<u64>> {
    let mut h = histogram();
    for k in 0..settings.warmup + settings.round_trips {
        let t0 = contract::monotonic_ns();
        once(k)?;
        let dt = contract::monotonic_ns() - t0;
        if k >= settings.warmup {
            h.record(dt.max(1))?;
        }
        after(k)?;
    }
    Ok(h)
}

/// How long a round trip may take before the measurement gives up on the echo.
pub(crate) const STALL: Duration = Duration::from_secs(5);

/// The contract's round trip with the controller `exe`, and that controller's step times.
fn contract_round_trip(
    settings: &RoundTripSettings,
    exe: &Path,
    scenario_file: &Path,
    source: &StateSource,
    t: Transport,
) -> anyhow::Result<(Histogram<u64>, Histogram<u64>)> {
    let prefix = format!("{}-{}", settings.prefix, t.name());
    let err = |e: Box<dyn std::error::Error>| anyhow::anyhow!("{e}");
    // As the plant runtime: notify only where a listener waits, listen only when blocking
    // (the notify-always row does both every cycle, as before).
    let always = t == Transport::Iceoryx2BusyNotifyAlways;
    let mut ports = PlantPorts::open(&prefix, !t.busy() || always)?;
    ports.state_ready.notify_always(always);
    let PlantPorts { states: state_pub, torques: torque_sub, torque_ready, state_ready, .. } = &ports;
    let commands = contract::ports::command_publisher(&ports.node, &prefix)?;
    let telemetry = contract::ports::telemetry_subscriber(&ports.node, &prefix)?;
    let mut step = histogram();

    let mut cmd = Command::new(exe);
    cmd.arg("--scenario").arg(scenario_file).args(["--prefix", &prefix, "--core", &settings.cores.1.to_string()]);
    cmd.args(["--wait", if t.busy() { "spin" } else { "event" }]);
    if always {
        cmd.arg("--notify-always");
    }
    let echo = Echo::spawn(cmd)?;
    // The controller's ready line is its real-time report.
    let obtained: serde_json::Value = serde_json::from_str(&echo.ready).unwrap_or_default();
    anyhow::ensure!(obtained["pinning"] == "ok", "{}: the controller did not pin: {}", t.name(), echo.ready.trim());
    let busy = t.busy();
    let h = timed_then(
        settings,
        |k| {
            state_pub.send_copy(source.sample(k))?;
            state_ready.notify().map_err(err)?;
            let since = Instant::now();
            loop {
                while let Some(torque) = torque_sub.receive()? {
                    if torque.k == k {
                        return Ok(());
                    }
                }
                match (&torque_ready, busy) {
                    (Some(listener), false) => {
                        listener.timed_wait(|_| {}, Duration::from_millis(100))?;
                    }
                    _ => std::hint::spin_loop(),
                }
                if since.elapsed() > STALL {
                    bail!("{}: no torque for cycle {k} within {STALL:?}", t.name());
                }
            }
        },
        // The telemetry of each round trip, off its clock: the controller's own step time.
        |_| {
            while let Some(t) = telemetry.receive()? {
                if t.k >= settings.warmup {
                    step.record(t.compute_ns.max(1))?;
                }
            }
            Ok(())
        },
    )?;
    let mut last = source.sample(settings.warmup + settings.round_trips);
    last.flags = state_flags::FINAL;
    state_pub.send_copy(last)?;
    state_ready.notify().map_err(err)?;
    std::thread::sleep(Duration::from_millis(20));
    commands.send_copy(contract::Command { kind: command_kind::RELEASE, case: 0, from_k: 0 })?;
    echo.finish(Duration::from_secs(5))?;
    Ok((h, step))
}

type BarePing = [u64; STATE_BYTES / 8];
type BarePong = [u64; TORQUE_BYTES / 8];
fn bare_round_trip(settings: &RoundTripSettings) -> anyhow::Result<Histogram<u64>> {
    let prefix = format!("{}-bare", settings.prefix);
    let node = contract::node("bench-ping").map_err(|e| anyhow::anyhow!("{e}"))?;
    let (publisher, subscriber) = contract::ports::bare::fixed::<BarePing, BarePong>(
        &node,
        &format!("{prefix}/ping"),
        &format!("{prefix}/pong"),
    )?;
    let echo = spawn_echo(settings, Transport::Iceoryx2Bare, &prefix)?;
    // The echo's subscriber exists once it printed ready; iceoryx2 connects new ports on
    // the next send or receive.
    let h = timed(settings, |k| {
        let mut payload = [0u64; STATE_BYTES / 8];
        payload[0] = k;
        publisher.send_copy(payload)?;
        let since = Instant::now();
        loop {
            if let Some(sample) = subscriber.receive()? {
                if sample[0] == k {
                    return Ok(());
                }
            }
            std::hint::spin_loop();
            if since.elapsed() > STALL {
                bail!("iceoryx2-bare: no pong for {k}");
            }
        }
    })?;
    publisher.send_copy([u64::MAX; STATE_BYTES / 8])?;
    echo.finish(Duration::from_secs(5))?;
    Ok(h)
}

fn spawn_echo(settings: &RoundTripSettings, t: Transport, address: &str) -> anyhow::Result<Echo> {
    let mut cmd = echo_command(settings);
    cmd.args(["echo", "--transport", t.name(), "--address", address, "--core", &settings.cores.1.to_string()]);
    Echo::spawn(cmd)
}

/// This binary, as the echo: in the other namespace when the link is a veth pair.
pub(crate) fn echo_command(settings: &RoundTripSettings) -> Command {
    match &settings.link {
        Link::Loopback => Command::new(&settings.bench_exe),
        Link::Veth { netns, .. } => {
            let mut cmd = Command::new("ip");
            cmd.args(["netns", "exec", netns]).arg(&settings.bench_exe);
            cmd
        }
    }
}

/// The end of a socket run: a state with k = u64::MAX.
pub(crate) const STOP_K: u64 = u64::MAX;

fn udp_round_trip(settings: &RoundTripSettings, source: &StateSource, t: Transport) -> anyhow::Result<Histogram<u64>> {
    let here = match &settings.link {
        Link::Loopback => std::net::IpAddr::from([127, 0, 0, 1]),
        Link::Veth { here, .. } => *here,
    };
    let socket = UdpSocket::bind((here, 0))?;
    let echo = spawn_echo(settings, t, &socket.local_addr()?.to_string())?;
    let peer: std::net::SocketAddr = echo.ready.trim().parse().context("the echo's UDP address")?;
    socket.connect(peer)?;
    socket.set_nonblocking(t.busy())?;
    socket.set_read_timeout(Some(STALL))?;
    socket_loop(settings, source, t, echo, |b| socket.send(b), |b| socket.recv(b))
}

fn unix_round_trip(settings: &RoundTripSettings, source: &StateSource, t: Transport) -> anyhow::Result<Histogram<u64>> {
    let dir = settings.work.join(format!("uds-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir)?;
    let mine = dir.join("plant.sock");
    let socket = UnixDatagram::bind(&mine)?;
    let echo = spawn_echo(settings, t, &dir.display().to_string())?;
    socket.connect(echo.ready.trim())?;
    socket.set_nonblocking(t.busy())?;
    socket.set_read_timeout(Some(STALL))?;
    let h = socket_loop(settings, source, t, echo, |b| socket.send(b), |b| socket.recv(b))?;
    let _ = std::fs::remove_dir_all(&dir);
    Ok(h)
}

/// Send a state, receive until the torque of that cycle arrives (spinning on WouldBlock in
/// the busy-poll variants); then stop the echo.
fn socket_loop(
    settings: &RoundTripSettings,
    source: &StateSource,
    t: Transport,
    echo: Echo,
    send: impl Fn(&[u8]) -> std::io::Result<usize>,
    recv: impl Fn(&mut [u8]) -> std::io::Result<usize>,
) -> anyhow::Result<Histogram<u64>> {
    let mut out = [0u8; STATE_BYTES];
    let mut back = [0u8; TORQUE_BYTES];
    let h = timed(settings, |k| {
        encode_state(&source.sample(k), &mut out);
        send(&out)?;
        let since = Instant::now();
        loop {
            match recv(&mut back) {
                Ok(n) if n == TORQUE_BYTES && read_u64(&back, 0) == k => return Ok(()),
                Ok(_) => {}
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => std::hint::spin_loop(),
                Err(e) => bail!("{}: {e}", t.name()),
            }
            if since.elapsed() > STALL {
                bail!("{}: no torque for cycle {k}", t.name());
            }
        }
    })?;
    let mut stop = [0u8; STATE_BYTES];
    stop[0..8].copy_from_slice(&STOP_K.to_le_bytes());
    send(&stop)?;
    echo.finish(Duration::from_secs(5))?;
    Ok(h)
}

/// One slot of the in-process floor: a sequence number published after the payload.
struct Slot {
    seq: AtomicU64,
    payload: [AtomicU64; STATE_BYTES / 8],
}

impl Slot {
    fn new() -> Self {
        Self { seq: AtomicU64::new(u64::MAX), payload: std::array::from_fn(|_| AtomicU64::new(0)) }
    }

    fn publish(&self, k: u64, words: usize) {
        for w in &self.payload[..words] {
            w.store(k, Ordering::Relaxed);
        }
        self.seq.store(k, Ordering::Release);
    }

    /// Spins until the slot holds k; reads the payload.
    fn await_k(&self, k: u64, words: usize) -> u64 {
        while self.seq.load(Ordering::Acquire) != k {
            std::hint::spin_loop();
        }
        self.payload[..words].iter().map(|w| w.load(Ordering::Relaxed)).fold(0, u64::wrapping_add)
    }
}

fn in_process_round_trip(settings: &RoundTripSettings) -> anyhow::Result<Histogram<u64>> {
    let state = Slot::new();
    let torque = Slot::new();
    // 0: starting, 1: pinned and serving, 2: could not pin (it would measure timeslicing).
    let echo_status = std::sync::atomic::AtomicU8::new(0);
    let total = settings.warmup + settings.round_trips;
    std::thread::scope(|scope| {
        let echo = scope.spawn(|| {
            if pin_current(settings.cores.1).is_err() {
                echo_status.store(2, Ordering::Release);
                return;
            }
            echo_status.store(1, Ordering::Release);
            for k in 0..total {
                std::hint::black_box(state.await_k(k, STATE_BYTES / 8));
                torque.publish(k, TORQUE_BYTES / 8);
            }
        });
        while echo_status.load(Ordering::Acquire) == 0 {
            std::hint::spin_loop();
        }
        if echo_status.load(Ordering::Acquire) == 2 {
            let _ = echo.join();
            bail!("in-process: the echo thread cannot pin to core {}", settings.cores.1);
        }
        let measured = timed(settings, |k| {
            state.publish(k, STATE_BYTES / 8);
            std::hint::black_box(torque.await_k(k, TORQUE_BYTES / 8));
            Ok(())
        });
        echo.join().map_err(|_| anyhow::anyhow!("the in-process echo thread panicked"))?;
        measured
    })
}

/// Answers states on a connected datagram socket until the stop state: decode, the
/// controller step, encode, send.
fn serve_datagrams(
    controller: &mut Controller,
    recv: impl Fn(&mut [u8]) -> std::io::Result<usize>,
    send: impl Fn(&[u8]) -> std::io::Result<usize>,
) -> anyhow::Result<()> {
    let mut inbuf = [0u8; STATE_BYTES];
    let mut out = [0u8; TORQUE_BYTES];
    loop {
        match recv(&mut inbuf) {
            Ok(_) => {
                let (k, q, dq) = decode_state(&inbuf);
                if k == STOP_K {
                    return Ok(());
                }
                let tau = controller.step(k, q, dq).map_or(Vec2::zeros(), |s| s.tau);
                encode_torque(k, tau, &mut out);
                send(&out)?;
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => std::hint::spin_loop(),
            Err(e) => return Err(e.into()),
        }
    }
}

/// The controller an echo runs between a state and its torque: the bench scenario's.
pub(crate) fn echo_controller() -> anyhow::Result<Controller> {
    let robot = Robot::default();
    let scenario = bench_scenario()?;
    let preset = Preset::load(&scenario.controller.preset, scenario.rate_hz)?;
    Ok(Controller::new(robot, scenario.clone(), Law::from_preset(scenario.controller.law, &preset)))
}

/// The echo role (a child process): answers states until told to stop.
pub fn echo(t: Transport, address: &str, core: usize) -> anyhow::Result<()> {
    pin_current(core)?;
    contract::quiet_logs();
    let mut controller = echo_controller()?;
    match t {
        Transport::UdpLoopback | Transport::UdpLoopbackBlocking => {
            // Any address: the route to the measuring side picks this end's (loopback, or the
            // namespace's end of a veth pair).
            let socket = UdpSocket::bind("0.0.0.0:0")?;
            socket.connect(address)?;
            socket.set_nonblocking(t.busy())?;
            println!("{}", socket.local_addr()?);
            serve_datagrams(&mut controller, |b| socket.recv(b), |b| socket.send(b))
        }
        Transport::UnixSocket | Transport::UnixSocketBlocking => {
            let dir = Path::new(address);
            let socket = UnixDatagram::bind(dir.join("controller.sock"))?;
            socket.connect(dir.join("plant.sock"))?;
            socket.set_nonblocking(t.busy())?;
            println!("{}", dir.join("controller.sock").display());
            serve_datagrams(&mut controller, |b| socket.recv(b), |b| socket.send(b))
        }
        Transport::Iceoryx2Bare => {
            let node = contract::node("bench-pong").map_err(|e| anyhow::anyhow!("{e}"))?;
            let (publisher, subscriber) = contract::ports::bare::fixed::<BarePong, BarePing>(
                &node,
                &format!("{address}/pong"),
                &format!("{address}/ping"),
            )?;
            println!("ready");
            loop {
                if let Some(sample) = subscriber.receive()? {
                    let k = sample[0];
                    if k == u64::MAX {
                        return Ok(());
                    }
                    let mut payload = [0u64; TORQUE_BYTES / 8];
                    payload[0] = k;
                    publisher.send_copy(payload)?;
                } else {
                    std::hint::spin_loop();
                }
            }
        }
        other => bail!("{} has no echo role", other.name()),
    }
}
