//! The five-bar (2-RRR) planar parallel manipulator of `shared/spec/robot-model.md`:
//! closed-form kinematics, the exact velocity and acceleration relations, and the
//! dynamics M(q), C(q, q̇) q̇, G(q) projected onto the two active joints (paper eq. 1).
//!
//! Everything here is a pure function of the parameters and the state, over
//! nalgebra fixed-size types, with no allocation.

use nalgebra::{Matrix2, Vector2};
use serde::{Deserialize, Serialize};

use crate::config::{ConfigError, Validate};

pub type Vec2 = Vector2<f64>;
pub type Mat2 = Matrix2<f64>;

/// Below this |sin| a chain or the passive pair counts as singular. The default robot's
/// workspace circle keeps both above 0.3; 1e-6 rad of margin is far from round-off.
pub const SINGULAR_SINE: f64 = 1e-6;

/// The default robot description, shipped in the repository.
pub const DEFAULT_ROBOT_TOML: &str = include_str!("../config/robots/five-bar.toml");

#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum KinematicsError {
    #[error("the point ({x:.5}, {y:.5}) m is out of reach of chain {chain}")]
    Unreachable { chain: u8, x: f64, y: f64 },
    #[error("chain {chain} is stretched or folded: sin(phi - theta) = {sine:.3e}")]
    ChainSingular { chain: u8, sine: f64 },
    #[error("the distal links are aligned: sin(phi1 - phi2) = {sine:.3e}")]
    PassiveSingular { sine: f64 },
    #[error("the elbows are {distance:.5} m apart, more than the two distal links reach")]
    LoopOpen { distance: f64 },
    #[error("the state is not finite")]
    NotFinite,
}

/// Geometry of the two chains. A1 = (+l0, 0), A2 = (-l0, 0).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Geometry {
    /// Half the distance between the base joints, m.
    pub l0: f64,
    /// Crank length, m.
    pub l1: f64,
    /// Distal link length, m.
    pub l2: f64,
    /// Inverse-kinematics working mode σ of each chain, +1 or -1.
    pub working_modes: [i8; 2],
    /// Forward-kinematics assembly mode κ, +1 or -1.
    pub assembly_mode: i8,
}

/// Masses and inertias, identical for both chains.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Inertia {
    pub m1: f64,
    pub m2: f64,
    pub lg1: f64,
    pub lg2: f64,
    pub j1: f64,
    pub j2: f64,
    /// Actuator rotor inertia reflected to each crank joint, kg m².
    pub jr: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Actuators {
    /// Symmetric torque limit of each active joint, N m.
    pub torque_limit: [f64; 2],
}

/// A robot description file (TOML).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotParams {
    pub name: String,
    /// Gravity along -y, m/s². 0 for a horizontal table.
    pub gravity: f64,
    pub geometry: Geometry,
    pub inertia: Inertia,
    pub actuators: Actuators,
}

impl Validate for RobotParams {
    fn validate(&self) -> Result<(), ConfigError> {
        let g = &self.geometry;
        let i = &self.inertia;
        let positive = [
            ("geometry.l0", g.l0),
            ("geometry.l1", g.l1),
            ("geometry.l2", g.l2),
            ("inertia.m1", i.m1),
            ("inertia.m2", i.m2),
            ("inertia.lg1", i.lg1),
            ("inertia.lg2", i.lg2),
            ("inertia.j1", i.j1),
            ("inertia.j2", i.j2),
            ("actuators.torque_limit[0]", self.actuators.torque_limit[0]),
            ("actuators.torque_limit[1]", self.actuators.torque_limit[1]),
        ];
        for (field, value) in positive {
            if !(value.is_finite() && value > 0.0) {
                return Err(ConfigError::field(field, format!("must be positive and finite, got {value}")));
            }
        }
        if !(i.jr.is_finite() && i.jr >= 0.0) {
            return Err(ConfigError::field("inertia.jr", format!("must be zero or positive, got {}", i.jr)));
        }
        if !(self.gravity.is_finite() && self.gravity >= 0.0) {
            return Err(ConfigError::field("gravity", format!("must be zero or positive, got {}", self.gravity)));
        }
        for (n, m) in g.working_modes.iter().enumerate() {
            if m.abs() != 1 {
                return Err(ConfigError::field(
                    format!("geometry.working_modes[{n}]"),
                    format!("must be +1 or -1, got {m}"),
                ));
            }
        }
        if g.assembly_mode.abs() != 1 {
            return Err(ConfigError::field(
                "geometry.assembly_mode",
                format!("must be +1 or -1, got {}", g.assembly_mode),
            ));
        }
        if i.lg1 > g.l1 {
            return Err(ConfigError::field(
                "inertia.lg1",
                format!("{} m lies beyond the crank (l1 = {} m)", i.lg1, g.l1),
            ));
        }
        if i.lg2 > g.l2 {
            return Err(ConfigError::field(
                "inertia.lg2",
                format!("{} m lies beyond the distal link (l2 = {} m)", i.lg2, g.l2),
            ));
        }
        Ok(())
    }
}

