//! run.mcap: the run for Foxglove and PlotJuggler. Channels `/state`, `/torque`,
//! `/telemetry` and `/events`, JSON-encoded with JSON schemas, stamped with the samples' own
//! CLOCK_MONOTONIC times.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::Path;

use anyhow::Context;
use serde_json::{json, Value};
use tightloop::contract::{StateSample, Telemetry};

fn schema(properties: &[(&str, &str)]) -> Vec<u8> {
    let props: serde_json::Map<String, Value> = properties
        .iter()
        .map(|(name, kind)| {
            let s = match *kind {
                "pair" => json!({"type": "array", "items": {"type": "number"}, "minItems": 2, "maxItems": 2}),
                other => json!({"type": other}),
            };
            ((*name).to_owned(), s)
        })
        .collect();
    serde_json::to_vec(&json!({"type": "object", "properties": props})).unwrap_or_default()
}

/// Writes the recorded states and telemetry and the event log.
pub fn write(
    path: &Path,
    states: &[Option<StateSample>],
    telemetry: &[Option<Telemetry>],
    events: &[Value],
) -> anyhow::Result<()> {
    let file = File::create(path).with_context(|| format!("creating {}", path.display()))?;
    let options = mcap::WriteOptions::new().compression(None).profile("");
    let mut w = options.create(BufWriter::new(file)).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    let m = |e: mcap::McapError| anyhow::anyhow!("{}: {e}", path.display());
    let no_meta = BTreeMap::new();
    let state_schema = w
        .add_schema(
            "tightloop.StateSample",
            "jsonschema",
            &schema(&[
                ("k", "integer"),
                ("t", "number"),
                ("q", "pair"),
                ("dq", "pair"),
                ("tau_applied", "pair"),
                ("misses", "integer"),
                ("skipped", "integer"),
                ("flags", "integer"),
                ("case", "integer"),
                ("lateness_us", "number"),
            ]),
        )
        .map_err(m)?;
    let torque_schema = w
        .add_schema(
            "tightloop.TorqueSample",
            "jsonschema",
            &schema(&[("k", "integer"), ("t", "number"), ("tau", "pair"), ("flags", "integer")]),
        )
        .map_err(m)?;
    let telemetry_schema = w
        .add_schema(
            "tightloop.Telemetry",
            "jsonschema",
            &schema(&[
                ("k", "integer"),
                ("t", "number"),
                ("q_a", "pair"),
                ("s", "pair"),
                ("adaptive_bound", "pair"),
                ("kp_hat", "pair"),
                ("kd_hat", "pair"),
                ("compute_us", "number"),
            ]),
        )
        .map_err(m)?;
    let event_schema = w
        .add_schema("tightloop.Event", "jsonschema", &schema(&[("event", "string"), ("process", "string")]))
        .map_err(m)?;
    let state_ch = w.add_channel(state_schema, "/state", "json", &no_meta).map_err(m)?;
    let torque_ch = w.add_channel(torque_schema, "/torque", "json", &no_meta).map_err(m)?;
    let telemetry_ch = w.add_channel(telemetry_schema, "/telemetry", "json", &no_meta).map_err(m)?;
    let event_ch = w.add_channel(event_schema, "/events", "json", &no_meta).map_err(m)?;
    // Times relative to the first state, in s, for the plots; log times are the stamps.
    let origin = states.iter().flatten().map(|s| s.published_ns).next().unwrap_or(0);
    let t = |ns: u64| ns.saturating_sub(origin) as f64 / 1e9;
    let put = |w: &mut mcap::Writer<BufWriter<File>>, channel_id: u16, sequence: u32, at: u64, v: &Value| {
        let header = mcap::records::MessageHeader { channel_id, sequence, log_time: at, publish_time: at };
        w.write_to_known_channel(&header, &serde_json::to_vec(v).unwrap_or_default())
    };
    for s in states.iter().flatten() {
        let v = json!({"k": s.k, "t": t(s.published_ns), "q": s.q, "dq": s.dq, "tau_applied": s.tau_applied,
            "misses": s.misses, "skipped": s.skipped, "flags": s.flags, "case": s.case,
            "lateness_us": s.start_ns.saturating_sub(s.ideal_ns) as f64 / 1e3 * f64::from(u8::from(s.ideal_ns > 0))});
        put(&mut w, state_ch, s.k as u32, s.published_ns, &v).map_err(m)?;
    }
    for x in telemetry.iter().flatten() {
        let torque = json!({"k": x.k, "t": t(x.sent_ns), "tau": x.tau, "flags": x.flags});
        put(&mut w, torque_ch, x.k as u32, x.sent_ns, &torque).map_err(m)?;
        let v = json!({"k": x.k, "t": t(x.sent_ns), "q_a": x.q_a, "s": x.s, "adaptive_bound": x.adaptive_bound,
            "kp_hat": x.kp_hat, "kd_hat": x.kd_hat, "compute_us": x.compute_ns as f64 / 1e3});
        put(&mut w, telemetry_ch, x.k as u32, x.sent_ns, &v).map_err(m)?;
    }
    for (n, e) in events.iter().enumerate() {
        put(&mut w, event_ch, n as u32, e["t_ns"].as_u64().unwrap_or(0), e).map_err(m)?;
    }
    w.finish().map_err(m)?;
    Ok(())
}
