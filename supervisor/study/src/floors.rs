//! How often the floors δ1 and δ2 of eqs. 15 and 16 bind in a run of ANFTSMC. Where a floor
//! binds, that gain is a constant, so a run whose floors bind most of the settled time is
//! running the fixed-gain law there, whatever its λ1 and λ2 say.

use controller::AnftsmcGains;
use serde::Serialize;
use tightloop_record::CycleRecord;

/// The share of the settled cycles (t ≥ the settling time) in which each floor binds, per
/// joint, from the trace's e and ė: the very values the law was given (e = q − q_d).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct FloorsBinding {
    /// |e_i| < δ1: K̂p_i held at k̂p δ1^(λ1−1) (eq. 15).
    pub delta1: [f64; 2],
    /// |ė_i| < δ2: K̂d_i held at k̂d δ2^(λ2−1) (eq. 16).
    pub delta2: [f64; 2],
    /// The settled cycles counted; 0 leaves both shares NaN.
    pub settled_cycles: u64,
}

impl FloorsBinding {
    pub fn of(gains: &AnftsmcGains, cycles: &[CycleRecord], settle_s: f64) -> Self {
        let (mut kp, mut kd, mut n) = ([0u64; 2], [0u64; 2], 0u64);
        for c in cycles.iter().filter(|c| c.t >= settle_s) {
            let bind = gains.floors_bind(c.e(), c.de());
            for j in 0..2 {
                kp[j] += u64::from(bind.kp[j]);
                kd[j] += u64::from(bind.kd[j]);
            }
            n += 1;
        }
        let share = |count: [u64; 2]| count.map(|c| if n == 0 { f64::NAN } else { c as f64 / n as f64 });
        Self { delta1: share(kp), delta2: share(kd), settled_cycles: n }
    }
}
