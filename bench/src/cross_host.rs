//! What a loop closed across hosts would cost: the round trip state -> controller -> torque
//! into another network namespace over a veth pair (another host, as far as the network stack
//! goes), by UDP and by Zenoh, beside iceoryx2 and the same transports on one host, in one run.
//! The loop itself never crosses hosts (docs/fleet.md); these rows say why.
//!
//! Root: it makes the namespace and the veth pair, and removes them at the end.

use std::net::IpAddr;
use std::process::Command;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use hdrhistogram::Histogram;
use serde::Serialize;
use tightloop::contract;
use tightloop::Vec2;
use zenoh::qos::{CongestionControl, Priority};
use zenoh::Wait;

use crate::round_trip::{self, Link, Percentiles, RoundTripRow, RoundTripSettings, StateSource, Transport};

/// The veth pair's two ends: this side, and the echo's namespace.
const HERE: [u8; 4] = [10, 79, 0, 1];
const THERE: [u8; 4] = [10, 79, 0, 2];

/// One row of the cross-host table.
#[derive(Debug, Clone, Serialize)]
pub struct CrossRow {
    /// `one host` (loopback or shared memory) or `veth` (into the other namespace).
    pub path: &'static str,
    pub transport: &'static str,
    /// How both sides wait, and whether they are pinned.
    pub wait: &'static str,
    #[serde(flatten)]
    pub latency: Percentiles,
    /// p50 over iceoryx2-busy's p50 in the same run.
    pub ratio_to_iceoryx2_busy: f64,
}

impl CrossRow {
    fn new(path: &'static str, transport: &'static str, wait: &'static str, h: &Histogram<u64>) -> Self {
        Self { path, transport, wait, latency: Percentiles::of(h), ratio_to_iceoryx2_busy: f64::NAN }
    }

    fn from_round_trip(path: &'static str, transport: &'static str, r: &RoundTripRow) -> anyhow::Result<Self> {
        let h = r.histogram.as_ref().context("a measured row keeps its histogram")?;
        let wait = if r.wait == "busy-poll" { "busy-poll, pinned" } else { "blocking, pinned" };
        Ok(Self::new(path, transport, wait, h))
    }
}

/// A network namespace joined to this one by a veth pair; removed on drop.
struct Veth {
    netns: String,
    here_end: String,
}

fn ip(args: &[&str]) -> anyhow::Result<()> {
    let out = Command::new("ip").args(args).output().context("running ip (iproute2)")?;
    if !out.status.success() {
        bail!("ip {}: {}", args.join(" "), String::from_utf8_lossy(&out.stderr).trim());
    }
    Ok(())
}

impl Veth {
    fn new() -> anyhow::Result<Self> {
        let id = std::process::id();
        let (netns, here_end, there_end) = (format!("tlbench{id}"), format!("tlb{id}a"), format!("tlb{id}b"));
        ip(&["netns", "add", &netns]).context("making the echo's network namespace (root is needed)")?;
        let veth = Self { netns, here_end };
        let cidr = |a: [u8; 4]| format!("{}/30", IpAddr::from(a));
        ip(&["link", "add", &veth.here_end, "type", "veth", "peer", "name", &there_end, "netns", &veth.netns])?;
        ip(&["addr", "add", &cidr(HERE), "dev", &veth.here_end])?;
        ip(&["link", "set", &veth.here_end, "up"])?;
        for args in [
            vec!["addr", "add", &cidr(THERE), "dev", &there_end],
            vec!["link", "set", &there_end, "up"],
            vec!["link", "set", "lo", "up"],
        ] {
            let mut full = vec!["netns", "exec", &veth.netns, "ip"];
            full.extend(args);
            ip(&full)?;
        }
        Ok(veth)
    }
}

impl Drop for Veth {
    fn drop(&mut self) {
        let _ = ip(&["link", "del", &self.here_end]);
        let _ = ip(&["netns", "del", &self.netns]);
    }
}

