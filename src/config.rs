//! Loading and validating the TOML files a user writes: one clear error that names the
//! file and the field, before anything runs.

use std::path::Path;

use serde::de::DeserializeOwned;

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read {path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("{origin}: {message}")]
    Parse { origin: String, message: String },
    #[error("{field}: {message}")]
    Field { field: String, message: String },
    #[error("{origin}: {inner}")]
    InFile { origin: String, inner: Box<ConfigError> },
    #[error("unknown {kind} `{name}`; known: {known}")]
    Unknown { kind: &'static str, name: String, known: String },
}

impl ConfigError {
    pub fn field(field: impl Into<String>, message: impl Into<String>) -> Self {
        Self::Field { field: field.into(), message: message.into() }
    }

    /// Names the file an error came from, once.
    pub fn in_file(self, origin: &str) -> Self {
        match self {
            Self::Field { .. } | Self::Unknown { .. } => {
                Self::InFile { origin: origin.to_owned(), inner: Box::new(self) }
            }
            other => other,
        }
    }
}

/// A configuration type that checks its own invariants after parsing.
pub trait Validate {
    fn validate(&self) -> Result<(), ConfigError>;
}

/// Parses and validates TOML text; `origin` names it in errors (a path or a preset name).
pub fn from_toml_str<T: DeserializeOwned + Validate>(text: &str, origin: &str) -> Result<T, ConfigError> {
    let value: T = toml::from_str(text)
        .map_err(|e| ConfigError::Parse { origin: origin.to_owned(), message: e.to_string().trim_end().to_owned() })?;
    value.validate().map_err(|e| e.in_file(origin))?;
    Ok(value)
}

/// Reads, parses and validates a TOML file.
pub fn from_toml_file<T: DeserializeOwned + Validate>(path: &Path) -> Result<T, ConfigError> {
    let origin = path.display().to_string();
    // A configuration file of more than 16 MiB is not one a user wrote.
    let text = crate::contract::files::read_regular_text(path, 16 << 20)
        .map_err(|source| ConfigError::Io { path: origin.clone(), source })?;
    from_toml_str(&text, &origin)
}

/// Checks that every component is finite and positive.
pub fn require_positive(field: &str, values: &[f64]) -> Result<(), ConfigError> {
    for (n, v) in values.iter().enumerate() {
        if !(v.is_finite() && *v > 0.0) {
            let name = if values.len() == 1 { field.to_owned() } else { format!("{field}[{n}]") };
            return Err(ConfigError::field(name, format!("must be positive and finite, got {v}")));
        }
    }
    Ok(())
}

/// Checks that every component is finite and not negative.
pub fn require_non_negative(field: &str, values: &[f64]) -> Result<(), ConfigError> {
    for (n, v) in values.iter().enumerate() {
        if !(v.is_finite() && *v >= 0.0) {
            let name = if values.len() == 1 { field.to_owned() } else { format!("{field}[{n}]") };
            return Err(ConfigError::field(name, format!("must be zero or positive and finite, got {v}")));
        }
    }
    Ok(())
}

/// Checks that every component is finite.
pub fn require_finite(field: &str, values: &[f64]) -> Result<(), ConfigError> {
    for (n, v) in values.iter().enumerate() {
        if !v.is_finite() {
            let name = if values.len() == 1 { field.to_owned() } else { format!("{field}[{n}]") };
            return Err(ConfigError::field(name, format!("must be finite, got {v}")));
        }
    }
    Ok(())
}

/// A pair from a TOML array of exactly two values, one per joint, for
/// `#[serde(deserialize_with)]`: serde's fixed-size arrays take the first two of a longer one
/// and drop the rest unsaid.
pub fn pair<'de, D, T>(d: D) -> Result<[T; 2], D::Error>
where
    D: serde::Deserializer<'de>,
    T: serde::Deserialize<'de>,
{
    let values = <Vec<T> as serde::Deserialize>::deserialize(d)?;
    let n = values.len();
    values.try_into().map_err(|_| serde::de::Error::invalid_length(n, &"exactly 2 values, one per joint"))
}

/// As [`pair`], for a pair that may be left out (`#[serde(default, deserialize_with)]`).
pub fn optional_pair<'de, D, T>(d: D) -> Result<Option<[T; 2]>, D::Error>
where
    D: serde::Deserializer<'de>,
    T: serde::Deserialize<'de>,
{
    pair(d).map(Some)
}
