//! The hot standby as the supervisor follows it. Both controllers answer every state; the
//! accounting takes, cycle by cycle, the answer of the controller the plant applied (the
//! primary, then the standby from the state flagged STANDBY_ACTIVE on), and here the two are
//! compared.
//! The law is deterministic, so the two adaptive states (eq. 17's m̂0, K̂p, K̂d) and the
//! surfaces (eq. 9) must agree bit for bit on every cycle both answered; any cycle where they
//! do not is a divergence, and the first one is named.

use std::collections::BTreeMap;

use serde_json::{json, Value};
use tightloop::contract::{sender, state_flags, StateSample, Telemetry};

use crate::accounting::Outcome;

/// Unpaired telemetry kept for its partner, per sender, at most (a controller silent longer
/// than this has no partner to compare with).
const UNPAIRED: usize = 4096;

/// Settled tracking error accumulated over a window of cycles.
#[derive(Debug, Clone, Copy, Default)]
struct ErrorWindow {
    sum_sq: [f64; 2],
    cycles: u64,
}

impl ErrorWindow {
    fn push(&mut self, e: [f64; 2]) {
        if e.iter().all(|v| v.is_finite()) {
            self.sum_sq[0] += e[0] * e[0];
            self.sum_sq[1] += e[1] * e[1];
            self.cycles += 1;
        }
    }

    fn rmse(&self) -> Option<[f64; 2]> {
        (self.cycles > 0).then(|| {
            let n = self.cycles as f64;
            [(self.sum_sq[0] / n).sqrt(), (self.sum_sq[1] / n).sqrt()]
        })
    }
}

/// The first cycle on which the standby's law state differed from the primary's.
#[derive(Debug, Clone, Copy)]
struct Divergence {
    k: u64,
    field: &'static str,
    primary: [f64; 2],
    standby: [f64; 2],
}

#[derive(Debug, Clone)]
pub struct Shadow {
    enabled: bool,
    takeover_after_misses: u32,
    settle_cycles: u64,
    takeover: Option<StateSample>,
    unpaired: [BTreeMap<u64, Telemetry>; 2],
    /// The cycles the standby answered, recent ones (at most UNPAIRED).
    standby_answered: std::collections::BTreeSet<u64>,
    /// The last cycle answered on time before the takeover.
    last_on_time: Option<u64>,
    compared: u64,
    divergent: u64,
    first_divergence: Option<Divergence>,
    /// Misses in a row, as the accounting resolves them (a skipped cycle is neither a miss
    /// nor an answer, as for the plant's own count).
    misses_in_row: u64,
    /// Of those, the cycles the standby did not answer either (a host stall of their core).
    standby_silent_in_row: u64,
    misses_before_takeover: Option<u64>,
    standby_silent_before_takeover: Option<u64>,
    /// Before the takeover: the current run of cycles the standby did not answer, and the
    /// longest such run with its first cycle. A standby silent that long was no standby.
    standby_gap: u64,
    longest_standby_gap: (u64, u64),
    misses_after_takeover: u64,
    before: ErrorWindow,
    after: ErrorWindow,
}

impl Shadow {
    /// `takeover_after_misses` None: no standby, every telemetry sample is the active one's.
    pub fn new(takeover_after_misses: Option<u32>, settle_cycles: u64) -> Self {
        Self {
            enabled: takeover_after_misses.is_some(),
            takeover_after_misses: takeover_after_misses.unwrap_or(0),
            settle_cycles,
            takeover: None,
            unpaired: Default::default(),
            standby_answered: Default::default(),
            last_on_time: None,
            compared: 0,
            divergent: 0,
            first_divergence: None,
            misses_in_row: 0,
            standby_silent_in_row: 0,
            misses_before_takeover: None,
            standby_silent_before_takeover: None,
            standby_gap: 0,
            longest_standby_gap: (0, 0),
            misses_after_takeover: 0,
            before: ErrorWindow::default(),
            after: ErrorWindow::default(),
        }
    }

    /// The cycle of the first state the standby answered as the active controller.
    pub fn takeover_k(&self) -> Option<u64> {
        self.takeover.map(|s| s.k)
    }

    pub fn state(&mut self, s: &StateSample) {
        if self.enabled && s.flags & state_flags::STANDBY_ACTIVE != 0 && self.takeover.is_none_or(|t| s.k < t.k) {
            self.takeover = Some(*s);
        }
    }