impl Default for RobotParams {
    fn default() -> Self {
        crate::config::from_toml_str(DEFAULT_ROBOT_TOML, "config/robots/five-bar.toml")
            .expect("the shipped robot description is valid")
    }
}

/// Joint angles of both chains: active cranks θ and passive distal links φ (absolute, rad).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub theta: Vec2,
    pub phi: Vec2,
}

/// A joint-space target for the active joints: q_a, q̇_a, q̈_a.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct JointTarget {
    pub q: Vec2,
    pub dq: Vec2,
    pub ddq: Vec2,
}

/// The nominal model at one state, in active-joint space.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Dynamics {
    /// Inertia matrix M(q), symmetric positive definite.
    pub m: Mat2,
    /// Coriolis and centrifugal torques C(q, q̇) q̇.
    pub c_dq: Vec2,
    /// Gravity torques G(q).
    pub g: Vec2,
    /// Passive angles φ at this state.
    pub phi: Vec2,
    /// Passive rates φ̇ = S θ̇.
    pub dphi: Vec2,
}

fn u(a: f64) -> Vec2 {
    Vec2::new(a.cos(), a.sin())
}

fn u_perp(a: f64) -> Vec2 {
    Vec2::new(-a.sin(), a.cos())
}

fn perp(v: Vec2) -> Vec2 {
    Vec2::new(-v.y, v.x)
}

/// The robot: validated parameters and the model's functions.
#[derive(Debug, Clone, PartialEq)]
pub struct Robot {
    params: RobotParams,
}

impl Default for Robot {
    fn default() -> Self {
        Self { params: RobotParams::default() }
    }
}

impl Robot {
    pub fn new(params: RobotParams) -> Result<Self, ConfigError> {
        params.validate()?;
        Ok(Self { params })
    }

    pub fn params(&self) -> &RobotParams {
        &self.params
    }

    pub fn torque_limit(&self) -> Vec2 {
        Vec2::from(self.params.actuators.torque_limit)
    }

    /// Base joint Ai of chain i (0 or 1).
    pub fn base(&self, chain: usize) -> Vec2 {
        let l0 = self.params.geometry.l0;
        if chain == 0 {
            Vec2::new(l0, 0.0)
        } else {
            Vec2::new(-l0, 0.0)
        }
    }

    /// Elbow Bi = Ai + l1 u(θi).
    pub fn elbow(&self, chain: usize, theta: f64) -> Vec2 {
        self.base(chain) + self.params.geometry.l1 * u(theta)
    }

    /// Inverse kinematics E -> (θ, φ) in the configured working modes.
    pub fn inverse_kinematics(&self, e: Vec2) -> Result<Pose, KinematicsError> {
        if !(e.x.is_finite() && e.y.is_finite()) {
            return Err(KinematicsError::NotFinite);
        }
        let g = &self.params.geometry;
        let mut theta = Vec2::zeros();
        let mut phi = Vec2::zeros();
        for i in 0..2 {
            let d = e - self.base(i);
            let r = d.norm();
            let cos_arg = (g.l1 * g.l1 + r * r - g.l2 * g.l2) / (2.0 * g.l1 * r);
            if !(cos_arg.abs() <= 1.0) {
                return Err(KinematicsError::Unreachable { chain: i as u8 + 1, x: e.x, y: e.y });
            }
            theta[i] = d.y.atan2(d.x) + f64::from(g.working_modes[i]) * cos_arg.acos();
            let from_elbow = e - self.elbow(i, theta[i]);
            phi[i] = from_elbow.y.atan2(from_elbow.x);
            let sine = (phi[i] - theta[i]).sin();
            if sine.abs() < SINGULAR_SINE {
                return Err(KinematicsError::ChainSingular { chain: i as u8 + 1, sine });
            }
        }
        let sine = (phi[0] - phi[1]).sin();
        if sine.abs() < SINGULAR_SINE {
            return Err(KinematicsError::PassiveSingular { sine });
        }
        Ok(Pose { theta, phi })
    }

