//! The simulated robot as a [`Driver`]: the true robot of robot-model.md under the session's
//! period, starting where the session says the reference starts.

use std::path::Path;

use tightloop::{Robot, Scenario, Vec2};
use tightloop_driver::{Driver, DriverError, JointState, Session, Simulation};

use crate::{Simulator, TrueRobot};

pub struct SimDriver {
    robot: Robot,
    scenario: Scenario,
    /// FNV-1a of the scenario file, when the plant was given one.
    scenario_hash: Option<u64>,
    sim: Option<Simulator>,
    case: u32,
    last_uncertainty: Option<Vec2>,
    /// The schedule's steps with their first cycle, in time order, and the next one due.
    steps: Vec<(u64, tightloop::scenario::ScheduleStep)>,
    next_step: usize,
}

impl SimDriver {
    /// A simulated plant of `robot`. With a scenario file, its true robot and its run (rate,
    /// cycles) are checked against the session; without one, the run is the session's and
    /// the true robot the default scenario's.
    pub fn new(robot: Robot, scenario_file: Option<&Path>) -> Result<Self, Box<dyn std::error::Error>> {
        let (scenario, scenario_hash) = match scenario_file {
            Some(path) => {
                let text = tightloop_contract::files::read_regular_text(path, 16 << 20)
                    .map_err(|e| format!("cannot read {}: {e}", path.display()))?;
                let scenario: Scenario = tightloop::config::from_toml_str(&text, &path.display().to_string())?;
                (scenario, Some(tightloop_contract::session::fnv1a(text.as_bytes())))
            }
            None => (Scenario::shipped("default")?, None),
        };
        let steps = scenario.step_cycles().map(|(k, s)| (k, *s)).collect();
        Ok(Self {
            robot,
            case: u32::from(scenario.case),
            scenario,
            scenario_hash,
            sim: None,
            last_uncertainty: None,
            steps,
            next_step: 0,
        })
    }

    fn sim(&mut self) -> Result<&mut Simulator, DriverError> {
        self.sim.as_mut().ok_or_else(|| DriverError::Fault("the simulator has no session yet".into()))
    }
}

impl Driver for SimDriver {
    fn configure(&mut self, session: &Session) -> Result<(), DriverError> {
        if let Some(hash) = self.scenario_hash {
            let (rate, cycles) = (self.scenario.rate_hz, self.scenario.cycles());
            if session.period_ns != self.scenario.period_ns() || session.cycles != cycles {
                return Err(DriverError::Refused(format!(
                    "the session is {} cycles at {:.0} Hz; this plant's scenario is {cycles} cycles at {rate} Hz",
                    session.cycles,
                    session.period_hz()
                )));
            }
            if session.scenario_hash != hash {
                return Err(DriverError::Refused(format!(
                    "the session's scenario (hash {:016x}) is not this plant's file (hash {hash:016x})",
                    session.scenario_hash
                )));
            }
        }
        let limit = self.robot.torque_limit();
        if (0..2).any(|i| session.torque_limit[i] > limit[i]) {
            return Err(DriverError::Refused(format!(
                "torque limit {:?} N m exceeds the robot's {:?}",
                session.torque_limit,
                [limit[0], limit[1]]
            )));
        }
        let uncertainty = u8::try_from(session.initial_case)
            .ok()
            .and_then(|c| self.scenario.uncertainty_for(c))
            .unwrap_or_else(|| self.scenario.uncertainty());
        let true_robot = TrueRobot { robot: self.robot.clone(), uncertainty };
        let period_s = session.period_ns as f64 / 1e9;
        self.sim = Some(Simulator::new(
            true_robot,
            Vec2::from(session.q0),
            Vec2::from(session.dq0),
            period_s,
            self.scenario.substeps,
        ));
        self.case = session.initial_case;
        self.next_step = 0;
        Ok(())
    }

    fn read(&mut self) -> Result<JointState, DriverError> {
        let (q, dq) = self.sim()?.state();
        Ok(JointState { q: q.into(), dq: dq.into() })
    }

    fn write(&mut self, tau: [f64; 2]) -> Result<(), DriverError> {
        let tau = Vec2::from(tau);
        let sim = self.sim.as_mut().ok_or_else(|| DriverError::Fault("the simulator has no session yet".into()))?;
        // The schedule's parameter steps at their cycle, after the runtime's case switch of
        // that cycle (as the lockstep study applies them).
        // The steps are in time order: a cursor walks them, so a cycle costs the same
        // whatever the schedule holds.
        let k = sim.cycle();
        while let Some(&(at, step)) = self.steps.get(self.next_step).filter(|(at, _)| *at <= k) {
            self.next_step += 1;
            if at == k && step.steps_parameters() {
                let mut u = sim.true_robot().uncertainty;
                step.apply_parameters(&mut u);
                sim.set_uncertainty(u);
            }
        }
        let uncertainty = sim.total_uncertainty(tau).ok();
        sim.advance(tau).map_err(|e| DriverError::Fault(e.to_string()))?;
        self.last_uncertainty = uncertainty;
        Ok(())
    }

    fn safe_stop(&mut self) {
        // Zero torque: the simulation simply stops being driven.
        self.last_uncertainty = None;
    }
}

impl Simulation for SimDriver {
    fn uncertainty(&self) -> Option<[f64; 2]> {
        self.last_uncertainty.map(Into::into)
    }

    fn set_case(&mut self, case: u32) -> bool {
        match u8::try_from(case).ok().and_then(|c| self.scenario.uncertainty_for(c)) {
            Some(mut u) => match self.sim.as_mut() {
                Some(sim) => {
                    // A switch that comes late (after skipped cycles, or from a remote command)
                    // keeps the parameter steps made since the schedule's last case step: only
                    // a scheduled case step resets them, as in the lockstep study.
                    let k = sim.cycle();
                    let last_case_k = self
                        .scenario
                        .step_cycles()
                        .filter(|(at, s)| s.case.is_some() && *at <= k)
                        .map(|(at, _)| at)
                        .max()
                        .unwrap_or(0);
                    for (_, step) in self
                        .scenario
                        .step_cycles()
                        .filter(|(at, s)| s.steps_parameters() && *at >= last_case_k && *at < k)
                    {
                        step.apply_parameters(&mut u);
                    }
                    sim.set_uncertainty(u);
                    self.case = case;
                    true
                }
                None => false,
            },
            None => false,
        }
    }

    fn case(&self) -> u32 {
        self.case
    }
}
