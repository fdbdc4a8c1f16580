//! The evidence that explains an episode: the host's counters (steal, run-queue waits, spin
//! gaps) and, where it was open, the kernel's own record.

use tightloop_host::host::{HostSample, Role};
use tightloop_kernel::{Evidence, KernelSample};

use super::accountant::Pending;
use super::vocabulary::{Cause, Explanation};

/// The tolerance around an episode within which steal counts: /proc/stat reports steal in
/// 10 ms ticks, so an episode's steal can show up to a tick before or after it.
pub(super) const STEAL_TOLERANCE_NS: u64 = 10_000_000;
/// Two of /proc/stat's steal ticks: a host stall this long or longer shows as steal.
const CALLBACK_BEYOND_STEAL_NS: u64 = 20_000_000;
/// The tolerance for run-queue waits and CPU gaps (the supervisor samples every few ms).
const SAMPLE_TOLERANCE_NS: u64 = 3_000_000;
/// A run-queue wait or CPU gap shorter than this does not explain a miss (at 10 kHz, a
/// quarter period: see `min_evidence`).
const MIN_EVIDENCE_NS: u64 = 50_000;

/// The least evidence that explains a bad cycle of a loop of `period_ns`.
pub fn min_evidence(period_ns: u64) -> u64 {
    MIN_EVIDENCE_NS.min(period_ns / 4).max(1)
}

/// A host counter's usual growth over `span` ns, at its mean rate over all the readings kept.
fn usual_growth(host: &[HostSample], span: u64, pick: impl Fn(&HostSample) -> u64) -> u64 {
    match (host.first(), host.last()) {
        (Some(a), Some(b)) if b.t_ns > a.t_ns => {
            (pick(b).saturating_sub(pick(a)) as f64 / (b.t_ns - a.t_ns) as f64 * span as f64) as u64
        }
        _ => 0,
    }
}

/// Growth of a host counter over [from, to]: the reading at or before `from` to the reading
/// at or after `to`.
fn growth(host: &[HostSample], from: u64, to: u64, pick: impl Fn(&HostSample) -> u64) -> u64 {
    if host.is_empty() {
        return 0;
    }
    let start = host.partition_point(|h| h.t_ns <= from).saturating_sub(1);
    let end = host.partition_point(|h| h.t_ns < to).min(host.len() - 1);
    pick(&host[end]).saturating_sub(pick(&host[start]))
}

/// The kernel's samples an episode is explained from, the cores of controller and plant, and
/// whether the standby was the active controller by then (its evidence, not the primary's).
pub(super) struct KernelWindow<'a> {
    pub(super) samples: &'a [KernelSample],
    pub(super) cores: [u32; 2],
    pub(super) standby_active: bool,
    /// The record covered the episode's window (false: it had stopped coming).
    pub(super) complete: bool,
}

