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
    /// q̈ from (M + ΔM) q̈ + (C + ΔC) q̇ + G + f(q̇) + d(t, q̇) = τ, ΔM = μ M, ΔC = ν C (eq. 27),
    /// plus the payload's own inertia, Coriolis and weight where one is carried.
    pub fn acceleration(&self, t: f64, q: Vec2, dq: Vec2, tau: Vec2) -> Result<Vec2, SimError> {
        let u = &self.uncertainty;
        let model = self.robot.dynamics(q, dq)?;
        let mut rhs = tau - (1.0 + u.coriolis_scale) * model.c_dq - model.g - u.friction(dq) - u.disturbance.at(t, dq);
        let mut m_true = (1.0 + u.mass_scale) * model.m;
        if u.payload_kg > 0.0 {
            let p = self.robot.payload_dynamics(q, dq, u.payload_kg)?;
            m_true += p.m;
            rhs -= p.c_dq + p.g;
        }
        let inverse = m_true.try_inverse().ok_or(SimError::InertiaSingular)?;
        Ok(inverse * rhs)
    }

    /// F = ΔM q̈ + ΔC q̇ + f + d at a state and its acceleration (eq. 2), the total
    /// uncertainty that the paper's Figs. 6, 10 and 14 show; a payload's inertia, Coriolis and
    /// weight are part of it (the controller's model does not have them).
    pub fn total_uncertainty(&self, t: f64, q: Vec2, dq: Vec2, ddq: Vec2) -> Result<Vec2, SimError> {
        let u = &self.uncertainty;
        let model = self.robot.dynamics(q, dq)?;
        let mut f =
            u.mass_scale * (model.m * ddq) + u.coriolis_scale * model.c_dq + u.friction(dq) + u.disturbance.at(t, dq);
        if u.payload_kg > 0.0 {
            let p = self.robot.payload_dynamics(q, dq, u.payload_kg)?;
            f += p.m * ddq + p.c_dq + p.g;
        }
        Ok(f)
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

    /// Changes the true robot (a case switch, or a step of its parameters).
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

#[cfg(test)]
mod tests {
    use super::*;
    use tightloop::scenario::{Disturbance, DisturbanceTerm, Wave};
    use tightloop::Scenario;

    fn no_uncertainty() -> Uncertainty {
        let term = DisturbanceTerm { wave: Wave::Sin, frequency: 0.0, bias: 0.0, velocity_gain: 0.0 };
        Uncertainty {
            mass_scale: 0.0,
            coriolis_scale: 0.0,
            coulomb: [0.0; 2],
            viscous: [0.0; 2],
            disturbance: Disturbance { amplitude: 0.0, joints: [term; 2] },
            payload_kg: 0.0,
        }
    }

    /// Integrates 1 s without input from the start of case 1 with some velocity, on a true
    /// robot with `uncertainty`; returns (worst relative drift of the nominal energy, largest
    /// joint excursion).
    fn energy_drift(uncertainty: Uncertainty) -> (f64, f64) {
        let robot = Robot::default();
        let scenario = Scenario::shipped("case1").unwrap();
        let (q0, _) = scenario.initial_state(&robot).unwrap();
        let dq0 = Vec2::new(0.8, -0.6);
        let mut sim = Simulator::new(TrueRobot { robot: robot.clone(), uncertainty }, q0, dq0, 1e-3, 10);
        let e0 = robot.energy(q0, dq0).unwrap();
        let (mut worst, mut moved) = (0.0f64, 0.0f64);
        for _ in 0..1000 {
            sim.advance(Vec2::zeros()).unwrap();
            let (q, dq) = sim.state();
            moved = moved.max((q - q0).amax());
            worst = worst.max(((robot.energy(q, dq).unwrap() - e0) / e0).abs());
        }
        (worst, moved)
    }

    /// With τ = 0 and F = 0 the energy is conserved: this checks M, C q̇ and G against each
    /// other, since a wrong Coriolis term or gravity would pump energy in or out.
    #[test]
    fn energy_is_conserved_without_input_and_friction() {
        let (worst, moved) = energy_drift(no_uncertainty());
        assert!(moved > 0.1, "the robot must actually move in the test ({moved} rad)");
        assert!(worst < 1e-6, "relative energy drift {worst:e}");
    }

    #[test]
    fn energy_with_a_payload_is_conserved_without_input_and_friction() {
        // The robot's energy plus the payload's, ½ m |Ė|² + m g E_y: this checks the
        // payload's inertia, Coriolis and weight against each other.
        let mut uncertainty = no_uncertainty();
        uncertainty.payload_kg = 2.0;
        let robot = Robot::default();
        let scenario = Scenario::shipped("case1").unwrap();
        let (q0, _) = scenario.initial_state(&robot).unwrap();
        let dq0 = Vec2::new(0.8, -0.6);
        let energy = |q: Vec2, dq: Vec2| {
            let (j, _) = robot.end_effector_jacobian(q, dq).unwrap();
            let (e, _) = robot.forward_kinematics(q).unwrap();
            robot.energy(q, dq).unwrap() + 0.5 * 2.0 * (j * dq).norm_squared() + 2.0 * robot.params().gravity * e.y
        };
        let mut sim = Simulator::new(TrueRobot { robot: robot.clone(), uncertainty }, q0, dq0, 1e-3, 10);
        let e0 = energy(q0, dq0);
        let (mut worst, mut moved) = (0.0f64, 0.0f64);
        for _ in 0..1000 {
            sim.advance(Vec2::zeros()).unwrap();
            let (q, dq) = sim.state();
            moved = moved.max((q - q0).amax());
            worst = worst.max(((energy(q, dq) - e0) / e0).abs());
        }
        assert!(moved > 0.1, "the robot must move ({moved} rad)");
        assert!(worst < 1e-6, "relative energy drift {worst:e}");
        // Without the payload's share the same motion does not conserve the robot's own.
        assert!((robot.energy(sim.state().0, sim.state().1).unwrap() - robot.energy(q0, dq0).unwrap()).abs() > 1e-4);
    }

    #[test]
    fn a_wrong_coriolis_term_would_break_energy_conservation() {
        // The same check with ΔC = C, i.e. twice the Coriolis torques, must fail: the test
        // above can tell a wrong C q̇.
        let mut uncertainty = no_uncertainty();
        uncertainty.coriolis_scale = 1.0;
        let (worst, _) = energy_drift(uncertainty);
        assert!(worst > 1e-4, "drift {worst:e}");
    }

    #[test]
    fn same_inputs_give_bit_identical_states() {
        let robot = Robot::default();
        let scenario = Scenario::shipped("case3").unwrap();
        let (q0, dq0) = scenario.initial_state(&robot).unwrap();
        let make = || {
            Simulator::new(TrueRobot { robot: robot.clone(), uncertainty: scenario.uncertainty() }, q0, dq0, 1e-3, 10)
        };
        let (mut a, mut b) = (make(), make());
        for k in 0..500 {
            let tau = Vec2::new((k as f64 * 0.01).sin(), 0.3);
            a.advance(tau).unwrap();
            b.advance(tau).unwrap();
        }
        assert_eq!(a.state(), b.state());
        assert_eq!(a.time(), 0.5);
    }

    #[test]
    fn zero_order_hold_integrates_a_constant_torque() {
        // More substeps converge to the same state: the torque is held, not interpolated.
        let robot = Robot::default();
        let scenario = Scenario::shipped("case1").unwrap();
        let (q0, dq0) = scenario.initial_state(&robot).unwrap();
        let run = |substeps| {
            let mut sim = Simulator::new(
                TrueRobot { robot: robot.clone(), uncertainty: scenario.uncertainty() },
                q0,
                dq0,
                1e-3,
                substeps,
            );
            for _ in 0..100 {
                sim.advance(Vec2::new(1.0, -1.0)).unwrap();
            }
            sim.state().0
        };
        let (coarse, fine) = (run(10), run(40));
        // Coulomb friction switches as q̇ crosses zero, which caps RK4's order: 1e-5 rad.
        assert!((coarse - fine).amax() < 1e-5, "{coarse:?} vs {fine:?}");
        assert!((fine - q0).amax() > 1e-3, "the torque moved the robot");
    }

    #[test]
    fn a_failed_step_leaves_the_state_unchanged() {
        let robot = Robot::default();
        let scenario = Scenario::shipped("case1").unwrap();
        let (q0, dq0) = scenario.initial_state(&robot).unwrap();
        let mut sim = Simulator::new(TrueRobot { robot, uncertainty: scenario.uncertainty() }, q0, dq0, 1e-3, 10);
        // A torque that throws the cranks apart within one period.
        let result = sim.advance(Vec2::new(1e9, -1e9));
        assert!(result.is_err());
        assert_eq!(sim.state(), (q0, dq0));
        assert_eq!(sim.cycle(), 0);
    }
}