    /// A controller's answer: compared with the other controller's answer to the same state.
    pub fn telemetry(&mut self, t: &Telemetry) {
        if !self.enabled {
            return;
        }
        let (mine, other) = if t.sender == sender::STANDBY { (1, 0) } else { (0, 1) };
        if mine == 1 {
            self.standby_answered.insert(t.k);
            while self.standby_answered.len() > UNPAIRED {
                self.standby_answered.pop_first();
            }
        }
        if let Some(partner) = self.unpaired[other].remove(&t.k) {
            let (primary, standby) = if mine == 0 { (t, &partner) } else { (&partner, t) };
            self.compare(primary, standby);
        } else {
            let queue = &mut self.unpaired[mine];
            queue.insert(t.k, *t);
            while queue.len() > UNPAIRED {
                queue.pop_first();
            }
        }
    }

    fn compare(&mut self, primary: &Telemetry, standby: &Telemetry) {
        self.compared += 1;
        let fields = [
            ("adaptive_bound", primary.adaptive_bound, standby.adaptive_bound),
            ("kp_hat", primary.kp_hat, standby.kp_hat),
            ("kd_hat", primary.kd_hat, standby.kd_hat),
            ("s", primary.s, standby.s),
        ];
        let differs = |a: [f64; 2], b: [f64; 2]| a[0].to_bits() != b[0].to_bits() || a[1].to_bits() != b[1].to_bits();
        if let Some(&(field, p, s)) = fields.iter().find(|(_, p, s)| differs(*p, *s)) {
            self.divergent += 1;
            if self.first_divergence.is_none_or(|d| primary.k < d.k) {
                self.first_divergence = Some(Divergence { k: primary.k, field, primary: p, standby: s });
            }
        }
    }

    /// A cycle as the accounting resolved it, with its tracking error where it is known.
    pub fn cycle(&mut self, k: u64, outcome: Outcome, e: Option<[f64; 2]>) {
        if !self.enabled {
            return;
        }
        let takeover = self.takeover_k();
        if takeover == Some(k) {
            self.misses_before_takeover = Some(self.misses_in_row);
            self.standby_silent_before_takeover = Some(self.standby_silent_in_row);
        }
        let after = takeover.is_some_and(|t| k >= t);
        if after {
            self.misses_after_takeover += u64::from(outcome.is_miss());
        }
        if !after && !matches!(outcome, Outcome::Skipped | Outcome::Lost) {
            self.standby_gap = if self.standby_answered.contains(&k) { 0 } else { self.standby_gap + 1 };
            if self.standby_gap > self.longest_standby_gap.0 {
                self.longest_standby_gap = (self.standby_gap, k + 1 - self.standby_gap);
            }
        }
        match outcome {
            Outcome::Skipped | Outcome::Lost => {}
            o if o.is_miss() => {
                self.misses_in_row += 1;
                self.standby_silent_in_row += u64::from(!after && !self.standby_answered.contains(&k));
            }
            o => {
                (self.misses_in_row, self.standby_silent_in_row) = (0, 0);
                if o == Outcome::OnTime && !after {
                    self.last_on_time = Some(k);
                }
            }
        }
        if let Some(e) = e {
            match after {
                true => self.after.push(e),
                false if k >= self.settle_cycles => self.before.push(e),
                false => {}
            }
        }
    }

