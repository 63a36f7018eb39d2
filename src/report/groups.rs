//! A report's cells: the runs of one algorithm (or one variant of it) on one task, grouped by
//! the study their plan put them in, in the paper's order of algorithms and tasks.

use super::paper;
use super::runs::Run;
use crate::config::Algo;
use std::collections::{BTreeMap, BTreeSet};

/// The moderate variants and the base each is compared with.
pub(super) const PAIRS: [(Algo, Algo); 4] =
    [(Algo::Mpg, Algo::Ddpg), (Algo::MpgSd, Algo::Td3), (Algo::Mac, Algo::Sac), (Algo::Mqc, Algo::Tqc)];

/// One algorithm (variant) on one task: the seeds of the runs filling that cell.
#[derive(Clone, Debug)]
pub(super) struct Group {
    pub(super) algo: Algo,
    pub(super) variant: String,
    pub(super) env: String,
    pub(super) runs: Vec<usize>,
}

impl Group {
    pub(super) fn label(&self) -> String {
        label(self.algo, &self.variant)
    }

    /// Each seed of the group's runs, with its run, in run order.
    pub(super) fn run_seeds<'a>(&'a self, all: &'a [Run]) -> impl Iterator<Item = (&'a Run, u64)> + 'a {
        self.runs.iter().flat_map(move |&i| all[i].seeds.iter().map(move |&s| (&all[i], s)))
    }

    /// (seed, evaluations of that seed) over the group's runs.
    pub(super) fn seeds<'a>(&'a self, all: &'a [Run]) -> Vec<(u64, Vec<&'a crate::metrics::EvalRow>)> {
        self.run_seeds(all).map(|(r, s)| (s, r.evals.iter().filter(|e| e.seed == s).collect())).collect()
    }

    /// The last step all its seeds reached (None when one has no evaluation).
    pub(super) fn last_step(&self, all: &[Run]) -> Option<u64> {
        self.runs.iter().map(|&i| all[i].last_common_step()).collect::<Option<Vec<_>>>()?.into_iter().min()
    }

    pub(super) fn planned_steps(&self, all: &[Run]) -> u64 {
        self.runs.iter().map(|&i| all[i].steps).max().unwrap_or(0)
    }
}

/// The groups of one study, by (env, algo, variant), in the paper's algorithm order. A run
/// `--finished-only` left out is in its group only where the group has no other run (which
/// keeps the row, its cells missing): otherwise the finished seeds alone decide the step the
/// task is compared at, instead of the left-out one's empty log hiding them.
pub(super) fn groups(all: &[Run], study: &str) -> Vec<Group> {
    let mut map: BTreeMap<(String, Algo, String), Vec<usize>> = BTreeMap::new();
    for (i, r) in all.iter().enumerate() {
        for c in r.cells.iter().filter(|c| c.0 == study) {
            map.entry((c.1.clone(), c.2, c.3.clone())).or_default().push(i);
        }
    }
    for runs in map.values_mut() {
        if runs.iter().any(|&i| !all[i].left_out) {
            runs.retain(|&i| !all[i].left_out);
        }
    }
    let mut out: Vec<Group> =
        map.into_iter().map(|((env, algo, variant), runs)| Group { algo, variant, env, runs }).collect();
    sort_groups(&mut out);
    out
}

pub(super) fn sort_groups(gs: &mut [Group]) {
    let key = |g: &Group| (g.algo, variant_key(&g.variant), g.env.clone());
    gs.sort_by(|a, b| key(a).partial_cmp(&key(b)).unwrap_or(std::cmp::Ordering::Equal));
}

/// The omega study's groups, plus each moderate algorithm's Table 1 run as the point at its
/// paper omega where the study has that algorithm on that task but not that point (run
/// directories given one by one: a plan's omega cells name the shared run themselves).
pub(super) fn omega_groups(all: &[Run], t1g: &[Group]) -> Vec<Group> {
    let mut og = groups(all, "omega");
    for g in t1g.iter().filter(|g| g.algo.is_moderate()) {
        let paper = crate::config::default_config(g.algo, &g.env).omega;
        let same = |o: &&Group| o.env == g.env && o.algo == g.algo;
        if og.iter().any(|o| same(&o)) && !og.iter().filter(same).any(|o| variant_key(&o.variant) == paper) {
            og.push(Group { variant: format!("omega={paper}"), ..g.clone() });
        }
    }
    sort_groups(&mut og);
    og
}

/// A table row's label: the algorithm, with its variant where it has one (`mac(protester=policy)`).
pub(super) fn label(algo: Algo, variant: &str) -> String {
    match variant.is_empty() {
        true => algo.name().to_string(),
        false => format!("{}({variant})", algo.name()),
    }
}

/// Orders variants `N=1 < N=2 < N=10` and `omega=0.05 < omega=0.2` by their number.
pub(super) fn variant_key(v: &str) -> f64 {
    v.rsplit('=').next().and_then(|n| n.parse().ok()).unwrap_or(f64::NEG_INFINITY)
}

/// Tasks in the paper's column order, then others by name.
pub(super) fn ordered_tasks<'a>(envs: impl Iterator<Item = &'a String>) -> Vec<String> {
    let set: BTreeSet<&String> = envs.collect();
    let mut out: Vec<String> =
        paper::TASKS.iter().filter(|t| set.iter().any(|e| e == t)).map(|t| t.to_string()).collect();
    out.extend(set.into_iter().filter(|e| !paper::TASKS.contains(&e.as_str())).cloned());
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn variants_sort_by_their_number_and_tasks_in_the_papers_order_then_by_name() {
        assert_eq!(variant_key("N=10"), 10.0);
        assert_eq!(
            ordered_tasks(["Pendulum-v1".to_string(), "Hopper-v4".into(), "Ant-v4".into()].iter()),
            ["Ant-v4", "Hopper-v4", "Pendulum-v1"]
        );
    }
}
