//! The learning curves' series: per-step bands over the seeds (mean and spread, optionally
//! smoothed) of the returns, the target Q (sign-log) and the true bias.

use super::groups::Group;
use super::plots::Series;
use super::runs::Run;
use super::stats;
use crate::config::Algo;

/// Mean over seeds and half the std over seeds at each step every seed has a finite value for
/// (a non-finite one is a named problem of its run, `runs.rs`).
pub(super) fn band(per_seed: &[Vec<(u64, f64)>]) -> Vec<(f64, f64, f64)> {
    let Some(first) = per_seed.first() else { return vec![] };
    let values_at = |step: u64| -> Option<Vec<f64>> {
        per_seed.iter().map(|s| s.iter().find(|p| p.0 == step).map(|p| p.1).filter(|v| v.is_finite())).collect()
    };
    let point = |&(step, _): &(u64, f64)| values_at(step).map(|v| (step as f64, stats::mean(&v), 0.5 * stats::std(&v)));
    first.iter().filter_map(point).collect()
}

/// A trailing moving average of `window` points (of the line and of the band).
pub(super) fn smooth(points: Vec<(f64, f64, f64)>, window: usize) -> Vec<(f64, f64, f64)> {
    if window <= 1 {
        return points;
    }
    (0..points.len())
        .map(|i| {
            let w = &points[i.saturating_sub(window - 1)..=i];
            let mean_of = |part: fn(&(f64, f64, f64)) -> f64| stats::mean(&w.iter().map(part).collect::<Vec<_>>());
            (points[i].0, mean_of(|p| p.1), mean_of(|p| p.2))
        })
        .collect()
}

pub(super) fn color_of(algo: Algo) -> usize {
    Algo::ALL.iter().position(|a| *a == algo).unwrap_or(0)
}

/// A group's colour: its algorithm's, or for a variant (an ablation, an omega value) the
/// palette's one colour no algorithm has, so that it stands apart from its algorithm's line.
fn color_of_group(g: &Group) -> usize {
    if g.variant.is_empty() {
        color_of(g.algo)
    } else {
        Algo::ALL.len()
    }
}

/// The band over `g`'s seeds of the (step, value) series `of(run, seed)`, smoothed over `window`.
fn curve(g: &Group, all: &[Run], window: usize, of: impl Fn(&Run, u64) -> Vec<(u64, f64)>) -> Series {
    let per_seed: Vec<_> = g.run_seeds(all).map(|(r, s)| of(r, s)).collect();
    Series { label: g.label(), color: color_of_group(g), points: smooth(band(&per_seed), window) }
}

/// The learning curve of a group: mean evaluation return over seeds.
pub(super) fn return_curve(g: &Group, all: &[Run], window: usize) -> Series {
    curve(g, all, window, |r, s| r.evals.iter().filter(|e| e.seed == s).map(|e| (e.step, e.mean_return)).collect())
}

/// sign(q) ln(1 + |q|): the paper's log transform of the target Q, defined for negative Q too.
pub(super) fn sign_log(q: f64) -> f64 {
    q.signum() * q.abs().ln_1p()
}

pub(super) fn target_q_curve(g: &Group, all: &[Run]) -> Series {
    curve(g, all, 1, |r, s| r.target_q.iter().filter(|p| p.1 == s).map(|p| (p.0, sign_log(p.2))).collect())
}

pub(super) fn bias_curve(g: &Group, all: &[Run], normalised: bool) -> Series {
    let value = |b: &crate::metrics::BiasRow| if normalised { b.mean_normalised_bias } else { b.mean_bias };
    curve(g, all, 1, |r, s| r.bias.iter().filter(|b| b.seed == s).map(|b| (b.step, value(b))).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bands_use_steps_every_seed_reached_and_smoothing_trails() {
        let b = band(&[vec![(10, 1.0), (20, 3.0)], vec![(10, 3.0)]]);
        assert_eq!(b, vec![(10.0, 2.0, 0.5)]);
        let s = smooth(vec![(1.0, 1.0, 0.0), (2.0, 3.0, 2.0), (3.0, 5.0, 0.0)], 2);
        assert_eq!(s, vec![(1.0, 1.0, 0.0), (2.0, 2.0, 1.0), (3.0, 4.0, 1.0)]);
        assert!((sign_log(-(std::f64::consts::E - 1.0)) + 1.0).abs() < 1e-12);
    }
}
