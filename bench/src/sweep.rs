//! The payload-size sweep: a round trip of N bytes each way, 128 B to 4 MB (a camera frame,
//! a trajectory of poses), by transport. Both sides fill the N bytes they send (a producer
//! writes its frame: in the loaned sample for iceoryx2, in its own buffer for the others),
//! and read the sequence number at the start and the end of what they receive. What differs
//! is only how the bytes travel: iceoryx2 hands over the loaned sample in shared memory
//! (zero-copy), UDP and the Unix stream socket copy them into the kernel and out again, and
//! in-process hands the buffer to the other thread (zero-copy). UDP cannot carry a datagram
//! over 65 507 bytes: those rows say so instead of a time.

use std::io::{Read, Write};
use std::mem::MaybeUninit;
use std::net::UdpSocket;
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::Path;
use std::process::Command;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use serde::Serialize;
use tightloop::contract;

use crate::round_trip::{histogram, pin_current, Echo, RoundTripSettings};

/// The sizes swept, bytes.
pub const SIZES: [usize; 7] = [128, 1024, 8192, 65_536, 262_144, 1_048_576, 4_194_304];
/// The largest UDP payload over IPv4 (65 535 - 20 IP - 8 UDP).
pub const UDP_MAX: usize = 65_507;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum SweepTransport {
    /// iceoryx2 publish-subscribe of a [u8] slice, loaned and written in place.
    Iceoryx2Loan,
    /// UDP over loopback, one datagram each way.
    Udp,
    /// A Unix stream socket, non-blocking and polled (any size; the kernel copies each way).
    UnixStream,
    /// Two threads of one process handing the buffer over.
    InProcess,
}

impl SweepTransport {
    pub const ALL: [SweepTransport; 4] = [Self::Iceoryx2Loan, Self::Udp, Self::UnixStream, Self::InProcess];

