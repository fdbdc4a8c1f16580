//! `tightloop doctor`: is this host ready for a real-time loop? Facts read from the system
//! (kernel, clocksource, idle driver, isolation, limits, virtualization, steal), then
//! measurements: an osnoise-style gap sampler on each loop core alone and on both at once,
//! and an absolute-deadline wake-up test of each pacing. From these, a verdict per rate.

use std::fs;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context};
use hdrhistogram::Histogram;
use serde::{Deserialize, Serialize};
use tightloop::contract::monotonic_ns;
use tightloop::scenario::DeadlineBudget;

use crate::host;
use tightloop_record::measure::{fmt_ns, histogram, percentiles};

/// The rates the verdict covers.
pub const RATES_HZ: [u32; 4] = [1_000, 2_000, 5_000, 10_000];
/// A clock read this much later than the one before is a gap: the CPU was taken away.
const GAP_THRESHOLD_NS: u64 = 10_000;

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CoreNoise {
    pub core: usize,
    /// Share of the sampled time lost in gaps over the threshold.
    pub stolen_fraction: f64,
    pub max_gap_ns: u64,
    pub gaps_over_1ms: u64,
    pub gaps: u64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct WakeUpTest {
    pub pacing: String,
    pub rate_hz: u32,
    pub p50_ns: u64,
    pub p99_ns: u64,
    pub max_ns: u64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RateVerdict {
    pub hz: u32,
    /// `holds`, `marginal` or `cannot_hold`.
    pub verdict: String,
    pub reason: String,
    /// The miss ratio the host's own gaps predict for the loop at this rate under the default
    /// settings (sleep pacing, predictive wait): see [`blocking_misses`].
    #[serde(default)]
    pub predicted_miss_ratio: f64,
    /// The same for `--wait event`: the controller's answer also waits for an event wake-up.
    #[serde(default)]
    pub predicted_miss_ratio_event: f64,
    /// What the gaps would cost a loop that spins on both cores: every gap over half a period
    /// costs the cycles it covers (the verdict's rule, and the upper bound).
    #[serde(default)]
    pub predicted_miss_ratio_spinning: f64,
    /// The loop's path from its ideal start to the torque sent, ns, that the default's
    /// prediction used: the plant's wake-up p50 (sleep pacing) and the answer of a controller
    /// already spinning when the state comes.
    #[serde(default)]
    pub loop_path_ns: u64,
}

/// A predictive controller is awake and spinning when the state comes, so it answers in the
/// contract's busy round trip (`bench round-trip`: 2.0-4.0 µs p50 on this project's VM) and
/// its step (under 1 µs): 5 µs, rounded up.
pub const PREDICTIVE_ANSWER_NS: u64 = 5_000;

/// The cycles a gap of g ns costs a loop of period T whose path from its ideal start kT to the
/// torque sent takes L: cycle k misses when the gap begins before kT + L (the torque not yet
/// sent) and ends after (k+1)T (its deadline), so over a gap's uniformly placed start the
/// expected misses are max(0, g + L - T) / T. A loop that sleeps between cycles loses nothing to
/// a gap shorter than its slack T - L, however often a spinning sampler sees one.
pub fn blocking_misses(gaps: &[u64], period_ns: u64, path_ns: u64) -> f64 {
    gaps.iter().map(|&g| (g + path_ns).saturating_sub(period_ns)).sum::<u64>() as f64 / period_ns.max(1) as f64
}

/// One idle state of one core (/sys/devices/system/cpu/cpuN/cpuidle/stateM).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct IdleState {
    pub core: usize,
    pub name: String,
    /// Exit latency the driver declares, µs.
    pub latency_us: u64,
    /// Times entered since boot.
    pub usage: u64,
    pub disabled: bool,
}

/// An interrupt that fired on a loop core since boot.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LoopCoreIrq {
    pub irq: String,
    pub name: String,
    /// Count per loop core, in `loop_cores` order.
    pub counts: Vec<u64>,
}

