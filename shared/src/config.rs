//! What every table of a run's configuration file shares: the one error
//! type of every `validate` ([`ConfigError`]: which field, its value, the rule
//! it breaks) and the overlay of a table on its defaults (a file says only
//! what it changes; a key the table does not have is refused, naming those
//! it has).

use std::fmt;

use serde::{Deserialize, Serialize};

/// A setting that cannot run: the field (`schedule.batch_size`), the value
/// it was given and the rule that value breaks.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{field} = {value}: {rule}")]
pub struct ConfigError {
    pub field: String,
    pub value: String,
    pub rule: String,
}

impl ConfigError {
    pub fn new(field: impl Into<String>, value: impl fmt::Display, rule: impl Into<String>) -> Self {
        Self { field: field.into(), value: value.to_string(), rule: rule.into() }
    }
}

/// `Ok` when `ok`, else the error naming `field`, `value` and `rule`.
pub fn ensure(ok: bool, field: &str, value: impl fmt::Display, rule: &str) -> Result<(), ConfigError> {
    if ok { Ok(()) } else { Err(ConfigError::new(field, value, rule)) }
}

/// `value` lies in `lo..=hi`.
pub fn ensure_range<T: PartialOrd + fmt::Display>(field: &str, value: T, lo: T, hi: T) -> Result<(), ConfigError> {
    let rule = format!("must lie in [{lo}, {hi}]");
    ensure(value >= lo && value <= hi, field, value, &rule)
}

/// `value` is a positive, finite number.
pub fn ensure_positive(field: &str, value: f64) -> Result<(), ConfigError> {
    ensure(value > 0.0 && value.is_finite(), field, value, "must be a positive number")
}

/// `hidden` lists at least one layer, each of at least one unit.
pub fn ensure_layers(field: &str, hidden: &[i64]) -> Result<(), ConfigError> {
    ensure(!hidden.is_empty() && hidden.iter().all(|&h| h >= 1), field, format!("{hidden:?}"), "must list at least one positive layer size")
}

/// Overlay the keys of `table` on `base`: keys `base` does not have are
/// refused naming the valid ones; values of the wrong type name the table.
pub fn overlay<T: Serialize + for<'de> Deserialize<'de>>(base: T, table: Option<toml::Table>, name: &str) -> anyhow::Result<T> {
    use anyhow::Context;
    let Some(table) = table else { return Ok(base) };
    let mut merged = toml::Table::try_from(&base).with_context(|| format!("defaults of [{name}]"))?;
    for (k, v) in table {
        if !merged.contains_key(&k) {
            anyhow::bail!("[{name}] has no field '{k}'; valid: {}", merged.keys().cloned().collect::<Vec<_>>().join(", "));
        }
        merged.insert(k, v);
    }
    merged.try_into().with_context(|| format!("in [{name}]"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn errors_name_field_value_and_rule() {
        assert_eq!(ensure_range("runtime.actors", 0, 1, 64).unwrap_err().to_string(), "runtime.actors = 0: must lie in [1, 64]");
        assert!(ensure(true, "x", 1, "never").is_ok());
        #[derive(Serialize, Deserialize, PartialEq, Debug)]
        struct T {
            a: u32,
            b: String,
        }
        let t = |s: &str| Some(toml::from_str::<toml::Table>(s).unwrap());
        let base = || T { a: 1, b: "x".into() };
        assert_eq!(overlay(base(), t("a = 5"), "t").unwrap(), T { a: 5, b: "x".into() });
        assert_eq!(overlay(base(), t("c = 5"), "t").unwrap_err().to_string(), "[t] has no field 'c'; valid: a, b");
        assert!(format!("{:#}", overlay(base(), t("a = \"five\""), "t").unwrap_err()).contains("in [t]"));
    }
}
