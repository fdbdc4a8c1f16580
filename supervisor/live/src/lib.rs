//! The run seen while it goes, off the loop's path:
//!
//! - [`Foxglove`]: run.mcap's topics, with the same schemas and the same JSON messages, served
//!   live on Foxglove's WebSocket protocol (the one the Foxglove app opens with "Open
//!   connection"), plus the per-second status and the deadline's running counts. Each client
//!   has its own bounded queue in the SDK, which drops its oldest message when full, so a slow
//!   client or one that comes and goes never makes the supervisor wait.
//! - [`terminal`]: one status block redrawn in place on a terminal, or a plain line at a low
//!   rate where there is none.
//!
//! The network reaches the server only through its front door ([`front`]): a bounded number
//! of clients, a bounded handshake, bounded frames, faults logged once a second with a count.
//! [`check_address`] tries the address before anything else of a run exists.

pub mod front;
pub mod terminal;

use std::net::{SocketAddr, TcpListener};
use std::sync::Arc;

pub use front::{Limits, DEFAULT_MAX_CLIENTS, MAX_CLIENTS_LIMIT};

use foxglove::{ChannelBuilder, Context, PartialMetadata, RawChannel, Schema, WebSocketServer, WebSocketServerHandle};

/// A topic the server offers: its name, and its JSON schema.
pub struct Topic {
    pub topic: String,
    pub schema_name: String,
    pub schema: Vec<u8>,
}

/// Messages each client may have queued before the oldest are dropped: about a second of
/// every topic at 1 kHz.
pub const CLIENT_BACKLOG: usize = 6000;

/// The live server of a run: one channel per topic, logged to as the run records.
pub struct Foxglove {
    channels: Vec<Arc<RawChannel>>,
    /// Dropped before the SDK's server: no new client while it stops.
    front: Option<front::Front>,
    handle: Option<WebSocketServerHandle>,
    _context: Arc<Context>,
    /// CLOCK_REALTIME - CLOCK_MONOTONIC when the server started: Foxglove's log times are
    /// from the Unix epoch, the run's from the monotonic clock.
    epoch_offset_ns: i128,
    pub addr: SocketAddr,
}

impl Foxglove {
    /// Serves `topics` on `addr` (HOST:PORT; port 0 picks a free one) with the default
    /// [`Limits`] ([`DEFAULT_MAX_CLIENTS`] clients): [`Foxglove::start_limited`].
    pub fn start(addr: &str, name: &str, topics: &[Topic]) -> anyhow::Result<Self> {
        Self::start_limited(addr, name, topics, DEFAULT_MAX_CLIENTS)
    }

    /// Serves `topics` on `addr` (HOST:PORT; port 0 picks a free one) to at most
    /// `max_clients` clients at once (1 to [`MAX_CLIENTS_LIMIT`]), the other [`Limits`] at
    /// their defaults, on the SDK's own threads behind the front door's. One error that names
    /// the address when it cannot listen.
    pub fn start_limited(addr: &str, name: &str, topics: &[Topic], max_clients: usize) -> anyhow::Result<Self> {
        Self::start_with(addr, name, topics, Limits { max_clients, ..Limits::default() })
    }

    /// [`Foxglove::start_limited`] with every limit given.
    pub fn start_with(addr: &str, name: &str, topics: &[Topic], limits: Limits) -> anyhow::Result<Self> {
        if !(1..=MAX_CLIENTS_LIMIT).contains(&limits.max_clients) {
            return Err(LiveError::MaxClients(limits.max_clients).into());
        }
        let bind = parse(addr)?;
        let listener = TcpListener::bind(bind).map_err(|e| LiveError::listen(addr, bind, &e))?;
        let context = Context::new();
        let mut channels = Vec::with_capacity(topics.len());
        for t in topics {
            let channel = ChannelBuilder::new(&t.topic)
                .schema(Schema::new(&t.schema_name, "jsonschema", t.schema.clone()))
                .message_encoding("json")
                .context(&context)
                .build_raw()
                .map_err(|e| anyhow::anyhow!("the live topic {}: {e}", t.topic))?;
            channels.push(channel);
        }
        // The SDK listens on loopback only, at a port of its own; the network reaches it
        // through the door alone.
        let handle = WebSocketServer::new()
            .name(name)
            .bind("127.0.0.1", 0)
            .message_backlog_size(CLIENT_BACKLOG)
            .context(&context)
            .start_blocking()
            .map_err(|e| anyhow::anyhow!("--foxglove {addr}: cannot serve: {e}"))?;
        let inside = SocketAddr::from(([127, 0, 0, 1], handle.port()));
        let front = front::Front::start(listener, inside, limits, Box::new(terminal::say))
            .map_err(|e| anyhow::anyhow!("--foxglove {addr}: cannot serve: {e}"))?;
        let addr = front.addr;
        Ok(Self {
            channels,
            front: Some(front),
            handle: Some(handle),
            _context: context,
            epoch_offset_ns: i128::from(clock_ns(libc::CLOCK_REALTIME)) - i128::from(clock_ns(libc::CLOCK_MONOTONIC)),
            addr,
        })
    }

