//! Benchmarks of tightloop. The criterion microbenchmarks are in `benches/`.
