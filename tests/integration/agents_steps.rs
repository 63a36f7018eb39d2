//! The agents' update steps beyond their losses, against hand computation as in
//! `agents_math.rs` (tiny batches, Pendulum's sizes, the harness's host references):
//! - Polyak averaging of every target leaf after a TD3 / DDPG actor step;
//! - TD3's delay: the critic-only variant leaves the actor and every target untouched;
//! - `agents_math.rs`'s update checks again with bf16 matmul operands (`*_bf16`, the agents'
//!   `matmul_precision = "bf16"`) at the bf16 tolerances documented in `harness::BF16_RTOL`, and
//!   with every matmul in oneDNN custom calls (`*_onednn`, `dot_backend = "onednn"`).

use crate::agents_math;
use crate::harness;
use harness::*;
use moderate::agents::{sac::Sac, td3::Td3, Agent};
use moderate::config::Algo;

// ---------------------------------------------------------------------------------------------
// 1. Polyak averaging after an actor step
// ---------------------------------------------------------------------------------------------

/// After an update with the actor step: every leaf of every target (critic targets, actor
/// target) = (1 - tau) target_old + tau online_new, online_new read from the updated state. The
/// targets are first moved away from the online nets (target_old = 0.5 online + 0.01), so a
/// Polyak toward the old online nets, a swapped tau or a skipped leaf all show.
#[test]
fn polyak_after_actor_step() {
    let c = client();
    for algo in [Algo::Ddpg, Algo::Td3, Algo::Sac] {
        let seeds = [5, 6];
        let (mut cfg, d) = tiny_config(algo, &seeds);
        cfg.tau = 0.3;
        let agent: Box<dyn Agent> =
            if algo == Algo::Sac { Box::new(Sac::new(&cfg, d)) } else { Box::new(Td3::new(&cfg, d)) };
        let mut state = init_state(&c, agent.as_ref(), &seeds);
        let targets: Vec<String> = state
            .names()
            .filter(|n| n.starts_with("critic_target.") || n.starts_with("actor_target."))
            .map(String::from)
            .collect();
        assert_eq!(targets.len(), cfg.n_critics * 4 + if algo == Algo::Sac { 0 } else { 4 }, "{algo:?}: target leaves");
        for t in &targets {
            let online = state.get(&online_name(t)).unwrap().clone();
            state.insert(t.clone(), Host { data: online.data.iter().map(|v| 0.5 * v + 0.01).collect(), ..online });
        }
        let b = make_batch(d, 21);
        let (next, _) = run_update(&c, agent.as_ref(), &state, &b, true);
        let mut moved = 0.0f64;
        for t in &targets {
            let (old, new, online_new, online_old) = (
                state.get(t).unwrap(),
                next.get(t).unwrap(),
                next.get(&online_name(t)).unwrap(),
                state.get(&online_name(t)).unwrap(),
            );
            for j in 0..old.data.len() {
                let want = (1.0 - cfg.tau) * old.data[j] + cfg.tau * online_new.data[j];
                close32(&format!("{algo:?} {t}[{j}]"), new.data[j], want);
                moved = moved.max((online_new.data[j] - online_old.data[j]).abs());
            }
        }
        assert!(moved > 1e-4, "{algo:?}: the online nets moved in the step ({moved})");
    }
}

/// `critic_target.q0.l0.w` -> `critic.q0.l0.w`; `actor_target.l0.w` -> `actor.l0.w`.
fn online_name(target: &str) -> String {
    target.replacen("critic_target.", "critic.", 1).replacen("actor_target.", "actor.", 1)
}

// ---------------------------------------------------------------------------------------------
// 2. TD3's delayed actor
// ---------------------------------------------------------------------------------------------

