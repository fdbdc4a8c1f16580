//! `tightloop replay DIR`: the controller is deterministic, so a recorded run's states fed
//! through it offline must give the recorded torques bit for bit (as copper-rs replays its
//! logs). The first cycle where they differ, if any, is where to look.

use std::io::{BufRead, BufReader};
use std::path::Path;

use anyhow::{bail, Context};
use controller::{Controller, Law, Preset};
use tightloop::{Scenario, Vec2};

use crate::trace::TRACE_HEADER;

/// One recorded cycle: what the controller saw and what it answered.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Recorded {
    pub k: u64,
    pub q: [f64; 2],
    pub dq: [f64; 2],
    pub tau: [f64; 2],
    /// False for a state the controller integrated but did not answer (it passed over it).
    pub answered: bool,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Replay {
    /// Cycles replayed (up to and including the first that differs).
    pub cycles: usize,
    /// (k, recorded τ, replayed τ) of the first cycle that differs.
    pub first_difference: Option<(u64, [f64; 2], [f64; 2])>,
}

/// Reads a run's trace.csv line by line (a run of hours is never in memory), handing each
/// cycle to `on_cycle` until it returns false. A file of another version, or one cut short, is
/// refused with one error.
pub fn read_trace(path: &Path, mut on_cycle: impl FnMut(Recorded) -> bool) -> anyhow::Result<()> {
    let file =
        tightloop::contract::files::open_regular(path).with_context(|| format!("cannot read {}", path.display()))?;
    let mut reader = BufReader::new(file);
    let mut line = String::new();
    let mut read = |line: &mut String| -> anyhow::Result<bool> {
        line.clear();
        // A line of the trace is a few hundred bytes: one without an end within 64 KiB is
        // not the trace's, and is not read into memory whole.
        let n = std::io::Read::take(&mut reader, 1 << 16)
            .read_line(line)
            .with_context(|| format!("cannot read {}", path.display()))?;
        if n > 0 && !line.ends_with('\n') {
            bail!("{}: truncated (the last line has no end)", path.display());
        }
        Ok(n > 0)
    };
    if !read(&mut line)? {
        bail!("{}: empty", path.display());
    }
    if line.trim_end() != TRACE_HEADER {
        bail!("{}: not a trace of this version (its header differs from this tightloop's)", path.display());
    }
    let fields = TRACE_HEADER.split(',').count();
    let col = |name: &str| TRACE_HEADER.split(',').position(|c| c == name).expect("a trace column");
    let (ck, cq, cdq, ctau, cans) = (col("k"), col("q1"), col("dq1"), col("tau1"), col("answered"));
    let mut line_no = 1;
    while read(&mut line)? {
        line_no += 1;
        let v: Vec<&str> = line.trim_end().split(',').collect();
        if v.len() != fields {
            bail!("{}: line {line_no} has {} fields, expected {fields} (truncated?)", path.display(), v.len());
        }
        let num = |i: usize| -> anyhow::Result<f64> {
            v[i].parse::<f64>()
                .with_context(|| format!("{}: line {line_no}: `{}` is not a number", path.display(), v[i]))
        };
        let cycle = Recorded {
            k: v[ck].parse().with_context(|| format!("{}: line {line_no}: bad k `{}`", path.display(), v[ck]))?,
            q: [num(cq)?, num(cq + 1)?],
            dq: [num(cdq)?, num(cdq + 1)?],
            tau: [num(ctau)?, num(ctau + 1)?],
            answered: v[cans] == "1",
        };
        if !on_cycle(cycle) {
            break;
        }
    }
    Ok(())
}

/// Feeds every recorded state through a fresh controller of the run's scenario.
pub fn replay(dir: &Path) -> anyhow::Result<Replay> {
    if !dir.is_dir() {
        bail!("{}: no such run folder", dir.display());
    }
    let scenario: Scenario = tightloop::config::from_toml_file(&dir.join("scenario.toml"))?;
    let report: serde_json::Value = tightloop::contract::files::read_regular_text(&dir.join("report.json"), 64 << 20)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or_default();
    // A law of the user's own is not ours to rebuild: it is replayed by its command
    // (tightloop-conformance's `replay_command`); the scenario's law would differ at cycle 0.
    if let Some(cmd) = report["controller_cmd"].as_str() {
        bail!(
            "{}: the run's law was the user's own (`{}`): give its command with `tightloop replay --controller-cmd CMD` (a recording's own command is never run by itself)",
            dir.display(),
            tightloop::contract::text::printable(cmd)
        );
    }
    let robot_file = report["robot_file"].as_str().map(std::path::PathBuf::from);
    let robot = tightloop::process::load_robot(robot_file.as_deref())?;
    let preset = Preset::load(&scenario.controller.preset, scenario.rate_hz)?;
    let mut controller = Controller::new(robot, scenario.clone(), Law::from_preset(scenario.controller.law, &preset));
    compare(&dir.join("trace.csv"), |r| {
        Some(match controller.step(r.k, Vec2::from(r.q), Vec2::from(r.dq)) {
            Ok(step) => [step.tau[0], step.tau[1]],
            // The process answers a state it cannot compute with zero torque, flagged FAULT.
            Err(_) => [0.0, 0.0],
        })
    })
}

/// Feeds every state of `trace` to `step`, in order, answered or passed over (the
/// controller integrated both), and compares the torques of the answered ones bit for bit
/// with the recorded ones, up to the first that differs. `step` returns None to stop there.
pub fn compare(trace: &Path, mut step: impl FnMut(&Recorded) -> Option<[f64; 2]>) -> anyhow::Result<Replay> {
    let (mut cycles, mut first_difference) = (0, None);
    read_trace(trace, |r| {
        let Some(tau) = step(&r) else { return false };
        if !r.answered {
            return true;
        }
        cycles += 1;
        if tau.map(f64::to_bits) != r.tau.map(f64::to_bits) {
            first_difference = Some((r.k, r.tau, tau));
        }
        first_difference.is_none()
    })?;
    Ok(Replay { cycles, first_difference })
}
