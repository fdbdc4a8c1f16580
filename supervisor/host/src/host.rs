//! The host, measured during a run: a thread of the supervisor reads steal per core
//! (/proc/stat) and the run-queue wait of plant and controller (/proc/PID/schedstat) every
//! couple of milliseconds, so that each miss can be told apart as the loop's or the host's.

use std::fs;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{channel, Receiver};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

use serde::Serialize;
use tightloop::contract::monotonic_ns;

/// The two loop processes, for the host's record.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    Controller = 0,
    Plant = 1,
}

/// One reading of the host, taken by the supervisor every few milliseconds: steal on the
/// core of each loop process (from /proc/stat) and the time each process waited on its
/// run queue while runnable (from /proc/PID/schedstat), indexed by [`Role`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, serde::Deserialize)]
pub struct HostSample {
    pub t_ns: u64,
    pub steal_ns: [u64; 2],
    pub runq_wait_ns: [u64; 2],
}

/// How often the host is read.
pub const SAMPLE_INTERVAL: Duration = Duration::from_millis(2);

/// Steal of every core since boot, ns (/proc/stat counts it in clock ticks).
pub fn steal_per_core() -> Vec<u64> {
    let Ok(text) = fs::read_to_string("/proc/stat") else { return Vec::new() };
    parse_steal(&text, clock_tick_ns())
}

fn clock_tick_ns() -> u64 {
    // SAFETY: sysconf only reads a system value.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
    1_000_000_000 / u64::try_from(hz).ok().filter(|&h| h > 0).unwrap_or(100)
}

/// The steal column (the 8th value) of each `cpuN` line.
pub fn parse_steal(stat: &str, tick_ns: u64) -> Vec<u64> {
    let mut cores = Vec::new();
    for line in stat.lines() {
        let mut fields = line.split_ascii_whitespace();
        let Some(name) = fields.next() else { continue };
        let Some(index) = name.strip_prefix("cpu").and_then(|n| n.parse::<usize>().ok()) else { continue };
        let steal = fields.nth(7).and_then(|v| v.parse::<u64>().ok()).unwrap_or(0);
        if cores.len() <= index {
            cores.resize(index + 1, 0);
        }
        cores[index] = steal * tick_ns;
    }
    cores
}

/// Run-queue wait of a process's main thread so far, ns (the second field of schedstat).
pub fn runq_wait_ns(pid: u32) -> Option<u64> {
    let text = fs::read_to_string(format!("/proc/{pid}/schedstat")).ok()?;
    text.split_ascii_whitespace().nth(1)?.parse().ok()
}

/// The CPU a process last ran on (field 39 of /proc/PID/stat), for a plant the supervisor did
/// not pin itself.
pub fn last_cpu(pid: u32) -> Option<usize> {
    let text = fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // The command name (field 2) may hold spaces; count the fields after its closing paren.
    let rest = &text[text.rfind(')')? + 1..];
    rest.split_ascii_whitespace().nth(36)?.parse().ok()
}

/// Voluntary and involuntary context switches of a process so far.
pub fn context_switches(pid: u32) -> Option<(u64, u64)> {
    let text = fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let field = |name: &str| text.lines().find_map(|l| l.strip_prefix(name)).and_then(|v| v.trim().parse::<u64>().ok());
    Some((field("voluntary_ctxt_switches:")?, field("nonvoluntary_ctxt_switches:")?))
}

/// This process's peak resident set so far (VmHWM), bytes.
pub fn peak_rss_bytes() -> Option<u64> {
    let text = fs::read_to_string("/proc/self/status").ok()?;
    let kb: u64 =
        text.lines().find_map(|l| l.strip_prefix("VmHWM:"))?.trim().trim_end_matches("kB").trim().parse().ok()?;
    Some(kb * 1024)
}

/// The processes and cores the sampler watches, indexed by [`Role`].
#[derive(Debug, Clone, Copy)]
pub struct Watched {
    pub pids: [Option<u32>; 2],
    pub cores: [usize; 2],
    /// A hot-standby controller: its run-queue wait counts for the controller's role (the
    /// primary's stops growing once it is gone).
    pub standby: Option<u32>,
}

/// A running sampler: its readings come through a channel as they are taken, so that memory
/// does not grow with the run; `finish` stops it and hands over the last ones.
pub struct Sampler {
    stop: Arc<AtomicBool>,
    thread: JoinHandle<()>,
    rx: Receiver<HostSample>,
}

