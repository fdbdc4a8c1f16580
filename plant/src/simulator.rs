//! The true robot of robot-model.md: the nominal model plus the uncertainty F of eq. 2,
//! integrated with classical RK4 under a zero-order hold on the torque.

use tightloop::{KinematicsError, Robot, Uncertainty, Vec2};

#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum SimError {
    #[error("the robot reached a singular or unreachable configuration: {0}")]
    Kinematics(#[from] KinematicsError),
    #[error("the true inertia matrix is not invertible")]
    InertiaSingular,
}

/// The nominal robot with the uncertainty that the controller does not know.
#[derive(Debug, Clone, PartialEq)]
pub struct TrueRobot {
    pub robot: Robot,
    pub uncertainty: Uncertainty,
}

impl TrueRobot {
    /// q̈ from (M + ΔM) q̈ + (C + ΔC) q̇ + G + f(q̇) + d(t, q̇) = τ, ΔM = μ M, ΔC = ν C (eq. 27).
    pub fn acceleration(&self, t: f64, q: Vec2, dq: Vec2, tau: Vec2) -> Result<Vec2, SimError> {
        let u = &self.uncertainty;
        let model = self.robot.dynamics(q, dq)?;
        let rhs = tau - (1.0 + u.coriolis_scale) * model.c_dq - model.g - u.friction(dq) - u.disturbance.at(t, dq);
        let m_true = (1.0 + u.mass_scale) * model.m;
        let inverse = m_true.try_inverse().ok_or(SimError::InertiaSingular)?;
        Ok(inverse * rhs)
    }

    /// F = ΔM q̈ + ΔC q̇ + f + d at a state and its acceleration (eq. 2), the total
    /// uncertainty that the paper's Figs. 6, 10 and 14 show.
    pub fn total_uncertainty(&self, t: f64, q: Vec2, dq: Vec2, ddq: Vec2) -> Result<Vec2, SimError> {
        let u = &self.uncertainty;
        let model = self.robot.dynamics(q, dq)?;
        Ok(u.mass_scale * (model.m * ddq) + u.coriolis_scale * model.c_dq + u.friction(dq) + u.disturbance.at(t, dq))
    }
}

/// The simulated plant: the state at cycle k, advanced one control period at a time.
#[derive(Debug, Clone)]
pub struct Simulator {
    true_robot: TrueRobot,
    period: f64,
    substeps: u32,
    cycle: u64,
    q: Vec2,
    dq: Vec2,
}

impl Simulator {
    pub fn new(true_robot: TrueRobot, q0: Vec2, dq0: Vec2, period: f64, substeps: u32) -> Self {
        Self { true_robot, period, substeps: substeps.max(1), cycle: 0, q: q0, dq: dq0 }
    }

    pub fn cycle(&self) -> u64 {
        self.cycle
    }

    /// t_k = k T, computed from k so that no rounding accumulates.
    pub fn time(&self) -> f64 {
        self.cycle as f64 * self.period
    }

    pub fn state(&self) -> (Vec2, Vec2) {
        (self.q, self.dq)
    }

    pub fn true_robot(&self) -> &TrueRobot {
        &self.true_robot
    }

    /// Switches the disturbance case (the supervisor's injection).
    pub fn set_uncertainty(&mut self, uncertainty: Uncertainty) {
        self.true_robot.uncertainty = uncertainty;
    }

    /// F at the current state under torque τ.
    pub fn total_uncertainty(&self, tau: Vec2) -> Result<Vec2, SimError> {
        let t = self.time();
        let ddq = self.true_robot.acceleration(t, self.q, self.dq, tau)?;
        self.true_robot.total_uncertainty(t, self.q, self.dq, ddq)
    }

    /// Holds τ over [t_k, t_k+1] and integrates with `substeps` RK4 steps; then k += 1.
    /// On error the state is left as it was.
    pub fn advance(&mut self, tau: Vec2) -> Result<(), SimError> {
        let h = self.period / f64::from(self.substeps);
        let t0 = self.time();
        let (mut q, mut dq) = (self.q, self.dq);
        let f = |t: f64, q: Vec2, dq: Vec2| self.true_robot.acceleration(t, q, dq, tau);
        for j in 0..self.substeps {
            let t = t0 + f64::from(j) * h;
            let a1 = f(t, q, dq)?;
            let (q2, dq2) = (q + 0.5 * h * dq, dq + 0.5 * h * a1);
            let a2 = f(t + 0.5 * h, q2, dq2)?;
            let (q3, dq3) = (q + 0.5 * h * dq2, dq + 0.5 * h * a2);
            let a3 = f(t + 0.5 * h, q3, dq3)?;
            let (q4, dq4) = (q + h * dq3, dq + h * a3);
            let a4 = f(t + h, q4, dq4)?;
            q += h / 6.0 * (dq + 2.0 * dq2 + 2.0 * dq3 + dq4);
            dq += h / 6.0 * (a1 + 2.0 * a2 + 2.0 * a3 + a4);
        }
        self.q = q;
        self.dq = dq;
        self.cycle += 1;
        Ok(())
    }
}
