//! The event log of a loop process: `tracing` events as JSON lines on stderr, which the
//! supervisor gathers into the run's events.jsonl (and shows warnings of as they come). The
//! filter is `RUST_LOG`'s (default `info`).

use tracing_subscriber::EnvFilter;

/// Installs the JSON event log for this process (once; later calls do nothing).
pub fn init() {
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    let _ = tracing_subscriber::fmt()
        .json()
        .flatten_event(true)
        .with_current_span(false)
        .with_target(false)
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .try_init();
}
