//! One update step equals Stable-Baselines3's. `scripts/sb3_parity.py` ran three gradient steps
//! of SB3 2.9.2's DDPG, TD3 and SAC and sb3-contrib 2.9.2's TQC on Hopper-v4 (hidden [16, 16],
//! the paper's other settings) from fixed batches and fixed standard-normal samples, and wrote
//! SB3's initial parameters and every parameter, Adam moment, count and loss after each step
//! under our state's names (`tests/fixtures/sb3/`). Here our compiled update starts from SB3's
//! initial state and runs the same three steps on the same inputs, with the noise given
//! (`Noise::Given`); every leaf and loss must agree after every step. A difference is reported
//! by step and leaf name, all of them at once.
//!
//! TD3 covers the delay (step 1 critic-only, step 2 the actor and every target, step 3
//! critic-only again); all four cover Adam's bias correction past its first step and the
//! Polyak update feeding the next step's target.

use crate::harness;

use graphs::{DType, Tree};
use harness::*;
use moderate::agents::{make_agent, Dims, UpdateNoise};
use moderate::config::{default_config, Algo, Family};
use std::collections::BTreeMap;
use std::path::PathBuf;

const STEPS: usize = 3;
const HIDDEN: usize = 16;
const BATCH: usize = 256;
const OBS: usize = 11;
const ACT: usize = 3;
/// Per leaf, the largest difference over the leaf's largest magnitude. XLA and torch sum in
/// different orders: measured, every leaf within 2e-6 but log-alpha after step 2 (8.3e-6 for
/// SAC and TQC: Adam's normalised step amplifies the f32 noise of the batch mean of log pi).
/// A misread convention moves leaves by far more (SAC's critic loss without its 0.5: 1.0 in
/// the Adam moments, 76 leaves).
const RTOL: f64 = 2e-5;

/// A fixture file's tensors by name.
fn fixture(name: &str) -> BTreeMap<String, Host> {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/sb3").join(name);
    let bytes =
        std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e} (made by scripts/sb3_parity.py)", path.display()));
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    st.tensors()
        .into_iter()
        .map(|(n, v)| {
            let data: Vec<f64> = match v.dtype() {
                safetensors::Dtype::F32 => {
                    v.data().chunks_exact(4).map(|b| f32::from_le_bytes(b.try_into().unwrap()) as f64).collect()
                }
                safetensors::Dtype::U32 => {
                    v.data().chunks_exact(4).map(|b| u32::from_le_bytes(b.try_into().unwrap()) as f64).collect()
                }
                other => panic!("{}: tensor {n} has dtype {other:?}", path.display()),
            };
            let dtype = if v.dtype() == safetensors::Dtype::U32 { DType::U32 } else { DType::F32 };
            (n, Host { dtype, shape: v.shape().to_vec(), data })
        })
        .collect()
}

/// The tensors under `prefix.`, prefix stripped.
fn under(all: &BTreeMap<String, Host>, prefix: &str) -> Tree<Host> {
    let p = format!("{prefix}.");
    Tree::from_pairs(all.iter().filter_map(|(n, h)| n.strip_prefix(&p).map(|rest| (rest.to_string(), h.clone()))))
}

/// The largest |got - want| over the largest |want| of one leaf (the absolute difference where
/// the leaf is all zeros).
fn leaf_error(got: &Host, want: &Host) -> f64 {
    let diff = got.data.iter().zip(&want.data).map(|(g, w)| (g - w).abs()).fold(0.0, f64::max);
    let scale = want.data.iter().map(|w| w.abs()).fold(0.0, f64::max);
    if scale > 0.0 {
        diff / scale
    } else {
        diff
    }
}

