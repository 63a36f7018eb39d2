//! The agents' math, compiled and run on the CPU PJRT plugin, against hand computation in plain
//! Rust f64 on tiny batches (S = 1 or 2 seeds, B = 4, Pendulum's sizes obs 3, act 1, hidden [8]):
//! - `moderate::expectile_loss` (both branches, expectile 0.01 and 0.3, per seed);
//! - the moderate target inside real updates: MPG (deterministic target action), MAC (sampled
//!   target action, its noise reproduced from the state's key) and MQC (per kept atom), with the
//!   protester's expectile loss; SAC(min-Q) and TQC targets for the baselines;
//! - the sort-and-slice truncation of sb3-contrib and the unmasked quantile Huber loss (reference
//!   forms defined here), and `tqc::truncation_mask` / `tqc::quantile_huber_loss_masked` against
//!   them;
//! - `common::squashed_sample` (tanh-squashed Gaussian log-prob with the 1e-6 correction),
//!   also at saturation (tanh(u) = 1 in f32, where only the 1e-6 keeps it finite),
//!   `common::gaussian_actor`'s log-std clamp, SAC's temperature loss and its first Adam step.
//!
//! Polyak averaging, TD3's delay and these checks at bf16 and on oneDNN: `agents_steps.rs`.
//!
//! The expected values never call the agents' graph code: networks are re-run on the host from
//! the parameters read back from the initial state. Only the Gaussian noise eps is taken from
//! the graph (`random::normal` on the key the update splits from its state), since the noise
//! stream is not what is tested here. The harness and the host references are in `harness/`.

use crate::harness;
use graphs::Tree;
use harness::*;
use moderate::agents::common::{gaussian_actor, squashed_sample};
use moderate::agents::moderate::{expectile_loss, moderate_mix};
use moderate::agents::tqc::{self, quantile_huber_loss_masked};
use moderate::agents::{sac::Sac, td3::Td3, tqc::Tqc, Agent};
use moderate::config::{Algo, ProtesterActions, TrainConfig};

// ---------------------------------------------------------------------------------------------
// 1. expectile loss
// ---------------------------------------------------------------------------------------------

#[test]
fn expectile_loss_both_branches_per_seed() {
    let c = client();
    // Seed 0: y >= x at i = 0, 2 (incl. the tie y == x, weight tau, value 0); y < x at i = 1, 3.
    // Seed 1: all y >= x but one.
    let y = vec![1.5, -0.5, 0.25, 2.0, 0.5, 1.0, -1.0, 3.0];
    let x = vec![0.5, 1.0, 0.25, 2.75, -0.5, 0.0, -2.0, 4.0];
    for tau in [0.01, 0.3] {
        let out = run(&c, &[Host::f32(&[2, 4], y.clone()), Host::f32(&[2, 4], x.clone())], |_, i| {
            vec![expectile_loss(&i[0], &i[1], tau)]
        });
        assert_eq!(out[0].shape, vec![2]);
        for s in 0..2 {
            // l_tau(y, x) = tau (y - x)^2 if y >= x, else (1 - tau) (y - x)^2, batch mean.
            let want = expectile_host(&y[s * 4..s * 4 + 4], &x[s * 4..s * 4 + 4], tau);
            close32(&format!("expectile {tau} seed {s}"), out[0].at(s), want);
        }
    }
    // Seed 0 at tau 0.01 written out: (0.01 * 1 + 0.99 * 2.25 + 0 + 0.99 * 0.5625) / 4.
    let out = run(&c, &[Host::f32(&[2, 4], y.clone()), Host::f32(&[2, 4], x.clone())], |_, i| {
        vec![expectile_loss(&i[0], &i[1], 0.01)]
    });
    close32("expectile written out", out[0].at(0), (0.01 + 0.99 * 2.25 + 0.99 * 0.5625) / 4.0);
}

