//! A tracefs instance of the run's own, read on a thread of the supervisor: the kernel
//! writes the events into per-CPU ring buffers (bounded, `BUFFER_KB` per CPU) and this thread
//! drains them every few milliseconds, digests them and hands the samples over a channel.
//! Nothing runs on the loop's path but the tracepoints themselves.

use std::fs;
use std::io::{ErrorKind, Read};
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{channel, Receiver};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

use serde::Serialize;

use crate::digest::{Digest, LoopTask};
use crate::parse::{parse, RawEvent};
use crate::raw::{decode_page, Formats};
use crate::sample::{KernelSample, Policy};

/// The kernel's ring buffer per traced CPU, KiB.
const BUFFER_KB: u32 = 4096;
/// The buffer of each CPU the record does not trace, KiB (the kernel's minimum is a page).
const UNTRACED_BUFFER_KB: u32 = 8;
/// How often the reader drains the buffers.
const READ_EVERY: Duration = Duration::from_millis(5);
/// The events read: (subsystem, event, filter on the loop's pids).
const EVENTS: [(&str, &str, Filter); 17] = [
    ("sched", "sched_switch", Filter::None),
    ("sched", "sched_waking", Filter::Pid),
    ("timer", "hrtimer_start", Filter::CommonPid),
    ("timer", "hrtimer_expire_entry", Filter::None),
    ("irq", "irq_handler_entry", Filter::None),
    ("irq", "irq_handler_exit", Filter::None),
    ("irq", "softirq_entry", Filter::None),
    ("irq", "softirq_exit", Filter::None),
    ("irq_vectors", "local_timer_entry", Filter::None),
    ("irq_vectors", "local_timer_exit", Filter::None),
    ("irq_vectors", "reschedule_entry", Filter::None),
    ("irq_vectors", "reschedule_exit", Filter::None),
    ("irq_vectors", "call_function_single_entry", Filter::None),
    ("irq_vectors", "call_function_single_exit", Filter::None),
    ("exceptions", "page_fault_user", Filter::CommonPid),
    ("irq_vectors", "irq_work_entry", Filter::None),
    ("irq_vectors", "irq_work_exit", Filter::None),
];

/// Followed in a program observed from its start: the threads it creates.
const NEW_TASKS: (&str, &str) = ("task", "task_newtask");
/// A sleep's return to user space: where a program that sleeps on a timer reads its clock.
const SLEEP_RETURNS: [(&str, &str); 2] = [("syscalls", "sys_exit_clock_nanosleep"), ("syscalls", "sys_exit_nanosleep")];

#[derive(Clone, Copy)]
enum Filter {
    None,
    Pid,
    CommonPid,
}

/// How the record is read off the kernel's buffers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Reader {
    /// The binary pages of each CPU's `trace_pipe_raw`, decoded here: the kernel only copies.
    #[default]
    Binary,
    /// `trace_pipe`'s text, which the kernel formats event by event on the cores it reads
    /// from (the loop's, on two cores): kept to measure what the binary reader saves.
    Text,
}

/// Whether the kernel's record could be opened for a run, and why not.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
#[serde(tag = "status", rename_all = "snake_case")]
pub enum Status {
    Available {
        tracefs: String,
        instance: String,
        cpus: Vec<u32>,
        events: Vec<String>,
        missing_events: Vec<String>,
        reader: Reader,
        /// Why the binary reader could not be used, where it was asked for and the text one
        /// read instead.
        #[serde(skip_serializing_if = "Option::is_none")]
        reader_fallback: Option<String>,
    },
    Unavailable {
        reason: String,
    },
}

