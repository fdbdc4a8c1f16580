//! ANFTSMC, the proposed law (paper eqs. 14-17), with one adaptive bound m̂0 per joint.

use serde::{Deserialize, Serialize};
use tightloop::config::{require_positive, ConfigError};
use tightloop::{Dynamics, JointTarget, Vec2};

use crate::surface::{sat, Surface};
use crate::LawTelemetry;

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AnftsmcGains {
    /// k̂p of eq. 15.
    pub kp: f64,
    /// k̂d of eq. 16.
    pub kd: f64,
    pub lambda1: f64,
    pub lambda2: f64,
    pub delta1: f64,
    pub delta2: f64,
    /// Adaptation rate c of eq. 17.
    pub c: f64,
    /// Boundary of sat (eq. 25).
    pub rho: f64,
    /// This project's own option, not the paper's: an upper bound on m̂0 against drift
    /// under measurement noise. Absent (off) by default.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub adaptive_bound_max: Option<f64>,
    pub surface: Surface,
}

impl AnftsmcGains {
    pub fn validate(&self) -> Result<(), ConfigError> {
        require_positive("anftsmc.kp", &[self.kp])?;
        require_positive("anftsmc.kd", &[self.kd])?;
        require_positive("anftsmc.lambda1", &[self.lambda1])?;
        require_positive("anftsmc.lambda2", &[self.lambda2])?;
        require_positive("anftsmc.delta1", &[self.delta1])?;
        require_positive("anftsmc.delta2", &[self.delta2])?;
        require_positive("anftsmc.c", &[self.c])?;
        require_positive("anftsmc.rho", &[self.rho])?;
        if let Some(max) = self.adaptive_bound_max {
            require_positive("anftsmc.adaptive_bound_max", &[max])?;
        }
        self.surface.validate("anftsmc.surface")
    }

    /// Which floors of eqs. 15 and 16 bind at (e, ė): where |e_i| < δ1, K̂p_i is the constant
    /// k̂p δ1^(λ1-1) and no longer grows as e_i shrinks; likewise δ2 for K̂d_i. A floor that
    /// binds most of the time turns that gain into a fixed one.
    pub fn floors_bind(&self, e: Vec2, de: Vec2) -> FloorsBind {
        FloorsBind { kp: [0, 1].map(|i| e[i].abs() < self.delta1), kd: [0, 1].map(|i| de[i].abs() < self.delta2) }
    }
}

/// Per joint, whether the floor δ1 (eq. 15, `kp`) and δ2 (eq. 16, `kd`) binds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct FloorsBind {
    pub kp: [bool; 2],
    pub kd: [bool; 2],
}

/// The law with its state: the adaptive bound m̂0, one per joint, m̂0(0) = 0.
#[derive(Debug, Clone, PartialEq)]
pub struct Anftsmc {
    pub gains: AnftsmcGains,
    adaptive_bound: Vec2,
}

impl Anftsmc {
    pub fn new(gains: AnftsmcGains) -> Self {
        Self { gains, adaptive_bound: Vec2::zeros() }
    }

    pub fn adaptive_bound(&self) -> Vec2 {
        self.adaptive_bound
    }

    /// One control period: the torque of eq. 14 with the current m̂0, then m̂0 advanced by
    /// forward Euler over `dt` (eq. 17). The increment is never negative (Remark 3).
    pub fn step(&mut self, e: Vec2, de: Vec2, target: &JointTarget, model: &Dynamics, dt: f64) -> (Vec2, LawTelemetry) {
        let g = &self.gains;
        let surface = &g.surface;
        let terms = surface.terms(e, de);
        let s = terms.s;
        // Eqs. 15 and 16: the floors δ keep the negative power λ1 - 1 finite at e = 0.
        let kp_hat = Vec2::from_fn(|i, _| g.kp * e[i].abs().max(g.delta1).powf(g.lambda1 - 1.0));
        let kd_hat = Vec2::from_fn(|i, _| g.kd * de[i].abs().max(g.delta2).powf(g.lambda2 - 1.0));
        let switching = (self.adaptive_bound + kd_hat).component_mul(&sat(s, g.rho));
        let v = terms.psi_xi_inv - target.ddq + kp_hat.component_mul(&s) + switching;
        let tau = -(model.m * v) + model.c_dq + model.g;
        let telemetry = LawTelemetry { s, adaptive_bound: self.adaptive_bound, kp_hat, kd_hat };

        for i in 0..2 {
            let rate = g.c * s[i].abs() * terms.de_pow_r1[i];
            if rate.is_finite() {
                let next = self.adaptive_bound[i] + dt * rate;
                self.adaptive_bound[i] = match g.adaptive_bound_max {
                    Some(max) => next.min(max).max(self.adaptive_bound[i]),
                    None => next,
                };
            }
        }
        (tau, telemetry)
    }
}