#[test]
fn moderate_mix_is_convex_combination() {
    let c = client();
    let q = vec![1.0, -2.0, 3.5, 0.25];
    let v = vec![0.5, 1.0, -1.5, 0.25];
    for omega in [0.0, 0.13, 0.2, 1.0] {
        let out = run(&c, &[Host::f32(&[1, 4], q.clone()), Host::f32(&[1, 4], v.clone())], |_, i| {
            vec![moderate_mix(&i[0], &i[1], omega)]
        });
        for j in 0..4 {
            // (1 - omega) q + omega v
            close32(&format!("mix omega {omega} [{j}]"), out[0].data[j], (1.0 - omega) * q[j] + omega * v[j]);
        }
    }
}

// ---------------------------------------------------------------------------------------------
// 2. the moderate target inside real updates
// ---------------------------------------------------------------------------------------------

/// MPG (DDPG preset: 1 critic, no smoothing):
/// y = r + gamma (1 - d) [(1 - omega) Q_targ(s', pi_targ(s')) + omega V_psi(s')], checked via
/// `mean_target_q` (batch mean of y) and `critic_loss` = mean (Q(s, a) - y)^2; the protester's
/// expectile loss of V_psi(s) against Q(s, a) (critic before its update) via `protester_loss`.
#[test]
pub(crate) fn mpg_moderate_target_in_update() {
    let c = client();
    let seeds = [0, 1];
    let (cfg, d) = tiny_config(Algo::Mpg, &seeds);
    assert_eq!((cfg.n_critics, cfg.omega, cfg.target_policy_noise, cfg.expectile), (1, 0.2, 0.0, 0.01));
    let agent = Td3::new(&cfg, d);
    let state = init_state(&c, &agent, &seeds);
    let b = make_batch(d, 11);
    let (_, m) = run_update(&c, &agent, &state, &b, true);
    for s in 0..d.seeds {
        let (mut y_sum, mut mse, mut q_sa, mut v_s, mut v_sum) = (0.0, 0.0, vec![], vec![], 0.0);
        for i in 0..d.batch {
            let s2 = row(&b.next_obs, s, i);
            let a2 = det_actor_host(&state, "actor_target", s, &s2);
            let q_t = critic_host(&state, "critic_target.q0", s, &s2, &a2)[0];
            let v_next = mlp_host(&state, "protester", s, &s2)[0];
            let y = el(&b.reward, s, i)
                + cfg.gamma * (1.0 - el(&b.terminated, s, i)) * ((1.0 - cfg.omega) * q_t + cfg.omega * v_next);
            y_sum += y;
            let q = critic_host(&state, "critic.q0", s, &row(&b.obs, s, i), &row(&b.action, s, i))[0];
            mse += (q - y).powi(2);
            q_sa.push(q);
            let v = mlp_host(&state, "protester", s, &row(&b.obs, s, i))[0];
            v_s.push(v);
            v_sum += v;
        }
        let n = d.batch as f64;
        close32(&format!("MPG mean_target_q seed {s}"), metric(&m, "mean_target_q").at(s), y_sum / n);
        close32(&format!("MPG critic_loss seed {s}"), metric(&m, "critic_loss").at(s), mse / n);
        close32(
            &format!("MPG protester_loss seed {s}"),
            metric(&m, "protester_loss").at(s),
            expectile_host(&q_sa, &v_s, cfg.expectile),
        );
        close32(&format!("MPG mean_protester_v seed {s}"), metric(&m, "mean_protester_v").at(s), v_sum / n);
    }
}

