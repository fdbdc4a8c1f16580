//! NFTSMC, the baseline (paper eq. 12).

use serde::{Deserialize, Serialize};
use tightloop::config::{require_non_negative, require_positive, ConfigError};
use tightloop::{Dynamics, JointTarget, Vec2};

use crate::surface::{sat, Surface};
use crate::LawTelemetry;

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NftsmcGains {
    /// Bound of the lumped uncertainty.
    pub m0: f64,
    /// Extra switching gain.
    pub xi: f64,
    /// Boundary of sat (eq. 25).
    pub rho: f64,
    pub surface: Surface,
}

impl NftsmcGains {
    pub fn validate(&self) -> Result<(), ConfigError> {
        require_non_negative("nftsmc.m0", &[self.m0])?;
        require_non_negative("nftsmc.xi", &[self.xi])?;
        require_positive("nftsmc.rho", &[self.rho])?;
        self.surface.validate("nftsmc.surface")
    }
}

/// u = -M [Ψ Ξ⁻¹ - q̈_a + (m0 + ξ) sat(s)] + C q̇ + G, the form of eq. 12 with
/// D = M⁻¹(-C q̇ - G) multiplied out, so that M is never inverted.
pub fn torque(gains: &NftsmcGains, e: Vec2, de: Vec2, target: &JointTarget, model: &Dynamics) -> (Vec2, LawTelemetry) {
    let surface = &gains.surface;
    let terms = surface.terms(e, de);
    let s = terms.s;
    let v = terms.psi_xi_inv - target.ddq + (gains.m0 + gains.xi) * sat(s, gains.rho);
    let tau = -(model.m * v) + model.c_dq + model.g;
    let telemetry =
        LawTelemetry { s, adaptive_bound: Vec2::repeat(gains.m0), kp_hat: Vec2::zeros(), kd_hat: Vec2::zeros() };
    (tau, telemetry)
}