/// Where tracefs is mounted, mounting it where it is not (as root).
pub fn tracefs_root() -> Result<PathBuf, String> {
    for dir in ["/sys/kernel/tracing", "/sys/kernel/debug/tracing"] {
        match fs::metadata(Path::new(dir).join("instances")) {
            Ok(m) if m.is_dir() => return Ok(PathBuf::from(dir)),
            Err(e) if e.kind() == ErrorKind::PermissionDenied => {
                return Err(format!(
                    "tracefs at {dir} is not open to this user: {e} (root is needed to open the kernel's record)"
                ))
            }
            _ => {}
        }
    }
    let dir = Path::new("/sys/kernel/tracing");
    if !dir.is_dir() {
        return Err("this kernel has no /sys/kernel/tracing (tracefs not built in)".into());
    }
    let (source, target, fstype) = (c"nodev", c"/sys/kernel/tracing", c"tracefs");
    // SAFETY: all three are valid NUL-terminated strings; no data argument.
    let rc = unsafe { libc::mount(source.as_ptr(), target.as_ptr(), fstype.as_ptr(), 0, std::ptr::null()) };
    if rc != 0 {
        let e = std::io::Error::last_os_error();
        return Err(format!("tracefs is not mounted and mounting it at /sys/kernel/tracing failed: {e} (root, or CAP_SYS_ADMIN, is needed)"));
    }
    Ok(dir.to_owned())
}

/// Sees every event of the record, in time order, on the reader thread, before the digest
/// does: `tightloop observe` builds its cycles from them.
pub type Tap = Box<dyn FnMut(&RawEvent) + Send>;

/// What a record follows and how it is read.
pub struct Setup<'a> {
    pub tasks: &'a [LoopTask],
    pub cpus: &'a [u32],
    pub reader: Reader,
    /// Follow the threads the tasks create, too. The pid filters are then left off (a new
    /// thread's id is not known when they are written): the record holds the wake-ups and
    /// timers of every task on `cpus`, and the digest keeps those of the followed ones.
    pub follow_children: bool,
    /// Record each return from clock_nanosleep and nanosleep too (the binary reader only).
    pub sleep_returns: bool,
    pub tap: Option<Tap>,
}

/// What a record's end gives: the samples made since the last take, and the reader
/// thread's time on CPU over the whole record (the kernel's formatting of text included).
#[derive(Debug, Default)]
pub struct Finished {
    pub samples: Vec<KernelSample>,
    pub reader_cpu_ns: u64,
}

pub struct Tracer {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<u64>>,
    rx: Receiver<KernelSample>,
    instance: PathBuf,
    status: Status,
}

/// tracefs's CPU mask: hex 32-bit words, the highest first, separated by commas.
fn cpumask(cpus: &[u32]) -> Result<String, String> {
    let top = cpus.iter().copied().max().ok_or("no CPU to trace")?;
    let mut words = vec![0u32; top as usize / 32 + 1];
    for &c in cpus {
        words[c as usize / 32] |= 1 << (c % 32);
    }
    Ok(words.iter().rev().map(|w| format!("{w:08x}")).collect::<Vec<_>>().join(","))
}

fn write(path: &Path, value: &str) -> Result<(), String> {
    fs::write(path, value).map_err(|e| format!("writing {value:?} to {}: {e}", path.display()))
}

/// Linux's SCHED_DEADLINE (include/uapi/linux/sched.h), which the libc crate does not name.
const SCHED_DEADLINE: i32 = 6;

fn policy_of(pid: u32) -> Option<(Policy, i32)> {
    let pid = i32::try_from(pid).ok()?;
    // SAFETY: both calls only read the scheduling settings of another process.
    let policy = unsafe { libc::sched_getscheduler(pid) };
    let mut param = libc::sched_param { sched_priority: 0 };
    // SAFETY: as above, into a parameter struct we own.
    if policy < 0 || unsafe { libc::sched_getparam(pid, &mut param) } != 0 {
        return None;
    }
    let policy = match policy & !libc::SCHED_RESET_ON_FORK {
        libc::SCHED_FIFO => Policy::Fifo,
        libc::SCHED_RR => Policy::Rr,
        SCHED_DEADLINE => Policy::Deadline,
        _ => return None,
    };
    Some((policy, param.sched_priority))
}

/// Instances of supervisors that are gone (a killed run) are removed.
fn remove_stale(root: &Path) {
    let Ok(entries) = fs::read_dir(root.join("instances")) else { return };
    for entry in entries.flatten() {
        let name = entry.file_name();
        let Some(pid) = name.to_str().and_then(|n| n.strip_prefix("tightloop-")).and_then(|p| p.split('-').next())
        else {
            continue;
        };
        if !Path::new("/proc").join(pid).exists() {
            let _ = fs::remove_dir(entry.path());
        }
    }
}