fn check_against_sb3(algo: Algo, file: &str) {
    let c = client();
    let mut cfg = default_config(algo, "Hopper-v4");
    cfg.actor_hidden = vec![HIDDEN, HIDDEN];
    cfg.critic_hidden = vec![HIDDEN, HIDDEN];
    cfg.batch_size = BATCH;
    cfg.seeds = vec![0];
    let dims = Dims { seeds: 1, obs: OBS, act: ACT, batch: BATCH };
    let agent = make_agent(&cfg, dims);
    let inputs = fixture("inputs.safetensors");
    let sb3 = fixture(file);

    // SB3's initial state must name exactly our state's leaves, in our shapes.
    let ours = init_state(&c, agent.as_ref(), &[0]);
    let mut state = under(&sb3, "step0");
    let shapes = |t: &Tree<Host>| t.iter().map(|(n, h)| (n.to_string(), h.shape.clone())).collect::<BTreeMap<_, _>>();
    assert_eq!(shapes(&state), shapes(&ours), "{algo:?}: the fixture's leaves and shapes against our state's");

    let mut problems = vec![];
    let mut worst = (0.0, String::new());
    for step in 1..=STEPS {
        let batch = under(&inputs, &format!("batch{step}"));
        let b = HostBatch {
            obs: batch.get("obs").unwrap().clone(),
            action: batch.get("action").unwrap().clone(),
            reward: batch.get("reward").unwrap().clone(),
            next_obs: batch.get("next_obs").unwrap().clone(),
            terminated: batch.get("terminated").unwrap().clone(),
        };
        let noise = under(&inputs, &format!("noise{step}"));
        let noise =
            UpdateNoise { next_obs: noise.get("next_obs").unwrap().clone(), obs: noise.get("obs").unwrap().clone() };
        // SB3 increments its update counter before the delay test: the actor steps on update 2, 4, ...
        let policy_step = step % cfg.policy_delay == 0;
        let (next, metrics) = run_update_with(&c, agent.as_ref(), &state, &b, policy_step, Some(&noise));

        let want = under(&sb3, &format!("step{step}"));
        for (name, w) in want.iter() {
            if name == "rng" {
                continue; // the update key: unused when the noise is given
            }
            let got = next.get(name).unwrap_or_else(|| panic!("{algo:?}: our state has no leaf {name}"));
            let err = leaf_error(got, w);
            if err > worst.0 {
                worst = (err, format!("step {step} {name}"));
            }
            if err.is_nan() || err > RTOL {
                problems.push(format!("step {step} {name}: relative difference {err:.2e}"));
            }
        }
        let losses = under(&sb3, &format!("loss{step}"));
        for (name, w) in losses.iter() {
            let got = metric(&metrics, name);
            let err = (got.at(0) - w.at(0)).abs() / w.at(0).abs().max(1e-6);
            if err.is_nan() || err > RTOL {
                problems.push(format!(
                    "step {step} loss {name}: ours {} SB3 {} (relative {err:.2e})",
                    got.at(0),
                    w.at(0)
                ));
            }
        }
        if matches!(algo.family(), Family::Ddpg | Family::Td3) {
            assert_eq!(
                losses.get("actor_loss").is_some(),
                policy_step,
                "{algo:?} step {step}: SB3 updated the actor exactly on our policy steps"
            );
        }
        state = next;
    }
    println!("{algo:?}: largest relative difference to SB3 {:.2e} ({})", worst.0, worst.1);
    assert!(problems.is_empty(), "{algo:?} differs from SB3 ({} problems):\n{}", problems.len(), problems.join("\n"));
}

#[test]
fn ddpg_step_equals_sb3() {
    check_against_sb3(Algo::Ddpg, "ddpg.safetensors");
}

#[test]
fn td3_step_equals_sb3() {
    check_against_sb3(Algo::Td3, "td3.safetensors");
}

#[test]
fn sac_step_equals_sb3() {
    check_against_sb3(Algo::Sac, "sac.safetensors");
}

#[test]
fn tqc_step_equals_sb3() {
    check_against_sb3(Algo::Tqc, "tqc.safetensors");
}
