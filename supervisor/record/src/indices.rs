//! The performance indices of control-laws.md (paper Table 2 and more).

use serde::Serialize;

use crate::CycleRecord;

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

/// The indices accumulated one cycle at a time, so that a run of hours needs no trace in
/// memory; [`Indices::of`] is the same sums over a slice.
#[derive(Debug, Clone)]
pub struct IndicesAcc {
    settle_s: f64,
    period: f64,
    sum_e2: [f64; 2],
    sum_e2_settled: [f64; 2],
    settled: u64,
    max_e: [f64; 2],
    sum_de2: [f64; 2],
    max_tau: [f64; 2],
    sum_tau2: [f64; 2],
    variation: [f64; 2],
    last_tau: Option<[f64; 2]>,
    clamped: u64,
    cycles: u64,
}

fn rms(sum: [f64; 2], n: u64) -> [f64; 2] {
    if n == 0 {
        return [f64::NAN; 2];
    }
    [(sum[0] / n as f64).sqrt(), (sum[1] / n as f64).sqrt()]
}

impl IndicesAcc {
    /// `settle_s` starts the settled window; `period` is the control period.
    pub fn new(settle_s: f64, period: f64) -> Self {
        Self {
            settle_s,
            period,
            sum_e2: [0.0; 2],
            sum_e2_settled: [0.0; 2],
            settled: 0,
            max_e: [0.0; 2],
            sum_de2: [0.0; 2],
            max_tau: [0.0; 2],
            sum_tau2: [0.0; 2],
            variation: [0.0; 2],
            last_tau: None,
            clamped: 0,
            cycles: 0,
        }
    }

    pub fn push(&mut self, c: &CycleRecord) {
        let (e, de, tau): ([f64; 2], [f64; 2], [f64; 2]) = (c.e().into(), c.de().into(), c.tau.into());
        let settled = c.t >= self.settle_s;
        for j in 0..2 {
            self.sum_e2[j] += e[j] * e[j];
            if settled {
                self.sum_e2_settled[j] += e[j] * e[j];
            }
            self.max_e[j] = self.max_e[j].max(e[j].abs());
            self.sum_de2[j] += de[j] * de[j];
            self.max_tau[j] = self.max_tau[j].max(tau[j].abs());
            self.sum_tau2[j] += tau[j] * tau[j];
            if let Some(last) = self.last_tau {
                self.variation[j] += (tau[j] - last[j]).abs();
            }
        }
        self.last_tau = Some(tau);
        self.settled += u64::from(settled);
        self.clamped += u64::from(c.clamped);
        self.cycles += 1;
    }

    pub fn finish(&self) -> Indices {
        let duration = self.cycles as f64 * self.period;
        Indices {
            rmse: rms(self.sum_e2, self.cycles),
            rmse_settled: rms(self.sum_e2_settled, self.settled),
            max_abs_error: self.max_e,
            rms_velocity_error: rms(self.sum_de2, self.cycles),
            peak_torque: self.max_tau,
            rms_torque: rms(self.sum_tau2, self.cycles),
            chattering: self.variation.map(|v| if duration > 0.0 { v / duration } else { 0.0 }),
            clamped_cycles: self.clamped,
            cycles: self.cycles,
        }
    }
}

impl Indices {
    /// Indices of a trace; `settle_s` starts the settled window; `period` is the control period.
    pub fn of(cycles: &[CycleRecord], settle_s: f64, period: f64) -> Self {
        let mut acc = IndicesAcc::new(settle_s, period);
        for c in cycles {
            acc.push(c);
        }
        acc.finish()
    }
}
