//! A control law of the user's own: computed torque on the nominal model with PD feedback,
//!
//!   τ = M(q) (q̈_d − Kp e − Kd ė) + C(q, q̇) q̇ + G(q),   e = q − q_d,
//!
//! with Kp = ω², Kd = 2 ζ ω (each joint's error a second-order system of natural frequency ω
//! and damping ζ where the model is exact). The controller runtime does the rest: the
//! session, the wait, the clamp, the faults, the roles and drills.
//!
//! `tightloop run --controller-cmd './target/release/pd-law --omega 40'`

use std::process::ExitCode;

use clap::Parser;
use controller::law::{ControlLaw, LawInput, LawOutput, LawSetup};

#[derive(Parser)]
#[command(name = "pd-law", about = "Computed torque with PD feedback, as a tightloop controller")]
struct Args {
    /// Natural frequency ω of the error dynamics, rad/s.
    #[arg(long, default_value_t = 40.0)]
    omega: f64,
    /// Damping ratio ζ.
    #[arg(long, default_value_t = 1.0)]
    zeta: f64,
    /// The runtime's arguments, which the supervisor appends.
    #[command(flatten)]
    controller: controller::ControllerArgs,
}

struct ComputedTorquePd {
    kp: f64,
    kd: f64,
    omega: f64,
}

impl ControlLaw for ComputedTorquePd {
    fn name(&self) -> &str {
        "pd-computed-torque"
    }

    fn configure(&mut self, setup: &LawSetup) -> Result<(), String> {
        if !(self.kp.is_finite() && self.kd.is_finite() && self.kp > 0.0 && self.kd >= 0.0) {
            return Err(format!("gains Kp = {}, Kd = {}: Kp must be positive and Kd not negative", self.kp, self.kd));
        }
        // A discrete PD is close to the continuous one only well below the rate: ω T < 0.2.
        if self.omega * setup.period_s >= 0.2 {
            return Err(format!(
                "ω = {} rad/s at {} Hz: ω T = {:.3}, which should stay below 0.2; lower --omega or raise the rate",
                self.omega,
                setup.rate_hz,
                self.omega * setup.period_s
            ));
        }
        Ok(())
    }

    fn torque(&mut self, x: &LawInput) -> Result<LawOutput, String> {
        let e = x.q - x.target.q;
        let de = x.dq - x.target.dq;
        let v = x.target.ddq - self.kp * e - self.kd * de;
        Ok(LawOutput::torque(x.model.m * v + x.model.c_dq + x.model.g))
    }
}

/// Counts allocations, so that the report can say the steady loop made none.
#[global_allocator]
static ALLOCATOR: controller::CountingAllocator = controller::CountingAllocator;

fn main() -> ExitCode {
    let args = Args::parse();
    let law = ComputedTorquePd { kp: args.omega * args.omega, kd: 2.0 * args.zeta * args.omega, omega: args.omega };
    ExitCode::from(controller::run(law, &args.controller))
}