/// TD3 (delay 2; the update counter that picks the variant is the host's): the critic-only
/// variant (`policy_step = false`) updates the critics and their
/// Adam state and leaves the actor, its Adam state, the actor target and
/// the critic targets bit for bit; the full variant moves all of them.
#[test]
fn td3_critic_only_variant_leaves_actor_and_targets() {
    let c = client();
    let seeds = [0];
    for algo in [Algo::Td3, Algo::MpgSd] {
        let (cfg, d) = tiny_config(algo, &seeds);
        assert_eq!(cfg.policy_delay, 2);
        let agent = Td3::new(&cfg, d);
        assert_eq!(agent.policy_delay(), 2);
        let state = init_state(&c, &agent, &seeds);
        let b = make_batch(d, 1);
        let (next, m) = run_update(&c, &agent, &state, &b, false);
        assert!(m.get("actor_loss").is_none(), "{algo:?}: no actor loss on a critic-only step");
        let frozen = |n: &str| {
            n.starts_with("actor.")
                || n.starts_with("actor_target.")
                || n.starts_with("critic_target.")
                || n.starts_with("opt.actor.")
        };
        for (n, h) in state.iter() {
            let after = next.get(n).unwrap();
            if frozen(n) {
                assert_eq!(after, h, "{algo:?}: {n} changed on a critic-only step");
            } else if n.starts_with("critic.")
                || n == "opt.critic.q0.t"
                || (algo == Algo::MpgSd && n.starts_with("protester."))
            {
                assert_ne!(after, h, "{algo:?}: {n} did not change");
            }
        }
        // Full variant from the same state: actor, actor target and critic targets move.
        let (next, m) = run_update(&c, &agent, &state, &b, true);
        assert!(m.get("actor_loss").is_some());
        for p in ["actor.l0.w", "actor_target.l0.w", "critic_target.q0.l0.w", "opt.actor.t"] {
            assert_ne!(next.get(p).unwrap(), state.get(p).unwrap(), "{algo:?}: {p} did not move on an actor step");
        }
    }
}

// ---------------------------------------------------------------------------------------------
// 3. the same updates with bf16 matmul operands
// ---------------------------------------------------------------------------------------------

#[test]
fn mpg_moderate_target_in_update_bf16() {
    at_bf16(agents_math::mpg_moderate_target_in_update)
}

#[test]
fn sac_min_q_target_in_update_bf16() {
    at_bf16(agents_math::sac_min_q_target_in_update)
}

#[test]
fn mac_moderate_target_in_update_bf16() {
    at_bf16(agents_math::mac_moderate_target_in_update)
}

#[test]
fn tqc_truncated_target_in_update_bf16() {
    at_bf16(agents_math::tqc_truncated_target_in_update)
}

#[test]
fn mqc_moderate_atoms_in_update_bf16() {
    at_bf16(agents_math::mqc_moderate_atoms_in_update)
}

#[test]
fn sac_temperature_loss_and_first_step_bf16() {
    at_bf16(agents_math::sac_temperature_loss_and_first_step)
}

// ---------------------------------------------------------------------------------------------
// 4. the same updates with their matmuls in oneDNN custom calls (`dot_backend = "onednn"`)
// ---------------------------------------------------------------------------------------------

#[test]
fn mpg_moderate_target_in_update_onednn() {
    at_onednn(agents_math::mpg_moderate_target_in_update)
}

#[test]
fn sac_min_q_target_in_update_onednn() {
    at_onednn(agents_math::sac_min_q_target_in_update)
}

#[test]
fn mac_moderate_target_in_update_onednn() {
    at_onednn(agents_math::mac_moderate_target_in_update)
}

#[test]
fn tqc_truncated_target_in_update_onednn() {
    at_onednn(agents_math::tqc_truncated_target_in_update)
}

#[test]
fn mqc_moderate_atoms_in_update_onednn() {
    at_onednn(agents_math::mqc_moderate_atoms_in_update)
}

#[test]
fn sac_temperature_loss_and_first_step_onednn() {
    at_onednn(agents_math::sac_temperature_loss_and_first_step)
}
