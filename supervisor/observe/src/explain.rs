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

/// Fills in `e`'s evidence and explanation. `period_ns` is the thread's; `record_complete`
/// says the kernel's record covers the window (None: no record at all).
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
    e.runq_wait_ns =
        growth(host, from.saturating_sub(SAMPLE_TOLERANCE_NS), to.saturating_add(SAMPLE_TOLERANCE_NS), |h| {
            h.runq_wait_ns.iter().find(|(t, _)| *t == tid).map(|&(_, w)| w)
        });
    // The record's window starts a period early: the wake-up for a cycle comes at its due
    // time, and its timer was armed up to a period before.
    e.kernel = record_complete.map(|_| {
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
    let unseen = k.waited_ns < min || k.waited_ns.saturating_sub(k.culprit_ns + k.idle_ns + k.irq_ns) >= min;
    let runq_preempted = if unseen && e.runq_wait_ns >= (length / 2).max(min) { e.runq_wait_ns } else { 0 };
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
        None if e.blocked_ns >= min && e.blocked_ns >= e.on_cpu_ns => Explanation::Blocked,
        None if e.on_cpu_ns >= min || k.page_faults > 0 => Explanation::OnCpu,
        None => Explanation::None,
    };
}
