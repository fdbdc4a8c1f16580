//! Each observed thread's cycles judged against its period and deadline, as they come: on
//! time or late, the periods its stalls swallowed, its percentiles, and its episodes of bad
//! cycles. Pure and streaming: a thread's memory is its histograms and one open episode.

use std::collections::BTreeMap;

use hdrhistogram::Histogram;
use serde::Serialize;
use tightloop_kernel::Evidence;
use tightloop_record::measure::{histogram, percentiles, Percentiles};
use tightloop_run::accounting::Explanation;

use crate::cycles::{Cycle, Wake};

/// Cycles a thread's period is inferred from (the median of their due-to-due intervals).
pub const PERIOD_FROM_CYCLES: usize = 64;
/// Cycles of an episode's CPUs kept (a thread that moves between more is rare).
const EPISODE_CPUS: usize = 4;

/// What the user asked of the judgement.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Judgement {
    /// The loop's period where given; else each thread's is inferred from its cycles.
    pub period_ns: Option<u64>,
    /// The deadline from a cycle's due time, where given; else the period.
    pub deadline_ns: Option<u64>,
    /// Wake-up latencies over this are counted (cyclictest's threshold, or the loop's slack).
    pub threshold_ns: u64,
}

/// Consecutive bad cycles of one thread: late ones, and periods a stall swallowed.
#[derive(Debug, Clone, Serialize)]
pub struct Episode {
    pub tid: u32,
    /// Which of the thread's lines it is of (see `ThreadReport::wake`).
    pub wake: Wake,
    /// Due time of its first bad cycle (for swallowed periods, the first one's).
    pub start_ns: u64,
    /// When its last bad cycle ended (or the last swallowed period's deadline).
    pub end_ns: u64,
    /// Cycles that ran and ended after their deadline.
    pub late: u64,
    /// Periods in which the thread never ran (its next due time came a period or more late).
    pub skipped: u64,
    pub worst_latency_ns: u64,
    pub worst_response_ns: u64,
    /// The latest a timer of its fired after its hard expiry (the programmed one plus the
    /// thread's timer slack), from the cycles themselves.
    pub worst_fire_delay_ns: u64,
    /// Summed over the episode's cycles: on CPU, preempted (runnable, not running) and
    /// blocked within the cycle (waiting for another task).
    pub on_cpu_ns: u64,
    pub preempted_ns: u64,
    pub blocked_ns: u64,
    pub cpus: Vec<u32>,
    pub explanation: Explanation,
    /// Steal on its CPUs and its run-queue wait (schedstat) in the episode's window.
    pub steal_ns: u64,
    pub runq_wait_ns: u64,
    /// The kernel's record of the window.
    pub kernel: Option<Evidence>,
}

impl Episode {
    pub fn bad_cycles(&self) -> u64 {
        self.late + self.skipped
    }
}

/// One thread's tally (per kind of wake-up: a thread paced by its timer and one woken by
/// others are judged apart).
#[derive(Debug)]
pub struct ThreadAccount {
    pub tid: u32,
    pub wake: Wake,
    period_ns: Option<u64>,
    pub period_inferred: bool,
    deadline_ns: Option<u64>,
    threshold_ns: u64,
    /// Cycles held until the period is known.
    warmup: Vec<Cycle>,
    /// The last cycle, held until the next shows whether it is a cycle of its own.
    held: Option<Cycle>,
    /// Timer wake-ups within a cycle (less than half a period after its due time) merged
    /// into it: a second timer of the thread's own, a timed wait that timed out.
    pub merged: u64,
    /// Cycles after a gap in the record (lost events, a cycle it could not rebuild).
    pub record_gaps: u64,
    /// Cycles still running, or not yet run, when the observation ended.
    pub unfinished: u64,
    last_due_ns: Option<u64>,
    pub cycles: u64,
    pub on_time: u64,
    pub late: u64,
    pub skipped: u64,
    pub over_threshold: u64,
    pub sleep_returns: u64,
    latency: Histogram<u64>,
    switch_latency: Histogram<u64>,
    response: Histogram<u64>,
    on_cpu: Histogram<u64>,
    open: Option<Episode>,
}

impl ThreadAccount {
    pub fn new(tid: u32, wake: Wake, j: &Judgement) -> Self {
        Self {
            tid,
            wake,
            period_ns: j.period_ns,
            period_inferred: j.period_ns.is_none(),
            deadline_ns: j.deadline_ns,
            threshold_ns: j.threshold_ns,
            warmup: Vec::new(),
            held: None,
            merged: 0,
            record_gaps: 0,
            unfinished: 0,
            last_due_ns: None,
            cycles: 0,
            on_time: 0,
            late: 0,
            skipped: 0,
            over_threshold: 0,
            sleep_returns: 0,
            latency: histogram(),
            switch_latency: histogram(),
            response: histogram(),
            on_cpu: histogram(),
            open: None,
        }
    }

