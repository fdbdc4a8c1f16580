//! Plant and controller in one process, in lockstep: the controller answers state k, the
//! plant applies that torque over [t_k, t_k+1]. The same library calls the processes make.

use controller::{Controller, Law, Preset};
use plant::{Simulator, TrueRobot};
use tightloop::{LawKind, Robot, Scenario, Vec2};
pub use tightloop_record::CycleRecord;

/// One run's trace, and why it stopped early if it did.
#[derive(Debug, Clone)]
pub struct RunRecord {
    pub law: LawKind,
    pub scenario: Scenario,
    pub cycles: Vec<CycleRecord>,
    /// Set when the run left the workspace, hit a singularity or exceeded the divergence
    /// limit; the run then stopped at that cycle.
    pub diverged: Option<String>,
}

/// A lockstep run keeps every cycle in memory: refuses `runs` runs of `cycles` cycles that
/// would take more than half of what this machine has available, before allocating any.
pub fn check_memory(cycles: u64, runs: u64) -> anyhow::Result<()> {
    let need = cycles.saturating_mul(std::mem::size_of::<CycleRecord>() as u64).saturating_mul(runs);
    let available = tightloop::process::memory_available_bytes().unwrap_or(u64::MAX);
    anyhow::ensure!(
        need <= available / 2,
        "--duration: {runs} run(s) of {cycles} cycles keep every cycle in memory, {} in all; this machine has {} available",
        tightloop::process::fmt_bytes(need),
        tightloop::process::fmt_bytes(available)
    );
    Ok(())
}

/// Why a cycle ends a run, if it does: its error beyond the scenario's divergence limit (or
/// not a number).
pub fn diverges(scenario: &Scenario, c: &CycleRecord) -> Option<String> {
    let worst = c.e().amax();
    (worst.is_nan() || worst > scenario.divergence_limit)
        .then(|| format!("cycle {}: |e| = {worst:.3} rad exceeds the limit {} rad", c.k, scenario.divergence_limit))
}

/// Runs a scenario with one law, in lockstep, to the end or to divergence. The controller's
/// nominal model is the robot description, as in the paper.
pub fn run(robot: &Robot, scenario: &Scenario, law: LawKind, preset: &Preset) -> anyhow::Result<RunRecord> {
    run_with_model(robot, robot, scenario, law, preset)
}

/// As [`run`], with a controller whose nominal model differs from the robot the plant
/// simulates (a robustness check: masses and inertias identified wrongly).
pub fn run_with_model(
    robot: &Robot,
    model: &Robot,
    scenario: &Scenario,
    law: LawKind,
    preset: &Preset,
) -> anyhow::Result<RunRecord> {
    let (q0, dq0) = scenario.initial_state(robot)?;
    let true_robot = TrueRobot { robot: robot.clone(), uncertainty: scenario.uncertainty() };
    let mut plant = Simulator::new(true_robot, q0, dq0, scenario.period_s(), scenario.substeps);
    let mut controller = Controller::new(model.clone(), scenario.clone(), Law::from_preset(law, preset));
    let total = scenario.cycles();
    // The study and the tuner run one such run on each core at once.
    let at_once = std::thread::available_parallelism().map_or(1, |n| n.get()) as u64;
    check_memory(total, at_once)?;
    let mut cycles = Vec::with_capacity(total as usize);
    let mut diverged = None;
    let steps: Vec<(u64, tightloop::scenario::ScheduleStep)> = scenario.step_cycles().map(|(k, s)| (k, *s)).collect();
    let mut next_step = 0;
    for k in 0..total {
        // The schedule's steps at the cycle the plant process applies them, in its order:
        // every case switch of the cycle first (the supervisor's injection, which the plant
        // runtime applies before its read), then every parameter step (the simulated plant's
        // own, in its write).
        // The steps are in time order: those due are the next ones (a cursor, so that a
        // cycle costs the same whatever the schedule holds).
        while steps.get(next_step).is_some_and(|(from_k, _)| *from_k < k) {
            next_step += 1;
        }
        let due_to = next_step + steps[next_step..].iter().take_while(|(from_k, _)| *from_k == k).count();
        let due: Vec<&tightloop::scenario::ScheduleStep> = steps[next_step..due_to].iter().map(|(_, s)| s).collect();
        next_step = due_to;
        if !due.is_empty() {
            let mut u = plant.true_robot().uncertainty;
            for c in due.iter().filter_map(|s| s.case) {
                u = scenario.uncertainty_for(c).unwrap_or(u);
            }
            for s in &due {
                s.apply_parameters(&mut u);
            }
            plant.set_uncertainty(u);
        }
        let (q, dq) = plant.state();
        let step = match controller.step(k, q, dq) {
            Ok(step) => step,
            Err(e) => {
                diverged = Some(format!("cycle {k}: {e}"));
                break;
            }
        };
        let uncertainty = plant.total_uncertainty(step.tau).unwrap_or(Vec2::repeat(f64::NAN));
        let record = CycleRecord {
            k,
            t: plant.time(),
            q,
            dq,
            q_a: step.target.q,
            dq_a: step.target.dq,
            tau: step.tau,
            s: step.telemetry.s,
            adaptive_bound: step.telemetry.adaptive_bound,
            kp_hat: step.telemetry.kp_hat,
            kd_hat: step.telemetry.kd_hat,
            uncertainty,
            clamped: step.clamped,
        };
        cycles.push(record);
        if let Some(why) = diverges(scenario, &record) {
            diverged = Some(why);
            break;
        }
        if let Err(e) = plant.advance(step.tau) {
            diverged = Some(format!("cycle {k}: {e}"));
            break;
        }
    }
    Ok(RunRecord { law, scenario: scenario.clone(), cycles, diverged })
}