impl Sampler {
    pub fn start(watched: Watched) -> Self {
        let stop = Arc::new(AtomicBool::new(false));
        let flag = stop.clone();
        let (tx, rx) = channel();
        let thread = std::thread::spawn(move || {
            let tick = clock_tick_ns();
            let mut last = HostSample::default();
            let mut per_pid = [0u64; 3];
            loop {
                let stop = flag.load(Ordering::Relaxed);
                last = read(&watched, tick, &last, &mut per_pid);
                if tx.send(last).is_err() || stop {
                    return;
                }
                std::thread::sleep(SAMPLE_INTERVAL);
            }
        });
        Self { stop, thread, rx }
    }

    /// The readings taken since the last call.
    pub fn take(&self) -> impl Iterator<Item = HostSample> + '_ {
        self.rx.try_iter()
    }

    /// Stops the sampler after one last reading; returns the readings not yet taken.
    pub fn finish(self) -> Vec<HostSample> {
        self.stop.store(true, Ordering::Relaxed);
        let _ = self.thread.join();
        self.rx.try_iter().collect()
    }
}

/// One reading; a value that cannot be read keeps the previous reading's, so that a failed
/// read (or a process that is gone) never looks like a counter that jumped. `per_pid` holds
/// the last run-queue wait read of controller, plant and standby.
fn read(watched: &Watched, tick_ns: u64, previous: &HostSample, per_pid: &mut [u64; 3]) -> HostSample {
    let steal = fs::read_to_string("/proc/stat").map(|t| parse_steal(&t, tick_ns)).unwrap_or_default();
    let mut sample = HostSample { t_ns: monotonic_ns(), ..*previous };
    for (slot, pid) in [watched.pids[0], watched.pids[1], watched.standby].into_iter().enumerate() {
        if let Some(w) = pid.and_then(runq_wait_ns) {
            per_pid[slot] = w;
        }
    }
    for role in [Role::Controller, Role::Plant] {
        let i = role as usize;
        if let Some(&s) = steal.get(watched.cores[i]) {
            sample.steal_ns[i] = s;
        }
    }
    sample.runq_wait_ns = [per_pid[0] + per_pid[2], per_pid[1]];
    sample
}

/// The host's part of the report.
#[derive(Debug, Clone, Serialize)]
pub struct HostReport {
    /// Steal during the run on each loop core, ns, by core id.
    pub steal_ns: std::collections::BTreeMap<String, u64>,
    /// Steal as a fraction of the run's wall time, by core id.
    pub steal_fraction: std::collections::BTreeMap<String, f64>,
    /// Run-queue wait of each process during the run, ns.
    pub runq_wait_ns: std::collections::BTreeMap<String, u64>,
    /// Involuntary context switches of each process during its life.
    pub involuntary_switches: std::collections::BTreeMap<String, Option<u64>>,
    pub samples: usize,
    pub sample_interval_ns: u64,
}

impl HostReport {
    /// From the first and last of `samples` readings, on the loop processes' `cores`.
    pub fn of(
        first: Option<HostSample>,
        last: Option<HostSample>,
        samples: usize,
        cores: [usize; 2],
        switches: [Option<u64>; 2],
    ) -> Self {
        let (first, last) = (first.unwrap_or_default(), last.unwrap_or_default());
        let wall = last.t_ns.saturating_sub(first.t_ns).max(1) as f64;
        let mut report = HostReport {
            steal_ns: Default::default(),
            steal_fraction: Default::default(),
            runq_wait_ns: Default::default(),
            involuntary_switches: Default::default(),
            samples,
            sample_interval_ns: SAMPLE_INTERVAL.as_nanos() as u64,
        };
        for (role, name) in [(Role::Controller, "controller"), (Role::Plant, "plant")] {
            let i = role as usize;
            let core = cores[i].to_string();
            let steal = last.steal_ns[i].saturating_sub(first.steal_ns[i]);
            report.steal_ns.insert(core.clone(), steal);
            report.steal_fraction.insert(core, steal as f64 / wall);
            report.runq_wait_ns.insert(name.into(), last.runq_wait_ns[i].saturating_sub(first.runq_wait_ns[i]));
            report.involuntary_switches.insert(name.into(), switches[i]);
        }
        report
    }
}

