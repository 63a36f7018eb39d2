//! Learning: on Pendulum-v1 each of the nine algorithms reaches a mean evaluation return of at
//! least -400 within 20,000 steps (seed 0). Settings for the test (stated here, the only
//! departures from the paper's defaults): hidden layers [64, 64], learning_starts 1,000,
//! buffer 20,000, and the RL Zoo's Pendulum discount gamma = 0.98. A random policy scores
//! about -1,200; -400 means the pendulum is swung up and held in most episodes.
//!
//! Each test evaluates every 1,000 steps (5 episodes, deterministic policy) and stops at its
//! first evaluation at or above the bar: evaluation has its own envs and seeds, so a run's
//! training is the same whether or not it is evaluated, and the step it passes at is printed.
//!
//! `td3_learns_pendulum_bf16`: the same test with bf16 matmul operands (`matmul_precision =
//! "bf16"`: f32 parameters, Adam state, accumulation and losses), at the same bar, for a
//! deterministic actor: the precision is a property of the shared dot lowering, and
//! `tests/integration/agents_steps.rs` checks every family's update math at it (`*_bf16`,
//! Gaussian and distributional critics included).
//!
//! `mac_learns_gymnasiums_pendulum_through_the_worker`: MAC on `gym:Pendulum-v1`, Gymnasium's
//! own env in the run's Python worker, at the same bar.
//!
//! `sac_learns_pendulum_onednn`: on the oneDNN dot backend (`dot_backend = "onednn"`, bf16
//! operands where the CPU has a oneDNN bf16 kernel), at the same bar, for a Gaussian actor, so
//! that between them the two variants learn with both kinds of actor. The backend is a
//! property of the shared dot lowering, like the precision, and
//! `tests/integration/agents_steps.rs` checks every family's update math on it (`*_onednn`:
//! deterministic, Gaussian and distributional critics, moderate targets included) while
//! `dot_backend.rs` follows a whole oneDNN run against the XLA one to rounding.

use moderate::config::{default_config, Algo, DotBackend, MatmulPrecision};
use moderate::train::Trainer;

fn learns(algo: Algo) {
    learns_at(algo, MatmulPrecision::F32)
}

fn learns_at(algo: Algo, precision: MatmulPrecision) {
    learns_with(algo, precision, DotBackend::Xla)
}

/// On the oneDNN backend at its numerics contract, bf16 operands (f32 where this CPU has no
/// oneDNN bf16 kernel: neither AMX nor AVX-512 BF16).
fn learns_on_onednn(algo: Algo) {
    assert_eq!(graphs::onednn::unavailable(), None, "the oneDNN library is part of the set-up");
    let precision = if graphs::onednn::bf16_supported() { MatmulPrecision::Bf16 } else { MatmulPrecision::F32 };
    learns_with(algo, precision, DotBackend::Onednn)
}

fn learns_with(algo: Algo, precision: MatmulPrecision, backend: DotBackend) {
    learns_on(algo, precision, backend, "Pendulum-v1")
}

fn learns_on(algo: Algo, precision: MatmulPrecision, backend: DotBackend, env: &str) {
    let mut c = default_config(algo, env);
    c.matmul_precision = precision;
    c.dot_backend = backend;
    c.steps = 20_000;
    c.learning_starts = 1_000;
    c.buffer_size = 20_000;
    c.gamma = 0.98;
    c.actor_hidden = vec![64, 64];
    c.critic_hidden = vec![64, 64];
    c.eval_every = 0;
    c.eval_episodes = 5;
    c.log_every = 1000;
    c.checkpoint_every = 0;
    let (steps, learning_starts) = (c.steps, c.learning_starts);
    let dir = tempfile::tempdir().unwrap();
    let mut t = Trainer::new(c, dir.path()).unwrap();
    t.progress_bar = false;
    let mut evaluations = vec![];
    while t.step() < steps {
        t.train_step().unwrap();
        if t.step().is_multiple_of(EVAL_EVERY) && t.step() > learning_starts {
            let (mean, std) = t.evaluate(5).unwrap()[0];
            evaluations.push(format!("{}: {mean:.1}", t.step()));
            if mean >= BAR {
                println!(
                    "LEARNING {algo} on {env} ({precision:?} matmuls on {backend:?}): mean return {mean:.1} +- {std:.1} at step {}",
                    t.step()
                );
                return;
            }
        }
    }
    panic!(
        "{algo} on {env} ({precision:?} matmuls on {backend:?}): no evaluation reached {BAR} within {steps} steps (step: mean return: {})",
        evaluations.join(", ")
    );
}

/// The bar: a swung-up, held pendulum in most of the 5 episodes.
const BAR: f64 = -400.0;
/// Steps between evaluations.
const EVAL_EVERY: u64 = 1_000;

#[test]
fn ddpg_learns_pendulum() {
    learns(Algo::Ddpg)
}
#[test]
fn ddpg_minq_learns_pendulum() {
    learns(Algo::DdpgMinQ)
}
#[test]
fn mpg_learns_pendulum() {
    learns(Algo::Mpg)
}
#[test]
fn td3_learns_pendulum() {
    learns(Algo::Td3)
}
#[test]
fn mpg_sd_learns_pendulum() {
    learns(Algo::MpgSd)
}
#[test]
fn sac_learns_pendulum() {
    learns(Algo::Sac)
}
#[test]
fn mac_learns_pendulum() {
    learns(Algo::Mac)
}
#[test]
fn tqc_learns_pendulum() {
    learns(Algo::Tqc)
}
#[test]
fn mqc_learns_pendulum() {
    learns(Algo::Mqc)
}
#[test]
fn td3_learns_pendulum_bf16() {
    learns_at(Algo::Td3, MatmulPrecision::Bf16)
}
#[test]
fn sac_learns_pendulum_onednn() {
    learns_on_onednn(Algo::Sac)
}
/// Gymnasium's own Pendulum-v1 in Python, through the run's worker (envs/src/gym): its resets
/// draw from numpy's generator, not ours, so the run differs from `mac_learns_pendulum`'s
/// while the bar is the same.
#[test]
fn mac_learns_gymnasiums_pendulum_through_the_worker() {
    learns_on(Algo::Mac, MatmulPrecision::F32, DotBackend::Xla, "gym:Pendulum-v1")
}
