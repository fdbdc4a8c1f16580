//! The performance indices of control-laws.md (paper Table 2 and more).

use serde::Serialize;

use crate::lockstep::CycleRecord;

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Indices {
    /// RMSE of e per joint over the whole run, rad (the paper's index).
    pub rmse: [f64; 2],
    /// RMSE of e after the settling window, rad.
    pub rmse_settled: [f64; 2],
    pub max_abs_error: [f64; 2],
    /// RMS of ė, rad/s.
    pub rms_velocity_error: [f64; 2],
    pub peak_torque: [f64; 2],
    pub rms_torque: [f64; 2],
    /// Total variation of τ per second, N m/s.
    pub chattering: [f64; 2],
    pub clamped_cycles: u64,
    pub cycles: u64,
}

fn rms<'a>(values: impl Iterator<Item = &'a CycleRecord>, f: impl Fn(&CycleRecord) -> [f64; 2]) -> [f64; 2] {
    let mut sum = [0.0; 2];
    let mut n = 0usize;
    for c in values {
        let v = f(c);
        sum[0] += v[0] * v[0];
        sum[1] += v[1] * v[1];
        n += 1;
    }
    if n == 0 {
        return [f64::NAN; 2];
    }
    [(sum[0] / n as f64).sqrt(), (sum[1] / n as f64).sqrt()]
}

fn max_abs(cycles: &[CycleRecord], f: impl Fn(&CycleRecord) -> [f64; 2]) -> [f64; 2] {
    cycles.iter().fold([0.0f64; 2], |m, c| {
        let v = f(c);
        [m[0].max(v[0].abs()), m[1].max(v[1].abs())]
    })
}

impl Indices {
    /// Indices of a trace; `settle_s` starts the settled window; `period` is the control period.
    pub fn of(cycles: &[CycleRecord], settle_s: f64, period: f64) -> Self {
        let e = |c: &CycleRecord| c.e().into();
        let de = |c: &CycleRecord| c.de().into();
        let tau = |c: &CycleRecord| c.tau.into();
        let mut variation = [0.0; 2];
        for pair in cycles.windows(2) {
            for (j, v) in variation.iter_mut().enumerate() {
                *v += (pair[1].tau[j] - pair[0].tau[j]).abs();
            }
        }
        let duration = cycles.len() as f64 * period;
        Indices {
            rmse: rms(cycles.iter(), e),
            rmse_settled: rms(cycles.iter().filter(|c| c.t >= settle_s), e),
            max_abs_error: max_abs(cycles, e),
            rms_velocity_error: rms(cycles.iter(), de),
            peak_torque: max_abs(cycles, tau),
            rms_torque: rms(cycles.iter(), tau),
            chattering: variation.map(|v| if duration > 0.0 { v / duration } else { 0.0 }),
            clamped_cycles: cycles.iter().filter(|c| c.clamped).count() as u64,
            cycles: cycles.len() as u64,
        }
    }
}
