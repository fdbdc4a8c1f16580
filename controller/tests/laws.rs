//! The laws against hand-worked values, and their invariants.

use controller::surface::{sat, sig};
use controller::{nftsmc, Anftsmc, Controller, Law, Preset};
use tightloop::{Dynamics, JointTarget, LawKind, Mat2, Robot, Scenario, Vec2};

/// A made-up model, so that the arithmetic below stays readable.
fn model() -> Dynamics {
    Dynamics {
        m: Mat2::new(2.0, 0.5, 0.5, 1.0),
        c_dq: Vec2::new(0.3, -0.1),
        g: Vec2::new(1.0, 2.0),
        dphi: Vec2::zeros(),
    }
}

fn target() -> JointTarget {
    JointTarget { q: Vec2::zeros(), dq: Vec2::zeros(), ddq: Vec2::new(0.5, -0.5) }
}

fn paper() -> Preset {
    Preset::load("paper", 1000).unwrap()
}

// e = (0.25, -1), ė = (1, 0), Table 1 surface: φ = 1.5, r = 9/7, α = 0.8, β = 1.
//   sig^1.5(0.25) = 0.125, sig^1.5(-1) = -1, sig^r(1) = 1, sig^r(0) = 0
//   s1 = 0.25 + 0.8 * 0.125 + 1 = 1.35;  s2 = -1 + 0.8 * -1 + 0 = -1.8;  |s| = 2.25
//   Ψ Ξ⁻¹_1 = (1 + 0.8 * 1.5 * 0.25^0.5) * 1^(5/7) / (9/7) = 1.6 * 7/9
//   Ψ Ξ⁻¹_2 = (1 + 0.8 * 1.5 * 1) * 0 / (9/7) = 0
//   sat(s) = s / (2.25 + 0.001)
const E: [f64; 2] = [0.25, -1.0];
const DE: [f64; 2] = [1.0, 0.0];

fn by_hand_common() -> (Vec2, Vec2, Vec2) {
    let s = Vec2::new(1.35, -1.8);
    let psi_xi_inv = Vec2::new(1.6 * 7.0 / 9.0, 0.0);
    let sat = s / 2.251;
    (s, psi_xi_inv, sat)
}

/// τ = -M v + C q̇ + G written out for the model above.
fn tau_of(v: Vec2) -> Vec2 {
    Vec2::new(-(2.0 * v[0] + 0.5 * v[1]) + 0.3 + 1.0, -(0.5 * v[0] + 1.0 * v[1]) - 0.1 + 2.0)
}

#[test]
fn nftsmc_matches_the_hand_computation() {
    let (s, psi_xi_inv, sat) = by_hand_common();
    // v = Ψ Ξ⁻¹ - q̈_a + (m0 + ξ) sat(s), m0 + ξ = 30 + 15
    let v = psi_xi_inv - Vec2::new(0.5, -0.5) + 45.0 * sat;
    let expected = tau_of(v);
    let (tau, telemetry) = nftsmc::torque(&paper().nftsmc, Vec2::from(E), Vec2::from(DE), &target(), &model());
    assert!((telemetry.s - s).amax() < 1e-12, "s = {:?}", telemetry.s);
    assert!((tau - expected).amax() < 1e-9, "tau = {tau:?}, by hand {expected:?}");
}

