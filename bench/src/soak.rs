//! The soak: one long `tightloop run`, with the three processes' memory, open files and
//! /dev/shm sampled once a second, and a least-squares trend per metric to tell a leak from
//! noise. Writes DIR/soak.csv (as it goes), DIR/soak.json and DIR/soak.png.

use std::collections::BTreeSet;
use std::fmt::Write as _;
use std::fs;
use std::io::Write as _;
use std::os::unix::fs::MetadataExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::time::{Duration, Instant};

use anyhow::Context;
use figures::{Panel, Series};
use serde::Serialize;
use serde_json::{json, Value};

/// Samples before this (s after launch) are start-up: allocation of buffers, first
/// page-ins, iceoryx2 services being created. They are kept in the CSV, not in the slopes.
pub const WARMUP_S: f64 = 10.0;

const SAMPLE_EVERY: Duration = Duration::from_secs(1);

/// How long the supervisor may take to start both children and write pids.json; its own
/// start-up patience is 20 s per child.
const PIDS_WAIT: Duration = Duration::from_secs(90);

const ROLES: [&str; 3] = ["supervisor", "controller", "plant"];

/// What a metric's trend may be and still count as flat: |slope x span| under
/// max(abs, rel x mean).
#[derive(Debug, Clone, Copy, Serialize)]
struct Bound {
    abs: f64,
    rel_of_mean: f64,
    text: &'static str,
}

const MEMORY: Bound = Bound { abs: 1024.0, rel_of_mean: 0.02, text: "< 1 MiB or < 2 % of the mean" };
const FDS: Bound = Bound { abs: 1.0, rel_of_mean: 0.0, text: "< 1 fd" };
const SHM_BYTES: Bound = Bound { abs: 65536.0, rel_of_mean: 0.0, text: "< 64 KiB" };
const FILES: Bound = Bound { abs: 1.0, rel_of_mean: 0.0, text: "< 1 file" };

struct Metric {
    column: &'static str,
    unit: &'static str,
    bound: Bound,
}

/// The CSV's columns after t_s, in order; [`sample`] fills them in the same order.
const METRICS: [Metric; 10] = [
    Metric { column: "supervisor_rss_kb", unit: "kB", bound: MEMORY },
    Metric { column: "controller_rss_kb", unit: "kB", bound: MEMORY },
    Metric { column: "plant_rss_kb", unit: "kB", bound: MEMORY },
    Metric { column: "supervisor_hwm_kb", unit: "kB", bound: MEMORY },
    Metric { column: "supervisor_fds", unit: "fds", bound: FDS },
    Metric { column: "controller_fds", unit: "fds", bound: FDS },
    Metric { column: "plant_fds", unit: "fds", bound: FDS },
    // All of /dev/shm, so other iceoryx2 users on the machine show up here too ...
    Metric { column: "shm_bytes", unit: "B", bound: SHM_BYTES },
    Metric { column: "shm_files", unit: "files", bound: FILES },
    // ... and this is only the /dev/shm files the three processes have mapped.
    Metric { column: "shm_mapped_files", unit: "files", bound: FILES },
];

pub struct SoakSettings {
    pub tightloop_exe: PathBuf,
    pub out: PathBuf,
    pub duration_s: f64,
    pub rate_hz: u32,
    pub scenario: String,
}

#[derive(Debug, Clone, Copy)]
struct Pids {
    supervisor: u32,
    controller: Option<u32>,
    plant: Option<u32>,
}

impl Pids {
    fn all(&self) -> [Option<u32>; 3] {
        [Some(self.supervisor), self.controller, self.plant]
    }
}

struct Sample {
    t_s: f64,
    /// NaN where the process was gone (or a zombie) when sampled.
    values: [f64; METRICS.len()],
    /// Controller and plant still running: the loop phase, before the supervisor's analysis.
    loop_running: bool,
}

#[derive(Debug, Serialize)]
struct MetricSummary {
    metric: &'static str,
    unit: &'static str,
    samples: usize,
    first: Option<f64>,
    last: Option<f64>,
    min: Option<f64>,
    max: Option<f64>,
    mean: Option<f64>,
    /// Least-squares slope over the fit window, units per hour.
    slope_per_hour: Option<f64>,
    fit_samples: usize,
    /// slope x span_s: the growth over the whole run that the trend predicts.
    predicted_growth: Option<f64>,
    bound: f64,
    bound_rule: &'static str,
    flat: Option<bool>,
}

