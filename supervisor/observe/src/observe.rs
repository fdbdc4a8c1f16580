//! `tightloop observe`: a program nobody here wrote, watched through the kernel's record
//! alone. The record's reader thread rebuilds each followed thread's cycles (the tap); this
//! loop judges them, keeps a bounded window of the record and of the host's counters, and
//! explains each episode of bad cycles once the record has come past it.

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::fs;
use std::io::{BufWriter, Write};
use std::path::PathBuf;
use std::process::{Child, Command};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{channel, Receiver};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use serde::Serialize;
use tightloop::contract::monotonic_ns;
use tightloop_kernel::{KernelSample, LoopTask, Reader, Role, Setup, Status, Tracer};
use tightloop_record::measure::fmt_ns;
use tightloop_run::accounting::Explanation;

use crate::account::{Episode, Judgement, ThreadAccount, ThreadReport};
use crate::cycles::{Cycle, CycleBuilder, Wake};
use crate::explain::{explain, HostReading};

/// The most threads followed (a program that spawns without end is followed in its first).
const MAX_THREADS: usize = 256;
/// Threads whose run-queue wait the host sampler reads.
const SAMPLED_THREADS: usize = 32;
/// Episodes kept in the report; the rest are counted.
pub const KEPT_EPISODES: usize = 200;
/// How much of the record and the host's readings is kept for explaining episodes.
const WINDOW_NS: u64 = 20_000_000_000;
/// An episode is explained once the record is complete this far past its end.
const SETTLE_NS: u64 = 20_000_000;
const HOST_EVERY: Duration = Duration::from_millis(2);
const TICK: Duration = Duration::from_millis(50);

/// What to watch.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Target {
    /// A running process: all its threads, and those it creates from now on.
    Pid(u32),
    /// One thread.
    Tid(u32),
    /// A program launched here and followed from its first instruction, its threads with it.
    Launch(Vec<String>),
}

#[derive(Debug, Clone)]
pub struct ObserveOptions {
    pub target: Target,
    pub judgement: Judgement,
    /// End after this long (else when the target ends, or on Ctrl-C).
    pub seconds: Option<f64>,
    pub out: PathBuf,
    /// Also write every cycle to DIR/cycles.csv.
    pub cycles_csv: bool,
    pub quiet: bool,
}

/// Who was watched.
#[derive(Debug, Clone, Serialize)]
pub struct TargetReport {
    pub pid: Option<u32>,
    pub tid: Option<u32>,
    pub command: Option<Vec<String>>,
    /// The launched program's exit status, where it ended by itself.
    pub exit_code: Option<i32>,
    /// The signal that ended it, where one did (a crash; or observe's own SIGKILL when the
    /// observation ended first, then `stopped_by_observe`).
    pub exit_signal: Option<i32>,
    pub stopped_by_observe: bool,
}

/// The kernel record's own account of itself.
#[derive(Debug, Clone, Serialize)]
pub struct RecordReport {
    pub status: Status,
    pub events: u64,
    /// Events the kernel's buffer dropped: cycles across a loss are not rebuilt.
    pub lost: u64,
    /// The record's reader thread's time on CPU.
    pub reader_cpu_ns: u64,
    /// Times a followed thread was seen running (an event of its own) with no switch to it in
    /// the record: the record's holes (this VM's kernel drops some switches). Those cycles
    /// run from their first event, an upper bound of their wake-up latency.
    pub unseen_switch_ins: u64,
}

/// A task named as the culprit of bad cycles, and how many.
#[derive(Debug, Clone, Serialize)]
pub struct CulpritCount {
    /// As it was named when it held a thread off longest (a task may rename itself, or
    /// change its policy, while observed).
    pub culprit: String,
    pub longest_ns: u64,
    pub pid: u32,
    pub bad_cycles: u64,
    pub episodes: u64,
}

/// observe.json.
#[derive(Debug, Clone, Serialize)]
pub struct ObserveReport {
    pub target: TargetReport,
    pub judgement: Judgement,
    pub seconds: f64,
    pub cpus: Vec<u32>,
    /// Every thread that had cycles, the busiest first.
    pub threads: Vec<ThreadReport>,
    pub bad_cycles: u64,
    /// Bad cycles of episodes explained by nothing.
    pub unexplained_bad_cycles: u64,
    pub bad_cycles_by_explanation: BTreeMap<Explanation, u64>,
    pub culprits: Vec<CulpritCount>,
    pub episodes_total: u64,
    pub episodes: Vec<Episode>,
    pub kernel_record: RecordReport,
    /// Cycles of threads beyond the most followed (256 lines), not judged.
    pub cycles_not_followed: u64,
    /// This observer's own time on CPU (all its threads), against the target's cores.
    pub observer_cpu_ns: u64,
}

