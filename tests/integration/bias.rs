//! The bias evaluations (`train/bias.rs`) end to end: the compiled Q program against a
//! plain-Rust forward pass of the critics read from a checkpoint, training bitwise the same with
//! bias evaluation on and off, the logged figures against an independent recomputation from the
//! evaluation's own episodes, and `bias.csv` resumed like the other logs. Tiny networks on
//! Pendulum-v1 keep every compile short; the returns and statistics by hand are unit tests in
//! `train/bias.rs`.

use crate::small;
use moderate::checkpoint::Checkpoint;
use moderate::config::{Algo, TrainConfig};
use moderate::metrics::{BiasRow, RunLog};
use moderate::train::Trainer;
use std::path::Path;

fn small(algo: Algo, steps: u64) -> TrainConfig {
    let mut c = small::config(algo, "Pendulum-v1", steps);
    c.n_quantiles = 5;
    c.top_quantiles_to_drop_per_net = 1;
    c.bias_every = 0;
    c
}

fn trainer(cfg: TrainConfig, dir: &Path) -> Trainer {
    let mut t = Trainer::new(cfg, dir).unwrap();
    t.progress_bar = false;
    t
}

/// The critics of a checkpoint, read as plain host arrays: per critic, its layers (weights
/// `[S, in, out]`, biases `[S, out]`).
/// One dense layer: (in, out, w, b).
type Layer = (usize, usize, Vec<f32>, Vec<f32>);

struct Critics {
    /// critic -> layer
    nets: Vec<Vec<Layer>>,
}

impl Critics {
    fn read(ck: &Checkpoint<'_>) -> Critics {
        let has = |n: String| ck.tensors.contains_key(&n);
        let nets: Vec<_> = (0..)
            .take_while(|i| has(format!("state.critic.q{i}.l0.w")))
            .map(|i| {
                (0..)
                    .take_while(|l| has(format!("state.critic.q{i}.l{l}.w")))
                    .map(|l| {
                        let w = ck.get(&format!("state.critic.q{i}.l{l}.w")).unwrap();
                        let b = ck.get(&format!("state.critic.q{i}.l{l}.b")).unwrap();
                        (w.shape[1], w.shape[2], w.to_vec::<f32>().unwrap(), b.to_vec::<f32>().unwrap())
                    })
                    .collect()
            })
            .collect();
        assert!(!nets.is_empty(), "the checkpoint has critics");
        Critics { nets }
    }

    /// Each critic's Q(s, a) for seed index `k`: the MLP on concat(obs, action), ReLU between
    /// layers, its outputs averaged (one output, or the atoms of a distributional critic).
    fn q(&self, k: usize, obs: &[f32], action: &[f32]) -> Vec<f64> {
        self.nets
            .iter()
            .map(|layers| {
                let mut h: Vec<f64> = obs.iter().chain(action).map(|&x| x as f64).collect();
                for (l, (n_in, n_out, w, b)) in layers.iter().enumerate() {
                    let (w, b) = (&w[k * n_in * n_out..][..n_in * n_out], &b[k * n_out..][..*n_out]);
                    h = (0..*n_out)
                        .map(|j| (0..*n_in).fold(b[j] as f64, |acc, i| acc + h[i] * w[i * n_out + j] as f64))
                        .collect();
                    if l + 1 < layers.len() {
                        h.iter_mut().for_each(|x| *x = x.max(0.0));
                    }
                }
                h.iter().sum::<f64>() / h.len() as f64
            })
            .collect()
    }
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len() as f64
}

fn assert_close(got: f64, want: f64, tol: f64, what: &str) {
    assert!((got - want).abs() <= tol * (1.0 + want.abs()), "{what}: {got} vs {want}");
}

fn latest(dir: &Path) -> Checkpoint<'static> {
    Checkpoint::load(&dir.join("checkpoints/latest.safetensors")).unwrap()
}