    /// Forward kinematics θ -> (E, φ) in the configured assembly mode.
    pub fn forward_kinematics(&self, theta: Vec2) -> Result<(Vec2, Vec2), KinematicsError> {
        if !(theta.x.is_finite() && theta.y.is_finite()) {
            return Err(KinematicsError::NotFinite);
        }
        let g = &self.params.geometry;
        let b1 = self.elbow(0, theta[0]);
        let b2 = self.elbow(1, theta[1]);
        let b12 = b2 - b1;
        let h = b12.norm();
        let reach_sq = g.l2 * g.l2 - 0.25 * h * h;
        if !(reach_sq >= 0.0) || h == 0.0 {
            return Err(KinematicsError::LoopOpen { distance: h });
        }
        let n = perp(b12) / h;
        let e = 0.5 * (b1 + b2) + f64::from(g.assembly_mode) * reach_sq.sqrt() * n;
        let d1 = e - b1;
        let d2 = e - b2;
        let phi = Vec2::new(d1.y.atan2(d1.x), d2.y.atan2(d2.x));
        let sine = (phi[0] - phi[1]).sin();
        if sine.abs() < SINGULAR_SINE {
            return Err(KinematicsError::PassiveSingular { sine });
        }
        for i in 0..2 {
            let sine = (phi[i] - theta[i]).sin();
            if sine.abs() < SINGULAR_SINE {
                return Err(KinematicsError::ChainSingular { chain: i as u8 + 1, sine });
            }
        }
        Ok((e, phi))
    }

    /// Per chain, solves [l1 u⊥(θi)  l2 u⊥(φi)] [a; b] = rhs (robot-model.md, velocities
    /// and accelerations). Returns (crank component, distal component).
    fn solve_chain(&self, chain: usize, theta: f64, phi: f64, rhs: Vec2) -> Result<(f64, f64), KinematicsError> {
        let g = &self.params.geometry;
        let sine = (phi - theta).sin();
        if sine.abs() < SINGULAR_SINE {
            return Err(KinematicsError::ChainSingular { chain: chain as u8 + 1, sine });
        }
        let a = Mat2::from_columns(&[g.l1 * u_perp(theta), g.l2 * u_perp(phi)]);
        let det = a.determinant();
        let crank = (rhs.x * a[(1, 1)] - rhs.y * a[(0, 1)]) / det;
        let distal = (a[(0, 0)] * rhs.y - a[(1, 0)] * rhs.x) / det;
        Ok((crank, distal))
    }

    /// The joint-space reference from a Cartesian point E with its exact first and second
    /// time derivatives: IK, then the velocity and acceleration relations per chain.
    pub fn joint_target(&self, e: Vec2, de: Vec2, dde: Vec2) -> Result<JointTarget, KinematicsError> {
        let pose = self.inverse_kinematics(e)?;
        let g = &self.params.geometry;
        let mut target = JointTarget { q: pose.theta, ..JointTarget::default() };
        for i in 0..2 {
            let (th, ph) = (pose.theta[i], pose.phi[i]);
            let (dth, dph) = self.solve_chain(i, th, ph, de)?;
            let rhs = dde + g.l1 * u(th) * dth * dth + g.l2 * u(ph) * dph * dph;
            let (ddth, _) = self.solve_chain(i, th, ph, rhs)?;
            target.dq[i] = dth;
            target.ddq[i] = ddth;
        }
        Ok(target)
    }

