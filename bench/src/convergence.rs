//! `bench convergence DIR`: the campaign of bench/convergence/run.sh summarised. For each rate
//! and law, the best objective of every seed's search (same CPU budget per law), the curve of
//! the best so far against the evaluations, the gains the best left on a bound of the box,
//! and the settled RMSE of each seed's tuned law per case and joint, at the shipped
//! integrator. The laws are ranked by the medians over seeds, and the ranking is tested with
//! an exact two-sided Mann-Whitney U test (no assumption on the distributions).

use std::path::Path;

use anyhow::{bail, Context};
use figures::{Panel, Series, BLUE, RED};
use serde_json::{json, Value};

const LAWS: [&str; 2] = ["nftsmc", "anftsmc"];

/// One seed's search of one law.
struct Search {
    seed: u64,
    best: f64,
    start: f64,
    evaluated: u64,
    cpu_s: f64,
    on_bound: Vec<String>,
    /// (case, [rmse joint 1, joint 2]) of the tuned law, at the scenarios' own integrator.
    rmse: Vec<(u64, [f64; 2])>,
    /// Best objective so far after each evaluation.
    curve: Vec<f64>,
}

fn load(dir: &Path, law: &str) -> anyhow::Result<Search> {
    let text =
        std::fs::read_to_string(dir.join("tune.json")).with_context(|| format!("{}/tune.json", dir.display()))?;
    let tune: Value = serde_json::from_str(&text).with_context(|| format!("{}/tune.json", dir.display()))?;
    let search = &tune["searches"][0];
    if search["law"] != law {
        bail!("{}: a search of {} where {law} was expected", dir.display(), search["law"]);
    }
    let number = |v: &Value, what: &str| v.as_f64().with_context(|| format!("{}: no {what}", dir.display()));
    let rmse = tune["study"]
        .as_array()
        .into_iter()
        .flatten()
        .filter(|f| f["law"] == law)
        .filter_map(|f| Some((f["case"].as_u64()?, [f["rmse_settled"][0].as_f64()?, f["rmse_settled"][1].as_f64()?])))
        .collect();
    let csv = std::fs::read_to_string(dir.join(format!("evaluations_{law}.csv")))
        .with_context(|| format!("{}/evaluations_{law}.csv", dir.display()))?;
    let mut curve = Vec::new();
    let mut best = f64::INFINITY;
    for line in csv.lines().skip(1) {
        let objective: f64 = line.split(',').nth(2).and_then(|v| v.parse().ok()).context("an evaluation line")?;
        best = best.min(objective);
        curve.push(best);
    }
    Ok(Search {
        seed: tune["seed"].as_u64().unwrap_or(0),
        best: number(&search["best"]["objective"], "best objective")?,
        start: number(&search["start"]["objective"], "start objective")?,
        evaluated: search["evaluated"].as_u64().unwrap_or(curve.len() as u64),
        cpu_s: number(&search["cpu_s"], "cpu_s")?,
        on_bound: search["best_on_bound"]
            .as_array()
            .into_iter()
            .flatten()
            .filter_map(|v| v.as_str().map(str::to_owned))
            .collect(),
        rmse,
        curve,
    })
}

fn median(v: &[f64]) -> f64 {
    let mut s: Vec<f64> = v.to_vec();
    s.sort_by(f64::total_cmp);
    match s.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => s[n / 2],
        n => 0.5 * (s[n / 2 - 1] + s[n / 2]),
    }
}

