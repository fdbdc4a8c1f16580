//! The fuzz harness's kept corpus (fuzz/corpus/, the inputs cargo-fuzz found that reach new
//! code, minimised) replayed through the same bodies on stable, so that CI checks every one
//! of them without a nightly toolchain: each gives a valid result or one error.

use std::path::PathBuf;

use tests::workspace_root;

fn corpus(target: &str) -> Vec<PathBuf> {
    let dir = workspace_root().join("fuzz/corpus").join(target);
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.unwrap().path())
        .filter(|p| p.is_file())
        .collect();
    files.sort();
    files
}

fn replay(target: &str, at_least: usize, body: fn(&[u8])) {
    let files = corpus(target);
    assert!(files.len() >= at_least, "{target}: {} inputs in the corpus, expected {at_least} or more", files.len());
    for file in &files {
        let data = std::fs::read(file).unwrap();
        if std::panic::catch_unwind(|| body(&data)).is_err() {
            panic!("{target}: {} broke the property", file.display());
        }
    }
}

#[test]
fn every_scenario_in_the_corpus_loads_or_gets_one_error() {
    replay("scenario", 4, tests::fuzz::scenario);
}

#[test]
fn every_robot_in_the_corpus_loads_or_gets_one_error() {
    replay("robot", 1, tests::fuzz::robot);
}

#[test]
fn every_recording_in_the_corpus_gives_a_report_or_one_error() {
    replay("recording", 1, tests::fuzz::recording);
}

#[test]
fn every_kernel_page_in_the_corpus_decodes_without_a_panic() {
    replay("kernel_page", 1, tests::fuzz::kernel_page);
}

#[test]
fn a_real_page_of_sched_switches_decodes_in_time_order() {
    // Read off this project's VM (Linux 6.18) from a tracefs instance with sched_switch on.
    let page = std::fs::read(workspace_root().join("fuzz/corpus/kernel_page/sched-switch-cpu0")).unwrap();
    let events = tests::fuzz::decode_kernel_page(&page);
    assert!(events.len() >= 5, "{} events: {events:?}", events.len());
    assert!(events.windows(2).all(|w| w[0].t_ns <= w[1].t_ns), "{events:?}");
    for e in &events {
        let tightloop_kernel::RawKind::Switch { prev, next, .. } = e.kind else { panic!("{e:?}") };
        // The task leaving is the one the event was recorded in, and priorities are the kernel's 0-139.
        assert_eq!(prev.pid, e.common_pid, "{e:?}");
        assert!((0..140).contains(&prev.prio) && (0..140).contains(&next.prio), "{e:?}");
    }
}

#[test]
fn the_recording_that_hung_the_reader_now_ends_in_a_report_or_an_error() {
    // Found by the fuzz harness: a zstd chunk that ends before its stated size made mcap
    // 0.24's own decompression spin for ever (docs/fuzzing.md).
    let path = workspace_root().join("fuzz/corpus/recording/hang-zstd-chunk-shorter-than-stated");
    let data = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        tests::fuzz::recording(&data);
        let _ = tx.send(());
    });
    assert!(
        rx.recv_timeout(std::time::Duration::from_secs(30)).is_ok(),
        "the reader still hangs on {}",
        path.display()
    );
}

#[test]
fn every_crafted_recording_in_the_corpus_gives_a_bounded_report() {
    replay("crafted_recording", 3, tests::fuzz::crafted_recording);
}