/// Event wake-up latency: a thread on the plant's core stamps the time and writes to a pipe,
/// a thread blocked on it on the controller's core reads it (the controller's event wait).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct WakeLatency {
    /// "without PM QoS" or "PM QoS at 0 µs".
    pub setting: String,
    pub p50_ns: u64,
    pub p99_ns: u64,
    pub max_ns: u64,
    pub samples: u64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Doctor {
    pub kernel: String,
    pub realtime_kernel: bool,
    pub clocksource: String,
    pub cpuidle_driver: String,
    pub governor: String,
    pub isolcpus: String,
    pub nohz_full: String,
    pub cores: usize,
    /// The cores the loop uses (controller, plant) and their SMT siblings.
    pub loop_cores: Vec<usize>,
    pub smt_siblings: Vec<String>,
    pub sched_rt_runtime_us: Option<i64>,
    pub rlimit_rtprio: String,
    pub rlimit_memlock: String,
    pub can_sched_fifo: bool,
    pub can_mlockall: bool,
    pub virtualization: String,
    /// Steal since boot as a share of uptime, per core.
    pub steal_since_boot: Vec<f64>,
    pub seconds: f64,
    /// The gap sampler on each loop core while the other is idle.
    pub noise_alone: Vec<CoreNoise>,
    /// The gap sampler on both loop cores at once (what a loop of two spinning processes sees).
    pub noise: Vec<CoreNoise>,
    pub wake_up: Vec<WakeUpTest>,
    /// The cores' idle states and what PM QoS allows now (µs; 2e9 is no request held).
    #[serde(default)]
    pub idle_states: Vec<IdleState>,
    #[serde(default)]
    pub pm_qos_cpu_dma_latency_us: Option<i32>,
    /// Interrupts and kernel threads bound to the loop's cores.
    #[serde(default)]
    pub loop_core_irqs: Vec<LoopCoreIrq>,
    #[serde(default)]
    pub loop_core_kthreads: Vec<String>,
    /// Event wake-up latency across the loop's cores, without and with PM QoS held at 0.
    #[serde(default)]
    pub wake_latency: Vec<WakeLatency>,
    /// Why the wake-up latency with PM QoS could not be measured (None: it was).
    #[serde(default)]
    pub pm_qos_refused: Option<String>,
    /// Whether the kernel's record (tracefs) can be opened, and why not.
    #[serde(default)]
    pub kernel_record: String,
    pub rates: Vec<RateVerdict>,
    /// The boot this was measured in (`run` trusts a saved doctor report of the same boot).
    pub boot_id: String,
}

fn read(path: &str) -> String {
    fs::read_to_string(path).map(|s| s.trim().to_owned()).unwrap_or_else(|_| "unknown".to_owned())
}

fn rlimit(resource: libc::__rlimit_resource_t) -> String {
    let mut r = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
    // SAFETY: getrlimit writes into the struct we own.
    if unsafe { libc::getrlimit(resource, &mut r) } != 0 {
        return "unknown".into();
    }
    let show = |v: libc::rlim_t| if v == libc::RLIM_INFINITY { "unlimited".to_owned() } else { v.to_string() };
    format!("{} (max {})", show(r.rlim_cur), show(r.rlim_max))
}

/// Tries SCHED_FIFO on a throwaway thread.
fn can_sched_fifo() -> bool {
    std::thread::spawn(|| {
        let param = libc::sched_param { sched_priority: 1 };
        // SAFETY: plain syscall on the calling thread with a valid parameter struct.
        unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) == 0 }
    })
    .join()
    .unwrap_or(false)
}

fn can_mlockall() -> bool {
    // SAFETY: mlockall/munlockall only change the paging of this process.
    unsafe {
        let ok = libc::mlockall(libc::MCL_CURRENT) == 0;
        libc::munlockall();
        ok
    }
}

fn virtualization() -> String {
    let cpuinfo = fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let flag = cpuinfo.lines().any(|l| l.starts_with("flags") && l.split_whitespace().any(|f| f == "hypervisor"));
    let hv = read("/sys/hypervisor/type");
    let vendor = read("/sys/class/dmi/id/sys_vendor");
    match (flag, hv.as_str()) {
        (false, "unknown") => "none detected".into(),
        (_, "unknown") => format!("virtual machine (cpu flag hypervisor; vendor {vendor})"),
        (_, kind) => format!("virtual machine ({kind}; vendor {vendor})"),
    }
}

fn steal_since_boot() -> Vec<f64> {
    let uptime: f64 = read("/proc/uptime").split_whitespace().next().and_then(|v| v.parse().ok()).unwrap_or(0.0);
    host::steal_per_core().iter().map(|&ns| if uptime > 0.0 { ns as f64 / 1e9 / uptime } else { 0.0 }).collect()
}

