//! Pieces every agent shares: network builders (SB3's architectures), the tanh-squashed
//! Gaussian, per-network Adam state in the state tree, and small tree helpers. Everything
//! carries the leading seed axis S: weights `[S, in, out]`, activations `[S, B, features]`.

use graphs::nn::{dense, linear_init, mlp, mlp_init};
use graphs::optim::{polyak, Adam};
use graphs::random;
use graphs::{DType, Graph, Tensor, Tree};

/// `[in, h1, ..., out]`.
pub fn sizes(input: usize, hidden: &[usize], output: usize) -> Vec<usize> {
    let mut s = vec![input];
    s.extend_from_slice(hidden);
    s.push(output);
    s
}

/// `n` independent keys `[S, 2]` from one key `[S, 2]`.
pub fn split_keys(key: &Tensor, n: usize) -> Vec<Tensor> {
    (0..n).map(|i| random::split_at(key, n, i)).collect()
}

// ---- networks

/// SB3's deterministic actor (TD3Policy's Actor): MLP with ReLU, tanh on the output.
pub fn deterministic_actor(p: &Tree<Tensor>, obs: &Tensor) -> Tensor {
    mlp(p, obs).tanh()
}

/// SB3's SAC actor: a ReLU trunk (`trunk.l{i}`, ReLU after every layer) and two linear heads
/// `mu` and `log_std` on it.
pub fn gaussian_actor_init(key: &Tensor, obs: usize, hidden: &[usize], act: usize) -> Tree<Tensor> {
    let k = split_keys(key, 3);
    let mut t = mlp_init(&k[0], &sizes(obs, &hidden[..hidden.len() - 1], hidden[hidden.len() - 1]), DType::F32).prefixed("trunk");
    let last = hidden[hidden.len() - 1];
    t.merge(linear_init(&k[1], last, act, DType::F32).prefixed("mu")).expect("distinct");
    t.merge(linear_init(&k[2], last, act, DType::F32).prefixed("log_std")).expect("distinct");
    t
}

/// Mean and log-std (clamped to [-20, 2], SB3's LOG_STD_MIN/MAX) of the pre-squash Gaussian.
pub fn gaussian_actor(p: &Tree<Tensor>, obs: &Tensor) -> (Tensor, Tensor) {
    let h = mlp(&p.subtree("trunk"), obs).relu();
    // The two heads run as one matmul on their concatenated weights: fewer small GEMMs in the
    // forward and backward passes; the parameters stay two named layers.
    let g = obs.graph();
    let leaf = |n: &str| p.get(n).expect("gaussian actor head");
    let last_w = leaf("mu.w").rank() - 1;
    let w = g.concatenate(&[leaf("mu.w"), leaf("log_std.w")], last_w);
    let b = g.concatenate(&[leaf("mu.b"), leaf("log_std.b")], leaf("mu.b").rank() - 1);
    let out = dense(&h, &w, &b);
    let act = leaf("mu.b").shape()[leaf("mu.b").rank() - 1];
    let last = out.rank() - 1;
    (out.slice_axis(last, 0, act), out.slice_axis(last, act, 2 * act).clamp(-20.0, 2.0))
}

/// Reparameterised sample a = tanh(mu + std * eps) and its log-probability under the
/// tanh-squashed Gaussian (SB3's SquashedDiagGaussianDistribution): the Gaussian log-density
/// summed over action dims minus sum log(1 - tanh(u)^2 + 1e-6). Shapes `[S, B, act]` -> `[S, B]`.
pub fn squashed_sample(mu: &Tensor, log_std: &Tensor, eps: &Tensor) -> (Tensor, Tensor) {
    let u = mu + &(log_std.exp() * eps);
    let a = u.tanh();
    let last = a.rank() - 1;
    let gauss = (eps.square() * -0.5 - log_std - 0.5 * (2.0 * std::f64::consts::PI).ln()).sum(&[last]);
    // The max is a no-op (tanh^2 <= 1) that keeps XLA from regrouping (1 - a^2) + 1e-6 as
    // (1 + 1e-6) - a^2, which in f32 turns the epsilon into 2^-20 (found in agents_math.rs).
    let correction = ((1.0 - a.square()).maximum(&a.lit(0.0)) + 1e-6).log().sum(&[last]);
    (a, gauss - correction)
}

/// A critic on concat(obs, action): `[S, B, obs]`, `[S, B, act]` -> `[S, B, outputs]`.
pub fn critic(p: &Tree<Tensor>, obs: &Tensor, action: &Tensor) -> Tensor {
    let g = obs.graph();
    mlp(p, &g.concatenate(&[obs, action], 2))
}

