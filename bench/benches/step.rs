//! One controller step (reference, nominal model, law, clamp) and one plant period
//! (RK4 with the scenario's substeps), per call.

use std::hint::black_box;

use controller::{Controller, Law, Preset};
use criterion::{criterion_group, criterion_main, Criterion};
use plant::{Simulator, TrueRobot};
use tightloop::{LawKind, Robot, Scenario, Vec2};

fn controller_step(c: &mut Criterion) {
    let robot = Robot::default();
    let scenario = Scenario::shipped("case3").expect("shipped scenario");
    let preset = Preset::load("paper").expect("shipped preset");
    let (q0, _) = scenario.initial_state(&robot).expect("reachable");
    let mut group = c.benchmark_group("controller_step");
    for law in LawKind::ALL {
        let mut controller = Controller::new(robot.clone(), scenario.clone(), Law::from_preset(law, &preset));
        let mut k = 0u64;
        group.bench_function(law.name(), |b| {
            b.iter(|| {
                k = (k + 1) % 10_000;
                black_box(controller.step(
                    black_box(k),
                    black_box(q0 + Vec2::repeat(1e-4)),
                    black_box(Vec2::new(0.1, -0.2)),
                ))
            })
        });
    }
    group.finish();
}

fn plant_period(c: &mut Criterion) {
    let robot = Robot::default();
    let scenario = Scenario::shipped("case3").expect("shipped scenario");
    let (q0, dq0) = scenario.initial_state(&robot).expect("reachable");
    let true_robot = TrueRobot { robot, uncertainty: scenario.uncertainty() };
    let start = Simulator::new(true_robot, q0, dq0, scenario.period_s(), scenario.substeps);
    let mut group = c.benchmark_group("plant_period");
    group.bench_function(format!("rk4_x{}", scenario.substeps), |b| {
        let mut plant = start.clone();
        b.iter(|| {
            if plant.cycle() > 1_000 {
                plant = start.clone();
            }
            black_box(plant.advance(black_box(Vec2::new(0.5, -0.5))))
        })
    });
    group.finish();
}

criterion_group!(benches, controller_step, plant_period);
criterion_main!(benches);
