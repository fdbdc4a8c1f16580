//! The live server's front door: the only socket the network reaches.
//!
//! The `foxglove` crate's server (0.30) takes every connection it is offered, waits for a
//! handshake as long as a client likes, and buffers what a client sends up to tungstenite's
//! defaults (frames of 16 MiB, messages of 64 MiB), none of which its API can set. So the
//! SDK listens on 127.0.0.1 at a port of its own, and this door, on the address the operator
//! gave, passes each connection to it byte for byte, bounded:
//!
//! - at most [`Limits::max_clients`] connections at once; one more is answered 503 and closed;
//! - the client's HTTP request (its handshake) within [`Limits::handshake_timeout`] and
//!   [`Limits::max_handshake`] bytes;
//! - each WebSocket frame the client sends, and each message (its fragments together), at
//!   most [`Limits::max_frame`] bytes: the door reads every frame's header as the bytes go
//!   through, and closes the connection at the header of one that is larger, before the SDK
//!   has any of it.
//!
//! What the server sends back is copied as it comes, through a buffer of 16 KiB: a client
//! that reads nothing holds back the SDK's socket, whose own queue drops its oldest message
//! when full. Each fault is logged at once the first time in a second, then counted, and said
//! with its count once a second at most.

use std::io::{Read, Write};
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream};
use std::os::fd::AsRawFd;
use std::os::unix::net::UnixStream;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// What the door lets through.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    /// Connections at once (`--foxglove-max-clients`).
    pub max_clients: usize,
    /// Bytes of one frame, or of one message, a client may send (the Foxglove app's largest,
    /// a subscribe to every topic, is some hundred bytes).
    pub max_frame: usize,
    /// Bytes of a client's HTTP request.
    pub max_handshake: usize,
    /// Time a client has for its HTTP request.
    pub handshake_timeout: Duration,
}

/// The default of `--foxglove-max-clients`.
pub const DEFAULT_MAX_CLIENTS: usize = 8;
/// The most `--foxglove-max-clients` may be.
pub const MAX_CLIENTS_LIMIT: usize = 1024;

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_clients: DEFAULT_MAX_CLIENTS,
            max_frame: 64 * 1024,
            max_handshake: 16 * 1024,
            handshake_timeout: Duration::from_secs(10),
        }
    }
}

/// Why the door dropped a client.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fault {
    OverLimit,
    HandshakeTooLarge,
    /// A line of its request not ended by CR LF: the SDK's parser would end the request
    /// where the door does not, and frames could pass as request bytes.
    HandshakeMalformed,
    HandshakeTooSlow,
    FrameTooLarge,
    MessageTooLarge,
    /// The SDK's own socket did not take the connection, or no thread could be had for it.
    Inside,
}

const FAULTS: [Fault; 7] = [
    Fault::OverLimit,
    Fault::HandshakeTooLarge,
    Fault::HandshakeMalformed,
    Fault::HandshakeTooSlow,
    Fault::FrameTooLarge,
    Fault::MessageTooLarge,
    Fault::Inside,
];

impl Fault {
    /// Its name in counts (report, events).
    pub fn name(self) -> &'static str {
        match self {
            Fault::OverLimit => "over_max_clients",
            Fault::HandshakeTooLarge => "handshake_too_large",
            Fault::HandshakeMalformed => "handshake_malformed",
            Fault::HandshakeTooSlow => "handshake_too_slow",
            Fault::FrameTooLarge => "frame_too_large",
            Fault::MessageTooLarge => "message_too_large",
            Fault::Inside => "not_passed_on",
        }
    }

    fn what(self, limits: &Limits) -> String {
        match self {
            Fault::OverLimit => format!(
                "{} clients are connected, as many as the server takes (--foxglove-max-clients)",
                limits.max_clients
            ),
            Fault::HandshakeTooLarge => format!("its HTTP request was over {} KiB", limits.max_handshake / 1024),
            Fault::HandshakeMalformed => "its HTTP request had a line not ended by CR LF".to_owned(),
            Fault::HandshakeTooSlow => {
                format!("it did not send its HTTP request within {} s", limits.handshake_timeout.as_secs_f64())
            }
            Fault::FrameTooLarge => format!("it sent a WebSocket frame over {} KiB", limits.max_frame / 1024),
            Fault::MessageTooLarge => format!("it sent a WebSocket message over {} KiB", limits.max_frame / 1024),
            Fault::Inside => "the server behind the door could not take it".to_owned(),
        }
    }

    fn index(self) -> usize {
        FAULTS.iter().position(|f| *f == self).expect("every fault is listed")
    }
}

