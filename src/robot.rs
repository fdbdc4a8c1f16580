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

/// Relative round-off tolerated at the edge of the workspace before a point counts as out
/// of reach (there it is singular instead).
const BOUNDARY_ULPS: f64 = 1e-12;

/// The default robot description, shipped in the repository.
pub const DEFAULT_ROBOT_TOML: &str = include_str!("../config/robots/five-bar.toml");

#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum KinematicsError {
    #[error("the point ({}, {}) m is out of reach of chain {chain}", Metres(*x), Metres(*y))]
    Unreachable { chain: u8, x: f64, y: f64 },
    #[error("chain {chain} is stretched or folded: sin(phi - theta) = {sine:.3e}")]
    ChainSingular { chain: u8, sine: f64 },
    #[error("the distal links are aligned: sin(phi1 - phi2) = {sine:.3e}")]
    PassiveSingular { sine: f64 },
    #[error("the elbows are {} m apart, more than the two distal links reach", Metres(*distance))]
    LoopOpen { distance: f64 },
    #[error("the state is not finite")]
    NotFinite,
    /// The robot's numbers overflow the model here (a parameter of 1e308, say).
    #[error("the model's M, C q̇ or G is not finite at this state (a robot parameter out of range?)")]
    ModelNotFinite,
}

/// A length for a message: to 0.01 mm where that is short, else in exponent form (a radius
/// of 1e308 is not printed as 309 digits).
struct Metres(f64);

impl std::fmt::Display for Metres {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if self.0.abs() < 1e6 {
            write!(f, "{:.5}", self.0)
        } else {
            write!(f, "{:.3e}", self.0)
        }
    }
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
    #[serde(deserialize_with = "crate::config::pair")]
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
    /// Passive rates φ̇ = S θ̇. (The passive angles come from `forward_kinematics`: the
    /// model itself needs only their unit vectors, not two atan2.)
    pub dphi: Vec2,
}

fn u(a: f64) -> Vec2 {
    let (s, c) = a.sin_cos();
    Vec2::new(c, s)
}

fn perp(v: Vec2) -> Vec2 {
    Vec2::new(-v.y, v.x)
}

/// Unit vectors of a pose, computed once: u(θi) and u(φi) per chain (u⊥ is their perp).
/// The passive directions come from (E - Bi) / l2, so the model needs no trigonometry
/// beyond sin_cos(θ).
#[derive(Debug, Clone, Copy)]
struct PoseVectors {
    crank: [Vec2; 2],
    distal: [Vec2; 2],
}

impl PoseVectors {
    /// sin(φi - θi), zero when chain i is stretched or folded.
    fn chain_sine(&self, i: usize) -> f64 {
        self.crank[i].perp(&self.distal[i])
    }

    fn check(&self) -> Result<(), KinematicsError> {
        for i in 0..2 {
            let sine = self.chain_sine(i);
            if sine.abs() < SINGULAR_SINE {
                return Err(KinematicsError::ChainSingular { chain: i as u8 + 1, sine });
            }
        }
        // sin(φ1 - φ2)
        let sine = self.distal[1].perp(&self.distal[0]);
        if sine.abs() < SINGULAR_SINE {
            return Err(KinematicsError::PassiveSingular { sine });
        }
        Ok(())
    }

    fn phi(&self) -> Vec2 {
        Vec2::new(self.distal[0].y.atan2(self.distal[0].x), self.distal[1].y.atan2(self.distal[1].x))
    }
}

