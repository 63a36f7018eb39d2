//! How people write config values on the command line and in TOML: `--target-entropy auto`
//! ([`TargetEntropy`]) and counts such as `1e6` or `1_000_000` ([`parse_count`]). Ranges are
//! `check.rs`'s.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Deserializer};

/// `--target-entropy` / `target_entropy` in a config file: a number, or `auto` (-dim(A)).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TargetEntropy(pub Option<f64>);

impl FromStr for TargetEntropy {
    type Err = String;

    fn from_str(s: &str) -> std::result::Result<Self, String> {
        if s.trim().eq_ignore_ascii_case("auto") {
            return Ok(TargetEntropy(None));
        }
        s.trim()
            .parse::<f64>()
            .map(|v| TargetEntropy(Some(v)))
            .map_err(|_| format!("`{s}` is neither a number nor `auto`"))
    }
}

impl From<TargetEntropy> for Option<f64> {
    fn from(t: TargetEntropy) -> Option<f64> {
        t.0
    }
}

impl<'de> Deserialize<'de> for TargetEntropy {
    fn deserialize<D: Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        struct V;
        impl serde::de::Visitor<'_> for V {
            type Value = TargetEntropy;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("a number or \"auto\"")
            }
            fn visit_f64<E: serde::de::Error>(self, v: f64) -> std::result::Result<Self::Value, E> {
                Ok(TargetEntropy(Some(v)))
            }
            fn visit_i64<E: serde::de::Error>(self, v: i64) -> std::result::Result<Self::Value, E> {
                Ok(TargetEntropy(Some(v as f64)))
            }
            fn visit_str<E: serde::de::Error>(self, v: &str) -> std::result::Result<Self::Value, E> {
                v.parse().map_err(E::custom)
            }
        }
        d.deserialize_any(V)
    }
}

/// Parses a whole count as written by people: `1000000`, `1_000_000` or `1e6`.
pub fn parse_count(s: &str) -> std::result::Result<u64, String> {
    let t = s.trim().replace('_', "");
    if let Ok(v) = t.parse::<u64>() {
        return Ok(v);
    }
    match t.parse::<f64>() {
        Ok(v) if v >= 0.0 && v.fract() == 0.0 && v < 2f64.powi(63) => Ok(v as u64),
        _ => Err(format!("`{s}` is not a non-negative whole number")),
    }
}

pub(super) fn parse_usize(s: &str) -> std::result::Result<usize, String> {
    parse_count(s).and_then(|v| usize::try_from(v).map_err(|e| e.to_string()))
}
