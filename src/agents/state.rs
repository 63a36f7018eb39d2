//! The agent state's schema: [`AgentState`] holds every network, target copy, Adam state, the
//! temperature and the update key of an agent, generic over the leaf type. The same struct is
//! the traced state (`Tensor`), the compile signature (`Aval`) and the device state
//! (`DeviceBuffer`). It is a [`Pytree`]: a compiled update takes and returns its leaves in field
//! order and the trainer gets the same struct back, so no name is built or looked up between
//! updates. Networks are typed too ([`Mlp`], [`GaussianActor`], [`LogAlpha`]): traced code
//! reaches a layer through a field, never through a string.
//!
//! Names exist only where a checkpoint is written or read: [`AgentState::iter`] gives each
//! leaf's dotted name (the checkpoint key without `state.`), and [`AgentState::from_named`] takes
//! a checkpoint's leaves back into the structure of a [`Layout`], refusing a missing or
//! unexpected leaf by name.

use crate::config::{Family, TrainConfig};
use anyhow::{anyhow, bail, Result};
use graphs::nn::{Dense, Mlp};
use graphs::pytree::{self, join, Pytree};
use graphs::Tree;

/// Which parts an agent's state has.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Layout {
    /// Online critics (each with a target copy).
    pub n_critics: usize,
    /// A deterministic actor with a target copy (DDPG / TD3 families); otherwise the
    /// tanh-Gaussian actor of SAC / TQC, without a target, plus the temperature.
    pub deterministic_actor: bool,
    /// The protester V_psi (the moderate variants).
    pub protester: bool,
}

impl Layout {
    /// The layout of `cfg.algo`.
    pub fn of(cfg: &TrainConfig) -> Layout {
        Layout {
            n_critics: cfg.n_critics,
            deterministic_actor: matches!(cfg.algo.family(), Family::Ddpg | Family::Td3),
            protester: cfg.algo.is_moderate(),
        }
    }
}

// ---- networks

/// SB3's SAC actor: a ReLU trunk (ReLU after every layer) and two linear heads on it, the mean
/// and the log-std of the pre-squash Gaussian.
#[derive(Clone, Debug, PartialEq)]
pub struct GaussianActor<T> {
    /// The hidden layers (`trunk.l{i}`).
    pub trunk: Mlp<T>,
    /// The mean head (`mu`).
    pub mu: Dense<T>,
    /// The log-std head (`log_std`).
    pub log_std: Dense<T>,
}

impl<T> Pytree<T> for GaussianActor<T> {
    type With<U> = GaussianActor<U>;
    fn map_ref<'a, U>(&'a self, f: &mut dyn FnMut(&'a T) -> U) -> GaussianActor<U> {
        GaussianActor { trunk: self.trunk.map_ref(f), mu: self.mu.map_ref(f), log_std: self.log_std.map_ref(f) }
    }
    fn map_owned<U>(self, f: &mut dyn FnMut(T) -> U) -> GaussianActor<U> {
        GaussianActor { trunk: self.trunk.map_owned(f), mu: self.mu.map_owned(f), log_std: self.log_std.map_owned(f) }
    }
    fn leaf_names(&self, prefix: &str, out: &mut Vec<String>) {
        self.trunk.leaf_names(&join(prefix, "trunk"), out);
        self.mu.leaf_names(&join(prefix, "mu"), out);
        self.log_std.leaf_names(&join(prefix, "log_std"), out);
    }
}

/// An agent's actor: SB3's deterministic one (an MLP with tanh on its output: DDPG / TD3
/// families) or its squashed Gaussian (SAC / TQC families).
#[derive(Clone, Debug, PartialEq)]
pub enum Actor<T> {
    /// Layers `l{i}`.
    Deterministic(Mlp<T>),
    /// `trunk`, `mu`, `log_std`.
    Gaussian(GaussianActor<T>),
}

impl<T> Pytree<T> for Actor<T> {
    type With<U> = Actor<U>;
    fn map_ref<'a, U>(&'a self, f: &mut dyn FnMut(&'a T) -> U) -> Actor<U> {
        match self {
            Actor::Deterministic(m) => Actor::Deterministic(m.map_ref(f)),
            Actor::Gaussian(g) => Actor::Gaussian(g.map_ref(f)),
        }
    }
    fn map_owned<U>(self, f: &mut dyn FnMut(T) -> U) -> Actor<U> {
        match self {
            Actor::Deterministic(m) => Actor::Deterministic(m.map_owned(f)),
            Actor::Gaussian(g) => Actor::Gaussian(g.map_owned(f)),
        }
    }
    fn leaf_names(&self, prefix: &str, out: &mut Vec<String>) {
        match self {
            Actor::Deterministic(m) => m.leaf_names(prefix, out),
            Actor::Gaussian(g) => g.leaf_names(prefix, out),
        }
    }
}

