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

/// The column `name` of [`TRACE_HEADER`].
fn col(name: &str) -> usize {
    TRACE_HEADER.split(',').position(|c| c == name).expect("a trace column")
}

/// Reads a run's trace.csv line by line (a run of hours is never in memory), handing each
/// line's k and every column as a number (k's too, as read) to `on_row` until it returns
/// false. A file of another version, or one cut short, is refused with one error.
pub fn read_rows(path: &Path, mut on_row: impl FnMut(u64, &[f64]) -> bool) -> anyhow::Result<()> {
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
    let ck = col("k");
    let mut row = vec![0.0; fields];
    let mut line_no = 1;
    while read(&mut line)? {
        line_no += 1;
        let v: Vec<&str> = line.trim_end().split(',').collect();
        if v.len() != fields {
            bail!("{}: line {line_no} has {} fields, expected {fields} (truncated?)", path.display(), v.len());
        }
        for (x, text) in row.iter_mut().zip(&v) {
            *x = text
                .parse::<f64>()
                .with_context(|| format!("{}: line {line_no}: `{text}` is not a number", path.display()))?;
        }
        let k = v[ck].parse().with_context(|| format!("{}: line {line_no}: bad k `{}`", path.display(), v[ck]))?;
        if !on_row(k, &row) {
            break;
        }
    }
    Ok(())
}

/// [`read_rows`], each line as what the controller saw and answered.
pub fn read_trace(path: &Path, mut on_cycle: impl FnMut(Recorded) -> bool) -> anyhow::Result<()> {
    let (cq, cdq, ctau, cans) = (col("q1"), col("dq1"), col("tau1"), col("answered"));
    read_rows(path, |k, v| {
        on_cycle(Recorded {
            k,
            q: [v[cq], v[cq + 1]],
            dq: [v[cdq], v[cdq + 1]],
            tau: [v[ctau], v[ctau + 1]],
            answered: v[cans] == 1.0,
        })
    })
}

/// The cycles of a trace, as the study keeps them, up to the first the controller did not
/// answer (its row has no torque and no reference: NaN), whose k is then given.
pub struct TraceCycles {
    pub cycles: Vec<crate::CycleRecord>,
    pub first_unanswered: Option<u64>,
}

/// Reads a trace's cycles. The trace has ė, not q̇_a: q̇_a is read as q̇ - ė, within an ulp
/// of q̇ of what the run had, so that indices of ė may differ from the run's in their last bits
/// (those of e, τ and the clamp are the run's exactly).
pub fn read_cycles(path: &Path) -> anyhow::Result<TraceCycles> {
    let [t, q, dq, qa, de, tau, s, m0, kp, kd, f, clamped, answered] =
        ["t", "q1", "dq1", "qa1", "de1", "tau1", "s1", "m0hat1", "kphat1", "kdhat1", "F1", "clamped", "answered"]
            .map(col);
    let pair = |v: &[f64], at: usize| tightloop::Vec2::new(v[at], v[at + 1]);
    let mut out = TraceCycles { cycles: Vec::new(), first_unanswered: None };
    read_rows(path, |row_k, v| {
        if v[answered] != 1.0 {
            out.first_unanswered = Some(row_k);
            return false;
        }
        let dq_now = pair(v, dq);
        out.cycles.push(crate::CycleRecord {
            k: row_k,
            t: v[t],
            q: pair(v, q),
            dq: dq_now,
            q_a: pair(v, qa),
            dq_a: dq_now - pair(v, de),
            tau: pair(v, tau),
            s: pair(v, s),
            adaptive_bound: pair(v, m0),
            kp_hat: pair(v, kp),
            kd_hat: pair(v, kd),
            uncertainty: pair(v, f),
            clamped: v[clamped] == 1.0,
        });
        true
    })?;
    Ok(out)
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
