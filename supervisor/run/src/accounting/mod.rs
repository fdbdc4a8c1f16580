//! Deadline accounting on the one clock: every cycle of a run gets one outcome, every miss
//! and skip a cause read from the timestamps, and every episode of them an explanation from
//! the host's own record (steal, CPU gaps, run-queue waits). Pure: no IPC, no files, so
//! that it is tested on synthetic timelines.
//!
//! Cycle j is published as state j at its ideal start t0 + jT; its deadline is the next
//! cycle's ideal start t0 + (j+1)T, when the plant takes the torque that answers j. The state
//! the plant publishes after that wake-up says whether it did (`MISSED`, `REJECTED`), so the
//! outcome of j is read from state j, its telemetry, and the first state published after it.
//!
//! The vocabulary (`vocabulary`: cause, outcome, explanation, episode), the streaming
//! accountant (`accountant`), the evidence that explains an episode (`explain`) and the
//! verdict's rules (`verdict`), each in a module of its own.

mod accountant;
mod explain;
mod verdict;
mod vocabulary;

use std::collections::BTreeMap;

use hdrhistogram::Histogram;

pub use accountant::{resolution_lag, Accountant, Resolved, UNCLOCKED_HOST_READINGS};
pub use explain::{min_evidence, strongest, Weights};
pub use tightloop_record::measure::{fmt_ns, histogram};
pub use verdict::{verdict, RunFacts};
pub use vocabulary::{Cause, CauseCount, Episode, Explanation, Outcome};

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
    /// Switches into a loop task the record did not show (its own event came while the record
    /// had it waiting): the record's holes.
    pub kernel_holes: u64,
    pub kernel_gave_up: u64,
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

#[cfg(test)]
mod tests;