#[test]
fn anftsmc_matches_the_hand_computation() {
    let (s, psi_xi_inv, sat) = by_hand_common();
    // K̂p = 20 max(|e|, 3e-4)^(0.7 - 1): 20 * 0.25^-0.3 = 20 * 2^0.6, and 20 * 1
    let kp_hat = Vec2::new(20.0 * 2f64.powf(0.6), 20.0);
    // K̂d = 5 max(|ė|, 3e-3)^(1.1 - 1): 5 * 1, and 5 * 0.003^0.1
    let kd_hat = Vec2::new(5.0, 5.0 * 0.003f64.powf(0.1));
    // m̂0 = 0 at the first step: v = Ψ Ξ⁻¹ - q̈_a + K̂p s + K̂d sat(s)
    let v = psi_xi_inv - Vec2::new(0.5, -0.5) + kp_hat.component_mul(&s) + kd_hat.component_mul(&sat);
    let expected = tau_of(v);
    let mut law = Anftsmc::new(paper().anftsmc);
    let (tau, telemetry) = law.step(Vec2::from(E), Vec2::from(DE), &target(), &model(), 1e-3);
    assert!((telemetry.kp_hat - kp_hat).amax() < 1e-9);
    assert!((telemetry.kd_hat - kd_hat).amax() < 1e-9);
    assert_eq!(telemetry.adaptive_bound, Vec2::zeros());
    assert!((tau - expected).amax() < 1e-9, "tau = {tau:?}, by hand {expected:?}");
    // Eq. 17 by forward Euler: m̂0 += T c |s| |ė|^(r-1) = 1e-3 * 0.01 * 1.35 * 1, and 0 at ė = 0.
    let m0 = law.adaptive_bound();
    assert!((m0 - Vec2::new(1.35e-5, 0.0)).amax() < 1e-15, "m0 = {m0:?}");
}

#[test]
fn the_floors_said_to_bind_are_those_that_hold_the_gains_constant() {
    // Paper's δ1 = 3e-4, δ2 = 3e-3. Joint 1 is below both floors, joint 2 above both.
    let gains = paper().anftsmc;
    let (e, de) = (Vec2::new(1e-4, -0.02), Vec2::new(-1e-3, 0.4));
    let bind = gains.floors_bind(e, de);
    assert_eq!((bind.kp, bind.kd), ([true, false], [true, false]));
    let (_, t) = Anftsmc::new(gains).step(e, de, &target(), &model(), 1e-3);
    // Where a floor binds the gain is the floor's constant; moving e or ė under it changes nothing.
    assert_eq!(t.kp_hat[0], gains.kp * gains.delta1.powf(gains.lambda1 - 1.0));
    assert_eq!(t.kd_hat[0], gains.kd * gains.delta2.powf(gains.lambda2 - 1.0));
    let (_, moved) = Anftsmc::new(gains).step(e * 0.5, de * 0.5, &target(), &model(), 1e-3);
    assert_eq!((moved.kp_hat[0], moved.kd_hat[0]), (t.kp_hat[0], t.kd_hat[0]));
    assert_ne!((moved.kp_hat[1], moved.kd_hat[1]), (t.kp_hat[1], t.kd_hat[1]), "above its floor a gain follows e");
}

fn states() -> Vec<(Vec2, Vec2)> {
    let values = [0.0, 1e-12, -1e-6, 3e-4, -0.01, 0.5, -3.0, 1e3];
    let mut out = Vec::new();
    for &a in &values {
        for &b in &values {
            out.push((Vec2::new(a, -b), Vec2::new(b, a)));
        }
    }
    out
}

#[test]
fn no_law_gives_nan_or_infinity_at_zero_or_large_errors() {
    let preset = paper();
    for (e, de) in states() {
        let (tau, t) = nftsmc::torque(&preset.nftsmc, e, de, &target(), &model());
        assert!(tau.iter().chain(t.s.iter()).all(|x| x.is_finite()), "NFTSMC at e={e:?} de={de:?}: {tau:?}");
        let mut law = Anftsmc::new(preset.anftsmc);
        for _ in 0..3 {
            let (tau, t) = law.step(e, de, &target(), &model(), 1e-4);
            let all = tau.iter().chain(t.s.iter()).chain(t.kp_hat.iter()).chain(t.kd_hat.iter());
            assert!(all.copied().all(f64::is_finite), "ANFTSMC at e={e:?} de={de:?}: {tau:?}");
        }
        assert!(law.adaptive_bound().iter().all(|x| x.is_finite()));
    }
    // At e = ė = 0 the switching term vanishes and only the model feed-forward is left.
    let (tau, _) = nftsmc::torque(&preset.nftsmc, Vec2::zeros(), Vec2::zeros(), &target(), &model());
    assert!((tau - tau_of(-Vec2::new(0.5, -0.5))).amax() < 1e-12);
}

