//! The session a supervisor offers a plant: what a scenario and a robot make of it.

use crate::contract::session::{ScheduledCase, Session, CONTRACT_VERSION, MAX_SCHEDULE};
use crate::{Robot, Scenario};

/// What the run is, for the plant.
pub fn session_of(scenario: &Scenario, robot: &Robot, scenario_hash: u64) -> Result<Session, String> {
    let (q0, dq0) = scenario.initial_state(robot).map_err(|e| format!("the initial state: {e}"))?;
    let mut schedule = [ScheduledCase::default(); MAX_SCHEDULE];
    // Switches after the end of the run (a scenario shortened with --duration) never apply.
    let switches: Vec<_> = scenario.switch_cycles().filter(|&(k, _)| k <= scenario.cycles()).collect();
    if switches.len() > MAX_SCHEDULE {
        return Err(format!("schedule: {} case switches, the session carries at most {MAX_SCHEDULE}", switches.len()));
    }
    for (slot, (from_k, case)) in schedule.iter_mut().zip(&switches) {
        *slot = ScheduledCase { from_k: *from_k, case: u32::from(*case), reserved: 0 };
    }
    let limit = robot.torque_limit();
    Ok(Session {
        session_id: crate::contract::monotonic_ns() ^ u64::from(std::process::id()) << 32,
        contract_version: CONTRACT_VERSION,
        initial_case: u32::from(scenario.case),
        period_ns: scenario.period_ns(),
        cycles: scenario.cycles(),
        trip_after_misses: scenario.deadline.trip_after_misses,
        schedule_len: switches.len() as u32,
        scenario_hash,
        torque_limit: [limit[0], limit[1]],
        q0: q0.into(),
        dq0: dq0.into(),
        q0_tolerance: scenario.initial.tolerance,
        schedule,
        takeover_after_misses: scenario.standby.map_or(0, |s| s.takeover_after_misses),
        reserved: 0,
    })
}
