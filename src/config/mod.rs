//! Training configuration: the algorithm names, every hyperparameter as a typed field with the
//! paper's default, the TOML / JSON forms written to the run directory and checkpoints, the clap
//! flags that override single fields, and validation before any env or compile work starts.
//!
//! Load order (docs/style.md §7, ripgrep's lowargs -> hiargs), all done by [`resolve`]:
//! [`default_config`]`(algo, env)` -> TOML file (`--config FILE`, any subset of fields) -> flags
//! ([`ConfigOverrides`]) -> [`TrainConfig::validate`]. Defaults: the paper's Appendix C tables and
//! docs/design.md §4; where the paper is silent, SB3 / sb3-contrib 2.x with the RL Zoo MuJoCo
//! settings. Each field's doc names its source and is its `--flag`'s help: [`TrainConfig`],
//! [`ConfigOverrides`] and the per-field checks come from one field list (`train_config!`).
//!
//! `algo.rs`: [`Algo`], its family, [`default_config`]. `check.rs`: the range rules the list names.
//! `value.rs`: how values are written (`1e6`, `auto`). Not here: env ids (the `envs` crate),
//! shapes (the agents). Next to read: `replay.rs`.

mod algo;
mod check;
mod value;

use std::path::Path;

use anyhow::{anyhow, bail, Context, Result};
use serde::{Deserialize, Serialize};

pub use algo::{check_fields_read, default_config, is_humanoid, paper_steps, Algo, Family};
use check::{
    above, at_least, closed, closed_open, finite, open, open_closed, AnyValue, Check, NonBlank, Optional, Seeds, Widths,
};
pub use value::parse_count;
use value::parse_usize;
pub use value::TargetEntropy;

// ---- The field list: TrainConfig, its flags and its rules from one source

// Upper bounds of the counts whose cost is time (`train/memory.rs` bounds those whose cost is
// memory): far above any published setting, low enough that a typo (an extra 000, u64::MAX) is an
// error naming the field, not a run that never ends or a number TOML (i64) cannot hold.

/// Env steps per seed, and every interval counted in env steps: 1000 times the paper's budget.
pub const MAX_STEPS: u64 = 1_000_000_000;
/// Gradient steps per update phase (RL Zoo: 1; REDQ-style update-to-data ratios: 20).
pub const MAX_GRADIENT_STEPS: usize = 10_000;
/// Critics per agent: each is a network of its own in the compiled update (paper: 1 or 2; REDQ: 10).
pub const MAX_CRITICS: usize = 100;
/// Atoms per distributional critic (paper: 25).
pub const MAX_QUANTILES: usize = 1000;
/// Critic updates per actor update (paper: 2).
pub const MAX_POLICY_DELAY: usize = 1000;
/// Episodes per evaluation (paper: 5).
pub const MAX_EVAL_EPISODES: usize = 1000;
/// Seeds trained side by side in one process (paper: 5).
pub const MAX_SEEDS: usize = 1000;

/// The heading of the config flags in `train --help`.
const CONFIG_HELP_HEADING: &str =
    "Training config (defaults: the paper's, per algorithm; a field the algorithm does not read must keep its default)";

