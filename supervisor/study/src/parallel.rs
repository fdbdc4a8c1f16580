//! Lockstep simulations are independent and CPU-bound: run them on every core.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

/// `f` over `items` on up to `available_parallelism` threads; results in the items' order,
/// so that the outcome does not depend on scheduling.
pub fn map<T: Sync, R: Send>(items: &[T], f: impl Fn(&T) -> R + Sync) -> Vec<R> {
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<Option<R>>> = Mutex::new((0..items.len()).map(|_| None).collect());
    let workers = std::thread::available_parallelism().map_or(1, |n| n.get()).min(items.len());
    std::thread::scope(|scope| {
        for _ in 0..workers {
            scope.spawn(|| loop {
                let n = next.fetch_add(1, Ordering::Relaxed);
                let Some(item) = items.get(n) else { break };
                let result = f(item);
                results.lock().unwrap_or_else(|p| p.into_inner())[n] = Some(result);
            });
        }
    });
    // Every index below items.len() was claimed by exactly one worker, and a worker that
    // panics propagates the panic out of the scope, so every slot is filled here.
    results.into_inner().unwrap_or_else(|p| p.into_inner()).into_iter().flatten().collect()
}