/// Spins on the clock on `core` for `seconds`, recording every gap over the threshold.
fn sample_gaps(core: usize, seconds: f64) -> anyhow::Result<(CoreNoise, Vec<u64>)> {
    let handle = std::thread::spawn(move || -> Result<(CoreNoise, Vec<u64>), String> {
        tightloop::realtime::pin_current_thread(core)?;
        // The figures count every gap; only the list kept for the per-rate cost is capped
        // (keeping the longest gaps, which cost the most).
        let mut gaps = Vec::with_capacity(100_000);
        let (mut lost, mut count, mut over_1ms, mut longest) = (0u64, 0u64, 0u64, 0u64);
        let start = monotonic_ns();
        let end = start + (seconds * 1e9) as u64;
        let mut last = start;
        while last < end {
            let now = monotonic_ns();
            let gap = now - last;
            if gap > GAP_THRESHOLD_NS {
                lost += gap;
                count += 1;
                over_1ms += u64::from(gap > 1_000_000);
                longest = longest.max(gap);
                if gaps.len() < gaps.capacity() {
                    gaps.push(gap);
                } else if let Some(min) = gaps.iter_mut().min() {
                    *min = (*min).max(gap);
                }
            }
            last = now;
        }
        let noise = CoreNoise {
            core,
            stolen_fraction: lost as f64 / (last - start) as f64,
            max_gap_ns: longest,
            gaps_over_1ms: over_1ms,
            gaps: count,
        };
        Ok((noise, gaps))
    });
    handle.join().map_err(|_| anyhow::anyhow!("the gap sampler panicked"))?.map_err(|e| anyhow::anyhow!(e))
}

/// Gap samplers on several cores at once.
fn sample_gaps_together(cores: &[usize], seconds: f64) -> anyhow::Result<Vec<(CoreNoise, Vec<u64>)>> {
    let handles: Vec<_> = cores.iter().map(|&c| std::thread::spawn(move || sample_gaps(c, seconds))).collect();
    handles.into_iter().map(|h| h.join().map_err(|_| anyhow::anyhow!("the gap sampler panicked"))?).collect()
}

fn wake_up_test(
    core: usize,
    pacing: tightloop::contract::pacing::Pacing,
    name: &str,
    rate_hz: u32,
    seconds: f64,
) -> anyhow::Result<WakeUpTest> {
    let name = name.to_owned();
    let h = std::thread::spawn(move || -> Result<WakeUpTest, String> {
        tightloop::realtime::pin_current_thread(core)?;
        // SAFETY: prctl with PR_SET_TIMERSLACK only changes this thread's timer slack.
        unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, 1) };
        let period = 1_000_000_000 / u64::from(rate_hz);
        let mut hist = histogram();
        let t0 = monotonic_ns() + period;
        for k in 0..(seconds * f64::from(rate_hz)) as u64 {
            let deadline = t0 + k * period;
            let woke = tightloop::contract::pacing::wait_until(pacing, deadline, period).at_ns;
            hist.saturating_record((woke - deadline).max(1));
        }
        let p = percentiles(&hist);
        Ok(WakeUpTest { pacing: name, rate_hz, p50_ns: p.p50, p99_ns: p.p99, max_ns: p.max })
    });
    h.join().map_err(|_| anyhow::anyhow!("the wake-up test panicked"))?.map_err(|e| anyhow::anyhow!(e))
}

/// The wake-ups the doctor measured, as the predictions use them.
#[derive(Debug, Clone, Copy, Default)]
pub struct LoopWake {
    /// The plant's wake-up after its deadline, sleep pacing, p50.
    pub plant_p50_ns: u64,
    /// An event wake-up across the loop cores (with PM QoS where it could be held), p50.
    pub event_p50_ns: u64,
    /// The best pacing's wake-up p99.
    pub best_p99_ns: u64,
}

