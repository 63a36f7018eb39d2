//! The report's statistics, tested against hand computation: mean and population std, the
//! interquartile mean, stratified-bootstrap percentile intervals and the probability of
//! improvement, as rliable defines them (Agarwal et al. 2021, "Deep Reinforcement Learning at the
//! Edge of the Statistical Precipice"). A score matrix is one `Vec<f64>` per task (its runs'
//! scores, one per seed; tasks may have different run counts); pooled statistics pool all
//! run x task scores.

use envs::rng::SplitMix64;

/// Mean (NaN for no values).
pub fn mean(x: &[f64]) -> f64 {
    x.iter().sum::<f64>() / x.len() as f64
}

/// Population standard deviation (divides by n, as numpy's default and the paper's tables).
pub fn std(x: &[f64]) -> f64 {
    crate::metrics::mean_std(x).1
}

/// Interquartile mean: the mean of `x` sorted after dropping floor(n/4) values from each end,
/// as `scipy.stats.trim_mean(x, 0.25)` (for n < 4 nothing is dropped).
pub fn iqm(x: &[f64]) -> f64 {
    let mut v = x.to_vec();
    v.sort_by(f64::total_cmp);
    let cut = v.len() / 4;
    mean(&v[cut..v.len() - cut])
}

/// Probability that a run of X scores higher than a run of Y on one task: the Mann-Whitney U of
/// X over Y divided by n_x n_y, a tie counting one half.
pub fn prob_improvement_task(x: &[f64], y: &[f64]) -> f64 {
    // Half of (a > b) + (a >= b): 1 for a win, 1/2 for a tie.
    let score = |a: &f64, b: &f64| 0.5 * (u8::from(a > b) + u8::from(a >= b)) as f64;
    let u: f64 = x.iter().flat_map(|a| y.iter().map(move |b| score(a, b))).sum();
    u / (x.len() * y.len()) as f64
}

/// P(X > Y) over tasks: the per-task probability averaged over the tasks (rliable's
/// `probability_of_improvement`). `x[t]` and `y[t]` are the same task's runs.
pub fn prob_improvement(x: &[Vec<f64>], y: &[Vec<f64>]) -> f64 {
    let per_task: Vec<f64> = x.iter().zip(y).map(|(a, b)| prob_improvement_task(a, b)).collect();
    mean(&per_task)
}

/// The bootstrap's generator, SplitMix64 (`envs::rng`): the resampling depends on the seed alone.
#[derive(Clone, Debug)]
pub struct Rng(SplitMix64);

impl Rng {
    pub fn new(seed: u64) -> Rng {
        Rng(SplitMix64::new(seed))
    }

    /// Uniform in 0..n (n > 0), by rejection so every index is equally likely.
    pub fn below(&mut self, n: usize) -> usize {
        let n = n as u64;
        let zone = u64::MAX - u64::MAX % n;
        loop {
            let r = self.0.next_u64();
            if r < zone {
                return (r % n) as usize;
            }
        }
    }
}

/// One stratified resample: each task's runs drawn with replacement from that task alone.
pub fn resample(m: &[Vec<f64>], rng: &mut Rng) -> Vec<Vec<f64>> {
    m.iter().map(|task| (0..task.len()).map(|_| task[rng.below(task.len())]).collect()).collect()
}

/// The q-quantile of sorted values, linear between order statistics (numpy's default).
pub fn quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let h = q * (sorted.len() - 1) as f64;
    let (lo, hi) = (h.floor() as usize, h.ceil() as usize);
    sorted[lo] + (h - lo as f64) * (sorted[hi] - sorted[lo])
}

/// A point estimate and its 95% interval.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Estimate {
    pub value: f64,
    pub low: f64,
    pub high: f64,
}

/// The 2.5% and 97.5% percentiles of a statistic's bootstrap replicates.
fn percentile_interval(value: f64, mut reps: Vec<f64>) -> Estimate {
    reps.retain(|v| v.is_finite());
    reps.sort_by(f64::total_cmp);
    Estimate { value, low: quantile(&reps, 0.025), high: quantile(&reps, 0.975) }
}

/// `stat` of the score matrix `m` with its 95% stratified-bootstrap percentile interval over
/// `reps` resamples drawn from `seed`.
pub fn bootstrap(m: &[Vec<f64>], stat: impl Fn(&[Vec<f64>]) -> f64, reps: usize, seed: u64) -> Estimate {
    let mut rng = Rng::new(seed);
    let replicates = (0..reps).map(|_| stat(&resample(m, &mut rng))).collect();
    percentile_interval(stat(m), replicates)
}

