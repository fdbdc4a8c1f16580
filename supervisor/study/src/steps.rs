//! A run's mid-run changes seen from the tracking error: for each step of `[[schedule]]`, the
//! RMSE in the window before it and in the window after it (each window runs from the step
//! before, or the settling time, to the step after, or the end), the peak errors, and the
//! recovery time.

use serde::Serialize;
use tightloop::Scenario;
use tightloop_record::CycleRecord;

/// One step, as one run met it.
#[derive(Debug, Clone, Serialize)]
pub struct StepWindow {
    /// The step's index in `[[schedule]]`, its cycle and time, and what it changed.
    pub index: usize,
    pub k: u64,
    pub at_s: f64,
    pub what: String,
    /// RMSE per joint in the window before the step and in the window after it, rad; None
    /// for an empty window (a step before the settling time, or two steps on one cycle).
    pub rmse_before: Option<[f64; 2]>,
    pub rmse_after: Option<[f64; 2]>,
    /// The largest |e| per joint before and after, rad.
    pub peak_before: Option<[f64; 2]>,
    pub peak_after: Option<[f64; 2]>,
    /// Seconds from the step until the error is back: the end of the first block of
    /// [`RECOVERY_BLOCK_S`], after the worst block following the step, whose RMS is within
    /// [`RECOVERED_WITHIN`] of the before-window's RMSE on both joints. 0 when no block after
    /// the step is worse than that; None when the error is not back by the window's end, or
    /// when either window is empty.
    pub recovery_s: Option<f64>,
    /// The run stopped (diverged) before the after-window's planned end.
    pub truncated: bool,
    /// Cycles in each window.
    pub cycles_before: u64,
    pub cycles_after: u64,
}

/// The blocks the recovery is read in, s.
pub const RECOVERY_BLOCK_S: f64 = 0.1;
/// Back within this factor of the RMSE before the step.
pub const RECOVERED_WITHIN: f64 = 1.1;

/// When the error is back after a step (see [`StepWindow::recovery_s`]), in cycles from it.
fn recovery_cycles(after: &[CycleRecord], rmse_before: [f64; 2], block: usize) -> Option<usize> {
    let blocks: Vec<[f64; 2]> = after.chunks(block.max(1)).map(|c| rms_and_peak(c).0).collect();
    let back = |r: &[f64; 2]| (0..2).all(|j| r[j] <= RECOVERED_WITHIN * rmse_before[j]);
    let worse = |r: &[f64; 2]| (0..2).map(|j| r[j] / rmse_before[j].max(f64::MIN_POSITIVE)).fold(0.0, f64::max);
    if blocks.iter().all(back) {
        return Some(0);
    }
    let worst = (0..blocks.len()).max_by(|&a, &b| worse(&blocks[a]).total_cmp(&worse(&blocks[b])))?;
    (worst..blocks.len()).find(|&i| back(&blocks[i])).map(|i| ((i + 1) * block).min(after.len()))
}

fn rms_and_peak(cycles: &[CycleRecord]) -> ([f64; 2], [f64; 2]) {
    let mut sum = [0.0; 2];
    let mut peak = [0.0f64; 2];
    for c in cycles {
        let e = c.e();
        for j in 0..2 {
            sum[j] += e[j] * e[j];
            peak[j] = peak[j].max(e[j].abs());
        }
    }
    let n = cycles.len().max(1) as f64;
    ([(sum[0] / n).sqrt(), (sum[1] / n).sqrt()], peak)
}

/// The windows of every step within the run's cycles (a run that stopped early has fewer).
pub fn windows(scenario: &Scenario, cycles: &[CycleRecord]) -> Vec<StepWindow> {
    let steps: Vec<(u64, String)> = scenario.step_cycles().map(|(k, s)| (k, s.describe())).collect();
    let settle_k = (scenario.settle_s * f64::from(scenario.rate_hz)).round() as u64;
    let period = scenario.period_s();
    let slice = |from: u64, to: u64| {
        let a = cycles.partition_point(|c| c.k < from);
        let b = cycles.partition_point(|c| c.k < to);
        &cycles[a..b.max(a)]
    };
    let mut out = Vec::new();
    let last = cycles.last().map_or(0, |c| c.k + 1);
    let planned_end = scenario.cycles();
    let block = (RECOVERY_BLOCK_S * f64::from(scenario.rate_hz)).round() as usize;
    for (i, (k, what)) in steps.iter().enumerate() {
        if *k >= last {
            break;
        }
        // Neither window reaches into the start-up before the settling time.
        let from = if i == 0 { settle_k } else { steps[i - 1].0.max(settle_k) }.min(*k);
        let planned_to = steps.get(i + 1).map_or(planned_end, |s| s.0);
        let to = planned_to.min(last);
        let (before, after) = (slice(from, *k), slice(*k, to));
        let measured = |w: &[CycleRecord]| (!w.is_empty()).then(|| rms_and_peak(w));
        let (b, a) = (measured(before), measured(after));
        let recovery_s = match (b, a) {
            (Some((rmse_before, _)), Some(_)) => recovery_cycles(after, rmse_before, block).map(|n| n as f64 * period),
            _ => None,
        };
        out.push(StepWindow {
            index: i,
            k: *k,
            at_s: *k as f64 * period,
            what: what.clone(),
            rmse_before: b.map(|x| x.0),
            rmse_after: a.map(|x| x.0),
            peak_before: b.map(|x| x.1),
            peak_after: a.map(|x| x.1),
            recovery_s,
            truncated: to < planned_to,
            cycles_before: before.len() as u64,
            cycles_after: after.len() as u64,
        });
    }
    out
}
