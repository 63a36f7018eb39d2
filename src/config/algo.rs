//! The paper's nine algorithms ([`Algo`]), the base family of each, and [`default_config`]: the
//! paper's hyperparameters per algorithm and environment. The fields and their ranges are
//! `mod.rs`'s. Next to read: `agents/mod.rs` (picks the agent file by [`Family`]).

use std::fmt;
use std::str::FromStr;

use anyhow::{anyhow, bail, Result};
use serde::{Deserialize, Deserializer, Serialize, Serializer};

use super::{DotBackend, MatmulPrecision, ProtesterActions, TrainConfig};

// ---- Algorithms

/// [`Algo`], clap's value names, [`Algo::ALL`], [`Algo::name`], [`Algo::family`] and
/// [`Algo::baseline`] from one `Variant = "name" (family F, baseline B)` list.
macro_rules! algos {
    ($( $(#[doc = $doc:literal])* $variant:ident = $name:literal
        (family $family:ident, baseline $baseline:ident), )*) => {
        /// The nine algorithms of the paper, under the paper's names (`--algo`).
        #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, clap::ValueEnum)]
        pub enum Algo {
            $( $(#[doc = $doc])* #[value(name = $name)] $variant, )*
        }

        impl Algo {
            /// Every algorithm, in the paper's table order.
            pub const ALL: [Algo; [$($name),*].len()] = [$(Algo::$variant),*];

            /// The CLI / paper name (`ddpg-minq`, `mpg-sd`, ...).
            pub fn name(self) -> &'static str {
                match self {
                    $( Algo::$variant => $name, )*
                }
            }

            /// The base algorithm family (selects the agent file).
            pub fn family(self) -> Family {
                match self {
                    $( Algo::$variant => Family::$family, )*
                }
            }

            /// The baseline a moderate variant is compared against in the paper (MPG -> DDPG,
            /// MPG-SD -> TD3, MAC -> SAC, MQC -> TQC); a baseline maps to itself.
            pub fn baseline(self) -> Algo {
                match self {
                    $( Algo::$variant => Algo::$baseline, )*
                }
            }
        }
    };
}

algos! {
    /// DDPG: one critic, deterministic actor.
    Ddpg = "ddpg" (family Ddpg, baseline Ddpg),
    /// DDPG(min-Q): DDPG with two critics and the min of their targets.
    DdpgMinQ = "ddpg-minq" (family Ddpg, baseline DdpgMinQ),
    /// MPG: DDPG's single critic plus a protester and the moderate target.
    Mpg = "mpg" (family Ddpg, baseline Ddpg),
    /// TD3: two critics, target policy smoothing, delayed actor updates.
    Td3 = "td3" (family Td3, baseline Td3),
    /// MPG-SD: TD3's smoothing and delay with one critic plus a protester.
    MpgSd = "mpg-sd" (family Td3, baseline Td3),
    /// SAC(min-Q): two critics, tanh-Gaussian actor, tuned temperature.
    Sac = "sac" (family Sac, baseline Sac),
    /// MAC: SAC with one critic plus a protester.
    Mac = "mac" (family Sac, baseline Sac),
    /// TQC: two distributional critics, truncated pooled atoms.
    Tqc = "tqc" (family Tqc, baseline Tqc),
    /// MQC: TQC plus a protester.
    Mqc = "mqc" (family Tqc, baseline Tqc),
}

/// The base algorithm an [`Algo`] is built on (one agent file each in `agents/`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Family {
    /// DDPG, DDPG(min-Q), MPG: deterministic actor, no smoothing, no delay.
    Ddpg,
    /// TD3, MPG-SD: deterministic actor, target smoothing, delayed updates.
    Td3,
    /// SAC, MAC: stochastic actor, entropy temperature.
    Sac,
    /// TQC, MQC: SAC's actor with distributional critics.
    Tqc,
}

impl Algo {
    /// True for the paper's moderate variants (MPG, MPG-SD, MAC, MQC): they add a protester
    /// V_psi and the moderate target to their base algorithm.
    pub fn is_moderate(self) -> bool {
        self.baseline() != self
    }

    /// True for the deterministic-actor families (DDPG, TD3): action noise, no temperature.
    pub fn is_deterministic(self) -> bool {
        matches!(self.family(), Family::Ddpg | Family::Td3)
    }

    /// True for the entropy-regularised families (SAC, TQC): they tune alpha.
    pub fn uses_entropy(self) -> bool {
        !self.is_deterministic()
    }

    /// True for TQC and MQC, whose critics output atoms.
    pub fn is_distributional(self) -> bool {
        self.family() == Family::Tqc
    }

    pub(super) fn known_names() -> String {
        Algo::ALL.iter().map(|a| a.name()).collect::<Vec<_>>().join(", ")
    }
}

impl fmt::Display for Algo {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Algo {
    type Err = anyhow::Error;

    fn from_str(s: &str) -> Result<Algo> {
        Algo::ALL
            .into_iter()
            .find(|a| a.name().eq_ignore_ascii_case(s.trim()))
            .ok_or_else(|| anyhow!("unknown algorithm `{s}`; known: {}", Algo::known_names()))
    }
}

// Serialised by name, so config.toml reads `algo = "mpg-sd"` and a bad name gets FromStr's
// message listing the known ones.
impl Serialize for Algo {
    fn serialize<S: Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        s.serialize_str(self.name())
    }
}

impl<'de> Deserialize<'de> for Algo {
    fn deserialize<D: Deserializer<'de>>(d: D) -> std::result::Result<Algo, D::Error> {
        String::deserialize(d)?.parse().map_err(serde::de::Error::custom)
    }
}

