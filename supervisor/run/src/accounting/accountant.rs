//! The accountant on the stream: samples in, accounted cycles and closed episodes out.

use std::collections::{BTreeMap, VecDeque};

use hdrhistogram::Histogram;
use tightloop::contract::{state_flags, torque_flags, StateSample, Telemetry};
use tightloop_host::host::{HostSample, Role};
use tightloop_kernel::KernelSample;

use super::explain::{explain, KernelWindow, STEAL_TOLERANCE_NS};
use super::vocabulary::{Cause, Episode, Explanation, Outcome};
use super::{histogram, Accounting, EpisodeTally, KEPT_EPISODES};

fn record(h: &mut Histogram<u64>, v: u64) {
    // Saturates at the top bound rather than failing: a 10-minute stall is still recorded.
    h.saturating_record(v.max(1));
}

/// Host readings kept while the run has no clock (8 s of them).
pub const UNCLOCKED_HOST_READINGS: usize = 4096;
/// An episode waits for the kernel's record to cover this much past its end (the reader
/// drains the kernel's buffers every 5 ms)...
const KERNEL_LAG_NS: u64 = 20_000_000;
/// ... but no longer than this past its end in host readings: a record that stopped coming
/// explains nothing more.
const KERNEL_PATIENCE_NS: u64 = 1_000_000_000;
/// Kernel samples kept while the run has no clock.
const UNCLOCKED_KERNEL_SAMPLES: usize = 4096;

/// A cycle is accounted once the newest state is this far past it (at least 64 cycles and
/// 100 ms), so that its telemetry and the state that reports on its torque have arrived.
pub fn resolution_lag(period_ns: u64) -> u64 {
    (100_000_000 / period_ns.max(1)).max(64)
}

/// One accounted cycle, with the samples it was read from (for the trace and the figures).
#[derive(Debug, Clone, Copy)]
pub struct Resolved {
    pub k: u64,
    pub outcome: Outcome,
    pub state: Option<StateSample>,
    pub telemetry: Option<Telemetry>,
    /// State k+1, which carries F and the torque applied in cycle k.
    pub next_state: Option<StateSample>,
}

#[derive(Debug, Clone, Copy, Default)]
struct Slot {
    state: Option<StateSample>,
    /// The primary controller's answer, and a hot standby's.
    telemetry: Option<Telemetry>,
    standby: Option<Telemetry>,
    /// The state published after the wake-up for cycle k+1: whether k's torque was taken.
    report: Option<StateSample>,
}

impl Slot {
    /// The answer of the controller the plant took k's torque from: the standby's once
    /// state k says the standby is the active one, else the primary's.
    fn active(&self) -> Option<Telemetry> {
        match self.state {
            Some(s) if s.flags & state_flags::STANDBY_ACTIVE != 0 => self.standby,
            _ => self.telemetry,
        }
    }
}

/// An episode and the longest spin gap each process reported in it (plant from its states,
/// controller from its telemetry), for the cycles of the episode and the one after it.
#[derive(Debug, Clone, Copy)]
pub(super) struct Pending {
    pub(super) episode: Episode,
    pub(super) gaps: [u64; 2],
    /// The longest compute the active controller reported in it.
    pub(super) compute_ns: u64,
    /// The longest the plant's driver callbacks took between two of its states in it.
    pub(super) callback_ns: u64,
}

impl Pending {
    fn see(&mut self, slot: Option<&Slot>) {
        if let Some(slot) = slot {
            if let Some(s) = slot.state {
                self.gaps[Role::Plant as usize] = self.gaps[Role::Plant as usize].max(s.wait_gap_ns);
                self.callback_ns = self.callback_ns.max(s.callback_ns);
            }
            if let Some(t) = slot.active() {
                self.gaps[Role::Controller as usize] = self.gaps[Role::Controller as usize].max(t.wait_gap_ns);
                self.compute_ns = self.compute_ns.max(t.compute_ns);
            }
        }
    }
}