/// Faults logged at most once a second per kind, with the count since the last line.
struct FaultLog {
    limits: Limits,
    /// Per kind: when its last line went out, and the faults since.
    kinds: Mutex<[(Option<Instant>, u64); FAULTS.len()]>,
    totals: [AtomicU64; FAULTS.len()],
    say: Box<dyn Fn(String) + Send + Sync>,
}

/// One line per kind per this long, at most.
pub const FAULT_LINE_EVERY: Duration = Duration::from_secs(1);

impl FaultLog {
    fn fault(&self, fault: Fault, peer: SocketAddr) {
        let i = fault.index();
        let total = self.totals[i].fetch_add(1, Ordering::Relaxed) + 1;
        let now = Instant::now();
        let line = {
            let Ok(mut kinds) = self.kinds.lock() else { return };
            let (last, pending) = &mut kinds[i];
            if last.is_some_and(|at| now.duration_since(at) < FAULT_LINE_EVERY) {
                *pending += 1;
                return;
            }
            let before = std::mem::take(pending);
            *last = Some(now);
            (before, total)
        };
        let (before, total) = line;
        let mut text = format!("foxglove: dropped the client {peer}: {}", fault.what(&self.limits));
        if before > 0 {
            text += &format!(" ({before} more before it since the last line, {total} in all)");
        }
        (self.say)(text);
    }

    /// The counts of the kinds whose second is over, said.
    fn flush(&self) {
        let now = Instant::now();
        let mut lines = Vec::new();
        if let Ok(mut kinds) = self.kinds.lock() {
            for (fault, (last, pending)) in FAULTS.iter().zip(kinds.iter_mut()) {
                let Some(at) = *last else { continue };
                if *pending == 0 || now.duration_since(at) < FAULT_LINE_EVERY {
                    continue;
                }
                lines.push(format!(
                    "foxglove: dropped {} more clients in the last {:.1} s: {} ({} in all)",
                    std::mem::take(pending),
                    now.duration_since(at).as_secs_f64(),
                    fault.what(&self.limits),
                    self.totals[fault.index()].load(Ordering::Relaxed)
                ));
                *last = Some(now);
            }
        }
        lines.into_iter().for_each(|l| (self.say)(l));
    }
}

/// The door: its accept thread, and what it counts.
pub(crate) struct Front {
    pub addr: SocketAddr,
    stop: Arc<AtomicBool>,
    wake: UnixStream,
    thread: Option<JoinHandle<()>>,
    active: Arc<AtomicUsize>,
    log: Arc<FaultLog>,
}

impl Front {
    /// Serves `listener`, passing each connection to `inside` within `limits`; `say` gets the
    /// fault lines.
    pub fn start(
        listener: TcpListener,
        inside: SocketAddr,
        limits: Limits,
        say: Box<dyn Fn(String) + Send + Sync>,
    ) -> std::io::Result<Self> {
        let addr = listener.local_addr()?;
        listener.set_nonblocking(true)?;
        let (wake, woken) = UnixStream::pair()?;
        let stop = Arc::new(AtomicBool::new(false));
        let active = Arc::new(AtomicUsize::new(0));
        let log = Arc::new(FaultLog {
            limits,
            kinds: Mutex::new([(None, 0); FAULTS.len()]),
            totals: Default::default(),
            say,
        });
        let (s, a, l) = (stop.clone(), active.clone(), log.clone());
        let thread = std::thread::Builder::new()
            .name("tightloop-live".into())
            .spawn(move || accept(&listener, &woken, inside, &s, &a, &l))?;
        Ok(Self { addr, stop, wake, thread: Some(thread), active, log })
    }

    /// Connections passed through now.
    pub fn connections(&self) -> usize {
        self.active.load(Ordering::Relaxed)
    }

    /// Clients dropped so far, by why.
    pub fn faults(&self) -> Vec<(&'static str, u64)> {
        FAULTS.iter().map(|f| (f.name(), self.log.totals[f.index()].load(Ordering::Relaxed))).collect()
    }
}

