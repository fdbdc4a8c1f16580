//! Gain presets: TOML files with both laws' gains. `paper` is Table 1 verbatim; `tuned-1khz`
//! and `tuned-10khz` come from `tightloop tune` on the default robot, with the record of how.

use std::path::Path;

use serde::{Deserialize, Serialize};
use tightloop::config::{from_toml_file, from_toml_str, ConfigError, Validate};
use tightloop::LawKind;

use crate::anftsmc::AnftsmcGains;
use crate::nftsmc::NftsmcGains;

/// Presets shipped with the binary, by name.
pub const SHIPPED_PRESETS: [(&str, &str); 3] = [
    ("paper", include_str!("../presets/paper.toml")),
    ("tuned-1khz", include_str!("../presets/tuned-1khz.toml")),
    ("tuned-10khz", include_str!("../presets/tuned-10khz.toml")),
];

/// The rates the tuned presets were tuned at, and their names.
pub const TUNED_PRESETS: [(u32, &str); 2] = [(1_000, "tuned-1khz"), (10_000, "tuned-10khz")];

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Preset {
    pub name: String,
    pub nftsmc: NftsmcGains,
    pub anftsmc: AnftsmcGains,
    /// How a tuned preset was found and the study figures it was shipped with.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub provenance: Option<Provenance>,
}

/// The record of a tuning run, kept in the preset it produced.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Provenance {
    /// The command that produced the preset.
    pub command: String,
    pub rate_hz: u32,
    /// Seconds per simulation.
    pub duration_s: f64,
    pub budget: usize,
    pub seed: u64,
    /// The cases the objective averaged over.
    pub cases: Vec<u8>,
    /// The study (lockstep, shipped cases, `rate_hz`) with this preset, as shipped.
    pub study: Vec<ShippedFigure>,
}

/// One study run's figures, as recorded when the preset was shipped.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ShippedFigure {
    pub case: u8,
    pub law: LawKind,
    /// Settled RMSE per joint, rad.
    pub rmse_settled: [f64; 2],
    pub clamped_cycles: u64,
}

impl Validate for Preset {
    fn validate(&self) -> Result<(), ConfigError> {
        self.nftsmc.validate()?;
        self.anftsmc.validate()
    }
}

impl Preset {
    /// A shipped preset by name, or a preset file when `name_or_path` ends in `.toml`.
    /// `tuned` names the tuned preset nearest to `rate_hz` on a log scale (1 kHz up to
    /// 3.16 kHz, 10 kHz above).
    pub fn load(name_or_path: &str, rate_hz: u32) -> Result<Self, ConfigError> {
        if name_or_path.ends_with(".toml") {
            return from_toml_file(Path::new(name_or_path));
        }
        let name = if name_or_path == "tuned" { Self::tuned_for(rate_hz) } else { name_or_path };
        let (_, text) = SHIPPED_PRESETS.iter().find(|(n, _)| *n == name).ok_or_else(|| ConfigError::Unknown {
            kind: "preset",
            name: name_or_path.to_owned(),
            known: String::from("tuned (the one for the rate), ")
                + &SHIPPED_PRESETS.iter().map(|(n, _)| *n).collect::<Vec<_>>().join(", ")
                + ", or a path to a .toml file",
        })?;
        from_toml_str(text, &format!("preset `{name}`"))
    }

    /// The name of the tuned preset whose rate is nearest to `rate_hz` in ratio.
    pub fn tuned_for(rate_hz: u32) -> &'static str {
        let distance = |tuned: u32| (f64::from(rate_hz.max(1)) / f64::from(tuned)).ln().abs();
        TUNED_PRESETS
            .iter()
            .min_by(|a, b| distance(a.0).total_cmp(&distance(b.0)))
            .map_or("tuned-1khz", |(_, name)| *name)
    }
}