/// The accounting on the stream: states, telemetry and host readings are pushed as they
/// arrive, cycles come out accounted [`resolution_lag`] states behind, and memory depends on
/// the lag and the episodes, never on the run's length. The same pushes in the same order
/// give the same accounting, which is what lets `tightloop report` rebuild a run's report
/// from its recording.
pub struct Accountant {
    acc: Accounting,
    lag: u64,
    window: BTreeMap<u64, Slot>,
    next_j: u64,
    newest: Option<u64>,
    /// The first state that says the standby is the active controller.
    takeover_k: Option<u64>,
    /// Cycles [from, to) the plant never ran.
    skips: Vec<(u64, u64)>,
    host: VecDeque<HostSample>,
    /// Steal grew on a loop core at some reading of the run: a host that steals (a VM).
    host_steals: bool,
    open: Option<Pending>,
    closed: VecDeque<Pending>,
    misses_in_row: u64,
    skipped_in_row: u64,
    finishing: bool,
    kernel: Option<KernelRecord>,
}

/// The kernel's samples the open and pending episodes may still need, the cores of the two
/// roles (for interrupts), and how far the record is complete.
struct KernelRecord {
    samples: VecDeque<KernelSample>,
    cores: [u32; 2],
    covered_ns: u64,
}

impl Accountant {
    pub fn new(period_ns: u64) -> Self {
        Self {
            acc: Accounting {
                period_ns,
                t0_ns: None,
                cycles: 0,
                episodes: Vec::new(),
                tally: EpisodeTally::default(),
                on_time: 0,
                late: 0,
                unanswered: 0,
                rejected: 0,
                skipped: 0,
                lost: 0,
                max_misses_in_a_row: 0,
                max_skipped_in_a_row: 0,
                jitter: histogram(),
                latency: histogram(),
                latency_to_send: histogram(),
                compute: histogram(),
                controller_faults: 0,
                duplicates: 0,
                after_resolution: 0,
                kernel_events: 0,
                kernel_lost: 0,
                kernel_holes: 0,
                kernel_gave_up: 0,
            },
            lag: resolution_lag(period_ns),
            window: BTreeMap::new(),
            next_j: 0,
            newest: None,
            takeover_k: None,
            skips: Vec::new(),
            host: VecDeque::new(),
            host_steals: false,
            open: None,
            closed: VecDeque::new(),
            misses_in_row: 0,
            skipped_in_row: 0,
            finishing: false,
            kernel: None,
        }
    }

    /// The run has the kernel's record of its cores (`cores` indexed by [`Role`]): episodes
    /// wait for it to cover their window and are explained with it.
    pub fn expect_kernel_record(&mut self, cores: [u32; 2]) {
        self.kernel = Some(KernelRecord { samples: VecDeque::new(), cores, covered_ns: 0 });
    }

    pub fn push_kernel(&mut self, s: KernelSample) {
        let Some(k) = self.kernel.as_mut() else { return };
        match s {
            KernelSample::Progress { t_ns, events, lost, holes } => {
                k.covered_ns = k.covered_ns.max(t_ns);
                self.acc.kernel_events = events;
                self.acc.kernel_lost = lost;
                self.acc.kernel_holes = holes;
            }
            s => k.samples.push_back(s),
        }
    }

    fn ideal(&self, j: u64) -> u64 {
        self.acc.t0_ns.map_or(0, |t0| t0.saturating_add(j.saturating_mul(self.acc.period_ns)))
    }

