//! `cargo bench -p bench --bench step`: the compute budget's microbenchmarks alone.

use criterion::{criterion_group, criterion_main};

criterion_group!(benches, bench::compute::controller_step, bench::compute::plant_period);
criterion_main!(benches);