/// The robot: validated parameters and the model's functions.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Robot {
    params: RobotParams,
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

    /// IK with the pose's unit vectors.
    fn inverse_vectors(&self, e: Vec2) -> Result<(Vec2, PoseVectors), KinematicsError> {
        if !(e.x.is_finite() && e.y.is_finite()) {
            return Err(KinematicsError::NotFinite);
        }
        let g = &self.params.geometry;
        let mut theta = Vec2::zeros();
        let mut v = PoseVectors { crank: [Vec2::zeros(); 2], distal: [Vec2::zeros(); 2] };
        for i in 0..2 {
            let d = e - self.base(i);
            let r = d.norm();
            let cos_arg = (g.l1 * g.l1 + r * r - g.l2 * g.l2) / (2.0 * g.l1 * r);
            // A few ulps past ±1 is the boundary of the workspace, not beyond it: clamp, and
            // let the singularity check report it.
            if cos_arg.is_nan() || cos_arg.abs() > 1.0 + BOUNDARY_ULPS {
                return Err(KinematicsError::Unreachable { chain: i as u8 + 1, x: e.x, y: e.y });
            }
            theta[i] = d.y.atan2(d.x) + f64::from(g.working_modes[i]) * cos_arg.clamp(-1.0, 1.0).acos();
            v.crank[i] = u(theta[i]);
            v.distal[i] = (d - g.l1 * v.crank[i]) / g.l2;
        }
        v.check()?;
        Ok((theta, v))
    }

    /// FK with the pose's unit vectors.
    fn forward_vectors(&self, theta: Vec2) -> Result<(Vec2, PoseVectors), KinematicsError> {
        if !(theta.x.is_finite() && theta.y.is_finite()) {
            return Err(KinematicsError::NotFinite);
        }
        let g = &self.params.geometry;
        let crank = [u(theta[0]), u(theta[1])];
        let b1 = self.base(0) + g.l1 * crank[0];
        let b2 = self.base(1) + g.l1 * crank[1];
        let b12 = b2 - b1;
        let h = b12.norm();
        let reach_sq = g.l2 * g.l2 - 0.25 * h * h;
        if reach_sq.is_nan() || reach_sq < -BOUNDARY_ULPS * g.l2 * g.l2 || h == 0.0 {
            return Err(KinematicsError::LoopOpen { distance: h });
        }
        let n = perp(b12) / h;
        let e = 0.5 * (b1 + b2) + f64::from(g.assembly_mode) * reach_sq.max(0.0).sqrt() * n;
        let v = PoseVectors { crank, distal: [(e - b1) / g.l2, (e - b2) / g.l2] };
        v.check()?;
        Ok((e, v))
    }

    /// Inverse kinematics E -> (θ, φ) in the configured working modes.
    pub fn inverse_kinematics(&self, e: Vec2) -> Result<Pose, KinematicsError> {
        let (theta, v) = self.inverse_vectors(e)?;
        Ok(Pose { theta, phi: v.phi() })
    }

    /// Forward kinematics θ -> (E, φ) in the configured assembly mode.
    pub fn forward_kinematics(&self, theta: Vec2) -> Result<(Vec2, Vec2), KinematicsError> {
        let (e, v) = self.forward_vectors(theta)?;
        Ok((e, v.phi()))
    }

    /// Per chain, solves [l1 u⊥(θi)  l2 u⊥(φi)] [a; b] = rhs (robot-model.md, velocities
    /// and accelerations) by Cramer's rule; det = l1 l2 sin(φi - θi), checked non-zero by
    /// the kinematics. Returns (crank component, distal component).
    fn solve_chain(&self, v: &PoseVectors, i: usize, rhs: Vec2) -> (f64, f64) {
        let g = &self.params.geometry;
        let (a, b) = (g.l1 * perp(v.crank[i]), g.l2 * perp(v.distal[i]));
        let det = a.perp(&b);
        (rhs.perp(&b) / det, a.perp(&rhs) / det)
    }

    /// The joint-space reference from a Cartesian point E with its exact first and second
    /// time derivatives: IK, then the velocity and acceleration relations per chain.
    pub fn joint_target(&self, e: Vec2, de: Vec2, dde: Vec2) -> Result<JointTarget, KinematicsError> {
        let (theta, v) = self.inverse_vectors(e)?;
        let g = &self.params.geometry;
        let mut target = JointTarget { q: theta, ..JointTarget::default() };
        for i in 0..2 {
            let (dth, dph) = self.solve_chain(&v, i, de);
            let rhs = dde + g.l1 * v.crank[i] * dth * dth + g.l2 * v.distal[i] * dph * dph;
            let (ddth, _) = self.solve_chain(&v, i, rhs);
            target.dq[i] = dth;
            target.ddq[i] = ddth;
        }
        Ok(target)
    }

    /// The loop-closure map φ̇ = S θ̇ and its drift term w (φ̈ = S θ̈ + w) at a pose.
    fn closure(&self, v: &PoseVectors, dtheta: Vec2) -> (Mat2, Vec2, Vec2) {
        let g = &self.params.geometry;
        let pp = Mat2::from_columns(&[g.l2 * perp(v.distal[0]), -g.l2 * perp(v.distal[1])]);
        let pa = Mat2::from_columns(&[-g.l1 * perp(v.crank[0]), g.l1 * perp(v.crank[1])]);
        // det Pp = l2² sin(φ1 - φ2), checked non-zero by the kinematics.
        let det = pp.determinant();
        let pp_inv = Mat2::new(pp[(1, 1)], -pp[(0, 1)], -pp[(1, 0)], pp[(0, 0)]) / det;
        let s = pp_inv * pa;
        let dphi = s * dtheta;
        let chain_term = |i: usize| -g.l1 * v.crank[i] * dtheta[i].powi(2) - g.l2 * v.distal[i] * dphi[i].powi(2);
        let gamma = chain_term(0) - chain_term(1);
        let w = -(pp_inv * gamma);
        (s, dphi, w)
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
        let (_, v) = self.forward_vectors(theta)?;
        let (s, dphi, w) = self.closure(&v, dtheta);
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
            // cos(θ - φ) and sin(θ - φ) from the unit vectors.
            let cs = v.crank[c].dot(&v.distal[c]);
            let sn = -v.chain_sine(c);
            mc[(c, c)] = h * cs;
            va[c] = h * sn * dphi[c] * dphi[c];
            vp[c] = -h * sn * dtheta[c] * dtheta[c];
            ga[c] = (i.m1 * i.lg1 + i.m2 * l1) * gravity * v.crank[c].x;
            gp[c] = i.m2 * i.lg2 * gravity * v.distal[c].x;
        }
        let ma = Mat2::from_diagonal_element(m_crank);
        let mp = Mat2::from_diagonal_element(m_distal);
        let st = s.transpose();
        let mc_s = mc * s;
        let m = ma + mc_s + mc_s.transpose() + st * mp * s;
        // Sᵀ Mp S is symmetric in exact arithmetic; make it so in floating point too.
        let m = 0.5 * (m + m.transpose());
        let c_dq = mc * w + va + st * (mp * w + vp);
        let g = ga + st * gp;
        if !(m.iter().chain(c_dq.iter()).chain(g.iter()).all(|v| v.is_finite())) {
            return Err(KinematicsError::ModelNotFinite);
        }
        Ok(Dynamics { m, c_dq, g, dphi })
    }

    /// The end effector's Jacobian J (Ė = J θ̇) and drift (Ë = J θ̈ + drift) at (θ, θ̇),
    /// through chain 1: E = B1 + l1 u(θ1) + l2 u(φ1) with φ̇ = S θ̇ and φ̈ = S θ̈ + w.
    pub fn end_effector_jacobian(&self, theta: Vec2, dtheta: Vec2) -> Result<(Mat2, Vec2), KinematicsError> {
        if !(dtheta.x.is_finite() && dtheta.y.is_finite()) {
            return Err(KinematicsError::NotFinite);
        }
        let (_, v) = self.forward_vectors(theta)?;
        let (s, dphi, w) = self.closure(&v, dtheta);
        let g = &self.params.geometry;
        let (crank, distal) = (v.crank[0], v.distal[0]);
        // Column j: l1 u⊥(θ1) δ1j + l2 u⊥(φ1) S1j.
        let j = Mat2::from_columns(&[
            g.l1 * perp(crank) + g.l2 * perp(distal) * s[(0, 0)],
            g.l2 * perp(distal) * s[(0, 1)],
        ]);
        let drift = -g.l1 * crank * dtheta[0].powi(2) - g.l2 * distal * dphi[0].powi(2) + g.l2 * perp(distal) * w[0];
        Ok((j, drift))
    }

    /// A point mass `mass` kg carried at the end effector, in active-joint space (the virtual
    /// work of its inertia and weight): M_p = m Jᵀ J, C_p q̇ = m Jᵀ drift, G_p = m g Jᵀ ŷ.
    pub fn payload_dynamics(&self, theta: Vec2, dtheta: Vec2, mass: f64) -> Result<Dynamics, KinematicsError> {
        let (j, drift) = self.end_effector_jacobian(theta, dtheta)?;
        let jt = j.transpose();
        Ok(Dynamics {
            m: mass * jt * j,
            c_dq: mass * (jt * drift),
            g: mass * self.params.gravity * (jt * Vec2::new(0.0, 1.0)),
            dphi: Vec2::zeros(),
        })
    }

    /// Kinetic energy ½ θ̇ᵀ M θ̇ plus potential energy at (θ, θ̇), J.
    pub fn energy(&self, theta: Vec2, dtheta: Vec2) -> Result<f64, KinematicsError> {
        let dynamics = self.dynamics(theta, dtheta)?;
        let (_, phi) = self.forward_kinematics(theta)?;
        let kinetic = 0.5 * dtheta.dot(&(dynamics.m * dtheta));
        let i = &self.params.inertia;
        let l1 = self.params.geometry.l1;
        let potential: f64 = (0..2)
            .map(|c| {
                self.params.gravity
                    * (i.m1 * i.lg1 * theta[c].sin() + i.m2 * (l1 * theta[c].sin() + i.lg2 * phi[c].sin()))
            })
            .sum();
        Ok(kinetic + potential)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Scenario;

    /// Points of the default workspace circle, and their joint targets.
    fn default_path(samples: usize) -> Vec<(Vec2, JointTarget)> {
        let robot = Robot::default();
        let scenario = Scenario::shipped("case2").unwrap();
        (0..samples)
            .map(|n| {
                let t = n as f64 / samples as f64 * std::f64::consts::TAU / scenario.reference.omega;
                let (e, _, _) = scenario.reference.point(t);
                (e, scenario.joint_target(&robot, t).unwrap())
            })
            .collect()
    }

    #[test]
    fn the_end_effector_jacobian_and_drift_are_the_kinematics_derivatives() {
        let robot = Robot::default();
        let dq = Vec2::new(0.7, -1.1);
        for (_, target) in default_path(24) {
            let q = target.q;
            let (j, drift) = robot.end_effector_jacobian(q, dq).unwrap();
            let e = |q: Vec2| robot.forward_kinematics(q).unwrap().0;
            let h = 1e-6;
            for col in 0..2 {
                let mut step = Vec2::zeros();
                step[col] = h;
                let numeric = (e(q + step) - e(q - step)) / (2.0 * h);
                assert!((numeric - j.column(col)).amax() < 1e-7, "column {col}: {numeric:?} vs {:?}", j.column(col));
            }
            // With θ̈ = 0, Ë is the drift: E(θ + θ̇ t) twice differentiated in t.
            let t = 1e-4;
            let numeric = (e(q + dq * t) - 2.0 * e(q) + e(q - dq * t)) / (t * t);
            assert!((numeric - drift).amax() < 1e-4 * (1.0 + drift.amax()), "{numeric:?} vs {drift:?}");
        }
    }

    #[test]
    fn a_payload_adds_inertia_and_its_weight_and_nothing_without_mass() {
        let robot = Robot::default();
        let (_, target) = default_path(8)[3];
        let (q, dq) = (target.q, Vec2::new(0.3, 0.2));
        let none = robot.payload_dynamics(q, dq, 0.0).unwrap();
        assert_eq!((none.m, none.c_dq, none.g), (Mat2::zeros(), Vec2::zeros(), Vec2::zeros()));
        let p = robot.payload_dynamics(q, dq, 2.0).unwrap();
        // M_p = m JᵀJ: symmetric, positive semi-definite; G_p is the weight through Jᵀ.
        assert!((p.m - p.m.transpose()).amax() < 1e-15 && p.m.determinant() >= -1e-12 && p.m[(0, 0)] > 0.0);
        let (j, _) = robot.end_effector_jacobian(q, dq).unwrap();
        let weight = 2.0 * robot.params().gravity * (j.transpose() * Vec2::new(0.0, 1.0));
        assert!((p.g - weight).amax() < 1e-12);
    }

    #[test]
    fn forward_of_inverse_kinematics_is_identity_on_the_path() {
        let robot = Robot::default();
        for (e, target) in default_path(360) {
            let (back, _) = robot.forward_kinematics(target.q).unwrap();
            assert!((back - e).norm() < 1e-14, "FK(IK({e:?})) = {back:?}");
        }
    }

    #[test]
    fn loop_closes_at_round_off() {
        let robot = Robot::default();
        let g = robot.params().geometry;
        for (_, target) in default_path(360) {
            let (_, phi) = robot.forward_kinematics(target.q).unwrap();
            let end = |i: usize| robot.base(i) + g.l1 * u(target.q[i]) + g.l2 * u(phi[i]);
            assert!((end(0) - end(1)).norm() < 1e-15, "|E1 - E2| = {:e}", (end(0) - end(1)).norm());
        }
    }

    #[test]
    fn inertia_is_symmetric_positive_definite_on_the_path() {
        let robot = Robot::default();
        for (_, target) in default_path(360) {
            let d = robot.dynamics(target.q, target.dq).unwrap();
            assert!((d.m - d.m.transpose()).amax() < 1e-15);
            let eig = d.m.symmetric_eigenvalues();
            assert!(eig.min() > 0.0, "eigenvalues {eig:?}");
            assert!(d.m.cholesky().is_some());
        }
    }

    #[test]
    fn joint_velocity_matches_finite_difference_of_the_inverse_kinematics() {
        let robot = Robot::default();
        let scenario = Scenario::shipped("case1").unwrap();
        let h = 1e-6;
        for n in 0..20 {
            let t = 0.05 * n as f64;
            let target = scenario.joint_target(&robot, t).unwrap();
            let ahead = scenario.joint_target(&robot, t + h).unwrap();
            let behind = scenario.joint_target(&robot, t - h).unwrap();
            let dq = (ahead.q - behind.q) / (2.0 * h);
            let ddq = (ahead.dq - behind.dq) / (2.0 * h);
            assert!((dq - target.dq).amax() < 1e-6, "dq {dq:?} vs {:?}", target.dq);
            assert!((ddq - target.ddq).amax() < 1e-4, "ddq {ddq:?} vs {:?}", target.ddq);
        }
    }

    #[test]
    fn stretched_chain_is_a_typed_error() {
        let robot = Robot::default();
        let g = robot.params().geometry;
        // Chain 1 fully stretched, towards a point that chain 2 still reaches.
        let e = robot.base(0) + (g.l1 + g.l2) * u(2.0);
        let err = robot.inverse_kinematics(e);
        assert!(matches!(err, Err(KinematicsError::ChainSingular { chain: 1, .. })), "{err:?}");
        // Beyond the reach: unreachable, not NaN.
        let far = robot.base(0) + Vec2::new(0.0, 1.1 * (g.l1 + g.l2));
        assert!(matches!(robot.inverse_kinematics(far), Err(KinematicsError::Unreachable { chain: 1, .. })));
    }

    #[test]
    fn aligned_distal_links_are_a_typed_error() {
        let robot = Robot::default();
        let g = robot.params().geometry;
        // Elbows exactly 2 l2 apart, symmetric about the y axis: the distal links align.
        let theta1 = ((g.l2 - g.l0) / g.l1).acos();
        let theta = Vec2::new(theta1, std::f64::consts::PI - theta1);
        let err = robot.forward_kinematics(theta).unwrap_err();
        assert!(matches!(err, KinematicsError::PassiveSingular { .. }), "{err}");
        assert!(robot.dynamics(theta, Vec2::zeros()).is_err());
        // Elbows farther apart than the distal links reach: the loop cannot close.
        let open = Vec2::new(0.0, std::f64::consts::PI);
        assert!(matches!(robot.forward_kinematics(open), Err(KinematicsError::LoopOpen { .. })));
    }

    #[test]
    fn non_finite_state_is_an_error_not_nan() {
        let robot = Robot::default();
        assert_eq!(robot.forward_kinematics(Vec2::new(f64::NAN, 1.0)), Err(KinematicsError::NotFinite));
        assert!(robot.dynamics(Vec2::new(3.6, 2.3), Vec2::new(f64::INFINITY, 0.0)).is_err());
    }

    #[test]
    fn invalid_robot_file_names_the_field() {
        let text = DEFAULT_ROBOT_TOML.replace("l1 = 0.12", "l1 = -0.12");
        let err = crate::config::from_toml_str::<RobotParams>(&text, "bad.toml").unwrap_err().to_string();
        assert!(err.contains("bad.toml") && err.contains("geometry.l1"), "{err}");
        let text = DEFAULT_ROBOT_TOML.replace("jr = 0.3", "jr = 0.3\nmass = 1.0");
        let err = crate::config::from_toml_str::<RobotParams>(&text, "bad.toml").unwrap_err().to_string();
        assert!(err.contains("mass"), "{err}");
        let text = DEFAULT_ROBOT_TOML.replace("m2 = 0.1\n", "");
        let err = crate::config::from_toml_str::<RobotParams>(&text, "bad.toml").unwrap_err().to_string();
        assert!(err.contains("m2"), "{err}");
    }
}
