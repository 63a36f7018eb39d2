//! Pieces every agent shares: network builders (SB3's architectures), the tanh-squashed
//! Gaussian, Adam and Polyak steps on the typed state (`state.rs`), and small shape helpers. Everything
//! carries the leading seed axis S: weights `[S, in, out]`, activations `[S, B, features]`.

use super::state::{Actor, AdamState, AgentState, GaussianActor, LogAlpha, MlpNet, Net};
use super::{Dims, UpdateMetrics};
use crate::config::TrainConfig;
use graphs::nn::{dense, Dense, Mlp};
use graphs::optim::{polyak, Adam};
use graphs::random;
use graphs::{DType, Pytree, Tensor};

/// `[in, h1, ..., out]`.
pub fn sizes(input: usize, hidden: &[usize], output: usize) -> Vec<usize> {
    [&[input], hidden, &[output]].concat()
}

/// `n` independent keys `[S, 2]` from one key `[S, 2]`.
pub fn split_keys(key: &Tensor, n: usize) -> Vec<Tensor> {
    (0..n).map(|i| random::split_at(key, n, i)).collect()
}

// ---- networks

/// SB3's deterministic actor (TD3Policy's Actor): MLP with ReLU, tanh on the output.
pub fn deterministic_actor(p: &Mlp<Tensor>, obs: &Tensor) -> Tensor {
    p.apply(obs).tanh()
}

/// SB3's SAC actor (`GaussianActor`): the trunk's layers, then the two heads on its output.
pub fn gaussian_actor_init(key: &Tensor, obs: usize, hidden: &[usize], act: usize) -> GaussianActor<Tensor> {
    let k = split_keys(key, 3);
    let last = hidden[hidden.len() - 1];
    GaussianActor {
        trunk: Mlp::init(&k[0], &sizes(obs, &hidden[..hidden.len() - 1], last), DType::F32),
        mu: Dense::init(&k[1], last, act, DType::F32),
        log_std: Dense::init(&k[2], last, act, DType::F32),
    }
}

/// Mean and log-std (clamped to [-20, 2], SB3's LOG_STD_MIN/MAX) of the pre-squash Gaussian.
pub fn gaussian_actor(p: &GaussianActor<Tensor>, obs: &Tensor) -> (Tensor, Tensor) {
    let h = p.trunk.apply(obs).relu();
    // The two heads run as one matmul on their concatenated weights: fewer small GEMMs in the
    // forward and backward passes; the parameters stay two layers.
    let g = obs.graph();
    let w = g.concatenate(&[&p.mu.w, &p.log_std.w], p.mu.w.rank() - 1);
    let b = g.concatenate(&[&p.mu.b, &p.log_std.b], p.mu.b.rank() - 1);
    let out = dense(&h, &w, &b);
    let act = p.mu.b.shape()[p.mu.b.rank() - 1];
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
pub fn critic(p: &Mlp<Tensor>, obs: &Tensor, action: &Tensor) -> Tensor {
    p.apply(&obs.graph().concatenate(&[obs, action], 2))
}

/// Q(s, a) of a scalar critic: `[S, B]`.
pub fn q_value(critic_params: &Mlp<Tensor>, obs: &Tensor, action: &Tensor) -> Tensor {
    squeeze_last(&critic(critic_params, obs, action))
}

/// The min over critics of Q(s, a): `[S, B]` (the min-Q target, TD3 / SAC).
pub fn min_q_value<'a>(critics: impl IntoIterator<Item = &'a Mlp<Tensor>>, obs: &Tensor, action: &Tensor) -> Tensor {
    critics.into_iter().map(|c| q_value(c, obs, action)).reduce(|q, x| q.minimum(&x)).expect("at least one critic")
}

/// The critics' Q(s, a) on the batch (`[S, B]` each) and the sum over critics of their
/// per-seed MSEs to the target y (`[S]`): SB3's TD3 loss as is, SAC's times 0.5.
pub fn critic_mse_sum(critics: &[MlpNet<Tensor>], obs: &Tensor, action: &Tensor, y: &Tensor) -> (Vec<Tensor>, Tensor) {
    let qs: Vec<Tensor> = critics.iter().map(|c| q_value(&c.params, obs, action)).collect();
    let loss = qs.iter().map(|q| seed_mean(&(q - y).square())).reduce(|a, b| a + b).expect("at least one critic");
    (qs, loss)
}