    /// The report's `standby` (null without one).
    pub fn report(&self, t0_ns: Option<u64>, period_ns: u64) -> Value {
        if !self.enabled {
            return Value::Null;
        }
        let (before, after) = (self.before.rmse(), self.after.rmse());
        let ratio = match (before, after) {
            (Some(b), Some(a)) => Some([a[0] / b[0], a[1] / b[1]]),
            _ => None,
        };
        // From the deadline of the last cycle answered on time to the takeover state.
        let takeover_ns = match (self.takeover, self.last_on_time, t0_ns) {
            (Some(s), Some(j), Some(t0)) => {
                let last_good_deadline = t0.saturating_add((j + 1).saturating_mul(period_ns));
                Some(s.published_ns.saturating_sub(last_good_deadline))
            }
            _ => None,
        };
        json!({
            "takeover_after_misses": self.takeover_after_misses,
            "took_over": self.takeover.is_some(),
            "takeover_k": self.takeover_k(),
            "misses_before_takeover": self.misses_before_takeover,
            // Misses in that run that the standby did not answer either: the plant takes it
            // over only once it answers, so these come on top of M.
            "standby_silent_before_takeover": self.standby_silent_before_takeover,
            "takeover_ns": takeover_ns,
            "misses_after_takeover": self.misses_after_takeover,
            // The longest run of cycles before the takeover that the standby did not answer.
            "standby_longest_silence": {"cycles": self.longest_standby_gap.0, "from_k": self.longest_standby_gap.1},
            "shadow": {
                "compared_cycles": self.compared,
                "divergent_cycles": self.divergent,
                "first_divergence": self.first_divergence.map(|d| json!({
                    "k": d.k, "field": d.field, "primary": d.primary, "standby": d.standby,
                })),
            },
            "rmse_before": before,
            "rmse_after": after,
            "rmse_after_over_before": ratio,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn telemetry(k: u64, from: u32, bound: f64) -> Telemetry {
        Telemetry {
            k,
            adaptive_bound: [bound; 2],
            kp_hat: [1.0; 2],
            kd_hat: [1.0; 2],
            sender: from,
            ..Default::default()
        }
    }

    fn state(k: u64, flags: u32) -> StateSample {
        StateSample { k, flags, case: 1, ..Default::default() }
    }

    #[test]
    fn a_divergence_of_the_law_state_is_named() {
        let mut s = Shadow::new(Some(3), 0);
        s.telemetry(&telemetry(0, sender::PRIMARY, 1.0));
        s.telemetry(&telemetry(0, sender::STANDBY, 1.0));
        // The standby's answer may come first; it still waits for its partner.
        s.telemetry(&telemetry(1, sender::STANDBY, 2.0));
        s.telemetry(&telemetry(1, sender::PRIMARY, 2.5));
        let r = s.report(None, 1_000_000);
        assert_eq!(r["shadow"]["compared_cycles"], 2);
        assert_eq!(r["shadow"]["divergent_cycles"], 1);
        assert_eq!(r["shadow"]["first_divergence"]["k"], 1);
        assert_eq!(r["shadow"]["first_divergence"]["field"], "adaptive_bound");
        s.state(&state(2, state_flags::STANDBY_ACTIVE));
        assert_eq!(s.takeover_k(), Some(2));
    }

    #[test]
    fn misses_before_the_takeover_and_the_error_on_each_side_are_reported() {
        let mut s = Shadow::new(Some(2), 1);
        s.state(&state(5, state_flags::STANDBY_ACTIVE));
        for (k, o) in [(0, Outcome::OnTime), (1, Outcome::OnTime), (2, Outcome::OnTime)] {
            s.cycle(k, o, Some([1e-3, 2e-3]));
        }
        s.cycle(3, Outcome::Unanswered, Some([1e-3, 2e-3]));
        s.cycle(4, Outcome::Unanswered, Some([1e-3, 2e-3]));
        s.cycle(5, Outcome::OnTime, Some([2e-3, 2e-3]));
        s.cycle(6, Outcome::OnTime, Some([2e-3, 2e-3]));
        let r = s.report(Some(1_000), 1_000);
        assert_eq!(r["misses_before_takeover"], 2);
        // No standby telemetry came for the two missed cycles: both controllers were silent.
        assert_eq!(r["standby_silent_before_takeover"], 2);
        // Nor for any cycle before the takeover: silent from k 0 for the 5 cycles before it.
        assert_eq!(r["standby_longest_silence"]["cycles"], 5);
        assert_eq!(r["standby_longest_silence"]["from_k"], 0);
        assert_eq!(r["misses_after_takeover"], 0);
        let ratio = r["rmse_after_over_before"].as_array().expect("both windows have cycles");
        assert!((ratio[0].as_f64().unwrap() - 2.0).abs() < 1e-12 && (ratio[1].as_f64().unwrap() - 1.0).abs() < 1e-12);
        // The last on-time cycle was 2: its deadline is t0 + 3 T, the takeover state's
        // publication 0 here, so the time saturates at 0 rather than going negative.
        assert_eq!(r["takeover_ns"], 0);
        // Without a standby there is nothing to report.
        let mut none = Shadow::new(None, 0);
        none.telemetry(&telemetry(0, sender::STANDBY, 1.0));
        assert!(none.report(None, 1).is_null());
    }
}