/// True when `env` names the Humanoid task (any version: `Humanoid-v4`, `Humanoid-v5`), not
/// HumanoidStandup. The paper gives Humanoid its own step budget and DDPG-family learning rate.
pub fn is_humanoid(env: &str) -> bool {
    env.split("-v").next() == Some("Humanoid")
}

/// The env steps per seed the paper trains for on `env`: 1e6, and 2e6 on Humanoid.
pub fn paper_steps(env: &str) -> u64 {
    if is_humanoid(env) {
        2_000_000
    } else {
        1_000_000
    }
}

// ---- Fields only some algorithms read

/// Config fields that only some algorithms read, whether an algorithm does, and which do in words.
type ReadBy = (&'static [&'static str], fn(Algo) -> bool, &'static str);

const ALGORITHM_FIELDS: [ReadBy; 5] = [
    (&["omega", "expectile", "protester_lr"], Algo::is_moderate, "the moderate variants (mpg, mpg-sd, mac, mqc)"),
    (
        &["protester_actions"],
        |algo| algo.is_moderate() && algo.uses_entropy(),
        "the moderate variants with a stochastic actor (mac, mqc)",
    ),
    (
        &["policy_delay", "target_policy_noise", "target_noise_clip", "action_noise"],
        Algo::is_deterministic,
        "the deterministic actors (ddpg, ddpg-minq, mpg, td3, mpg-sd)",
    ),
    (
        &["alpha_lr", "initial_alpha", "target_entropy"],
        Algo::uses_entropy,
        "the entropy-regularised algorithms (sac, mac, tqc, mqc)",
    ),
    (
        &["n_quantiles", "top_quantiles_to_drop_per_net"],
        Algo::is_distributional,
        "the distributional critics of tqc and mqc",
    ),
];

