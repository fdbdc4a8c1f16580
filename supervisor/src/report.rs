//! The run's report: report.json for machines, the text summary for people, the .hgrm
//! percentile files, the trace, the per-cycle outcomes, and the figures (jitter histogram
//! with the deadline, run timeline, tracking).

use std::fs;
use std::io::{BufWriter, Write};
use std::path::Path;

use hdrhistogram::Histogram;
use serde::Serialize;
use serde_json::{json, Value};
use tightloop::contract::{state_flags, torque_flags, StateSample, Telemetry};
use tightloop::{Scenario, Vec2};

use crate::accounting::{fmt_ns, Accounting, Explanation, HostSample, Outcome, Role};
use crate::indices::Indices;
use crate::lockstep::CycleRecord;

/// A percentile summary of one timing, ns.
#[derive(Debug, Clone, Serialize)]
pub struct Percentiles {
    pub count: u64,
    pub p50: u64,
    pub p90: u64,
    pub p99: u64,
    pub p999: u64,
    pub max: u64,
}

pub fn percentiles(h: &Histogram<u64>) -> Percentiles {
    Percentiles {
        count: h.len(),
        p50: h.value_at_quantile(0.5),
        p90: h.value_at_quantile(0.9),
        p99: h.value_at_quantile(0.99),
        p999: h.value_at_quantile(0.999),
        max: h.max(),
    }
}

/// HdrHistogram's percentile-distribution text (.hgrm), values in µs.
pub fn write_hgrm(path: &Path, h: &Histogram<u64>) -> anyhow::Result<()> {
    let mut w = BufWriter::new(fs::File::create(path)?);
    writeln!(w, "{:>12} {:>14} {:>10} {:>14}\n", "Value", "Percentile", "TotalCount", "1/(1-Percentile)")?;
    for v in h.iter_quantiles(1) {
        let p = v.quantile_iterated_to();
        let inv = if p < 1.0 { format!("{:.2}", 1.0 / (1.0 - p)) } else { "inf".into() };
        writeln!(
            w,
            "{:>12.3} {:>14.12} {:>10} {:>14}",
            v.value_iterated_to() as f64 / 1e3,
            p,
            v.count_since_last_iteration(),
            inv
        )?;
    }
    writeln!(w, "#[Mean = {:.3}, StdDeviation = {:.3}]", h.mean() / 1e3, h.stdev() / 1e3)?;
    writeln!(w, "#[Max = {:.3}, Total count = {}]", h.max() as f64 / 1e3, h.len())?;
    Ok(())
}

/// The answered cycles as trace records (the study's trace format), with their case.
pub fn cycle_records(
    scenario: &Scenario,
    states: &[Option<StateSample>],
    telemetry: &[Option<Telemetry>],
) -> Vec<(u32, CycleRecord)> {
    let mut cycles = Vec::new();
    for k in 0..states.len().saturating_sub(1) {
        let (Some(s), Some(t)) = (states[k], telemetry.get(k).copied().flatten()) else { continue };
        // F and the applied torque of cycle k travel with state k+1.
        let next = states.get(k + 1).copied().flatten();
        cycles.push((
            s.case,
            CycleRecord {
                k: s.k,
                t: s.k as f64 * scenario.period_s(),
                q: Vec2::from(s.q),
                dq: Vec2::from(s.dq),
                q_a: Vec2::from(t.q_a),
                dq_a: Vec2::from(t.dq_a),
                tau: Vec2::from(t.tau),
                s: Vec2::from(t.s),
                adaptive_bound: Vec2::from(t.adaptive_bound),
                kp_hat: Vec2::from(t.kp_hat),
                kd_hat: Vec2::from(t.kd_hat),
                uncertainty: next.map_or(Vec2::repeat(f64::NAN), |n| Vec2::from(n.uncertainty)),
                clamped: t.flags & torque_flags::CLAMPED != 0,
            },
        ));
    }
    cycles
}

/// The tracking indices per case segment.
pub fn per_case(scenario: &Scenario, cycles: &[(u32, CycleRecord)]) -> anyhow::Result<serde_json::Map<String, Value>> {
    let mut per_case = serde_json::Map::new();
    let mut cases: Vec<u32> = cycles.iter().map(|(c, _)| *c).collect();
    cases.sort_unstable();
    cases.dedup();
    for case in cases {
        let segment: Vec<CycleRecord> = cycles.iter().filter(|(c, _)| *c == case).map(|(_, r)| *r).collect();
        let settle = segment.first().map_or(0.0, |c| c.t) + scenario.settle_s;
        per_case.insert(
            case.to_string(),
            serde_json::to_value(Indices::of(&segment, settle, 1.0 / f64::from(scenario.rate_hz)))?,
        );
    }
    Ok(per_case)
}