/// Every row, in one run: iceoryx2 and UDP on one host, Zenoh on one host, then UDP and Zenoh
/// across the veth pair.
pub fn measure(settings: &RoundTripSettings) -> anyhow::Result<Vec<CrossRow>> {
    let veth = Veth::new()?;
    let mut rows = Vec::new();
    let udp = [Transport::UdpLoopback, Transport::UdpLoopbackBlocking];
    for r in round_trip::measure(settings, &[&[Transport::Iceoryx2Busy][..], &udp].concat())? {
        let name = if r.transport == Transport::Iceoryx2Busy { "iceoryx2 (the contract)" } else { "udp" };
        rows.push(CrossRow::from_round_trip("one host", name, &r)?);
    }
    let source = StateSource::new(&round_trip::bench_scenario()?, &tightloop::Robot::default())?;
    // Zenoh's runtime threads are its own: they must not share the measuring core's mask.
    tightloop::realtime::unpin_current_thread().map_err(|e| anyhow::anyhow!(e))?;
    let h = zenoh_round_trip(settings, &source, IpAddr::from([127, 0, 0, 1]))?;
    rows.push(CrossRow::new("one host", "zenoh (tcp)", "blocking, not pinned", &h));
    round_trip::pin_current(settings.cores.0)?;
    let across = RoundTripSettings {
        link: Link::Veth { netns: veth.netns.clone(), here: IpAddr::from(HERE) },
        ..settings.clone()
    };
    for r in round_trip::measure(&across, &udp)? {
        rows.push(CrossRow::from_round_trip("veth", "udp", &r)?);
    }
    tightloop::realtime::unpin_current_thread().map_err(|e| anyhow::anyhow!(e))?;
    let h = zenoh_round_trip(&across, &source, IpAddr::from(HERE))?;
    rows.push(CrossRow::new("veth", "zenoh (tcp)", "blocking, not pinned", &h));
    let busy = rows.first().map(|r| r.latency.p50_ns as f64).unwrap_or(f64::NAN);
    for r in &mut rows {
        r.ratio_to_iceoryx2_busy = r.latency.p50_ns as f64 / busy;
    }
    drop(veth);
    Ok(rows)
}

const STATE_KEY: &str = "tightloop-bench/state";
const TORQUE_KEY: &str = "tightloop-bench/torque";
/// The state the measuring side sends until the echo's first answer: Zenoh routes to a
/// subscriber once its declaration has reached this side.
const PROBE_K: u64 = u64::MAX - 1;

/// A peer session, configured rather than discovered: listening or connecting on `endpoint`.
fn session(key: &str, endpoint: &str) -> anyhow::Result<zenoh::Session> {
    let mut config = zenoh::Config::default();
    let set = |config: &mut zenoh::Config, k: &str, v: &str| {
        config.insert_json5(k, v).map_err(|e| anyhow::anyhow!("Zenoh configuration {k}: {e}"))
    };
    set(&mut config, "scouting/multicast/enabled", "false")?;
    set(&mut config, key, &serde_json::to_string(&[endpoint])?)?;
    zenoh::open(config).wait().map_err(|e| anyhow::anyhow!("opening a Zenoh session on {endpoint}: {e}"))
}

fn publisher<'a>(session: &zenoh::Session, key: &'a str) -> anyhow::Result<zenoh::pubsub::Publisher<'a>> {
    // Express: no batching, each sample its own message; the loop's data would be sent so.
    session
        .declare_publisher(key)
        .express(true)
        .congestion_control(CongestionControl::Block)
        .priority(Priority::RealTime)
        .wait()
        .map_err(|e| anyhow::anyhow!("declaring the Zenoh publisher {key}: {e}"))
}

/// A free TCP port on `ip` (the measuring side listens on it).
fn free_port(ip: IpAddr) -> anyhow::Result<u16> {
    Ok(std::net::TcpListener::bind((ip, 0))?.local_addr()?.port())
}