/// Can this process open the kernel's record? Opens one of its own pid on CPU 0 for a
/// moment and says what it found (the `kernel_evidence` a run's report would carry).
pub fn probe() -> Status {
    let me = LoopTask { role: crate::sample::Role::Controller, pid: std::process::id() };
    match Tracer::start(&[me], &[0], Reader::Binary) {
        Ok(t) => {
            let status = t.status().clone();
            drop(t.finish());
            status
        }
        Err(reason) => Status::Unavailable { reason },
    }
}

/// Where the reader thread reads from.
enum Source {
    Text(fs::File),
    Binary(Binary),
}

/// Each traced CPU's `trace_pipe_raw`, and the decoders of the enabled events.
struct Binary {
    cpus: Vec<(u32, fs::File)>,
    formats: Formats,
    page_size: usize,
}

fn binary_source(instance: &Path, events: &[String], cpus: &[u32]) -> Result<Binary, String> {
    let enabled: Vec<(&str, &str)> = events.iter().filter_map(|e| e.split_once(':')).collect();
    let formats = Formats::load(&instance.join("events"), &enabled)?;
    let files = cpus
        .iter()
        .map(|&cpu| {
            let path = instance.join("per_cpu").join(format!("cpu{cpu}")).join("trace_pipe_raw");
            let file = fs::OpenOptions::new()
                .read(true)
                .custom_flags(libc::O_NONBLOCK)
                .open(&path)
                .map_err(|e| format!("opening {}: {e}", path.display()))?;
            Ok((cpu, file))
        })
        .collect::<Result<Vec<_>, String>>()?;
    // SAFETY: sysconf only reads a system constant.
    let page_size = usize::try_from(unsafe { libc::sysconf(libc::_SC_PAGESIZE) }).unwrap_or(4096).max(4096);
    // Since Linux 6.8 the buffer's pages (sub-buffers) may be larger than a memory page, and a
    // read must take a whole one: a part would be decoded as a page of its own.
    let subbuf = fs::read_to_string(instance.join("buffer_subbuf_size_kb"))
        .ok()
        .and_then(|s| s.trim().parse::<usize>().ok())
        .map_or(0, |kb| kb * 1024);
    let page_size = page_size.max(subbuf);
    Ok(Binary { cpus: files, formats, page_size })
}

fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: clock_gettime writes the timespec it is given.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// Events of a CPU may still be committed this long after their stamp (an interrupt that
/// began before the read): the merge of the CPUs' streams waits for them. A commit held up
/// longer (an interrupt of over 1 ms between the kernel's reserve and commit) reaches the
/// digest after later events of the other CPU: out of order, and rare.
const COMMIT_MARGIN_NS: u64 = 1_000_000;

/// The reader thread: drains the buffers every [`READ_EVERY`], digests the events in time
/// order and sends the samples on, until `stop` (then drains once more).
fn read_record(source: Source, sink: Sink, stop: &AtomicBool, tx: &std::sync::mpsc::Sender<KernelSample>) -> u64 {
    drain_until_stopped(source, sink, stop, tx);
    // The kernel formats trace_pipe's text inside this thread's reads: its time on CPU is
    // what reading the record cost, the kernel's share included.
    thread_cpu_ns()
}

/// This thread's time on CPU so far, ns.
fn thread_cpu_ns() -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: clock_gettime writes the timespec it is given.
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// Where the events go: the tap first (if any), then the digest.
struct Sink {
    digest: Digest,
    tap: Option<Tap>,
}

impl Sink {
    fn push(&mut self, e: RawEvent) {
        if let Some(tap) = self.tap.as_mut() {
            tap(&e);
        }
        self.digest.push(e);
    }
}