/// Runs the soak and writes its files; prints the table to stdout.
pub fn soak(s: &SoakSettings) -> anyhow::Result<()> {
    anyhow::ensure!(s.tightloop_exe.exists(), "{} does not exist: build it first", s.tightloop_exe.display());
    let run_dir = s.out.join("run");
    fs::create_dir_all(&run_dir).with_context(|| format!("creating {}", run_dir.display()))?;
    // A file left by an earlier soak in the same folder would be taken for this run's.
    for stale in ["pids.json", "report.json"] {
        let path = run_dir.join(stale);
        if path.exists() {
            fs::remove_file(&path).with_context(|| format!("removing {}", path.display()))?;
        }
    }
    let date_utc = Command::new("date")
        .args(["-u", "+%F %T"])
        .output()
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_owned())
        .unwrap_or_default();
    eprintln!(
        "bench: soak, {} s at {} Hz; samples once a second to {}",
        s.duration_s,
        s.rate_hz,
        s.out.join("soak.csv").display()
    );
    let started = Instant::now();
    // The supervisor's stdout is its own summary; kept in a file so that ours is the table.
    let stdout = fs::File::create(s.out.join("run.stdout.txt"))?;
    let mut child = Command::new(&s.tightloop_exe)
        .args(["run", "--scenario", &s.scenario, "--rate", &s.rate_hz.to_string()])
        .args(["--duration", &s.duration_s.to_string(), "--quiet"])
        .args(["--prefix", &format!("soak{}", std::process::id()), "--out"])
        .arg(&run_dir)
        .stdout(stdout)
        .spawn()
        .with_context(|| format!("starting {}", s.tightloop_exe.display()))?;

    let pids = match wait_for_pids(&mut child, &run_dir.join("pids.json")) {
        Ok(p) => p,
        Err(e) => {
            // Ours to end: a supervisor that never got its children up.
            let _ = child.kill();
            let _ = child.wait();
            return Err(e);
        }
    };
    let samples = sample_until_exit(&mut child, &pids, started, &s.out.join("soak.csv"))?;
    let status = child.wait()?;
    let wall_s = started.elapsed().as_secs_f64();
    // Exit 2 is a failed verdict: a result of the run, still worth the soak's analysis.
    anyhow::ensure!(
        matches!(status.code(), Some(0 | 2)),
        "tightloop run failed: {status} (samples so far in {})",
        s.out.join("soak.csv").display()
    );

    let report_path = run_dir.join("report.json");
    let report: Value = serde_json::from_str(
        &fs::read_to_string(&report_path).with_context(|| format!("reading {}", report_path.display()))?,
    )
    .with_context(|| format!("parsing {}", report_path.display()))?;
    let facts = json!({
        "verdict": report["verdict"],
        "cycles": report["cycles"],
        "lost_samples": report["lost_samples"],
        "deadline_misses": report["deadline_misses"],
        "skipped_cycles": report["skipped_cycles"],
        "trips": report["trips"],
        "interrupted": report["interrupted"],
        "phase": report["phase"],
    });

    let (summaries, span_s) = summarise(&samples);
    let summary = json!({
        "command": std::env::args().collect::<Vec<_>>().join(" "),
        "machine": {
            "nproc": std::thread::available_parallelism().map_or(0, |n| n.get()),
            "kernel": fs::read_to_string("/proc/sys/kernel/osrelease").unwrap_or_default().trim(),
            "date_utc": date_utc,
        },
        "settings": {
            "duration_s": s.duration_s,
            "rate_hz": s.rate_hz,
            "scenario": s.scenario,
            "sample_period_s": SAMPLE_EVERY.as_secs_f64(),
            "warmup_s": WARMUP_S,
        },
        "fit": {
            "window": "samples from warmup_s after launch until controller or plant exits (the loop phase); \
                       the supervisor's analysis after the loop is in first/last/min/max, not in the slope",
            "span_s": span_s,
            "flat_rule": "|slope x span_s| < max(bound_abs, bound_rel x mean), per metric",
            "shm_note": "shm_bytes and shm_files count all of /dev/shm (allocated blocks), other users included; \
                         shm_mapped_files counts the /dev/shm files the three processes map",
        },
        "pids": {"supervisor": pids.supervisor, "controller": pids.controller, "plant": pids.plant},
        "wall_s": wall_s,
        "samples": samples.len(),
        "report": facts,
        "metrics": summaries,
        "all_flat": summaries.iter().all(|m| m.flat != Some(false)),
    });
    fs::write(s.out.join("soak.json"), serde_json::to_string_pretty(&summary)? + "\n")?;
    plot(&s.out.join("soak.png"), &samples, s)?;
    print!("{}", table(&summaries, &facts, span_s));
    eprintln!("bench: wrote soak.csv, soak.json, soak.png in {}/ in {wall_s:.0} s", s.out.display());
    Ok(())
}