    pub fn push_state(&mut self, s: StateSample) {
        if s.k < self.next_j || self.window.get(&s.k).is_some_and(|slot| slot.state.is_some()) {
            if s.k < self.next_j {
                self.acc.after_resolution += 1;
            } else {
                self.acc.duplicates += 1;
            }
            return;
        }
        // t0 from the first state that woke on the clock; arithmetic that a foreign plant's
        // garbage could overflow saturates instead.
        if self.acc.t0_ns.is_none() && s.ideal_ns > 0 {
            self.acc.t0_ns = s.ideal_ns.checked_sub(s.woke_for().saturating_mul(self.acc.period_ns));
        }
        if s.ideal_ns > 0 {
            record(&mut self.acc.jitter, s.start_ns.saturating_sub(s.ideal_ns));
        }
        let woke_for = s.woke_for();
        if woke_for < s.k {
            self.skips.push((woke_for, s.k));
        }
        if woke_for > self.next_j {
            self.window.entry(woke_for - 1).or_default().report = Some(s);
        }
        if s.flags & state_flags::STANDBY_ACTIVE != 0 && self.takeover_k.is_none_or(|t| s.k < t) {
            self.takeover_k = Some(s.k);
        }
        self.window.entry(s.k).or_default().state = Some(s);
        self.newest = Some(self.newest.map_or(s.k, |n| n.max(s.k)));
    }

    /// Telemetry of either controller: each cycle is accounted with the answer of the one
    /// the plant took its torque from (state k says which), whatever order they came in.
    pub fn push_telemetry(&mut self, t: Telemetry) {
        let standby = t.sender == tightloop::contract::sender::STANDBY;
        if t.k < self.next_j {
            // Late for the accounting: a fault only if it was the active controller's answer.
            let active_was_standby = self.takeover_k.is_some_and(|k| t.k >= k);
            self.acc.after_resolution += u64::from(standby == active_was_standby);
            return;
        }
        let slot = self.window.entry(t.k).or_default();
        let field = if standby { &mut slot.standby } else { &mut slot.telemetry };
        if field.is_some() {
            self.acc.duplicates += 1;
        } else {
            *field = Some(t);
        }
    }

    pub fn push_host(&mut self, h: HostSample) {
        if let Some(last) = self.host.back() {
            self.host_steals |= h.steal_ns.iter().zip(last.steal_ns).any(|(now, before)| *now > before);
        }
        self.host.push_back(h);
    }

    /// The next accounted cycle, if one is due; call until None after every push.
    pub fn pop(&mut self) -> Option<Resolved> {
        let resolved = self.resolve();
        self.explain_due();
        resolved
    }

    fn resolve(&mut self) -> Option<Resolved> {
        let newest = self.newest?;
        let j = self.next_j;
        if j >= newest || (!self.finishing && newest - j < self.lag) {
            return None;
        }
        self.next_j += 1;
        self.skips.retain(|&(_, to)| to > j);
        let skipped = self.skips.iter().any(|&(from, to)| from <= j && j < to);
        let mut slot = self.window.remove(&j).unwrap_or_default();
        slot.telemetry = slot.active();
        let (ideal, deadline, clocked) = (self.ideal(j), self.ideal(j + 1), self.acc.t0_ns.is_some());
        let acc = &mut self.acc;
        if let Some(t) = slot.telemetry {
            record(&mut acc.compute, t.compute_ns);
            if let Some(s) = slot.state {
                record(&mut acc.latency_to_send, t.sent_ns.saturating_sub(s.published_ns));
            }
            acc.controller_faults += u64::from(t.flags & torque_flags::FAULT != 0);
        }
        let outcome = if skipped {
            Outcome::Skipped
        } else {
            match (slot.state, slot.report) {
                (Some(state), Some(report)) => {
                    let outcome = outcome_of(&state, &report, slot.telemetry, ideal, deadline, clocked);
                    if outcome == Outcome::OnTime {
                        record(&mut acc.latency, report.torque_taken_ns.saturating_sub(state.published_ns));
                    }
                    outcome
                }
                _ => Outcome::Lost,
            }
        };
        match outcome {
            Outcome::OnTime => acc.on_time += 1,
            Outcome::Late { .. } => acc.late += 1,
            Outcome::Unanswered => acc.unanswered += 1,
            Outcome::Rejected => acc.rejected += 1,
            Outcome::Skipped => acc.skipped += 1,
            Outcome::Lost => acc.lost += 1,
        }
        acc.cycles += 1;
        // A skipped cycle neither counts as a miss in a row nor ends a run of them (the
        // plant's own counter behaves the same); an applied torque ends both runs.
        if outcome.is_miss() {
            self.misses_in_row += 1;
        } else if outcome == Outcome::OnTime {
            self.misses_in_row = 0;
        }
        self.skipped_in_row = if outcome == Outcome::Skipped { self.skipped_in_row + 1 } else { 0 };
        acc.max_misses_in_a_row = acc.max_misses_in_a_row.max(self.misses_in_row);
        acc.max_skipped_in_a_row = acc.max_skipped_in_a_row.max(self.skipped_in_row);
        self.episode_step(j, outcome, &slot);
        let next_state = self.window.get(&(j + 1)).and_then(|s| s.state);
        Some(Resolved { k: j, outcome, state: slot.state, telemetry: slot.telemetry, next_state })
    }

