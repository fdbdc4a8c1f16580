//! The run's report: report.json for machines, the text summary for people, the .hgrm
//! percentile files, the trace, the per-cycle outcomes, and the figures (jitter histogram
//! with the deadline, run timeline, tracking).

use std::fs;
use std::io::{BufWriter, Write};
use std::path::Path;

use hdrhistogram::Histogram;
use serde_json::{json, Value};
use tightloop::Vec2;

use crate::accounting::{fmt_ns, Accounting, Explanation};
use crate::analysis::TimelineBins;
pub use tightloop_record::measure::{percentiles, Percentiles};
use tightloop_record::CycleRecord;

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
    let explanations: serde_json::Map<String, Value> = Explanation::ALL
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
        "not_by_host_misses": acc.not_by_host(),
        "misses_by_culprit": acc.tally.culprits,
        "controller_faults": acc.controller_faults,
        "samples_after_resolution": acc.after_resolution,
        "episodes_total": acc.episodes_total(),
        "episodes": acc.episodes.iter().take(max_episodes).collect::<Vec<_>>(),
        "jitter_ns": percentiles(&acc.jitter),
        "latency_ns": percentiles(&acc.latency),
        "latency_to_send_ns": percentiles(&acc.latency_to_send),
        "compute_ns": percentiles(&acc.compute),
    })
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

/// Misses, skips and host steal per time bin against time, with the case switches marked.
/// Bad cycles (misses and skips) per timeline bin, by the kind of evidence their episode has:
/// the host's, this machine's (a named task, interrupts, the loop's own compute), or none.
fn evidence_bins(bins: &TimelineBins, episodes: &[crate::accounting::Episode]) -> [Vec<f64>; 3] {
    use crate::accounting::Explanation;
    let mut by = [vec![0.0; bins.misses.len()], vec![0.0; bins.misses.len()], vec![0.0; bins.misses.len()]];
    for e in episodes {
        let kind = match e.explanation {
            x if x.by_host() => 0,
            Explanation::None => 2,
            _ => 1,
        };
        for k in e.first_k..e.first_k.saturating_add(e.cycles) {
            if let Some(v) = by[kind].get_mut((k / bins.cycles_per_bin) as usize) {
                *v += 1.0;
            }
        }
    }
    by
}