fn gettid() -> u32 {
    // SAFETY: gettid has no arguments and cannot fail.
    unsafe { libc::gettid() as u32 }
}

fn process_cpu_ns() -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: clock_gettime writes the timespec it is given.
    unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// The CPUs online, from /sys (e.g. "0-1,4").
fn online_cpus() -> Vec<u32> {
    let text = fs::read_to_string("/sys/devices/system/cpu/online").unwrap_or_default();
    let mut cpus = Vec::new();
    for part in text.trim().split(',').filter(|p| !p.is_empty()) {
        let (a, b) = part.split_once('-').unwrap_or((part, part));
        if let (Ok(a), Ok(b)) = (a.parse::<u32>(), b.parse::<u32>()) {
            cpus.extend(a..=b.min(a + 4095));
        }
    }
    if cpus.is_empty() {
        let n = std::thread::available_parallelism().map_or(1, |n| n.get()) as u32;
        cpus.extend(0..n);
    }
    cpus
}

fn threads_of(pid: u32) -> anyhow::Result<Vec<u32>> {
    let dir = format!("/proc/{pid}/task");
    let mut tids: Vec<u32> = fs::read_dir(&dir)
        .with_context(|| format!("no process {pid} to observe ({dir})"))?
        .flatten()
        .filter_map(|e| e.file_name().to_str()?.parse().ok())
        .collect();
    tids.sort_unstable();
    Ok(tids)
}

fn comm_of(tid: u32) -> String {
    fs::read_to_string(format!("/proc/{tid}/comm")).map(|s| s.trim().to_owned()).unwrap_or_default()
}

/// Reads steal and the followed threads' run-queue waits every [`HOST_EVERY`].
fn host_sampler(
    tids: Arc<Mutex<Vec<u32>>>,
    stop: Arc<AtomicBool>,
) -> (Receiver<HostReading>, std::thread::JoinHandle<()>) {
    let (tx, rx) = channel();
    let thread = std::thread::spawn(move || {
        while !stop.load(Ordering::Relaxed) {
            let followed: Vec<u32> = tids.lock().map(|t| t.clone()).unwrap_or_default();
            let reading = HostReading {
                t_ns: monotonic_ns(),
                steal_ns: tightloop_host::host::steal_per_core(),
                runq_wait_ns: followed
                    .iter()
                    .filter_map(|&t| tightloop_host::host::runq_wait_ns(t).map(|w| (t, w)))
                    .collect(),
            };
            if tx.send(reading).is_err() {
                return;
            }
            std::thread::sleep(HOST_EVERY);
        }
    });
    (rx, thread)
}

/// The program to launch, started from a thread of its own that the record follows from
/// before the fork: its threads are followed from their first instruction.
struct Launcher {
    tid: u32,
    go: std::sync::mpsc::Sender<()>,
    child: Receiver<std::io::Result<Child>>,
}

impl Launcher {
    fn new(command: &[String]) -> Self {
        let (go, go_rx) = channel::<()>();
        let (child_tx, child) = channel();
        let (tid_tx, tid_rx) = channel();
        let command = command.to_vec();
        std::thread::spawn(move || {
            let _ = tid_tx.send(gettid());
            if go_rx.recv().is_ok() {
                // A process group of its own, so that stopping it stops what it started too.
                use std::os::unix::process::CommandExt;
                let _ = child_tx.send(Command::new(&command[0]).args(&command[1..]).process_group(0).spawn());
            }
        });
        let tid = tid_rx.recv().unwrap_or(0);
        Self { tid, go, child }
    }

    fn start(self) -> anyhow::Result<Child> {
        self.go.send(()).context("the launcher thread is gone")?;
        self.child.recv().context("the launcher thread is gone")?.context("launching the program to observe")
    }
}

/// The launched program, stopped with its process group whenever observe leaves (its end, an
/// error, a panic) before the program did.
struct ChildGuard(Option<Child>);

