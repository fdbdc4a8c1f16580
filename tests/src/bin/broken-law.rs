//! A law broken on purpose, for the tests of the controller runtime: the scenario's own
//! (ANFTSMC or NFTSMC with its preset) that refuses the run, or at one cycle returns an
//! error, panics, returns NaN, sleeps, or exits the process; or that is too slow for the rate,
//! or not deterministic.

use clap::Parser;
use controller::law::{ControlLaw, LawInput, LawOutput, LawSetup};
use controller::{Law, Preset};

#[derive(Parser)]
struct Args {
    /// Refuse the run in these words.
    #[arg(long)]
    refuse: Option<String>,
    /// At this cycle, return an error.
    #[arg(long)]
    error_at: Option<u64>,
    /// At this cycle, panic.
    #[arg(long)]
    panic_at: Option<u64>,
    /// At this cycle, return NaN.
    #[arg(long)]
    nan_at: Option<u64>,
    /// At this cycle, sleep 5 ms.
    #[arg(long)]
    sleep_at: Option<u64>,
    /// At this cycle, exit the process (code 7).
    #[arg(long)]
    exit_at: Option<u64>,
    /// Every cycle, spin this many µs before the law (a law too slow for the rate).
    #[arg(long)]
    slow_us: Option<u64>,
    /// Add a part in 10^12 of the clock's nanoseconds to the torque: the same states no
    /// longer give the same torques.
    #[arg(long)]
    noise: bool,
    #[command(flatten)]
    controller: controller::ControllerArgs,
}

struct Broken {
    law: Law,
    args: Args,
}

impl ControlLaw for Broken {
    fn name(&self) -> &str {
        "broken-on-purpose"
    }

    fn configure(&mut self, _: &LawSetup) -> Result<(), String> {
        self.args.refuse.clone().map_or(Ok(()), Err)
    }

    fn torque(&mut self, x: &LawInput) -> Result<LawOutput, String> {
        let at = |k: Option<u64>| k == Some(x.k);
        if at(self.args.error_at) {
            return Err(format!("no torque at cycle {} on purpose", x.k));
        }
        if at(self.args.panic_at) {
            panic!("a panic at cycle {} on purpose", x.k);
        }
        if at(self.args.exit_at) {
            std::process::exit(7);
        }
        if at(self.args.sleep_at) {
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        if let Some(us) = self.args.slow_us {
            let until = std::time::Instant::now() + std::time::Duration::from_micros(us);
            while std::time::Instant::now() < until {
                std::hint::spin_loop();
            }
        }
        let mut out = self.law.torque(x)?;
        if at(self.args.nan_at) {
            out.tau[0] = f64::NAN;
        }
        if self.args.noise {
            let ns = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.subsec_nanos());
            out.tau[0] += f64::from(ns % 1000 + 1) * 1e-12;
        }
        Ok(out)
    }
}

fn main() -> std::process::ExitCode {
    let args = Args::parse();
    let controller_args = args.controller.clone();
    let code = controller::process::run_with(&controller_args, move |scenario| {
        let preset = Preset::load(&scenario.controller.preset, scenario.rate_hz)?;
        Ok(Broken { law: Law::from_preset(scenario.controller.law, &preset), args })
    });
    code.into()
}