pub fn timeline_png(
    path: &Path,
    bins: &TimelineBins,
    period_ns: u64,
    switches: &[(u64, u8)],
    episodes: &[crate::accounting::Episode],
    episodes_total: u64,
) -> anyhow::Result<()> {
    let t = |i: usize| i as f64 * bins.bin_ns as f64 / 1e9;
    let series = |label: &str, color, values: &[f64]| figures::Series {
        label: label.to_owned(),
        color,
        points: values.iter().enumerate().map(|(i, v)| (t(i), *v)).collect(),
    };
    let per = fmt_ns(bins.bin_ns);
    let mut panels = vec![
        figures::Panel {
            y_label: format!("cycles per {per}"),
            series: vec![series("misses", figures::RED, &bins.misses), series("skipped", figures::ORANGE, &bins.skips)],
        },
        figures::Panel {
            y_label: "steal (fraction)".into(),
            series: vec![
                series("controller's core", figures::BLUE, &bins.steal[0]),
                series("plant's core", figures::GREEN, &bins.steal[1]),
            ],
        },
    ];
    let [by_host, by_machine, by_nothing] = evidence_bins(bins, episodes);
    // The report keeps the first KEPT_EPISODES episodes: the panel says when it shows fewer.
    let shown = if (episodes.len() as u64) < episodes_total {
        format!(" (first {} of {episodes_total} episodes)", episodes.len())
    } else {
        String::new()
    };
    panels.insert(
        1,
        figures::Panel {
            y_label: format!("bad cycles by evidence{shown}"),
            series: vec![
                series("the host's", figures::BLUE, &by_host),
                series("this machine's", figures::ORANGE, &by_machine),
                series("no evidence", figures::RED, &by_nothing),
            ],
        },
    );
    let markers: Vec<(f64, String)> =
        switches.iter().map(|&(k, case)| (k as f64 * period_ns as f64 / 1e9, format!("case {case}"))).collect();
    figures::time_panels_marked(
        path,
        "Run timeline: misses, skips, their evidence and host steal",
        "t (s)",
        &panels,
        &markers,
    )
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

/// The text summary printed at the end.
pub fn summary(report: &Value) -> String {
    if report["phase"].as_str().is_some_and(|p| p != "done" && p != "loop") {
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
        "  misses {} (max {} in a row), skipped max {} in a row; with no evidence of any kind: {}\n",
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
    if let Some(c) = report["misses_by_culprit"].as_object().filter(|c| !c.is_empty()) {
        let parts: Vec<String> = c.iter().map(|(k, v)| format!("{k}: {v}")).collect();
        s += &format!("  preempted by: {}\n", parts.join(", "));
    }
    match report["kernel_evidence"]["status"].as_str() {
        Some("available") => {
            s += &format!(
                "  kernel record: {} events read, {} lost\n",
                report["kernel_evidence"]["events_read"], report["kernel_evidence"]["events_lost"]
            )
        }
        Some(_) => {
            s += &format!(
                "  kernel record unavailable: {}\n",
                report["kernel_evidence"]["reason"].as_str().unwrap_or("?")
            )
        }
        None => {}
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
                "  {role}: core {}, pinning {}, SCHED_FIFO {}, mlockall {}, PM QoS {}\n",
                o["core"],
                o["pinning"].as_str().unwrap_or("?"),
                o["sched_fifo"].as_str().unwrap_or("?"),
                o["mlockall"].as_str().unwrap_or("?"),
                // A run recorded before PM QoS was reported has none.
                o["pm_qos"].as_str().unwrap_or("not reported")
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
    let standby = &report["standby"];
    if standby.is_object() {
        let shadow = &standby["shadow"];
        s += &format!(
            "  standby: {}; shadow compared on {} cycles, {} divergent\n",
            match standby["takeover_k"].as_u64() {
                Some(k) => format!(
                    "took over at k {k} after {} misses ({}), settled RMSE after/before {}",
                    standby["misses_before_takeover"],
                    standby["takeover_ns"].as_u64().map_or("?".to_owned(), fmt_ns),
                    standby["rmse_after_over_before"]
                        .as_array()
                        .map(|r| r
                            .iter()
                            .map(|v| format!("{:.2}", v.as_f64().unwrap_or(f64::NAN)))
                            .collect::<Vec<_>>()
                            .join(", "))
                        .unwrap_or_else(|| "?".into())
                ),
                None => "no takeover".to_owned(),
            },
            shadow["compared_cycles"],
            shadow["divergent_cycles"]
        );
    }
    for d in report["drills"].as_array().into_iter().flatten() {
        let detect =
            d["detect_ns"].as_u64().map_or("not detected".to_owned(), |ns| format!("detected in {}", fmt_ns(ns)));
        s += &format!(
            "  drill {}: at k {}, {detect} (k {}), {}; misses {}, skipped {}, rejected {}, lost {}\n",
            d["spec"].as_str().unwrap_or(""),
            d["at_k"],
            d["detected_k"],
            d["outcome"].as_str().unwrap_or(""),
            d["misses"],
            d["skipped"],
            d["rejected"],
            d["lost_samples"]
        );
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

/// What a run was, as its recording's `/run` message holds it.
pub struct RunHeader {
    pub scenario: tightloop::Scenario,
    pub header: Value,
    /// The cores of controller and plant, where the run had the kernel's record of them.
    pub kernel_cores: Option<[u32; 2]>,
}

impl RunHeader {
    pub fn from_json(header: &Value) -> anyhow::Result<Self> {
        let text =
            header["scenario_toml"].as_str().ok_or_else(|| anyhow::anyhow!("the /run header has no scenario"))?;
        let scenario = tightloop::config::from_toml_str(text, "the recording's scenario")?;
        let available = header["kernel_evidence"]["status"] == "available";
        let core = |i: usize| header["cores"][i].as_u64().and_then(|c| u32::try_from(c).ok());
        let kernel_cores = match (available, core(0), core(1)) {
            (true, Some(c), Some(p)) => Some([c, p]),
            _ => None,
        };
        Ok(Self { scenario, header: header.clone(), kernel_cores })
    }
}

/// Whether the run had the kernel's record, and what it read.
fn kernel_json(h: &Value, end: &Value, acc: &Accounting) -> Value {
    let mut k = if h["kernel_evidence"].is_object() {
        h["kernel_evidence"].clone()
    } else {
        json!({"status": "unavailable", "reason": "the recording predates the kernel's record"})
    };
    if k["status"] == "available" {
        k["events_read"] = json!(acc.kernel_events);
        k["events_lost"] = json!(acc.kernel_lost);
        k["record_holes"] = json!(acc.kernel_holes);
        k["episodes_explained_without_it"] = json!(acc.kernel_gave_up);
        // The reader thread's time on CPU (the kernel's formatting of text included), where
        // the recording has it.
        if let Some(ns) = end["kernel_reader_cpu_ns"].as_u64() {
            k["reader_cpu_ns"] = json!(ns);
        }
    }
    k
}

/// report.json of a run, from what it was (`/run`), how it ended (`/run_end`) and its
/// analysis. The live run and `tightloop report` both build it here, so that a rebuilt
/// report equals the original where the accounting has not changed.
pub fn assemble(run: &RunHeader, end: &Value, a: &crate::analysis::Analysed) -> anyhow::Result<Value> {
    use crate::accounting::RunFacts;
    use tightloop::contract::state_flags;
    let (scenario, h) = (&run.scenario, &run.header);
    let acc = &a.acc;
    let seen = &a.seen;
    let period_ns = scenario.period_ns();
    let lockstep = h["mode"] == "lockstep";
    let interrupted = end["interrupted"].as_bool().unwrap_or(false);
    let truncated = end["truncated"].as_bool().unwrap_or(false);
    let last_k = seen.newest.map_or(0, |s| s.k);
    let facts = RunFacts {
        planned_cycles: scenario.cycles(),
        completed: seen.final_state.is_some_and(|s| s.flags & state_flags::TRIPPED == 0) && last_k >= scenario.cycles(),
        interrupted,
        tripped_at: seen.tripped_at,
        last_k,
        lockstep,
        duplicates: acc.duplicates,
        ended_by: end["ended_by"].as_str().map(str::to_owned),
    };
    let mut reasons = crate::accounting::verdict(acc, &facts, &scenario.deadline);
    if truncated && facts.completed {
        // The loop's last state is in the record, but not how the run ended after it.
        reasons.push(end["ended_by"].as_str().unwrap_or("the recording was cut off").to_owned());
    }
    if let Some(by) = end["stopped_by"].as_str() {
        reasons.push(format!("stopped at cycle {last_k} by a remote command from `{by}` (Zenoh)"));
    }
    if let Some(violation) = rate_violation(seen, period_ns) {
        reasons.push(violation);
    }
    // The controller's first fault in its words (the law's, or the runtime's).
    if let Some(words) = end["processes"]["controller_outcome"]["fault"].as_str() {
        reasons.push(format!("the controller's first fault, at {}", tightloop::contract::text::bounded(words, 1024)));
    }
    let plant_outcome = &end["processes"]["plant_outcome"];
    if let Some(f) = seen.final_state.filter(|f| f.flags & state_flags::FAULT != 0) {
        let said = plant_outcome["fault"].as_str().map(|f| format!(": {f}")).unwrap_or_default();
        reasons.push(format!("the plant faulted at cycle {}{said}", f.k));
    }
    if let Some(f) = seen.final_state {
        let ended_by_plant = f.flags & state_flags::ENDED_BY_PLANT != 0 || plant_outcome["stopped_by_signal"] == true;
        if ended_by_plant && f.k != scenario.cycles() && !interrupted {
            reasons.push(format!(
                "the plant ended the run at cycle {} of {} on its own side (a termination signal, or it found the supervisor gone)",
                f.k,
                scenario.cycles()
            ));
        }
        let by = f.flags & (state_flags::TRIPPED | state_flags::FAULT) != 0 || interrupted || ended_by_plant;
        if f.k != scenario.cycles() && !by {
            reasons.push(format!(
                "contract violation: the plant ended at cycle {} of the session's {}",
                f.k,
                scenario.cycles()
            ));
        }
    }
    if seen.out_of_range > 0 {
        let first =
            seen.first_refused.map_or(String::new(), |r| format!("; the first: {}", r.describe(scenario.cycles())));
        reasons.push(format!(
            "contract violation: {} samples with k out of sequence (beyond the run's {} cycles, or far ahead of the newest state){first}",
            seen.out_of_range,
            scenario.cycles()
        ));
    }
    let standby = a.shadow.report(acc.t0_ns, period_ns);
    if let Some(n) = standby["shadow"]["divergent_cycles"].as_u64().filter(|&n| n > 0) {
        let d = &standby["shadow"]["first_divergence"];
        reasons.push(format!(
            "the standby's law state differed from the primary's on {n} cycles (first at k {}, {}): a takeover would not continue the primary's control",
            d["k"], d["field"].as_str().unwrap_or("")
        ));
    }
    let silence = &standby["standby_longest_silence"];
    let trip_after = u64::from(scenario.deadline.trip_after_misses);
    if let Some(n) = silence["cycles"].as_u64().filter(|&n| n >= trip_after) {
        reasons.push(format!(
            "the standby answered no state for {n} cycles in a row from k {} (the trip rule's {trip_after} or more): the run had no hot standby then",
            silence["from_k"]
        ));
    }
    let cores = [h["cores"][0].as_u64().unwrap_or(0) as usize, h["cores"][1].as_u64().unwrap_or(0) as usize];
    let switches = [end["switches"][0].as_u64(), end["switches"][1].as_u64()];
    let host =
        tightloop_host::host::HostReport::of(seen.host_first, seen.host_last, seen.host_samples, cores, switches);
    let trip = facts.tripped_at.map(|k| {
        let last_good = seen.last_on_time_before_trip.unwrap_or(0);
        // The trip rule counts the controller's misses in a row; `since` says what else lies
        // between, so that a trip later than the rule is explained, not hidden.
        json!({"at_k": k, "periods_after_last_good_torque": k - last_good.min(k),
               "between": seen.since_on_time_before_trip})
    });
    let per_case: serde_json::Map<String, Value> = a
        .per_case
        .iter()
        .map(|(case, i)| Ok((case.to_string(), serde_json::to_value(i)?)))
        .collect::<anyhow::Result<_>>()?;
    // The law as the controller declared itself (a recording from before it did: the
    // scenario's); a law of the user's own has no preset of ours.
    let own_law = h["controller_cmd"].is_string();
    let mut report = json!({
        "scenario": scenario.name,
        "law": match (h["law"].as_str(), own_law) {
            (Some(law), _) => json!(law),
            // A command that declared no law is not the scenario's.
            (None, true) => Value::Null,
            (None, false) => json!(scenario.controller.law),
        },
        "controller_cmd": h["controller_cmd"],
        "preset": if own_law { Value::Null } else { json!(scenario.controller.preset) },
        // What `preset` resolved to (`tuned` names one preset per rate).
        "preset_name": h["preset_name"],
        "rate_hz": scenario.rate_hz,
        "duration_s": scenario.duration_s,
        "mode": h["mode"],
        "wait": h["wait"],
        "pacing": h["pacing"],
        "fifo_priority": h["fifo_priority"],
        "robot_file": h["robot_file"],
        // The loop ran to its end (done), or was interrupted, or its recording stops while it
        // ran (loop).
        // A run whose loop never gave a state (its peers ended it at cycle 0) did not get
        // past the loop either.
        "phase": if truncated || interrupted || seen.newest.is_none() { "loop" } else { "done" },
        "session": h["session"],
        "prefix": h["prefix"],
        "planned_cycles": scenario.cycles(),
        "last_k": last_k,
        "lost_samples": acc.lost,
        "duplicate_samples": acc.duplicates,
        "out_of_range_samples": seen.out_of_range,
        "trips": u64::from(facts.tripped_at.is_some()),
        "trip": trip,
        "interrupted": interrupted,
        // Who stopped the run from the fleet (a user Zenoh's access control let through).
        "stopped_by": end["stopped_by"],
        "verdict": if reasons.is_empty() { "pass" } else { "fail" },
        "verdict_reasons": reasons,
        "budget": budget_json(&scenario.deadline, period_ns),
        "host": host,
        "obtained": end["obtained"],
        "kernel_evidence": kernel_json(h, end, acc),
        "per_case": per_case,
        "warnings": h["warnings"],
        "processes": end["processes"],
        "drills": crate::drills::report(scenario, &a.drills, seen.tripped_at, a.shadow.takeover_k(), acc.t0_ns, period_ns),
        "standby": standby,
        "recording": {"file": crate::recording::FILE, "supervisor_peak_rss_bytes": end["supervisor_peak_rss_bytes"],
            "truncated": truncated, "truncated_after_k": seen.newest.filter(|_| truncated).map(|s| s.k)},
    });
    if let (Some(map), Value::Object(acc_fields)) = (report.as_object_mut(), accounting_json(acc, 200)) {
        map.extend(acc_fields);
    }
    Ok(report)
}

/// The files made from the analysis at the end: percentiles, figures and report.json
/// (trace.csv and outcomes.csv were written as the run went).
pub fn write_files(out: &Path, run: &RunHeader, a: &crate::analysis::Analysed, report: &Value) -> anyhow::Result<()> {
    let scenario = &run.scenario;
    let acc = &a.acc;
    for (name, h) in [("jitter", &acc.jitter), ("latency", &acc.latency), ("compute", &acc.compute)] {
        write_hgrm(&out.join(format!("{name}.hgrm")), h)?;
    }
    jitter_png(&out.join("jitter.png"), &acc.jitter, scenario.rate_hz, scenario.period_ns())?;
    timeline_png(
        &out.join("timeline.png"),
        &a.timeline,
        scenario.period_ns(),
        &scenario.switch_cycles().collect::<Vec<_>>(),
        &acc.episodes,
        acc.episodes_total(),
    )?;
    tracking_png(out, &a.tracking)?;
    fs::write(out.join("report.json"), serde_json::to_string_pretty(report)? + "\n")?;
    Ok(())
}

/// A plant that paces at another period than the session's: read from its own ideal starts.
fn rate_violation(seen: &crate::analysis::Seen, period_ns: u64) -> Option<String> {
    let (first, last) = (seen.first_clocked?, seen.last_clocked?);
    let cycles = last.woke_for().checked_sub(first.woke_for()).filter(|&c| c >= 10)?;
    let measured = last.ideal_ns.checked_sub(first.ideal_ns)? as f64 / cycles as f64;
    ((measured - period_ns as f64).abs() > 0.01 * period_ns as f64).then(|| {
        format!(
            "contract violation: the plant runs at {:.1} Hz (period {:.0} ns), the session at {:.1} Hz",
            1e9 / measured,
            measured,
            1e9 / period_ns as f64
        )
    })
}

pub fn budget_json(b: &tightloop::scenario::DeadlineBudget, period_ns: u64) -> Value {
    json!({
        "max_miss_ratio": b.max_miss_ratio,
        "max_misses_in_a_row": b.max_misses_in_a_row,
        "max_skipped_ratio": b.max_skipped_ratio,
        "max_skipped_in_a_row": b.max_skipped_in_a_row,
        "trip_after_misses": b.trip_after_misses,
        "latency_percentile": b.latency_percentile,
        "latency_bound_ns": (b.latency_bound_fraction * period_ns as f64) as u64,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::accounting::{Cause, Episode};

    fn episode(first_k: u64, cycles: u64, explanation: Explanation) -> Episode {
        Episode {
            cause: Cause::ControllerSilent,
            skipped: false,
            first_k,
            cycles,
            start_ns: 1,
            end_ns: 2,
            explanation,
            steal_ns: 0,
            spin_gap_ns: 0,
            runq_wait_ns: 0,
            kernel: None,
        }
    }

    #[test]
    fn the_timeline_counts_each_bad_cycle_once_under_its_episodes_kind_of_evidence() {
        // 1 kHz for 100 s: bins of 25 cycles.
        let bins = TimelineBins::new(1_000_000, 100_000);
        assert_eq!(bins.cycles_per_bin, 25);
        let episodes = [
            episode(10, 20, Explanation::TimerLate),
            episode(60, 3, Explanation::Preempted),
            episode(61, 1, Explanation::OnCpu),
            episode(99, 2, Explanation::None),
        ];
        let [host, machine, nothing] = evidence_bins(&bins, &episodes);
        assert_eq!((host[0], host[1]), (15.0, 5.0));
        assert_eq!(machine[2], 4.0);
        assert_eq!((nothing[3], nothing[4]), (1.0, 1.0));
        let total: f64 = [host, machine, nothing].iter().flatten().sum();
        assert_eq!(total, 26.0);
    }
}