fn zenoh_round_trip(settings: &RoundTripSettings, source: &StateSource, ip: IpAddr) -> anyhow::Result<Histogram<u64>> {
    let endpoint = format!("tcp/{ip}:{}", free_port(ip)?);
    let session = session("listen/endpoints", &endpoint)?;
    let torques = session
        .declare_subscriber(TORQUE_KEY)
        .wait()
        .map_err(|e| anyhow::anyhow!("declaring the Zenoh subscriber: {e}"))?;
    let states = publisher(&session, STATE_KEY)?;
    let mut cmd = round_trip::echo_command(settings);
    cmd.args(["zenoh-echo", "--connect", &endpoint]);
    let echo = round_trip::Echo::spawn(cmd)?;
    let mut out = [0u8; round_trip::STATE_BYTES];
    let send = |k: u64, out: &mut [u8; round_trip::STATE_BYTES]| -> anyhow::Result<()> {
        round_trip::encode_state(&source.sample(k), out);
        states.put(out.to_vec()).wait().map_err(|e| anyhow::anyhow!("zenoh put: {e}"))
    };
    let answered = |k: u64, within: Duration| -> anyhow::Result<bool> {
        let until = Instant::now() + within;
        while let Some(sample) = torques.recv_deadline(until).map_err(|e| anyhow::anyhow!("{e}"))? {
            let bytes = sample.payload().to_bytes();
            if bytes.len() >= 8 && round_trip::read_u64(&bytes, 0) == k {
                return Ok(true);
            }
        }
        Ok(false)
    };
    let probing = Instant::now();
    loop {
        send(PROBE_K, &mut out)?;
        if answered(PROBE_K, Duration::from_millis(20))? {
            break;
        }
        if probing.elapsed() > round_trip::STALL {
            bail!("zenoh on {endpoint}: the echo never answered");
        }
    }
    let h = round_trip::timed(settings, |k| {
        send(k, &mut out)?;
        if !answered(k, round_trip::STALL)? {
            bail!("zenoh on {endpoint}: no torque for cycle {k}");
        }
        Ok(())
    })?;
    send(round_trip::STOP_K, &mut out)?;
    echo.finish(Duration::from_secs(5))?;
    Ok(h)
}

/// The echo role over Zenoh: connects to `endpoint`, answers states with the controller's
/// torque until the stop state. It answers in the subscriber's callback, on Zenoh's own thread
/// as the sample arrives: no hand-over to another thread on this side.
pub fn zenoh_echo(endpoint: &str) -> anyhow::Result<()> {
    contract::quiet_logs();
    let controller = std::sync::Mutex::new(round_trip::echo_controller()?);
    let session = session("connect/endpoints", endpoint)?;
    let torques = publisher(&session, TORQUE_KEY)?;
    let (stop_tx, stop_rx) = std::sync::mpsc::sync_channel::<()>(1);
    let _states = session
        .declare_subscriber(STATE_KEY)
        .callback(move |sample| {
            let bytes = sample.payload().to_bytes();
            if bytes.len() < round_trip::STATE_BYTES {
                return;
            }
            let (k, q, dq) = round_trip::decode_state(&bytes);
            if k == round_trip::STOP_K {
                let _ = stop_tx.try_send(());
                return;
            }
            let tau = match (k, controller.lock()) {
                (PROBE_K, _) | (_, Err(_)) => Vec2::zeros(),
                (_, Ok(mut c)) => c.step(k, q, dq).map_or(Vec2::zeros(), |s| s.tau),
            };
            let mut out = [0u8; round_trip::TORQUE_BYTES];
            round_trip::encode_torque(k, tau, &mut out);
            let _ = torques.put(out.to_vec()).wait();
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("declaring the Zenoh subscriber: {e}"))?;
    println!("ready");
    stop_rx.recv().map_err(|_| anyhow::anyhow!("the Zenoh subscriber went before the stop state"))?;
    Ok(())
}

/// The table, as docs/fleet.md shows it.
pub fn markdown(rows: &[CrossRow]) -> String {
    let us = |ns: u64| format!("{:.1}", ns as f64 / 1e3);
    let mut s = String::from(
        "| path | transport | wait | p50 µs | p99 µs | p99.9 µs | max µs | p50 / iceoryx2 |\n|---|---|---|---|---|---|---|---|\n",
    );
    for r in rows {
        s += &format!(
            "| {} | {} | {} | {} | {} | {} | {} | {:.1} |\n",
            r.path,
            r.transport,
            r.wait,
            us(r.latency.p50_ns),
            us(r.latency.p99_ns),
            us(r.latency.p999_ns),
            us(r.latency.max_ns),
            r.ratio_to_iceoryx2_busy
        );
    }
    s
}