/// Polls for pids.json, which the supervisor writes once both children are started.
fn wait_for_pids(child: &mut Child, path: &Path) -> anyhow::Result<Pids> {
    let deadline = Instant::now() + PIDS_WAIT;
    loop {
        // The file may be caught half-written: a parse failure is retried.
        if let Some(v) = fs::read_to_string(path).ok().and_then(|t| serde_json::from_str::<Value>(&t).ok()) {
            let pid = |k: &str| v[k].as_u64().and_then(|p| u32::try_from(p).ok());
            let supervisor = pid("supervisor").unwrap_or(child.id());
            return Ok(Pids { supervisor, controller: pid("controller"), plant: pid("plant") });
        }
        if let Some(status) = child.try_wait()? {
            anyhow::bail!("tightloop run ended before it wrote {}: {status}", path.display());
        }
        anyhow::ensure!(Instant::now() < deadline, "no {} after {} s", path.display(), PIDS_WAIT.as_secs());
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn sample_until_exit(child: &mut Child, pids: &Pids, started: Instant, csv: &Path) -> anyhow::Result<Vec<Sample>> {
    let mut file =
        std::io::BufWriter::new(fs::File::create(csv).with_context(|| format!("creating {}", csv.display()))?);
    let header: Vec<&str> = std::iter::once("t_s").chain(METRICS.iter().map(|m| m.column)).collect();
    writeln!(file, "{}", header.join(","))?;
    let mut samples = Vec::new();
    let mut next = Instant::now();
    loop {
        let s = sample(pids, started.elapsed().as_secs_f64());
        let mut line = format!("{:.3}", s.t_s);
        for v in s.values {
            // An empty field: the process was not there to sample.
            if v.is_finite() {
                let _ = write!(line, ",{v}");
            } else {
                line.push(',');
            }
        }
        writeln!(file, "{line}")?;
        // Flushed each second, so that a soak cut short still leaves its samples.
        file.flush()?;
        samples.push(s);
        // Absolute deadlines: the sampling's own time does not drift the 1 s grid.
        next += SAMPLE_EVERY;
        while Instant::now() < next {
            if child.try_wait()?.is_some() {
                return Ok(samples);
            }
            std::thread::sleep(Duration::from_millis(50).min(next.saturating_duration_since(Instant::now())));
        }
        if child.try_wait()?.is_some() {
            return Ok(samples);
        }
    }
}

/// VmRSS and VmHWM in kB; None for a process that is gone or a zombie (no Vm lines).
fn vm_kb(pid: u32) -> (Option<f64>, Option<f64>) {
    let Ok(status) = fs::read_to_string(format!("/proc/{pid}/status")) else { return (None, None) };
    let field = |name: &str| {
        status
            .lines()
            .find_map(|l| l.strip_prefix(name))
            .and_then(|r| r.trim().trim_end_matches("kB").trim().parse().ok())
    };
    (field("VmRSS:"), field("VmHWM:"))
}

fn fd_count(pid: u32) -> Option<f64> {
    fs::read_dir(format!("/proc/{pid}/fd")).ok().map(|d| d.count() as f64)
}

/// Allocated bytes and file count under /dev/shm, subfolders included.
fn shm_usage(dir: &Path) -> (f64, f64) {
    let (mut bytes, mut files) = (0u64, 0u64);
    for entry in fs::read_dir(dir).into_iter().flatten().flatten() {
        // An entry removed between the listing and the stat is simply not counted.
        let Ok(meta) = entry.metadata() else { continue };
        if meta.is_dir() {
            let (b, f) = shm_usage(&entry.path());
            bytes += b as u64;
            files += f as u64;
        } else {
            // Blocks, not length: a segment's pages are only memory once touched.
            bytes += meta.blocks() * 512;
            files += 1;
        }
    }
    (bytes as f64, files as f64)
}

/// /dev/shm paths mapped by `pid`, added to `into`; false when the process is gone.
fn mapped_shm(pid: u32, into: &mut BTreeSet<String>) -> bool {
    let Ok(maps) = fs::read_to_string(format!("/proc/{pid}/maps")) else { return false };
    for line in maps.lines() {
        if let Some(at) = line.find("/dev/shm/") {
            into.insert(line[at..].trim_end_matches(" (deleted)").to_owned());
        }
    }
    true
}

fn sample(pids: &Pids, t_s: f64) -> Sample {
    let nan = |v: Option<f64>| v.unwrap_or(f64::NAN);
    let mut values = [f64::NAN; METRICS.len()];
    let mut mapped = BTreeSet::new();
    let mut any_mapped = false;
    for (i, pid) in pids.all().into_iter().enumerate() {
        let Some(pid) = pid else { continue };
        let (rss, hwm) = vm_kb(pid);
        values[i] = nan(rss);
        if i == 0 {
            values[3] = nan(hwm);
        }
        // Only while the process lives: a zombie still has /proc/PID but no fds or maps.
        if rss.is_some() {
            values[4 + i] = nan(fd_count(pid));
            any_mapped |= mapped_shm(pid, &mut mapped);
        }
    }
    let (bytes, files) = shm_usage(Path::new("/dev/shm"));
    values[7] = bytes;
    values[8] = files;
    values[9] = if any_mapped { mapped.len() as f64 } else { f64::NAN };
    let loop_running = values[1].is_finite() && values[2].is_finite();
    Sample { t_s, values, loop_running }
}

/// Least-squares slope of y on t, per second; None under 3 points or no spread in t.
fn slope(points: &[(f64, f64)]) -> Option<f64> {
    if points.len() < 3 {
        return None;
    }
    let n = points.len() as f64;
    let (mt, my) = points.iter().fold((0.0, 0.0), |(a, b), (t, y)| (a + t / n, b + y / n));
    let (sty, stt) = points.iter().fold((0.0, 0.0), |(a, b), (t, y)| (a + (t - mt) * (y - my), b + (t - mt).powi(2)));
    (stt > 0.0).then(|| sty / stt)
}

/// Per metric: the range over all samples and the trend over the fit window. Also returns
/// the span the predicted growth is taken over: launch to the loop's last sample.
fn summarise(samples: &[Sample]) -> (Vec<MetricSummary>, f64) {
    let span_s = samples.iter().filter(|s| s.loop_running).map(|s| s.t_s).fold(0.0, f64::max);
    let summaries = METRICS
        .iter()
        .enumerate()
        .map(|(i, m)| {
            let all: Vec<f64> = samples.iter().map(|s| s.values[i]).filter(|v| v.is_finite()).collect();
            let fit: Vec<(f64, f64)> = samples
                .iter()
                .filter(|s| s.t_s >= WARMUP_S && s.loop_running && s.values[i].is_finite())
                .map(|s| (s.t_s, s.values[i]))
                .collect();
            let mean = (!all.is_empty()).then(|| all.iter().sum::<f64>() / all.len() as f64);
            let per_s = slope(&fit);
            let bound = m.bound.abs.max(m.bound.rel_of_mean * mean.unwrap_or(0.0));
            let growth = per_s.map(|k| k * span_s);
            MetricSummary {
                metric: m.column,
                unit: m.unit,
                samples: all.len(),
                first: all.first().copied(),
                last: all.last().copied(),
                min: all.iter().copied().reduce(f64::min),
                max: all.iter().copied().reduce(f64::max),
                mean,
                slope_per_hour: per_s.map(|k| k * 3600.0),
                fit_samples: fit.len(),
                predicted_growth: growth,
                bound,
                bound_rule: m.bound.text,
                flat: growth.map(|g| g.abs() < bound),
            }
        })
        .collect();
    (summaries, span_s)
}

fn table(summaries: &[MetricSummary], facts: &Value, span_s: f64) -> String {
    let f = |v: Option<f64>| v.map_or_else(|| "-".to_owned(), |v| format!("{v:.0}"));
    // Rounding noise of the fit would print as "-0.0".
    let g =
        |v: Option<f64>| v.map_or_else(|| "-".to_owned(), |v| format!("{:+.1}", if v.abs() < 0.05 { 0.0 } else { v }));
    let mut out = format!(
        "{:<18} {:>5} {:>10} {:>10} {:>10} {:>10} {:>11} {:>11} {:>9} {:>5}\n",
        "metric", "unit", "first", "last", "min", "max", "slope/h", "growth", "bound", "flat"
    );
    for m in summaries {
        let _ = writeln!(
            out,
            "{:<18} {:>5} {:>10} {:>10} {:>10} {:>10} {:>11} {:>11} {:>9.0} {:>5}",
            m.metric,
            m.unit,
            f(m.first),
            f(m.last),
            f(m.min),
            f(m.max),
            g(m.slope_per_hour),
            g(m.predicted_growth),
            m.bound,
            m.flat.map_or("-", |b| if b { "yes" } else { "NO" })
        );
    }
    let _ = writeln!(
        out,
        "growth: slope x {span_s:.0} s (the loop's span). run: verdict {}, cycles {}, lost_samples {}, \
         deadline_misses {}, skipped_cycles {}, trips {}",
        facts["verdict"],
        facts["cycles"],
        facts["lost_samples"],
        facts["deadline_misses"],
        facts["skipped_cycles"],
        facts["trips"]
    );
    out
}

fn plot(path: &Path, samples: &[Sample], s: &SoakSettings) -> anyhow::Result<()> {
    let colors = [figures::BLUE, figures::RED, figures::GREEN];
    let series = |i: usize, label: &str, color, scale: f64| Series {
        label: label.to_owned(),
        color,
        points: samples.iter().map(|x| (x.t_s, x.values[i] / scale)).collect(),
    };
    let panels = [
        Panel {
            y_label: "RSS (MiB)".into(),
            series: ROLES.iter().enumerate().map(|(i, r)| series(i, r, colors[i], 1024.0)).collect(),
        },
        Panel {
            y_label: "open fds".into(),
            series: ROLES.iter().enumerate().map(|(i, r)| series(4 + i, r, colors[i], 1.0)).collect(),
        },
        Panel { y_label: "/dev/shm (MiB)".into(), series: vec![series(7, "all of /dev/shm", colors[0], 1048576.0)] },
    ];
    let title = format!("soak: {} s at {} Hz", s.duration_s, s.rate_hz);
    figures::time_panels(path, &title, "t (s)", &panels)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slope_of_a_line() {
        let points: Vec<(f64, f64)> = (0..10).map(|t| (f64::from(t), 3.0 + 2.0 * f64::from(t))).collect();
        assert!((slope(&points).unwrap() - 2.0).abs() < 1e-12);
        assert_eq!(slope(&points[..2]), None);
    }

    #[test]
    fn flat_and_growing() {
        let mk = |t: f64, rss: f64| Sample { t_s: t, values: [rss; METRICS.len()], loop_running: true };
        // 100 s of 10 MiB, 1 kB of noise: flat. Then 1 kB/s: 100 kB over the run, still
        // under 1 MiB: flat. 100 kB/s: 10 MB, not flat.
        let flat: Vec<Sample> = (0..100).map(|t| mk(f64::from(t), 10240.0 + f64::from(t % 2))).collect();
        assert_eq!(summarise(&flat).0[0].flat, Some(true));
        let slow: Vec<Sample> = (0..100).map(|t| mk(f64::from(t), 10240.0 + f64::from(t))).collect();
        assert_eq!(summarise(&slow).0[0].flat, Some(true));
        let leak: Vec<Sample> = (0..100).map(|t| mk(f64::from(t), 10240.0 + 100.0 * f64::from(t))).collect();
        let s = summarise(&leak).0;
        assert_eq!(s[0].flat, Some(false));
        assert!((s[0].slope_per_hour.unwrap() - 360_000.0).abs() < 1e-6);
    }
}
