//! The run analysed as it streams: every sample goes through the accounting, each cycle
//! accounted goes on to outcomes.csv and trace.csv, the tracking indices per case, and the
//! figures' bounded series. The live run and `tightloop report` feed it the same recorded
//! stream in the same order, so both give the same report.

use std::collections::BTreeMap;
use std::fs;
use std::io::{BufWriter, Write};
use std::path::Path;

use anyhow::Context;
use tightloop::contract::{state_flags, torque_flags, StateSample};
use tightloop::{Scenario, Vec2};

use crate::accounting::{Accountant, Accounting, Outcome, Resolved};
use crate::recording::Item;
use tightloop_host::host::HostSample;
use tightloop_record::indices::{Indices, IndicesAcc};
use tightloop_record::trace::TraceWriter;
use tightloop_record::CycleRecord;

/// How far past the newest state a sample's k may be (twice the subscribers' buffer).
const MAX_JUMP: u64 = 2 * tightloop::contract::MAX_BUFFER as u64;
/// Cycles the run may account without a sample of their own (skipped or lost) beyond one per
/// state it holds: a state's k and `skipped_before` say how many cycles came before it, and
/// every one of them becomes a row of outcomes.csv. A real run skips or loses a small share
/// of its cycles; a crafted or broken stream that claims more than it holds is refused, so
/// that a 3 KB recording cannot make gigabytes of output.
pub const UNBACKED_FLOOR: u64 = 1 << 20;
/// Points kept for the tracking figure: every cycle up to this many, then every 2nd, 4th, ...
const TRACKING_POINTS: usize = 16_384;
/// Bins of the timeline figure, at most (and never narrower than 10 ms).
const TIMELINE_BINS: u64 = 4_000;

/// Misses, skips and steal per time bin, for the timeline figure.
#[derive(Debug, Clone)]
pub struct TimelineBins {
    pub bin_ns: u64,
    pub cycles_per_bin: u64,
    pub misses: Vec<f64>,
    pub skips: Vec<f64>,
    /// Steal per bin as a fraction of the bin, per loop process's core.
    pub steal: [Vec<f64>; 2],
}

impl TimelineBins {
    pub fn new(period_ns: u64, planned_cycles: u64) -> Self {
        let duration = period_ns.saturating_mul(planned_cycles + 1);
        let bin_ns = (duration / TIMELINE_BINS).max(10_000_000);
        let cycles_per_bin = (bin_ns / period_ns.max(1)).max(1);
        let bins = (planned_cycles + 1).div_ceil(cycles_per_bin) as usize;
        Self {
            bin_ns: cycles_per_bin * period_ns,
            cycles_per_bin,
            misses: vec![0.0; bins],
            skips: vec![0.0; bins],
            steal: [vec![0.0; bins], vec![0.0; bins]],
        }
    }

    fn outcome(&mut self, k: u64, o: Outcome) {
        let i = (k / self.cycles_per_bin) as usize;
        if o.is_miss() {
            self.misses.get_mut(i).into_iter().for_each(|v| *v += 1.0);
        } else if o == Outcome::Skipped {
            self.skips.get_mut(i).into_iter().for_each(|v| *v += 1.0);
        }
    }

    fn steal(&mut self, t0: u64, before: &HostSample, now: &HostSample) {
        let i = (now.t_ns.saturating_sub(t0) / self.bin_ns) as usize;
        for r in 0..2 {
            if let Some(slot) = self.steal[r].get_mut(i) {
                *slot += now.steal_ns[r].saturating_sub(before.steal_ns[r]) as f64 / self.bin_ns as f64;
            }
        }
    }
}

/// What the run's samples say, beside the accounting.
#[derive(Debug, Clone, Default)]
pub struct Seen {
    /// The state with the highest k.
    pub newest: Option<StateSample>,
    pub final_state: Option<StateSample>,
    pub tripped_at: Option<u64>,
    /// The last cycle before the trip whose torque was applied on time.
    pub last_on_time_before_trip: Option<u64>,
    /// The cycles after that one and before the trip, by what became of them: the trip
    /// rule counts only the controller's misses, so cycles the plant skipped (its own wake-up
    /// came a period late or more) or the record lost make a trip come later in k.
    pub since_on_time_before_trip: SinceOnTime,
    pub first_clocked: Option<StateSample>,
    pub last_clocked: Option<StateSample>,
    /// Samples whose k lies outside the run (a plant that runs longer than the run), or
    /// that claim more cycles before them than the run can account for.
    pub out_of_range: u64,
    /// The first state refused, and why.
    pub first_refused: Option<Refused>,
    /// States accounted, and the cycles before them that no sample of their own backs.
    pub states_accepted: u64,
    pub unbacked: u64,
    pub host_first: Option<HostSample>,
    pub host_last: Option<HostSample>,
    pub host_samples: usize,
}