/// Refuses a field its algorithm does not read ([`ALGORITHM_FIELDS`]) set to anything but that
/// algorithm's default (`--algo td3 --omega 0.2` would train plain TD3 under a config saying
/// omega = 0.2), naming the field, its value, who reads it and, where there is one, the moderate
/// variant of this baseline that does. Also refuses `n_critics` != 1 on MPG, MPG-SD and MAC.
pub fn check_fields_read(cfg: &TrainConfig) -> Result<()> {
    let set = serde_json::to_value(cfg).expect("a config serialises");
    let default = serde_json::to_value(default_config(cfg.algo, &cfg.env)).expect("a config serialises");
    for (fields, reads, who) in ALGORITHM_FIELDS.iter().filter(|g| !(g.1)(cfg.algo)) {
        if let Some(field) = fields.iter().find(|f| set[**f] != default[**f]) {
            // Only a baseline's own moderate variant can read what the baseline does not.
            let variant = Algo::ALL.into_iter().find(|m| reads(*m) && m.baseline() == cfg.algo);
            let instead = variant
                .map(|v| format!("; for {} with the moderate target, train --algo {v}", cfg.algo))
                .unwrap_or_default();
            return Err(anyhow!(
                "{field} = {} has no effect on {}: only {} read it (leave it out{instead})",
                set[*field],
                cfg.algo,
                who
            ));
        }
    }
    // MPG, MPG-SD and MAC mix the protester with one target critic (`moderate::next_q`): more
    // critics would be trained but never enter the target, a variant the paper does not define.
    let scalar_moderate = cfg.algo.is_moderate() && !cfg.algo.is_distributional();
    if scalar_moderate && cfg.n_critics != 1 {
        bail!(
            "n_critics = {} on {}: its moderate target mixes the protester with the one target critic \
             the paper gives it, so more critics would be trained but never enter the target (leave \
             n_critics out; mqc is the moderate variant with several critics)",
            cfg.n_critics,
            cfg.algo
        );
    }
    Ok(())
}

// ---- Defaults