impl ChildGuard {
    fn try_wait(&mut self) -> std::io::Result<Option<std::process::ExitStatus>> {
        match self.0.as_mut() {
            Some(c) => {
                let status = c.try_wait()?;
                if status.is_some() {
                    self.0 = None; // reaped: nothing left to stop
                }
                Ok(status)
            }
            None => Ok(None),
        }
    }
}

impl Drop for ChildGuard {
    fn drop(&mut self) {
        if let Some(mut c) = self.0.take() {
            if let Ok(pid) = i32::try_from(c.id()) {
                // SAFETY: kill only sends a signal, here to the child's own process group.
                unsafe { libc::kill(-pid, libc::SIGKILL) };
            }
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// The process is there and not a zombie (an exited process its parent has not reaped).
fn alive(pid: u32) -> bool {
    match fs::read_to_string(format!("/proc/{pid}/stat")) {
        Ok(stat) => {
            stat.rfind(')').and_then(|i| stat[i + 1..].split_whitespace().next()).is_some_and(|state| state != "Z")
        }
        Err(_) => false,
    }
}

#[derive(Default)]
struct Episodes {
    kept: Vec<Episode>,
    total: u64,
    by_explanation: BTreeMap<Explanation, u64>,
    by_thread: HashMap<(u32, Wake), BTreeMap<Explanation, u64>>,
    culprits: BTreeMap<u32, CulpritCount>,
}

impl Episodes {
    fn add(&mut self, e: Episode) {
        self.total += 1;
        let bad = e.bad_cycles();
        *self.by_explanation.entry(e.explanation).or_default() += bad;
        *self.by_thread.entry((e.tid, e.wake)).or_default().entry(e.explanation).or_default() += bad;
        let preempted = e.kernel.filter(|_| e.explanation == Explanation::Preempted);
        if let Some((c, held)) = preempted.and_then(|k| Some((k.culprit?, k.culprit_ns))) {
            let line = self.culprits.entry(c.pid).or_insert_with(|| CulpritCount {
                culprit: c.describe(),
                longest_ns: held,
                pid: c.pid,
                bad_cycles: 0,
                episodes: 0,
            });
            if held > line.longest_ns {
                (line.culprit, line.longest_ns) = (c.describe(), held);
            }
            line.bad_cycles += bad;
            line.episodes += 1;
        }
        if self.kept.len() < KEPT_EPISODES {
            self.kept.push(e);
        }
    }
}

/// The state of one observation, fed by the record.
struct Observation {
    judgement: Judgement,
    excluded: Vec<u32>,
    accounts: Vec<ThreadAccount>,
    comms: HashMap<u32, String>,
    waiting: Vec<Episode>,
    episodes: Episodes,
    kernel: VecDeque<KernelSample>,
    /// The record is kept from here on (older samples were dropped from the window).
    kept_from_ns: u64,
    record_ns: u64,
    events: u64,
    lost: u64,
    host: VecDeque<HostReading>,
    csv: Option<BufWriter<fs::File>>,
    not_followed: u64,
}

impl Observation {
    fn take_cycle(&mut self, c: Cycle) -> anyhow::Result<()> {
        if self.excluded.contains(&c.tid) {
            return Ok(());
        }
        if let Some(w) = self.csv.as_mut() {
            let wake = match c.wake {
                Wake::Timer => "timer",
                Wake::Woken => "woken",
            };
            writeln!(
                w,
                "{},{wake},{},{},{},{},{},{},{},{},{},{},{}",
                c.tid,
                c.due_ns,
                c.fired_ns,
                c.woken_ns,
                c.running_ns,
                c.returned_ns.unwrap_or(0),
                c.end_ns,
                c.latency_ns(),
                c.on_cpu_ns,
                c.preempted_ns,
                c.blocked_ns,
                c.cpu
            )
            .context("writing cycles.csv")?;
        }
        let i = match self.accounts.iter().position(|a| a.tid == c.tid && a.wake == c.wake) {
            Some(i) => i,
            None if self.accounts.len() < MAX_THREADS => {
                self.comms.entry(c.tid).or_insert_with(|| comm_of(c.tid));
                self.accounts.push(ThreadAccount::new(c.tid, c.wake, &self.judgement));
                self.accounts.len() - 1
            }
            None => {
                self.not_followed += 1;
                return Ok(());
            }
        };
        self.accounts[i].push(c, &mut self.waiting);
        Ok(())
    }

    fn take_kernel(&mut self, s: KernelSample) {
        if let KernelSample::Progress { t_ns, events, lost, .. } = s {
            self.record_ns = t_ns;
            (self.events, self.lost) = (events, lost);
            return;
        }
        self.kernel.push_back(s);
    }

    /// Explains the episodes the record has come past (all of them when `all`), and drops
    /// what is older than the window.
    fn settle(&mut self, all: bool) {
        if !self.waiting.is_empty() {
            // The window as one slice, without a copy: the record is read in place.
            let kernel: &[KernelSample] = self.kernel.make_contiguous();
            let mut still = Vec::new();
            for mut e in std::mem::take(&mut self.waiting) {
                if !all && e.end_ns.saturating_add(SETTLE_NS) > self.record_ns {
                    still.push(e);
                    continue;
                }
                let account = self.accounts.iter().find(|a| a.tid == e.tid && a.wake == e.wake);
                let period = account.and_then(|a| a.period_ns().or(a.deadline_ns())).unwrap_or(1_000_000);
                // The record's evidence counts only where all of the window is still kept.
                let complete = e.end_ns <= self.record_ns && e.start_ns.saturating_sub(period) >= self.kept_from_ns;
                explain(&mut e, period, kernel, Some(complete), &self.host);
                self.episodes.add(e);
            }
            self.waiting = still;
        }
        let horizon = self.record_ns.saturating_sub(WINDOW_NS);
        while self.kernel.front().is_some_and(|s| s.end_ns() < horizon) {
            self.kernel.pop_front();
            self.kept_from_ns = self.kept_from_ns.max(horizon);
        }
        while self.host.len() > 2 && self.host[1].t_ns < horizon {
            self.host.pop_front();
        }
    }

    fn status_line(&self, elapsed: f64) -> String {
        let cycles: u64 = self.accounts.iter().map(|a| a.cycles).sum();
        let late: u64 = self.accounts.iter().map(|a| a.late).sum();
        let skipped: u64 = self.accounts.iter().map(|a| a.skipped).sum();
        let worst = self.accounts.iter().map(|a| a.latency().max()).max().unwrap_or(0);
        format!(
            "observe {elapsed:.0} s: {} threads, {cycles} cycles, {late} late, {skipped} skipped, worst wake-up {}",
            self.accounts.len(),
            fmt_ns(worst)
        )
    }
}

/// Watches the target until it ends, `seconds` pass or `stop()` says so; writes
/// DIR/observe.json (and DIR/cycles.csv) and returns the report.
pub fn observe(opts: &ObserveOptions, stop: &dyn Fn() -> bool) -> anyhow::Result<ObserveReport> {
    fs::create_dir_all(&opts.out).with_context(|| format!("creating {}", opts.out.display()))?;
    let (tids, follow, launcher, watched_pid) = match &opts.target {
        Target::Pid(pid) => (threads_of(*pid)?, true, None, Some(*pid)),
        Target::Tid(tid) => {
            if !PathBuf::from(format!("/proc/{tid}")).exists() {
                bail!("no thread {tid} to observe (/proc/{tid})");
            }
            (vec![*tid], false, None, Some(*tid))
        }
        Target::Launch(cmd) => {
            if cmd.is_empty() {
                bail!("nothing to observe: give --pid, --tid, or a program after --");
            }
            let launcher = Launcher::new(cmd);
            (vec![launcher.tid], true, Some(launcher), None)
        }
    };
    let cpus = online_cpus();
    let tasks: Vec<LoopTask> = tids.iter().map(|&pid| LoopTask { role: Role::Observed, pid }).collect();
    let builder = Arc::new(Mutex::new(CycleBuilder::new(&tids, MAX_THREADS)));
    let (cycle_tx, cycle_rx) = channel::<Cycle>();
    let tap_builder = builder.clone();
    let tap = Box::new(move |e: &tightloop_kernel::RawEvent| {
        if let Ok(mut b) = tap_builder.lock() {
            b.push(e);
            for c in b.take() {
                let _ = cycle_tx.send(c);
            }
        }
    });
    let tracer = Tracer::start_with(Setup {
        tasks: &tasks,
        cpus: &cpus,
        reader: Reader::Binary,
        follow_children: follow,
        sleep_returns: true,
        tap: Some(tap),
    })
    .map_err(|why| anyhow::anyhow!("the kernel's record cannot be opened: {why}"))?;
    let status = tracer.status().clone();
    let excluded: Vec<u32> = launcher.as_ref().map(|l| vec![l.tid]).unwrap_or_default();
    let sampled = Arc::new(Mutex::new(tids.clone()));
    let stop_host = Arc::new(AtomicBool::new(false));
    let (host_rx, host_thread) = host_sampler(sampled.clone(), stop_host.clone());
    let mut child = match launcher {
        Some(l) => Some(ChildGuard(Some(l.start()?))),
        None => None,
    };
    let csv = if opts.cycles_csv {
        let path = opts.out.join("cycles.csv");
        let mut w = BufWriter::new(fs::File::create(&path).with_context(|| format!("creating {}", path.display()))?);
        writeln!(
            w,
            "tid,wake,due_ns,fired_ns,woken_ns,running_ns,returned_ns,end_ns,latency_ns,on_cpu_ns,preempted_ns,blocked_ns,cpu"
        )?;
        Some(w)
    } else {
        None
    };
    let mut o = Observation {
        judgement: opts.judgement,
        excluded,
        accounts: Vec::new(),
        comms: HashMap::new(),
        waiting: Vec::new(),
        episodes: Episodes::default(),
        kernel: VecDeque::new(),
        kept_from_ns: 0,
        record_ns: 0,
        events: 0,
        lost: 0,
        host: VecDeque::new(),
        csv,
        not_followed: 0,
    };
    let started = Instant::now();
    let cpu_before = process_cpu_ns();
    let (mut exit_code, mut exit_signal) = (None, None);
    let mut last_line = Instant::now();
    loop {
        std::thread::sleep(TICK);
        for c in cycle_rx.try_iter() {
            o.take_cycle(c)?;
        }
        for s in tracer.take() {
            o.take_kernel(s);
        }
        o.host.extend(host_rx.try_iter());
        if let Ok(b) = builder.lock() {
            let followed: Vec<u32> = b.tids().filter(|t| !o.excluded.contains(t)).take(SAMPLED_THREADS).collect();
            if let Ok(mut s) = sampled.lock() {
                *s = followed;
            }
        }
        o.settle(false);
        let elapsed = started.elapsed().as_secs_f64();
        if !opts.quiet && last_line.elapsed() >= Duration::from_secs(1) {
            eprintln!("{}", o.status_line(elapsed));
            last_line = Instant::now();
        }
        if let Some(c) = child.as_mut() {
            if let Some(status) = c.try_wait().context("waiting for the observed program")? {
                use std::os::unix::process::ExitStatusExt;
                (exit_code, exit_signal) = (status.code(), status.signal());
                break;
            }
        }
        if watched_pid.is_some_and(|p| !alive(p)) {
            break;
        }
        if opts.seconds.is_some_and(|s| elapsed >= s) || stop() {
            break;
        }
    }
    let seconds = started.elapsed().as_secs_f64();
    // The last events: the record drained once more, its cycles taken in their order, then
    // each thread's last cycle finished.
    let end_ns = monotonic_ns();
    let finished = tracer.finish();
    for c in cycle_rx.try_iter() {
        o.take_cycle(c)?;
    }
    let mut holes: HashMap<u32, u64> = HashMap::new();
    if let Ok(mut b) = builder.lock() {
        b.finish(end_ns);
        for c in b.take().collect::<Vec<_>>() {
            o.take_cycle(c)?;
        }
        holes.extend(b.holes());
    }
    for s in finished.samples {
        o.take_kernel(s);
    }
    stop_host.store(true, Ordering::Relaxed);
    let _ = host_thread.join();
    o.host.extend(host_rx.try_iter());
    let observer_cpu_ns = process_cpu_ns().saturating_sub(cpu_before);
    // Ended by time or Ctrl-C: the launched program (its whole process group) is stopped.
    let stopped_by_observe = exit_code.is_none() && exit_signal.is_none() && child.is_some();
    drop(child);
    let mut closed = Vec::new();
    for a in &mut o.accounts {
        a.finish(&mut closed);
    }
    o.waiting.extend(closed);
    o.settle(true);
    if let Some(mut w) = o.csv.take() {
        w.flush().context("writing cycles.csv")?;
    }
    let mut threads: Vec<ThreadReport> = o
        .accounts
        .iter()
        .map(|a| {
            let comm = o.comms.get(&a.tid).cloned().unwrap_or_default();
            let by = o.episodes.by_thread.get(&(a.tid, a.wake)).cloned().unwrap_or_default();
            a.report(&comm, by, holes.get(&a.tid).copied().unwrap_or(0))
        })
        .collect();
    threads.sort_by_key(|t| (std::cmp::Reverse(t.cycles), t.tid));
    let bad_cycles = o.episodes.by_explanation.values().sum();
    let mut culprits: Vec<CulpritCount> = o.episodes.culprits.into_values().collect();
    culprits.sort_by_key(|c| std::cmp::Reverse(c.bad_cycles));
    let report = ObserveReport {
        target: TargetReport {
            pid: match &opts.target {
                Target::Pid(p) => Some(*p),
                _ => None,
            },
            tid: match &opts.target {
                Target::Tid(t) => Some(*t),
                _ => None,
            },
            command: match &opts.target {
                Target::Launch(c) => Some(c.clone()),
                _ => None,
            },
            exit_code,
            exit_signal,
            stopped_by_observe,
        },
        judgement: opts.judgement,
        seconds,
        cpus,
        threads,
        bad_cycles,
        unexplained_bad_cycles: o.episodes.by_explanation.get(&Explanation::None).copied().unwrap_or(0),
        bad_cycles_by_explanation: o.episodes.by_explanation,
        culprits,
        episodes_total: o.episodes.total,
        episodes: o.episodes.kept,
        kernel_record: RecordReport {
            status,
            events: o.events,
            lost: o.lost,
            reader_cpu_ns: finished.reader_cpu_ns,
            unseen_switch_ins: holes.values().sum(),
        },
        observer_cpu_ns,
        cycles_not_followed: o.not_followed,
    };
    let path = opts.out.join("observe.json");
    fs::write(&path, serde_json::to_vec_pretty(&report)?).with_context(|| format!("writing {}", path.display()))?;
    Ok(report)
}

/// The report for a person: one line per thread with cycles, then the causes.
pub fn summary(r: &ObserveReport) -> String {
    let mut s = String::new();
    s.push_str(&format!(
        "{:>7}  {:<16} {:>5} {:>9} {:>8} {:>9} {:>9} {:>9} {:>9} {:>6} {:>6} {:>7}\n",
        "tid", "comm", "wake", "period", "cycles", "p50", "p99", "p99.9", "max", "late", "skip", ">thr"
    ));
    for t in &r.threads {
        let wake = match t.wake {
            Wake::Timer => "timer",
            Wake::Woken => "woken",
        };
        s.push_str(&format!(
            "{:>7}  {:<16} {:>5} {:>9} {:>8} {:>9} {:>9} {:>9} {:>9} {:>6} {:>6} {:>7}\n",
            t.tid,
            t.comm,
            wake,
            t.period_ns.map(fmt_ns).unwrap_or_else(|| "-".into()),
            t.cycles,
            fmt_ns(t.latency_ns.p50),
            fmt_ns(t.latency_ns.p99),
            fmt_ns(t.latency_ns.p999),
            fmt_ns(t.latency_ns.max),
            t.late,
            t.skipped,
            t.over_threshold
        ));
    }
    s.push_str(&format!("bad cycles: {} in {} episodes", r.bad_cycles, r.episodes_total));
    if !r.bad_cycles_by_explanation.is_empty() {
        let parts: Vec<String> = r
            .bad_cycles_by_explanation
            .iter()
            .map(|(x, n)| {
                format!(
                    "{} {n}",
                    serde_json::to_value(x).ok().and_then(|v| v.as_str().map(str::to_owned)).unwrap_or_default()
                )
            })
            .collect();
        s.push_str(&format!(" ({})", parts.join(", ")));
    }
    s.push('\n');
    for c in r.culprits.iter().take(5) {
        s.push_str(&format!("culprit: {} took {} bad cycles in {} episodes\n", c.culprit, c.bad_cycles, c.episodes));
    }
    if r.kernel_record.lost > 0 {
        s.push_str(&format!(
            "the kernel's buffer dropped {} events: cycles across a loss are not rebuilt\n",
            r.kernel_record.lost
        ));
    }
    s
}