/// Q(s, a) of the scalar critic named `name`: `[S, B]`.
pub fn q_value(state: &Tree<Tensor>, name: &str, obs: &Tensor, action: &Tensor) -> Tensor {
    squeeze_last(&critic(&state.subtree(name), obs, action))
}

/// The min over critics `name_of(0..n)` of Q(s, a): `[S, B]` (the min-Q target, TD3 / SAC).
pub fn min_q_value(state: &Tree<Tensor>, name_of: fn(usize) -> String, n: usize, obs: &Tensor, action: &Tensor) -> Tensor {
    (1..n).fold(q_value(state, &name_of(0), obs, action), |q, i| q.minimum(&q_value(state, &name_of(i), obs, action)))
}

/// The critics' Q(s, a) on the batch (`[S, B]` each) and the sum over critics of their
/// per-seed MSEs to the target y (`[S]`): SB3's TD3 loss as is, SAC's times 0.5.
pub fn critic_mse_sum(state: &Tree<Tensor>, n: usize, obs: &Tensor, action: &Tensor, y: &Tensor) -> (Vec<Tensor>, Tensor) {
    let qs: Vec<Tensor> = (0..n).map(|i| q_value(state, &critic_name(i), obs, action)).collect();
    let loss = qs.iter().map(|q| seed_mean(&(q - y).square())).reduce(|a, b| a + b).expect("at least one critic");
    (qs, loss)
}

/// Drop the last axis of size 1: `[S, B, 1]` -> `[S, B]`.
pub fn squeeze_last(x: &Tensor) -> Tensor {
    let mut s = x.shape().to_vec();
    s.pop();
    x.reshape(&s)
}

// ---- state: networks and their Adam moments live under fixed names

/// Adam state of a network: `opt.<name>.m.*`, `opt.<name>.v.*` (zeros), `opt.<name>.t` (0).
pub fn adam_init(g: &Graph, name: &str, params: &Tree<Tensor>) -> Tree<Tensor> {
    let mut t = params.map(|_, p| g.zeros(p.dtype(), p.shape())).prefixed(&format!("opt.{name}.m"));
    t.merge(params.map(|_, p| g.zeros(p.dtype(), p.shape())).prefixed(&format!("opt.{name}.v"))).expect("distinct");
    t.insert(format!("opt.{name}.t"), g.scalar(0.0, DType::F32));
    t
}

/// Add a network and its Adam state to a state tree.
pub fn add_net(state: &mut Tree<Tensor>, g: &Graph, name: &str, params: Tree<Tensor>) {
    state.merge(adam_init(g, name, &params)).expect("distinct names");
    state.merge(params.prefixed(name)).expect("distinct names");
}

/// Gradients of `loss` with respect to every leaf of `params`, under the same names.
pub fn grads(loss: &Tensor, params: &Tree<Tensor>) -> Tree<Tensor> {
    graphs::value_and_grad(loss, params).1
}

/// One Adam step of network `name` on `loss`, read from `state` and written into `next`.
pub fn adam_update(state: &Tree<Tensor>, next: &mut Tree<Tensor>, name: &str, loss: &Tensor, lr: f64) {
    let params = state.subtree(name);
    let g = grads(loss, &params);
    let m = state.subtree(&format!("opt.{name}.m"));
    let v = state.subtree(&format!("opt.{name}.v"));
    let t = state.get(&format!("opt.{name}.t")).expect("adam count");
    let (p2, m2, v2, t2) = Adam::new(lr).step(&params, &g, &m, &v, t).expect("same structure");
    overwrite(next, p2.prefixed(name));
    overwrite(next, m2.prefixed(&format!("opt.{name}.m")));
    overwrite(next, v2.prefixed(&format!("opt.{name}.v")));
    next.insert(format!("opt.{name}.t"), t2);
}

/// Polyak-average `target` toward `online` in `next`, reading both from `source`.
pub fn polyak_update(source: &Tree<Tensor>, next: &mut Tree<Tensor>, target: &str, online: &str, tau: f64) {
    let t = polyak(&source.subtree(target), &source.subtree(online), tau).expect("target mirrors online");
    overwrite(next, t.prefixed(target));
}

/// Replace leaves of `tree` by those of `with` (same names).
pub fn overwrite(tree: &mut Tree<Tensor>, with: Tree<Tensor>) {
    for (n, t) in with.into_pairs() {
        tree.insert(n, t);
    }
}

/// Per-seed mean over every axis but the first: `[S, ...]` -> `[S]`.
pub fn seed_mean(x: &Tensor) -> Tensor {
    x.mean(&(1..x.rank()).collect::<Vec<_>>())
}


// ---- the stochastic actors' pieces shared by SAC/MAC and TQC/MQC