impl Drop for Front {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        let _ = (&self.wake).write_all(&[1]);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn accept(
    listener: &TcpListener,
    woken: &UnixStream,
    inside: SocketAddr,
    stop: &AtomicBool,
    active: &Arc<AtomicUsize>,
    log: &Arc<FaultLog>,
) {
    let limits = log.limits;
    while !stop.load(Ordering::Relaxed) {
        let mut fds = [
            libc::pollfd { fd: listener.as_raw_fd(), events: libc::POLLIN, revents: 0 },
            libc::pollfd { fd: woken.as_raw_fd(), events: libc::POLLIN, revents: 0 },
        ];
        // SAFETY: poll reads and writes the two pollfds we own, for at most 250 ms.
        unsafe { libc::poll(fds.as_mut_ptr(), 2, 250) };
        log.flush();
        while !stop.load(Ordering::Relaxed) {
            let (client, peer) = match listener.accept() {
                Ok(c) => c,
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => break,
                // Out of descriptors, or a connection reset before it was taken: try later,
                // not at once (the listener stays readable, and poll would spin).
                Err(_) => {
                    std::thread::sleep(std::time::Duration::from_millis(100));
                    break;
                }
            };
            if active.load(Ordering::Relaxed) >= limits.max_clients {
                log.fault(Fault::OverLimit, peer);
                // A fresh socket's send buffer takes these bytes without waiting.
                let _ = (&client)
                    .write(b"HTTP/1.1 503 Service Unavailable\r\nContent-Length: 0\r\nConnection: close\r\n\r\n");
                continue;
            }
            if client.set_nonblocking(false).is_err() {
                continue;
            }
            let _ = client.set_nodelay(true);
            let Ok(server) = TcpStream::connect_timeout(&inside, Duration::from_secs(1)) else {
                log.fault(Fault::Inside, peer);
                continue;
            };
            active.fetch_add(1, Ordering::Relaxed);
            let (a, l) = (active.clone(), log.clone());
            let spawned =
                std::thread::Builder::new().name("tightloop-live-in".into()).stack_size(256 * 1024).spawn(move || {
                    pass(client, server, peer, &l);
                    a.fetch_sub(1, Ordering::Relaxed);
                });
            if spawned.is_err() {
                active.fetch_sub(1, Ordering::Relaxed);
                log.fault(Fault::Inside, peer);
            }
        }
    }
}

/// One connection, both ways, until either side closes or the client breaks a limit.
fn pass(client: TcpStream, server: TcpStream, peer: SocketAddr, log: &FaultLog) {
    let close = |c: &TcpStream, s: &TcpStream| {
        let _ = c.shutdown(Shutdown::Both);
        let _ = s.shutdown(Shutdown::Both);
    };
    let (Ok(c_out), Ok(s_in)) = (client.try_clone(), server.try_clone()) else {
        close(&client, &server);
        log.fault(Fault::Inside, peer);
        return;
    };
    let down = std::thread::Builder::new().name("tightloop-live-out".into()).stack_size(256 * 1024).spawn(move || {
        let (mut from, mut to) = (s_in, c_out);
        let mut buf = vec![0u8; 16 * 1024];
        loop {
            match from.read(&mut buf) {
                Ok(0) | Err(_) => break,
                Ok(n) => {
                    if to.write_all(&buf[..n]).is_err() {
                        break;
                    }
                }
            }
        }
        close(&to, &from);
    });
    let Ok(down) = down else {
        close(&client, &server);
        log.fault(Fault::Inside, peer);
        return;
    };
    if let Err(fault) = pass_in(&client, &server, &log.limits) {
        log.fault(fault, peer);
    }
    close(&client, &server);
    let _ = down.join();
}

/// The client's bytes to the server, checked: Ok when either side closed.
fn pass_in(mut client: &TcpStream, mut server: &TcpStream, limits: &Limits) -> Result<(), Fault> {
    let deadline = Instant::now() + limits.handshake_timeout;
    let mut handshake = Some(Handshake::default());
    let mut frames = Frames::new(limits.max_frame as u64);
    let mut buf = vec![0u8; 16 * 1024];
    loop {
        if handshake.is_some() {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() || client.set_read_timeout(Some(left)).is_err() {
                return Err(Fault::HandshakeTooSlow);
            }
        }
        let n = match client.read(&mut buf) {
            Ok(0) => return Ok(()),
            Ok(n) => n,
            Err(e) if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => {
                return if handshake.is_some() { Err(Fault::HandshakeTooSlow) } else { Ok(()) };
            }
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            Err(_) => return Ok(()),
        };
        let chunk = &buf[..n];
        let mut body = chunk;
        if let Some(h) = &mut handshake {
            match h.feed(chunk, limits.max_handshake) {
                Err(f) => return Err(f),
                Ok(None) => body = &[],
                Ok(Some(end)) => {
                    body = &chunk[end..];
                    handshake = None;
                    let _ = client.set_read_timeout(None);
                }
            }
        }
        // Checked before any of it goes on: a frame over the limit never reaches the SDK.
        frames.feed(body)?;
        if server.write_all(chunk).is_err() {
            return Ok(());
        }
    }
}

/// The end of an HTTP request's headers (`\r\n\r\n`), found across reads.
#[derive(Debug, Default)]
struct Handshake {
    seen: usize,
    matched: usize,
    /// The byte before, to find a bare LF or a CR not followed by LF.
    last: u8,
}

impl Handshake {
    /// The bytes of `chunk`: where the request ends in it (the frames start), None if it goes
    /// on, or the fault of a request over `max`.
    fn feed(&mut self, chunk: &[u8], max: usize) -> Result<Option<usize>, Fault> {
        const END: &[u8; 4] = b"\r\n\r\n";
        for (i, &b) in chunk.iter().enumerate() {
            self.seen += 1;
            if self.seen > max {
                return Err(Fault::HandshakeTooLarge);
            }
            // Lines end in CR LF and nothing else: httparse also ends a request at a bare
            // LF LF, which the door would not see as the end.
            if (b == b'\n') != (self.last == b'\r') {
                return Err(Fault::HandshakeMalformed);
            }
            self.last = b;
            self.matched = if b == END[self.matched] {
                self.matched + 1
            } else if b == b'\r' {
                1
            } else {
                0
            };
            if self.matched == END.len() {
                return Ok(Some(i + 1));
            }
        }
        Ok(None)
    }
}

/// The WebSocket frames a client sends (RFC 6455, section 5.2), followed header by header:
/// the payload's length is known from each header, before the payload comes.
#[derive(Debug)]
struct Frames {
    max: u64,
    header: [u8; 14],
    have: usize,
    need: usize,
    /// Payload bytes of the current frame still to come.
    remaining: u64,
    /// Bytes of the current message so far (a data frame and its continuations).
    message: u64,
}

impl Frames {
    fn new(max: u64) -> Self {
        Self { max, header: [0; 14], have: 0, need: 2, remaining: 0, message: 0 }
    }