#[test]
fn the_compiled_q_program_equals_a_plain_rust_forward_pass_of_the_checkpointed_critics() {
    // One scalar critic, two scalar critics and two distributional critics.
    for algo in [Algo::Ddpg, Algo::Td3, Algo::Tqc] {
        let dir = tempfile::tempdir().unwrap();
        let mut c = small(algo, 600);
        c.seeds = vec![0, 1];
        let mut t = trainer(c, dir.path());
        // Past learning_starts: the critics have moved from their initialisation. Stopping early
        // writes the checkpoint the reference reads.
        t.run_until(300).unwrap();
        let critics = Critics::read(&latest(dir.path()));
        // Made-up pairs, a different number per seed (the program pads them).
        let pair = |k: usize, i: usize| -> (Vec<f32>, Vec<f32>) {
            let x = (i * 7 + k * 3) as f32;
            (vec![(x * 0.37).cos(), (x * 0.11).sin(), (x * 0.05).sin() * 8.0], vec![(x * 0.23).sin()])
        };
        let counts = [5, 17];
        let obs: Vec<Vec<Vec<f32>>> = (0..2).map(|k| (0..counts[k]).map(|i| pair(k, i).0).collect()).collect();
        let actions: Vec<Vec<Vec<f32>>> = (0..2).map(|k| (0..counts[k]).map(|i| pair(k, i).1).collect()).collect();
        let (q, q_min) = t.bias_q_estimates(&obs, &actions).unwrap();
        assert_eq!(q_min.is_some(), algo != Algo::Ddpg, "{algo}: the min over critics where there are two");
        for k in 0..2 {
            assert_eq!(q[k].len(), counts[k]);
            for i in 0..counts[k] {
                let per_critic = critics.q(k, &obs[k][i], &actions[k][i]);
                assert_close(q[k][i], mean(&per_critic), 1e-5, &format!("{algo} seed {k} pair {i}: mean Q"));
                if let Some(m) = &q_min {
                    let want = per_critic.iter().copied().fold(f64::INFINITY, f64::min);
                    assert_close(m[k][i], want, 1e-5, &format!("{algo} seed {k} pair {i}: min Q"));
                }
            }
        }
        // More pairs than the program takes is an error naming the seed.
        let too_many = vec![vec![vec![0.0; 3]; 5000], vec![]];
        let err = t.bias_q_estimates(&too_many, &[vec![vec![0.0]; 5000], vec![]]).unwrap_err().to_string();
        assert!(err.contains("seed 0") && err.contains("5000"), "{err}");
    }
}

fn state_bytes(t: &Trainer) -> Vec<(String, Vec<u8>)> {
    t.state().unwrap().iter().map(|(n, b)| (n.to_string(), b.to_host_bytes().unwrap())).collect()
}

/// metrics.csv without its two wall-clock columns.
fn deterministic_metrics(dir: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(dir.join("metrics.csv")).unwrap();
    text.lines().map(|l| l.split(',').collect::<Vec<_>>().split_last_chunk::<2>().unwrap().0.join(",")).collect()
}

#[test]
fn training_is_bitwise_the_same_with_bias_evaluation_on_and_off() {
    // SAC samples its bias actions from keys of their own; TD3 acts deterministically.
    for algo in [Algo::Sac, Algo::Td3] {
        let run = |bias_every: u64| {
            let dir = tempfile::tempdir().unwrap();
            let mut c = small(algo, 400);
            c.seeds = vec![0, 1];
            c.eval_every = 200;
            c.bias_every = bias_every;
            let mut t = trainer(c, dir.path());
            let summary = t.run().unwrap();
            (dir, state_bytes(&t), summary)
        };
        let (off_dir, off_state, off) = run(0);
        let (on_dir, on_state, on) = run(100);
        assert!(off_state == on_state, "{algo}: the trained state differs with bias evaluation on");
        assert_eq!(deterministic_metrics(off_dir.path()), deterministic_metrics(on_dir.path()), "{algo}");
        let evals = |d: &Path| std::fs::read_to_string(d.join("evaluations.csv")).unwrap();
        assert_eq!(evals(off_dir.path()), evals(on_dir.path()), "{algo}");
        // It did run: every 100 steps, each seed, the last step included; nothing compiled in
        // the loop, and the bias programs (Q, plus the sampler of a stochastic actor) at start-up.
        let rows = RunLog::read_bias(on_dir.path()).unwrap();
        let steps: Vec<(u64, u64)> = rows.iter().map(|r| (r.step, r.seed)).collect();
        assert_eq!(steps, [100, 200, 300, 400].iter().flat_map(|&s| [(s, 0), (s, 1)]).collect::<Vec<_>>(), "{algo}");
        assert!(RunLog::read_bias(off_dir.path()).unwrap().is_empty());
        assert_eq!((on.compiles, off.compiles), (0, 0), "{algo}");
        let bias_programs = if algo.uses_entropy() { 2 } else { 1 };
        assert_eq!(on.startup_compiles, off.startup_compiles + bias_programs, "{algo}");
        for r in &rows {
            assert_eq!((r.pairs, r.episodes), (1000, 5), "{algo}: Pendulum's 200-step episodes, all kept");
            assert!(r.mean_q.is_finite() && r.mean_return.is_finite() && r.std_bias.is_finite(), "{algo}: {r:?}");
            assert_eq!(r.alpha.is_some(), algo.uses_entropy());
            assert_eq!(r.mean_q_min.is_some(), algo == Algo::Td3 || algo == Algo::Sac);
        }
    }
}

/// G_t of step t of an episode, summed forwards from the definition (not the backward
/// recursion the trainer uses): sum_k gamma^k r_{t+k} - alpha sum_{k>=1} gamma^k log pi_{t+k}.
fn return_from(rewards: &[f64], log_probs: &[f64], alpha: f64, gamma: f64, t: usize) -> f64 {
    (t..rewards.len())
        .map(|j| {
            let k = (j - t) as i32;
            let entropy = if j > t { alpha * log_probs[j] } else { 0.0 };
            gamma.powi(k) * (rewards[j] - entropy)
        })
        .sum()
}

