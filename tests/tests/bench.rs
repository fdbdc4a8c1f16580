//! The bench binary end to end, on tiny counts: it is the mechanism under test here (real
//! processes, every transport, every table), not the figures, which live in bench.json.

use serde_json::Value;
use tests::{binary, scratch, serial};

fn bench(args: &[&str], out: &std::path::Path) -> Value {
    let result = std::process::Command::new(binary("bench")).args(args).arg("--out").arg(out).output().unwrap();
    assert!(result.status.success(), "{}", String::from_utf8_lossy(&result.stderr));
    serde_json::from_str(&std::fs::read_to_string(out.join("bench.json")).unwrap()).unwrap()
}

#[test]
fn round_trips_are_measured_for_every_transport_between_two_processes() {
    let _one_at_a_time = serial();
    let out = scratch("bench_round_trip");
    let report = bench(&["round-trip", "--round-trips", "300", "--warmup", "50"], &out);
    let rows = report["round_trip"].as_array().unwrap();
    let names: Vec<&str> = rows.iter().map(|r| r["transport"].as_str().unwrap()).collect();
    for t in ["iceoryx2-busy", "iceoryx2-event", "iceoryx2-bare", "udp-loopback", "unix-socket", "in-process"] {
        assert!(names.contains(&t), "{t} in {names:?}");
    }
    for r in rows {
        assert_eq!(r["count"], 300, "{r}");
        let p = |k: &str| r[k].as_u64().unwrap();
        assert!(p("p50_ns") > 0 && p("p50_ns") <= p("p99_ns") && p("p99_ns") <= p("max_ns"), "{r}");
    }
    let busy = rows.iter().find(|r| r["transport"] == "iceoryx2-busy").unwrap();
    assert_eq!(busy["ratio_to_iceoryx2_busy"], 1.0);
    let machine = &report["machine"];
    assert!(machine["cores"].as_u64().unwrap() >= 2 && !machine["kernel"].as_str().unwrap().is_empty());
    assert_eq!(report["settings"]["pinned"], true);
    let md = std::fs::read_to_string(out.join("bench.md")).unwrap();
    assert!(md.contains("| udp-loopback |") && md.contains("p50 / iceoryx2-busy"), "{md}");
    assert_eq!(&std::fs::read(out.join("round_trip.png")).unwrap()[1..4], b"PNG");
}

#[test]
fn the_payload_sweep_measures_every_size_by_every_transport_and_names_udps_limit() {
    let _one_at_a_time = serial();
    let out = scratch("bench_payload_sweep");
    let report = bench(&["payload-sweep", "--round-trips", "2000"], &out);
    let rows = report["payload_sweep"].as_array().unwrap();
    for t in ["iceoryx2-loan", "udp", "unix-stream", "in-process"] {
        let sizes: Vec<u64> =
            rows.iter().filter(|r| r["transport"] == t).map(|r| r["bytes"].as_u64().unwrap()).collect();
        assert_eq!(sizes, [128, 1024, 8192, 65_536, 262_144, 1_048_576, 4_194_304], "{t}");
    }
    for r in rows {
        let over_udp = r["transport"] == "udp" && r["bytes"].as_u64().unwrap() > 65_507;
        if over_udp {
            // No time where the transport cannot carry the payload in one datagram.
            assert!(r["p50_ns"].is_null() && r["note"].as_str().unwrap().contains("datagram limit"), "{r}");
        } else {
            let p = |k: &str| r[k].as_u64().unwrap();
            assert!(p("p50_ns") > 0 && p("p50_ns") <= p("p99_ns") && p("p99_ns") <= p("max_ns"), "{r}");
        }
    }
    assert_eq!(&std::fs::read(out.join("payload_sweep.png")).unwrap()[1..4], b"PNG");
}