/// What a process started elsewhere (an external plant) obtained, read from outside: the
/// same fields as the report a launched process prints, each saying it was observed. Its
/// main thread's core mask and policy, its locked memory, and whether it holds
/// /dev/cpu_dma_latency open (the value it wrote is not visible from outside).
pub fn observe_process(pid: u32) -> Option<serde_json::Value> {
    let status = fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let field = |name: &str| status.lines().find_map(|l| l.strip_prefix(name)).map(str::trim);
    let cpus = field("Cpus_allowed_list:").unwrap_or("?").to_owned();
    let single: Option<usize> = cpus.parse().ok();
    let pinning = match single {
        Some(_) => format!("ok (observed: allowed cpus {cpus})"),
        None => format!("not pinned (observed: allowed cpus {cpus})"),
    };
    // SAFETY: both calls only read another process's scheduling attributes.
    let (policy, priority) = unsafe {
        let mut param = libc::sched_param { sched_priority: 0 };
        let policy = libc::sched_getscheduler(pid as libc::pid_t);
        libc::sched_getparam(pid as libc::pid_t, &mut param);
        (policy, param.sched_priority)
    };
    let sched_fifo = match policy {
        libc::SCHED_FIFO => format!("ok (observed: priority {priority})"),
        libc::SCHED_RR => format!("SCHED_RR (observed: priority {priority})"),
        p if p < 0 => "unknown (observed: the policy could not be read)".to_owned(),
        _ => "not requested (observed: SCHED_OTHER)".to_owned(),
    };
    let locked_kb: u64 = field("VmLck:").and_then(|v| v.trim_end_matches("kB").trim().parse().ok()).unwrap_or(0);
    let mlockall = if locked_kb > 0 {
        format!("ok (observed: {locked_kb} kB locked)")
    } else {
        "none (observed: 0 kB locked)".to_owned()
    };
    let holds_qos = fs::read_dir(format!("/proc/{pid}/fd")).ok().is_some_and(|fds| {
        fds.flatten()
            .any(|fd| fs::read_link(fd.path()).is_ok_and(|t| t == std::path::Path::new("/dev/cpu_dma_latency")))
    });
    let pm_qos = if holds_qos {
        "held (observed: /dev/cpu_dma_latency open; its value is not visible)".to_owned()
    } else {
        "not held (observed)".to_owned()
    };
    Some(serde_json::json!({
        "role": "plant",
        "pid": pid,
        "comm": field("Name:").unwrap_or("?"),
        "observed": true,
        "core": single,
        "pinning": pinning,
        "sched_fifo": sched_fifo,
        "mlockall": mlockall,
        "pm_qos": pm_qos,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn steal_is_read_per_core_in_ns() {
        let stat = "cpu  29907 0 2890 9880 140 0 25 105 0 0\n\
                    cpu0 14675 0 1369 5322 33 0 7 55 0 0\n\
                    cpu1 15231 0 1520 4557 107 0 17 49 0 0\n\
                    intr 167844 0 0\n";
        assert_eq!(parse_steal(stat, 10_000_000), vec![550_000_000, 490_000_000]);
    }

    #[test]
    fn the_cpu_a_process_last_ran_on_is_a_cpu_of_this_machine() {
        let cpu = last_cpu(std::process::id()).expect("this process's stat");
        assert!(cpu < tightloop::realtime::online_cores());
    }

    #[test]
    fn this_process_has_a_run_queue_record() {
        assert!(runq_wait_ns(std::process::id()).is_some());
        assert!(context_switches(u32::MAX).is_none());
    }

    #[test]
    fn a_sleep_is_counted_as_a_voluntary_context_switch() {
        // This test's own thread: /proc/TID/status counts that task's switches.
        // SAFETY: gettid only reads this thread's id.
        let tid = unsafe { libc::gettid() } as u32;
        let (voluntary, involuntary) = context_switches(tid).expect("this thread's status");
        std::thread::sleep(Duration::from_millis(2));
        let (voluntary_after, involuntary_after) = context_switches(tid).unwrap();
        assert!(voluntary_after > voluntary, "a sleep blocks: {voluntary} -> {voluntary_after}");
        assert!(involuntary_after >= involuntary, "a counter: {involuntary} -> {involuntary_after}");
    }

    #[test]
    fn a_process_is_observed_from_outside_and_a_missing_one_is_none() {
        let me = observe_process(std::process::id()).expect("this process");
        assert_eq!(me["pid"], std::process::id());
        assert_eq!(me["observed"], true);
        for key in ["pinning", "sched_fifo", "mlockall", "pm_qos"] {
            assert!(me[key].as_str().is_some_and(|v| v.contains("observed")), "{key}: {me}");
        }
        // pid_max is at most 2^22: this pid is no process.
        assert!(observe_process(1 << 23).is_none());
    }
}
