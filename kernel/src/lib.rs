//! The kernel's own record of the loop's cores, read from tracefs while a run goes, and what
//! it says about a missed cycle.
//!
//! Three layers, each tested alone:
//! - [`decode_page`]: a page of a CPU's binary `trace_pipe_raw` into [`RawEvent`]s (the
//!   default reader), and [`parse`]: one line of the text `trace_pipe` into one;
//! - [`Digest`]: the raw events into a few compact [`KernelSample`]s (a loop task that waited
//!   to run and what ran instead, a timer that fired late, a long interrupt, a page fault), so
//!   that what the supervisor keeps and records stays small however busy the machine is;
//! - [`evidence`]: the samples of one episode's window summed into [`Evidence`].
//!
//! [`Tracer`] sets up a tracefs instance of its own for the run's cores and processes and
//! reads it on a thread of the supervisor, off the loop's path.

mod digest;
mod evidence;
mod parse;
mod raw;
mod sample;
mod tracer;

pub use digest::{Digest, LoopTask, IRQ_THRESHOLD_NS, WAIT_THRESHOLD_NS};
pub use evidence::{evidence, evidence_of, Evidence};
pub use parse::{parse, RawEvent, RawKind, SwitchTask};
pub use raw::{decode_page, Formats};
pub use sample::{Comm, KernelSample, Policy, Role, Task};
pub use tracer::{probe, tracefs_root, Finished, Reader, Setup, Status, Tap, Tracer};