    /// Consecutive cycles with the same cause make one episode; the cycle after an episode
    /// still counts for its spin gaps (a stall shows in the sample published once it ends).
    fn episode_step(&mut self, j: u64, outcome: Outcome, slot: &Slot) {
        let cause = outcome.cause();
        let skipped = outcome == Outcome::Skipped;
        let (start_ns, end_ns) = (self.ideal(j), self.ideal(j + 1));
        if let Some(open) = self.open.as_mut() {
            if Some(open.episode.cause) == cause && open.episode.skipped == skipped {
                open.episode.cycles += 1;
                open.episode.end_ns = end_ns;
                open.see(Some(slot));
                return;
            }
            open.see(Some(slot));
            self.closed.extend(self.open.take());
        }
        if let Some(cause) = cause {
            let mut p = Pending {
                episode: Episode {
                    cause,
                    skipped,
                    first_k: j,
                    cycles: 1,
                    start_ns,
                    end_ns,
                    explanation: Explanation::None,
                    steal_ns: 0,
                    spin_gap_ns: 0,
                    runq_wait_ns: 0,
                    kernel: None,
                },
                gaps: [0; 2],
                compute_ns: 0,
                callback_ns: 0,
            };
            p.see(Some(slot));
            self.open = Some(p);
        }
    }

    /// Explains the closed episodes whose window the host's record now covers, and forgets
    /// the host readings that no episode can still need.
    fn explain_due(&mut self) {
        while let Some(p) = self.closed.front() {
            let end = p.episode.end_ns;
            let host_to = self.host.back().map_or(0, |h| h.t_ns);
            let kernel_covered = self.kernel.as_ref().is_none_or(|k| k.covered_ns >= end.saturating_add(KERNEL_LAG_NS));
            let gave_up = !kernel_covered && host_to >= end.saturating_add(KERNEL_PATIENCE_NS);
            let covered = p.episode.start_ns == 0
                || self.finishing
                || (host_to >= end.saturating_add(STEAL_TOLERANCE_NS) && (kernel_covered || gave_up));
            if !covered {
                break;
            }
            self.acc.kernel_gave_up += u64::from(gave_up && !self.finishing && p.episode.start_ns != 0);
            let mut p = self.closed.pop_front().expect("a closed episode");
            let kernel = self.kernel.as_mut().map(|k| KernelWindow {
                samples: &k.samples.make_contiguous()[..],
                cores: k.cores,
                standby_active: self.takeover_k.is_some_and(|t| p.episode.first_k >= t),
                complete: !gave_up,
            });
            explain(&mut p, self.host.make_contiguous(), self.host_steals, self.acc.period_ns, kernel);
            self.acc.tally.add(&p.episode, self.acc.period_ns);
            if self.acc.episodes.len() < KEPT_EPISODES {
                self.acc.episodes.push(p.episode);
            }
        }
        let oldest = [self.closed.front(), self.open.as_ref()]
            .into_iter()
            .flatten()
            .map(|p| p.episode.start_ns)
            .chain([self.ideal(self.next_j)])
            .min()
            .unwrap_or(0);
        let keep_from = oldest.saturating_sub(STEAL_TOLERANCE_NS);
        while self.host.len() >= 2 && self.host[1].t_ns <= keep_from {
            self.host.pop_front();
        }
        // No clock (lockstep, or before the first clocked state): no episode is explained by
        // the host, so only the latest readings are kept.
        if let Some(k) = self.kernel.as_mut() {
            // Roughly in time order (the reader merges the CPUs' buffers): what ended before
            // the oldest window any episode can still need goes.
            while k.samples.front().is_some_and(|s| s.end_ns() < keep_from) {
                k.samples.pop_front();
            }
        }
        if self.acc.t0_ns.is_none() {
            while self.host.len() > UNCLOCKED_HOST_READINGS {
                self.host.pop_front();
            }
            if let Some(k) = self.kernel.as_mut() {
                while k.samples.len() > UNCLOCKED_KERNEL_SAMPLES {
                    k.samples.pop_front();
                }
            }
        }
    }

