//! Constructor options of a task (Gymnasium's `gym.make(id, **kwargs)`), parsed and checked.
//!
//! An option value is a number, a bool or a range `(low, high)`. Each task reads its options with
//! the Gymnasium default through an [`OptionReader`], which records every (name, effective value)
//! pair (so `moderate env info` can print them) and rejects names the task does not know.
//! Next: `tasks/` (which options each task reads).
use anyhow::{bail, Result};
use std::collections::BTreeMap;
use std::fmt;

/// One option value.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum OptValue {
    Num(f64),
    Bool(bool),
    Range(f64, f64),
}

impl fmt::Display for OptValue {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            OptValue::Num(x) => write!(f, "{x:?}"),
            OptValue::Bool(b) => write!(f, "{b}"),
            OptValue::Range(a, b) => write!(f, "{a:?},{b:?}"),
        }
    }
}

impl OptValue {
    /// Parse `true`/`false`, a number (`inf`, `-inf` allowed), or `low,high`.
    pub fn parse(text: &str) -> Result<OptValue> {
        let num = |t: &str| -> Result<f64> {
            let t = t.trim();
            t.parse::<f64>()
                .map_err(|_| anyhow::anyhow!("{t:?} is not a number (write e.g. 0.5, 1e-3, inf)"))
        };
        match text.trim() {
            "true" | "True" => Ok(OptValue::Bool(true)),
            "false" | "False" => Ok(OptValue::Bool(false)),
            t if t.contains(',') => {
                let t = t.trim_start_matches('(').trim_end_matches(')');
                let parts: Vec<&str> = t.split(',').collect();
                if parts.len() != 2 {
                    bail!("a range is two numbers `low,high`, got {text:?}");
                }
                Ok(OptValue::Range(num(parts[0])?, num(parts[1])?))
            }
            t => Ok(OptValue::Num(num(t)?)),
        }
    }
}

/// Options passed to [`crate::make`], by Gymnasium's keyword name.
pub type Options = BTreeMap<String, OptValue>;

/// Parse `key=value` strings (the CLI's `--opt` flags) into [`Options`].
pub fn parse_options<S: AsRef<str>>(pairs: &[S]) -> Result<Options> {
    let mut options = Options::new();
    for pair in pairs {
        let pair = pair.as_ref();
        let Some((key, value)) = pair.split_once('=') else {
            bail!("option {pair:?} is not of the form key=value");
        };
        let value = OptValue::parse(value).map_err(|e| anyhow::anyhow!("option {key}: {e}"))?;
        options.insert(key.trim().to_string(), value);
    }
    Ok(options)
}

/// Reads a task's options with defaults, recording the effective values.
pub struct OptionReader<'a> {
    id: &'a str,
    given: Options,
    pub effective: Vec<(String, OptValue)>,
}

impl<'a> OptionReader<'a> {
    pub fn new(id: &'a str, given: &Options) -> Self {
        OptionReader {
            id,
            given: given.clone(),
            effective: Vec::new(),
        }
    }

    fn take(&mut self, name: &str, default: OptValue) -> Result<OptValue> {
        let value = self.given.remove(name).unwrap_or(default);
        let same_kind = std::mem::discriminant(&value) == std::mem::discriminant(&default);
        // A bare number for a bool option is accepted as Python would (0 false, else true).
        let value = match (value, default) {
            (OptValue::Num(x), OptValue::Bool(_)) if x == 0.0 || x == 1.0 => {
                OptValue::Bool(x != 0.0)
            }
            _ if same_kind => value,
            _ => bail!(
                "{}: option {name} expects a value like {default}, got {value}",
                self.id
            ),
        };
        self.effective.push((name.to_string(), value));
        Ok(value)
    }

    pub fn num(&mut self, name: &str, default: f64) -> Result<f64> {
        match self.take(name, OptValue::Num(default))? {
            OptValue::Num(x) => Ok(x),
            _ => unreachable!(),
        }
    }

    pub fn flag(&mut self, name: &str, default: bool) -> Result<bool> {
        match self.take(name, OptValue::Bool(default))? {
            OptValue::Bool(b) => Ok(b),
            _ => unreachable!(),
        }
    }

    pub fn range(&mut self, name: &str, low: f64, high: f64) -> Result<(f64, f64)> {
        match self.take(name, OptValue::Range(low, high))? {
            OptValue::Range(a, b) => Ok((a, b)),
            _ => unreachable!(),
        }
    }

    /// Fail on any option the task did not read, listing the ones it knows.
    pub fn finish(self) -> Result<Vec<(String, OptValue)>> {
        if let Some(name) = self.given.keys().next() {
            let known: Vec<&str> = self.effective.iter().map(|(n, _)| n.as_str()).collect();
            bail!(
                "{}: unknown option {name:?}; known options: {}",
                self.id,
                known.join(", ")
            );
        }
        Ok(self.effective)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parse_values_and_pairs() {
        assert_eq!(OptValue::parse("true").unwrap(), OptValue::Bool(true));
        assert_eq!(OptValue::parse("1e-3").unwrap(), OptValue::Num(1e-3));
        assert_eq!(
            OptValue::parse("0.2,inf").unwrap(),
            OptValue::Range(0.2, f64::INFINITY)
        );
        assert_eq!(
            OptValue::parse("(-1, 1)").unwrap(),
            OptValue::Range(-1.0, 1.0)
        );
        assert!(OptValue::parse("abc").is_err());
        assert!(parse_options(&["x"]).is_err());
        let o = parse_options(&["ctrl_cost_weight=0.5"]).unwrap();
        assert_eq!(o["ctrl_cost_weight"], OptValue::Num(0.5));
    }

    #[test]
    fn reader_defaults_kinds_and_unknown_names() {
        let given = parse_options(&["a=2", "flag=0"]).unwrap();
        let mut r = OptionReader::new("T-v0", &given);
        assert_eq!(r.num("a", 1.0).unwrap(), 2.0);
        assert!(!r.flag("flag", true).unwrap());
        assert_eq!(r.range("z", 0.0, 1.0).unwrap(), (0.0, 1.0));
        assert_eq!(r.finish().unwrap().len(), 3);

        let given = parse_options(&["nope=1"]).unwrap();
        let mut r = OptionReader::new("T-v0", &given);
        r.num("a", 1.0).unwrap();
        let err = r.finish().unwrap_err().to_string();
        assert!(
            err.contains("nope") && err.contains("known options: a"),
            "{err}"
        );

        let given = parse_options(&["a=0,1"]).unwrap();
        let mut r = OptionReader::new("T-v0", &given);
        assert!(r.num("a", 1.0).is_err());
    }
}