/// The exact two-sided p-value of the Mann-Whitney U test of `a` against `b` (ties count
/// one half), by enumerating every split of the pooled values: fine for the few seeds here.
pub fn mann_whitney_p(a: &[f64], b: &[f64]) -> f64 {
    let u = |x: &[f64], y: &[f64]| -> f64 {
        x.iter()
            .map(|xi| {
                y.iter()
                    .map(|yj| {
                        if xi < yj {
                            1.0
                        } else if xi == yj {
                            0.5
                        } else {
                            0.0
                        }
                    })
                    .sum::<f64>()
            })
            .sum()
    };
    let (n1, n2) = (a.len(), b.len());
    if n1 == 0 || n2 == 0 || n1 + n2 > 20 {
        return f64::NAN;
    }
    let mean = (n1 * n2) as f64 / 2.0;
    let observed = (u(a, b) - mean).abs();
    let pooled: Vec<f64> = a.iter().chain(b).copied().collect();
    let (mut extreme, mut total) = (0u64, 0u64);
    for mask in 0u32..(1 << pooled.len()) {
        if mask.count_ones() as usize != n1 {
            continue;
        }
        let (x, y): (Vec<f64>, Vec<f64>) = {
            let (mut x, mut y) = (Vec::new(), Vec::new());
            for (i, v) in pooled.iter().enumerate() {
                if mask & (1 << i) != 0 {
                    x.push(*v)
                } else {
                    y.push(*v)
                }
            }
            (x, y)
        };
        total += 1;
        if (u(&x, &y) - mean).abs() >= observed - 1e-9 {
            extreme += 1;
        }
    }
    extreme as f64 / total as f64
}