/// The SAC-family target on the host: y_i = r + gamma (1 - d) (Qmix(s', a') - alpha log pi(a'|s')),
/// a' = tanh(mu(s') + sigma(s') eps') with eps' the update's own noise at s'. `qmix` gets the
/// target critics' outputs at (s', a') and V_psi(s') (NaN without a protester).
fn sac_targets_host(
    state: &Tree<Host>,
    b: &HostBatch,
    eps2: &Host,
    s: usize,
    cfg: &TrainConfig,
    alpha: f64,
    qmix: &dyn Fn(&[f64], f64) -> f64,
) -> Vec<f64> {
    (0..b.obs.shape[1])
        .map(|i| {
            let s2 = row(&b.next_obs, s, i);
            let (mu, ls) = gauss_actor_host(state, s, &s2);
            let (a2, logp2) = squashed_host(&mu, &ls, &row(eps2, s, i));
            let qs: Vec<f64> = (0..cfg.n_critics)
                .map(|k| critic_host(state, &format!("critic_target.q{k}"), s, &s2, &a2)[0])
                .collect();
            let v =
                if state.get("protester.l0.w").is_some() { mlp_host(state, "protester", s, &s2)[0] } else { f64::NAN };
            el(&b.reward, s, i) + cfg.gamma * (1.0 - el(&b.terminated, s, i)) * (qmix(&qs, v) - alpha * logp2)
        })
        .collect()
}

/// SAC(min-Q) and MAC: `mean_target_q`, `critic_loss` (0.5 * sum over critics of the MSE),
/// MAC's `protester_loss`, with the target action sampled from the update's own noise.
fn check_sac_family_target(algo: Algo, omega: Option<f64>) {
    let c = client();
    let seeds = [3, 4];
    let (mut cfg, d) = tiny_config(algo, &seeds);
    cfg.initial_alpha = 0.5;
    if let Some(w) = omega {
        cfg.omega = w;
    }
    let agent = Sac::new(&cfg, d);
    let state = init_state(&c, &agent, &seeds);
    let b = make_batch(d, 5);
    let (_, m) = run_update(&c, &agent, &state, &b, true);
    let eps2 = update_noise(&c, &state, d, 2);
    let moderate = algo == Algo::Mac;
    let w = cfg.omega;
    // SAC(min-Q): min_i Q_targ_i; MAC: (1 - omega) Q_targ + omega V_psi(s').
    let qmix = |qs: &[f64], v: f64| {
        if moderate {
            (1.0 - w) * qs[0] + w * v
        } else {
            qs.iter().copied().fold(f64::INFINITY, f64::min)
        }
    };
    for s in 0..d.seeds {
        let y = sac_targets_host(&state, &b, &eps2, s, &cfg, 0.5, &qmix);
        let n = d.batch as f64;
        close32(
            &format!("{algo:?} omega {w} mean_target_q seed {s}"),
            metric(&m, "mean_target_q").at(s),
            y.iter().sum::<f64>() / n,
        );
        let mut loss = 0.0;
        let mut q0 = vec![];
        for k in 0..cfg.n_critics {
            let q: Vec<f64> = (0..d.batch)
                .map(|i| critic_host(&state, &format!("critic.q{k}"), s, &row(&b.obs, s, i), &row(&b.action, s, i))[0])
                .collect();
            loss += q.iter().zip(&y).map(|(q, y)| (q - y).powi(2)).sum::<f64>() / n;
            if k == 0 {
                q0 = q;
            }
        }
        close32(&format!("{algo:?} critic_loss seed {s}"), metric(&m, "critic_loss").at(s), 0.5 * loss);
        if moderate {
            let v: Vec<f64> = (0..d.batch).map(|i| mlp_host(&state, "protester", s, &row(&b.obs, s, i))[0]).collect();
            close32(
                &format!("MAC protester_loss seed {s}"),
                metric(&m, "protester_loss").at(s),
                expectile_host(&q0, &v, cfg.expectile),
            );
        }
    }
}

#[test]
pub(crate) fn sac_min_q_target_in_update() {
    check_sac_family_target(Algo::Sac, None);
}

#[test]
pub(crate) fn mac_moderate_target_in_update() {
    // The default omega 0.13, and the two ends: omega = 0 is SAC's target with one critic,
    // omega = 1 ignores Q_targ (the host mix then has no Q term at all).
    check_sac_family_target(Algo::Mac, None);
    check_sac_family_target(Algo::Mac, Some(0.0));
    check_sac_family_target(Algo::Mac, Some(1.0));
}