impl<T> Actor<T> {
    /// The deterministic actor's layers. Panics on a Gaussian actor: the [`Layout`] that built
    /// the state fixes the kind, so asking for the other is a bug.
    pub fn deterministic(&self) -> &Mlp<T> {
        match self {
            Actor::Deterministic(m) => m,
            Actor::Gaussian(_) => panic!("a Gaussian actor asked for as a deterministic one"),
        }
    }

    /// The Gaussian actor's networks. Panics on a deterministic actor (see above).
    pub fn gaussian(&self) -> &GaussianActor<T> {
        match self {
            Actor::Gaussian(g) => g,
            Actor::Deterministic(_) => panic!("a deterministic actor asked for as a Gaussian one"),
        }
    }

    /// The actor stored under `prefix` in `tree` (moved out), of the kind `deterministic` says.
    pub fn take(tree: &mut Tree<T>, prefix: &str, deterministic: bool) -> Result<Actor<T>> {
        Ok(if deterministic {
            Actor::Deterministic(Mlp::take(tree, prefix)?)
        } else {
            Actor::Gaussian(GaussianActor {
                trunk: Mlp::take(tree, &join(prefix, "trunk"))?,
                mu: Dense::take(tree, &join(prefix, "mu"))?,
                log_std: Dense::take(tree, &join(prefix, "log_std"))?,
            })
        })
    }
}

/// The temperature's parameter log(alpha) `[S]`, a one-leaf network (`log_alpha.value`).
#[derive(Clone, Debug, PartialEq)]
pub struct LogAlpha<T> {
    /// log(alpha).
    pub value: T,
}

impl<T> Pytree<T> for LogAlpha<T> {
    type With<U> = LogAlpha<U>;
    fn map_ref<'a, U>(&'a self, f: &mut dyn FnMut(&'a T) -> U) -> LogAlpha<U> {
        LogAlpha { value: f(&self.value) }
    }
    fn map_owned<U>(self, f: &mut dyn FnMut(T) -> U) -> LogAlpha<U> {
        LogAlpha { value: f(self.value) }
    }
    fn leaf_names(&self, prefix: &str, out: &mut Vec<String>) {
        out.push(join(prefix, "value"));
    }
}

impl<T> LogAlpha<T> {
    fn take(tree: &mut Tree<T>, prefix: &str) -> Result<LogAlpha<T>> {
        let key = join(prefix, "value");
        Ok(LogAlpha { value: tree.remove(&key).ok_or_else(|| anyhow!("`{key}` is missing"))? })
    }
}

/// Adam's moments (in the structure of the parameters `P`) and its step count (a scalar leaf).
#[derive(Clone, Debug, PartialEq)]
pub struct AdamState<P, T> {
    /// First moments.
    pub m: P,
    /// Second moments.
    pub v: P,
    /// Steps taken: a scalar.
    pub t: T,
}

/// A trained network: its parameters and their Adam state.
#[derive(Clone, Debug, PartialEq)]
pub struct Net<P, T> {
    /// The parameters, `[S, ...]` each.
    pub params: P,
    /// Their optimiser state.
    pub adam: AdamState<P, T>,
}

/// A network with parameters in the structure `P`, named `name`: its parameters are
/// `name.*`, their Adam state `opt.name.m.*`, `opt.name.v.*` and `opt.name.t`. These names do
/// not nest under one prefix (`opt.` comes first), so a `Net` is not a [`Pytree`] of its own:
/// [`AgentState`]'s impl visits each one under its name.
impl<T, P: Pytree<T>> Net<P, T> {
    fn map_ref<'a, U>(&'a self, f: &mut dyn FnMut(&'a T) -> U) -> Net<P::With<U>, U> {
        let params = self.params.map_ref(f);
        let m = self.adam.m.map_ref(f);
        let v = self.adam.v.map_ref(f);
        Net { params, adam: AdamState { m, v, t: f(&self.adam.t) } }
    }
    fn map_owned<U>(self, f: &mut dyn FnMut(T) -> U) -> Net<P::With<U>, U> {
        let params = self.params.map_owned(f);
        let m = self.adam.m.map_owned(f);
        let v = self.adam.v.map_owned(f);
        Net { params, adam: AdamState { m, v, t: f(self.adam.t) } }
    }
    fn leaf_names(&self, name: &str, out: &mut Vec<String>) {
        self.params.leaf_names(name, out);
        self.adam.m.leaf_names(&format!("opt.{name}.m"), out);
        self.adam.v.leaf_names(&format!("opt.{name}.v"), out);
        out.push(format!("opt.{name}.t"));
    }
    fn take(tree: &mut Tree<T>, name: &str, take: impl Fn(&mut Tree<T>, &str) -> Result<P>) -> Result<Net<P, T>> {
        let params = take(tree, name)?;
        let m = take(tree, &format!("opt.{name}.m"))?;
        let v = take(tree, &format!("opt.{name}.v"))?;
        let key = format!("opt.{name}.t");
        let t = tree.remove(&key).ok_or_else(|| anyhow!("`{key}` is missing"))?;
        Ok(Net { params, adam: AdamState { m, v, t } })
    }
}