/// The accounting's fields of report.json.
pub fn accounting_json(acc: &Accounting, max_episodes: usize) -> Value {
    let cycles = acc.cycles().max(1) as f64;
    let causes: serde_json::Map<String, Value> = acc
        .by_cause()
        .into_iter()
        .map(|(c, n)| {
            (c.name().to_owned(), json!({"count": n.count, "episodes": n.episodes, "longest_ns": n.longest_ns}))
        })
        .collect();
    let explanations: serde_json::Map<String, Value> =
        [Explanation::HostSteal, Explanation::HostGap, Explanation::Preempted, Explanation::None]
            .iter()
            .map(|e| {
                let name = serde_json::to_value(e).ok().and_then(|v| v.as_str().map(str::to_owned)).unwrap_or_default();
                (name, json!(acc.by_explanation().get(e).copied().unwrap_or(0)))
            })
            .collect();
    json!({
        "cycles": acc.cycles(),
        "answered_on_time": acc.on_time,
        "answered_late": acc.late,
        "unanswered": acc.unanswered,
        "rejected": acc.rejected,
        "skipped_cycles": acc.skipped,
        "lost_cycles": acc.lost,
        "deadline_misses": acc.deadline_misses(),
        "miss_ratio": acc.deadline_misses() as f64 / cycles,
        "skipped_ratio": acc.skipped as f64 / cycles,
        "max_misses_in_a_row": acc.max_misses_in_a_row,
        "max_skipped_in_a_row": acc.max_skipped_in_a_row,
        "misses_by_cause": causes,
        "misses_by_explanation": explanations,
        "unexplained_misses": acc.unexplained(),
        "controller_faults": acc.controller_faults,
        "episodes_total": acc.episodes.len(),
        "episodes": acc.episodes.iter().take(max_episodes).collect::<Vec<_>>(),
        "jitter_ns": percentiles(&acc.jitter),
        "latency_ns": percentiles(&acc.latency),
        "latency_to_send_ns": percentiles(&acc.latency_to_send),
        "compute_ns": percentiles(&acc.compute),
    })
}

/// One line per cycle: its outcome and cause.
pub fn write_outcomes(path: &Path, acc: &Accounting) -> anyhow::Result<()> {
    let mut w = BufWriter::new(fs::File::create(path)?);
    writeln!(w, "k,outcome,cause,lateness_ns")?;
    for (k, o) in acc.outcomes.iter().enumerate() {
        let lateness = if let Outcome::Late { lateness_ns, .. } = o { *lateness_ns } else { 0 };
        writeln!(w, "{k},{},{},{lateness}", o.name(), o.cause().map_or("", |c| c.name()))?;
    }
    Ok(())
}

/// The jitter histogram, uncapped, with the deadline (one period) drawn on it.
pub fn jitter_png(path: &Path, h: &Histogram<u64>, rate: u32, period_ns: u64) -> anyhow::Result<()> {
    let max_us = (h.max() as f64 / 1e3).max(1.0);
    let width = (max_us / 80.0).max(0.5);
    let mut bins: Vec<(f64, f64, u64)> = (0..80).map(|i| (i as f64 * width, (i + 1) as f64 * width, 0)).collect();
    for v in h.iter_recorded() {
        let us = v.value_iterated_to() as f64 / 1e3;
        let i = ((us / width) as usize).min(bins.len() - 1);
        bins[i].2 += v.count_at_value();
    }
    let deadline = period_ns as f64 / 1e3;
    figures::log_histogram(
        path,
        &format!("Cycle start lateness at {rate} Hz (uncapped; max {})", fmt_ns(h.max())),
        "lateness (µs)",
        &bins,
        Some((deadline, "one period: skipped from here")),
    )
}

