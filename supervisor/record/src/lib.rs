//! What the supervised run and the study both write and read: one cycle's record, trace.csv,
//! the paper's performance indices over a run, the timing statistics, and replay (a recorded
//! run's states fed through the controller again, bit for bit).

pub mod cycle;
pub mod indices;
pub mod measure;
pub mod replay;
pub mod trace;

pub use cycle::CycleRecord;
