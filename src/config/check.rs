//! The rules a single config field's value must satisfy. Each entry of the `train_config!` field
//! list in `mod.rs` names its rule after `in` (`gamma: f64 => f64 [] in closed_open(0.0, 1.0)`);
//! `TrainConfig::validate` runs the rules in field order, and the tests build a value just
//! outside every rule from the same list, so a new field is covered once it declares a rule.
//!
//! Every error names the field and its value (`omega = 1.5 is outside [0, 1]`). Not here:
//! relations between fields (`learning_starts >= batch_size`, ...), which stay hand-written in
//! `TrainConfig::validate`, and parsing (`value.rs`).

use std::fmt;

use anyhow::{bail, Result};

/// A rule for one field of type `T`.
pub(super) trait Check<T> {
    /// Ok, or the error naming the field `name` and its value.
    fn check(&self, name: &str, v: &T) -> Result<()>;

    /// Values the rule rejects, one next to each edge of what it accepts.
    #[cfg(test)]
    fn just_outside(&self) -> Vec<T>;
}

/// The numbers a [`Range`] can bound.
pub(super) trait Num: Copy + PartialOrd + fmt::Display {
    fn is_finite(self) -> bool;
    /// The nearest values below and above `self`, if the type has them.
    #[cfg(test)]
    fn neighbours(self) -> (Option<Self>, Option<Self>);
    #[cfg(test)]
    const NON_FINITE: Option<Self>;
}

impl Num for f64 {
    fn is_finite(self) -> bool {
        f64::is_finite(self)
    }
    #[cfg(test)]
    fn neighbours(self) -> (Option<f64>, Option<f64>) {
        (Some(self.next_down()), Some(self.next_up()))
    }
    #[cfg(test)]
    const NON_FINITE: Option<f64> = Some(f64::NAN);
}

impl Num for u64 {
    fn is_finite(self) -> bool {
        true
    }
    #[cfg(test)]
    fn neighbours(self) -> (Option<u64>, Option<u64>) {
        (self.checked_sub(1), self.checked_add(1))
    }
    #[cfg(test)]
    const NON_FINITE: Option<u64> = None;
}

impl Num for usize {
    fn is_finite(self) -> bool {
        true
    }
    #[cfg(test)]
    fn neighbours(self) -> (Option<usize>, Option<usize>) {
        (self.checked_sub(1), self.checked_add(1))
    }
    #[cfg(test)]
    const NON_FINITE: Option<usize> = None;
}

#[derive(Clone, Copy, Debug)]
enum Bound<T> {
    Incl(T),
    Excl(T),
}

/// A finite number within optional lower and upper bounds.
#[derive(Clone, Copy, Debug)]
pub(super) struct Range<T> {
    lo: Option<Bound<T>>,
    hi: Option<Bound<T>>,
    /// What the field is, said in the error after its value: `tau = 0 (Polyak rate) ...`.
    label: Option<&'static str>,
}

fn range<T>(lo: Option<Bound<T>>, hi: Option<Bound<T>>) -> Range<T> {
    Range { lo, hi, label: None }
}

/// `[lo, hi]`.
pub(super) fn closed<T>(lo: T, hi: T) -> Range<T> {
    range(Some(Bound::Incl(lo)), Some(Bound::Incl(hi)))
}

/// `[lo, hi)`.
pub(super) fn closed_open<T>(lo: T, hi: T) -> Range<T> {
    range(Some(Bound::Incl(lo)), Some(Bound::Excl(hi)))
}

/// `(lo, hi]`.
pub(super) fn open_closed<T>(lo: T, hi: T) -> Range<T> {
    range(Some(Bound::Excl(lo)), Some(Bound::Incl(hi)))
}

/// `(lo, hi)`.
pub(super) fn open<T>(lo: T, hi: T) -> Range<T> {
    range(Some(Bound::Excl(lo)), Some(Bound::Excl(hi)))
}

/// `> lo`.
pub(super) fn above<T>(lo: T) -> Range<T> {
    range(Some(Bound::Excl(lo)), None)
}

/// `>= lo`.
pub(super) fn at_least<T>(lo: T) -> Range<T> {
    range(Some(Bound::Incl(lo)), None)
}

/// Any finite number.
pub(super) fn finite() -> Range<f64> {
    range(None, None)
}

impl<T> Range<T> {
    pub(super) fn labelled(self, label: &'static str) -> Range<T> {
        Range { label: Some(label), ..self }
    }
}

impl<T: Num> Range<T> {
    fn contains(&self, v: T) -> bool {
        let above_lo = match self.lo {
            None => true,
            Some(Bound::Incl(a)) => v >= a,
            Some(Bound::Excl(a)) => v > a,
        };
        let below_hi = match self.hi {
            None => true,
            Some(Bound::Incl(b)) => v <= b,
            Some(Bound::Excl(b)) => v < b,
        };
        above_lo && below_hi
    }

    /// What a value outside the range is told: `is outside [0, 1)`, `must be >= 1`.
    fn complaint(&self) -> String {
        let bracket = |b: Bound<T>, incl: char, excl: char| match b {
            Bound::Incl(x) => (incl, x),
            Bound::Excl(x) => (excl, x),
        };
        let op = |b: Bound<T>, incl: &str, excl: &str| match b {
            Bound::Incl(x) => format!("must be {incl} {x}"),
            Bound::Excl(x) => format!("must be {excl} {x}"),
        };
        match (self.lo, self.hi) {
            (Some(lo), Some(hi)) => {
                let ((open, a), (close, b)) = (bracket(lo, '[', '('), bracket(hi, ']', ')'));
                format!("is outside {open}{a}, {b}{close}")
            }
            (Some(lo), None) => op(lo, ">=", ">"),
            (None, Some(hi)) => op(hi, "<=", "<"),
            (None, None) => unreachable!("an unbounded range holds every finite number"),
        }
    }
}

