//! Gain presets: TOML files with both laws' gains. `paper` is Table 1 verbatim.

use std::path::Path;

use serde::{Deserialize, Serialize};
use tightloop::config::{from_toml_file, from_toml_str, ConfigError, Validate};

use crate::anftsmc::AnftsmcGains;
use crate::nftsmc::NftsmcGains;

/// Presets shipped with the binary, by name.
pub const SHIPPED_PRESETS: [(&str, &str); 1] = [("paper", include_str!("../presets/paper.toml"))];

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Preset {
    pub name: String,
    pub nftsmc: NftsmcGains,
    pub anftsmc: AnftsmcGains,
}

impl Validate for Preset {
    fn validate(&self) -> Result<(), ConfigError> {
        self.nftsmc.validate()?;
        self.anftsmc.validate()
    }
}

impl Preset {
    /// A shipped preset by name, or a preset file when `name_or_path` ends in `.toml`.
    pub fn load(name_or_path: &str) -> Result<Self, ConfigError> {
        if name_or_path.ends_with(".toml") {
            return from_toml_file(Path::new(name_or_path));
        }
        let (_, text) =
            SHIPPED_PRESETS.iter().find(|(n, _)| *n == name_or_path).ok_or_else(|| ConfigError::Unknown {
                kind: "preset",
                name: name_or_path.to_owned(),
                known: SHIPPED_PRESETS.iter().map(|(n, _)| *n).collect::<Vec<_>>().join(", ")
                    + ", or a path to a .toml file",
            })?;
        from_toml_str(text, &format!("preset `{name_or_path}`"))
    }
}