fn drain_until_stopped(source: Source, mut sink: Sink, stop: &AtomicBool, tx: &std::sync::mpsc::Sender<KernelSample>) {
    let mut text = TextLines::default();
    let mut binary_pending: Vec<RawEvent> = Vec::new();
    let (mut source, mut page) = (source, Vec::new());
    loop {
        let stopping = stop.load(Ordering::Relaxed);
        match &mut source {
            Source::Text(pipe) => text.drain(pipe, &mut sink),
            Source::Binary(b) => {
                page.resize(b.page_size, 0);
                // Every CPU is read to its end after this instant: what is older is all here
                // (but for commits in flight), so it can be handed on in time order.
                let drained_from = monotonic_ns();
                for (cpu, file) in &mut b.cpus {
                    loop {
                        match file.read(&mut page) {
                            Ok(0) => break,
                            Ok(n) => decode_page(&page[..n], *cpu, &b.formats, &mut binary_pending),
                            Err(e) if e.kind() == ErrorKind::Interrupted => continue,
                            Err(_) => break, // WouldBlock: caught up
                        }
                    }
                }
                // Each CPU's events are in order; the CPUs' streams are merged by stamp
                // (stable: a lost-events mark stays before its CPU's page).
                binary_pending.sort_by_key(|e| e.t_ns);
                let ready = if stopping {
                    binary_pending.len()
                } else {
                    let upto = drained_from.saturating_sub(COMMIT_MARGIN_NS);
                    binary_pending.partition_point(|e| e.t_ns <= upto)
                };
                for e in binary_pending.drain(..ready) {
                    sink.push(e);
                }
            }
        }
        sink.digest.progress();
        for s in sink.digest.take() {
            if tx.send(s).is_err() {
                return;
            }
        }
        if stopping {
            return;
        }
        std::thread::sleep(READ_EVERY);
    }
}

/// `trace_pipe`'s text, split into lines and parsed.
#[derive(Default)]
struct TextLines {
    line: Vec<u8>,
}

impl TextLines {
    fn drain(&mut self, pipe: &mut fs::File, sink: &mut Sink) {
        // Small reads: the kernel formats each read's text in one go, on a loop core.
        let mut buf = [0u8; 8 << 10];
        loop {
            match pipe.read(&mut buf) {
                Ok(0) => break,
                Ok(n) => {
                    for &b in &buf[..n] {
                        if b == b'\n' {
                            if let Some(e) = std::str::from_utf8(&self.line).ok().and_then(parse) {
                                sink.push(e);
                            }
                            self.line.clear();
                        } else if self.line.len() < 4096 {
                            self.line.push(b);
                        }
                    }
                }
                Err(e) if e.kind() == ErrorKind::Interrupted => continue,
                Err(_) => break, // WouldBlock: caught up
            }
        }
    }
}

impl Tracer {
    /// Opens a record of `cpus` that follows `tasks`, read the way `reader` says; Err says why
    /// it cannot be opened.
    pub fn start(tasks: &[LoopTask], cpus: &[u32], reader: Reader) -> Result<Tracer, String> {
        Self::start_with(Setup { tasks, cpus, reader, follow_children: false, sleep_returns: false, tap: None })
    }