    pub fn period_ns(&self) -> Option<u64> {
        self.period_ns
    }

    pub fn deadline_ns(&self) -> Option<u64> {
        self.deadline_ns.or(self.period_ns)
    }

    /// Takes one cycle; episodes that closed are appended to `closed`.
    pub fn push(&mut self, c: Cycle, closed: &mut Vec<Episode>) {
        if self.period_ns.is_none() {
            self.warmup.push(c);
            if self.warmup.len() < PERIOD_FROM_CYCLES {
                return;
            }
            self.period_ns = infer_period(&self.warmup);
            for c in std::mem::take(&mut self.warmup) {
                self.hold(c, closed);
            }
            return;
        }
        self.hold(c, closed);
    }

    /// A timer wake-up less than half a period after the held cycle's due time is part of
    /// that cycle (a paced loop has one due time a period); anything else judges the held
    /// cycle and holds this one.
    fn hold(&mut self, c: Cycle, closed: &mut Vec<Episode>) {
        let half = self.period_ns.unwrap_or(0) / 2;
        let within =
            |h: &Cycle| self.wake == Wake::Timer && !c.after_gap && c.due_ns >= h.due_ns && c.due_ns < h.due_ns + half;
        if let Some(h) = self.held.as_mut().filter(|h| within(h)) {
            h.blocked_ns += c.woken_ns.saturating_sub(h.end_ns);
            h.preempted_ns += c.running_ns.saturating_sub(c.woken_ns) + c.preempted_ns;
            h.on_cpu_ns += c.on_cpu_ns;
            h.blocked_ns += c.blocked_ns;
            h.end_ns = h.end_ns.max(c.end_ns);
            self.merged += 1;
            return;
        }
        if let Some(h) = self.held.replace(c) {
            self.judge(h, closed);
        }
    }

    fn judge(&mut self, c: Cycle, closed: &mut Vec<Episode>) {
        // A thread with no period (too few cycles to infer one) and no deadline is counted and
        // measured, not judged: there is nothing to be late against.
        let period = self.period_ns.or(self.deadline_ns);
        let deadline = self.deadline_ns.or(self.period_ns);
        // Periods swallowed: the thread's next due time came a period or more after the
        // last (a paced loop moves its next expiry on past the periods it missed). Across a
        // gap in the record, the interval says nothing.
        if c.after_gap {
            self.record_gaps += 1;
        }
        if c.unfinished {
            self.unfinished += 1;
        }
        let swallowed = match (self.wake, self.last_due_ns, self.period_ns) {
            (Wake::Timer, Some(last), Some(period)) if c.due_ns > last && !c.after_gap => {
                let period = period.max(1);
                ((c.due_ns - last + period / 2) / period).saturating_sub(1)
            }
            _ => 0,
        };
        let period = period.unwrap_or(0);
        self.last_due_ns = Some(c.due_ns);
        self.cycles += 1;
        let (latency, response) = (c.latency_ns(), c.response_ns());
        self.latency.saturating_record(latency.max(1));
        self.switch_latency.saturating_record(c.switch_latency_ns().max(1));
        self.sleep_returns += u64::from(c.returned_ns.is_some());
        self.response.saturating_record(response.max(1));
        self.on_cpu.saturating_record(c.on_cpu_ns.max(1));
        if latency > self.threshold_ns {
            self.over_threshold += 1;
        }
        let late = deadline.is_some_and(|d| response > d);
        if swallowed > 0 {
            self.skipped += swallowed;
            let e = self.episode_at(c.due_ns.saturating_sub(swallowed * period));
            e.skipped += swallowed;
            e.end_ns = e.end_ns.max(c.due_ns);
        }
        if late {
            self.late += 1;
            let e = self.episode_at(c.due_ns);
            e.late += 1;
            e.end_ns = e.end_ns.max(c.end_ns);
            e.worst_latency_ns = e.worst_latency_ns.max(latency);
            e.worst_response_ns = e.worst_response_ns.max(response);
            e.worst_fire_delay_ns = e.worst_fire_delay_ns.max(c.fire_delay_ns());
            e.on_cpu_ns += c.on_cpu_ns;
            e.preempted_ns += c.preempted_ns;
            e.blocked_ns += c.blocked_ns;
            if !e.cpus.contains(&c.cpu) && e.cpus.len() < EPISODE_CPUS {
                e.cpus.push(c.cpu);
            }
        } else {
            self.on_time += 1;
            closed.extend(self.open.take());
        }
        if swallowed > 0 && !late {
            // The cycle after the stall ran in time; the stall's CPU is where it ran.
            if let Some(e) = closed.last_mut().filter(|e| e.tid == self.tid && e.cpus.is_empty()) {
                e.cpus.push(c.cpu);
            }
        }
    }

