//! An observed episode explained by the same rule as a run's (`accounting::strongest`): the
//! kernel's record of the thread in the window, steal on its CPUs, its run-queue wait; then
//! what the cycles themselves show (its own time on CPU, its waits for other tasks).

use std::collections::VecDeque;

use tightloop_kernel::{evidence_of, Evidence, KernelSample, Role};
use tightloop_run::accounting::{min_evidence, strongest, Explanation, Weights};

use crate::account::Episode;

/// /proc/stat counts steal in 10 ms ticks: an episode's steal can show a tick either side.
const STEAL_TOLERANCE_NS: u64 = 10_000_000;
/// The host sampler reads every 2 ms: a run-queue wait can show a reading either side.
const SAMPLE_TOLERANCE_NS: u64 = 3_000_000;

/// One reading of the host: steal of every CPU and the run-queue wait of each followed
/// thread so far (schedstat), ns.
#[derive(Debug, Clone, Default)]
pub struct HostReading {
    pub t_ns: u64,
    pub steal_ns: Vec<u64>,
    pub runq_wait_ns: Vec<(u32, u64)>,
}

/// Growth of a counter over [from, to]: the reading at or before `from` to the one at or
/// after `to` (0 where one of them is missing).
fn growth(host: &VecDeque<HostReading>, from: u64, to: u64, pick: impl Fn(&HostReading) -> Option<u64>) -> u64 {
    if host.is_empty() {
        return 0;
    }
    let start = host.partition_point(|h| h.t_ns <= from).saturating_sub(1);
    let end = host.partition_point(|h| h.t_ns < to).min(host.len() - 1);
    match (pick(&host[start]), pick(&host[end])) {
        (Some(a), Some(b)) => b.saturating_sub(a),
        _ => 0,
    }
}

/// A counter's usual growth per ns over all the readings kept: what any window gathers by
/// itself (a thread waits a little on its run queue at every wake-up).
fn usual_rate(host: &VecDeque<HostReading>, pick: impl Fn(&HostReading) -> Option<u64>) -> f64 {
    let (Some(first), Some(last)) = (host.front(), host.back()) else { return 0.0 };
    match (pick(first), pick(last)) {
        (Some(a), Some(b)) if last.t_ns > first.t_ns => b.saturating_sub(a) as f64 / (last.t_ns - first.t_ns) as f64,
        _ => 0.0,
    }
}

/// Fills in `e`'s evidence and explanation. `period_ns` is the thread's; `record_complete`
/// says the kernel's record covers the window, all of it kept (false: part of it is gone or
/// was never read, so the record's evidence is left out; None: no record at all).
pub fn explain(
    e: &mut Episode,
    period_ns: u64,
    kernel: &[KernelSample],
    record_complete: Option<bool>,
    host: &VecDeque<HostReading>,
) {
    let (from, to) = (e.start_ns, e.end_ns.max(e.start_ns));
    let steal_from = from.saturating_sub(STEAL_TOLERANCE_NS);
    let steal_to = to.saturating_add(STEAL_TOLERANCE_NS);
    e.steal_ns = e
        .cpus
        .iter()
        .map(|&c| growth(host, steal_from, steal_to, |h| h.steal_ns.get(c as usize).copied()))
        .max()
        .unwrap_or(0);
    let tid = e.tid;
    let runq = |h: &HostReading| h.runq_wait_ns.iter().find(|(t, _)| *t == tid).map(|&(_, w)| w);
    let (runq_from, runq_to) = (from.saturating_sub(SAMPLE_TOLERANCE_NS), to.saturating_add(SAMPLE_TOLERANCE_NS));
    e.runq_wait_ns = growth(host, runq_from, runq_to, runq);
    // Of it, what is more than the thread's usual wait over a window that long.
    let usual = (usual_rate(host, runq) * (runq_to - runq_from) as f64) as u64;
    let runq_excess = e.runq_wait_ns.saturating_sub(usual);
    // The record's window starts a period early: the wake-up for a cycle comes at its due
    // time, and its timer was armed up to a period before.
    e.kernel = record_complete.filter(|&complete| complete).map(|_| {
        evidence_of(
            kernel,
            |role, pid| role == Role::Observed && pid == tid,
            &e.cpus,
            from.saturating_sub(period_ns),
            to,
        )
    });
    let k = e.kernel.unwrap_or_default();
    let length = to - from;
    let min = min_evidence(period_ns);
    // Where the record holds no wait of the thread's, or one with no task on its CPU (it had
    // holes), but schedstat says it waited on its run queue for at least half the episode:
    // preempted, by a task the record does not name.
    // The cycles' own runnable time (switched out while runnable) counts as well: the
    // scheduler ran another task in its place.
    let unseen = k.waited_ns < min || k.waited_ns.saturating_sub(k.culprit_ns + k.idle_ns + k.irq_ns) >= min;
    let runq_preempted = if unseen && runq_excess >= (length / 2).max(min) { runq_excess } else { 0 };
    let runq_preempted = runq_preempted.max(if e.preempted_ns >= (length / 2).max(min) { e.preempted_ns } else { 0 });
    let weights = Weights {
        steal_ns: if e.steal_ns >= (length / 2).max(1) { e.steal_ns } else { 0 },
        // A timer that fired late shows in the cycle itself too (its expiry and its firing).
        kernel: Evidence { timer_late_ns: k.timer_late_ns.max(e.worst_fire_delay_ns), ..k },
        runq_preempted,
        host_gap: 0,
        callback: (Explanation::None, 0),
    };
    e.explanation = match strongest(&weights, min) {
        Some(x) => x,
        // Nothing took its CPU: its own work, or its waits for other tasks.
        None if e.blocked_ns >= (length / 2).max(min) && e.blocked_ns >= e.on_cpu_ns => Explanation::Blocked,
        None if e.on_cpu_ns >= (length / 2).max(min) || k.page_faults > 0 => Explanation::OnCpu,
        None => Explanation::None,
    };
}