    /// Offers `json` on topic `index` (in the order given to [`Foxglove::start`]), stamped
    /// with the monotonic `at_ns`. Nothing is copied while no client subscribes to it.
    pub fn log(&self, index: usize, at_ns: u64, json: &[u8]) {
        let Some(channel) = self.channels.get(index) else { return };
        if !channel.has_sinks() {
            return;
        }
        let wall = (i128::from(at_ns) + self.epoch_offset_ns).clamp(0, i128::from(u64::MAX)) as u64;
        channel.log_with_meta(json, PartialMetadata { log_time: Some(wall) });
    }

    /// Whether a client subscribes to topic `index` now: what is only made for the live view
    /// need not be made otherwise.
    pub fn wanted(&self, index: usize) -> bool {
        self.channels.get(index).is_some_and(|c| c.has_sinks())
    }

    /// The clients connected now.
    pub fn clients(&self) -> usize {
        self.handle.as_ref().map_or(0, WebSocketServerHandle::client_count)
    }

    /// The connections the front door passes through now (a client counts from its first
    /// byte, before its handshake).
    pub fn connections(&self) -> usize {
        self.front.as_ref().map_or(0, front::Front::connections)
    }

    /// The clients the front door dropped so far, by why (`over_max_clients`,
    /// `handshake_too_large`, `handshake_too_slow`, `frame_too_large`, `message_too_large`,
    /// `not_passed_on`): for the run's events and report.
    pub fn faults(&self) -> Vec<(&'static str, u64)> {
        self.front.as_ref().map_or_else(Vec::new, front::Front::faults)
    }
}

/// Why the live server cannot serve where it was asked to.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LiveError {
    /// Not an IP address and a port.
    BadAddress(String),
    /// The address, and why it cannot be listened on.
    CannotListen { addr: String, why: String },
    /// `--foxglove-max-clients` out of its range.
    MaxClients(usize),
}

impl LiveError {
    fn listen(given: &str, addr: SocketAddr, e: &std::io::Error) -> Self {
        let why = match e.raw_os_error() {
            Some(libc::EADDRINUSE) => "the port is in use (another server, or another run's --foxglove)".to_owned(),
            Some(libc::EADDRNOTAVAIL) => format!("{} is not an address of this host", addr.ip()),
            Some(libc::EACCES) => format!("port {} needs privileges (ports below 1024)", addr.port()),
            _ => e.to_string(),
        };
        Self::CannotListen { addr: format!("{given:?}"), why }
    }
}

impl std::fmt::Display for LiveError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            LiveError::BadAddress(addr) => {
                write!(f, "--foxglove {addr:?}: not an IP address and port (127.0.0.1:8765, [::1]:8765)")
            }
            LiveError::CannotListen { addr, why } => write!(f, "--foxglove {addr}: cannot listen: {why}"),
            LiveError::MaxClients(n) => {
                write!(f, "--foxglove-max-clients {n}: a number of clients from 1 to {MAX_CLIENTS_LIMIT}")
            }
        }
    }
}

impl std::error::Error for LiveError {}

fn parse(addr: &str) -> Result<SocketAddr, LiveError> {
    addr.parse().map_err(|_| LiveError::BadAddress(addr.to_owned()))
}

