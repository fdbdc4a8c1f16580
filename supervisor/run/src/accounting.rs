//! Deadline accounting on the one clock: every cycle of a run gets one outcome, every miss
//! and skip a cause read from the timestamps, and every episode of them an explanation from
//! the host's own record (steal, CPU gaps, run-queue waits). Pure: no IPC, no files, so
//! that it is tested on synthetic timelines.
//!
//! Cycle j is published as state j at its ideal start t0 + jT; its deadline is the next
//! cycle's ideal start t0 + (j+1)T, when the plant takes the torque that answers j. The state
//! the plant publishes after that wake-up says whether it did (`MISSED`, `REJECTED`), so the
//! outcome of j is read from state j, its telemetry, and the first state published after it.

use std::collections::{BTreeMap, VecDeque};

use hdrhistogram::Histogram;
use serde::Serialize;
use tightloop::contract::{state_flags, torque_flags, StateSample, Telemetry};
use tightloop::scenario::DeadlineBudget;
use tightloop_host::host::{HostSample, Role};
use tightloop_kernel::{Evidence, KernelSample};
pub use tightloop_record::measure::{fmt_ns, histogram};

/// Why a cycle's torque was not applied at its deadline (or why the cycle never ran).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Cause {
    /// The plant woke a period or more late (skipped cycles), or published its state so late
    /// that the state reached the controller after the deadline.
    PlantStall,
    /// The state was published in time but reached the controller after the deadline.
    ControllerWake,
    /// The controller had the state in time but sent the torque after the deadline.
    ComputeOverrun,
    /// The torque was sent before the deadline but the plant did not have it at its wake-up.
    Transport,
    /// The controller never answered the state.
    ControllerSilent,
    /// The controller answered with a torque the plant rejected (not finite, over the limit,
    /// or flagged FAULT).
    ControllerFault,
}

impl Cause {
    pub const ALL: [Cause; 6] = [
        Cause::PlantStall,
        Cause::ControllerWake,
        Cause::ComputeOverrun,
        Cause::Transport,
        Cause::ControllerSilent,
        Cause::ControllerFault,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Cause::PlantStall => "plant_stall",
            Cause::ControllerWake => "controller_wake",
            Cause::ComputeOverrun => "compute_overrun",
            Cause::Transport => "transport",
            Cause::ControllerSilent => "controller_silent",
            Cause::ControllerFault => "controller_fault",
        }
    }

    /// The processes whose lateness this cause is.
    fn late_roles(self) -> &'static [Role] {
        match self {
            Cause::PlantStall => &[Role::Plant],
            Cause::Transport => &[Role::Controller, Role::Plant],
            _ => &[Role::Controller],
        }
    }
}

/// The outcome of one cycle.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case", tag = "outcome")]
pub enum Outcome {
    /// The plant applied the answer at the cycle's deadline.
    OnTime,
    /// Answered, but not taken at the deadline: the torque was sent `lateness_ns` after it
    /// (0 for a transport delay).
    Late { cause: Cause, lateness_ns: u64 },
    /// Never answered.
    Unanswered,
    /// Answered with a torque the plant rejected.
    Rejected,
    /// The plant woke a period or more late and never ran this cycle.
    Skipped,
    /// The supervisor has no record of the cycle's state (a recording gap).
    Lost,
}

impl Outcome {
    pub fn cause(self) -> Option<Cause> {
        match self {
            Outcome::OnTime | Outcome::Lost => None,
            Outcome::Late { cause, .. } => Some(cause),
            Outcome::Unanswered => Some(Cause::ControllerSilent),
            Outcome::Rejected => Some(Cause::ControllerFault),
            Outcome::Skipped => Some(Cause::PlantStall),
        }
    }

    pub fn is_miss(self) -> bool {
        matches!(self, Outcome::Late { .. } | Outcome::Unanswered | Outcome::Rejected)
    }

    pub fn name(self) -> &'static str {
        match self {
            Outcome::OnTime => "on_time",
            Outcome::Late { .. } => "late",
            Outcome::Unanswered => "unanswered",
            Outcome::Rejected => "rejected",
            Outcome::Skipped => "skipped",
            Outcome::Lost => "lost",
        }
    }
}

/// What explains an episode of misses or skips: the evidence that accounts for the most of
/// it (see `explain`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Explanation {
    /// The hypervisor took the late process's core: steal grew on it during the episode.
    HostSteal,
    /// The kernel's record: a timer of the late process fired late against its programmed
    /// expiry, so the CPU was not running when it was due (the host did not run the vCPU).
    TimerLate,
    /// The late process's own spin loop saw the CPU taken from it while it waited on no run
    /// queue: the host or the kernel (interrupts), not another task.
    HostGap,
    /// Another task ran on the late process's core while it was runnable. Not the host: a
    /// scheduling matter of this machine, the user's to fix (SCHED_FIFO, isolcpus). With
    /// the kernel's record the episode names the task (`kernel.culprit`).
    Preempted,
    /// The kernel's record: the late process was woken, but its CPU ran nothing until it ran:
    /// the exit latency of an idle state, or, with PM QoS held at 0 (the CPU polls), a
    /// vCPU the host had not run. The host's, like steal.
    WakeFromIdle,
    /// The kernel's record: interrupts on the late process's core took the time.
    Interrupts,
    /// The kernel's record: the late process held its CPU and was slow by itself (its own
    /// compute, page faults); nothing took the CPU from it.
    OnCpu,
    /// No evidence of any kind.
    None,
}

impl Explanation {
    pub const ALL: [Explanation; 8] = [
        Explanation::HostSteal,
        Explanation::TimerLate,
        Explanation::HostGap,
        Explanation::Preempted,
        Explanation::WakeFromIdle,
        Explanation::Interrupts,
        Explanation::OnCpu,
        Explanation::None,
    ];

    /// The host took the time (the hypervisor), not this machine's tasks or the loop.
    pub fn by_host(self) -> bool {
        matches!(
            self,
            Explanation::HostSteal | Explanation::HostGap | Explanation::TimerLate | Explanation::WakeFromIdle
        )
    }
}

