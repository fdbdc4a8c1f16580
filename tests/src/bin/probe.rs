//! A probe for the isolation test: tries to open a run's state service under a prefix and
//! read its samples for a while, and prints what it got as one JSON line. Run as another user,
//! it must get nothing.

use std::time::{Duration, Instant};

use tightloop::contract;

fn main() {
    let mut args = std::env::args().skip(1);
    let prefix = args.next().unwrap_or_else(|| "tightloop".into());
    let seconds: f64 = args.next().and_then(|s| s.parse().ok()).unwrap_or(0.5);
    contract::quiet_logs();
    type Got = (u64, Option<u64>, Option<u64>);
    let result = (|| -> Result<Got, Box<dyn std::error::Error>> {
        let node = contract::node("probe")?;
        let sub = contract::ports::state_subscriber(&node, &prefix)?;
        let (mut n, mut first, mut last) = (0u64, None, None);
        let until = Instant::now() + Duration::from_secs_f64(seconds);
        while Instant::now() < until {
            while let Some(s) = sub.receive()? {
                n += 1;
                first.get_or_insert(s.k);
                last = Some(s.k);
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        Ok((n, first, last))
    })();
    match result {
        Ok((n, first, last)) => {
            let k = |v: Option<u64>| v.map_or("null".to_owned(), |k| k.to_string());
            println!("{{\"opened\": true, \"samples\": {n}, \"first_k\": {}, \"last_k\": {}}}", k(first), k(last))
        }
        Err(e) => println!("{{\"opened\": false, \"error\": {:?}}}", e.to_string()),
    }
}