/// `protester_actions = "policy"`, checked by hand: the protester's expectile loss is against
/// Q(s, a_pi) of the critic before the update, a_pi = the actor loss's sample at s (noise key 1),
/// for MAC its one critic, for MQC the min over all atoms of its critics; and it is not the
/// buffer-action loss (which the same state and batch give by the same hand computation).
#[test]
fn protester_on_the_policys_actions_in_update() {
    let c = client();
    let seeds = [3, 4];
    for algo in [Algo::Mac, Algo::Mqc] {
        let (mut cfg, d) = tiny_config(algo, &seeds);
        cfg.protester_actions = ProtesterActions::Policy;
        cfg.n_quantiles = 5;
        cfg.top_quantiles_to_drop_per_net = 2;
        let agent: Box<dyn Agent> =
            if algo == Algo::Mac { Box::new(Sac::new(&cfg, d)) } else { Box::new(Tqc::new(&cfg, d)) };
        let state = init_state(&c, agent.as_ref(), &seeds);
        let b = make_batch(d, 7);
        let (_, m) = run_update(&c, agent.as_ref(), &state, &b, true);
        let eps1 = update_noise(&c, &state, d, 1);
        // Q(s, a) of the critics before the update: the lowest atom (MQC), the one value (MAC).
        let q_at = |s: usize, obs: &[f64], a: &[f64]| -> f64 {
            (0..cfg.n_critics)
                .flat_map(|k| critic_host(&state, &format!("critic.q{k}"), s, obs, a))
                .fold(f64::INFINITY, f64::min)
        };
        for s in 0..d.seeds {
            let (mut q_policy, mut q_buffer, mut v) = (vec![], vec![], vec![]);
            for i in 0..d.batch {
                let obs = row(&b.obs, s, i);
                let (mu, ls) = gauss_actor_host(&state, s, &obs);
                let (a_pi, _) = squashed_host(&mu, &ls, &row(&eps1, s, i));
                q_policy.push(q_at(s, &obs, &a_pi));
                q_buffer.push(q_at(s, &obs, &row(&b.action, s, i)));
                v.push(mlp_host(&state, "protester", s, &obs)[0]);
            }
            let got = metric(&m, "protester_loss").at(s);
            let want = expectile_host(&q_policy, &v, cfg.expectile);
            close32(&format!("{algo:?} protester_loss on the policy's actions, seed {s}"), got, want);
            let buffer = expectile_host(&q_buffer, &v, cfg.expectile);
            assert!((buffer - want).abs() > 1e-3 * want.abs().max(1e-3), "{algo:?}: the two losses agree ({buffer})");
            let mean_v = v.iter().sum::<f64>() / d.batch as f64;
            close32(&format!("{algo:?} mean_protester_v seed {s}"), metric(&m, "mean_protester_v").at(s), mean_v);
        }
    }
}