#[test]
fn adaptive_bound_never_decreases() {
    let mut law = Anftsmc::new(paper().anftsmc);
    let mut last = law.adaptive_bound();
    let mut grew = false;
    for (n, (e, de)) in states().into_iter().cycle().take(500).enumerate() {
        let sign = if n % 3 == 0 { -1.0 } else { 1.0 };
        law.step(sign * e, -sign * de, &target(), &model(), 1e-3);
        let now = law.adaptive_bound();
        assert!(now[0] >= last[0] && now[1] >= last[1], "m0 fell from {last:?} to {now:?}");
        grew |= now != last;
        last = now;
    }
    assert!(grew, "the bound adapts at all");
}

#[test]
fn adaptive_bound_option_caps_the_bound() {
    let mut gains = paper().anftsmc;
    gains.adaptive_bound_max = Some(0.5);
    let mut law = Anftsmc::new(gains);
    for _ in 0..1000 {
        law.step(Vec2::new(1.0, 1.0), Vec2::new(100.0, 100.0), &target(), &model(), 1e-3);
    }
    assert_eq!(law.adaptive_bound(), Vec2::repeat(0.5));
}

#[test]
fn the_torque_clamp_holds_and_is_reported() {
    let robot = Robot::default();
    let scenario = Scenario::shipped("case3").unwrap();
    let limit = robot.torque_limit();
    let (q0, _) = scenario.initial_state(&robot).unwrap();
    for law in LawKind::ALL {
        let mut c = Controller::new(robot.clone(), scenario.clone(), Law::from_preset(law, &paper()));
        // A large velocity error: the law asks for far more than the actuators give.
        let step = c.step(0, q0 + Vec2::new(0.05, -0.05), Vec2::new(400.0, -400.0)).unwrap();
        assert!(step.clamped, "{law}: {:?}", step.tau_unclamped);
        assert!(step.tau_unclamped.amax() > limit.amax());
        assert!(step.tau[0].abs() <= limit[0] && step.tau[1].abs() <= limit[1]);
        // On the reference the torque is the model's feed-forward, far from the limit.
        let on = c.target(1).unwrap();
        let step = c.step(1, on.q, on.dq).unwrap();
        assert!(!step.clamped && step.tau == step.tau_unclamped);
    }
}

#[test]
fn a_non_finite_state_is_refused() {
    let robot = Robot::default();
    let scenario = Scenario::shipped("case1").unwrap();
    let mut c = Controller::new(robot, scenario, Law::from_preset(LawKind::Anftsmc, &paper()));
    assert!(c.step(0, Vec2::new(f64::NAN, 0.0), Vec2::zeros()).is_err());
}

#[test]
fn backward_differences_approach_the_exact_derivatives() {
    let robot = Robot::default();
    let mut scenario = Scenario::shipped("case1").unwrap();
    scenario.rate_hz = 10_000;
    let exact = Controller::new(robot.clone(), scenario.clone(), Law::from_preset(LawKind::Nftsmc, &paper()));
    scenario.controller.reference_derivatives = tightloop::ReferenceDerivatives::BackwardDifference(1);
    let approx = Controller::new(robot, scenario, Law::from_preset(LawKind::Nftsmc, &paper()));
    let (a, b) = (exact.target(5000).unwrap(), approx.target(5000).unwrap());
    assert_eq!(a.q, b.q);
    // First-order differences: errors of order ω² r_joint T and ω³ r_joint T.
    assert!((a.dq - b.dq).amax() < 2e-3, "{:?} vs {:?}", a.dq, b.dq);
    assert!((a.ddq - b.ddq).amax() < 2e-1, "{:?} vs {:?}", a.ddq, b.ddq);
    assert!(a.dq != b.dq);
}

#[test]
fn sig_and_sat_basics() {
    assert_eq!(sig(0.0, 0.7), 0.0);
    assert_eq!(sig(-4.0, 0.5), -2.0);
    let s = sat(Vec2::new(3.0, 4.0), 0.0);
    assert!((s.norm() - 1.0).abs() < 1e-15);
    assert_eq!(sat(Vec2::zeros(), 1e-3), Vec2::zeros());
}