/// The verdict for one rate from the noise both cores saw at once.
pub fn rate_verdict(
    hz: u32,
    noise: &[(CoreNoise, Vec<u64>)],
    wake: &LoopWake,
    seconds: f64,
    budget: &DeadlineBudget,
) -> RateVerdict {
    let best_wake_p99_ns = wake.best_p99_ns;
    let period = 1_000_000_000 / u64::from(hz);
    let fmt = fmt_ns;
    let worst = noise.iter().max_by_key(|(n, _)| n.max_gap_ns);
    let trip = u64::from(budget.trip_after_misses) * period;
    let cycles = (seconds * f64::from(hz)).max(1.0);
    let covered = |gaps: &[u64]| gaps.iter().filter(|&&g| g > period / 2).map(|g| g.div_ceil(period)).sum::<u64>();
    let spinning = noise.iter().map(|(_, gaps)| covered(gaps)).sum::<u64>() as f64 / cycles;
    // Either core's gap makes a miss (a late plant or a late controller); gaps the host takes
    // from both at once are counted on each, so this errs high.
    let blocking =
        |path_ns: u64| noise.iter().map(|(_, gaps)| blocking_misses(gaps, period, path_ns)).sum::<f64>() / cycles;
    let path = (wake.plant_p50_ns + PREDICTIVE_ANSWER_NS).min(period);
    let event_path = (wake.plant_p50_ns + wake.event_p50_ns).min(period);
    let verdict = |v: &str, reason: String| RateVerdict {
        hz,
        verdict: v.to_owned(),
        reason,
        predicted_miss_ratio: blocking(path),
        predicted_miss_ratio_event: blocking(event_path),
        predicted_miss_ratio_spinning: spinning,
        loop_path_ns: path,
    };
    if let Some((n, _)) = worst.filter(|(n, _)| n.max_gap_ns >= trip) {
        return verdict(
            "cannot_hold",
            format!(
                "gaps of {} on core {} exceed trip_after_misses x period = {}",
                fmt(n.max_gap_ns),
                n.core,
                fmt(trip)
            ),
        );
    }
    // A gap longer than half a period costs the cycles it covers; which core's gaps cost most.
    let (core, cost) = noise.iter().map(|(n, gaps)| (n.core, covered(gaps))).max_by_key(|(_, c)| *c).unwrap_or((0, 0));
    let ratio = cost as f64 / cycles;
    if ratio > 10.0 * budget.max_miss_ratio {
        return verdict(
            "cannot_hold",
            format!(
                "gaps over half a period on core {core} would cost a spinning loop {ratio:.1e} of cycles, over 10x the budget's {:.0e}",
                budget.max_miss_ratio
            ),
        );
    }
    let in_a_row = u64::from(budget.max_misses_in_a_row) * period;
    if let Some((n, _)) = worst.filter(|(n, _)| n.max_gap_ns > in_a_row) {
        return verdict(
            "marginal",
            format!(
                "gaps of {} on core {} exceed max_misses_in_a_row x period = {} (a miss ratio of {ratio:.1e} expected)",
                fmt(n.max_gap_ns),
                n.core,
                fmt(in_a_row)
            ),
        );
    }
    if ratio > budget.max_miss_ratio {
        return verdict(
            "marginal",
            format!(
                "gaps would cost a spinning loop {ratio:.1e} of cycles, over the budget's {:.0e}",
                budget.max_miss_ratio
            ),
        );
    }
    if best_wake_p99_ns > period / 2 {
        return verdict("marginal", format!("the best wake-up p99 is {}, over half the period", fmt(best_wake_p99_ns)));
    }
    verdict(
        "holds",
        format!("longest gap {}, expected miss ratio {ratio:.1e}", fmt(worst.map_or(0, |(n, _)| n.max_gap_ns))),
    )
}

fn idle_states(cores: &[usize]) -> Vec<IdleState> {
    let mut states = Vec::new();
    for &core in cores {
        for i in 0.. {
            let dir = format!("/sys/devices/system/cpu/cpu{core}/cpuidle/state{i}");
            if !Path::new(&dir).is_dir() {
                break;
            }
            let num = |f: &str| read(&format!("{dir}/{f}")).parse::<u64>().unwrap_or(0);
            states.push(IdleState {
                core,
                name: read(&format!("{dir}/name")),
                latency_us: num("latency"),
                usage: num("usage"),
                disabled: num("disable") != 0,
            });
        }
    }
    states
}