/// Expands one field list into [`TrainConfig`] (serde, unknown keys denied), [`ConfigOverrides`]
/// (each field an `Option`: clap flag and partial TOML; same docs), `ConfigOverrides::apply` and
/// the per-field half of [`TrainConfig::validate`]. Entry: `doc; [@serde(attrs)] name: FieldType
/// => FlagType [clap attrs] in rule` (a `check.rs` rule). A field added after run directories
/// exist takes `@serde(default = ..)` with the value that reproduces older runs (`bias_every`: 0),
/// so old `config.toml`s and checkpoints still read; where that is also the new default,
/// `skip_serializing_if` keeps it out of the JSON that names runs (`sweep::run_name`).
macro_rules! train_config {
    ($(
        $(#[doc = $doc:literal])*
        $(@serde($($serde:tt)*))?
        $name:ident : $ty:ty => $flag:ty [$($arg:tt)*] in $rule:expr
    ),* $(,)?) => {
        /// Every hyperparameter and run setting of one training run ([`resolve`]), written to the
        /// run's `config.toml` and as JSON into checkpoints. Unknown keys are errors.
        #[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
        #[serde(deny_unknown_fields)]
        pub struct TrainConfig {
            $( $(#[doc = $doc])* $(#[serde($($serde)*)])? pub $name: $ty, )*
        }

        /// One optional flag per [`TrainConfig`] field (kebab-case: `--learning-starts`,
        /// `--actor-hidden 64,64`), with the field's doc as help. The same struct parses a
        /// partial TOML config file: any subset of fields, unknown keys rejected.
        #[derive(Clone, Debug, Default, PartialEq, clap::Args, Deserialize)]
        #[serde(deny_unknown_fields)]
        #[command(next_help_heading = CONFIG_HELP_HEADING)]
        pub struct ConfigOverrides {
            $( $(#[doc = $doc])* #[arg(long, $($arg)*)] pub $name: Option<$flag>, )*
        }

        impl ConfigOverrides {
            /// Writes every field that is set into `cfg`; unset fields keep `cfg`'s value.
            pub fn apply(&self, cfg: &mut TrainConfig) {
                $( if let Some(v) = &self.$name { cfg.$name = v.clone().into(); } )*
            }
        }

        /// The field names of [`TrainConfig`], in declaration order (the TOML keys).
        pub const FIELD_NAMES: &[&str] = &[$(stringify!($name)),*];

        impl TrainConfig {
            /// Each field against its declared rule, in field order; the first failure wins.
            fn check_fields(&self) -> Result<()> {
                $( Check::<$ty>::check(&$rule, stringify!($name), &self.$name)?; )*
                Ok(())
            }

            /// Copies of `self` with one field set just outside its rule, each with the error
            /// that rule gives for the value: `(field, config, error)`.
            #[cfg(test)]
            fn each_field_just_outside(&self) -> Vec<(&'static str, TrainConfig, String)> {
                let mut out = Vec::new();
                $({
                    let rule = $rule;
                    for v in Check::<$ty>::just_outside(&rule) {
                        let own = Check::<$ty>::check(&rule, stringify!($name), &v)
                            .expect_err(concat!(stringify!($name), ": its rule accepts this"))
                            .to_string();
                        out.push((stringify!($name), TrainConfig { $name: v, ..self.clone() }, own));
                    }
                })*
                out
            }
        }
    };
}

train_config! {
    /// Algorithm, by its paper name (`ddpg`, `ddpg-minq`, `mpg`, `td3`, `mpg-sd`, `sac`, `mac`,
    /// `tqc`, `mqc`). Selects every per-algorithm default below.
    algo: Algo => Algo [] in AnyValue,
    /// Environment id, e.g. `Hopper-v4` (checked by the `envs` crate). `Humanoid-*` changes the
    /// defaults of `steps` and the DDPG-family learning rates (paper, Appendix C).
    env: String => String [] in NonBlank,
    /// Gymnasium constructor options of the environment as `key=value`
    /// (`--env-options ctrl_cost_weight=0.1,terminate_when_unhealthy=false`; the known keys and
    /// defaults: `moderate env info ID`). Default: none, i.e. Gymnasium's defaults (the paper's),
    /// also for a config written before the field existed.
    @serde(default)
    env_options: Vec<String> => Vec<String> [value_delimiter = ',', action = clap::ArgAction::Set] in AnyValue,
    /// The Python that runs a `gym:` env's worker (a user's own, with their env packages);
    /// absent: `MODERATE_GYM_PYTHON`, else the `.deps/gym-python` that `scripts/setup` makes.
    /// Unused by the built-in tasks. Absent from `config.toml` when not set.
    @serde(default, skip_serializing_if = "Option::is_none")
    gym_python: Option<String> => String [] in Optional(NonBlank),
    /// Seeds of the independent agents trained side by side in one process (`--seeds 0,1,2` or
    /// `--seed 3`); seed k of a multi-seed run follows the single-seed run with seed k. Default
    /// `[0]`; the paper reports 5 seeds.
    seeds: Vec<u64> => Vec<u64> [alias = "seed", value_delimiter = ',', action = clap::ArgAction::Set] in Seeds,
    /// Environment steps per seed. Paper: 1e6, 2e6 for Humanoid-v4. Accepts `1e6`.
    steps: u64 => u64 [value_parser = parse_count] in closed(1, MAX_STEPS),
    /// Discount factor gamma. Paper: 0.99.
    gamma: f64 => f64 [] in closed_open(0.0, 1.0),
    /// Polyak (soft target update) rate tau, target <- tau * online + (1 - tau) * target.
    /// Paper (its eta): 0.005.
    tau: f64 => f64 [] in open_closed(0.0, 1.0).labelled("Polyak rate"),
    /// Actor Adam learning rate lambda_pi. Paper: 3e-4 for SAC/MAC/TQC/MQC; 1e-3 for
    /// DDPG/DDPG(min-Q)/MPG/TD3/MPG-SD, 3e-4 on Humanoid-v4 (paper's table; RL Zoo keeps 1e-3
    /// there — we follow the paper).
    actor_lr: f64 => f64 [] in above(0.0),
    /// Critic Adam learning rate lambda_Q; same defaults as `actor_lr` (paper uses one rate).
    critic_lr: f64 => f64 [] in above(0.0),
    /// Protester (expectile value net V_psi) Adam learning rate lambda_V; paper: the same rate as
    /// the critic. Used by the moderate variants only.
    protester_lr: f64 => f64 [] in above(0.0),
    /// Where the protester's expectile loss reads Q(s, a): `buffer`, at the replay buffer's
    /// actions (the paper's loss, eq. proposed_expectile_value_loss; the default), or `policy`,
    /// at a fresh sample a ~ pi(.|s) of the current actor (the paper's defining equation,
    /// eq. lo), the actor loss's own sample. MAC and MQC only: a deterministic actor's pi(.|s)
    /// is the one action pi(s), which has no lower expectile. Absent from `config.toml` when
    /// buffer.
    @serde(default, skip_serializing_if = "ProtesterActions::is_default")
    protester_actions: ProtesterActions => ProtesterActions [] in AnyValue,
    /// Adam learning rate of log(alpha) (SAC/TQC families). SB3 uses the policy's learning rate
    /// for the entropy optimiser: 3e-4. Unused by the deterministic actors.
    alpha_lr: f64 => f64 [] in above(0.0),
    /// Transitions per seed per gradient step. Paper: 256.
    batch_size: usize => usize [value_parser = parse_usize] in at_least(1),
    /// Replay capacity per seed, in transitions (a ring: the oldest are overwritten). Paper: 1e6.
    buffer_size: usize => usize [value_parser = parse_usize] in at_least(1),
    /// Env steps of uniform random actions before the first update (SB3: training starts once
    /// num_timesteps > learning_starts). RL Zoo MuJoCo: 10000. Must be >= batch_size.
    learning_starts: u64 => u64 [value_parser = parse_count] in closed(0, MAX_STEPS),
    /// Cautious weight omega of the moderate target (1-omega) Q_targ + omega V_psi. Paper: 0.2
    /// (MPG, MPG-SD), 0.13 (MAC), 0.01 (MQC); 0 for the baselines (unused there).
    omega: f64 => f64 [] in closed(0.0, 1.0),
    /// Expectile level of the protester's loss (the paper's tau; named `expectile` here because
    /// `tau` is Polyak). Paper: 0.01. Used by the moderate variants only.
    expectile: f64 => f64 [] in open(0.0, 1.0),
    /// Number of critics N. Paper: 1 (DDPG, MPG, MPG-SD, MAC), 2 (DDPG(min-Q), TD3, SAC, TQC,
    /// MQC). Targets take the min over critics (TQC/MQC pool their atoms instead).
    n_critics: usize => usize [value_parser = parse_usize] in closed(1, MAX_CRITICS),
    /// Atoms M per distributional critic (TQC/MQC). Paper: 25. Unused elsewhere.
    n_quantiles: usize => usize [value_parser = parse_usize] in closed(1, MAX_QUANTILES),
    /// Top atoms dropped per critic from the pooled sorted target atoms (TQC/MQC; sb3-contrib's
    /// name). Paper: 2 (k = 23 kept of 25); RL Zoo drops 5 on Hopper.
    top_quantiles_to_drop_per_net: usize => usize [value_parser = parse_usize] in AnyValue,
    /// Critic updates per actor and target update d. Paper: 2 for TD3 and MPG-SD, 1 otherwise.
    policy_delay: usize => usize [value_parser = parse_usize] in closed(1, MAX_POLICY_DELAY),
    /// Std of the target policy smoothing noise, in the normalised action space [-1, 1]. Paper:
    /// 0.2 for TD3 and MPG-SD; 0 (off) for DDPG, DDPG(min-Q), MPG and the SAC/TQC families.
    target_policy_noise: f64 => f64 [] in at_least(0.0),
    /// Clip of the target smoothing noise, clip(N(0, s^2), -c, c). Paper: 0.5 for TD3 and
    /// MPG-SD; 0 where smoothing is off (as SB3's DDPG sets it).
    target_noise_clip: f64 => f64 [] in at_least(0.0),
    /// Std of the Gaussian exploration noise N(0, sigma^2) added in the normalised action space
    /// by the deterministic actors (also during warm-up, as SB3 does). Paper: 0.1; 0 for the
    /// SAC/TQC families (unused: their policy is stochastic).
    action_noise: f64 => f64 [] in at_least(0.0),
    /// Actor hidden layer widths (`--actor-hidden 64,64`). Paper: [400, 300] for the DDPG/TD3
    /// families, [256, 256] for SAC/TQC. ReLU between layers.
    actor_hidden: Vec<usize> => Vec<usize> [value_delimiter = ',', action = clap::ArgAction::Set] in Widths,
    /// Critic (and protester: it has the critic's sizes, our choice — the paper is silent)
    /// hidden layer widths. Paper: as `actor_hidden`.
    critic_hidden: Vec<usize> => Vec<usize> [value_delimiter = ',', action = clap::ArgAction::Set] in Widths,
    /// Target entropy of the temperature loss (SAC/TQC families); absent / `auto` = -dim(A),
    /// SB3's "auto" heuristic. Unused by the deterministic actors.
    target_entropy: Option<f64> => TargetEntropy [allow_hyphen_values = true] in Optional(finite()),
    /// Initial temperature alpha (SAC/TQC families; SB3 "auto_1.0"). Default 1.0.
    initial_alpha: f64 => f64 [] in above(0.0),
    /// Env steps between update phases (SB3 train_freq). RL Zoo MuJoCo: 1.
    train_freq: usize => usize [value_parser = parse_usize] in closed(1, MAX_STEPS as usize),
    /// Gradient steps per update phase (SB3 gradient_steps). RL Zoo MuJoCo: 1.
    gradient_steps: usize => usize [value_parser = parse_usize] in closed(1, MAX_GRADIENT_STEPS),
    /// Env steps between evaluations; 0 = only the final one. Paper setup: 25000.
    eval_every: u64 => u64 [value_parser = parse_count] in closed(0, MAX_STEPS),
    /// Episodes per evaluation, deterministic policy on a separate env. Paper: 5.
    eval_episodes: usize => usize [value_parser = parse_usize] in closed(1, MAX_EVAL_EPISODES),
    /// Env steps between bias evaluations, per seed: the critics' Q(s, a) against the
    /// discounted Monte-Carlo return of the policy from s (the true overestimation bias, TD3
    /// paper §4.1; REDQ, Chen et al. 2021), on an env of its own, into `bias.csv`; 0 = off.
    /// Default: `eval_every` (25000), also when `eval_every` is changed and this is not. A
    /// config written before the field existed reads as 0: those runs had no bias evaluations.
    @serde(default)
    bias_every: u64 => u64 [value_parser = parse_count] in closed(0, MAX_STEPS),
    /// (s, a) pairs kept from the start of each bias episode: later ones would see a
    /// time-limit cut of their return; from the first 350 of a 1000-step episode the lost tail
    /// weighs under gamma^650 (about 0.15% at gamma 0.99). REDQ (Chen et al. 2021): 350.
    @serde(default = "usize_of::<350>")
    bias_pairs_per_episode: usize => usize [value_parser = parse_usize] in closed(1, 100_000),
    /// Bias episodes run until at least this many pairs per seed. REDQ (Chen et al. 2021): 1000.
    @serde(default = "usize_of::<1000>")
    bias_min_pairs: usize => usize [value_parser = parse_usize] in closed(1, 100_000),
    /// Env steps between checkpoints; 0 = only at the end (and on Ctrl-C). Our default: 100000.
    checkpoint_every: u64 => u64 [value_parser = parse_count] in closed(0, MAX_STEPS),
    /// Env steps between rows of training metrics (losses, speeds). Our default: 1000.
    log_every: u64 => u64 [value_parser = parse_count] in closed(1, MAX_STEPS),
    /// Operand precision of every matmul of the compiled programs: `f32`, or `bf16` (mixed
    /// precision: bf16 operands, f32 accumulation; parameters, Adam state, losses and all other
    /// ops stay f32). Default f32. Absent from `config.toml` when f32.
    @serde(default, skip_serializing_if = "MatmulPrecision::is_default")
    matmul_precision: MatmulPrecision => MatmulPrecision [] in AnyValue,
    /// Which library runs the matmuls: `xla` (XLA's own dot, Eigen on CPU; the default) or
    /// `onednn` (a oneDNN matmul in a custom call inside the compiled update; with
    /// `matmul_precision = "bf16"` it reaches the CPU's AMX or AVX-512 BF16 units, which XLA's
    /// dot never does). Where oneDNN cannot run (no library, or no bf16 kernel for bf16
    /// operands) the matmuls stay on XLA's dot with a one-line note; `summary.json` records
    /// what ran. Absent from `config.toml` when xla.
    @serde(default, skip_serializing_if = "DotBackend::is_default")
    dot_backend: DotBackend => DotBackend [] in AnyValue,
    /// Seed groups: 1 = one batched program for all seeds on all cores (the default); G >= 2 =
    /// the seeds split into G contiguous groups, each updated by a single-threaded program on a
    /// thread of its own (`train/groups.rs`), at most one per seed; 0 = one group per core, at
    /// most one per seed. The results agree with the batched program's to float
    /// reassociation; a run repeats bitwise at the same count. Absent from `config.toml` when 1.
    @serde(default = "usize_of::<1>", skip_serializing_if = "is_usize::<1>")
    seed_groups: usize => usize [value_parser = parse_usize] in AnyValue,
}

// Serde's default `N` of a field added later, and its `skip_serializing_if`. The bias fields'
// values in a config from before them (070ab52) are REDQ's, as `default_config` has them; with
// `bias_every` absent, hence 0, they are not used.
fn usize_of<const N: usize>() -> usize {
    N
}

fn is_usize<const N: usize>(n: &usize) -> bool {
    *n == N
}

/// Declares a config field's enum from `Variant = "name"`s, the first the default: `name` (TOML,
/// JSON, flag) and `is_default`, which keeps the default out of configs (`skip_serializing_if`).
macro_rules! config_enum {
    (
        $(#[doc = $doc:literal])* $enum:ident {
            $(#[doc = $first_doc:literal])* $first:ident = $first_name:literal,
            $($(#[doc = $vdoc:literal])* $variant:ident = $vname:literal,)*
        }
    ) => {
        $(#[doc = $doc])*
        #[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize, clap::ValueEnum)]
        #[serde(rename_all = "lowercase")]
        pub enum $enum {
            $(#[doc = $first_doc])*
            #[default]
            $first,
            $($(#[doc = $vdoc])* $variant,)*
        }

        impl $enum {
            /// The name in TOML, JSON and the flag.
            pub fn name(self) -> &'static str {
                match self {
                    $enum::$first => $first_name,
                    $($enum::$variant => $vname,)*
                }
            }

            /// True for the default, which configs leave out.
            pub fn is_default(&self) -> bool {
                *self == $enum::$first
            }
        }
    };
}

config_enum! {
    /// [`TrainConfig::matmul_precision`]'s values (`graphs::ops::MatmulPrecision` on the config
    /// side: names for TOML, JSON and the flag).
    MatmulPrecision {
        /// f32 operands.
        F32 = "f32",
        /// bf16 operands, f32 accumulation.
        Bf16 = "bf16",
    }
}

impl From<MatmulPrecision> for graphs::ops::MatmulPrecision {
    fn from(p: MatmulPrecision) -> Self {
        match p {
            MatmulPrecision::F32 => graphs::ops::MatmulPrecision::F32,
            MatmulPrecision::Bf16 => graphs::ops::MatmulPrecision::Bf16,
        }
    }
}

config_enum! {
    /// [`TrainConfig::protester_actions`]'s values: which actions the protester's Q(s, a) is at.
    ProtesterActions {
        /// The replay buffer's actions of the batch (the paper's loss).
        Buffer = "buffer",
        /// A sample of the current policy at each state of the batch.
        Policy = "policy",
    }
}

config_enum! {
    /// [`TrainConfig::dot_backend`]'s values (`graphs::prims::DotBackend` on the config side).
    DotBackend {
        /// XLA's own dot.
        Xla = "xla",
        /// oneDNN's matmul through an XLA FFI custom call.
        Onednn = "onednn",
    }
}

// ---- Load order

/// The effective configuration: `default_config(algo, env)` -> the TOML file (any subset of the
/// keys; a bad key or value names the file, key and line) -> the flags, then
/// [`TrainConfig::validate`] and [`check_fields_read`]. `algo` and `env` come from the flags, else
/// the file. A resumed run's config is not resolved again, so older runs still resume.
pub fn resolve(file: Option<&Path>, flags: &ConfigOverrides) -> Result<TrainConfig> {
    let from_file = match file {
        Some(path) => {
            let text =
                std::fs::read_to_string(path).with_context(|| format!("cannot read config file {}", path.display()))?;
            toml::from_str(&text).map_err(|e| anyhow!("config file {}: {e}", path.display()))?
        }
        None => ConfigOverrides::default(),
    };
    let algo = flags
        .algo
        .or(from_file.algo)
        .ok_or_else(|| anyhow!("no algorithm given: pass --algo (one of {})", Algo::known_names()))?;
    let env = flags
        .env
        .clone()
        .or_else(|| from_file.env.clone())
        .ok_or_else(|| anyhow!("no environment given: pass --env (e.g. Hopper-v4)"))?;
    let mut cfg = default_config(algo, &env);
    from_file.apply(&mut cfg);
    flags.apply(&mut cfg);
    cfg.follow_eval_interval(from_file.bias_every.is_some() || flags.bias_every.is_some());
    cfg.validate()?;
    check_fields_read(&cfg)?;
    Ok(cfg)
}

// ---- Validation and serialised forms

impl TrainConfig {
    /// Each field's rule, the relations between fields, a registered env id and `key=value`
    /// options; the error names the field and value. It reads only the config, so it holds on
    /// every machine alike: what depends on the task's model or this machine's memory is
    /// `train::preflight`'s, before any run directory exists.
    pub fn validate(&self) -> Result<()> {
        self.validate_alone()?;
        // A Gymnasium id is checked where its worker makes it (the preflight): what it names
        // depends on the Python's packages, not on the config.
        if envs::gym::is_gym_id(&self.env) {
            if self.env.len() == envs::gym::PREFIX.len() {
                bail!("env = {:?}: no Gymnasium id after `{}` (e.g. gym:Pendulum-v1)", self.env, envs::gym::PREFIX);
            }
        } else if !envs::ids().contains(&self.env.as_str()) {
            bail!(
                "env = {:?}: unknown env id; known ids: {} (or any Gymnasium env as {}ID)",
                self.env,
                envs::ids().join(", "),
                envs::gym::PREFIX
            );
        }
        envs::parse_options(&self.env_options).context("env_options")?;
        Ok(())
    }

    /// Makes `gym:` envs of this process run with the config's `gym_python` (else
    /// `MODERATE_GYM_PYTHON`, else `.deps/gym-python`); called before any env is made from it.
    pub fn use_gym_python(&self) {
        envs::gym::set_python(self.gym_python.as_ref().map(std::path::PathBuf::from));
    }

    /// Each field, then the relations between fields.
    fn validate_alone(&self) -> Result<()> {
        self.check_fields()?;
        if self.batch_size > self.buffer_size {
            bail!("batch_size = {} is larger than buffer_size = {}", self.batch_size, self.buffer_size);
        }
        // The first update samples from a buffer holding about learning_starts transitions.
        if self.learning_starts < self.batch_size as u64 {
            bail!(
                "learning_starts = {} is smaller than batch_size = {}: the first batch would be \
                 larger than the buffer's fill",
                self.learning_starts,
                self.batch_size
            );
        }
        if self.seed_groups > self.seeds.len() {
            bail!(
                "seed_groups = {} is more than the {} seed(s) of the run: each group holds at least one seed",
                self.seed_groups,
                self.seeds.len()
            );
        }
        if self.protester_actions == ProtesterActions::Policy && self.algo.is_moderate() && self.algo.is_deterministic()
        {
            bail!(
                "protester_actions = \"policy\" is for the moderate variants with a stochastic actor (mac, mqc): \
                 {}'s deterministic actor puts all of pi(.|s) on the one action pi(s), so the expectile of \
                 Q(s, a ~ pi(.|s)) would be Q(s, pi(s)) itself, no lower bound (leave it out, or train --algo mac)",
                self.algo
            );
        }
        if self.top_quantiles_to_drop_per_net >= self.n_quantiles {
            bail!(
                "top_quantiles_to_drop_per_net = {} leaves no atom of n_quantiles = {}",
                self.top_quantiles_to_drop_per_net,
                self.n_quantiles
            );
        }
        Ok(())
    }

    /// The seed groups the trainer runs: `seed_groups`, or for 0 one per core, at most one per seed.
    pub fn seed_group_count(&self) -> usize {
        match self.seed_groups {
            0 => std::thread::available_parallelism().map_or(1, |n| n.get()).min(self.seeds.len()),
            n => n,
        }
    }

    /// Unless `bias_every` was `given`, it follows `eval_every` (which may have been changed).
    pub fn follow_eval_interval(&mut self, given: bool) {
        if !given {
            self.bias_every = self.eval_every;
        }
    }

    /// The configured target entropy, or -dim(A) (SB3 "auto").
    pub fn target_entropy_for(&self, action_dim: usize) -> f64 {
        self.target_entropy.unwrap_or(-(action_dim as f64))
    }

    /// The TOML text written to `config.toml` in the run directory (every field).
    pub fn to_toml_string(&self) -> Result<String> {
        toml::to_string(self).context("serialising the config to TOML")
    }

    /// Parses [`TrainConfig::to_toml_string`]'s output; unknown or missing keys are errors.
    pub fn from_toml_str(text: &str) -> Result<TrainConfig> {
        toml::from_str(text).map_err(|e| anyhow!("config TOML: {e}"))
    }

    /// One-line JSON, for checkpoint metadata; floats round-trip exactly (float_roundtrip).
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("a TrainConfig always serialises to JSON")
    }

    /// Parses [`TrainConfig::to_json`]'s output; unknown or missing keys are errors.
    pub fn from_json(text: &str) -> Result<TrainConfig> {
        serde_json::from_str(text).map_err(|e| anyhow!("config JSON: {e}"))
    }
}

#[cfg(test)]
mod tests;