/// A state out of sequence: which of its fields said what the run cannot account for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Refused {
    pub k: u64,
    pub field: StateField,
    /// Cycles it claimed came before it without a sample.
    pub claimed: u64,
    /// The most the run could still account for without samples.
    pub allowed: u64,
    pub skipped_before: u32,
}

/// The fields of a state that say where it lies in the run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StateField {
    /// Beyond the run's planned cycles.
    KBeyondRun,
    /// Further ahead of the newest state than its skips and the buffers explain.
    KAhead,
    /// More cycles without a sample before it (its k's jump, its `skipped_before`) than the
    /// run can account for.
    Unbacked,
}

impl Refused {
    /// One sentence for the verdict's reasons, naming the field.
    pub fn describe(&self, planned: u64) -> String {
        match self.field {
            StateField::KBeyondRun => format!("state k = {} (its `k`) lies beyond the run's {planned} cycles", self.k),
            StateField::KAhead => format!(
                "state k = {} (its `k`) lies {} cycles ahead of where the run stood, more than its `skipped_before` and the buffers explain ({})",
                self.k, self.claimed, self.allowed
            ),
            StateField::Unbacked => format!(
                "state k = {} says {} cycles before it have no sample (its `k`, with `skipped_before` = {}), more than the run's states can account for ({})",
                self.k, self.claimed, self.skipped_before, self.allowed
            ),
        }
    }
}

/// What became of the cycles since the last on-time one.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct SinceOnTime {
    /// Late, unanswered or rejected: the misses the trip rule counts.
    pub missed: u64,
    /// The plant never ran them.
    pub skipped: u64,
    /// No record of them reached the supervisor.
    pub lost: u64,
}

pub struct Analysis {
    scenario: Scenario,
    accountant: Accountant,
    trace: TraceWriter,
    outcomes: BufWriter<fs::File>,
    outcomes_path: std::path::PathBuf,
    per_case: BTreeMap<u32, IndicesAcc>,
    tracking: Vec<CycleRecord>,
    tracking_stride: u64,
    timeline: TimelineBins,
    /// Host readings before the clock started, held for the timeline until t0 is known.
    early_host: std::collections::VecDeque<HostSample>,
    pub seen: Seen,
    drills: crate::drills::Tracks,
    shadow: crate::standby::Shadow,
}

/// The analysis of a whole run.
pub struct Analysed {
    pub acc: Accounting,
    pub per_case: BTreeMap<u32, Indices>,
    pub tracking: Vec<CycleRecord>,
    pub timeline: TimelineBins,
    pub seen: Seen,
    pub drills: crate::drills::Tracks,
    pub shadow: crate::standby::Shadow,
}

impl Analysis {
    /// The drills followed so far: the scenario's and any added while the run goes.
    pub fn drills(&self) -> &crate::drills::Tracks {
        &self.drills
    }

    /// The run has the kernel's record of these cores (controller, plant).
    pub fn expect_kernel_record(&mut self, cores: [u32; 2]) {
        self.accountant.expect_kernel_record(cores);
    }

    /// Writes trace.csv and outcomes.csv into `out` as cycles are accounted.
    pub fn new(scenario: &Scenario, out: &Path) -> anyhow::Result<Self> {
        let outcomes_path = out.join("outcomes.csv");
        let mut outcomes = BufWriter::new(
            fs::File::create(&outcomes_path).with_context(|| format!("creating {}", outcomes_path.display()))?,
        );
        writeln!(outcomes, "k,outcome,cause,lateness_ns")?;
        Ok(Self {
            scenario: scenario.clone(),
            accountant: Accountant::new(scenario.period_ns()),
            trace: TraceWriter::create(&out.join("trace.csv"))?,
            outcomes,
            outcomes_path,
            per_case: BTreeMap::new(),
            tracking: Vec::new(),
            tracking_stride: 1,
            timeline: TimelineBins::new(scenario.period_ns(), scenario.cycles()),
            early_host: Default::default(),
            seen: Seen::default(),
            drills: crate::drills::Tracks::new(scenario),
            shadow: crate::standby::Shadow::new(
                scenario.standby.map(|s| s.takeover_after_misses),
                (scenario.settle_s / scenario.period_s()).ceil() as u64,
            ),
        })
    }

