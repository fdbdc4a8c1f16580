//! run.mcap bytes, mutated, into `tightloop report`'s rebuild: the property is one error or a
//! valid report, never a panic, and no files left where the rebuild would have written. The
//! recording is a real one, of a short lockstep run through the real processes.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use proptest::prelude::*;
use tests::{prefix, scratch, serial, tightloop};

/// A real run's recording, made once for all the cases.
fn recording() -> &'static [u8] {
    static BYTES: OnceLock<Vec<u8>> = OnceLock::new();
    BYTES.get_or_init(|| {
        let _guard = serial();
        let out = scratch("recordings_source");
        let output = tightloop()
            .args(["run", "--lockstep", "--duration", "0.3", "--quiet", "--prefix", &prefix("recordings"), "--out"])
            .arg(&out)
            .output()
            .unwrap();
        assert!(matches!(output.status.code(), Some(0 | 2)), "{}", String::from_utf8_lossy(&output.stderr));
        std::fs::read(out.join("run.mcap")).unwrap()
    })
}

#[derive(Debug, Clone)]
enum Damage {
    /// Cut the file at this share of its length (a killed writer, a full disk).
    Truncate(f64),
    /// Flip the bits of `mask` in one byte (a bad disk, a bad copy).
    Flip(f64, u8),
    /// Overwrite a run of bytes with one value.
    Smear(f64, usize, u8),
    /// Glue garbage to the end.
    Append(Vec<u8>),
}

fn damage() -> impl Strategy<Value = Damage> {
    prop_oneof![
        (0.0..1.0f64).prop_map(Damage::Truncate),
        (0.0..1.0f64, 1..=255u8).prop_map(|(at, m)| Damage::Flip(at, m)),
        (0.0..1.0f64, 1..512usize, any::<u8>()).prop_map(|(at, n, b)| Damage::Smear(at, n, b)),
        proptest::collection::vec(any::<u8>(), 1..64).prop_map(Damage::Append),
    ]
}

fn apply(bytes: &[u8], d: &Damage) -> Vec<u8> {
    let at = |share: f64| ((bytes.len() as f64 * share) as usize).min(bytes.len().saturating_sub(1));
    let mut out = bytes.to_vec();
    match d {
        Damage::Truncate(share) => out.truncate(at(*share)),
        Damage::Flip(share, mask) => out[at(*share)] ^= mask,
        Damage::Smear(share, n, b) => {
            let from = at(*share);
            let to = (from + n).min(out.len());
            out[from..to].fill(*b);
        }
        Damage::Append(tail) => out.extend_from_slice(tail),
    }
    out
}

fn files_in(dir: &Path) -> Vec<PathBuf> {
    std::fs::read_dir(dir).into_iter().flatten().flatten().map(|e| e.path()).collect()
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn a_damaged_recording_gives_one_error_or_a_report(damages in proptest::collection::vec(damage(), 1..3)) {
        let mut bytes = recording().to_vec();
        for d in &damages {
            bytes = apply(&bytes, d);
        }
        let dir = scratch("recordings_damaged");
        std::fs::write(dir.join("run.mcap"), &bytes).unwrap();
        let out = scratch("recordings_damaged_out").join("report");
        let _ = std::fs::remove_dir_all(&out);
        match tightloop_run::rebuild::rebuild(&dir, Some(&out)) {
            Ok(report) => {
                // Recovered or intact: a report of the cycles it holds, saying which.
                prop_assert!(out.join("report.json").exists());
                let truncated = report["recording"]["truncated"].as_bool();
                prop_assert!(truncated.is_some(), "{}", report["recording"]);
                if truncated == Some(true) {
                    prop_assert_eq!(&report["verdict"], "fail");
                }
            }
            Err(e) => {
                let text = format!("{e:#}");
                prop_assert!(!text.is_empty() && text.lines().count() < 10, "{text}");
                prop_assert!(!out.exists() || files_in(&out).is_empty(), "files left: {:?}", files_in(&out));
            }
        }
    }
}

/// A state's crafted k step and `skipped_before`: small, near the buffers' allowance, or huge.
fn crafted_state() -> impl Strategy<Value = (u64, u32)> {
    let step = prop_oneof![0..4u64, 16_000..17_000u64, 1_000_000..2_000_000u64, any::<u64>()];
    let skipped = prop_oneof![Just(0u32), 0..20_000u32, any::<u32>()];
    (step, skipped)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, failure_persistence: None, ..ProptestConfig::default() })]

    /// Stamps and counters crafted in a valid recording of 10^10 planned cycles: the report
    /// stays within what the states can account for, and names the field it refused.
    #[test]
    fn a_recording_with_crafted_stamps_gives_a_bounded_report(states in proptest::collection::vec(crafted_state(), 1..40)) {
        let bytes: Vec<u8> = states.iter().flat_map(|(step, skipped)| {
            step.to_le_bytes().into_iter().chain(skipped.to_le_bytes())
        }).collect();
        tests::fuzz::crafted_recording(&bytes);
    }
}