    fn feed(&mut self, mut data: &[u8]) -> Result<(), Fault> {
        while !data.is_empty() {
            if self.remaining > 0 {
                let take = self.remaining.min(data.len() as u64);
                self.remaining -= take;
                data = &data[take as usize..];
                continue;
            }
            let take = (self.need - self.have).min(data.len());
            self.header[self.have..self.have + take].copy_from_slice(&data[..take]);
            self.have += take;
            data = &data[take..];
            if self.have == 2 && self.need == 2 {
                let ext = match self.header[1] & 0x7f {
                    126 => 2,
                    127 => 8,
                    _ => 0,
                };
                let mask = if self.header[1] & 0x80 != 0 { 4 } else { 0 };
                self.need = 2 + ext + mask;
            }
            if self.have < self.need {
                continue;
            }
            let len = match self.header[1] & 0x7f {
                126 => u64::from(u16::from_be_bytes([self.header[2], self.header[3]])),
                127 => u64::from_be_bytes(self.header[2..10].try_into().expect("8 bytes")),
                n => u64::from(n),
            };
            let (fin, opcode) = (self.header[0] & 0x80 != 0, self.header[0] & 0x0f);
            if len > self.max {
                return Err(Fault::FrameTooLarge);
            }
            // Control frames (close, ping, pong) may come between a message's fragments.
            if opcode & 0x08 == 0 {
                self.message = if opcode == 0 { self.message.saturating_add(len) } else { len };
                if self.message > self.max {
                    return Err(Fault::MessageTooLarge);
                }
                if fin {
                    self.message = 0;
                }
            }
            self.remaining = len;
            self.have = 0;
            self.need = 2;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A masked client frame's header for a payload of `len`.
    fn header(fin: bool, opcode: u8, len: u64) -> Vec<u8> {
        let mut h = vec![if fin { 0x80 } else { 0 } | opcode];
        match len {
            0..=125 => h.push(0x80 | len as u8),
            126..=0xffff => {
                h.push(0x80 | 126);
                h.extend_from_slice(&(len as u16).to_be_bytes());
            }
            _ => {
                h.push(0x80 | 127);
                h.extend_from_slice(&len.to_be_bytes());
            }
        }
        h.extend_from_slice(&[1, 2, 3, 4]);
        h
    }

    fn frame(fin: bool, opcode: u8, len: usize) -> Vec<u8> {
        let mut f = header(fin, opcode, len as u64);
        f.resize(f.len() + len, b'x');
        f
    }

    #[test]
    fn frames_within_the_limit_pass_in_any_split_and_a_larger_one_is_stopped_at_its_header() {
        let mut stream = Vec::new();
        for f in
            [frame(true, 1, 10), frame(true, 2, 65_536), frame(true, 9, 0), frame(false, 1, 300), frame(true, 0, 200)]
        {
            stream.extend(f);
        }
        for split in [1, 2, 3, 7, 1000, stream.len()] {
            let mut frames = Frames::new(65_536);
            for piece in stream.chunks(split) {
                assert_eq!(frames.feed(piece), Ok(()), "split {split}");
            }
            assert_eq!((frames.have, frames.remaining), (0, 0));
        }
        // 15 MiB - 1 announced: stopped with only its header seen.
        let mut frames = Frames::new(65_536);
        assert_eq!(frames.feed(&header(true, 2, (15 << 20) - 1)), Err(Fault::FrameTooLarge));
        let mut frames = Frames::new(65_536);
        assert_eq!(frames.feed(&header(true, 2, 65_537)), Err(Fault::FrameTooLarge));
        // Fragments each within the limit, together over it.
        let mut frames = Frames::new(65_536);
        assert_eq!(frames.feed(&frame(false, 1, 40_000)), Ok(()));
        assert_eq!(frames.feed(&frame(true, 10, 4)), Ok(()), "a pong between fragments");
        assert_eq!(frames.feed(&header(true, 0, 30_000)), Err(Fault::MessageTooLarge));
    }

    #[test]
    fn the_handshake_ends_at_its_blank_line_and_is_bounded() {
        let mut h = Handshake::default();
        assert_eq!(h.feed(b"GET / HTTP/1.1\r\nHost: x\r\n\r", 1024), Ok(None));
        assert_eq!(h.feed(b"\n\x81\x80", 1024), Ok(Some(1)));
        // A CR alone, or a bare LF (httparse would end the request at LF LF): refused.
        let mut h = Handshake::default();
        assert_eq!(h.feed(b"GET / HTTP/1.1\r\n\r\r\n\r\nrest", 1024), Err(Fault::HandshakeMalformed));
        let mut h = Handshake::default();
        assert_eq!(h.feed(b"GET / HTTP/1.1\nHost: x\n\n", 1024), Err(Fault::HandshakeMalformed));
        let mut h = Handshake::default();
        assert_eq!(h.feed(&[b'a'; 2000], 1024), Err(Fault::HandshakeTooLarge));
    }

    #[test]
    fn faults_are_one_line_per_kind_per_second_with_a_count() {
        let lines = Arc::new(Mutex::new(Vec::<String>::new()));
        let l = lines.clone();
        let log = FaultLog {
            limits: Limits::default(),
            kinds: Mutex::new([(None, 0); FAULTS.len()]),
            totals: Default::default(),
            say: Box::new(move |s| l.lock().unwrap().push(s)),
        };
        let peer: SocketAddr = "10.0.0.9:4000".parse().unwrap();
        for _ in 0..5000 {
            log.fault(Fault::OverLimit, peer);
        }
        log.fault(Fault::FrameTooLarge, peer);
        log.flush();
        assert_eq!(lines.lock().unwrap().len(), 2, "{:?}", lines.lock().unwrap());
        // Back-date the last line: the count is said once the second is over.
        log.kinds.lock().unwrap()[Fault::OverLimit.index()].0 = Some(Instant::now() - FAULT_LINE_EVERY);
        log.flush();
        let all = lines.lock().unwrap().clone();
        assert_eq!(all.len(), 3, "{all:?}");
        assert!(all[0].contains("dropped the client 10.0.0.9:4000: 8 clients are connected"), "{}", all[0]);
        assert!(all[2].contains("dropped 4999 more clients") && all[2].contains("(5000 in all)"), "{}", all[2]);
        log.flush();
        assert_eq!(lines.lock().unwrap().len(), 3, "nothing new, nothing said");
    }
}