/// The rows of /proc/interrupts with a count on a loop core.
fn loop_core_irqs(cores: &[usize]) -> Vec<LoopCoreIrq> {
    let text = read("/proc/interrupts");
    let mut lines = text.lines();
    let Some(header) = lines.next() else { return Vec::new() };
    let columns: Vec<usize> =
        header.split_ascii_whitespace().filter_map(|c| c.strip_prefix("CPU")?.parse().ok()).collect();
    lines
        .filter_map(|line| {
            let (irq, rest) = line.trim_start().split_once(':')?;
            let fields: Vec<&str> = rest.split_ascii_whitespace().collect();
            let counts: Vec<u64> = cores
                .iter()
                .map(|c| columns.iter().position(|x| x == c).and_then(|i| fields.get(i)?.parse().ok()).unwrap_or(0))
                .collect();
            let name = fields.get(columns.len()..).map(|f| f.join(" ")).unwrap_or_default();
            counts.iter().any(|&n| n > 0).then(|| LoopCoreIrq { irq: irq.trim().to_owned(), name, counts })
        })
        .collect()
}

/// Kernel threads bound to exactly one loop core ("ksoftirqd/1 (core 1)").
fn loop_core_kthreads(cores: &[usize]) -> Vec<String> {
    const PF_KTHREAD: u64 = 0x0020_0000;
    let mut found = Vec::new();
    let Ok(entries) = fs::read_dir("/proc") else { return found };
    for e in entries.flatten() {
        let Some(pid) = e.file_name().to_str().and_then(|p| p.parse::<u32>().ok()) else { continue };
        let stat = read(&format!("/proc/{pid}/stat"));
        let Some(close) = stat.rfind(')') else { continue };
        let comm = stat.get(stat.find('(').map_or(0, |i| i + 1)..close).unwrap_or("").to_owned();
        let flags: u64 = stat[close + 1..].split_ascii_whitespace().nth(6).and_then(|f| f.parse().ok()).unwrap_or(0);
        if flags & PF_KTHREAD == 0 {
            continue;
        }
        let status = read(&format!("/proc/{pid}/status"));
        let allowed = status.lines().find_map(|l| l.strip_prefix("Cpus_allowed_list:")).unwrap_or("").trim().to_owned();
        if let Some(core) = allowed.parse::<usize>().ok().filter(|c| cores.contains(c)) {
            found.push(format!("{comm} (core {core})"));
        }
    }
    found.sort();
    found
}

/// Event wake-up latency from `waker_core` to a reader blocked on `waiter_core`, 1000 times
/// a second for `seconds`.
fn wake_latency(waker_core: usize, waiter_core: usize, seconds: f64, setting: &str) -> anyhow::Result<WakeLatency> {
    use std::io::{Read, Write};
    let (mut rx, mut tx) = std::io::pipe()?;
    let n = (seconds * 1000.0).max(1.0) as u64;
    let waiter = std::thread::spawn(move || -> Result<Histogram<u64>, String> {
        tightloop::realtime::pin_current_thread(waiter_core)?;
        let mut hist = histogram();
        let mut buf = [0u8; 8];
        for _ in 0..n {
            rx.read_exact(&mut buf).map_err(|e| e.to_string())?;
            hist.saturating_record(monotonic_ns().saturating_sub(u64::from_ne_bytes(buf)).max(1));
        }
        Ok(hist)
    });
    let waker = std::thread::spawn(move || -> Result<(), String> {
        tightloop::realtime::pin_current_thread(waker_core)?;
        for _ in 0..n {
            std::thread::sleep(std::time::Duration::from_millis(1));
            tx.write_all(&monotonic_ns().to_ne_bytes()).map_err(|e| e.to_string())?;
        }
        Ok(())
    });
    waker.join().map_err(|_| anyhow::anyhow!("the waker panicked"))?.map_err(|e| anyhow::anyhow!(e))?;
    let hist = waiter.join().map_err(|_| anyhow::anyhow!("the waiter panicked"))?.map_err(|e| anyhow::anyhow!(e))?;
    let p = percentiles(&hist);
    Ok(WakeLatency { setting: setting.to_owned(), p50_ns: p.p50, p99_ns: p.p99, max_ns: p.max, samples: p.count })
}

/// Wake latency without PM QoS, then with /dev/cpu_dma_latency held at 0 for the test only;
/// where PM QoS cannot be held, the second is not measured and the reason is returned.
fn wake_latencies(cores: &[usize], seconds: f64) -> anyhow::Result<(Vec<WakeLatency>, Option<String>)> {
    use std::io::Write;
    let (waiter, waker) = (cores[0], *cores.last().unwrap_or(&0));
    let mut out = vec![wake_latency(waker, waiter, seconds, "without PM QoS")?];
    let held = fs::OpenOptions::new()
        .write(true)
        .open("/dev/cpu_dma_latency")
        .and_then(|mut f| f.write_all(&0i32.to_ne_bytes()).map(|()| f));
    match held {
        Ok(held) => {
            out.push(wake_latency(waker, waiter, seconds, "PM QoS at 0 µs")?);
            drop(held);
            Ok((out, None))
        }
        Err(e) => Ok((out, Some(format!("/dev/cpu_dma_latency: {e}")))),
    }
}