impl<T: Num> Check<T> for Range<T> {
    fn check(&self, name: &str, v: &T) -> Result<()> {
        let v = *v;
        if !v.is_finite() {
            bail!("{name} = {v} is not a finite number");
        }
        if !self.contains(v) {
            let complaint = self.complaint();
            match self.label {
                Some(label) => bail!("{name} = {v} ({label}) {complaint}"),
                None => bail!("{name} = {v} {complaint}"),
            }
        }
        Ok(())
    }

    #[cfg(test)]
    fn just_outside(&self) -> Vec<T> {
        let lo = self.lo.and_then(|b| match b {
            Bound::Incl(a) => a.neighbours().0,
            Bound::Excl(a) => Some(a),
        });
        let hi = self.hi.and_then(|b| match b {
            Bound::Incl(b) => b.neighbours().1,
            Bound::Excl(b) => Some(b),
        });
        [lo, hi, T::NON_FINITE].into_iter().flatten().collect()
    }
}

/// `rule` on the value when there is one; absent is valid.
pub(super) struct Optional<R>(R);

pub(super) fn optional<R>(rule: R) -> Optional<R> {
    Optional(rule)
}

impl<T, R: Check<T>> Check<Option<T>> for Optional<R> {
    fn check(&self, name: &str, v: &Option<T>) -> Result<()> {
        match v {
            Some(v) => self.0.check(name, v),
            None => Ok(()),
        }
    }

    #[cfg(test)]
    fn just_outside(&self) -> Vec<Option<T>> {
        self.0.just_outside().into_iter().map(Some).collect()
    }
}

/// Hidden layer widths: at least one layer, none of width 0.
pub(super) struct Widths;

impl Check<Vec<usize>> for Widths {
    fn check(&self, name: &str, sizes: &Vec<usize>) -> Result<()> {
        if sizes.is_empty() {
            bail!("{name} = [] must list at least one hidden layer width");
        }
        if sizes.contains(&0) {
            bail!("{name} = {sizes:?} has a layer of width 0");
        }
        Ok(())
    }

    #[cfg(test)]
    fn just_outside(&self) -> Vec<Vec<usize>> {
        vec![vec![], vec![1, 0]]
    }
}

/// The seeds of one run: at least one, at most [`super::MAX_SEEDS`], none twice, each a TOML
/// integer.
pub(super) struct Seeds;

impl Check<Vec<u64>> for Seeds {
    fn check(&self, name: &str, seeds: &Vec<u64>) -> Result<()> {
        if seeds.is_empty() {
            bail!("{name} = [] must list at least one seed");
        }
        if seeds.len() > super::MAX_SEEDS {
            bail!("{name} lists {} seeds, more than the {} one run may train", seeds.len(), super::MAX_SEEDS);
        }
        for (i, s) in seeds.iter().enumerate() {
            if seeds[..i].contains(s) {
                bail!("{name} = {seeds:?} lists seed {s} twice");
            }
            // TOML integers are i64: a larger seed could not be written to config.toml.
            if *s > i64::MAX as u64 {
                bail!("seed {s} is larger than {}", i64::MAX);
            }
        }
        Ok(())
    }

    #[cfg(test)]
    fn just_outside(&self) -> Vec<Vec<u64>> {
        vec![vec![], vec![3, 3], vec![i64::MAX as u64 + 1], (0..=super::MAX_SEEDS as u64).collect()]
    }
}

/// Text with something other than whitespace in it.
pub(super) struct NonBlank;

impl Check<String> for NonBlank {
    fn check(&self, name: &str, v: &String) -> Result<()> {
        if v.trim().is_empty() {
            bail!("{name} is empty");
        }
        Ok(())
    }

    #[cfg(test)]
    fn just_outside(&self) -> Vec<String> {
        vec![String::new(), " ".into()]
    }
}

/// No rule: every value of the field's type is valid.
pub(super) struct AnyValue;

impl<T> Check<T> for AnyValue {
    fn check(&self, _: &str, _: &T) -> Result<()> {
        Ok(())
    }

    #[cfg(test)]
    fn just_outside(&self) -> Vec<T> {
        Vec::new()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn err<T, R: Check<T>>(rule: R, v: T) -> String {
        rule.check("x", &v).unwrap_err().to_string()
    }

    #[test]
    fn ranges_keep_closed_ends_and_drop_open_ones() {
        closed(0.0, 1.0).check("x", &0.0).unwrap();
        closed(0.0, 1.0).check("x", &1.0).unwrap();
        at_least(1u64).check("x", &1).unwrap();
        optional(finite()).check("x", &None).unwrap();
        assert_eq!(err(closed(0.0, 1.0), 1.5), "x = 1.5 is outside [0, 1]");
        assert_eq!(err(closed_open(0.0, 1.0), 1.0), "x = 1 is outside [0, 1)");
        assert_eq!(err(open(0.0, 1.0), 0.0), "x = 0 is outside (0, 1)");
        assert_eq!(err(open_closed(0.0, 1.0).labelled("Polyak rate"), 0.0), "x = 0 (Polyak rate) is outside (0, 1]");
        assert_eq!(err(above(0.0), 0.0), "x = 0 must be > 0");
        assert_eq!(err(at_least(0.0), -1.0), "x = -1 must be >= 0");
        assert_eq!(err(at_least(1usize), 0), "x = 0 must be >= 1");
        assert_eq!(err(optional(finite()), Some(f64::INFINITY)), "x = inf is not a finite number");
        assert_eq!(closed(0.0, 1.0).just_outside().len(), 3); // below, above, NaN
        assert!(at_least(0u64).just_outside().is_empty());
    }
}