pub(super) fn explain(
    p: &mut Pending,
    host: &[HostSample],
    host_steals: bool,
    period_ns: u64,
    kernel: Option<KernelWindow>,
) {
    let e = &mut p.episode;
    if e.start_ns == 0 {
        return; // lockstep: no clock, no host to blame
    }
    let roles = e.cause.late_roles();
    let (from, to) = (e.start_ns, e.end_ns);
    let steal = |r: Role| {
        growth(host, from.saturating_sub(STEAL_TOLERANCE_NS), to.saturating_add(STEAL_TOLERANCE_NS), |h| {
            h.steal_ns[r as usize]
        })
    };
    let runq = |r: Role| {
        growth(host, from.saturating_sub(SAMPLE_TOLERANCE_NS), to.saturating_add(SAMPLE_TOLERANCE_NS), |h| {
            h.runq_wait_ns[r as usize]
        })
    };
    let gap = |r: Role| p.gaps[r as usize];
    e.steal_ns = roles.iter().map(|&r| steal(r)).max().unwrap_or(0);
    e.runq_wait_ns = roles.iter().map(|&r| runq(r)).max().unwrap_or(0);
    e.spin_gap_ns = roles.iter().map(|&r| gap(r)).max().unwrap_or(0);
    // The kernel's record of the window, from a period before it (the wake-up for a cycle
    // comes at its ideal start, a timer for it up to a period before) to its end: what came
    // after the last deadline explains none of its misses.
    let kernel_complete = kernel.as_ref().is_some_and(|w| w.complete);
    e.kernel = kernel.map(|w| {
        let kernel_roles: Vec<tightloop_kernel::Role> = roles
            .iter()
            .map(|r| match r {
                Role::Controller if w.standby_active => tightloop_kernel::Role::Standby,
                Role::Controller => tightloop_kernel::Role::Controller,
                Role::Plant => tightloop_kernel::Role::Plant,
            })
            .collect();
        let cpus: Vec<u32> = roles.iter().map(|&r| w.cores[r as usize]).collect();
        let window = (from.saturating_sub(period_ns), to);
        tightloop_kernel::evidence(w.samples, &kernel_roles, &cpus, window.0, window.1)
    });
    let min = min_evidence(period_ns);
    // Steal explains an episode when it covers at least half of it (/proc/stat counts it in
    // 10 ms ticks, so one tick covers any episode up to 20 ms).
    let steal_needed = (e.length_ns(period_ns) / 2).max(1);
    let k = e.kernel.unwrap_or_default();
    let host_gap = roles.iter().filter(|&&r| gap(r) >= min && runq(r) < gap(r) / 2).map(|&r| gap(r)).max().unwrap_or(0);
    // Without the kernel's record of the window (none, or it had stopped coming), a run-queue
    // wait is the only sign of another task. With it, a run-queue wait that covers half of the
    // episode, where the record shows no wait of the late process or one with no task on its
    // CPU (the record missed who ran: its holes), is preemption by a task it does not name.
    let unseen = e
        .kernel
        .is_some_and(|k| k.waited_ns < min || k.waited_ns.saturating_sub(k.culprit_ns + k.idle_ns + k.irq_ns) >= min);
    // Of the wait, what is more than the process's usual wait over a window that long (it
    // waits a little at every wake-up): the ± 3 ms of tolerance alone gathers tens of those.
    let usual = roles
        .iter()
        .map(|&r| usual_growth(host, 2 * SAMPLE_TOLERANCE_NS + (to - from), |h| h.runq_wait_ns[r as usize]))
        .max();
    let runq_excess = e.runq_wait_ns.saturating_sub(usual.unwrap_or(0));
    let runq_preempted = if !kernel_complete {
        e.runq_wait_ns
    } else if unseen && runq_excess >= steal_needed.max(min) {
        runq_excess
    } else {
        0
    };
    // The user's own callbacks: a driver's on the plant's path, a law's compute on the
    // controller's. Their time counts only beyond what the host and other tasks took meanwhile
    // (a callback the host stalled is the host's).
    // (schedstat's run-queue wait counts even where the kernel's record shows less: the
    // record has holes).
    let taken_meanwhile = e.steal_ns.max(k.waited_ns + k.irq_ns + k.timer_late_ns).max(e.runq_wait_ns);
    // Only with the kernel's record: without it, the interrupts of the window are unknown.
    let callback = match e.cause {
        _ if e.kernel.is_none() => (Explanation::DriverCallback, 0),
        Cause::PlantStall => (Explanation::DriverCallback, p.callback_ns),
        Cause::ComputeOverrun => (Explanation::LawCallback, p.compute_ns),
        _ => (Explanation::DriverCallback, 0),
    };
    // On a host that steals (a VM), a stall of the vCPU inside a callback shows in no record
    // but /proc/stat's steal, counted in 10 ms ticks: a callback's own time is told from the
    // host's only from two ticks on. Shorter, it stays unexplained rather than be put on the
    // user's code.
    let own = callback.1.saturating_sub(taken_meanwhile);
    let own = if host_steals && own < CALLBACK_BEYOND_STEAL_NS { 0 } else { own };
    let weights = Weights {
        steal_ns: if e.steal_ns >= steal_needed { e.steal_ns } else { 0 },
        kernel: k,
        runq_preempted,
        host_gap,
        callback: (callback.0, own),
    };
    let best = strongest(&weights, min);
    e.explanation = match best {
        Some(x) => x,
        // With the record open and nothing taking the CPU, a long compute or a page fault is
        // the loop's own slowness.
        None if e.kernel.is_some()
            && ((e.cause == Cause::ComputeOverrun && p.compute_ns >= min) || k.page_faults > 0) =>
        {
            Explanation::OnCpu
        }
        None => Explanation::None,
    };
}

/// What an episode's window holds, each kind in the ns it accounts for: the run's episodes
/// and `tightloop observe`'s are weighed by the same rule.
#[derive(Debug, Clone, Copy)]
pub struct Weights {
    /// Steal on the late task's core, where it covered enough of the episode (else 0).
    pub steal_ns: u64,
    /// The kernel's record of the window.
    pub kernel: Evidence,
    /// A run-queue wait that only the host's counters show (no kernel record of the window).
    pub runq_preempted: u64,
    /// The late task's own spin gaps that no run-queue wait accounts for.
    pub host_gap: u64,
    /// The user's callback (`DriverCallback` or `LawCallback`) and the time it took beyond
    /// what the host and other tasks took meanwhile.
    pub callback: (Explanation, u64),
}

/// The evidence that accounts for the most time, from `min` ns; ties go to the earlier in
/// this list: the host before this machine's tasks.
pub fn strongest(w: &Weights, min: u64) -> Option<Explanation> {
    let k = &w.kernel;
    let candidates = [
        (Explanation::HostSteal, w.steal_ns),
        (Explanation::TimerLate, k.timer_late_ns),
        (Explanation::Preempted, k.culprit_ns.max(w.runq_preempted)),
        (Explanation::WakeFromIdle, k.idle_ns),
        (Explanation::Interrupts, k.irq_ns),
        (Explanation::HostGap, w.host_gap),
        w.callback,
    ];
    candidates
        .iter()
        .filter(|(_, ns)| *ns >= min)
        .fold(None, |best: Option<(Explanation, u64)>, &(x, ns)| match best {
            Some((_, b)) if ns <= b => best,
            _ => Some((x, ns)),
        })
        .map(|(x, _)| x)
}