/// Consecutive cycles with the same cause.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Episode {
    pub cause: Cause,
    /// Skipped cycles (the plant never ran them), or misses (the plant held a torque).
    pub skipped: bool,
    pub first_k: u64,
    pub cycles: u64,
    /// Ideal start of the first cycle and deadline of the last (0 in lockstep).
    pub start_ns: u64,
    pub end_ns: u64,
    pub explanation: Explanation,
    /// Steal on the late process's core in the episode's window, ns.
    pub steal_ns: u64,
    /// The longest spin gap the late process reported in the episode, ns.
    pub spin_gap_ns: u64,
    /// Run-queue wait of the late process in the episode's window, ns.
    pub runq_wait_ns: u64,
    /// The kernel's record of the window, where the run had one.
    pub kernel: Option<Evidence>,
}

impl Episode {
    pub fn length_ns(&self, period_ns: u64) -> u64 {
        self.cycles * period_ns
    }
}

/// A cause's line in the report.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct CauseCount {
    pub count: u64,
    pub episodes: u64,
    pub longest_ns: u64,
}

/// The whole accounting of a run.
#[derive(Debug, Clone)]
pub struct Accounting {
    pub period_ns: u64,
    /// The plant's t0 (ideal start of cycle 0's deadline period), where the run was clocked.
    pub t0_ns: Option<u64>,
    /// Cycles with an outcome: k = 0 .. cycles-1 (every cycle whose deadline came).
    pub cycles: u64,
    /// The first [`KEPT_EPISODES`] episodes.
    pub episodes: Vec<Episode>,
    pub tally: EpisodeTally,
    pub on_time: u64,
    pub late: u64,
    pub unanswered: u64,
    pub rejected: u64,
    pub skipped: u64,
    pub lost: u64,
    pub max_misses_in_a_row: u64,
    pub max_skipped_in_a_row: u64,
    /// Cycle start lateness, uncapped, ns.
    pub jitter: Histogram<u64>,
    /// State published -> torque taken by the plant, for the torques it applied, ns.
    pub latency: Histogram<u64>,
    /// State published -> torque sent by the controller, for every answer, ns.
    pub latency_to_send: Histogram<u64>,
    pub compute: Histogram<u64>,
    /// Torques the controller flagged FAULT (it could not compute a law).
    pub controller_faults: u64,
    /// Samples whose k had already arrived (kept: the first copy).
    pub duplicates: u64,
    /// Samples that arrived after their cycle was accounted (more than the resolution lag
    /// behind the newest state); the cycle kept the outcome it had without them.
    pub after_resolution: u64,
    /// The kernel's record: events read and lost, and episodes explained without it because
    /// it stopped coming.
    pub kernel_events: u64,
    pub kernel_lost: u64,
    pub kernel_gave_up: u64,
}

fn record(h: &mut Histogram<u64>, v: u64) {
    // Saturates at the top bound rather than failing: a 10-minute stall is still recorded.
    h.saturating_record(v.max(1));
}

/// The tolerance around an episode within which steal counts: /proc/stat reports steal in
/// 10 ms ticks, so an episode's steal can show up to a tick before or after it.
const STEAL_TOLERANCE_NS: u64 = 10_000_000;
/// The tolerance for run-queue waits and CPU gaps (the supervisor samples every few ms).
const SAMPLE_TOLERANCE_NS: u64 = 3_000_000;
/// Host readings kept while the run has no clock (8 s of them).
pub const UNCLOCKED_HOST_READINGS: usize = 4096;
/// A run-queue wait or CPU gap shorter than this does not explain a miss (at 10 kHz, a
/// quarter period: see `min_evidence`).
const MIN_EVIDENCE_NS: u64 = 50_000;
/// An episode waits for the kernel's record to cover this much past its end (the reader
/// drains the kernel's buffers every 5 ms)...
const KERNEL_LAG_NS: u64 = 20_000_000;
/// ... but no longer than this past its end in host readings: a record that stopped coming
/// explains nothing more.
const KERNEL_PATIENCE_NS: u64 = 1_000_000_000;
/// Kernel samples kept while the run has no clock.
const UNCLOCKED_KERNEL_SAMPLES: usize = 4096;

fn min_evidence(period_ns: u64) -> u64 {
    MIN_EVIDENCE_NS.min(period_ns / 4).max(1)
}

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
struct Pending {
    episode: Episode,
    gaps: [u64; 2],
    /// The longest compute the active controller reported in it.
    compute_ns: u64,
}