/// Drop the last axis of size 1: `[S, B, 1]` -> `[S, B]`.
pub fn squeeze_last(x: &Tensor) -> Tensor {
    x.reshape(&x.shape()[..x.rank() - 1])
}

/// Per-seed mean over every axis but the first: `[S, ...]` -> `[S]`.
pub fn seed_mean(x: &Tensor) -> Tensor {
    x.mean(&(1..x.rank()).collect::<Vec<_>>())
}

/// `[S, 1, act]` -> `[S, act]`.
pub fn squeeze_axis1(x: &Tensor) -> Tensor {
    x.reshape(&[&x.shape()[..1], &x.shape()[2..]].concat())
}

// ---- training a network: Adam and Polyak on the typed state

/// The start of every update: the state to overwrite, no metrics yet, and `n` keys split from
/// the state's, the first of which is the next state's key.
pub fn begin_update(state: &AgentState<Tensor>, n: usize) -> (AgentState<Tensor>, UpdateMetrics<Tensor>, Vec<Tensor>) {
    let k = split_keys(&state.rng, n);
    (AgentState { rng: k[0].clone(), ..state.clone() }, UpdateMetrics::default(), k)
}

/// A network with fresh Adam state (zero moments, count 0).
pub fn new_net<P: Pytree<Tensor, With<Tensor> = P>>(params: P) -> Net<P, Tensor> {
    let g = graphs::pytree::leaves(&params)[0].graph().clone();
    let zeros = || params.map_ref(&mut |p| g.zeros(p.dtype(), p.shape()));
    Net { adam: AdamState { m: zeros(), v: zeros(), t: g.scalar(0.0, DType::F32) }, params }
}

/// One Adam step of `net` on the gradient of `loss` with respect to its parameters.
pub fn adam_step<P: Pytree<Tensor, With<Tensor> = P>>(net: &Net<P, Tensor>, loss: &Tensor, lr: f64) -> Net<P, Tensor> {
    let grads = graphs::value_and_grad(loss, &net.params).1;
    let (params, m, v, t) = Adam::new(lr)
        .step(&net.params, &grads, &net.adam.m, &net.adam.v, &net.adam.t)
        .expect("gradients mirror the parameters");
    Net { params, adam: AdamState { m, v, t } }
}

/// Polyak-average a target copy toward its online network.
pub fn polyak_toward<P: Pytree<Tensor, With<Tensor> = P>>(target: &P, online: &P, tau: f64) -> P {
    polyak(target, online, tau).expect("a target mirrors its online network")
}

/// `n` critics on concat(obs, action) with `outputs` outputs each (1, or the atoms of a
/// distributional critic), and their target copies equal to them.
pub fn init_critics(
    keys: &[Tensor],
    input: usize,
    hidden: &[usize],
    outputs: usize,
) -> (Vec<MlpNet<Tensor>>, Vec<Mlp<Tensor>>) {
    keys.iter()
        .map(|k| {
            let q = Mlp::init(k, &sizes(input, hidden, outputs), DType::F32);
            (new_net(q.clone()), q)
        })
        .unzip()
}

// ---- the stochastic actors' pieces shared by SAC/MAC and TQC/MQC

/// A reparameterised action sample and its log-prob from the Gaussian actor at `obs`
/// (`[S, B, obs]`), noise from `key` (`[S, 2]`).
pub fn gaussian_policy_sample(actor: &GaussianActor<Tensor>, obs: &Tensor, key: &Tensor) -> (Tensor, Tensor) {
    let (mu, log_std) = gaussian_actor(actor, obs);
    squashed_sample(&mu, &log_std, &random::normal(key, &mu.shape()[1..], DType::F32))
}

/// The same sample from given standard normals `eps` (`[S, B, act]`).
pub fn gaussian_policy_sample_from(actor: &GaussianActor<Tensor>, obs: &Tensor, eps: &Tensor) -> (Tensor, Tensor) {
    let (mu, log_std) = gaussian_actor(actor, obs);
    squashed_sample(&mu, &log_std, eps)
}