    /// The loop-closure map φ̇ = S θ̇ and its drift term w (φ̈ = S θ̈ + w) at a pose.
    fn closure(&self, theta: Vec2, phi: Vec2, dtheta: Vec2) -> Result<(Mat2, Vec2, Vec2), KinematicsError> {
        let g = &self.params.geometry;
        let pp = Mat2::from_columns(&[g.l2 * u_perp(phi[0]), -g.l2 * u_perp(phi[1])]);
        let pa = Mat2::from_columns(&[-g.l1 * u_perp(theta[0]), g.l1 * u_perp(theta[1])]);
        let sine = (phi[0] - phi[1]).sin();
        let pp_inv = match pp.try_inverse() {
            Some(inv) if sine.abs() >= SINGULAR_SINE => inv,
            _ => return Err(KinematicsError::PassiveSingular { sine }),
        };
        let s = pp_inv * pa;
        let dphi = s * dtheta;
        let chain_term = |i: usize| -g.l1 * u(theta[i]) * dtheta[i].powi(2) - g.l2 * u(phi[i]) * dphi[i].powi(2);
        let gamma = chain_term(0) - chain_term(1);
        let w = -(pp_inv * gamma);
        Ok((s, dphi, w))
    }

    /// The nominal dynamics at (θ, θ̇), reduced to the active joints through W = [I; S].
    ///
    /// With the chains' blocks Ma (crank-crank), Mc (crank-distal), Mp (distal-distal),
    /// which are diagonal across chains, Wᵀ Mo W = Ma + Mc S + Sᵀ Mc + Sᵀ Mp S,
    /// Wᵀ (Mo w4 + Vo) = Mc w + Va + Sᵀ (Mp w + Vp) and Wᵀ Go = Ga + Sᵀ Gp; this is the
    /// 4x4 product of robot-model.md written without the zero blocks.
    pub fn dynamics(&self, theta: Vec2, dtheta: Vec2) -> Result<Dynamics, KinematicsError> {
        if !(dtheta.x.is_finite() && dtheta.y.is_finite()) {
            return Err(KinematicsError::NotFinite);
        }
        let (_, phi) = self.forward_kinematics(theta)?;
        let (s, dphi, w) = self.closure(theta, phi, dtheta)?;
        let i = &self.params.inertia;
        let l1 = self.params.geometry.l1;
        let h = i.m2 * l1 * i.lg2;
        let m_crank = i.m1 * i.lg1 * i.lg1 + i.j1 + i.m2 * l1 * l1 + i.jr;
        let m_distal = i.m2 * i.lg2 * i.lg2 + i.j2;
        let gravity = self.params.gravity;

        let mut mc = Mat2::zeros();
        let mut va = Vec2::zeros();
        let mut vp = Vec2::zeros();
        let mut ga = Vec2::zeros();
        let mut gp = Vec2::zeros();
        for c in 0..2 {
            let (sn, cs) = (theta[c] - phi[c]).sin_cos();
            mc[(c, c)] = h * cs;
            va[c] = h * sn * dphi[c] * dphi[c];
            vp[c] = -h * sn * dtheta[c] * dtheta[c];
            ga[c] = (i.m1 * i.lg1 + i.m2 * l1) * gravity * theta[c].cos();
            gp[c] = i.m2 * i.lg2 * gravity * phi[c].cos();
        }
        let ma = Mat2::from_diagonal_element(m_crank);
        let mp = Mat2::from_diagonal_element(m_distal);
        let st = s.transpose();
        let mc_s = mc * s;
        let m = ma + mc_s + mc_s.transpose() + st * mp * s;
        let c_dq = mc * w + va + st * (mp * w + vp);
        let g = ga + st * gp;
        Ok(Dynamics { m, c_dq, g, phi, dphi })
    }

    /// Kinetic energy ½ θ̇ᵀ M θ̇ plus potential energy at (θ, θ̇), J.
    pub fn energy(&self, theta: Vec2, dtheta: Vec2) -> Result<f64, KinematicsError> {
        let dynamics = self.dynamics(theta, dtheta)?;
        let kinetic = 0.5 * dtheta.dot(&(dynamics.m * dtheta));
        let i = &self.params.inertia;
        let l1 = self.params.geometry.l1;
        let potential: f64 = (0..2)
            .map(|c| {
                self.params.gravity
                    * (i.m1 * i.lg1 * theta[c].sin() + i.m2 * (l1 * theta[c].sin() + i.lg2 * dynamics.phi[c].sin()))
            })
            .sum();
        Ok(kinetic + potential)
    }
}