/// P(X > Y) with its interval: X's and Y's runs resampled independently within each task.
pub fn bootstrap_pair(x: &[Vec<f64>], y: &[Vec<f64>], reps: usize, seed: u64) -> Estimate {
    let mut rng = Rng::new(seed);
    let replicates = (0..reps).map(|_| prob_improvement(&resample(x, &mut rng), &resample(y, &mut rng))).collect();
    percentile_interval(prob_improvement(x, y), replicates)
}

pub fn pooled_iqm(m: &[Vec<f64>]) -> f64 {
    iqm(&m.concat())
}

pub fn pooled_mean(m: &[Vec<f64>]) -> f64 {
    mean(&m.concat())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-12
    }

    #[test]
    fn mean_and_population_std_by_hand() {
        assert!(close(mean(&[1.0, 2.0, 6.0]), 3.0));
        // deviations -2, -1, 3: (4 + 1 + 9) / 3
        assert!(close(std(&[1.0, 2.0, 6.0]), (14.0f64 / 3.0).sqrt()));
        assert!(mean(&[]).is_nan());
    }

    #[test]
    fn iqm_trims_a_quarter_from_each_end_as_scipy() {
        // n = 8: drop 2 each end of 1..8 -> mean(3,4,5,6) = 4.5
        assert!(close(iqm(&[8.0, 1.0, 7.0, 2.0, 6.0, 3.0, 5.0, 4.0]), 4.5));
        // n = 5: floor(5/4) = 1 -> mean(2, 3, 100) after dropping 1 and 1000
        assert!(close(iqm(&[1000.0, 1.0, 2.0, 3.0, 100.0]), 35.0));
        // n = 3: nothing dropped
        assert!(close(iqm(&[1.0, 2.0, 9.0]), 4.0));
        // ties: [1,1,1,5,5,9,9,9] sorted, drop 2 each end -> mean(1,5,5,9) = 5
        assert!(close(iqm(&[9.0, 1.0, 5.0, 9.0, 1.0, 9.0, 5.0, 1.0]), 5.0));
        // pooled over tasks: [[1,2],[3,4,5,6]] -> n = 6, cut 1 -> mean(2,3,4,5) = 3.5
        assert!(close(pooled_iqm(&[vec![1.0, 2.0], vec![3.0, 4.0, 5.0, 6.0]]), 3.5));
    }

    #[test]
    fn probability_of_improvement_counts_ties_as_half() {
        // x = [1, 3], y = [1, 2]: pairs (1>1 tie .5, 1>2 no, 3>1 yes, 3>2 yes) = 2.5 / 4
        assert!(close(prob_improvement_task(&[1.0, 3.0], &[1.0, 2.0]), 0.625));
        assert!(close(prob_improvement_task(&[5.0], &[5.0]), 0.5));
        // averaged over tasks: task 1 = 1, task 2 = 0
        let p = prob_improvement(&[vec![2.0], vec![0.0]], &[vec![1.0], vec![1.0]]);
        assert!(close(p, 0.5));
    }

    #[test]
    fn quantile_interpolates_like_numpy() {
        let v = [1.0, 2.0, 3.0, 4.0];
        assert!(close(quantile(&v, 0.5), 2.5));
        assert!(close(quantile(&v, 0.025), 1.075));
        assert!(close(quantile(&v, 1.0), 4.0));
    }

    fn matrix(runs: usize) -> Vec<Vec<f64>> {
        // two tasks of different scales; deterministic spread
        (0..2).map(|t| (0..runs).map(|i| (t as f64 + 1.0) * ((i * 7919 % 13) as f64)).collect()).collect()
    }

    #[test]
    fn bootstrap_interval_contains_the_estimate_is_reproducible_and_shrinks() {
        let m = matrix(5);
        let a = bootstrap(&m, pooled_iqm, 2000, 7);
        assert!(a.low <= a.value && a.value <= a.high, "{a:?}");
        assert!(a.low < a.high);
        assert_eq!(a, bootstrap(&m, pooled_iqm, 2000, 7));
        let big = bootstrap(&matrix(60), pooled_mean, 2000, 7);
        let small = bootstrap(&matrix(5), pooled_mean, 2000, 7);
        assert!(big.high - big.low < small.high - small.low, "{big:?} vs {small:?}");
        let p = bootstrap_pair(
            &m,
            &matrix(5).iter().map(|t| t.iter().map(|v| v - 1.0).collect()).collect::<Vec<_>>(),
            500,
            1,
        );
        assert!(p.low <= p.value && p.value <= p.high && p.value > 0.5, "{p:?}");
    }

    #[test]
    fn the_generator_draws_every_index() {
        let mut r = Rng::new(0);
        let mut seen = [0usize; 3];
        for _ in 0..3000 {
            seen[r.below(3)] += 1;
        }
        assert!(seen.iter().all(|&c| c > 900), "{seen:?}");
    }
}