    pub fn push(&mut self, item: &Item) -> anyhow::Result<()> {
        let planned = self.scenario.cycles();
        // A state may jump ahead by the cycles it says were skipped, or by samples lost from a
        // full buffer; further than that, its k is garbage that would have every cycle up to
        // it accounted as lost. Telemetry answers a state the supervisor has (nearly) seen.
        let newest = self.seen.newest.map(|n| n.k);
        let telemetry_too_far = |k: u64| k > newest.unwrap_or(0).saturating_add(MAX_JUMP);
        match *item {
            Item::State(s) if self.refuse(&s, planned) => self.seen.out_of_range += 1,
            Item::Telemetry(t) if t.k > planned || telemetry_too_far(t.k) => self.seen.out_of_range += 1,
            Item::State(s) => {
                let seen = &mut self.seen;
                if seen.newest.is_none_or(|n| s.k > n.k) {
                    seen.newest = Some(s);
                }
                if s.flags & state_flags::FINAL != 0 {
                    seen.final_state = Some(s);
                }
                if s.flags & state_flags::TRIPPED != 0 && seen.tripped_at.is_none() {
                    seen.tripped_at = Some(s.k);
                }
                if s.ideal_ns > 0 {
                    seen.first_clocked.get_or_insert(s);
                    seen.last_clocked = Some(s);
                }
                self.shadow.state(&s);
                self.accountant.push_state(s);
            }
            // Both controllers' answers go to the accounting, which takes the active one's
            // for each cycle, and to the shadow check.
            Item::Telemetry(t) => {
                self.shadow.telemetry(&t);
                self.accountant.push_telemetry(t);
            }
            Item::Drill(m) => self.drills.mark(&m),
            Item::Kernel(k) => self.accountant.push_kernel(k),
            Item::Host(h) => {
                self.seen.host_first.get_or_insert(h);
                let before = self.seen.host_last.replace(h);
                self.seen.host_samples += 1;
                match (self.accountant.accounting().t0_ns, before) {
                    (Some(t0), Some(before)) => self.timeline.steal(t0, &before, &h),
                    (None, _) => {
                        if self.early_host.len() == crate::accounting::UNCLOCKED_HOST_READINGS {
                            self.early_host.pop_front();
                        }
                        self.early_host.push_back(h);
                    }
                    _ => {}
                }
                self.accountant.push_host(h);
            }
        }
        if let (Some(t0), false) = (self.accountant.accounting().t0_ns, self.early_host.is_empty()) {
            let early = std::mem::take(&mut self.early_host);
            for (before, now) in early.iter().zip(early.iter().skip(1)) {
                self.timeline.steal(t0, before, now);
            }
        }
        while let Some(r) = self.accountant.pop() {
            self.take(&r)?;
        }
        Ok(())
    }

    /// Whether state `s` is out of sequence (and why, the first time): beyond the run, far
    /// ahead of the newest state, or claiming more cycles without samples before it than the
    /// run can account for. A state taken counts its claim against that budget.
    fn refuse(&mut self, s: &StateSample, planned: u64) -> bool {
        // The first state is measured from k = 0, where every plant starts.
        let next = self.seen.newest.map_or(0, |n| n.k.saturating_add(1));
        let claimed = s.k.saturating_sub(next);
        let ahead = next.saturating_add(u64::from(s.skipped_before)).saturating_add(MAX_JUMP);
        let allowed = (UNBACKED_FLOOR + self.seen.states_accepted).saturating_sub(self.seen.unbacked);
        let field = if s.k > planned {
            StateField::KBeyondRun
        } else if s.k > ahead {
            StateField::KAhead
        } else if claimed > allowed {
            StateField::Unbacked
        } else {
            self.seen.states_accepted += 1;
            self.seen.unbacked += claimed;
            return false;
        };
        let allowed = if field == StateField::KAhead { ahead.saturating_sub(next) } else { allowed };
        self.seen.first_refused.get_or_insert(Refused {
            k: s.k,
            field,
            claimed,
            allowed,
            skipped_before: s.skipped_before,
        });
        true
    }