/// Misses, skips and host steal per 10 ms against time, with the case switches marked.
pub fn timeline_png(
    path: &Path,
    acc: &Accounting,
    host: &[HostSample],
    t0_ns: Option<u64>,
    switches: &[(u64, u8)],
) -> anyhow::Result<()> {
    const BIN_NS: u64 = 10_000_000;
    let per_bin = (BIN_NS / acc.period_ns.max(1)).max(1) as usize;
    let bins = acc.outcomes.len().div_ceil(per_bin).max(1);
    let (mut misses, mut skips) = (vec![0.0; bins], vec![0.0; bins]);
    for (k, o) in acc.outcomes.iter().enumerate() {
        if o.is_miss() {
            misses[k / per_bin] += 1.0;
        } else if *o == Outcome::Skipped {
            skips[k / per_bin] += 1.0;
        }
    }
    let t = |i: usize| (i * per_bin) as f64 * acc.period_ns as f64 / 1e9;
    let series = |label: &str, color, values: &[f64]| figures::Series {
        label: label.to_owned(),
        color,
        points: values.iter().enumerate().map(|(i, v)| (t(i), *v)).collect(),
    };
    // Steal per 10 ms bin, as a fraction of the bin, on each loop core.
    let mut steal = [vec![0.0; bins], vec![0.0; bins]];
    if let Some(t0) = t0_ns {
        for w in host.windows(2) {
            let at = w[1].t_ns.saturating_sub(t0) / BIN_NS;
            if let Some(slot) = usize::try_from(at).ok().filter(|&i| i < bins) {
                for role in [Role::Controller, Role::Plant] {
                    let r = role as usize;
                    steal[r][slot] += w[1].steal_ns[r].saturating_sub(w[0].steal_ns[r]) as f64 / BIN_NS as f64;
                }
            }
        }
    }
    let panels = vec![
        figures::Panel {
            y_label: "cycles per 10 ms".into(),
            series: vec![series("misses", figures::RED, &misses), series("skipped", figures::ORANGE, &skips)],
        },
        figures::Panel {
            y_label: "steal (fraction)".into(),
            series: vec![
                series("controller's core", figures::BLUE, &steal[0]),
                series("plant's core", figures::GREEN, &steal[1]),
            ],
        },
    ];
    let markers: Vec<(f64, String)> =
        switches.iter().map(|&(k, case)| (k as f64 * acc.period_ns as f64 / 1e9, format!("case {case}"))).collect();
    figures::time_panels_marked(path, "Run timeline: misses, skips and host steal", "t (s)", &panels, &markers)
}

pub fn tracking_png(out: &Path, records: &[CycleRecord]) -> anyhow::Result<()> {
    let series = |pick: fn(&CycleRecord) -> Vec2, j: usize, color| figures::Series {
        label: format!("joint {}", j + 1),
        color,
        points: records.iter().map(|c| (c.t, pick(c)[j])).collect(),
    };
    let panels = vec![
        figures::Panel {
            y_label: "e (rad)".into(),
            series: vec![series(|c| c.e(), 0, figures::BLUE), series(|c| c.e(), 1, figures::RED)],
        },
        figures::Panel {
            y_label: "tau (N m)".into(),
            series: vec![series(|c| c.tau, 0, figures::BLUE), series(|c| c.tau, 1, figures::RED)],
        },
        figures::Panel {
            y_label: "F (N m)".into(),
            series: vec![series(|c| c.uncertainty, 0, figures::BLUE), series(|c| c.uncertainty, 1, figures::RED)],
        },
    ];
    figures::time_panels(
        &out.join("tracking.png"),
        "Supervised run: tracking error, torque, uncertainty",
        "t (s)",
        &panels,
    )
}

/// Whether any recorded state says the plant tripped.
pub fn tripped(states: &[Option<StateSample>]) -> Option<u64> {
    states.iter().flatten().find(|s| s.flags & state_flags::TRIPPED != 0).map(|s| s.k)
}