/// Acting with the Gaussian actor: `[S, obs]` -> `[S, act]`; a sample, or tanh(mu) when
/// deterministic (SB3's evaluation).
pub fn gaussian_policy_act(actor: &GaussianActor<Tensor>, obs: &Tensor, key: &Tensor, deterministic: bool) -> Tensor {
    let o = obs.expand_dims(1);
    let a = if deterministic { gaussian_actor(actor, &o).0.tanh() } else { gaussian_policy_sample(actor, &o, key).0 };
    squeeze_axis1(&a)
}

/// The state's log_alpha and alpha_old = exp(log_alpha) `[S]`, without gradient: the temperature
/// every loss of a step uses (SB3 reads it before stepping log_alpha).
pub fn current_alpha(state: &AgentState<Tensor>) -> (&Net<LogAlpha<Tensor>, Tensor>, Tensor) {
    let log_alpha = state.log_alpha.as_ref().expect("a stochastic actor's layout has log_alpha");
    (log_alpha, log_alpha.params.value.exp().stop_gradient())
}

/// SB3's temperature step, written into `next`: one Adam step of log_alpha on
/// -(log_alpha * (log pi + target_entropy).detach()).mean(), `logp_pi` (`[S, B]`) the actor's
/// sample at s. Records the temperature's metrics: its loss, `alpha` (alpha_old, `[S]`) and the
/// entropy estimate -mean log pi.
pub fn temperature_update(
    next: &mut AgentState<Tensor>,
    metrics: &mut UpdateMetrics<Tensor>,
    log_alpha: &Net<LogAlpha<Tensor>, Tensor>,
    alpha: Tensor,
    logp_pi: &Tensor,
    target_entropy: f64,
    lr: f64,
) {
    let entropy_term = (logp_pi + target_entropy).stop_gradient();
    let loss = seed_mean(&(-(log_alpha.params.value.expand_dims(1) * &entropy_term)));
    next.log_alpha = Some(adam_step(log_alpha, &loss.sum_all(), lr));
    metrics.alpha_loss = Some(loss);
    metrics.alpha = Some(alpha);
    metrics.entropy = Some(seed_mean(&(-logp_pi)).stop_gradient());
}

/// Polyak-average every critic target in `next` toward its (already updated) critic.
pub fn polyak_critic_targets(next: &mut AgentState<Tensor>, tau: f64) {
    next.critic_targets =
        next.critic_targets.iter().zip(&next.critics).map(|(t, c)| polyak_toward(t, &c.params, tau)).collect();
}

/// A fresh protester (the moderate variants' V_psi) with its Adam state: an MLP on the state
/// alone, scalar output.
pub fn init_protester(key: &Tensor, obs: usize, hidden: &[usize]) -> MlpNet<Tensor> {
    new_net(Mlp::init(key, &sizes(obs, hidden, 1), DType::F32))
}

/// The initial state of the stochastic-actor agents (SAC/MAC, TQC/MQC): actor, critics with
/// targets, log-alpha, the protester when moderate, the update key; their counts, the widths
/// and alpha from `cfg`.
pub fn init_stochastic(key: &Tensor, dims: Dims, cfg: &TrainConfig, critic_outputs: usize) -> AgentState<Tensor> {
    let (actor_hidden, critic_hidden) = (&cfg.actor_hidden, &cfg.critic_hidden);
    let g = key.graph();
    let n_critics = cfg.n_critics;
    let k = split_keys(key, n_critics + 3);
    let (critics, critic_targets) =
        init_critics(&k[1..1 + n_critics], dims.obs + dims.act, critic_hidden, critic_outputs);
    let log_alpha = g.full(cfg.initial_alpha.ln(), DType::F32, &[dims.seeds]);
    AgentState {
        actor: new_net(Actor::Gaussian(gaussian_actor_init(&k[0], dims.obs, actor_hidden, dims.act))),
        actor_target: None,
        critics,
        critic_targets,
        protester: cfg.algo.is_moderate().then(|| init_protester(&k[n_critics + 1], dims.obs, critic_hidden)),
        log_alpha: Some(new_net(LogAlpha { value: log_alpha })),
        rng: k[n_critics + 2].clone(),
    }
}
