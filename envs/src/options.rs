//! Constructor options of a task (Gymnasium's `gym.make(id, **kwargs)`), parsed and checked.
//!
//! An option value is a number, a bool, a range `(low, high)` or a string (for Gymnasium's
//! own envs, `gym:`: e.g. `xml_file=...`; the built-in tasks read none). Each task reads its options with
//! the Gymnasium default through an [`OptionReader`], which records every (name, effective value)
//! pair (so `moderate env info` can print them) and rejects names the task does not know.
//! Next: `tasks/` (which options each task reads).
use anyhow::{bail, Result};
use std::collections::BTreeMap;
use std::fmt;

/// One option value.
#[derive(Clone, Debug, PartialEq)]
pub enum OptValue {
    Num(f64),
    Bool(bool),
    Range(f64, f64),
    /// Text that is none of the others, or any text in quotes (`'1'` is the string "1").
    Str(String),
}

impl fmt::Display for OptValue {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            OptValue::Num(x) => write!(f, "{x:?}"),
            OptValue::Bool(b) => write!(f, "{b}"),
            OptValue::Range(a, b) => write!(f, "{a:?},{b:?}"),
            OptValue::Str(t) => write!(f, "{t:?}"),
        }
    }
}

impl OptValue {
    /// Parse `true`/`false`, a number (`inf`, `-inf` allowed), `low,high`, or else a string
    /// (quotes, single or double, make any text a string). NaN is refused here: no option has
    /// a meaning for it, and past this point it would only surface as a NaN observation or
    /// reward.
    pub fn parse(text: &str) -> Result<OptValue> {
        let t = text.trim();
        for q in ['"', '\''] {
            if t.len() >= 2 && t.starts_with(q) && t.ends_with(q) {
                return Ok(OptValue::Str(t[1..t.len() - 1].to_string()));
            }
        }
        let looks_numeric = |t: &str| {
            let t = t.trim().trim_start_matches(['+', '-']);
            t.starts_with(|c: char| c.is_ascii_digit() || c == '.')
                || t.eq_ignore_ascii_case("inf")
                || t.eq_ignore_ascii_case("nan")
        };
        if !matches!(t, "true" | "True" | "false" | "False")
            && !t.split(',').all(|p| looks_numeric(p.trim_start_matches('(').trim_end_matches(')')))
        {
            return Ok(OptValue::Str(t.to_string()));
        }
        let num = |t: &str| -> Result<f64> {
            let t = t.trim();
            match t.parse::<f64>() {
                Ok(x) if x.is_nan() => bail!("{t:?} is not a number"),
                Ok(x) => Ok(x),
                Err(_) => bail!("{t:?} is neither true/false, a number (e.g. 0.5, 1e-3, inf) nor a range low,high"),
            }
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

/// The largest magnitude a plain number option may have. The task options are weights,
/// rewards, initial positions and gravity, whose Gymnasium defaults are all below 10; far
/// beyond that rewards and observations overflow or lose their precision in the f32 the agents
/// store, and training only diverges later, far from the cause.
pub const MAX_MAGNITUDE: f64 = 1e6;

/// The bound of every task's `reset_noise_scale`: Gymnasium's defaults are 5e-3 to 0.1, and a
/// noise beyond 1 (radians on the hinges, metres on the root) starts the model outside its
/// joint ranges, where the simulation is not meaningful (1e300 makes every position inf).
pub const MAX_RESET_NOISE: f64 = 1.0;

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
        let key = key.trim();
        let value = OptValue::parse(value).map_err(|e| anyhow::anyhow!("option {key}: {e}"))?;
        // Which of two values would win is an accident of the order; refuse instead.
        if let Some(first) = options.insert(key.to_string(), value.clone()) {
            bail!("option {key} is given twice ({first} and {value})");
        }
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
        OptionReader { id, given: given.clone(), effective: Vec::new() }
    }

    fn take(&mut self, name: &str, default: OptValue) -> Result<OptValue> {
        let value = self.given.remove(name).unwrap_or(default.clone());
        let same_kind = std::mem::discriminant(&value) == std::mem::discriminant(&default);
        // A bare number for a bool option is accepted as Python would (0 false, else true).
        let value = match (&value, &default) {
            (OptValue::Num(x), OptValue::Bool(_)) if *x == 0.0 || *x == 1.0 => OptValue::Bool(*x != 0.0),
            _ if same_kind => value,
            _ => bail!("{}: option {name} expects a value like {default}, got {value}", self.id),
        };
        self.effective.push((name.to_string(), value.clone()));
        Ok(value)
    }

    /// A finite number of magnitude at most [`MAX_MAGNITUDE`].
    pub fn num(&mut self, name: &str, default: f64) -> Result<f64> {
        self.num_in(name, default, -MAX_MAGNITUDE, MAX_MAGNITUDE)
    }

    /// A finite number in `[lo, hi]`.
    pub fn num_in(&mut self, name: &str, default: f64, lo: f64, hi: f64) -> Result<f64> {
        let x = match self.take(name, OptValue::Num(default))? {
            OptValue::Num(x) => x,
            _ => unreachable!(),
        };
        if !x.is_finite() {
            bail!("{}: option {name} = {x:?} is not a finite number", self.id);
        }
        if !(lo..=hi).contains(&x) {
            bail!("{}: option {name} = {x:?} is outside [{lo:?}, {hi:?}]", self.id);
        }
        Ok(x)
    }

    pub fn flag(&mut self, name: &str, default: bool) -> Result<bool> {
        match self.take(name, OptValue::Bool(default))? {
            OptValue::Bool(b) => Ok(b),
            _ => unreachable!(),
        }
    }

    /// `(low, high)` with low <= high; the ends may be infinite (Gymnasium's defaults use
    /// `inf` for "unbounded").
    pub fn range(&mut self, name: &str, low: f64, high: f64) -> Result<(f64, f64)> {
        let (a, b) = match self.take(name, OptValue::Range(low, high))? {
            OptValue::Range(a, b) => (a, b),
            _ => unreachable!(),
        };
        if a > b || a.is_nan() || b.is_nan() {
            bail!("{}: option {name} = ({a:?}, {b:?}) has low > high", self.id);
        }
        Ok((a, b))
    }

    /// Fail on any option the task did not read, listing the ones it knows.
    pub fn finish(self) -> Result<Vec<(String, OptValue)>> {
        if let Some(name) = self.given.keys().next() {
            let known: Vec<&str> = self.effective.iter().map(|(n, _)| n.as_str()).collect();
            bail!("{}: unknown option {name:?}; known options: {}", self.id, known.join(", "));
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
        assert_eq!(OptValue::parse("0.2,inf").unwrap(), OptValue::Range(0.2, f64::INFINITY));
        assert_eq!(OptValue::parse("(-1, 1)").unwrap(), OptValue::Range(-1.0, 1.0));
        assert_eq!(OptValue::parse("abc").unwrap(), OptValue::Str("abc".into()));
        assert_eq!(OptValue::parse("'1'").unwrap(), OptValue::Str("1".into()));
        assert!(OptValue::parse("1x").is_err() && OptValue::parse("nan").is_err());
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
        assert!(err.contains("nope") && err.contains("known options: a"), "{err}");

        let given = parse_options(&["a=0,1"]).unwrap();
        let mut r = OptionReader::new("T-v0", &given);
        assert!(r.num("a", 1.0).is_err());
    }

    #[test]
    fn duplicate_keys_nan_and_bad_words_are_refused_by_name() {
        let err = parse_options(&["a=1", " a=2"]).unwrap_err().to_string();
        assert!(err.contains("option a is given twice (1.0 and 2.0)"), "{err}");
        let err = parse_options(&["ctrl_cost_weight=NaN"]).unwrap_err().to_string();
        assert!(err.contains("ctrl_cost_weight") && err.contains("\"NaN\" is not a number"), "{err}");
        let err = parse_options(&["ctrl_cost_weight=0.1x"]).unwrap_err().to_string();
        assert!(err.contains("ctrl_cost_weight") && err.contains("true/false"), "{err}");
        assert!(parse_options(&["r=(nan,1)"]).is_err());
        // A word is a string option, which a built-in task's reader refuses by name.
        let given = parse_options(&["terminate_when_unhealthy=flase"]).unwrap();
        let err = OptionReader::new("T-v0", &given).flag("terminate_when_unhealthy", true).unwrap_err().to_string();
        assert!(err.contains("terminate_when_unhealthy expects a value like true, got \"flase\""), "{err}");
    }

    #[test]
    fn numbers_must_be_finite_and_in_range() {
        let read = |pair: &str| {
            let given = parse_options(&[pair]).unwrap();
            let mut r = OptionReader::new("T-v0", &given);
            let out = (r.num("a", 1.0), r.num_in("s", 0.1, 0.0, MAX_RESET_NOISE), r.range("z", 0.0, f64::INFINITY));
            (out.0.map_err(|e| e.to_string()), out.1.map_err(|e| e.to_string()), out.2.map_err(|e| e.to_string()))
        };
        assert_eq!(read("a=inf").0.unwrap_err(), "T-v0: option a = inf is not a finite number");
        assert!(read("a=1e300").0.unwrap_err().contains("option a = 1e300 is outside"));
        assert_eq!(read("a=-1e6").0.unwrap(), -1e6);
        assert!(read("s=1e300").1.unwrap_err().contains("option s = 1e300 is outside [0.0, 1.0]"));
        assert!(read("s=-0.1").1.is_err());
        assert_eq!(read("z=0.5,inf").2.unwrap(), (0.5, f64::INFINITY));
        assert!(read("z=2,1").2.unwrap_err().contains("option z = (2.0, 1.0) has low > high"));
    }
}