    fn take(&mut self, r: &Resolved) -> anyhow::Result<()> {
        let lateness = if let Outcome::Late { lateness_ns, .. } = r.outcome { lateness_ns } else { 0 };
        writeln!(
            self.outcomes,
            "{},{},{},{lateness}",
            r.k,
            r.outcome.name(),
            r.outcome.cause().map_or("", |c| c.name())
        )
        .with_context(|| format!("writing {}", self.outcomes_path.display()))?;
        self.timeline.outcome(r.k, r.outcome);
        self.drills.outcome(r.k, r.outcome);
        if self.seen.tripped_at.is_none_or(|trip| r.k < trip) {
            let since = &mut self.seen.since_on_time_before_trip;
            match r.outcome {
                Outcome::OnTime => {
                    self.seen.last_on_time_before_trip = Some(r.k);
                    *since = SinceOnTime::default();
                }
                Outcome::Skipped => since.skipped += 1,
                Outcome::Lost => since.lost += 1,
                Outcome::Late { .. } | Outcome::Unanswered | Outcome::Rejected => since.missed += 1,
            }
        }
        let e = match (r.state, r.telemetry) {
            (Some(s), Some(t)) => Some([s.q[0] - t.q_a[0], s.q[1] - t.q_a[1]]),
            _ => None,
        };
        self.shadow.cycle(r.k, r.outcome, e);
        let uncertainty = r.next_state.map_or(Vec2::repeat(f64::NAN), |n| Vec2::from(n.uncertainty));
        let (s, t) = match (r.state, r.telemetry) {
            (Some(s), Some(t)) => (s, t),
            (Some(s), None) => {
                // A state with no answer: the controller may still have integrated it (it
                // passed over it), so the trace keeps it, unanswered, for the replay.
                let nan = Vec2::repeat(f64::NAN);
                let record = CycleRecord {
                    k: s.k,
                    t: s.k as f64 * self.scenario.period_s(),
                    q: Vec2::from(s.q),
                    dq: Vec2::from(s.dq),
                    q_a: nan,
                    dq_a: nan,
                    tau: nan,
                    s: nan,
                    adaptive_bound: nan,
                    kp_hat: nan,
                    kd_hat: nan,
                    uncertainty,
                    clamped: false,
                };
                return self.trace.push(&record, false);
            }
            _ => return Ok(()),
        };
        // F and the applied torque of cycle k travel with state k+1.
        let record = CycleRecord {
            k: s.k,
            t: s.k as f64 * self.scenario.period_s(),
            q: Vec2::from(s.q),
            dq: Vec2::from(s.dq),
            q_a: Vec2::from(t.q_a),
            dq_a: Vec2::from(t.dq_a),
            tau: Vec2::from(t.tau),
            s: Vec2::from(t.s),
            adaptive_bound: Vec2::from(t.adaptive_bound),
            kp_hat: Vec2::from(t.kp_hat),
            kd_hat: Vec2::from(t.kd_hat),
            uncertainty,
            clamped: t.flags & torque_flags::CLAMPED != 0,
        };
        self.trace.push(&record, true)?;
        let (settle_s, period) = (self.scenario.settle_s, self.scenario.period_s());
        self.per_case.entry(s.case).or_insert_with(|| IndicesAcc::new(record.t + settle_s, period)).push(&record);
        if record.k.is_multiple_of(self.tracking_stride) {
            while self.tracking.len() >= TRACKING_POINTS {
                self.tracking_stride = self.tracking_stride.saturating_mul(2);
                let stride = self.tracking_stride;
                self.tracking.retain(|c| c.k.is_multiple_of(stride));
            }
            if record.k.is_multiple_of(self.tracking_stride) {
                self.tracking.push(record);
            }
        }
        Ok(())
    }

    /// The accounting so far (for the fleet's status).
    pub fn accounting(&self) -> &crate::accounting::Accounting {
        self.accountant.accounting()
    }

    /// The newest state so far (for the progress line).
    pub fn newest(&self) -> Option<StateSample> {
        self.seen.newest
    }

    pub fn finish(mut self) -> anyhow::Result<Analysed> {
        let rest: Vec<Resolved> = self.accountant.finish().collect();
        for r in &rest {
            self.take(r)?;
        }
        self.trace.finish()?;
        self.outcomes.flush().with_context(|| format!("writing {}", self.outcomes_path.display()))?;
        Ok(Analysed {
            acc: self.accountant.into_accounting(),
            per_case: self.per_case.iter().map(|(c, i)| (*c, i.finish())).collect(),
            tracking: self.tracking,
            timeline: self.timeline,
            seen: self.seen,
            drills: self.drills,
            shadow: self.shadow,
        })
    }
}