impl Pending {
    fn see(&mut self, slot: Option<&Slot>) {
        if let Some(slot) = slot {
            if let Some(s) = slot.state {
                self.gaps[Role::Plant as usize] = self.gaps[Role::Plant as usize].max(s.wait_gap_ns);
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
                kernel_gave_up: 0,
            },
            lag: resolution_lag(period_ns),
            window: BTreeMap::new(),
            next_j: 0,
            newest: None,
            takeover_k: None,
            skips: Vec::new(),
            host: VecDeque::new(),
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
            KernelSample::Progress { t_ns, events, lost } => {
                k.covered_ns = k.covered_ns.max(t_ns);
                self.acc.kernel_events = events;
                self.acc.kernel_lost = lost;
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
            explain(&mut p, self.host.make_contiguous(), self.acc.period_ns, kernel);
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
}

impl Accounting {
    pub fn cycles(&self) -> u64 {
        self.cycles
    }

    pub fn deadline_misses(&self) -> u64 {
        self.late + self.unanswered + self.rejected
    }

    /// Misses and skips with no evidence of any kind. Those another task of this machine
    /// took (`Preempted`) or the loop's own slowness (`OnCpu`) are explained, under their
    /// names: the user's to fix, not the host's.
    pub fn unexplained(&self) -> u64 {
        self.tally.explained.get(&Explanation::None).copied().unwrap_or(0)
    }

    /// Misses and skips not put down to the host (everything but steal, late timers and
    /// host gaps).
    pub fn not_by_host(&self) -> u64 {
        self.tally.explained.iter().filter(|(e, _)| !e.by_host()).map(|(_, n)| n).sum()
    }

    /// Misses and skips per explanation.
    pub fn by_explanation(&self) -> BTreeMap<Explanation, u64> {
        self.tally.explained.clone()
    }

    /// Misses and skips per cause.
    pub fn by_cause(&self) -> Vec<(Cause, CauseCount)> {
        self.count_causes(|_| true)
    }

    /// Per cause, only the episodes whose `skipped` `pick` keeps.
    pub fn count_causes(&self, pick: impl Fn(bool) -> bool) -> Vec<(Cause, CauseCount)> {
        Cause::ALL
            .iter()
            .map(|&cause| {
                let mut c = CauseCount::default();
                for skipped in [false, true].into_iter().filter(|&s| pick(s)) {
                    if let Some(n) = self.tally.causes.get(&(cause, skipped)) {
                        c.count += n.count;
                        c.episodes += n.episodes;
                        c.longest_ns = c.longest_ns.max(n.longest_ns);
                    }
                }
                (cause, c)
            })
            .collect()
    }

    /// Every episode, counted (the list keeps the first [`KEPT_EPISODES`]).
    pub fn episodes_total(&self) -> u64 {
        self.tally.total
    }
}

/// Episodes kept in the list; the tally counts every one, so memory stays bounded on a host
/// that misses all the time.
pub const KEPT_EPISODES: usize = 1000;

/// Every episode, summed by cause (and whether skipped) and by explanation.
#[derive(Debug, Clone, Default)]
pub struct EpisodeTally {
    pub causes: BTreeMap<(Cause, bool), CauseCount>,
    pub explained: BTreeMap<Explanation, u64>,
    /// Cycles of `Preempted` episodes per named culprit ("comm (pid N, fifo 90)"), at most
    /// [`KEPT_CULPRITS`] names, the rest under "others".
    pub culprits: BTreeMap<String, u64>,
    pub total: u64,
}

/// Culprits named in the tally; past that they are summed as "others".
pub const KEPT_CULPRITS: usize = 64;

impl EpisodeTally {
    fn add(&mut self, e: &Episode, period_ns: u64) {
        let c = self.causes.entry((e.cause, e.skipped)).or_default();
        c.count += e.cycles;
        c.episodes += 1;
        c.longest_ns = c.longest_ns.max(e.length_ns(period_ns));
        *self.explained.entry(e.explanation).or_insert(0) += e.cycles;
        if e.explanation == Explanation::Preempted {
            if let Some(culprit) = e.kernel.and_then(|k| k.culprit) {
                let mut name = culprit.describe();
                if !self.culprits.contains_key(&name) && self.culprits.len() >= KEPT_CULPRITS {
                    name = "others".into();
                }
                *self.culprits.entry(name).or_insert(0) += e.cycles;
            }
        }
        self.total += 1;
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
struct KernelWindow<'a> {
    samples: &'a [KernelSample],
    cores: [u32; 2],
    standby_active: bool,
    /// The record covered the episode's window (false: it had stopped coming).
    complete: bool,
}

fn explain(p: &mut Pending, host: &[HostSample], period_ns: u64, kernel: Option<KernelWindow>) {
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
    // wait is the only sign of another task.
    let runq_preempted = if kernel_complete { 0 } else { e.runq_wait_ns };
    // Each kind of evidence with the time it accounts for; the largest explains the episode
    // (ties go to the earlier: the host before this machine's tasks).
    let candidates = [
        (Explanation::HostSteal, if e.steal_ns >= steal_needed { e.steal_ns } else { 0 }),
        (Explanation::TimerLate, k.timer_late_ns),
        (Explanation::Preempted, k.culprit_ns.max(runq_preempted)),
        (Explanation::WakeFromIdle, k.idle_ns),
        (Explanation::Interrupts, k.irq_ns),
        (Explanation::HostGap, host_gap),
    ];
    let best =
        candidates.iter().filter(|(_, ns)| *ns >= min).fold(None, |best: Option<(Explanation, u64)>, &(x, ns)| {
            if best.is_none_or(|(_, b)| ns > b) {
                Some((x, ns))
            } else {
                best
            }
        });
    e.explanation = match best {
        Some((x, _)) => x,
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

/// The run as a whole, for the verdict.
#[derive(Debug, Clone, Default)]
pub struct RunFacts {
    pub planned_cycles: u64,
    pub completed: bool,
    pub interrupted: bool,
    pub tripped_at: Option<u64>,
    pub last_k: u64,
    pub lockstep: bool,
    pub duplicates: u64,
    /// Why the run ended early, where the supervisor knows (a plant that exited, ...).
    pub ended_by: Option<String>,
}

/// The verdict's reasons; an empty list is a pass.
pub fn verdict(acc: &Accounting, facts: &RunFacts, budget: &DeadlineBudget) -> Vec<String> {
    let mut reasons = Vec::new();
    let cycles = acc.cycles().max(1) as f64;
    if !facts.completed {
        reasons.push(match (&facts.ended_by, facts.interrupted) {
            (_, true) => format!("interrupted at cycle {} of {}", facts.last_k, facts.planned_cycles),
            (Some(why), false) => format!("ended at cycle {} of {}: {why}", facts.last_k, facts.planned_cycles),
            (None, false) => format!("ended at cycle {} of {}", facts.last_k, facts.planned_cycles),
        });
    }
    if let Some(k) = facts.tripped_at {
        reasons.push(format!("the plant tripped at cycle {k}"));
    }
    let miss_ratio = acc.deadline_misses() as f64 / cycles;
    if miss_ratio > budget.max_miss_ratio {
        let causes = acc
            .count_causes(|skipped| !skipped)
            .into_iter()
            .filter(|(_, n)| n.count > 0)
            .map(|(c, n)| format!("{} {} (longest {})", c.name(), n.count, fmt_ns(n.longest_ns)))
            .collect::<Vec<_>>()
            .join(", ");
        reasons.push(format!("miss ratio {miss_ratio:.2e} > {:.2e}: {causes}", budget.max_miss_ratio));
    }
    if acc.max_misses_in_a_row > u64::from(budget.max_misses_in_a_row) {
        reasons.push(format!("{} misses in a row > {}", acc.max_misses_in_a_row, budget.max_misses_in_a_row));
    }
    let skip_ratio = acc.skipped as f64 / cycles;
    if skip_ratio > budget.max_skipped_ratio {
        let longest = acc.tally.causes.get(&(Cause::PlantStall, true)).map_or(0, |c| c.longest_ns);
        reasons.push(format!(
            "{} skipped cycles, ratio {skip_ratio:.2e} > {:.2e}: plant_stall, longest {}",
            acc.skipped,
            budget.max_skipped_ratio,
            fmt_ns(longest)
        ));
    }
    if acc.max_skipped_in_a_row > u64::from(budget.max_skipped_in_a_row) {
        reasons.push(format!("{} skipped in a row > {}", acc.max_skipped_in_a_row, budget.max_skipped_in_a_row));
    }
    if !facts.lockstep {
        let bound = (budget.latency_bound_fraction * acc.period_ns as f64) as u64;
        let at = acc.latency.value_at_quantile(budget.latency_percentile / 100.0);
        if at > bound {
            reasons.push(format!("latency p{} {} > {}", budget.latency_percentile, fmt_ns(at), fmt_ns(bound)));
        }
    }
    if acc.lost > 0 {
        reasons.push(format!("{} cycles lost from the record", acc.lost));
    }
    if acc.after_resolution > 0 {
        reasons.push(format!(
            "{} samples arrived after their cycle was accounted (the supervisor fell behind by more than the resolution lag)",
            acc.after_resolution
        ));
    }
    if facts.duplicates > 0 {
        reasons.push(format!("{} samples arrived twice", facts.duplicates));
    }
    if acc.rejected > 0 {
        reasons.push(format!("{} torques rejected by the plant (controller_fault)", acc.rejected));
    }
    if acc.controller_faults > 0 {
        reasons.push(format!("{} controller faults (no torque could be computed)", acc.controller_faults));
    }
    reasons
}

#[cfg(test)]
mod tests {
    use super::*;

    const T: u64 = 1_000_000; // 1 kHz
    const T0: u64 = 1_000_000_000;

    /// A synthetic timeline: the plant publishes each cycle 5 µs after its ideal start, the
    /// controller takes it 20 µs later, computes 2 µs, and the plant takes the torque at the
    /// next wake-up. Each test then breaks one thing.
    struct Synth {
        states: Vec<Option<StateSample>>,
        telemetry: Vec<Option<Telemetry>>,
        host: Vec<HostSample>,
    }

    fn state(k: u64) -> StateSample {
        let ideal = if k == 0 { 0 } else { T0 + k * T };
        StateSample {
            k,
            published_ns: T0 + k * T + 5_000,
            ideal_ns: ideal,
            start_ns: if k == 0 { 0 } else { ideal + 3_000 },
            q: [0.0; 2],
            dq: [0.0; 2],
            tau_applied: [0.0; 2],
            uncertainty: [0.0; 2],
            misses: 0,
            skipped: 0,
            torque_sent_ns: if k == 0 { 0 } else { T0 + (k - 1) * T + 27_000 },
            torque_taken_ns: if k == 0 { 0 } else { T0 + (k - 1) * T + 32_000 },
            wait_gap_ns: 0,
            misses_in_row: 0,
            flags: 0,
            case: 1,
            skipped_before: 0,
        }
    }

    fn telemetry(k: u64) -> Telemetry {
        let published = T0 + k * T + 5_000;
        Telemetry {
            k,
            state_ns: published,
            received_ns: published + 20_000,
            sent_ns: published + 22_000,
            compute_ns: 2_000,
            tau: [0.0; 2],
            q_a: [0.0; 2],
            dq_a: [0.0; 2],
            s: [0.0; 2],
            adaptive_bound: [0.0; 2],
            kp_hat: [0.0; 2],
            kd_hat: [0.0; 2],
            wait_gap_ns: 0,
            flags: 0,
            sender: tightloop::contract::sender::PRIMARY,
        }
    }

    impl Synth {
        fn new(cycles: u64) -> Self {
            let mut states: Vec<_> = (0..=cycles).map(|k| Some(state(k))).collect();
            if let Some(Some(last)) = states.last_mut() {
                last.flags |= state_flags::FINAL;
            }
            let telemetry = (0..=cycles).map(|k| (k < cycles).then(|| telemetry(k))).collect();
            // A quiet host: samples every 2 ms, no steal, no waits.
            let host =
                (0..=(cycles + 2) / 2).map(|i| HostSample { t_ns: T0 + i * 2 * T, ..Default::default() }).collect();
            Self { states, telemetry, host }
        }

        /// The torque answering `k` was not applied: state k+1 says MISSED.
        fn missed(&mut self, k: u64) {
            let s = self.states[k as usize + 1].as_mut().unwrap();
            s.flags |= state_flags::MISSED;
            s.torque_sent_ns = 0;
            s.torque_taken_ns = 0;
        }

        /// The plant slept through `n` periods from cycle `from`: it woke for `from` n
        /// periods late, skipped `from .. from+n`, and published `from + n`.
        fn plant_stall(&mut self, from: u64, n: u64) {
            for k in from..from + n {
                self.states[k as usize] = None;
                self.telemetry[k as usize] = None;
            }
            let s = self.states[(from + n) as usize].as_mut().unwrap();
            s.ideal_ns = T0 + from * T;
            s.start_ns = T0 + (from + n) * T + 1_000;
            s.skipped_before = n as u32;
            // At that late wake-up it took the answer to cycle from - 1, sent in time.
            s.torque_sent_ns = T0 + (from - 1) * T + 27_000;
            s.torque_taken_ns = s.start_ns + 1_000;
        }

        /// Pushed as the supervisor would see them: the host first (the order of host
        /// readings against samples does not matter), then each cycle's state and telemetry.
        fn account(&self) -> Batch {
            let mut a = Accountant::new(T);
            let mut outcomes = Vec::new();
            for h in &self.host {
                a.push_host(*h);
            }
            for (s, t) in self.states.iter().zip(&self.telemetry) {
                if let Some(s) = s {
                    a.push_state(*s);
                }
                if let Some(t) = t {
                    a.push_telemetry(*t);
                }
                outcomes.extend(std::iter::from_fn(|| a.pop()).map(|r| r.outcome));
            }
            outcomes.extend(a.finish().map(|r| r.outcome));
            assert_eq!(outcomes.len() as u64, a.accounting().cycles, "one outcome per cycle, in order");
            Batch { acc: a.into_accounting(), outcomes }
        }

        fn steal_on(&mut self, role: Role, at_ns: u64, ns: u64) {
            for h in self.host.iter_mut().filter(|h| h.t_ns >= at_ns) {
                h.steal_ns[role as usize] += ns;
            }
        }
    }

    /// The accounting and every cycle's outcome, in k order.
    struct Batch {
        acc: Accounting,
        outcomes: Vec<Outcome>,
    }

    impl std::ops::Deref for Batch {
        type Target = Accounting;
        fn deref(&self) -> &Accounting {
            &self.acc
        }
    }

    fn reasons(acc: &Accounting) -> Vec<String> {
        let facts = RunFacts { planned_cycles: acc.cycles(), completed: true, ..Default::default() };
        verdict(acc, &facts, &DeadlineBudget::default())
    }

    fn cause(acc: &Accounting, c: Cause) -> CauseCount {
        acc.by_cause().into_iter().find(|(x, _)| *x == c).unwrap().1
    }

    #[test]
    fn each_cycle_is_accounted_with_the_answer_of_the_controller_the_plant_applied() {
        use tightloop::contract::sender;
        // The primary answers cycles 0..=99 and goes silent; the standby answers every cycle
        // (late for cycles before 150, on time after), and the plant flags states 103 on.
        let mut t = Synth::new(300);
        for k in 100..300 {
            t.telemetry[k] = None;
        }
        for k in [100, 101, 102, 140] {
            t.missed(k);
        }
        for k in 103..=300 {
            t.states[k as usize].as_mut().unwrap().flags |= state_flags::STANDBY_ACTIVE;
        }
        let mut a = Accountant::new(T);
        let mut outcomes = Vec::new();
        for h in &t.host {
            a.push_host(*h);
        }
        for k in 0..=300usize {
            a.push_state(t.states[k].unwrap());
            if let Some(p) = t.telemetry[k] {
                a.push_telemetry(p);
            }
            if k < 300 {
                // The standby's answer: the same timings, or sent after the deadline up to 150.
                let mut s = telemetry(k as u64);
                s.sender = sender::STANDBY;
                if k < 150 {
                    s.sent_ns += 2 * T;
                }
                a.push_telemetry(s);
            }
            outcomes.extend(std::iter::from_fn(|| a.pop()).map(|r| r.outcome));
        }
        outcomes.extend(a.finish().map(|r| r.outcome));
        // Before the takeover the standby's late answers are not the plant's business: the
        // primary's silence is. After it, the standby's answers are the ones accounted.
        assert_eq!(outcomes[100], Outcome::Unanswered, "{:?}", &outcomes[98..106]);
        assert_eq!(outcomes[102], Outcome::Unanswered);
        assert_eq!(outcomes[120], Outcome::OnTime);
        assert!(matches!(outcomes[140], Outcome::Late { .. }), "the standby answered 140 late: {:?}", outcomes[140]);
        assert_eq!(outcomes[200], Outcome::OnTime);
        // A shadow's answer that comes after its cycle was accounted is no fault; the active
        // controller's is.
        a.push_telemetry(Telemetry { k: 5, sender: sender::STANDBY, ..telemetry(5) });
        assert_eq!(a.accounting().after_resolution, 0);
        a.push_telemetry(telemetry(5));
        assert_eq!(a.accounting().after_resolution, 1);
    }

    #[test]
    fn a_clean_timeline_passes_with_every_cycle_on_time() {
        let acc = Synth::new(1000).account();
        assert_eq!(acc.cycles(), 1000);
        assert_eq!(acc.on_time, 1000);
        assert!(acc.episodes.is_empty());
        assert!((3_000..=3_003).contains(&acc.jitter.max()), "{}", acc.jitter.max());
        // published at +5 µs, taken by the plant 27 µs later
        assert!((27_000..=27_030).contains(&acc.latency.max()), "{}", acc.latency.max());
        assert!(reasons(&acc).is_empty(), "{:?}", reasons(&acc));
    }

    #[test]
    fn a_plant_stall_of_30_periods_is_30_skipped_cycles_with_30_ms_of_jitter() {
        let mut t = Synth::new(1000);
        t.plant_stall(400, 30);
        let acc = t.account();
        assert_eq!(acc.cycles(), 1000, "every cycle has an outcome");
        assert_eq!(acc.skipped, 30);
        assert_eq!(acc.deadline_misses(), 0);
        assert_eq!(acc.max_skipped_in_a_row, 30);
        assert!(acc.jitter.max() >= 30 * T, "uncapped: {}", acc.jitter.max());
        let c = cause(&acc, Cause::PlantStall);
        assert_eq!((c.count, c.episodes, c.longest_ns), (30, 1, 30 * T));
        assert!(acc.outcomes[400..430].iter().all(|o| *o == Outcome::Skipped));
        assert_eq!(acc.outcomes[399], Outcome::OnTime);
        assert_eq!(acc.outcomes[430], Outcome::OnTime);
        let r = reasons(&acc);
        assert_eq!(r.len(), 2, "{r:?}");
        assert!(r[0].contains("30 skipped cycles") && r[0].contains("plant_stall, longest 30.0 ms"), "{r:?}");
        assert!(r[1].contains("30 skipped in a row > 3"), "{r:?}");
        // Nothing in the host's record explains it.
        assert_eq!(acc.unexplained(), 30);
    }

    #[test]
    fn a_silent_controller_is_unanswered_cycles() {
        let mut t = Synth::new(1000);
        for k in 200..210 {
            t.telemetry[k] = None;
            t.missed(k as u64);
        }
        let acc = t.account();
        assert_eq!(acc.unanswered, 10);
        assert_eq!(acc.max_misses_in_a_row, 10);
        let c = cause(&acc, Cause::ControllerSilent);
        assert_eq!((c.count, c.longest_ns), (10, 10 * T));
        let r = reasons(&acc);
        assert!(
            r.iter().any(|l| l.contains("miss ratio 1.00e-2") && l.contains("controller_silent 10 (longest 10.0 ms)")),
            "{r:?}"
        );
        assert!(r.iter().any(|l| l.contains("10 misses in a row > 3")), "{r:?}");
    }

    #[test]
    fn a_late_wake_of_the_controller_is_controller_wake() {
        let mut t = Synth::new(1000);
        let tel = t.telemetry[300].as_mut().unwrap();
        tel.received_ns = T0 + 301 * T + 200_000;
        tel.sent_ns = tel.received_ns + 2_000;
        t.missed(300);
        let acc = t.account();
        assert_eq!(acc.late, 1);
        assert_eq!(acc.outcomes[300], Outcome::Late { cause: Cause::ControllerWake, lateness_ns: 202_000 });
    }

    #[test]
    fn a_compute_overrun_is_told_from_a_late_wake() {
        let mut t = Synth::new(1000);
        let tel = t.telemetry[300].as_mut().unwrap();
        tel.compute_ns = 1_500_000;
        tel.sent_ns = tel.received_ns + 1_500_000;
        t.missed(300);
        let acc = t.account();
        assert!(
            matches!(acc.outcomes[300], Outcome::Late { cause: Cause::ComputeOverrun, .. }),
            "{:?}",
            acc.outcomes[300]
        );
        assert_eq!(cause(&acc, Cause::ComputeOverrun).count, 1);
    }

    #[test]
    fn a_torque_sent_in_time_but_not_taken_is_transport() {
        let mut t = Synth::new(1000);
        t.missed(500);
        let acc = t.account();
        assert_eq!(acc.outcomes[500], Outcome::Late { cause: Cause::Transport, lateness_ns: 0 });
    }

    #[test]
    fn a_rejected_torque_is_a_controller_fault_in_the_verdict() {
        let mut t = Synth::new(1000);
        t.missed(10);
        t.states[11].as_mut().unwrap().flags |= state_flags::REJECTED;
        t.telemetry[10].as_mut().unwrap().flags |= torque_flags::FAULT;
        let acc = t.account();
        assert_eq!(acc.rejected, 1);
        assert_eq!(acc.controller_faults, 1);
        let r = reasons(&acc);
        assert!(r.iter().any(|l| l.contains("1 torques rejected by the plant (controller_fault)")), "{r:?}");
        assert!(r.iter().any(|l| l.contains("1 controller faults")), "{r:?}");
    }

    #[test]
    fn a_mix_is_told_apart_and_steal_explains_only_its_own_episode() {
        let mut t = Synth::new(2000);
        t.plant_stall(100, 5); // plant: 5 skipped
        for k in 700..703 {
            t.telemetry[k] = None; // controller silent for 3 cycles
            t.missed(k as u64);
        }
        t.missed(1500); // transport
                        // The host stole a 10 ms tick of the plant's core during the stall, and nothing else.
        t.steal_on(Role::Plant, T0 + 102 * T, 10_000_000);
        let acc = t.account();
        assert_eq!(acc.cycles(), 2000);
        assert_eq!((acc.skipped, acc.unanswered, acc.late, acc.on_time), (5, 3, 1, 1991));
        assert_eq!(acc.episodes.len(), 3);
        assert_eq!(acc.episodes[0].explanation, Explanation::HostSteal);
        assert_eq!(
            acc.episodes[1].explanation,
            Explanation::None,
            "steal on the plant's core does not explain the controller"
        );
        assert_eq!(acc.unexplained(), 4);
        assert_eq!(acc.max_misses_in_a_row, 3);
        let r = reasons(&acc);
        assert!(r.iter().any(|l| l.contains("controller_silent 3") && l.contains("transport 1")), "{r:?}");
        assert!(r.iter().any(|l| l.contains("5 skipped cycles")), "{r:?}");
    }

    #[test]
    fn a_spin_gap_without_a_run_queue_wait_is_the_host_and_with_one_is_preemption() {
        let mut t = Synth::new(1000);
        for k in [300, 600] {
            t.telemetry[k] = None;
            t.missed(k as u64);
            t.telemetry[k + 1].as_mut().unwrap().wait_gap_ns = 900_000;
        }
        // Another task held the controller's core around cycle 600.
        for h in t.host.iter_mut().filter(|h| h.t_ns >= T0 + 600 * T) {
            h.runq_wait_ns[Role::Controller as usize] += 850_000;
        }
        let acc = t.account();
        assert_eq!(acc.episodes[0].explanation, Explanation::HostGap);
        assert_eq!(acc.episodes[1].explanation, Explanation::Preempted);
        assert_eq!(acc.not_by_host(), 1, "preemption by a local task is not the host's doing");
        assert_eq!(acc.unexplained(), 0, "but it is evidence: the cycle is explained");
    }

    fn hog() -> tightloop_kernel::Task {
        use tightloop_kernel::{Comm, Policy, Task};
        Task { comm: Comm::new("tightloop-hog"), pid: 4242, policy: Policy::Fifo, priority: 90 }
    }

    /// Cycle 400 missed: the controller was woken at its ideal start and a FIFO 90 hog held
    /// its core for 3 ms.
    fn hogged(cycles: u64) -> (Synth, Vec<KernelSample>) {
        let mut t = Synth::new(cycles);
        t.telemetry[400] = None;
        t.missed(400);
        let woken = T0 + 400 * T + 6_000;
        let samples = vec![
            KernelSample::Waited {
                role: tightloop_kernel::Role::Controller,
                cpu: 0,
                woken: true,
                since_ns: woken,
                until_ns: woken + 3_000_000,
                culprit: hog(),
                culprit_ns: 3_000_000,
                idle_ns: 0,
                irq_ns: 0,
            },
            // A late timer of the plant elsewhere in the run explains nothing here.
            KernelSample::TimerLate {
                role: tightloop_kernel::Role::Plant,
                cpu: 1,
                expiry_ns: T0 + 800 * T,
                fired_ns: T0 + 800 * T + 400_000,
            },
        ];
        (t, samples)
    }

    /// Host readings, then the kernel's record up to `covered` (a Progress at the end), then
    /// the cycles: the episode's explanation depends on what covered its window.
    fn account_with_kernel(t: &Synth, samples: &[KernelSample], covered: u64) -> Accounting {
        let mut a = Accountant::new(T);
        a.expect_kernel_record([0, 1]);
        for h in &t.host {
            a.push_host(*h);
        }
        for s in samples {
            a.push_kernel(*s);
        }
        a.push_kernel(KernelSample::Progress { t_ns: covered, events: 99, lost: 1 });
        for (s, tel) in t.states.iter().zip(&t.telemetry) {
            if let Some(tel) = tel {
                a.push_telemetry(*tel);
            }
            if let Some(s) = s {
                a.push_state(*s);
            }
            while a.pop().is_some() {}
        }
        a.finish().for_each(drop);
        a.into_accounting()
    }

    #[test]
    fn a_miss_while_another_task_held_the_core_names_that_task_from_the_kernels_record() {
        let (t, samples) = hogged(1000);
        let acc = account_with_kernel(&t, &samples, T0 + 1_100 * T);
        let e = acc.episodes[0];
        assert_eq!((e.first_k, e.explanation), (400, Explanation::Preempted));
        let k = e.kernel.expect("the kernel's evidence");
        assert_eq!((k.culprit, k.culprit_ns, k.timer_late_ns), (Some(hog()), 3_000_000, 0));
        assert_eq!(acc.tally.culprits.get("tightloop-hog (pid 4242, fifo 90)"), Some(&1));
        assert_eq!((acc.unexplained(), acc.not_by_host()), (0, 1));
        assert_eq!((acc.kernel_events, acc.kernel_lost, acc.kernel_gave_up), (99, 1, 0));
        // The same cycles without the kernel's record: nothing explains the miss.
        assert_eq!(t.account().episodes[0].explanation, Explanation::None);
    }

    #[test]
    fn after_a_takeover_a_controller_miss_is_explained_by_the_standbys_record_not_the_primarys() {
        let (mut t, samples) = hogged(1000);
        // The standby is the active controller from cycle 300 on; the hog held the core
        // while the primary, not the standby, waited.
        for k in 300..t.states.len() {
            if let Some(s) = t.states[k].as_mut() {
                s.flags |= state_flags::STANDBY_ACTIVE;
            }
            if let Some(tel) = t.telemetry[k].as_mut() {
                tel.sender = tightloop::contract::sender::STANDBY;
            }
        }
        let acc = account_with_kernel(&t, &samples, T0 + 1_100 * T);
        assert_eq!((acc.episodes[0].first_k, acc.episodes[0].explanation), (400, Explanation::None));
        let mut standby = samples.clone();
        if let KernelSample::Waited { role, .. } = &mut standby[0] {
            *role = tightloop_kernel::Role::Standby;
        }
        let acc = account_with_kernel(&t, &standby, T0 + 1_100 * T);
        assert_eq!(acc.episodes[0].explanation, Explanation::Preempted);
        assert_eq!(acc.episodes[0].kernel.unwrap().culprit, Some(hog()));
    }

    #[test]
    fn a_late_timer_of_the_plant_explains_its_skips_as_the_hosts() {
        let mut t = Synth::new(1000);
        t.plant_stall(600, 3);
        let samples = [KernelSample::TimerLate {
            role: tightloop_kernel::Role::Plant,
            cpu: 1,
            expiry_ns: T0 + 600 * T,
            fired_ns: T0 + 603 * T,
        }];
        let acc = account_with_kernel(&t, &samples, T0 + 1_100 * T);
        let e = acc.episodes[0];
        assert_eq!((e.cause, e.skipped, e.explanation), (Cause::PlantStall, true, Explanation::TimerLate));
        assert_eq!(e.kernel.unwrap().timer_late_ns, 3 * T);
        assert_eq!(acc.unexplained(), 0);
        assert!(Explanation::TimerLate.by_host());
    }

    #[test]
    fn an_episode_waits_for_the_kernels_record_and_gives_up_on_one_that_stopped() {
        let (t, samples) = hogged(2000);
        // Streamed, the record covering only up to cycle 100: the episode at 400 is held back
        // until the host's readings are a second past it, then explained without the record.
        let mut a = Accountant::new(T);
        a.expect_kernel_record([0, 1]);
        for s in &samples {
            a.push_kernel(*s);
        }
        a.push_kernel(KernelSample::Progress { t_ns: T0 + 100 * T, events: 1, lost: 0 });
        let mut host = t.host.iter();
        for (s, tel) in t.states.iter().zip(&t.telemetry) {
            for h in host.by_ref().take(1) {
                a.push_host(*h);
            }
            if let Some(tel) = tel {
                a.push_telemetry(*tel);
            }
            if let Some(s) = s {
                a.push_state(*s);
            }
            while a.pop().is_some() {}
            if s.is_some_and(|s| s.k == 600) {
                assert!(a.accounting().episodes.is_empty(), "explained before the record covered it");
            }
        }
        for h in host {
            a.push_host(*h);
            while a.pop().is_some() {}
        }
        let acc = a.accounting();
        assert_eq!(acc.kernel_gave_up, 1);
        // The samples of its window had come: they still count.
        assert_eq!(acc.episodes[0].explanation, Explanation::Preempted);
    }

    #[test]
    fn a_missing_state_is_lost_not_on_time() {
        let mut t = Synth::new(100);
        t.states[50] = None;
        let acc = t.account();
        assert_eq!(acc.lost, 2, "cycle 50 has no state and cycle 49 no report");
        assert!(reasons(&acc).iter().any(|l| l.contains("2 cycles lost")));
    }

    #[test]
    fn a_torque_sent_after_the_deadline_is_late_even_if_the_plant_applied_it() {
        let mut t = Synth::new(1000);
        // The plant woke 600 µs late for cycle 501 and took a torque sent 400 µs after the deadline.
        let tel = t.telemetry[500].as_mut().unwrap();
        tel.received_ns = T0 + 501 * T + 390_000;
        tel.sent_ns = T0 + 501 * T + 400_000;
        t.states[501].as_mut().unwrap().torque_sent_ns = T0 + 501 * T + 400_000;
        let acc = t.account();
        assert!(
            matches!(acc.outcomes[500], Outcome::Late { cause: Cause::ControllerWake, lateness_ns: 400_000 }),
            "{:?}",
            acc.outcomes[500]
        );
    }

    #[test]
    fn lockstep_has_no_deadlines_and_no_jitter() {
        let mut t = Synth::new(100);
        for s in t.states.iter_mut().flatten() {
            s.ideal_ns = 0;
            s.start_ns = 0;
        }
        let acc = t.account();
        assert_eq!((acc.on_time, acc.jitter.len()), (100, 0));
        assert!(acc.t0_ns.is_none());
    }

    #[test]
    fn garbage_from_a_foreign_plant_does_not_panic() {
        let mut t = Synth::new(50);
        for (i, s) in t.states.iter_mut().flatten().enumerate() {
            s.ideal_ns = if i % 2 == 0 { u64::MAX } else { 1 };
            s.start_ns = 0;
            s.skipped_before = u32::MAX;
            s.published_ns = u64::MAX - i as u64;
            s.torque_taken_ns = 0;
        }
        let acc = t.account();
        assert_eq!(acc.cycles(), 50, "every cycle still has an outcome");
        let _ = verdict(&acc, &RunFacts::default(), &DeadlineBudget::default());
    }

    #[test]
    fn the_accounting_on_the_stream_does_not_depend_on_how_the_samples_come_in() {
        let mut t = Synth::new(3000);
        t.plant_stall(400, 30);
        t.missed(1200);
        t.telemetry[2000] = None;
        t.steal_on(Role::Plant, T0 + 400 * T, 25 * T);
        let one_by_one = t.account();
        // As the supervisor drains them: a batch of states, then their telemetry, with the
        // host's readings last of all.
        let mut a = Accountant::new(T);
        let mut outcomes = Vec::new();
        let ks: Vec<usize> = (0..t.states.len()).collect();
        for batch in ks.chunks(97) {
            for &k in batch {
                if let Some(s) = t.states[k] {
                    a.push_state(s);
                }
                outcomes.extend(std::iter::from_fn(|| a.pop()).map(|r| r.outcome));
            }
            for &k in batch {
                if let Some(x) = t.telemetry[k] {
                    a.push_telemetry(x);
                }
                outcomes.extend(std::iter::from_fn(|| a.pop()).map(|r| r.outcome));
            }
        }
        for h in &t.host {
            a.push_host(*h);
        }
        outcomes.extend(a.finish().map(|r| r.outcome));
        let batched = a.into_accounting();
        assert_eq!(outcomes, one_by_one.outcomes);
        assert_eq!(batched.episodes, one_by_one.episodes);
        assert_eq!(batched.episodes[0].explanation, Explanation::HostSteal, "{:?}", batched.episodes);
        assert_eq!((batched.after_resolution, batched.duplicates), (0, 0));
        assert_eq!(batched.jitter, one_by_one.jitter);
        assert_eq!(batched.compute, one_by_one.compute);
    }

    #[test]
    fn memory_is_bounded_by_the_lag_not_by_the_run() {
        let t = Synth::new(20_000);
        let mut a = Accountant::new(T);
        let mut most = 0;
        for (s, x) in t.states.iter().zip(&t.telemetry) {
            a.push_state(s.unwrap());
            if let Some(x) = x {
                a.push_telemetry(*x);
            }
            while a.pop().is_some() {}
            most = most.max(a.window.len());
        }
        assert!(most as u64 <= resolution_lag(T) + 2, "{most} cycles held");
        assert_eq!(a.finish().count() as u64, resolution_lag(T) - 1, "the rest, accounted at the end");
    }

    #[test]
    fn a_sample_that_comes_after_its_cycle_was_accounted_is_counted_not_lost() {
        let t = Synth::new(1000);
        let mut a = Accountant::new(T);
        for s in t.states.iter().flatten() {
            a.push_state(*s);
            while a.pop().is_some() {}
        }
        // The telemetry of cycle 0 arrives 1000 states late.
        a.push_telemetry(t.telemetry[0].unwrap());
        a.push_state(t.states[5].unwrap());
        let rest = a.finish().count();
        let acc = a.into_accounting();
        assert_eq!(acc.after_resolution, 2, "a late telemetry and a duplicate state of an accounted cycle");
        assert_eq!(acc.cycles, 1000, "{rest}");
    }

    #[test]
    fn a_host_that_misses_all_the_time_is_counted_in_full_with_a_bounded_list() {
        let mut t = Synth::new(6000);
        for k in (0..6000).step_by(3) {
            t.missed(k);
        }
        let acc = t.account();
        assert_eq!(acc.deadline_misses(), 2000);
        assert_eq!(acc.episodes_total(), 2000);
        assert_eq!(acc.episodes.len(), KEPT_EPISODES);
        let c = cause(&acc, Cause::Transport);
        assert_eq!((c.count, c.episodes), (2000, 2000));
        assert_eq!(acc.unexplained(), 2000);
    }
}