/// The whole check. `progress` reports each phase.
pub fn check(seconds: f64, progress: &dyn Fn(&str)) -> anyhow::Result<Doctor> {
    if !(seconds.is_finite() && (0.1..=600.0).contains(&seconds)) {
        bail!("--seconds: must be between 0.1 and 600, got {seconds}");
    }
    let cores = tightloop::realtime::online_cores();
    let loop_cores: Vec<usize> = if cores >= 2 { vec![0, 1] } else { vec![0] };
    let version = read("/proc/sys/kernel/version");
    let realtime_kernel = read("/sys/kernel/realtime") == "1" || version.contains("PREEMPT_RT");
    let mut noise_alone = Vec::new();
    for &c in &loop_cores {
        progress(&format!("gap sampler on core {c} alone ({seconds} s)"));
        noise_alone.push(sample_gaps(c, seconds)?.0);
    }
    progress(&format!("gap samplers on cores {loop_cores:?} at once ({seconds} s)"));
    let together = sample_gaps_together(&loop_cores, seconds)?;
    let plant_core = *loop_cores.last().unwrap_or(&0);
    let mut wake_up = Vec::new();
    for (pacing, name) in [
        (tightloop::contract::pacing::Pacing::Sleep, "sleep"),
        (tightloop::contract::pacing::Pacing::Hybrid, "hybrid"),
        (tightloop::contract::pacing::Pacing::Spin, "spin"),
    ] {
        progress(&format!("wake-up test, {name} pacing at 1 kHz on core {plant_core} ({:.1} s)", seconds / 2.0));
        wake_up.push(wake_up_test(plant_core, pacing, name, 1_000, seconds / 2.0)?);
    }
    progress(&format!(
        "event wake-up latency core {plant_core} -> core {}, without and with PM QoS ({:.1} s each)",
        loop_cores[0],
        seconds / 2.0
    ));
    let (wake_latency, pm_qos_refused) = wake_latencies(&loop_cores, seconds / 2.0)?;
    let kernel_record = match tightloop_kernel::probe() {
        tightloop_kernel::Status::Available { .. } => "available".to_owned(),
        tightloop_kernel::Status::Unavailable { reason } => format!("unavailable: {reason}"),
    };
    let wake = LoopWake {
        plant_p50_ns: wake_up.iter().find(|w| w.pacing == "sleep").map_or(0, |w| w.p50_ns),
        // The loop holds PM QoS by default: its wake-up where it was held, else without.
        event_p50_ns: wake_latency.last().map_or(0, |w| w.p50_ns),
        best_p99_ns: wake_up.iter().map(|w| w.p99_ns).min().unwrap_or(0),
    };
    let budget = DeadlineBudget::default();
    let rates = RATES_HZ.iter().map(|&hz| rate_verdict(hz, &together, &wake, seconds, &budget)).collect();
    Ok(Doctor {
        kernel: format!("{} ({version})", read("/proc/sys/kernel/osrelease")),
        realtime_kernel,
        clocksource: read("/sys/devices/system/clocksource/clocksource0/current_clocksource"),
        cpuidle_driver: read("/sys/devices/system/cpu/cpuidle/current_driver"),
        governor: read("/sys/devices/system/cpu/cpu0/cpufreq/scaling_governor"),
        isolcpus: read("/sys/devices/system/cpu/isolated"),
        nohz_full: read("/sys/devices/system/cpu/nohz_full"),
        cores,
        idle_states: idle_states(&loop_cores),
        loop_core_irqs: loop_core_irqs(&loop_cores),
        loop_core_kthreads: loop_core_kthreads(&loop_cores),
        smt_siblings: loop_cores
            .iter()
            .map(|c| read(&format!("/sys/devices/system/cpu/cpu{c}/topology/thread_siblings_list")))
            .collect(),
        loop_cores,
        sched_rt_runtime_us: read("/proc/sys/kernel/sched_rt_runtime_us").parse().ok(),
        rlimit_rtprio: rlimit(libc::RLIMIT_RTPRIO),
        rlimit_memlock: rlimit(libc::RLIMIT_MEMLOCK),
        can_sched_fifo: can_sched_fifo(),
        can_mlockall: can_mlockall(),
        virtualization: virtualization(),
        steal_since_boot: steal_since_boot(),
        seconds,
        noise_alone,
        noise: together.into_iter().map(|(n, _)| n).collect(),
        wake_up,
        pm_qos_cpu_dma_latency_us: tightloop::realtime::cpu_dma_latency_now(),
        wake_latency,
        pm_qos_refused,
        kernel_record,
        rates,
        boot_id: read("/proc/sys/kernel/random/boot_id"),
    })
}