/// TQC and MQC: each kept atom y_k = r + gamma (1 - d) (mix(z_(k)) - alpha log pi(a'|s')), z_(k)
/// the k-th smallest of the N M pooled target atoms at (s', a'), k < N (M - drop); MQC's mix is
/// (1 - omega) z + omega V_psi(s'). `mean_target_q` = mean over batch and kept atoms;
/// `critic_loss` = the quantile Huber loss of the current atoms at (s, a) against them;
/// MQC's protester reads Q(s, a) = min over all current atoms.
fn check_tqc_family(algo: Algo) {
    let c = client();
    let seeds = [2];
    let (mut cfg, d) = tiny_config(algo, &seeds);
    cfg.n_quantiles = 5;
    cfg.top_quantiles_to_drop_per_net = 2;
    cfg.initial_alpha = 0.7;
    let agent = Tqc::new(&cfg, d);
    let state = init_state(&c, &agent, &seeds);
    let b = make_batch(d, 9);
    let (_, m) = run_update(&c, &agent, &state, &b, true);
    let eps2 = update_noise(&c, &state, d, 2);
    let kept = cfg.n_critics * (cfg.n_quantiles - cfg.top_quantiles_to_drop_per_net);
    assert_eq!(kept, 6);
    let moderate = algo == Algo::Mqc;
    let s = 0;
    let (mut y_sum, mut loss_sum, mut q_min, mut v) = (0.0, 0.0, vec![], vec![]);
    for i in 0..d.batch {
        let s2 = row(&b.next_obs, s, i);
        let (mu, ls) = gauss_actor_host(&state, s, &s2);
        let (a2, logp2) = squashed_host(&mu, &ls, &row(&eps2, s, i));
        let mut pooled: Vec<f64> =
            (0..cfg.n_critics).flat_map(|k| critic_host(&state, &format!("critic_target.q{k}"), s, &s2, &a2)).collect();
        pooled.sort_by(|a, b| a.partial_cmp(b).unwrap());
        let v_next = if moderate { mlp_host(&state, "protester", s, &s2)[0] } else { 0.0 };
        let y: Vec<f64> = pooled[..kept]
            .iter()
            .map(|&z| {
                let z = if moderate { (1.0 - cfg.omega) * z + cfg.omega * v_next } else { z };
                el(&b.reward, s, i) + cfg.gamma * (1.0 - el(&b.terminated, s, i)) * (z - 0.7 * logp2)
            })
            .collect();
        y_sum += y.iter().sum::<f64>();
        let cur: Vec<Vec<f64>> = (0..cfg.n_critics)
            .map(|k| critic_host(&state, &format!("critic.q{k}"), s, &row(&b.obs, s, i), &row(&b.action, s, i)))
            .collect();
        loss_sum += qhuber_sum_host(&cur, &y);
        q_min.push(cur.iter().flatten().copied().fold(f64::INFINITY, f64::min));
        if moderate {
            v.push(mlp_host(&state, "protester", s, &row(&b.obs, s, i))[0]);
        }
    }
    let n = d.batch as f64;
    close32(&format!("{algo:?} mean_target_q"), metric(&m, "mean_target_q").at(s), y_sum / (n * kept as f64));
    let count = n * (cfg.n_critics * cfg.n_quantiles * kept) as f64;
    close32(&format!("{algo:?} critic_loss"), metric(&m, "critic_loss").at(s), loss_sum / count);
    if moderate {
        close32("MQC protester_loss", metric(&m, "protester_loss").at(s), expectile_host(&q_min, &v, cfg.expectile));
    }
}

#[test]
pub(crate) fn tqc_truncated_target_in_update() {
    check_tqc_family(Algo::Tqc);
}

#[test]
pub(crate) fn mqc_moderate_atoms_in_update() {
    check_tqc_family(Algo::Mqc);
}

// ---------------------------------------------------------------------------------------------
// 3. TQC truncation and quantile Huber loss
// ---------------------------------------------------------------------------------------------

#[test]
fn truncated_atoms_pool_sort_keep_lowest() {
    let c = client();
    // [S=1, B=2, N=2, M=3]; pooled per transition: 6 atoms, keep the lowest 4, ascending.
    let atoms = vec![
        3.0, -1.0, 0.5, /* critic 1 */ 2.0, 7.0, -4.0, // transition 0
        0.0, 0.0, 1.0, /* critic 1 */ -0.5, 9.0, 0.25, // transition 1 (a tie)
    ];
    let out = run(&c, &[Host::f32(&[1, 2, 2, 3], atoms.clone())], |_, i| vec![truncated_atoms(&i[0], 4)]);
    assert_eq!(out[0].shape, vec![1, 2, 4]);
    assert_eq!(out[0].data, vec![-4.0, -1.0, 0.5, 2.0, -0.5, 0.0, 0.0, 0.25]);
}

