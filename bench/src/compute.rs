//! The compute budget: one controller step (reference, nominal model, law, clamp) and one
//! plant period (RK4 with the scenario's substeps), timed by criterion. The same functions
//! back `cargo bench -p bench --bench step` and the `compute` part of the bench binary.

use std::hint::black_box;
use std::path::Path;
use std::time::Duration;

use anyhow::Context;
use controller::{Controller, Law, Preset};
use criterion::Criterion;
use plant::{Simulator, TrueRobot};
use serde::Serialize;
use tightloop::{LawKind, Robot, Scenario, Vec2};

use crate::timing::RATES_HZ;

pub fn controller_step(c: &mut Criterion) {
    let robot = Robot::default();
    let scenario = Scenario::shipped("case3").expect("shipped scenario");
    let preset = Preset::load("tuned", scenario.rate_hz).expect("shipped preset");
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

    // What the process has on its critical path: the reference was prepared after the last
    // torque went out (criterion's batched setup prepares copies outside the timing; the
    // step runs on them in place).
    let mut group = c.benchmark_group("controller_critical_path");
    for law in LawKind::ALL {
        let controller = Controller::new(robot.clone(), scenario.clone(), Law::from_preset(law, &preset));
        let mut k = 0u64;
        group.bench_function(law.name(), |b| {
            b.iter_batched_ref(
                || {
                    k = (k + 1) % 10_000;
                    let mut c = controller.clone();
                    c.prepare(k);
                    (c, k)
                },
                |(c, k)| c.step(black_box(*k), black_box(q0 + Vec2::repeat(1e-4)), black_box(Vec2::new(0.1, -0.2))),
                criterion::BatchSize::SmallInput,
            )
        });
    }
    group.finish();

    // The parts: the reference (inverse kinematics of the circle, eq. 29's path), the
    // nominal model at the measured state, and the surface's terms, fused against textbook.
    let mut group = c.benchmark_group("controller_parts");
    let controller = Controller::new(robot.clone(), scenario.clone(), Law::from_preset(LawKind::Anftsmc, &preset));
    let mut k = 0u64;
    group.bench_function("reference", |b| {
        b.iter(|| {
            k = (k + 1) % 10_000;
            black_box(controller.target(black_box(k)))
        })
    });
    group.bench_function("model", |b| {
        b.iter(|| black_box(robot.dynamics(black_box(q0 + Vec2::repeat(1e-4)), black_box(Vec2::new(0.1, -0.2)))))
    });
    let surface = preset.anftsmc.surface;
    let (e, de) = (Vec2::new(1e-4, -2e-4), Vec2::new(0.1, -0.2));
    group.bench_function("surface_terms_fused", |b| b.iter(|| black_box(surface.terms(black_box(e), black_box(de)))));
    group.bench_function("surface_terms_textbook", |b| {
        b.iter(|| {
            let (e, de) = (black_box(e), black_box(de));
            let r = surface.r();
            black_box((surface.s(e, de), surface.psi_xi_inv(e, de), de.map(|x| x.abs().powf(r - 1.0))))
        })
    });
    group.finish();
}

pub fn plant_period(c: &mut Criterion) {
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

#[derive(Debug, Clone, Serialize)]
pub struct ComputeRow {
    /// criterion's id, e.g. controller_step/anftsmc.
    pub what: String,
    pub median_ns: f64,
    /// median_ns over the period, at each rate of the loop table.
    pub fraction_of_period: Vec<(u32, f64)>,
}

/// Runs both benchmarks with criterion into `out`/criterion and reads back its medians.
pub fn measure(out: &Path, seconds: f64) -> anyhow::Result<Vec<ComputeRow>> {
    let dir = out.join("criterion");
    let mut c = Criterion::default()
        .output_directory(&dir)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs_f64(seconds))
        .without_plots();
    controller_step(&mut c);
    plant_period(&mut c);
    let scenario = Scenario::shipped("case3")?;
    let ids = [
        "controller_step/nftsmc",
        "controller_step/anftsmc",
        "controller_critical_path/nftsmc",
        "controller_critical_path/anftsmc",
        "controller_parts/reference",
        "controller_parts/model",
        "controller_parts/surface_terms_fused",
        "controller_parts/surface_terms_textbook",
    ]
    .map(str::to_owned)
    .into_iter()
    .chain([format!("plant_period/rk4_x{}", scenario.substeps)]);
    ids.map(|what| {
        let path = dir.join(&what).join("new").join("estimates.json");
        let text = std::fs::read_to_string(&path).with_context(|| format!("reading criterion's {}", path.display()))?;
        let v: serde_json::Value = serde_json::from_str(&text)?;
        let median_ns = v["median"]["point_estimate"].as_f64().context("criterion estimates without a median")?;
        let fraction_of_period = RATES_HZ.iter().map(|&r| (r, median_ns * f64::from(r) / 1e9)).collect();
        Ok(ComputeRow { what, median_ns, fraction_of_period })
    })
    .collect()
}
