//! The rules a single config field's value must satisfy, named after `in` in the `train_config!`
//! field list of `mod.rs` (`gamma: f64 => f64 [] in closed_open(0.0, 1.0)`). `validate` runs them
//! in field order, and the tests build a value just outside every rule from the same list, so a new
//! field is covered once it declares a rule. Every error names the field and its value (`omega =
//! 1.5 is outside [0, 1]`). Relations between fields are hand-written in `TrainConfig::validate`.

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

macro_rules! whole_num {
    ($($t:ty),*) => {$(
        impl Num for $t {
            fn is_finite(self) -> bool {
                true
            }
            #[cfg(test)]
            fn neighbours(self) -> (Option<$t>, Option<$t>) {
                (self.checked_sub(1), self.checked_add(1))
            }
            #[cfg(test)]
            const NON_FINITE: Option<$t> = None;
        }
    )*};
}

whole_num!(u64, usize);

#[derive(Clone, Copy, Debug)]
enum Bound<T> {
    Incl(T),
    Excl(T),
}

impl<T> Bound<T> {
    /// `incl` or `excl` by the kind of bound, with the bound's value.
    fn pick<'s>(self, incl: &'s str, excl: &'s str) -> (&'s str, T) {
        match self {
            Bound::Incl(x) => (incl, x),
            Bound::Excl(x) => (excl, x),
        }
    }
}

/// A finite number within optional lower and upper bounds.
#[derive(Clone, Copy, Debug)]
pub(super) struct Range<T> {
    lo: Option<Bound<T>>,
    hi: Option<Bound<T>>,
    /// What the field is, said in the error after its value: `tau = 0 (Polyak rate) ...`.
    label: Option<&'static str>,
}

/// The range constructors: `closed(lo, hi)` is `[lo, hi]`, `closed_open` `[lo, hi)`, `open_closed`
/// `(lo, hi]`, `open` `(lo, hi)`, `above(lo)` `> lo`, `at_least(lo)` `>= lo`.
macro_rules! ranges {
    ($($name:ident($($arg:ident),*) = $lo:expr, $hi:expr;)*) => {$(
        pub(super) fn $name<T>($($arg: T),*) -> Range<T> {
            Range { lo: $lo, hi: $hi, label: None }
        }
    )*};
}

ranges! {
    closed(lo, hi) = Some(Bound::Incl(lo)), Some(Bound::Incl(hi));
    closed_open(lo, hi) = Some(Bound::Incl(lo)), Some(Bound::Excl(hi));
    open_closed(lo, hi) = Some(Bound::Excl(lo)), Some(Bound::Incl(hi));
    open(lo, hi) = Some(Bound::Excl(lo)), Some(Bound::Excl(hi));
    above(lo) = Some(Bound::Excl(lo)), None;
    at_least(lo) = Some(Bound::Incl(lo)), None;
}

/// Any finite number.
pub(super) fn finite() -> Range<f64> {
    Range { lo: None, hi: None, label: None }
}

impl<T> Range<T> {
    pub(super) fn labelled(self, label: &'static str) -> Range<T> {
        Range { label: Some(label), ..self }
    }
}

impl<T: Num> Check<T> for Range<T> {
    fn check(&self, name: &str, v: &T) -> Result<()> {
        let v = *v;
        if !v.is_finite() {
            bail!("{name} = {v} is not a finite number");
        }
        let above_lo = self.lo.is_none_or(|b| match b {
            Bound::Incl(a) => v >= a,
            Bound::Excl(a) => v > a,
        });
        let below_hi = self.hi.is_none_or(|b| match b {
            Bound::Incl(b) => v <= b,
            Bound::Excl(b) => v < b,
        });
        if !(above_lo && below_hi) {
            // `is outside [0, 1)`, `must be >= 1`.
            let must = |(op, x): (&str, T)| format!("must be {op} {x}");
            let complaint = match (self.lo, self.hi) {
                (Some(lo), Some(hi)) => {
                    let ((open, a), (close, b)) = (lo.pick("[", "("), hi.pick("]", ")"));
                    format!("is outside {open}{a}, {b}{close}")
                }
                (Some(lo), None) => must(lo.pick(">=", ">")),
                (None, Some(hi)) => must(hi.pick("<=", "<")),
                (None, None) => unreachable!("an unbounded range holds every finite number"),
            };
            let label = self.label.map_or(String::new(), |label| format!(" ({label})"));
            bail!("{name} = {v}{label} {complaint}");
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
pub(super) struct Optional<R>(pub(super) R);

impl<T, R: Check<T>> Check<Option<T>> for Optional<R> {
    fn check(&self, name: &str, v: &Option<T>) -> Result<()> {
        v.as_ref().map_or(Ok(()), |v| self.0.check(name, v))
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
        Optional(finite()).check("x", &None).unwrap();
        assert_eq!(err(closed(0.0, 1.0), 1.5), "x = 1.5 is outside [0, 1]");
        assert_eq!(err(closed_open(0.0, 1.0), 1.0), "x = 1 is outside [0, 1)");
        assert_eq!(err(open(0.0, 1.0), 0.0), "x = 0 is outside (0, 1)");
        assert_eq!(err(open_closed(0.0, 1.0).labelled("Polyak rate"), 0.0), "x = 0 (Polyak rate) is outside (0, 1]");
        assert_eq!(err(above(0.0), 0.0), "x = 0 must be > 0");
        assert_eq!(err(at_least(0.0), -1.0), "x = -1 must be >= 0");
        assert_eq!(err(at_least(1usize), 0), "x = 0 must be >= 1");
        assert_eq!(err(Optional(finite()), Some(f64::INFINITY)), "x = inf is not a finite number");
        assert_eq!(closed(0.0, 1.0).just_outside().len(), 3); // below, above, NaN
        assert!(at_least(0u64).just_outside().is_empty());
    }
}