/// A reparameterised action sample and its log-prob from the Gaussian actor at `obs`
/// (`[S, B, obs]`), noise from `key` (`[S, 2]`).
pub fn gaussian_policy_sample(actor: &Tree<Tensor>, obs: &Tensor, key: &Tensor) -> (Tensor, Tensor) {
    let (mu, log_std) = gaussian_actor(actor, obs);
    let eps = random::normal(key, &mu.shape()[1..], DType::F32);
    squashed_sample(&mu, &log_std, &eps)
}

/// Acting with the Gaussian actor: `[S, obs]` -> `[S, act]`; a sample, or tanh(mu) when
/// deterministic (SB3's evaluation).
pub fn gaussian_policy_act(actor: &Tree<Tensor>, obs: &Tensor, key: &Tensor, deterministic: bool) -> Tensor {
    let o = obs.expand_dims(1);
    let a = if deterministic { gaussian_actor(actor, &o).0.tanh() } else { gaussian_policy_sample(actor, &o, key).0 };
    squeeze_axis1(&a)
}

/// `[S, 1, act]` -> `[S, act]`.
pub fn squeeze_axis1(x: &Tensor) -> Tensor {
    let mut s = x.shape().to_vec();
    s.remove(1);
    x.reshape(&s)
}

/// log(alpha) as a one-leaf network `log_alpha.value` `[S]` with its own Adam state.
pub fn add_log_alpha(state: &mut Tree<Tensor>, g: &Graph, initial_alpha: f64, seeds: usize) {
    let log_alpha = g.full(initial_alpha.ln(), DType::F32, &[seeds]);
    add_net(state, g, "log_alpha", Tree::from_pairs([("value".to_string(), log_alpha)]));
}

/// SB3's temperature step: alpha_old = exp(log_alpha) (no gradient), then one Adam step of
/// log_alpha on -(log_alpha * (log pi + target_entropy).detach()).mean(). `logp_pi` is
/// `[S, B]`. Returns (alpha_old `[S]`, the loss `[S]`).
pub fn temperature_update(state: &Tree<Tensor>, next: &mut Tree<Tensor>, logp_pi: &Tensor, target_entropy: f64, lr: f64) -> (Tensor, Tensor) {
    let log_alpha = state.get("log_alpha.value").expect("log_alpha");
    let alpha = log_alpha.exp().stop_gradient();
    let entropy_term = (logp_pi + target_entropy).stop_gradient();
    let loss = seed_mean(&(-(log_alpha.expand_dims(1) * &entropy_term)));
    adam_update(state, next, "log_alpha", &loss.sum_all(), lr);
    (alpha, loss)
}

// ---- critics under fixed names

/// Name of critic i's subtree (`critic.q{i}`).
pub fn critic_name(i: usize) -> String {
    format!("critic.q{i}")
}

/// Name of critic i's target copy (`critic_target.q{i}`).
pub fn critic_target_name(i: usize) -> String {
    format!("critic_target.q{i}")
}

/// Add `keys.len()` critics on concat(obs, action) with `outputs` outputs each (1, or the
/// atoms of a distributional critic), their Adam states and target copies equal to them.
pub fn add_critics(state: &mut Tree<Tensor>, g: &Graph, keys: &[Tensor], input: usize, hidden: &[usize], outputs: usize) {
    for (i, k) in keys.iter().enumerate() {
        let q = mlp_init(k, &sizes(input, hidden, outputs), DType::F32);
        state.merge(q.clone().prefixed(&critic_target_name(i))).expect("distinct");
        add_net(state, g, &critic_name(i), q);
    }
}

/// The initial state of the stochastic-actor agents (SAC/MAC, TQC/MQC): actor, critics with
/// targets, log-alpha, the protester when moderate, the update key.
#[allow(clippy::too_many_arguments)]
pub fn init_stochastic(g: &Graph, key: &Tensor, obs: usize, act: usize, actor_hidden: &[usize], critic_hidden: &[usize], n_critics: usize, critic_outputs: usize, initial_alpha: f64, moderate: bool) -> Tree<Tensor> {
    let k = split_keys(key, n_critics + 3);
    let mut state = Tree::new();
    add_net(&mut state, g, "actor", gaussian_actor_init(&k[0], obs, actor_hidden, act));
    add_critics(&mut state, g, &k[1..1 + n_critics], obs + act, critic_hidden, critic_outputs);
    add_log_alpha(&mut state, g, initial_alpha, k[0].shape()[0]);
    if moderate {
        super::moderate::init_protester(&mut state, g, &k[n_critics + 1], obs, critic_hidden);
    }
    state.insert("rng", k[n_critics + 2].clone());
    state
}