/// Summarises every rate found under `dir`; writes the JSON and one figure per rate.
pub fn run(dir: &Path, json_out: &Path, figures_dir: &Path) -> anyhow::Result<Value> {
    let mut rates = Vec::new();
    for rate in [1000u32, 10000] {
        let rate_dir = dir.join(rate.to_string());
        if !rate_dir.is_dir() {
            continue;
        }
        let mut laws = serde_json::Map::new();
        let mut by_law: Vec<Vec<Search>> = Vec::new();
        for law in LAWS {
            let mut searches = Vec::new();
            for seed in 1..=64u64 {
                let d = rate_dir.join(format!("{law}-seed{seed}"));
                if d.join("tune.json").is_file() {
                    searches.push(load(&d, law)?);
                }
            }
            by_law.push(searches);
        }
        let seeds = by_law[0].len().min(by_law[1].len());
        if seeds == 0 {
            continue;
        }
        // Only seeds both laws have finished, so that the comparison is like for like.
        for s in &mut by_law {
            s.truncate(seeds);
        }
        for (law, searches) in LAWS.iter().zip(&by_law) {
            let best: Vec<f64> = searches.iter().map(|s| s.best).collect();
            // Convergence: how much the best improved over the second half of each search.
            let late_gain: Vec<f64> = searches
                .iter()
                .map(|s| {
                    let half = s.curve.get(s.curve.len() / 2).copied().unwrap_or(f64::NAN);
                    (half - s.best) / s.best
                })
                .collect();
            let mut cases = serde_json::Map::new();
            for case in 1..=3u64 {
                let per_seed: Vec<[f64; 2]> =
                    searches.iter().filter_map(|s| s.rmse.iter().find(|(c, _)| *c == case).map(|(_, r)| *r)).collect();
                let joint = |j: usize| per_seed.iter().map(|r| r[j]).collect::<Vec<_>>();
                cases.insert(
                    case.to_string(),
                    json!({"rmse_settled_median": [median(&joint(0)), median(&joint(1))],
                        "rmse_settled_per_seed": per_seed}),
                );
            }
            laws.insert(
                (*law).to_owned(),
                json!({
                    "seeds": searches.iter().map(|s| s.seed).collect::<Vec<_>>(),
                    "best_objective": best,
                    "best_objective_median": median(&best),
                    "best_objective_min": best.iter().copied().fold(f64::INFINITY, f64::min),
                    "best_objective_max": best.iter().copied().fold(f64::NEG_INFINITY, f64::max),
                    "start_objective": searches.first().map(|s| s.start),
                    "evaluated": searches.iter().map(|s| s.evaluated).collect::<Vec<_>>(),
                    "cpu_s": searches.iter().map(|s| s.cpu_s).collect::<Vec<_>>(),
                    "improvement_over_second_half": late_gain,
                    "best_on_bound": searches.iter().map(|s| s.on_bound.clone()).collect::<Vec<_>>(),
                    "per_case": cases,
                }),
            );
        }
        let best = |i: usize| by_law[i].iter().map(|s| s.best).collect::<Vec<f64>>();
        let p_objective = mann_whitney_p(&best(0), &best(1));
        // The paper's claim, case by case: ANFTSMC's median settled RMSE (mean of the joints)
        // at or below NFTSMC's, and the margin as the paper computes it.
        let mut claim = Vec::new();
        for case in 1..=3u64 {
            let mean_rmse = |i: usize| {
                by_law[i]
                    .iter()
                    .filter_map(|s| s.rmse.iter().find(|(c, _)| *c == case).map(|(_, r)| 0.5 * (r[0] + r[1])))
                    .collect::<Vec<f64>>()
            };
            let (n, a) = (mean_rmse(0), mean_rmse(1));
            let joint = |i: usize, j: usize| {
                median(
                    &by_law[i]
                        .iter()
                        .filter_map(|s| s.rmse.iter().find(|(c, _)| *c == case).map(|(_, r)| r[j]))
                        .collect::<Vec<f64>>(),
                )
            };
            claim.push(json!({
                "case": case,
                "nftsmc_median": median(&n),
                "anftsmc_median": median(&a),
                "anftsmc_margin": 1.0 - median(&a) / median(&n),
                "anftsmc_at_or_below": median(&a) <= median(&n),
                "p_value": mann_whitney_p(&n, &a),
                "joint_margins": [1.0 - joint(1, 0) / joint(0, 0), 1.0 - joint(1, 1) / joint(0, 1)],
            }));
        }
        let figure = figures_dir.join(format!("convergence-{}khz.png", rate / 1000));
        let mut series = Vec::new();
        for (law, searches) in LAWS.iter().zip(&by_law) {
            for s in searches {
                series.push(Series {
                    label: format!("{} seed {}", law.to_uppercase(), s.seed),
                    color: if *law == "nftsmc" { BLUE } else { RED },
                    points: s.curve.iter().enumerate().map(|(i, v)| ((i + 1) as f64, v.log10())).collect(),
                });
            }
        }
        figures::time_panels(
            &figure,
            &format!("Best objective so far, {} kHz, same CPU budget per law (blue NFTSMC, red ANFTSMC)", rate / 1000),
            "evaluations",
            &[Panel { y_label: "log10 J (rad)".into(), series }],
        )?;
        rates.push(json!({
            "rate_hz": rate,
            "seeds": seeds,
            "laws": laws,
            "objective_p_value": p_objective,
            "claim": claim,
            "figure": figure,
        }));
    }
    if rates.is_empty() {
        bail!("{}: no finished searches (run bench/convergence/run.sh first)", dir.display());
    }
    let report = json!({"source": dir, "rates": rates});
    std::fs::write(json_out, serde_json::to_string_pretty(&report)? + "\n")
        .with_context(|| format!("writing {}", json_out.display()))?;
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mann_whitney_matches_its_exact_values() {
        // Complete separation of 5 and 5: 2 of the 252 splits are as extreme.
        let p = mann_whitney_p(&[1.0, 2.0, 3.0, 4.0, 5.0], &[6.0, 7.0, 8.0, 9.0, 10.0]);
        assert!((p - 2.0 / 252.0).abs() < 1e-12, "{p}");
        // Identical samples: nothing is more extreme than no difference at all.
        assert!((mann_whitney_p(&[1.0, 2.0], &[1.0, 2.0]) - 1.0).abs() < 1e-12);
        assert!((median(&[3.0, 1.0, 2.0]) - 2.0).abs() < 1e-12 && (median(&[4.0, 1.0, 2.0, 3.0]) - 2.5).abs() < 1e-12);
    }
}