    /// The open episode, opened at `start_ns` if there is none.
    fn episode_at(&mut self, start_ns: u64) -> &mut Episode {
        self.open.get_or_insert_with(|| Episode {
            tid: self.tid,
            wake: self.wake,
            start_ns,
            end_ns: start_ns,
            late: 0,
            skipped: 0,
            worst_latency_ns: 0,
            worst_response_ns: 0,
            worst_fire_delay_ns: 0,
            on_cpu_ns: 0,
            preempted_ns: 0,
            blocked_ns: 0,
            cpus: Vec::new(),
            explanation: Explanation::None,
            steal_ns: 0,
            runq_wait_ns: 0,
            kernel: None,
        })
    }

    /// Ends the tally: cycles still held for the period are judged on what they give, and
    /// the open episode closes.
    pub fn finish(&mut self, closed: &mut Vec<Episode>) {
        if self.period_ns.is_none() && !self.warmup.is_empty() {
            self.period_ns = infer_period(&self.warmup);
            for c in std::mem::take(&mut self.warmup) {
                self.hold(c, closed);
            }
        }
        if let Some(h) = self.held.take() {
            self.judge(h, closed);
        }
        closed.extend(self.open.take());
    }

    pub fn report(
        &self,
        comm: &str,
        by_explanation: BTreeMap<Explanation, u64>,
        unseen_switch_ins: u64,
    ) -> ThreadReport {
        ThreadReport {
            tid: self.tid,
            comm: comm.to_owned(),
            wake: self.wake,
            period_ns: self.period_ns,
            period_inferred: self.period_inferred,
            deadline_ns: self.deadline_ns(),
            threshold_ns: self.threshold_ns,
            cycles: self.cycles,
            on_time: self.on_time,
            late: self.late,
            skipped: self.skipped,
            over_threshold: self.over_threshold,
            merged: self.merged,
            record_gaps: self.record_gaps,
            unfinished: self.unfinished,
            latency_ns: percentiles(&self.latency),
            switch_latency_ns: percentiles(&self.switch_latency),
            sleep_returns: self.sleep_returns,
            latency_min_ns: self.latency.min(),
            latency_mean_ns: self.latency.mean(),
            response_ns: percentiles(&self.response),
            on_cpu_ns: percentiles(&self.on_cpu),
            bad_cycles_by_explanation: by_explanation,
            unseen_switch_ins,
        }
    }

    pub fn latency(&self) -> &Histogram<u64> {
        &self.latency
    }
}

/// The median interval between consecutive due times: the period a paced loop keeps, robust
/// to the few intervals a stall stretched.
pub fn infer_period(cycles: &[Cycle]) -> Option<u64> {
    let mut gaps: Vec<u64> =
        cycles.windows(2).map(|w| w[1].due_ns.saturating_sub(w[0].due_ns)).filter(|&g| g > 0).collect();
    if gaps.is_empty() {
        return None;
    }
    gaps.sort_unstable();
    Some(gaps[gaps.len() / 2])
}

/// A thread's line in the report.
#[derive(Debug, Clone, Serialize)]
pub struct ThreadReport {
    pub tid: u32,
    pub comm: String,
    pub wake: Wake,
    pub period_ns: Option<u64>,
    pub period_inferred: bool,
    pub deadline_ns: Option<u64>,
    pub threshold_ns: u64,
    pub cycles: u64,
    pub on_time: u64,
    pub late: u64,
    pub skipped: u64,
    /// Cycles whose wake-up latency was over `threshold_ns`.
    pub over_threshold: u64,
    /// Timer wake-ups less than half a period after a cycle's due time, merged into it (a
    /// timed wait within the cycle that timed out).
    pub merged: u64,
    /// Cycles after a gap in the record (lost events, a cycle it could not rebuild): no
    /// skipped periods are counted across one.
    pub record_gaps: u64,
    /// Cycles still running, or not yet run, when the observation ended (judged on what they
    /// had taken by then).
    pub unfinished: u64,
    /// Wake-up latency: from due (the programmed expiry) to the return from its sleep, where
    /// the record has it (`sleep_returns` of the cycles), else to the switch to it.
    pub latency_ns: Percentiles,
    /// From due to the switch to it, for every cycle: the kernel's share.
    pub switch_latency_ns: Percentiles,
    pub sleep_returns: u64,
    pub latency_min_ns: u64,
    pub latency_mean_ns: f64,
    /// From due to blocked again (the cycle's work done).
    pub response_ns: Percentiles,
    pub on_cpu_ns: Percentiles,
    /// Bad cycles (late and skipped) by their episode's explanation.
    pub bad_cycles_by_explanation: BTreeMap<Explanation, u64>,
    /// Switches to this thread the record did not show (see `kernel_record`).
    pub unseen_switch_ins: u64,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cycle(due: u64, latency: u64, work: u64) -> Cycle {
        Cycle {
            tid: 7,
            wake: Wake::Timer,
            due_ns: due,
            fired_ns: due + latency / 2,
            woken_ns: due + latency / 2,
            running_ns: due + latency,
            returned_ns: None,
            end_ns: due + latency + work,
            on_cpu_ns: work,
            preempted_ns: 0,
            blocked_ns: 0,
            cpu: 1,
            expires_ns: due,
            after_gap: false,
            unfinished: false,
        }
    }

