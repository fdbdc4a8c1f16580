//! One cycle as both the supervised run and the study record it.

use tightloop::Vec2;

/// Everything recorded of one cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CycleRecord {
    pub k: u64,
    pub t: f64,
    pub q: Vec2,
    pub dq: Vec2,
    pub q_a: Vec2,
    pub dq_a: Vec2,
    pub tau: Vec2,
    pub s: Vec2,
    pub adaptive_bound: Vec2,
    pub kp_hat: Vec2,
    pub kd_hat: Vec2,
    /// The total uncertainty F acting on the plant this cycle (eq. 2).
    pub uncertainty: Vec2,
    pub clamped: bool,
}

impl CycleRecord {
    pub fn e(&self) -> Vec2 {
        self.q - self.q_a
    }

    pub fn de(&self) -> Vec2 {
        self.dq - self.dq_a
    }
}