#[test]
fn surface_rules_are_enforced() {
    let text = include_str!("../presets/paper.toml");
    for (from, to, field) in [
        ("a = 9", "a = 8", "nftsmc.surface.a"),
        ("phi = 1.5", "phi = 1.2", "nftsmc.surface.phi"),
        ("kp = 20.0", "kp = -1.0", "anftsmc.kp"),
    ] {
        let err =
            tightloop::config::from_toml_str::<Preset>(&text.replacen(from, to, 1), "p.toml").unwrap_err().to_string();
        assert!(err.contains(field), "{from} -> {to}: {err}");
    }
    let err = Preset::load("nope", 1000).unwrap_err().to_string();
    assert!(err.contains("nope") && err.contains("paper"), "{err}");
}

#[test]
fn tuned_names_the_preset_nearest_to_the_rate() {
    assert_eq!(Preset::tuned_for(1000), "tuned-1khz");
    assert_eq!(Preset::tuned_for(3000), "tuned-1khz");
    assert_eq!(Preset::tuned_for(4000), "tuned-10khz");
    assert_eq!(Preset::tuned_for(10_000), "tuned-10khz");
    for rate in [1000, 10_000] {
        let p = Preset::load("tuned", rate).expect("shipped tuned preset");
        assert_eq!(p.name, Preset::tuned_for(rate));
        assert_eq!(p.provenance.as_ref().map(|v| v.rate_hz), Some(rate), "the record says where it was tuned");
    }
}

#[test]
fn the_fused_surface_terms_agree_with_the_textbook_forms_to_a_few_ulps() {
    // Two powers per joint instead of five: x^c as x * x^(c-1) or x / x^(c-1) adds one
    // rounding each (≈ 1.1e-16 relative); through α, β and the sums of s, a few of them.
    // 1e-13 relative is far below anything the loop can feel (a torque 1e-13 off) and far
    // above the rounding, so a wrong exponent or sign cannot pass.
    let surfaces =
        [paper().nftsmc.surface, paper().anftsmc.surface, Preset::load("tuned", 1000).unwrap().anftsmc.surface];
    let values = [0.0, 1e-12, -3e-7, 2.5e-4, -0.01, 0.3, -1.0, 7.0, -150.0];
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-13 * a.abs().max(b.abs()) || a.to_bits() == b.to_bits();
    for surface in &surfaces {
        let r = surface.r();
        for &e0 in &values {
            for &de0 in &values {
                let (e, de) = (Vec2::new(e0, -e0 * 0.5), Vec2::new(de0, de0 * 2.0));
                let t = surface.terms(e, de);
                let (s, p) = (surface.s(e, de), surface.psi_xi_inv(e, de));
                for i in 0..2 {
                    assert!(close(t.s[i], s[i]), "s at e {e0}, de {de0}: {} vs {}", t.s[i], s[i]);
                    assert!(close(t.psi_xi_inv[i], p[i]), "ΨΞ⁻¹ at e {e0}, de {de0}: {} vs {}", t.psi_xi_inv[i], p[i]);
                    let d = de[i].abs().powf(r - 1.0);
                    assert_eq!(t.de_pow_r1[i].to_bits(), d.to_bits());
                    assert!(t.s[i].is_finite() && t.psi_xi_inv[i].is_finite());
                }
            }
        }
    }
}

#[test]
fn a_prepared_reference_gives_the_same_bits_as_one_computed_in_the_step() {
    let robot = Robot::default();
    let scenario = Scenario::shipped("case3").unwrap();
    let preset = Preset::load("tuned", 1000).unwrap();
    let (q0, _) = scenario.initial_state(&robot).unwrap();
    for law in LawKind::ALL {
        let mut plain = Controller::new(robot.clone(), scenario.clone(), Law::from_preset(law, &preset));
        let mut ahead = plain.clone();
        for k in 0..50u64 {
            let (q, dq) = (q0 + Vec2::repeat(1e-4 * k as f64), Vec2::new(0.1, -0.2));
            // Prepared for k, for another k (ignored), and not at all.
            match k % 3 {
                0 => ahead.prepare(k),
                1 => ahead.prepare(k + 7),
                _ => {}
            }
            let (a, b) = (plain.step(k, q, dq).unwrap(), ahead.step(k, q, dq).unwrap());
            assert_eq!(a.tau.map(f64::to_bits), b.tau.map(f64::to_bits), "{law} k {k}");
            assert_eq!(a.target, b.target);
        }
    }
}
