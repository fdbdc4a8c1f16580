//! The run seen while it goes, off the loop's path:
//!
//! - [`Foxglove`]: run.mcap's topics, with the same schemas and the same JSON messages, served
//!   live on Foxglove's WebSocket protocol (the one the Foxglove app opens with "Open
//!   connection"), plus the per-second status and the deadline's running counts. Each client
//!   has its own bounded queue in the SDK, which drops its oldest message when full, so a slow
//!   client or one that comes and goes never makes the supervisor wait.
//! - [`terminal`]: one status block redrawn in place on a terminal, or a plain line at a low
//!   rate where there is none.

pub mod terminal;

use std::net::SocketAddr;
use std::sync::Arc;

use anyhow::Context as _;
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
    handle: Option<WebSocketServerHandle>,
    _context: Arc<Context>,
    /// CLOCK_REALTIME - CLOCK_MONOTONIC when the server started: Foxglove's log times are
    /// from the Unix epoch, the run's from the monotonic clock.
    epoch_offset_ns: i128,
    pub addr: SocketAddr,
}

impl Foxglove {
    /// Serves `topics` on `addr` (HOST:PORT; port 0 picks a free one), on the SDK's own
    /// threads. One error that names the address when it cannot listen.
    pub fn start(addr: &str, name: &str, topics: &[Topic]) -> anyhow::Result<Self> {
        let bind: SocketAddr = addr
            .parse()
            .with_context(|| format!("--foxglove {addr}: not an IP address and port (127.0.0.1:8765, [::1]:8765)"))?;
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
        let handle = WebSocketServer::new()
            .name(name)
            // The SDK joins host and port with a colon: an IPv6 host needs its brackets.
            .bind(if bind.is_ipv6() { format!("[{}]", bind.ip()) } else { bind.ip().to_string() }, bind.port())
            .message_backlog_size(CLIENT_BACKLOG)
            .context(&context)
            .start_blocking()
            .map_err(|e| anyhow::anyhow!("--foxglove {addr}: cannot serve: {e}"))?;
        let addr = SocketAddr::new(bind.ip(), handle.port());
        Ok(Self {
            channels,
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
}

impl Drop for Foxglove {
    fn drop(&mut self) {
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