#[test]
fn truncation_mask_keeps_the_sorted_truncation_set_and_the_masked_loss_equals_it() {
    let c = client();
    // [S=1, B=2, N=2, M=3] pooled to 6 atoms per transition; drop the 2 largest (a tie at the
    // top of transition 1 must drop exactly one of the equal values per round).
    let atoms = vec![
        3.0, -1.0, 0.5, 2.0, 7.0, -4.0, // transition 0
        0.0, 9.0, 1.0, -0.5, 9.0, 0.25, // transition 1
    ];
    let out = run(&c, &[Host::f32(&[1, 2, 6], atoms.clone())], |_, i| vec![tqc::truncation_mask(&i[0], 2)]);
    assert_eq!(out[0].data, vec![0.0, 1.0, 1.0, 1.0, 0.0, 1.0, 1.0, 0.0, 1.0, 1.0, 0.0, 1.0]);
    // On random atoms, the masked loss over all pooled targets equals the loss over the sorted,
    // truncated targets.
    let mut r = 0.37f64;
    let mut next = || {
        r = (r * 9301.0 + 49297.0) % 233280.0;
        r / 233280.0 * 4.0 - 2.0
    };
    let cur: Vec<f64> = (0..2 * 3 * 2 * 5).map(|_| next()).collect();
    let tgt: Vec<f64> = (0..2 * 3 * 10).map(|_| next()).collect();
    let out = run(&c, &[Host::f32(&[2, 3, 2, 5], cur), Host::f32(&[2, 3, 2, 5], tgt)], |_, i| {
        let pooled = i[1].reshape(&[2, 3, 10]);
        let mask = tqc::truncation_mask(&pooled, 3);
        vec![
            quantile_huber_loss_masked(&i[0], &pooled, &mask, 7),
            quantile_huber_loss(&i[0], &truncated_atoms(&i[1], 7)),
        ]
    });
    for (a, b) in out[0].data.iter().zip(&out[1].data) {
        assert!((a - b).abs() < 1e-5 * b.abs().max(1.0), "masked {a} vs sorted {b}");
    }
}

#[test]
fn quantile_huber_loss_against_hand() {
    let c = client();
    let (s_n, b_n, n_n, m_n, k_n) = (2, 2, 2, 3, 4);
    let mut r = Rng::new(42);
    // Spread wide enough that both Huber branches and both weight signs occur.
    let cur = uniform_vec(&mut r, s_n * b_n * n_n * m_n, -2.0, 2.0);
    let tgt = uniform_vec(&mut r, s_n * b_n * k_n, -2.0, 2.0);
    let out =
        run(&c, &[Host::f32(&[s_n, b_n, n_n, m_n], cur.clone()), Host::f32(&[s_n, b_n, k_n], tgt.clone())], |_, i| {
            vec![quantile_huber_loss(&i[0], &i[1])]
        });
    assert_eq!(out[0].shape, vec![s_n]);
    let (mut small, mut large) = (0, 0);
    for s in 0..s_n {
        let mut total = 0.0;
        for bi in 0..b_n {
            let atoms: Vec<Vec<f64>> =
                (0..n_n).map(|n| cur[((s * b_n + bi) * n_n + n) * m_n..][..m_n].to_vec()).collect();
            let t = &tgt[(s * b_n + bi) * k_n..][..k_n];
            for a in atoms.iter().flatten() {
                for &tk in t {
                    if (tk - a).abs() > 1.0 {
                        large += 1
                    } else {
                        small += 1
                    }
                }
            }
            total += qhuber_sum_host(&atoms, t);
        }
        // Mean over batch, critics, atoms and targets.
        close32(&format!("quantile huber seed {s}"), out[0].at(s), total / (b_n * n_n * m_n * k_n) as f64);
    }
    assert!(small > 0 && large > 0, "both Huber branches exercised ({small} small, {large} large)");
    // One term written out: M = 1 (tau = 0.5), one target: delta = 3 - 0.5 = 2.5 > 1, huber
    // 2.0, weight 0.5 -> 1.0; delta = 0.2 - 0.5 = -0.3, huber 0.045, weight |0.5 - 1| -> 0.0225.
    let out = run(&c, &[Host::f32(&[1, 2, 1, 1], vec![0.5, 0.5]), Host::f32(&[1, 2, 1], vec![3.0, 0.2])], |_, i| {
        vec![quantile_huber_loss(&i[0], &i[1])]
    });
    close32("quantile huber written out", out[0].at(0), (1.0 + 0.0225) / 2.0);
}