    const T: u64 = 1_000_000;

    #[test]
    fn the_period_is_inferred_and_a_late_cycle_and_a_stall_make_episodes_of_their_own() {
        let j = Judgement { period_ns: None, deadline_ns: None, threshold_ns: 100_000 };
        let mut a = ThreadAccount::new(7, Wake::Timer, &j);
        let mut closed = Vec::new();
        let mut due = 10 * T;
        for k in 0..200u64 {
            let latency = match k {
                100 => 150_000,   // over the threshold, on time
                120 => 1_200_000, // woke after its deadline: late
                _ => 10_000,
            };
            a.push(cycle(due, latency, 5_000), &mut closed);
            // After cycle 150 the thread stalls 3.2 periods: three periods swallowed.
            due += if k == 150 { 4 * T } else { T };
        }
        a.finish(&mut closed);
        assert_eq!(a.period_ns(), Some(T));
        assert_eq!((a.cycles, a.late, a.skipped, a.over_threshold, a.on_time), (200, 1, 3, 2, 199));
        let [late, stall] = &closed[..] else { panic!("{closed:?}") };
        assert_eq!((late.late, late.skipped, late.start_ns, late.worst_latency_ns), (1, 0, 130 * T, 1_200_000));
        assert_eq!((stall.late, stall.skipped, stall.start_ns, stall.cpus.clone()), (0, 3, 161 * T, vec![1]));
    }

    #[test]
    fn a_second_timer_within_a_cycle_is_part_of_it_not_a_cycle_of_its_own() {
        let j = Judgement { period_ns: Some(T), deadline_ns: None, threshold_ns: 100_000 };
        let mut a = ThreadAccount::new(7, Wake::Timer, &j);
        let mut closed = Vec::new();
        a.push(cycle(0, 10_000, 5_000), &mut closed);
        // A timed wait of 300 µs inside cycle 0 that timed out, then 2 cycles on time.
        a.push(cycle(300_000, 5_000, 5_000), &mut closed);
        a.push(cycle(T, 10_000, 5_000), &mut closed);
        a.push(cycle(2 * T, 10_000, 5_000), &mut closed);
        a.finish(&mut closed);
        assert_eq!((a.cycles, a.merged, a.skipped, a.late), (3, 1, 0, 0));
        assert!(closed.is_empty(), "{closed:?}");
    }

    #[test]
    fn a_thread_with_no_period_is_measured_not_judged_and_a_gap_is_no_stall() {
        let j = Judgement { period_ns: None, deadline_ns: None, threshold_ns: 100_000 };
        let mut a = ThreadAccount::new(7, Wake::Woken, &j);
        let mut closed = Vec::new();
        a.push(cycle(0, 10_000, 5_000_000), &mut closed);
        a.finish(&mut closed);
        assert_eq!((a.cycles, a.late, a.skipped, a.period_ns()), (1, 0, 0, None));
        assert!(closed.is_empty(), "{closed:?}");
        // With a period: a due time 10 periods on, after a gap in the record, is no stall.
        let j = Judgement { period_ns: Some(T), deadline_ns: None, threshold_ns: 100_000 };
        let mut a = ThreadAccount::new(7, Wake::Timer, &j);
        a.push(cycle(0, 10_000, 5_000), &mut closed);
        a.push(Cycle { after_gap: true, ..cycle(10 * T, 10_000, 5_000) }, &mut closed);
        a.finish(&mut closed);
        assert_eq!((a.cycles, a.skipped, a.record_gaps), (2, 0, 1));
    }

    #[test]
    fn a_given_period_and_deadline_judge_from_the_first_cycle() {
        let j = Judgement { period_ns: Some(T), deadline_ns: Some(T / 2), threshold_ns: 100_000 };
        let mut a = ThreadAccount::new(7, Wake::Timer, &j);
        let mut closed = Vec::new();
        a.push(cycle(0, 10_000, 600_000), &mut closed);
        a.push(cycle(T, 10_000, 100_000), &mut closed);
        a.finish(&mut closed);
        assert_eq!((a.cycles, a.late), (2, 1));
        assert_eq!(closed.len(), 1);
    }
}
