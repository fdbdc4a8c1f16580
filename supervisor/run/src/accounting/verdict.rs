//! The verdict's rules: a run passes when none of them gives a reason.

use tightloop::scenario::DeadlineBudget;

use super::vocabulary::Cause;
use super::{fmt_ns, Accounting};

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