// ---------------------------------------------------------------------------------------------
// 4. SAC log-prob, log-std clamp, temperature loss and its first Adam step
// ---------------------------------------------------------------------------------------------

#[test]
fn squashed_sample_log_prob_closed_form() {
    let c = client();
    // [S=2, B=2, act=2]; log-stds from -1.5 to 0.8, |u| up to ~2 (tanh(u)^2 near 0.93).
    let mu = vec![0.1, -0.4, 1.2, 0.0, -0.9, 0.3, 0.05, -1.1];
    let ls = vec![-0.5, 0.2, -1.5, 0.8, 0.0, -0.3, 0.4, -1.0];
    let eps = vec![0.7, -1.3, 0.2, 1.1, -0.6, 2.0, -1.8, 0.4];
    let h = |v: &Vec<f64>| Host::f32(&[2, 2, 2], v.clone());
    let out = run(&c, &[h(&mu), h(&ls), h(&eps)], |_, i| {
        let (a, logp) = squashed_sample(&i[0], &i[1], &i[2]);
        vec![a, logp]
    });
    assert_eq!(out[1].shape, vec![2, 2]);
    for r in 0..4 {
        let (a, logp) = squashed_host(&mu[2 * r..2 * r + 2], &ls[2 * r..2 * r + 2], &eps[2 * r..2 * r + 2]);
        close32(&format!("a[{r}][0]"), out[0].data[2 * r], a[0]);
        close32(&format!("a[{r}][1]"), out[0].data[2 * r + 1], a[1]);
        close32(&format!("logp[{r}]"), out[1].data[r], logp);
    }
}

/// Saturation: u = 20 gives tanh(u) = 1 in f32, so 1 - a^2 = 0 and the correction is
/// exactly -log(1e-6) = +13.8155 (without the 1e-6 the log-prob would be +inf). One dim,
/// mu = 20, log_std = 0, eps = 0: log pi = -0.5 log(2 pi) - log(1e-6) = 12.8966 (SB3's value).
/// XLA's simplifier reassociates `(1 - a^2) + 1e-6` into `(1 + 1e-6) - a^2`, and 1 + 1e-6
/// rounds in f32 to 1 + 2^-20, so the effective epsilon is 2^-20 = 9.537e-7 and the log-prob
/// comes out 12.9440 (log(1e-6 / 2^-20) = 0.047 per saturated dim too high).
#[test]

fn squashed_sample_saturated_correction_is_1e_6() {
    let c = client();
    let out = run(
        &c,
        &[Host::f32(&[1, 1, 1], vec![20.0]), Host::f32(&[1, 1, 1], vec![0.0]), Host::f32(&[1, 1, 1], vec![0.0])],
        |_, i| {
            let (a, logp) = squashed_sample(&i[0], &i[1], &i[2]);
            vec![a, logp]
        },
    );
    assert_eq!(out[0].data, vec![1.0]);
    close("saturated logp", out[1].data[0], -0.5 * (2.0 * std::f64::consts::PI).ln() - 1e-6f32.ln() as f64, 1e-5, 1e-5);
}

