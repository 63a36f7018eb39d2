//! What one compiled update reports, declared once ([`UpdateMetrics`]): the agents fill it in
//! their traced update, the trainer packs it into one device vector and reads it back with one
//! copy (`train/packed.rs`), and the logs write its columns (`metrics.rs`). One definition, so no
//! metric can be computed and not logged, or logged under two names.

/// Declares [`UpdateMetrics`] from one list: field, column name and doc.
macro_rules! update_metrics {
    ($($(#[doc = $doc:literal])+ $field:ident => $column:literal,)+) => {
        /// What one compiled update reports for every seed: `[S]` vectors while traced, one
        /// seed's values on the host. `None` where the algorithm (or, for TD3's delayed steps,
        /// the update variant) does not compute the metric.
        #[derive(Clone, Debug, PartialEq)]
        pub struct UpdateMetrics<T> {
            $($(#[doc = $doc])+ pub $field: Option<T>,)+
        }

        impl<T> Default for UpdateMetrics<T> {
            fn default() -> Self {
                UpdateMetrics { $($field: None,)+ }
            }
        }

        impl<T> UpdateMetrics<T> {
            /// The column of each field, in field order.
            pub const COLUMNS: &'static [&'static str] = &[$($column),+];

            /// The fields in [`UpdateMetrics::COLUMNS`] order.
            pub fn into_vec(self) -> Vec<Option<T>> {
                vec![$(self.$field),+]
            }

            /// The inverse of [`UpdateMetrics::into_vec`].
            pub fn from_vec(values: Vec<Option<T>>) -> Self {
                let mut it = values.into_iter();
                UpdateMetrics { $($field: it.next().flatten(),)+ }
            }
        }
    };
}

update_metrics! {
    /// Critic loss (each agent's scaling: see its doc).
    critic_loss => "losses/critic_loss",
    /// Actor loss of the last actor update.
    actor_loss => "losses/actor_loss",
    /// Protester expectile loss (moderate variants).
    protester_loss => "losses/protester_loss",
    /// Temperature loss (SAC/TQC families).
    alpha_loss => "losses/alpha_loss",
    /// Temperature alpha before this step's update (SAC/TQC families).
    alpha => "train/alpha",
    /// Batch mean of -log pi(a|s) of the actor's sample (SAC/TQC families).
    entropy => "train/entropy",
    /// Batch mean of the critic's TD target (over kept atoms for TQC/MQC).
    mean_target_q => "train/mean_target_q",
    /// Batch mean of V_psi(s) (moderate variants).
    mean_protester_v => "train/mean_protester_v",
}
