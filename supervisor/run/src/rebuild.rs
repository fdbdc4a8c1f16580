//! `tightloop report DIR`: the report rebuilt from a run's recording (run.mcap), through the
//! accounting of this tightloop, so that an old run can be re-analysed with a newer one. The
//! files are made in a scratch folder and moved into place only when the whole recording
//! has been read: a recording of another version gets one error and leaves the folder as it
//! was. A recording cut off (the supervisor killed, the disk full) is recovered: the report
//! covers every cycle it holds and says `recording.truncated`. What the recording claims is
//! bounded by what it holds (the analysis refuses states that claim more cycles before them
//! than the run can account for), and an interrupt removes the scratch folder.

use std::fs;
use std::path::{Path, PathBuf};

use anyhow::Context;
use serde_json::Value;

use crate::analysis::Analysis;
use crate::recording;
use crate::report::{self, RunHeader};

/// The files `report` makes, all of them derived from the recording.
pub const FILES: [&str; 9] = [
    "report.json",
    "trace.csv",
    "outcomes.csv",
    "jitter.hgrm",
    "latency.hgrm",
    "compute.hgrm",
    "jitter.png",
    "timeline.png",
    "tracking.png",
];

/// Rebuilds the report of the run in `dir` into `out` (the run folder itself by default).
pub fn rebuild(dir: &Path, out: Option<&Path>) -> anyhow::Result<Value> {
    // Checked before OUT is made: by default OUT is DIR, and a mistyped DIR must not appear.
    if !dir.is_dir() {
        anyhow::bail!("{}: no such run folder", dir.display());
    }
    let out = out.unwrap_or(dir);
    // A folder made for the rebuild goes again if the rebuild fails.
    let made = !out.exists();
    fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let scratch: PathBuf = out.join(format!(".report-{}", std::process::id()));
    fs::create_dir_all(&scratch).with_context(|| format!("creating {}", scratch.display()))?;
    let result = rebuild_into(dir, &scratch).and_then(|report| {
        for name in FILES {
            fs::rename(scratch.join(name), out.join(name))
                .with_context(|| format!("moving {name} into {} (the files before it were replaced)", out.display()))?;
        }
        Ok(report)
    });
    let _ = fs::remove_dir_all(&scratch);
    if result.is_err() && made {
        let _ = fs::remove_dir(out);
    }
    result
}

fn rebuild_into(dir: &Path, scratch: &Path) -> anyhow::Result<Value> {
    let (run, analysed, report) = analyse(dir, scratch)?;
    report::write_files(scratch, &run, &analysed, &report)?;
    Ok(report)
}

/// The report of the recording in `dir`, without its figures: what `rebuild` reads and
/// accounts, for the fuzz harness (the analysis writes its tables into `scratch`).
pub fn report_of(dir: &Path, scratch: &Path) -> anyhow::Result<Value> {
    Ok(analyse(dir, scratch)?.2)
}

fn analyse(dir: &Path, scratch: &Path) -> anyhow::Result<(RunHeader, crate::analysis::Analysed, Value)> {
    // The header is the recording's first message; the analysis starts once it is read.
    let state: std::cell::RefCell<Option<(RunHeader, Analysis)>> = std::cell::RefCell::new(None);
    let recording = recording::read_with_header(
        dir,
        |header| {
            let h = RunHeader::from_json(header)?;
            let mut analysis = Analysis::new(&h.scenario, scratch)?;
            if let Some(cores) = h.kernel_cores {
                analysis.expect_kernel_record(cores);
            }
            *state.borrow_mut() = Some((h, analysis));
            Ok(())
        },
        |item| match state.borrow_mut().as_mut() {
            // Ctrl-C ends the rebuild here, and `rebuild` removes what it made.
            _ if tightloop::contract::signals::requested() => anyhow::bail!("interrupted: nothing was written"),
            Some((_, analysis)) => analysis.push(&item),
            None => anyhow::bail!("{}: samples before the recording's /run header", dir.display()),
        },
    )?;
    let Some((run, analysis)) = state.into_inner() else {
        anyhow::bail!("{}: the recording has no /run header", dir.display());
    };
    let analysed = analysis.finish()?;
    let report = report::assemble(&run, &recording.end, &analysed)?;
    Ok((run, analysed, report))
}