/// The actor with its Adam state.
pub type ActorNet<T> = Net<Actor<T>, T>;
/// A critic (or the protester) with its Adam state.
pub type MlpNet<T> = Net<Mlp<T>, T>;

/// Everything one compiled update reads and writes, for all seeds (leading axis S). The leaves'
/// order, that of the compiled programs, is the fields' order.
#[derive(Clone, Debug, PartialEq)]
pub struct AgentState<T> {
    /// The actor (`actor.*`, Adam under `opt.actor.*`).
    pub actor: ActorNet<T>,
    /// The actor's target copy (`actor_target.*`): deterministic actors only.
    pub actor_target: Option<Actor<T>>,
    /// The critics (`critic.q{i}.*`).
    pub critics: Vec<MlpNet<T>>,
    /// Their target copies (`critic_target.q{i}.*`), as many as critics.
    pub critic_targets: Vec<Mlp<T>>,
    /// The protester V_psi (`protester.*`): moderate variants only.
    pub protester: Option<MlpNet<T>>,
    /// log(alpha) `[S]` (`log_alpha.value`): stochastic actors only.
    pub log_alpha: Option<Net<LogAlpha<T>, T>>,
    /// The update's PRNG key `[S, 2]` (`rng`).
    pub rng: T,
}

/// Name of critic i's subtree.
fn critic_name(i: usize) -> String {
    format!("critic.q{i}")
}

/// Name of critic i's target copy.
fn critic_target_name(i: usize) -> String {
    format!("critic_target.q{i}")
}

const ACTOR: &str = "actor";
const ACTOR_TARGET: &str = "actor_target";
const PROTESTER: &str = "protester";
const LOG_ALPHA: &str = "log_alpha";
const RNG: &str = "rng";

impl<T> Pytree<T> for AgentState<T> {
    type With<U> = AgentState<U>;
    fn map_ref<'a, U>(&'a self, f: &mut dyn FnMut(&'a T) -> U) -> AgentState<U> {
        AgentState {
            actor: self.actor.map_ref(f),
            actor_target: self.actor_target.map_ref(f),
            critics: self.critics.iter().map(|c| c.map_ref(f)).collect(),
            critic_targets: self.critic_targets.map_ref(f),
            protester: self.protester.as_ref().map(|p| p.map_ref(f)),
            log_alpha: self.log_alpha.as_ref().map(|a| a.map_ref(f)),
            rng: f(&self.rng),
        }
    }
    fn map_owned<U>(self, f: &mut dyn FnMut(T) -> U) -> AgentState<U> {
        AgentState {
            actor: self.actor.map_owned(f),
            actor_target: self.actor_target.map_owned(f),
            critics: self.critics.into_iter().map(|c| c.map_owned(f)).collect(),
            critic_targets: self.critic_targets.map_owned(f),
            protester: self.protester.map(|p| p.map_owned(f)),
            log_alpha: self.log_alpha.map(|a| a.map_owned(f)),
            rng: f(self.rng),
        }
    }
    /// The checkpoint's names (without `state.`); `prefix` is not used: the state is the top.
    fn leaf_names(&self, _prefix: &str, out: &mut Vec<String>) {
        self.actor.leaf_names(ACTOR, out);
        self.actor_target.leaf_names(ACTOR_TARGET, out);
        for (i, c) in self.critics.iter().enumerate() {
            c.leaf_names(&critic_name(i), out);
        }
        for (i, t) in self.critic_targets.iter().enumerate() {
            t.leaf_names(&critic_target_name(i), out);
        }
        if let Some(p) = &self.protester {
            p.leaf_names(PROTESTER, out);
        }
        if let Some(a) = &self.log_alpha {
            a.leaf_names(LOG_ALPHA, out);
        }
        out.push(RNG.to_string());
    }
}

impl<T> AgentState<T> {
    /// (name, leaf) pairs, borrowed, in the leaves' order: the checkpoint's tensors.
    pub fn iter(&self) -> impl Iterator<Item = (String, &T)> {
        pytree::named(self).into_iter()
    }

    /// The leaf named `name` (a checkpoint key without `state.`).
    pub fn get(&self, name: &str) -> Option<&T> {
        self.iter().find(|(n, _)| n == name).map(|(_, x)| x)
    }

