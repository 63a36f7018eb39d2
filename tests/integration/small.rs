//! The small run most tests train: Pendulum-v1 with 32-unit networks, batches of 32 from a
//! 3,000-transition buffer after 200 random steps, rows every 100 steps, no evaluations or
//! checkpoints unless a test asks for them. One definition, as a config and as `train` flags,
//! so that tests which compile the same programs share them (and the compile cache's entries).

use moderate::config::{default_config, Algo, TrainConfig};

/// The small run of `algo` on `env` for `steps` steps.
pub fn config(algo: Algo, env: &str, steps: u64) -> TrainConfig {
    let mut c = default_config(algo, env);
    c.steps = steps;
    c.learning_starts = 200;
    c.batch_size = 32;
    c.buffer_size = 3000;
    c.actor_hidden = vec![32, 32];
    c.critic_hidden = vec![32, 32];
    c.eval_every = 0;
    c.eval_episodes = 1;
    c.log_every = 100;
    c.checkpoint_every = 0;
    c
}

/// The same settings as `moderate train` flags (`--algo`, `--env` and `--steps` are the test's).
pub const FLAGS: [(&str, &str); 9] = [
    ("--learning-starts", "200"),
    ("--batch-size", "32"),
    ("--buffer-size", "3000"),
    ("--actor-hidden", "32,32"),
    ("--critic-hidden", "32,32"),
    ("--eval-every", "0"),
    ("--eval-episodes", "1"),
    ("--log-every", "100"),
    ("--checkpoint-every", "0"),
];

/// The same settings as `--set field=value` values of `moderate sweep plan`, `over`
/// (`field=value`) replacing or adding fields.
pub fn settings(over: &[&str]) -> Vec<String> {
    let field = |s: &str| s.split('=').next().unwrap_or_default().to_string();
    let ours = FLAGS.iter().map(|(flag, value)| format!("{}={value}", flag.trim_start_matches("--").replace('-', "_")));
    ours.filter(|s| !over.iter().any(|o| field(o) == field(s))).chain(over.iter().map(|s| s.to_string())).collect()
}

/// `moderate train --algo ALGO --env ENV --steps STEPS` with the small run's flags, `over`
/// replacing or adding flags (`("--log-every", "50")`): what the CLI tests train.
pub fn train_args(algo: &str, env: &str, steps: u64, over: &[(&str, &str)]) -> Vec<String> {
    let mut args: Vec<String> = vec!["train".into(), "--algo".into(), algo.into(), "--env".into(), env.into()];
    args.extend(["--steps".to_string(), steps.to_string()]);
    for (flag, value) in FLAGS.iter().filter(|(f, _)| !over.iter().any(|(g, _)| g == f)).chain(over) {
        args.extend([flag.to_string(), value.to_string()]);
    }
    args
}
