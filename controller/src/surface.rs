//! The nonsingular fast terminal sliding surface (paper eq. 9) and the terms built on it.

use serde::{Deserialize, Serialize};
use tightloop::config::{require_positive, ConfigError};
use tightloop::Vec2;

/// sig^c(x) = |x|^c sign(x), with sig^c(0) = 0.
#[inline]
pub fn sig(x: f64, c: f64) -> f64 {
    if x == 0.0 {
        0.0
    } else {
        x.abs().powf(c) * x.signum()
    }
}

/// sat(s) = s / (‖s‖ + ρ), the smooth replacement of sign(s) (eq. 25, Remark 5).
#[inline]
pub fn sat(s: Vec2, rho: f64) -> Vec2 {
    s / (s.norm() + rho)
}

/// The surface's terms of one cycle ([`Surface::terms`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SurfaceTerms {
    /// s (eq. 9).
    pub s: Vec2,
    /// Ψ Ξ⁻¹ (eq. 11).
    pub psi_xi_inv: Vec2,
    /// |ė|^(r-1), which eq. 17's adaptation also needs.
    pub de_pow_r1: Vec2,
}

/// Surface parameters: s = e + α sig^φ(e) + β sig^r(ė), r = a/b.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Surface {
    pub phi: f64,
    pub a: u32,
    pub b: u32,
    #[serde(deserialize_with = "tightloop::config::pair")]
    pub alpha: [f64; 2],
    #[serde(deserialize_with = "tightloop::config::pair")]
    pub beta: [f64; 2],
}

impl Surface {
    pub fn r(&self) -> f64 {
        f64::from(self.a) / f64::from(self.b)
    }

    /// The rules of control-laws.md: a, b positive odd, 1 < a/b < 2, φ > a/b, α, β > 0.
    pub fn validate(&self, prefix: &str) -> Result<(), ConfigError> {
        for (name, v) in [("a", self.a), ("b", self.b)] {
            if v == 0 || v % 2 == 0 {
                return Err(ConfigError::field(
                    format!("{prefix}.{name}"),
                    format!("must be a positive odd integer, got {v}"),
                ));
            }
        }
        let r = self.r();
        if !(r > 1.0 && r < 2.0) {
            return Err(ConfigError::field(format!("{prefix}.a"), format!("a/b must lie in (1, 2), got {r}")));
        }
        if !(self.phi.is_finite() && self.phi > r) {
            return Err(ConfigError::field(
                format!("{prefix}.phi"),
                format!("must exceed a/b = {r:.4}, got {}", self.phi),
            ));
        }
        require_positive(&format!("{prefix}.alpha"), &self.alpha)?;
        require_positive(&format!("{prefix}.beta"), &self.beta)
    }

    /// s, Ψ Ξ⁻¹ and |ė|^(r-1) in one pass, from two powers per joint instead of five:
    /// with p = |e|^(φ-1) and d = |ė|^(r-1), sig^φ(e) = e p, sig^r(ė) = ė d and
    /// sig^(2-r)(ė) = ė / d. Each product or quotient adds one rounding to the power's, so
    /// the terms agree with [`Surface::s`] and [`Surface::psi_xi_inv`], the textbook forms,
    /// to a few ulps (a test bounds it at 1e-13 relative).
    #[inline]
    pub fn terms(&self, e: Vec2, de: Vec2) -> SurfaceTerms {
        let (phi, r) = (self.phi, self.r());
        let mut t = SurfaceTerms { s: Vec2::zeros(), psi_xi_inv: Vec2::zeros(), de_pow_r1: Vec2::zeros() };
        for i in 0..2 {
            // 0^(c) = 0 for c > 0 (φ - 1 > 0, r - 1 > 0), so e = 0 and ė = 0 need no branch
            // here; sig^(2-r)(0) = 0 does.
            let p = e[i].abs().powf(phi - 1.0);
            let d = de[i].abs().powf(r - 1.0);
            let sig_2_r = if de[i] == 0.0 { 0.0 } else { de[i] / d };
            t.s[i] = e[i] + self.alpha[i] * (e[i] * p) + self.beta[i] * (de[i] * d);
            t.psi_xi_inv[i] = (1.0 + self.alpha[i] * phi * p) * sig_2_r / (self.beta[i] * r);
            t.de_pow_r1[i] = d;
        }
        t
    }

    /// s (eq. 9).
    pub fn s(&self, e: Vec2, de: Vec2) -> Vec2 {
        let r = self.r();
        Vec2::from_fn(|i, _| e[i] + self.alpha[i] * sig(e[i], self.phi) + self.beta[i] * sig(de[i], r))
    }

    /// Ψ Ξ⁻¹ in its nonsingular form (eq. 11, control-laws.md):
    /// (1 + α φ |e|^(φ-1)) sig^(2-r)(ė) / (β r). Never a division by Ξ, which is 0 at ė = 0.
    pub fn psi_xi_inv(&self, e: Vec2, de: Vec2) -> Vec2 {
        let r = self.r();
        Vec2::from_fn(|i, _| {
            (1.0 + self.alpha[i] * self.phi * e[i].abs().powf(self.phi - 1.0)) * sig(de[i], 2.0 - r)
                / (self.beta[i] * r)
        })
    }
}