    /// The state of `layout` from named leaves (a checkpoint's); an error names the first
    /// missing or unexpected leaf.
    pub fn from_named(tree: Tree<T>, layout: &Layout) -> Result<AgentState<T>> {
        let mut rest = tree;
        let state = AgentState::take(&mut rest, layout).map_err(|e| anyhow!("the agent state's leaf {e}"))?;
        if let Some(extra) = rest.names().next() {
            bail!("the agent state has a leaf `{extra}` that this algorithm does not use");
        }
        Ok(state)
    }

    fn take(rest: &mut Tree<T>, layout: &Layout) -> Result<AgentState<T>> {
        let det = layout.deterministic_actor;
        let actor = Net::take(rest, ACTOR, |t, p| Actor::take(t, p, det))?;
        let actor_target = det.then(|| Actor::take(rest, ACTOR_TARGET, det)).transpose()?;
        let critics =
            (0..layout.n_critics).map(|i| Net::take(rest, &critic_name(i), Mlp::take)).collect::<Result<Vec<_>>>()?;
        let critic_targets =
            (0..layout.n_critics).map(|i| Mlp::take(rest, &critic_target_name(i))).collect::<Result<Vec<_>>>()?;
        let protester = layout.protester.then(|| Net::take(rest, PROTESTER, Mlp::take)).transpose()?;
        let log_alpha = (!det).then(|| Net::take(rest, LOG_ALPHA, LogAlpha::take)).transpose()?;
        let rng = rest.remove(RNG).ok_or_else(|| anyhow!("`{RNG}` is missing"))?;
        Ok(AgentState { actor, actor_target, critics, critic_targets, protester, log_alpha, rng })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn leaf_tree(names: &[&str]) -> Tree<u32> {
        Tree::from_pairs(names.iter().enumerate().map(|(i, n)| (n.to_string(), i as u32)))
    }

    fn net(name: &str) -> Vec<String> {
        ["l0.w", "l0.b"]
            .iter()
            .flat_map(|l| [format!("{name}.{l}"), format!("opt.{name}.m.{l}"), format!("opt.{name}.v.{l}")])
            .chain([format!("opt.{name}.t")])
            .collect()
    }

    #[test]
    fn names_round_trip_and_mismatches_are_named() {
        let layout = Layout { n_critics: 2, deterministic_actor: true, protester: true };
        let mut names: Vec<String> =
            ["actor", "critic.q0", "critic.q1", "protester"].iter().flat_map(|n| net(n)).collect();
        names.extend(
            ["actor_target.l0.w", "actor_target.l0.b", "critic_target.q0.l0.w", "critic_target.q0.l0.b"]
                .map(String::from),
        );
        names.extend(["critic_target.q1.l0.w", "critic_target.q1.l0.b", "rng"].map(String::from));
        let refs: Vec<&str> = names.iter().map(String::as_str).collect();
        let tree = leaf_tree(&refs);
        let state = AgentState::from_named(tree.clone(), &layout).unwrap();
        assert_eq!(state.critics.len(), 2);
        assert_eq!(state.get("opt.critic.q1.t"), tree.get("opt.critic.q1.t"));
        // Field order: the actor's parameters (each layer's weight before its bias), its Adam
        // state, then the target copy.
        let order = pytree::names(&state);
        assert_eq!(order[..4], ["actor.l0.w", "actor.l0.b", "opt.actor.m.l0.w", "opt.actor.m.l0.b"]);
        let mut sorted = order.clone();
        sorted.sort();
        assert_eq!(sorted, tree.names().collect::<Vec<_>>());
        let again = Tree::from_pairs(state.iter().map(|(n, x)| (n, *x)));
        assert_eq!(again, tree);
        let rebuilt = pytree::rebuild(&state, pytree::leaves(&state)).unwrap();
        assert_eq!(pytree::into_leaves(rebuilt), pytree::leaves(&state));

        let mut missing = tree.clone();
        missing.remove("opt.protester.t");
        let err = AgentState::from_named(missing, &layout).unwrap_err().to_string();
        assert!(err.contains("`opt.protester.t`"), "{err}");
        let mut extra = tree.clone();
        extra.insert("n_updates", 9);
        let err = AgentState::from_named(extra, &layout).unwrap_err().to_string();
        assert!(err.contains("`n_updates`"), "{err}");
        let no_protester = Layout { protester: false, ..layout };
        let err = AgentState::from_named(tree.clone(), &no_protester).unwrap_err().to_string();
        assert!(err.contains("protester"), "{err}");
        let gaussian = Layout { deterministic_actor: false, ..layout };
        let err = AgentState::from_named(tree, &gaussian).unwrap_err().to_string();
        assert!(err.contains("`actor.trunk.l0.w`"), "{err}");
    }
}
