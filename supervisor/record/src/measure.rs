//! Timing statistics shared by the run and the doctor: one histogram layout, its percentiles,
//! and durations written for people.

use hdrhistogram::Histogram;
use serde::Serialize;

/// A histogram of ns: 1 ns to 600 s, 3 significant digits.
pub fn histogram() -> Histogram<u64> {
    // 1 ns to 600 s, 3 significant digits: no timing this service can see is out of range.
    Histogram::new_with_bounds(1, 600_000_000_000, 3).expect("valid histogram bounds")
}

/// A percentile summary of one timing, ns.
#[derive(Debug, Clone, Serialize)]
pub struct Percentiles {
    pub count: u64,
    pub p50: u64,
    pub p90: u64,
    pub p99: u64,
    pub p999: u64,
    pub max: u64,
}

pub fn percentiles(h: &Histogram<u64>) -> Percentiles {
    Percentiles {
        count: h.len(),
        p50: h.value_at_quantile(0.5),
        p90: h.value_at_quantile(0.9),
        p99: h.value_at_quantile(0.99),
        p999: h.value_at_quantile(0.999),
        max: h.max(),
    }
}

/// A duration for people: ns, µs or ms with one decimal.
pub fn fmt_ns(ns: u64) -> String {
    if ns >= 1_000_000 {
        format!("{:.1} ms", ns as f64 / 1e6)
    } else if ns >= 1_000 {
        format!("{:.1} µs", ns as f64 / 1e3)
    } else {
        format!("{ns} ns")
    }
}