    pub fn name(self) -> &'static str {
        match self {
            Self::Iceoryx2Loan => "iceoryx2-loan",
            Self::Udp => "udp",
            Self::UnixStream => "unix-stream",
            Self::InProcess => "in-process",
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct SweepRow {
    pub transport: SweepTransport,
    pub bytes: usize,
    pub round_trips: u64,
    pub p50_ns: Option<u64>,
    pub p90_ns: Option<u64>,
    pub p99_ns: Option<u64>,
    pub max_ns: Option<u64>,
    /// p50 over iceoryx2's p50 at the same size.
    pub p50_over_iceoryx2: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub note: Option<String>,
}

/// Round trips per size: enough for a p99 at small sizes, fewer where one takes milliseconds.
fn round_trips(bytes: usize, settings: &RoundTripSettings) -> (u64, u64) {
    let n = (settings.round_trips / 10).clamp(200, 20_000);
    match bytes {
        b if b >= 1 << 20 => (20, 300),
        b if b >= 1 << 18 => (50, 1_000),
        _ => (200, n),
    }
}

/// Writes the sequence number at both ends of a buffer the sender has filled.
fn stamp(buf: &mut [u8], k: u64) {
    let n = buf.len();
    buf[..8].copy_from_slice(&k.to_le_bytes());
    buf[n - 8..].copy_from_slice(&k.to_le_bytes());
}

/// The sequence number if both ends carry the same one.
fn read_stamp(buf: &[u8]) -> Option<u64> {
    let n = buf.len();
    let a = u64::from_le_bytes(buf[..8].try_into().ok()?);
    let b = u64::from_le_bytes(buf[n - 8..].try_into().ok()?);
    (a == b).then_some(a)
}

fn fill(buf: &mut [u8], k: u64) {
    buf.fill(k as u8);
    stamp(buf, k);
}

/// Fills a loaned sample in place (memset), then stamps it: every byte is written before
/// the sample is taken as initialised.
fn fill_loan(payload: &mut [MaybeUninit<u8>], k: u64) -> &mut [u8] {
    let n = payload.len();
    // SAFETY: write_bytes initialises all n bytes of the slice, so viewing it as [u8] after
    // is sound.
    let bytes = unsafe {
        std::ptr::write_bytes(payload.as_mut_ptr(), k as u8, n);
        std::slice::from_raw_parts_mut(payload.as_mut_ptr().cast::<u8>(), n)
    };
    stamp(bytes, k);
    bytes
}

/// Measures every transport at every size.
pub fn measure(settings: &RoundTripSettings, transports: &[SweepTransport]) -> anyhow::Result<Vec<SweepRow>> {
    let mut rows = Vec::new();
    for &t in transports {
        for &bytes in &SIZES {
            let (warmup, n) = round_trips(bytes, settings);
            if t == SweepTransport::Udp && bytes > UDP_MAX {
                rows.push(SweepRow {
                    transport: t,
                    bytes,
                    round_trips: 0,
                    p50_ns: None,
                    p90_ns: None,
                    p99_ns: None,
                    max_ns: None,
                    p50_over_iceoryx2: None,
                    note: Some(format!(
                        "over UDP's {UDP_MAX}-byte datagram limit: needs fragmenting by the application"
                    )),
                });
                continue;
            }
            let h = match t {
                SweepTransport::Iceoryx2Loan => iceoryx2_loan(settings, bytes, warmup, n)?,
                SweepTransport::Udp => udp(settings, bytes, warmup, n)?,
                SweepTransport::UnixStream => unix_stream(settings, bytes, warmup, n)?,
                SweepTransport::InProcess => in_process(settings, bytes, warmup, n)?,
            };
            rows.push(SweepRow {
                transport: t,
                bytes,
                round_trips: n,
                p50_ns: Some(h.value_at_quantile(0.5)),
                p90_ns: Some(h.value_at_quantile(0.9)),
                p99_ns: Some(h.value_at_quantile(0.99)),
                max_ns: Some(h.max()),
                p50_over_iceoryx2: None,
                note: None,
            });
        }
    }
    let zero_copy: Vec<(usize, u64)> = rows
        .iter()
        .filter(|r| r.transport == SweepTransport::Iceoryx2Loan)
        .filter_map(|r| Some((r.bytes, r.p50_ns?)))
        .collect();
    for r in &mut rows {
        if let (Some(p50), Some(&(_, base))) = (r.p50_ns, zero_copy.iter().find(|(b, _)| *b == r.bytes)) {
            r.p50_over_iceoryx2 = Some(p50 as f64 / base as f64);
        }
    }
    Ok(rows)
}

fn timed(
    warmup: u64,
    n: u64,
    mut once: impl FnMut(u64) -> anyhow::Result<()>,
) -> anyhow::Result<hdrhistogram::Histogram<u64>> {
    let mut h = histogram();
    for k in 0..warmup + n {
        let t0 = contract::monotonic_ns();
        once(k)?;
        if k >= warmup {
            h.record((contract::monotonic_ns() - t0).max(1))?;
        }
    }
    Ok(h)
}

fn spawn(settings: &RoundTripSettings, t: SweepTransport, address: &str, bytes: usize) -> anyhow::Result<Echo> {
    let mut cmd = Command::new(&settings.bench_exe);
    cmd.args(["sweep-echo", "--transport", t.name(), "--address", address, "--core", &settings.cores.1.to_string()]);
    cmd.args(["--bytes", &bytes.to_string()]);
    Echo::spawn(cmd)
}

const STALL: Duration = Duration::from_secs(10);
/// The sequence number that ends an echo.
const STOP_K: u64 = u64::MAX;

fn iceoryx2_loan(
    settings: &RoundTripSettings,
    bytes: usize,
    warmup: u64,
    n: u64,
) -> anyhow::Result<hdrhistogram::Histogram<u64>> {
    let prefix = format!("{}-sweep-{bytes}", settings.prefix);
    let node = contract::node("sweep-ping").map_err(|e| anyhow::anyhow!("{e}"))?;
    let (publisher, subscriber) =
        contract::ports::bare::slices(&node, &format!("{prefix}/ping"), &format!("{prefix}/pong"), bytes)?;
    let echo = spawn(settings, SweepTransport::Iceoryx2Loan, &prefix, bytes)?;
    let send = |k: u64| -> anyhow::Result<()> {
        let mut sample = publisher.loan_slice_uninit(bytes)?;
        fill_loan(sample.payload_mut(), k);
        // SAFETY: fill_loan wrote every byte.
        unsafe { sample.assume_init() }.send()?;
        Ok(())
    };
    let h = timed(warmup, n, |k| {
        send(k)?;
        let since = Instant::now();
        loop {
            if let Some(sample) = subscriber.receive()? {
                if read_stamp(sample.payload()) == Some(k) {
                    return Ok(());
                }
            }
            std::hint::spin_loop();
            if since.elapsed() > STALL {
                bail!("iceoryx2-loan {bytes} B: no answer to {k}");
            }
        }
    })?;
    send(STOP_K)?;
    echo.finish(Duration::from_secs(5))?;
    Ok(h)
}

fn udp(
    settings: &RoundTripSettings,
    bytes: usize,
    warmup: u64,
    n: u64,
) -> anyhow::Result<hdrhistogram::Histogram<u64>> {
    let socket = UdpSocket::bind("127.0.0.1:0")?;
    set_buffers(&socket, bytes);
    let echo = spawn(settings, SweepTransport::Udp, &socket.local_addr()?.to_string(), bytes)?;
    let peer: std::net::SocketAddr = echo.ready.trim().parse().context("the echo's UDP address")?;
    socket.connect(peer)?;
    socket.set_nonblocking(true)?;
    let (mut out, mut inbuf) = (vec![0u8; bytes], vec![0u8; bytes]);
    let h = timed(warmup, n, |k| {
        fill(&mut out, k);
        socket.send(&out)?;
        let since = Instant::now();
        loop {
            match socket.recv(&mut inbuf) {
                Ok(got) if got == bytes && read_stamp(&inbuf) == Some(k) => return Ok(()),
                Ok(_) => {}
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => std::hint::spin_loop(),
                Err(e) => return Err(e.into()),
            }
            if since.elapsed() > STALL {
                bail!("udp {bytes} B: no answer to {k} (a datagram dropped?)");
            }
        }
    })?;
    fill(&mut out, STOP_K);
    socket.send(&out)?;
    echo.finish(Duration::from_secs(5))?;
    Ok(h)
}

/// Socket buffers big enough for two payloads (the kernel caps them at its maximum).
fn set_buffers(socket: &impl std::os::fd::AsRawFd, bytes: usize) {
    let size = (2 * bytes + 4096).min(i32::MAX as usize) as libc::c_int;
    for opt in [libc::SO_SNDBUF, libc::SO_RCVBUF] {
        // SAFETY: a valid socket descriptor and a c_int option value of the right size.
        unsafe {
            libc::setsockopt(
                socket.as_raw_fd(),
                libc::SOL_SOCKET,
                opt,
                (&size as *const libc::c_int).cast(),
                std::mem::size_of::<libc::c_int>() as libc::socklen_t,
            );
        }
    }
}

/// read_exact and write_all on a non-blocking stream, polling (as the other rows do).
fn poll_read_exact(stream: &mut UnixStream, mut buf: &mut [u8]) -> anyhow::Result<()> {
    let since = Instant::now();
    while !buf.is_empty() {
        match stream.read(buf) {
            Ok(0) => bail!("the peer closed the stream"),
            Ok(n) => buf = &mut buf[n..],
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => std::hint::spin_loop(),
            Err(e) => return Err(e.into()),
        }
        anyhow::ensure!(since.elapsed() < STALL, "unix-stream: no data for {STALL:?}");
    }
    Ok(())
}

fn poll_write_all(stream: &mut UnixStream, mut buf: &[u8]) -> anyhow::Result<()> {
    let since = Instant::now();
    while !buf.is_empty() {
        match stream.write(buf) {
            Ok(n) => buf = &buf[n..],
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => std::hint::spin_loop(),
            Err(e) => return Err(e.into()),
        }
        anyhow::ensure!(since.elapsed() < STALL, "unix-stream: the peer read nothing for {STALL:?}");
    }
    Ok(())
}

fn unix_stream(
    settings: &RoundTripSettings,
    bytes: usize,
    warmup: u64,
    n: u64,
) -> anyhow::Result<hdrhistogram::Histogram<u64>> {
    let dir = settings.work.join(format!("sweep-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir)?;
    let path = dir.join("sweep.sock");
    let listener = UnixListener::bind(&path)?;
    let echo = spawn(settings, SweepTransport::UnixStream, &path.display().to_string(), bytes)?;
    let (mut stream, _) = listener.accept()?;
    set_buffers(&stream, bytes);
    stream.set_nonblocking(true)?;
    let (mut out, mut inbuf) = (vec![0u8; bytes], vec![0u8; bytes]);
    let h = timed(warmup, n, |k| {
        fill(&mut out, k);
        poll_write_all(&mut stream, &out)?;
        poll_read_exact(&mut stream, &mut inbuf)?;
        anyhow::ensure!(read_stamp(&inbuf) == Some(k), "unix-stream {bytes} B: answer out of sequence at {k}");
        Ok(())
    })?;
    fill(&mut out, STOP_K);
    poll_write_all(&mut stream, &out)?;
    echo.finish(Duration::from_secs(5))?;
    let _ = std::fs::remove_dir_all(&dir);
    Ok(h)
}

fn in_process(
    settings: &RoundTripSettings,
    bytes: usize,
    warmup: u64,
    n: u64,
) -> anyhow::Result<hdrhistogram::Histogram<u64>> {
    // Two slots, each a buffer and the sequence number that says it is full; the buffers
    // stay where they are, and the number hands them over.
    struct Slot {
        k: AtomicU64,
        buf: std::cell::UnsafeCell<Vec<u8>>,
    }
    // SAFETY: a slot's buffer is written only by the side that owns it until it stores k
    // (Release), and read by the other side only after it loads that k (Acquire).
    unsafe impl Sync for Slot {}
    let slot = || Arc::new(Slot { k: AtomicU64::new(u64::MAX - 1), buf: std::cell::UnsafeCell::new(vec![0u8; bytes]) });
    let (ping, pong) = (slot(), slot());
    let (p2, q2) = (ping.clone(), pong.clone());
    let core = settings.cores.1;
    let echo = std::thread::spawn(move || -> anyhow::Result<()> {
        pin_current(core)?;
        let mut next = 0u64;
        loop {
            let k = p2.k.load(Ordering::Acquire);
            if k == STOP_K {
                return Ok(());
            }
            if k != next {
                std::hint::spin_loop();
                continue;
            }
            // SAFETY: see Slot.
            let got = read_stamp(unsafe { &*p2.buf.get() });
            anyhow::ensure!(got == Some(k), "in-process {bytes} B: a torn buffer at {k}");
            fill(unsafe { &mut *q2.buf.get() }, k);
            q2.k.store(k, Ordering::Release);
            next += 1;
        }
    });
    pin_current(settings.cores.0)?;
    let h = timed(warmup, n, |k| {
        // SAFETY: see Slot; the echo has answered k - 1, so it no longer reads this buffer.
        fill(unsafe { &mut *ping.buf.get() }, k);
        ping.k.store(k, Ordering::Release);
        let since = Instant::now();
        while pong.k.load(Ordering::Acquire) != k {
            std::hint::spin_loop();
            if since.elapsed() > STALL {
                bail!("in-process {bytes} B: no answer to {k}");
            }
        }
        let got = read_stamp(unsafe { &*pong.buf.get() });
        anyhow::ensure!(got == Some(k), "in-process {bytes} B: a torn answer at {k}");
        Ok(())
    });
    ping.k.store(STOP_K, Ordering::Release);
    echo.join().map_err(|_| anyhow::anyhow!("the in-process echo panicked"))??;
    h
}

/// The echo side of a sweep row (a child process pinned to `core`).
pub fn echo(t: SweepTransport, address: &str, bytes: usize, core: usize) -> anyhow::Result<()> {
    pin_current(core)?;
    contract::quiet_logs();
    match t {
        SweepTransport::Iceoryx2Loan => {
            let node = contract::node("sweep-pong").map_err(|e| anyhow::anyhow!("{e}"))?;
            let (publisher, subscriber) =
                contract::ports::bare::slices(&node, &format!("{address}/pong"), &format!("{address}/ping"), bytes)?;
            println!("ready");
            loop {
                let Some(sample) = subscriber.receive()? else {
                    std::hint::spin_loop();
                    continue;
                };
                let Some(k) = read_stamp(sample.payload()) else { bail!("a torn sample") };
                drop(sample);
                if k == STOP_K {
                    return Ok(());
                }
                let mut answer = publisher.loan_slice_uninit(bytes)?;
                fill_loan(answer.payload_mut(), k);
                // SAFETY: fill_loan wrote every byte.
                unsafe { answer.assume_init() }.send()?;
            }
        }
        SweepTransport::Udp => {
            let socket = UdpSocket::bind("127.0.0.1:0")?;
            set_buffers(&socket, bytes);
            socket.connect(address)?;
            socket.set_nonblocking(true)?;
            println!("{}", socket.local_addr()?);
            let (mut inbuf, mut out) = (vec![0u8; bytes], vec![0u8; bytes]);
            loop {
                match socket.recv(&mut inbuf) {
                    Ok(got) if got == bytes => {
                        let Some(k) = read_stamp(&inbuf) else { bail!("a torn datagram") };
                        if k == STOP_K {
                            return Ok(());
                        }
                        fill(&mut out, k);
                        socket.send(&out)?;
                    }
                    Ok(_) => {}
                    Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => std::hint::spin_loop(),
                    Err(e) => return Err(e.into()),
                }
            }
        }
        SweepTransport::UnixStream => {
            let mut stream = UnixStream::connect(Path::new(address))?;
            set_buffers(&stream, bytes);
            stream.set_nonblocking(true)?;
            println!("connected");
            let (mut inbuf, mut out) = (vec![0u8; bytes], vec![0u8; bytes]);
            loop {
                // Idle between rows is fine: the stall limit only bounds one message.
                poll_read_exact(&mut stream, &mut inbuf)?;
                let Some(k) = read_stamp(&inbuf) else { bail!("a torn message") };
                if k == STOP_K {
                    return Ok(());
                }
                fill(&mut out, k);
                poll_write_all(&mut stream, &out)?;
            }
        }
        SweepTransport::InProcess => bail!("in-process has no echo process"),
    }
}