#[test]
fn logged_bias_equals_a_recomputation_from_the_evaluations_own_episodes() {
    let dir = tempfile::tempdir().unwrap();
    let mut c = small(Algo::Sac, 600);
    c.seeds = vec![3, 4];
    c.bias_every = 300;
    // Episodes longer than the cut at 150 keep their first 150 pairs.
    c.bias_pairs_per_episode = 150;
    c.bias_min_pairs = 400;
    let gamma = c.gamma;
    let mut t = trainer(c, dir.path());
    t.run_until(300).unwrap();
    let logged = RunLog::read_bias(dir.path()).unwrap();
    assert_eq!(logged.len(), 2, "the loop's evaluation at step 300, one row per seed");
    // The same evaluation again, with its episodes: it follows from the state and the step.
    let again = t.evaluate_bias().unwrap();
    let rows: Vec<BiasRow> = again.iter().map(|e| e.row.clone()).collect();
    assert_eq!(rows, logged, "a bias evaluation at one step of one state repeats exactly");

    let ck = latest(dir.path());
    assert_eq!(ck.step().unwrap(), 300);
    let critics = Critics::read(&ck);
    let log_alpha: Vec<f32> = ck.get("state.log_alpha.value").unwrap().to_vec().unwrap();
    for (k, e) in again.iter().enumerate() {
        let alpha = (log_alpha[k] as f64).exp();
        assert_eq!(e.row.alpha, Some(alpha));
        // 200-step episodes cut at 150: ceil(400 / 150) = 3 episodes, 450 pairs.
        assert_eq!((e.row.episodes, e.row.pairs), (3, 450));
        let (mut q, mut q_min, mut g) = (vec![], vec![], vec![]);
        for ep in &e.episodes {
            assert_eq!((ep.rewards.len(), ep.obs.len(), ep.log_probs.len()), (200, 150, 200));
            assert!(!ep.terminated, "Pendulum only truncates");
            for i in 0..ep.obs.len() {
                let per_critic = critics.q(k, &ep.obs[i], &ep.actions[i]);
                q.push(mean(&per_critic));
                q_min.push(per_critic.iter().copied().fold(f64::INFINITY, f64::min));
                g.push(return_from(&ep.rewards, &ep.log_probs, alpha, gamma, i));
            }
        }
        let scale = mean(&g.iter().map(|x| x.abs()).collect::<Vec<_>>());
        assert_close(e.row.mean_q, mean(&q), 1e-5, "mean Q");
        assert_close(e.row.mean_q_min.unwrap(), mean(&q_min), 1e-5, "mean min Q");
        assert_close(e.row.mean_return, mean(&g), 1e-9, "mean G");
        assert_close(e.row.mean_bias, mean(&q) - mean(&g), 1e-5 * (1.0 + scale), "mean bias");
        let abs: Vec<f64> = q.iter().zip(&g).map(|(q, g)| (q - g).abs()).collect();
        assert_close(e.row.mean_abs_bias, mean(&abs), 1e-5 * (1.0 + scale), "mean |bias|");
        let normalised: Vec<f64> = q.iter().zip(&g).map(|(q, g)| (q - g) / g.abs().max(10.0)).collect();
        assert_close(e.row.mean_normalised_bias, mean(&normalised), 1e-5, "mean normalised bias");
        // The rewards are Pendulum's, nonpositive, and the soft return carries the entropy term.
        assert!(e.episodes.iter().all(|ep| ep.rewards.iter().all(|&r| r <= 0.0)));
        let plain: Vec<f64> = e
            .episodes
            .iter()
            .flat_map(|ep| (0..ep.obs.len()).map(|i| return_from(&ep.rewards, &ep.log_probs, 0.0, gamma, i)))
            .collect();
        assert!((mean(&plain) - mean(&g)).abs() > 1e-6, "the soft return differs from the plain one");
    }
}

#[test]
fn bias_csv_is_truncated_to_the_checkpoint_on_resume() {
    let cfg = {
        let mut c = small(Algo::Ddpg, 400);
        c.bias_every = 100;
        c
    };
    let full = tempfile::tempdir().unwrap();
    trainer(cfg.clone(), full.path()).run().unwrap();

    let cut = tempfile::tempdir().unwrap();
    trainer(cfg, cut.path()).run_until(200).unwrap();
    // As if the process had gone on past its checkpoint at 200 and died mid-row.
    let path = cut.path().join(RunLog::BIAS_CSV);
    let mut text = std::fs::read_to_string(&path).unwrap();
    text.push_str("300,0,5,1000,,-1,,-2,1,0,1,0.1,0\n300,0,5,10");
    std::fs::write(&path, text).unwrap();
    let mut t = Trainer::resume(cut.path(), None).unwrap();
    t.progress_bar = false;
    t.run().unwrap();
    let read = |d: &Path| std::fs::read_to_string(d.join(RunLog::BIAS_CSV)).unwrap();
    assert_eq!(read(cut.path()), read(full.path()));
    assert_eq!(RunLog::read_bias(cut.path()).unwrap().iter().map(|r| r.step).collect::<Vec<_>>(), [100, 200, 300, 400]);
}
