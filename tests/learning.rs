//! Learning: on Pendulum-v1 each of the nine algorithms reaches a mean evaluation return of at
//! least -400 within 20,000 steps (seed 0). Settings for the test (stated here, the only
//! departures from the paper's defaults): hidden layers [64, 64], learning_starts 1,000,
//! buffer 20,000, and the RL Zoo's Pendulum discount gamma = 0.98. A random policy scores
//! about -1,200; -400 means the pendulum is swung up and held in most episodes.

use moderate::config::{default_config, Algo};
use moderate::train::Trainer;

fn learns(algo: Algo) {
    let mut c = default_config(algo, "Pendulum-v1");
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
    println!("LEARNING {algo}: final mean return {mean:.1} +- {std:.1}");
    assert!(mean >= -400.0, "{algo}: final mean return {mean:.1} +- {std:.1} < -400 after 20k steps");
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
