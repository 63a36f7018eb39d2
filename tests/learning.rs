//! Learning: on Pendulum-v1 each of the nine algorithms reaches a mean evaluation return of at
//! least -400 within 20,000 steps (seed 0). Settings for the test (stated here, the only
//! departures from the paper's defaults): hidden layers [64, 64], learning_starts 1,000,
//! buffer 20,000, and the RL Zoo's Pendulum discount gamma = 0.98. A random policy scores
//! about -1,200; -400 means the pendulum is swung up and held in most episodes.
//!
//! `*_learns_pendulum_bf16`: the same test with bf16 matmul operands (`matmul_precision =
//! "bf16"`: f32 parameters, Adam state, accumulation and losses), at the same bar.

use moderate::config::{default_config, Algo, MatmulPrecision};
use moderate::train::Trainer;

fn learns(algo: Algo) {
    learns_at(algo, MatmulPrecision::F32)
}

fn learns_at(algo: Algo, precision: MatmulPrecision) {
    let mut c = default_config(algo, "Pendulum-v1");
    c.matmul_precision = precision;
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
    let dir = tempfile::tempdir().unwrap();
    let mut t = Trainer::new(c, dir.path()).unwrap();
    t.progress_bar = false;
    let s = t.run().unwrap();
    let (_, mean, std) = s.final_eval[0];
    println!("LEARNING {algo} ({precision:?} matmuls): final mean return {mean:.1} +- {std:.1}");
    assert!(mean >= -400.0, "{algo} ({precision:?} matmuls): final mean return {mean:.1} +- {std:.1} < -400 after 20k steps");
}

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
fn ddpg_learns_pendulum_bf16() {
    learns_at(Algo::Ddpg, MatmulPrecision::Bf16)
}
#[test]
fn ddpg_minq_learns_pendulum_bf16() {
    learns_at(Algo::DdpgMinQ, MatmulPrecision::Bf16)
}
#[test]
fn mpg_learns_pendulum_bf16() {
    learns_at(Algo::Mpg, MatmulPrecision::Bf16)
}
#[test]
fn td3_learns_pendulum_bf16() {
    learns_at(Algo::Td3, MatmulPrecision::Bf16)
}
#[test]
fn mpg_sd_learns_pendulum_bf16() {
    learns_at(Algo::MpgSd, MatmulPrecision::Bf16)
}
#[test]
fn sac_learns_pendulum_bf16() {
    learns_at(Algo::Sac, MatmulPrecision::Bf16)
}
#[test]
fn mac_learns_pendulum_bf16() {
    learns_at(Algo::Mac, MatmulPrecision::Bf16)
}
#[test]
fn tqc_learns_pendulum_bf16() {
    learns_at(Algo::Tqc, MatmulPrecision::Bf16)
}
#[test]
fn mqc_learns_pendulum_bf16() {
    learns_at(Algo::Mqc, MatmulPrecision::Bf16)
}