/// The paper's configuration of `algo` on `env` (Appendix C, docs/design.md §4).
pub fn default_config(algo: Algo, env: &str) -> TrainConfig {
    let deterministic = algo.is_deterministic();
    // Paper: 1e-3 for the deterministic actors except Humanoid (3e-4); 3e-4 for SAC/TQC.
    let lr = if deterministic && !is_humanoid(env) { 1e-3 } else { 3e-4 };
    let hidden = if deterministic { vec![400, 300] } else { vec![256, 256] };
    let smoothing = algo.family() == Family::Td3;
    TrainConfig {
        algo,
        env: env.to_string(),
        env_options: vec![],
        gym_python: None,
        seeds: vec![0],
        steps: paper_steps(env),
        gamma: 0.99,
        tau: 0.005,
        actor_lr: lr,
        critic_lr: lr,
        protester_lr: lr,
        protester_actions: ProtesterActions::Buffer,
        alpha_lr: 3e-4,
        batch_size: 256,
        buffer_size: 1_000_000,
        learning_starts: 10_000,
        omega: match algo {
            Algo::Mpg | Algo::MpgSd => 0.2,
            Algo::Mac => 0.13,
            Algo::Mqc => 0.01,
            _ => 0.0,
        },
        expectile: 0.01,
        n_critics: match algo {
            Algo::Ddpg | Algo::Mpg | Algo::MpgSd | Algo::Mac => 1,
            Algo::DdpgMinQ | Algo::Td3 | Algo::Sac | Algo::Tqc | Algo::Mqc => 2,
        },
        n_quantiles: 25,
        top_quantiles_to_drop_per_net: 2,
        policy_delay: if smoothing { 2 } else { 1 },
        target_policy_noise: if smoothing { 0.2 } else { 0.0 },
        target_noise_clip: if smoothing { 0.5 } else { 0.0 },
        action_noise: if deterministic { 0.1 } else { 0.0 },
        actor_hidden: hidden.clone(),
        critic_hidden: hidden,
        target_entropy: None,
        initial_alpha: 1.0,
        train_freq: 1,
        gradient_steps: 1,
        eval_every: 25_000,
        eval_episodes: 5,
        bias_every: 25_000,
        bias_pairs_per_episode: 350,
        bias_min_pairs: 1000,
        checkpoint_every: 100_000,
        log_every: 1_000,
        matmul_precision: MatmulPrecision::F32,
        dot_backend: DotBackend::Xla,
        seed_groups: 1,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn algo_names_round_trip() {
        for a in Algo::ALL {
            assert_eq!(a.name().parse::<Algo>().unwrap(), a);
            assert_eq!(a.to_string(), a.name());
            // clap's name equals ours.
            use clap::ValueEnum;
            assert_eq!(a.to_possible_value().unwrap().get_name(), a.name());
        }
        crate::assert_contains("sac2".parse::<Algo>().unwrap_err(), &["sac2", "ddpg-minq", "mqc"]);
        let moderate: Vec<_> = Algo::ALL.into_iter().filter(|a| a.is_moderate()).collect();
        assert_eq!(moderate, [Algo::Mpg, Algo::MpgSd, Algo::Mac, Algo::Mqc]);
        assert_eq!(Algo::MpgSd.family(), Family::Td3);
        assert_eq!(Algo::DdpgMinQ.family(), Family::Ddpg);
        assert_eq!(Algo::Mqc.baseline(), Algo::Tqc);
        assert!(Algo::Mac.uses_entropy() && !Algo::Mpg.uses_entropy());
    }

    #[test]
    fn paper_defaults() {
        let c = default_config(Algo::Mac, "Hopper-v4");
        assert_eq!((c.omega, c.expectile, c.n_critics), (0.13, 0.01, 1));
        assert_eq!(c.actor_hidden, vec![256, 256]);
        assert_eq!((c.actor_lr, c.critic_lr, c.protester_lr), (3e-4, 3e-4, 3e-4));
        assert_eq!((c.batch_size, c.buffer_size, c.learning_starts), (256, 1_000_000, 10_000));
        assert_eq!((c.gamma, c.tau, c.steps), (0.99, 0.005, 1_000_000));

        let c = default_config(Algo::MpgSd, "Walker2d-v4");
        assert_eq!((c.omega, c.n_critics, c.policy_delay), (0.2, 1, 2));
        assert_eq!((c.target_policy_noise, c.target_noise_clip, c.action_noise), (0.2, 0.5, 0.1));
        assert_eq!(c.critic_hidden, vec![400, 300]);
        assert_eq!(c.actor_lr, 1e-3);

        let c = default_config(Algo::Mqc, "Ant-v4");
        assert_eq!((c.omega, c.n_critics, c.n_quantiles, c.top_quantiles_to_drop_per_net), (0.01, 2, 25, 2));
        let c = default_config(Algo::DdpgMinQ, "Ant-v4");
        assert_eq!((c.n_critics, c.policy_delay, c.target_noise_clip), (2, 1, 0.0));
        for a in Algo::ALL {
            default_config(a, "Hopper-v4").validate().unwrap();
            default_config(a, "Humanoid-v4").validate().unwrap();
        }
        // Humanoid's budget and the deterministic actors' rates there; not HumanoidStandup's.
        let c = default_config(Algo::Td3, "Humanoid-v4");
        assert_eq!((c.steps, c.actor_lr, c.critic_lr), (2_000_000, 3e-4, 3e-4));
        let c = default_config(Algo::Sac, "Humanoid-v4");
        assert_eq!((c.steps, c.actor_lr), (2_000_000, 3e-4));
        let c = default_config(Algo::Td3, "HumanoidStandup-v4");
        assert_eq!((c.steps, c.actor_lr), (1_000_000, 1e-3));
    }

    #[test]
    fn a_field_the_algorithm_does_not_read_is_refused_unless_it_keeps_its_default() {
        let with = |algo: Algo, change: fn(&mut TrainConfig)| {
            let mut c = default_config(algo, "Hopper-v4");
            change(&mut c);
            check_fields_read(&c).map_err(|e| e.to_string())
        };
        // Every listed field is a key of the config (a misspelt one would compare two nulls).
        for name in ALGORITHM_FIELDS.iter().flat_map(|g| g.0) {
            assert!(super::super::FIELD_NAMES.contains(name), "{name}");
        }
        for a in Algo::ALL {
            with(a, |_| {}).unwrap();
        }
        let err = with(Algo::Td3, |c| c.omega = 0.2).unwrap_err();
        assert!(err.contains("omega = 0.2 has no effect on td3") && err.contains("train --algo mpg-sd"), "{err}");
        let err = with(Algo::DdpgMinQ, |c| c.expectile = 0.1).unwrap_err();
        assert!(err.contains("expectile = 0.1 has no effect on ddpg-minq") && !err.contains("--algo"), "{err}");
        let err = with(Algo::Sac, |c| c.policy_delay = 2).unwrap_err();
        assert!(err.contains("policy_delay = 2 has no effect on sac: only the deterministic actors"), "{err}");
        crate::assert_contains(with(Algo::Sac, |c| c.action_noise = 0.3).unwrap_err(), &["action_noise = 0.3"]);
        let err = with(Algo::Ddpg, |c| c.target_entropy = Some(-2.0)).unwrap_err();
        assert!(err.contains("target_entropy = -2.0 has no effect on ddpg"), "{err}");
        let err = with(Algo::Mac, |c| c.n_quantiles = 10).unwrap_err();
        assert!(err.contains("n_quantiles = 10 has no effect on mac"), "{err}");
        // What an algorithm reads may change; its own defaults restated pass.
        with(Algo::Mac, |c| (c.omega, c.expectile, c.protester_lr, c.initial_alpha) = (0.5, 0.1, 1e-4, 0.2)).unwrap();
        with(Algo::Ddpg, |c| (c.policy_delay, c.target_policy_noise, c.action_noise) = (2, 0.2, 0.3)).unwrap();
        with(Algo::Mqc, |c| (c.n_quantiles, c.top_quantiles_to_drop_per_net) = (10, 1)).unwrap();
        with(Algo::Td3, |c| c.omega = 0.0).unwrap();
        // The moderate target of the scalar critics reads one critic; MQC's pools several.
        let err = with(Algo::Mac, |c| c.n_critics = 2).unwrap_err();
        assert!(err.contains("n_critics = 2 on mac") && err.contains("never enter the target"), "{err}");
        assert!(with(Algo::MpgSd, |c| c.n_critics = 3).is_err());
        with(Algo::Mqc, |c| c.n_critics = 3).unwrap();
        with(Algo::Ddpg, |c| c.n_critics = 2).unwrap();
        // The protester's rate follows the actor's on Humanoid: judged against that default.
        let mut c = default_config(Algo::Td3, "Humanoid-v4");
        assert_eq!(c.protester_lr, 3e-4);
        check_fields_read(&c).unwrap();
        c.protester_lr = 1e-3;
        assert!(check_fields_read(&c).unwrap_err().to_string().contains("protester_lr"));
    }

    #[test]
    fn the_policy_actions_protester_is_for_the_stochastic_moderate_actors_only() {
        let policy =
            |algo| TrainConfig { protester_actions: ProtesterActions::Policy, ..default_config(algo, "Hopper-v4") };
        for algo in [Algo::Mac, Algo::Mqc] {
            let c = policy(algo);
            c.validate().unwrap();
            check_fields_read(&c).unwrap();
            assert!(c.to_toml_string().unwrap().contains("protester_actions = \"policy\""));
        }
        // Why not on a deterministic actor, by name.
        for algo in [Algo::Mpg, Algo::MpgSd] {
            let err = policy(algo).validate().unwrap_err().to_string();
            assert!(err.contains(&format!("{algo}'s deterministic actor")) && err.contains("no lower bound"), "{err}");
        }
        // A baseline reads no protester; SAC is pointed to MAC, TD3 to no variant.
        let err = check_fields_read(&policy(Algo::Sac)).unwrap_err().to_string();
        crate::assert_contains(err, &["protester_actions = \"policy\" has no effect on sac", "--algo mac"]);
        let err = check_fields_read(&policy(Algo::Td3)).unwrap_err().to_string();
        assert!(err.contains("has no effect on td3") && !err.contains("--algo"), "{err}");
        // The default is left out of config.toml, so configs and run names from before the field
        // are unchanged, and a config without it reads as the buffer's actions.
        let c = default_config(Algo::Mac, "Hopper-v4");
        assert!(!c.to_toml_string().unwrap().contains("protester_actions"));
        assert_eq!(
            TrainConfig::from_toml_str(&c.to_toml_string().unwrap()).unwrap().protester_actions,
            ProtesterActions::Buffer
        );
    }
}
