//! The metrics an update program returns, copied to the host as `[n + 1, S]`: one row per
//! metric it computes (in [`UpdateMetrics::COLUMNS`] order; `present` says which columns have
//! a row), then the parameters' row, 1.0 for a seed whose updated parameters are all finite.
//! The batched program and each seed group return this layout for their seeds (`programs.rs`),
//! and the groups' join into the one of all seeds ([`PackedMetrics::join`]); this is its one
//! reader.

use crate::agents::UpdateMetrics;
use std::sync::Arc;

/// One update's packed metrics.
pub(crate) struct PackedMetrics {
    /// The update (1-based count) that produced them.
    pub update: u64,
    /// Produced by the critic-only variant (delayed actor updates).
    pub critic_only: bool,
    /// `present[j]`: column j of [`UpdateMetrics::COLUMNS`] has a row (the program's own).
    present: Arc<[bool]>,
    /// The rows, each of the seeds' values side by side.
    host: Vec<f32>,
    seeds: usize,
}

impl PackedMetrics {
    pub(super) fn new(
        update: u64,
        critic_only: bool,
        present: Arc<[bool]>,
        host: Vec<f32>,
        seeds: usize,
    ) -> PackedMetrics {
        debug_assert_eq!(host.len(), (present.iter().filter(|p| **p).count() + 1) * seeds);
        PackedMetrics { update, critic_only, present, host, seeds }
    }

    /// The metrics of consecutive seed groups' update (the same program variant, each of its
    /// own seeds) as the one of all their seeds: row r is row r of every part, side by side.
    pub fn join(parts: Vec<PackedMetrics>) -> PackedMetrics {
        let first = &parts[0];
        let (update, critic_only, present) = (first.update, first.critic_only, first.present.clone());
        let seeds = parts.iter().map(|p| p.seeds).sum();
        let mut host = Vec::with_capacity(parts.iter().map(|p| p.host.len()).sum());
        for r in 0..first.host.len() / first.seeds {
            for p in &parts {
                host.extend_from_slice(&p.host[r * p.seeds..(r + 1) * p.seeds]);
            }
        }
        PackedMetrics::new(update, critic_only, present, host, seeds)
    }

    /// (column, the seeds' values) of every metric row.
    fn metric_rows(&self) -> impl Iterator<Item = (usize, &[f32])> {
        let columns = self.present.iter().enumerate().filter(|(_, p)| **p).map(|(j, _)| j);
        columns.zip(self.host.chunks(self.seeds))
    }

    /// The first seed (by index) with a non-finite metric, or whose updated parameters are
    /// not all finite, and what: `critic_loss = NaN`, or a sentence about the parameters.
    pub fn first_non_finite(&self) -> Option<(usize, String)> {
        let params = self.host.chunks(self.seeds).next_back().expect("the parameters' row");
        (0..self.seeds).find_map(|k| {
            let metric = self.metric_rows().find(|(_, row)| !row[k].is_finite()).map(|(j, row)| {
                let name = UpdateMetrics::<f64>::COLUMNS[j].rsplit('/').next().expect("a column name");
                format!("{name} = {}", row[k])
            });
            let what = metric.or_else(|| {
                (params[k] != 1.0)
                    .then(|| "some updated network parameters are non-finite (the losses were finite)".to_string())
            });
            Some((k, what?))
        })
    }

    /// Writes each seed's metrics into `fields[k][column]`, over what an earlier update wrote.
    pub fn write_into(&self, fields: &mut [Vec<Option<f64>>]) {
        for (j, row) in self.metric_rows() {
            for (seed_fields, &v) in fields.iter_mut().zip(row) {
                seed_fields[j] = Some(v as f64);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_are_read_by_column_and_the_first_bad_seed_is_named() {
        let n = UpdateMetrics::<f64>::COLUMNS.len();
        let present: Arc<[bool]> = (0..n).map(|j| j == 0 || j == 2).collect();
        // Two seeds: column 0, column 2, the parameters' row.
        let ok = PackedMetrics::new(1, false, present.clone(), vec![1.0, 2.0, 3.0, 4.0, 1.0, 1.0], 2);
        assert_eq!(ok.first_non_finite(), None);
        let mut fields = vec![vec![None; n]; 2];
        ok.write_into(&mut fields);
        assert_eq!(
            (fields[0][0], fields[1][0], fields[0][2], fields[1][2]),
            (Some(1.0), Some(2.0), Some(3.0), Some(4.0))
        );
        assert!(fields[0][1].is_none());

        let nan = PackedMetrics::new(2, false, present.clone(), vec![1.0, 2.0, 3.0, f32::NAN, 1.0, 1.0], 2);
        let (k, what) = nan.first_non_finite().unwrap();
        let name = UpdateMetrics::<f64>::COLUMNS[2].rsplit('/').next().unwrap();
        assert_eq!((k, what), (1, format!("{name} = NaN")));
        let params = PackedMetrics::new(3, false, present.clone(), vec![1.0, 2.0, 3.0, 4.0, 1.0, 0.0], 2);
        let (k, what) = params.first_non_finite().unwrap();
        assert_eq!(k, 1);
        assert!(what.contains("parameters are non-finite"), "{what}");
    }

    #[test]
    fn seed_groups_join_into_the_layout_of_all_seeds() {
        let present: Arc<[bool]> =
            vec![true; 1].into_iter().chain(vec![false; UpdateMetrics::<f64>::COLUMNS.len() - 1]).collect();
        // Seeds 0 | 1, 2: one metric row, then the parameters' row.
        let first = PackedMetrics::new(4, true, present.clone(), vec![1.0, 1.0], 1);
        let second = PackedMetrics::new(4, true, present.clone(), vec![2.0, 3.0, 1.0, 0.0], 2);
        let all = PackedMetrics::join(vec![first, second]);
        assert_eq!((all.update, all.critic_only, all.seeds), (4, true, 3));
        assert_eq!(all.host, [1.0, 2.0, 3.0, 1.0, 1.0, 0.0]);
        assert_eq!(all.first_non_finite().map(|(k, _)| k), Some(2));
    }
}