#[test]
fn the_loop_part_pairs_each_full_run_with_the_timer_floor_at_its_rate() {
    let _one_at_a_time = serial();
    let out = scratch("bench_loop");
    let report = bench(&["loop", "--floor-seconds", "0.05", "--loop-seconds", "0.3"], &out);
    let floor = report["timer_floor"].as_array().unwrap();
    assert_eq!(floor.len(), 24, "3 methods x 4 rates x the other core idle or busy");
    for r in floor {
        let expected = (0.05 * r["rate_hz"].as_f64().unwrap()).ceil() as u64;
        assert_eq!(r["count"], expected, "one wake-up per period: {r}");
    }
    let runs = report["loop"].as_array().unwrap();
    assert_eq!(runs.len(), 8, "4 rates x 2 waits");
    for r in runs {
        assert!(r["cycles"].as_u64().unwrap() > 0, "{r}");
        assert!(std::path::Path::new(r["report"].as_str().unwrap()).exists(), "{r}");
        let load = if r["wait"] == "spin" { "busy" } else { "idle" };
        assert_eq!(r["floor_other_core"], load, "{r}");
        let ratio = r["jitter_p99_over_floor"].as_f64().unwrap();
        let expected = r["jitter_p99_ns"].as_f64().unwrap() / r["floor_p99_ns"].as_f64().unwrap().max(1.0);
        assert!((ratio - expected).abs() <= 1e-9 * expected.max(1.0), "{r}");
    }
    assert!(report["targets"].as_array().unwrap().iter().any(|t| t["target"].as_str().unwrap().contains("1 kHz loop")));
}

#[test]
fn bad_bench_flags_are_refused_before_anything_runs() {
    let out = scratch("bench_bad");
    for (flags, expect) in [
        (&["round-trip", "--echo-core", "1", "--measuring-core", "1"][..], "must differ"),
        (&["round-trip", "--echo-core", "999"][..], "--echo-core 999"),
        (&["loop", "--loop-seconds", "0"][..], "--loop-seconds"),
        (&["round-trip", "--transports", "carrier-pigeon"][..], "carrier-pigeon"),
    ] {
        let result = std::process::Command::new(binary("bench")).args(flags).arg("--out").arg(&out).output().unwrap();
        assert!(!result.status.success(), "{flags:?}");
        let stderr = String::from_utf8_lossy(&result.stderr);
        assert!(stderr.contains(expect), "{flags:?}: {stderr}");
    }
    assert!(!out.join("bench.json").exists());
}

#[test]
fn the_cross_host_rows_cross_a_veth_pair_into_another_namespace_and_leave_nothing_behind() {
    if !tests::privileged(&[], "the cross-host bench (network namespaces)") {
        return;
    }
    let _one_at_a_time = serial();
    let out = scratch("bench_cross_host");
    let json = out.join("cross.json");
    let result = std::process::Command::new(binary("bench"))
        .args(["cross-host", "--round-trips", "300", "--warmup", "30", "--json"])
        .arg(&json)
        .output()
        .unwrap();
    assert!(result.status.success(), "{}", String::from_utf8_lossy(&result.stderr));
    let report: Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let rows = report["rows"].as_array().unwrap();
    let seen: Vec<(&str, &str)> =
        rows.iter().map(|r| (r["path"].as_str().unwrap(), r["transport"].as_str().unwrap())).collect();
    for want in
        [("one host", "iceoryx2 (the contract)"), ("one host", "zenoh (tcp)"), ("veth", "udp"), ("veth", "zenoh (tcp)")]
    {
        assert!(seen.contains(&want), "{want:?} in {seen:?}");
    }
    for r in rows {
        assert_eq!(r["count"], 300, "{r}");
        let p = |k: &str| r[k].as_u64().unwrap();
        assert!(p("p50_ns") > 0 && p("p50_ns") <= p("p99_ns") && p("p99_ns") <= p("max_ns"), "{r}");
    }
    assert_eq!(rows[0]["ratio_to_iceoryx2_busy"], 1.0);
    // The namespace and the veth pair it made are gone.
    let netns = std::process::Command::new("ip").args(["netns", "list"]).output().unwrap();
    assert!(!String::from_utf8_lossy(&netns.stdout).contains("tlbench"), "{}", String::from_utf8_lossy(&netns.stdout));
    let links = std::process::Command::new("ip").args(["-o", "link"]).output().unwrap();
    assert!(!String::from_utf8_lossy(&links.stdout).contains("tlb"), "{}", String::from_utf8_lossy(&links.stdout));
}