#[test]
fn gaussian_actor_clamps_log_std() {
    let c = client();
    // Trunk l0: identity-ish 1 -> 2 (w = [1, -1], b = 0), heads read the ReLU'd trunk.
    // x = 3: h = relu([3, -3]) = [3, 0]; log_std = 3 w0 + b: w0 = 1, b = 0 -> 3 (clamped to 2);
    // x = -3: h = [0, 3]; log_std = 3 w1 + b: w1 = -10 -> -30 (clamped to -20); mu = h . [0.5, 2] + 0.1.
    let mut p: Tree<Host> = Tree::new();
    p.insert("trunk.l0.w", Host::f32(&[1, 1, 2], vec![1.0, -1.0]));
    p.insert("trunk.l0.b", Host::f32(&[1, 2], vec![0.0, 0.0]));
    p.insert("mu.w", Host::f32(&[1, 2, 1], vec![0.5, 2.0]));
    p.insert("mu.b", Host::f32(&[1, 1], vec![0.1]));
    p.insert("log_std.w", Host::f32(&[1, 2, 1], vec![1.0, -10.0]));
    p.insert("log_std.b", Host::f32(&[1, 1], vec![0.0]));
    let names: Vec<String> = p.names().map(String::from).collect();
    let mut inputs: Vec<Host> = p.values().cloned().collect();
    inputs.push(Host::f32(&[1, 2, 1], vec![3.0, -3.0]));
    let out = run(&c, &inputs, |_, i| {
        let n = names.len();
        let mut params = Tree::unflatten(names.clone(), i[..n].to_vec()).unwrap();
        let actor = moderate::agents::Actor::take(&mut params, "", false).unwrap();
        let (mu, ls) = gaussian_actor(actor.gaussian(), &i[n]);
        vec![mu, ls]
    });
    close32("mu[0]", out[0].data[0], 1.6);
    close32("mu[1]", out[0].data[1], 6.1);
    assert_eq!(out[1].data, vec![2.0, -20.0]);
}

/// SAC's temperature: alpha_loss = -mean(log_alpha (log pi(a_pi|s) + target_entropy)) with the
/// update's own sample at s; `alpha` = exp(log_alpha) before the step; `entropy` = -mean log pi;
/// then one Adam step from zero moments: m = 0.1 g, v = 0.001 g^2, the bias corrections 0.1
/// and 0.001 cancel, so log_alpha' = log_alpha - lr g / (|g| + 1e-8) with
/// g = d alpha_loss / d log_alpha = -mean(log pi + target_entropy).
#[test]
pub(crate) fn sac_temperature_loss_and_first_step() {
    let c = client();
    let seeds = [0, 7];
    for algo in [Algo::Sac, Algo::Tqc] {
        let (mut cfg, d) = tiny_config(algo, &seeds);
        cfg.initial_alpha = 0.5;
        cfg.n_quantiles = 5;
        let agent: Box<dyn Agent> =
            if algo == Algo::Sac { Box::new(Sac::new(&cfg, d)) } else { Box::new(Tqc::new(&cfg, d)) };
        let state = init_state(&c, agent.as_ref(), &seeds);
        let b = make_batch(d, 3);
        let (next, m) = run_update(&c, agent.as_ref(), &state, &b, true);
        let eps1 = update_noise(&c, &state, d, 1);
        let te = -(d.act as f64); // SB3's default target entropy -dim(A)
        for s in 0..d.seeds {
            let log_alpha = state.get("log_alpha.value").unwrap().at(s);
            close32("initial log_alpha", log_alpha, 0.5f64.ln());
            let logp: Vec<f64> = (0..d.batch)
                .map(|i| {
                    let (mu, ls) = gauss_actor_host(&state, s, &row(&b.obs, s, i));
                    squashed_host(&mu, &ls, &row(&eps1, s, i)).1
                })
                .collect();
            let mean_term = logp.iter().map(|l| l + te).sum::<f64>() / d.batch as f64;
            close32(&format!("{algo:?} alpha seed {s}"), metric(&m, "alpha").at(s), 0.5);
            close32(&format!("{algo:?} alpha_loss seed {s}"), metric(&m, "alpha_loss").at(s), -log_alpha * mean_term);
            close32(
                &format!("{algo:?} entropy seed {s}"),
                metric(&m, "entropy").at(s),
                -logp.iter().sum::<f64>() / d.batch as f64,
            );
            let g = -mean_term;
            let want = log_alpha - cfg.alpha_lr * g / (g.abs() + 1e-8);
            let got = next.get("log_alpha.value").unwrap().at(s);
            // |step| = lr = 3e-4, its sign opposite to g; f32 resolves log_alpha to ~6e-8.
            close(&format!("{algo:?} log_alpha after one step seed {s}"), got, want, 0.0, 2e-7);
            assert!((got - log_alpha).signum() == -g.signum());
        }
    }
}