    /// Opens a record as `setup` says; Err says why it cannot be opened.
    pub fn start_with(setup: Setup) -> Result<Tracer, String> {
        let Setup { tasks, cpus, reader, follow_children, sleep_returns, tap } = setup;
        let root = tracefs_root()?;
        remove_stale(&root);
        static RUNS: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
        let name = format!("tightloop-{}-{}", std::process::id(), RUNS.fetch_add(1, Ordering::Relaxed));
        let instance = root.join("instances").join(&name);
        fs::create_dir(&instance).map_err(|e| {
            format!(
                "cannot create a tracefs instance at {}: {e} (root is needed to open the kernel's record)",
                instance.display()
            )
        })?;
        let remove = |why: String| {
            let _ = fs::remove_dir(&instance);
            why
        };
        let setup = || -> Result<(Vec<String>, Vec<String>), String> {
            write(&instance.join("trace_clock"), "mono")?;
            write(&instance.join("tracing_cpumask"), &cpumask(cpus)?)?;
            // The instance's buffers are per CPU: small for the CPUs not traced, BUFFER_KB for
            // the loop's.
            write(&instance.join("buffer_size_kb"), &UNTRACED_BUFFER_KB.to_string())?;
            for cpu in cpus {
                let path = instance.join("per_cpu").join(format!("cpu{cpu}")).join("buffer_size_kb");
                write(&path, &BUFFER_KB.to_string())?;
            }
            let pids = |key: &str| tasks.iter().map(|t| format!("{key} == {}", t.pid)).collect::<Vec<_>>().join(" || ");
            let (mut enabled, mut missing) = (Vec::new(), Vec::new());
            let follow = follow_children.then_some((NEW_TASKS.0, NEW_TASKS.1, Filter::None));
            let returns = SLEEP_RETURNS.iter().filter(|_| sleep_returns).map(|&(s, e)| (s, e, Filter::CommonPid));
            for (system, event, filter) in EVENTS.into_iter().chain(follow).chain(returns) {
                let dir = instance.join("events").join(system).join(event);
                if !dir.is_dir() {
                    missing.push(format!("{system}:{event}"));
                    continue;
                }
                match filter {
                    _ if follow_children => {}
                    Filter::None => {}
                    Filter::Pid => write(&dir.join("filter"), &pids("pid"))?,
                    Filter::CommonPid => write(&dir.join("filter"), &pids("common_pid"))?,
                }
                write(&dir.join("enable"), "1")?;
                enabled.push(format!("{system}:{event}"));
            }
            if !enabled.iter().any(|e| e == "sched:sched_switch") {
                return Err("the kernel has no sched:sched_switch event".into());
            }
            write(&instance.join("tracing_on"), "1")?;
            Ok((enabled, missing))
        };
        let (events, missing_events) = setup().map_err(remove)?;
        // The binary pages where they can be decoded (every enabled event's format read),
        // else the text, and the report says why.
        let (source, fallback) = match reader {
            Reader::Text => (None, None),
            Reader::Binary => match binary_source(&instance, &events, cpus) {
                Ok(source) => (Some(source), None),
                Err(why) => (None, Some(why)),
            },
        };
        let source = match source {
            Some(binary) => Source::Binary(binary),
            None => Source::Text(
                fs::OpenOptions::new()
                    .read(true)
                    .custom_flags(libc::O_NONBLOCK)
                    .open(instance.join("trace_pipe"))
                    .map_err(|e| remove(format!("opening {}: {e}", instance.join("trace_pipe").display())))?,
            ),
        };
        let reader = match source {
            Source::Binary(_) => Reader::Binary,
            Source::Text(_) => Reader::Text,
        };
        let stop = Arc::new(AtomicBool::new(false));
        let flag = stop.clone();
        let (tx, rx) = channel();
        let mut digest = Digest::new(tasks, Box::new(policy_of));
        if follow_children {
            digest = digest.follow_children();
        }
        let sink = Sink { digest, tap };
        let thread = std::thread::Builder::new()
            .name("kernel-record".into())
            .spawn(move || read_record(source, sink, &flag, &tx))
            .map_err(|e| remove(format!("starting the reader thread: {e}")))?;
        let status = Status::Available {
            tracefs: root.display().to_string(),
            instance: name,
            cpus: cpus.to_vec(),
            events,
            missing_events,
            reader,
            reader_fallback: fallback,
        };
        Ok(Tracer { stop, thread: Some(thread), rx, instance, status })
    }

    pub fn status(&self) -> &Status {
        &self.status
    }

    /// The samples made since the last call.
    pub fn take(&self) -> impl Iterator<Item = KernelSample> + '_ {
        self.rx.try_iter()
    }

    /// Drains the buffers a last time, stops the reader and removes the instance: the last
    /// samples, and what reading the record cost.
    pub fn finish(mut self) -> Finished {
        self.stop.store(true, Ordering::Relaxed);
        let reader_cpu_ns = self.thread.take().and_then(|t| t.join().ok()).unwrap_or(0);
        let samples = self.rx.try_iter().collect();
        let _ = fs::write(self.instance.join("tracing_on"), "0");
        let _ = fs::remove_dir(&self.instance);
        Finished { samples, reader_cpu_ns }
    }
}

impl Drop for Tracer {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        let _ = fs::remove_dir(&self.instance);
    }
}

#[cfg(test)]
mod tests {
    use super::cpumask;

    #[test]
    fn the_cpu_mask_is_written_in_32_bit_words_the_highest_first() {
        assert_eq!(cpumask(&[0, 1]).unwrap(), "00000003");
        assert_eq!(cpumask(&[1, 33]).unwrap(), "00000002,00000002");
        assert_eq!(cpumask(&[70]).unwrap(), "00000040,00000000,00000000");
        assert!(cpumask(&[]).is_err());
    }
}