/// Parses `addr` (IP:PORT) and tries to listen on it, then lets it go: what `--foxglove`
/// would meet, found before the run takes its lock or writes anything (and by `--dry-run`).
/// The error names the address and why (not an address, the port in use, not this host's
/// address, a privileged port).
pub fn check_address(addr: &str) -> Result<SocketAddr, LiveError> {
    let bind = parse(addr)?;
    let listener = TcpListener::bind(bind).map_err(|e| LiveError::listen(addr, bind, &e))?;
    drop(listener);
    Ok(bind)
}

impl Drop for Foxglove {
    fn drop(&mut self) {
        // The door first: no new client comes while the SDK stops.
        drop(self.front.take());
        if let Some(handle) = self.handle.take() {
            // Close the clients' connections; the SDK's runtime ends its tasks on its own.
            handle.stop().detach_all();
        }
    }
}

fn clock_ns(clock: libc::clockid_t) -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: clock_gettime writes one timespec that we own.
    unsafe {
        libc::clock_gettime(clock, &mut ts);
    }
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::{Read, Write};
    use std::net::TcpStream;
    use std::time::{Duration, Instant};

    fn topics() -> Vec<Topic> {
        vec![Topic { topic: "/state".into(), schema_name: "state".into(), schema: b"{}".to_vec() }]
    }

    const UPGRADE: &[u8] = b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n\
Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: foxglove.sdk.v1\r\n\r\n";

    /// A client through the handshake: its socket, and the first bytes it was answered.
    fn client(addr: SocketAddr) -> (TcpStream, String) {
        let mut s = TcpStream::connect(addr).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        s.write_all(UPGRADE).unwrap();
        let mut buf = [0u8; 512];
        let n = s.read(&mut buf).unwrap_or(0);
        (s, String::from_utf8_lossy(&buf[..n]).into_owned())
    }

    /// Whether the server closed `s` within 5 s.
    fn closed(s: &mut TcpStream) -> bool {
        let mut buf = [0u8; 4096];
        let until = Instant::now() + Duration::from_secs(5);
        while Instant::now() < until {
            match s.read(&mut buf) {
                Ok(0) | Err(_) => return true,
                Ok(_) => {}
            }
        }
        false
    }

    fn rss_bytes() -> u64 {
        let statm = std::fs::read_to_string("/proc/self/statm").unwrap();
        let pages: u64 = statm.split_whitespace().nth(1).unwrap().parse().unwrap();
        pages * 4096
    }

    #[test]
    fn an_address_is_tried_before_anything_and_the_error_says_why() {
        let busy = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let port = busy.local_addr().unwrap().port();
        let e = check_address(&format!("127.0.0.1:{port}")).unwrap_err().to_string();
        assert!(e.contains(&format!("127.0.0.1:{port}")) && e.contains("the port is in use"), "{e}");
        let e = check_address("localhost:8765").unwrap_err().to_string();
        assert!(e.contains("\"localhost:8765\": not an IP address and port"), "{e}");
        let e = check_address("10.255.255.1:8765").unwrap_err().to_string();
        assert!(e.contains("not an address of this host"), "{e}");
        // An escape sequence in the flag is shown escaped.
        assert!(!check_address("\x1b[2J:1").unwrap_err().to_string().contains('\x1b'));
        // Tried and let go: the address is free again for the server itself.
        drop(busy);
        let free = check_address(&format!("127.0.0.1:{port}")).unwrap();
        assert_eq!(free.port(), port);
        assert!(check_address(&format!("127.0.0.1:{port}")).is_ok());
        let e = Foxglove::start_limited("127.0.0.1:0", "t", &topics(), 0).err().unwrap().to_string();
        assert!(e.contains("--foxglove-max-clients 0"), "{e}");
    }

    #[test]
    fn the_server_takes_at_most_its_clients_and_drops_a_large_frame_at_its_header() {
        let server = Foxglove::start_limited("127.0.0.1:0", "t", &topics(), 3).unwrap();
        let (mut a, said) = client(server.addr);
        assert!(said.starts_with("HTTP/1.1 101"), "{said}");
        let (_b, said) = client(server.addr);
        assert!(said.starts_with("HTTP/1.1 101"), "{said}");
        let (_c, _) = client(server.addr);
        // One over: answered 503, and closed.
        let (mut d, said) = client(server.addr);
        assert!(said.starts_with("HTTP/1.1 503"), "{said}");
        assert!(closed(&mut d));
        // A frame of 15 MiB - 1 announced: the connection is closed at its header.
        let len: u64 = (15 << 20) - 1;
        let mut header = vec![0x82, 0x80 | 127];
        header.extend_from_slice(&len.to_be_bytes());
        header.extend_from_slice(&[1, 2, 3, 4]);
        a.write_all(&header).unwrap();
        let _ = a.write_all(&[0u8; 64 * 1024]);
        assert!(closed(&mut a));
        let faults: std::collections::BTreeMap<_, _> = server.faults().into_iter().collect();
        assert_eq!(faults["over_max_clients"], 1, "{faults:?}");
        assert_eq!(faults["frame_too_large"], 1, "{faults:?}");
        // Its place is free again.
        let until = Instant::now() + Duration::from_secs(5);
        while server.connections() >= 3 && Instant::now() < until {
            std::thread::sleep(Duration::from_millis(10));
        }
        let (_e, said) = client(server.addr);
        assert!(said.starts_with("HTTP/1.1 101"), "{said}");
    }

    #[test]
    fn a_slow_handshake_is_dropped_at_its_deadline() {
        let limits = Limits { handshake_timeout: Duration::from_millis(300), ..Limits::default() };
        let server = Foxglove::start_with("127.0.0.1:0", "t", &topics(), limits).unwrap();
        let mut s = TcpStream::connect(server.addr).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        s.write_all(b"GET / HTTP/1.1\r\n").unwrap();
        let started = Instant::now();
        assert!(closed(&mut s));
        assert!(started.elapsed() < Duration::from_secs(3), "{:?}", started.elapsed());
        let faults: std::collections::BTreeMap<_, _> = server.faults().into_iter().collect();
        assert_eq!(faults["handshake_too_slow"], 1, "{faults:?}");
    }

    #[test]
    fn two_hundred_clients_forty_of_them_holding_partial_frames_stay_within_bounds() {
        let server = Foxglove::start("127.0.0.1:0", "t", &topics()).unwrap();
        let before = rss_bytes();
        let mut held = Vec::new();
        for i in 0..200 {
            let Ok(mut s) = TcpStream::connect(server.addr) else { continue };
            let _ = s.set_write_timeout(Some(Duration::from_millis(200)));
            let _ = s.write_all(UPGRADE);
            if i < 40 {
                // The header of a frame of 15 MiB - 1, and a MiB of it.
                let len: u64 = (15 << 20) - 1;
                let mut frame = vec![0x82, 0x80 | 127];
                frame.extend_from_slice(&len.to_be_bytes());
                frame.extend_from_slice(&[1, 2, 3, 4]);
                frame.resize(frame.len() + (1 << 20), 0);
                let _ = s.write_all(&frame);
            }
            held.push(s);
        }
        std::thread::sleep(Duration::from_millis(500));
        let grown = rss_bytes().saturating_sub(before);
        assert!(server.connections() <= DEFAULT_MAX_CLIENTS, "{}", server.connections());
        assert!(server.clients() <= DEFAULT_MAX_CLIENTS);
        // Without the door, the 40 partial frames alone were 600 MiB in the SDK.
        assert!(grown < 32 << 20, "grew {} MiB", grown >> 20);
        let faults: std::collections::BTreeMap<_, _> = server.faults().into_iter().collect();
        // Every client is either in, dropped at its frame's header (which frees its place), or
        // refused over the limit.
        // refused over the limit (those in first take the places; which ones, the race says).
        assert!(faults["frame_too_large"] >= 1, "{faults:?}");
        assert!(
            faults["frame_too_large"] + faults["over_max_clients"] >= 200 - DEFAULT_MAX_CLIENTS as u64,
            "{faults:?}"
        );
        eprintln!("200 clients, 40 with partial frames: the process grew {} KiB", grown >> 10);
    }
}