/// The text summary printed at the end.
pub fn summary(report: &Value) -> String {
    if report["phase"].as_str().is_some_and(|p| p != "done") {
        let reasons: Vec<&str> =
            report["verdict_reasons"].as_array().into_iter().flatten().filter_map(Value::as_str).collect();
        return format!(
            "{} ({} {} Hz): FAIL before the loop started, in phase `{}`\n  fail: {}\n",
            report["scenario"].as_str().unwrap_or(""),
            report["mode"].as_str().unwrap_or(""),
            report["rate_hz"],
            report["phase"].as_str().unwrap_or(""),
            reasons.join("\n  fail: ")
        );
    }
    let us = |v: &Value| v.as_f64().unwrap_or(0.0) / 1e3;
    let p = |key: &str| {
        let v = &report[key];
        format!(
            "p50 {:.1}  p99 {:.1}  p99.9 {:.1}  max {:.1} µs",
            us(&v["p50"]),
            us(&v["p99"]),
            us(&v["p999"]),
            us(&v["max"])
        )
    };
    let mut s = format!(
        "{} ({} {} Hz, {} s, wait {}, pacing {}): {}\n",
        report["scenario"].as_str().unwrap_or(""),
        report["mode"].as_str().unwrap_or(""),
        report["rate_hz"],
        report["duration_s"],
        report["wait"].as_str().unwrap_or(""),
        report["pacing"].as_str().unwrap_or(""),
        report["verdict"].as_str().unwrap_or("").to_uppercase(),
    );
    s += &format!(
        "  cycles {} of {}: on time {}  late {}  unanswered {}  rejected {}  skipped {}  lost {}  trips {}\n",
        report["cycles"],
        report["planned_cycles"],
        report["answered_on_time"],
        report["answered_late"],
        report["unanswered"],
        report["rejected"],
        report["skipped_cycles"],
        report["lost_cycles"],
        report["trips"],
    );
    s += &format!(
        "  misses {} (max {} in a row), skipped max {} in a row; unexplained by the host: {}\n",
        report["deadline_misses"],
        report["max_misses_in_a_row"],
        report["max_skipped_in_a_row"],
        report["unexplained_misses"],
    );
    if let Some(causes) = report["misses_by_cause"].as_object() {
        let rows: Vec<String> = causes
            .iter()
            .filter(|(_, v)| v["count"].as_u64().unwrap_or(0) > 0)
            .map(|(name, v)| {
                format!(
                    "    {name:<18} {:>6} cycles in {:>4} episodes, longest {}",
                    v["count"],
                    v["episodes"],
                    fmt_ns(v["longest_ns"].as_u64().unwrap_or(0))
                )
            })
            .collect();
        if !rows.is_empty() {
            s += "  causes:\n";
            s += &(rows.join("\n") + "\n");
        }
    }
    if let Some(ex) = report["misses_by_explanation"].as_object() {
        let parts: Vec<String> = ex.iter().map(|(k, v)| format!("{k} {v}")).collect();
        s += &format!("  explained by: {}\n", parts.join(", "));
    }
    let host = &report["host"];
    if let Some(steal) = host["steal_fraction"].as_object() {
        let parts: Vec<String> =
            steal.iter().map(|(core, f)| format!("core {core} {:.2} %", f.as_f64().unwrap_or(0.0) * 100.0)).collect();
        let switches: Vec<String> = host["involuntary_switches"]
            .as_object()
            .map(|m| m.iter().map(|(k, v)| format!("{k} {v}")).collect())
            .unwrap_or_default();
        s += &format!("  host: steal {}; involuntary switches {}\n", parts.join(", "), switches.join(", "));
    }
    if let Some(obtained) = report["obtained"].as_object() {
        for (role, o) in obtained {
            s += &format!(
                "  {role}: core {}, pinning {}, SCHED_FIFO {}, mlockall {}\n",
                o["core"],
                o["pinning"].as_str().unwrap_or("?"),
                o["sched_fifo"].as_str().unwrap_or("?"),
                o["mlockall"].as_str().unwrap_or("?")
            );
        }
    }
    s += &format!(
        "  jitter  {}\n  latency {} (state published -> torque taken)\n  compute {}\n",
        p("jitter_ns"),
        p("latency_ns"),
        p("compute_ns")
    );
    if let Some(cases) = report["per_case"].as_object() {
        for (case, idx) in cases {
            let pair = |v: &Value| {
                format!("{:.3e}, {:.3e}", v[0].as_f64().unwrap_or(f64::NAN), v[1].as_f64().unwrap_or(f64::NAN))
            };
            s += &format!(
                "  case {case}: RMSE [{}] rad, settled [{}] rad\n",
                pair(&idx["rmse"]),
                pair(&idx["rmse_settled"])
            );
        }
    }
    if let Some(reasons) = report["verdict_reasons"].as_array() {
        for r in reasons {
            s += &format!("  fail: {}\n", r.as_str().unwrap_or(""));
        }
    }
    for w in report["warnings"].as_array().into_iter().flatten() {
        s += &format!("  warning: {}\n", w.as_str().unwrap_or(""));
    }
    s
}