/// Where `doctor` keeps its last report for `run` to consult.
pub fn saved_path() -> PathBuf {
    std::env::var_os("XDG_CACHE_HOME")
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache")))
        .unwrap_or_else(std::env::temp_dir)
        .join("tightloop")
        .join("doctor.json")
}

pub fn save(doctor: &Doctor, path: &Path) -> anyhow::Result<()> {
    if let Some(dir) = path.parent() {
        fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    fs::write(path, serde_json::to_string_pretty(doctor)? + "\n").with_context(|| format!("writing {}", path.display()))
}

/// What `run` warns about before it starts, for a loop at `rate_hz`: the verdict of a doctor
/// report saved in this boot, and the steal the host has taken since boot. Facts only; it
/// never refuses.
pub fn warnings_for(rate_hz: u32, budget: &DeadlineBudget) -> Vec<String> {
    let mut warnings = Vec::new();
    let boot = read("/proc/sys/kernel/random/boot_id");
    let saved: Option<Doctor> = fs::read_to_string(saved_path())
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .filter(|d: &Doctor| d.boot_id == boot);
    match saved {
        Some(d) => {
            let nearest = d.rates.iter().min_by_key(|r| r.hz.abs_diff(rate_hz));
            if let Some(r) = nearest.filter(|r| r.verdict != "holds") {
                warnings.push(format!(
                    "`tightloop doctor` (this boot) says {} Hz {}: {}",
                    r.hz,
                    r.verdict.replace('_', " "),
                    r.reason
                ));
            }
        }
        None => {
            for (core, f) in steal_since_boot().iter().enumerate() {
                if *f > 0.005 {
                    warnings.push(format!(
                        "the host has stolen {:.1} % of core {core} since boot: gaps of {} or more (trip_after_misses x period) would trip the plant; `tightloop doctor` measures them",
                        f * 100.0,
                        fmt_ns(u64::from(budget.trip_after_misses) * 1_000_000_000 / u64::from(rate_hz))
                    ));
                }
            }
        }
    }
    warnings
}

/// The table `doctor` prints.
pub fn table(d: &Doctor) -> String {
    let fmt = fmt_ns;
    let mut s = format!(
        "kernel {}\n  realtime kernel: {}   clocksource: {}   cpuidle: {}   governor: {}\n",
        d.kernel, d.realtime_kernel, d.clocksource, d.cpuidle_driver, d.governor
    );
    s += &format!(
        "  isolcpus: {}   nohz_full: {}   cores: {}   SMT siblings of {:?}: {:?}\n",
        d.isolcpus, d.nohz_full, d.cores, d.loop_cores, d.smt_siblings
    );
    s += &format!(
        "  sched_rt_runtime_us: {:?}   RLIMIT_RTPRIO {}   RLIMIT_MEMLOCK {}   SCHED_FIFO: {}   mlockall: {}\n",
        d.sched_rt_runtime_us,
        d.rlimit_rtprio,
        d.rlimit_memlock,
        if d.can_sched_fifo { "yes" } else { "no" },
        if d.can_mlockall { "yes" } else { "no" }
    );
    let steal: Vec<String> = d.steal_since_boot.iter().map(|f| format!("{:.2} %", f * 100.0)).collect();
    s += &format!("  virtualization: {}   steal since boot: {}\n", d.virtualization, steal.join(", "));
    s += &format!(
        "\n| noise ({} s each) | core | stolen | longest gap | gaps > 1 ms |\n|---|---|---|---|---|\n",
        d.seconds
    );
    for (label, list) in [("alone", &d.noise_alone), ("both at once", &d.noise)] {
        for n in list.iter() {
            s += &format!(
                "| {label} | {} | {:.2} % | {} | {} |\n",
                n.core,
                n.stolen_fraction * 100.0,
                fmt(n.max_gap_ns),
                n.gaps_over_1ms
            );
        }
    }
    s += "\n| wake-up at 1 kHz | p50 | p99 | max |\n|---|---|---|---|\n";
    for w in &d.wake_up {
        s += &format!("| {} | {} | {} | {} |\n", w.pacing, fmt(w.p50_ns), fmt(w.p99_ns), fmt(w.max_ns));
    }
    s += "\n| rate | verdict | reason | predicted miss ratio: default, event wait, spinning |\n|---|---|---|---|\n";
    for r in &d.rates {
        s += &format!(
            "| {} Hz | {} | {} | {:.1e}, {:.1e}, {:.1e} |\n",
            r.hz,
            r.verdict,
            r.reason,
            r.predicted_miss_ratio,
            r.predicted_miss_ratio_event,
            r.predicted_miss_ratio_spinning
        );
    }
    s
}

/// Runs the check with a time budget the caller can see.
pub fn run(seconds: f64, out: Option<&Path>, json: bool) -> anyhow::Result<Doctor> {
    if !(seconds.is_finite() && (0.1..=600.0).contains(&seconds)) {
        bail!("--seconds: must be between 0.1 and 600, got {seconds}");
    }
    if let Some(dir) = out {
        fs::create_dir_all(dir).with_context(|| format!("--out: cannot create {}", dir.display()))?;
        let probe = dir.join(".doctor-write-test");
        fs::write(&probe, b"").with_context(|| format!("--out: {} is not writable", dir.display()))?;
        let _ = fs::remove_file(probe);
    }
    let started = Instant::now();
    let quiet = json;
    let d = check(seconds, &|phase| {
        if !quiet {
            eprintln!("doctor: {phase}");
        }
    })?;
    if let Some(dir) = out {
        save(&d, &dir.join("doctor.json"))?;
    }
    // Kept for `run`'s warnings (a check of a second or more); a cache that cannot be written
    // is not an error.
    if seconds >= 1.0 {
        let _ = save(&d, &saved_path());
    }
    if !quiet {
        eprintln!("doctor: done in {:.1} s", started.elapsed().as_secs_f64());
    }
    Ok(d)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_sleeping_loop_loses_only_the_gaps_longer_than_its_slack() {
        let (t, l) = (1_000_000, 20_000);
        // Under the slack T - L: no miss, however many (a spinner would count each over T/2).
        assert_eq!(blocking_misses(&[600_000, 900_000, 980_000], t, l), 0.0);
        // Just over it: the share of starts that reach past the deadline.
        assert!((blocking_misses(&[990_000], t, l) - 0.01).abs() < 1e-12);
        // Three periods long: two cycles for sure, and a third for starts within L.
        assert!((blocking_misses(&[3_000_000], t, l) - 2.02).abs() < 1e-12);
    }

    #[test]
    fn the_prediction_grows_with_the_loops_path_and_stays_under_the_spinning_bound() {
        let noise = |gaps: Vec<u64>| {
            let n = CoreNoise {
                core: 0,
                stolen_fraction: 0.0,
                max_gap_ns: *gaps.iter().max().unwrap(),
                gaps_over_1ms: 0,
                gaps: gaps.len() as u64,
            };
            (n, gaps)
        };
        let cores = [noise(vec![700_000, 1_500_000, 2_500_000]), noise(vec![950_000])];
        let budget = DeadlineBudget::default();
        let fast = LoopWake { plant_p50_ns: 10_000, event_p50_ns: 60_000, best_p99_ns: 50_000 };
        let v = rate_verdict(1_000, &cores, &fast, 1.0, &budget);
        assert_eq!(v.loop_path_ns, 15_000);
        // 1.5 ms and 2.5 ms gaps: 0.515 + 1.515 cycles; the 0.7 and 0.95 ms gaps nothing.
        assert!((v.predicted_miss_ratio - 2.03 / 1000.0).abs() < 1e-9, "{v:?}");
        // The event wait's longer path also loses the 0.95 ms gap's share.
        assert!(v.predicted_miss_ratio_event > v.predicted_miss_ratio, "{v:?}");
        // Spinning: every gap over half a period, each the periods it covers: 1 + 2 + 3 + 1.
        assert!((v.predicted_miss_ratio_spinning - 7.0 / 1000.0).abs() < 1e-12, "{v:?}");
    }
}