    /// The run is over: accounts every cycle up to the newest state (whose deadline came
    /// with the state after it, or never) and explains every episode.
    pub fn finish(&mut self) -> impl Iterator<Item = Resolved> + '_ {
        self.finishing = true;
        std::iter::from_fn(move || {
            let r = self.resolve();
            if r.is_none() {
                if let Some(mut open) = self.open.take() {
                    let after = self.window.get(&(open.episode.first_k + open.episode.cycles)).copied();
                    open.see(after.as_ref());
                    self.closed.push_back(open);
                }
            }
            self.explain_due();
            r
        })
    }

    /// The accounting so far (complete once `finish` has been drained).
    pub fn accounting(&self) -> &Accounting {
        &self.acc
    }

    pub fn into_accounting(self) -> Accounting {
        self.acc
    }

    /// Cycles held, waiting for their outcome (bounded by the lag).
    #[cfg(test)]
    pub(super) fn cycles_held(&self) -> usize {
        self.window.len()
    }
}

fn outcome_of(
    state: &StateSample,
    report: &StateSample,
    telemetry: Option<Telemetry>,
    ideal_ns: u64,
    deadline_ns: u64,
    clocked: bool,
) -> Outcome {
    // Applied, and (where the run is clocked) sent by the deadline: a plant that takes a
    // torque sent after it, because it woke late itself, has not met the deadline.
    if report.flags & state_flags::MISSED == 0 && !(clocked && report.torque_sent_ns > deadline_ns) {
        return Outcome::OnTime;
    }
    if report.flags & state_flags::REJECTED != 0 {
        return Outcome::Rejected;
    }
    let Some(t) = telemetry else { return Outcome::Unanswered };
    if !clocked {
        // Lockstep has no deadline: an answer the plant did not take came after it gave up.
        return Outcome::Late { cause: Cause::ControllerWake, lateness_ns: 0 };
    }
    let lateness_ns = t.sent_ns.saturating_sub(deadline_ns);
    let cause = if t.sent_ns <= deadline_ns {
        Cause::Transport
    } else if t.received_ns > deadline_ns {
        // The state reached the controller too late: whose delay was the larger part of it?
        let plant_delay = state.published_ns.saturating_sub(ideal_ns);
        let wake_delay = t.received_ns.saturating_sub(state.published_ns);
        if plant_delay >= wake_delay {
            Cause::PlantStall
        } else {
            Cause::ControllerWake
        }
    } else {
        Cause::ComputeOverrun
    };
    Outcome::Late { cause, lateness_ns }
}
