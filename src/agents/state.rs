//! The agent state's schema: [`AgentState`] names every network, target copy, Adam state, the
//! temperature and the update key of an agent, generic over the leaf type. The same struct is
//! the traced state (`Tensor`), the compile signature (`Aval`) and the device state
//! (`DeviceBuffer`); [`AgentState::into_tree`] gives the dotted names that are both the compiled
//! program's input order and the checkpoint keys (`state.` + name), and
//! [`AgentState::from_tree`] takes them back, refusing a missing or unexpected leaf by name.
//!
//! Which parts exist is a [`Layout`], read off the config once: traced code reaches a network
//! through a field (`state.critics[i]`, `state.protester`), never through a string, so a
//! misspelt name does not compile, and a tree that does not match the layout (a checkpoint of
//! another algorithm, say) is one error at start-up.
//!
//! Inside a network the leaves keep the names of the layer builders (`graphs::nn::mlp_init`:
//! `l{i}.w`, `l{i}.b`; the Gaussian actor adds `trunk.`, `mu.` and `log_std.`), which the same
//! builders read back; [`Layout`] checks the Gaussian heads exist before anything is traced.

use crate::config::{Family, TrainConfig};
use anyhow::{bail, Result};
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

/// Adam's moments and step count for one network (same names as its parameters).
#[derive(Clone, Debug, PartialEq)]
pub struct AdamState<T> {
    /// First moments.
    pub m: Tree<T>,
    /// Second moments.
    pub v: Tree<T>,
    /// Steps taken: a scalar.
    pub t: T,
}

/// A trained network: its parameters and their Adam state.
#[derive(Clone, Debug, PartialEq)]
pub struct Net<T> {
    /// The parameters, `[S, ...]` each.
    pub params: Tree<T>,
    /// Their optimiser state.
    pub adam: AdamState<T>,
}

/// Everything one compiled update reads and writes, for all seeds (leading axis S).
#[derive(Clone, Debug, PartialEq)]
pub struct AgentState<T> {
    /// The actor (`actor.*`, Adam under `opt.actor.*`).
    pub actor: Net<T>,
    /// The actor's target copy (`actor_target.*`): deterministic actors only.
    pub actor_target: Option<Tree<T>>,
    /// The critics (`critic.q{i}.*`).
    pub critics: Vec<Net<T>>,
    /// Their target copies (`critic_target.q{i}.*`), as many as critics.
    pub critic_targets: Vec<Tree<T>>,
    /// The protester V_psi (`protester.*`): moderate variants only.
    pub protester: Option<Net<T>>,
    /// log(alpha) `[S]` as a one-leaf network (`log_alpha.value`): stochastic actors only.
    pub log_alpha: Option<Net<T>>,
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

impl<T> AgentState<T> {
    /// The leaves under their dotted names (sorted: the compiled programs' order).
    pub fn into_tree(self) -> Tree<T> {
        let mut tree = Tree::new();
        let put_net = |tree: &mut Tree<T>, name: &str, net: Net<T>| {
            put(tree, net.params.prefixed(name));
            put(tree, net.adam.m.prefixed(&format!("opt.{name}.m")));
            put(tree, net.adam.v.prefixed(&format!("opt.{name}.v")));
            tree.insert(format!("opt.{name}.t"), net.adam.t);
        };
        put_net(&mut tree, ACTOR, self.actor);
        if let Some(t) = self.actor_target {
            put(&mut tree, t.prefixed(ACTOR_TARGET));
        }
        for (i, (c, t)) in self.critics.into_iter().zip(self.critic_targets).enumerate() {
            put_net(&mut tree, &critic_name(i), c);
            put(&mut tree, t.prefixed(&critic_target_name(i)));
        }
        if let Some(p) = self.protester {
            put_net(&mut tree, PROTESTER, p);
        }
        if let Some(a) = self.log_alpha {
            put_net(&mut tree, LOG_ALPHA, a);
        }
        tree.insert(RNG, self.rng);
        tree
    }

    /// The state of `layout` out of `tree`; an error names the first missing or unexpected leaf.
    pub fn from_tree(tree: Tree<T>, layout: &Layout) -> Result<AgentState<T>> {
        let mut rest = tree;
        let actor = take_net(&mut rest, ACTOR)?;
        let actor_target = layout.deterministic_actor.then(|| take_subtree(&mut rest, ACTOR_TARGET)).transpose()?;
        let mut critics = vec![];
        let mut critic_targets = vec![];
        for i in 0..layout.n_critics {
            critics.push(take_net(&mut rest, &critic_name(i))?);
            critic_targets.push(take_subtree(&mut rest, &critic_target_name(i))?);
        }
        let protester = layout.protester.then(|| take_net(&mut rest, PROTESTER)).transpose()?;
        let log_alpha = (!layout.deterministic_actor).then(|| take_net(&mut rest, LOG_ALPHA)).transpose()?;
        let Some(rng) = rest.remove(RNG) else { bail!("the agent state has no leaf `{RNG}`") };
        if let Some(extra) = rest.names().next() {
            bail!("the agent state has a leaf `{extra}` that this algorithm does not use");
        }
        if log_alpha.as_ref().is_some_and(|a| a.params.get("value").is_none()) {
            bail!("the agent state has no leaf `log_alpha.value`");
        }
        if !layout.deterministic_actor {
            for head in ["mu.w", "mu.b", "log_std.w", "log_std.b", "trunk.l0.w", "trunk.l0.b"] {
                if actor.params.get(head).is_none() {
                    bail!("the Gaussian actor has no leaf `actor.{head}`");
                }
            }
        }
        Ok(AgentState { actor, actor_target, critics, critic_targets, protester, log_alpha, rng })
    }

    /// The same state with `f` applied to every leaf.
    pub fn map<'a, U>(&'a self, mut f: impl FnMut(&'a T) -> U) -> AgentState<U> {
        fn tree<'a, T, U>(t: &'a Tree<T>, f: &mut dyn FnMut(&'a T) -> U) -> Tree<U> {
            Tree::from_pairs(t.iter().map(|(n, x)| (n.to_string(), f(x))))
        }
        fn net<'a, T, U>(n: &'a Net<T>, f: &mut dyn FnMut(&'a T) -> U) -> Net<U> {
            Net {
                params: tree(&n.params, f),
                adam: AdamState { m: tree(&n.adam.m, f), v: tree(&n.adam.v, f), t: f(&n.adam.t) },
            }
        }
        AgentState {
            actor: net(&self.actor, &mut f),
            actor_target: self.actor_target.as_ref().map(|t| tree(t, &mut f)),
            critics: self.critics.iter().map(|c| net(c, &mut f)).collect(),
            critic_targets: self.critic_targets.iter().map(|t| tree(t, &mut f)).collect(),
            protester: self.protester.as_ref().map(|p| net(p, &mut f)),
            log_alpha: self.log_alpha.as_ref().map(|a| net(a, &mut f)),
            rng: f(&self.rng),
        }
    }

    /// The leaves, borrowed, under their names in the order of [`AgentState::into_tree`].
    pub fn as_tree(&self) -> Tree<&T> {
        self.map(|x| x).into_tree()
    }

    /// (name, leaf) pairs, borrowed, in the same order.
    pub fn iter(&self) -> impl Iterator<Item = (String, &T)> {
        self.as_tree().into_pairs()
    }

    /// The leaf named `name` (a checkpoint key without `state.`).
    pub fn get(&self, name: &str) -> Option<&T> {
        self.as_tree().get(name).copied()
    }
}

/// Merge `part` into `tree`: the schema's names are distinct by construction.
fn put<T>(tree: &mut Tree<T>, part: Tree<T>) {
    tree.merge(part).expect("the agent state's names are distinct");
}

/// Move the leaves under `prefix.` out of `tree` (prefix stripped); none is an error.
fn take_subtree<T>(tree: &mut Tree<T>, prefix: &str) -> Result<Tree<T>> {
    let p = format!("{prefix}.");
    let (inside, outside): (Vec<_>, Vec<_>) = std::mem::take(tree).into_pairs().partition(|(n, _)| n.starts_with(&p));
    *tree = Tree::from_pairs(outside);
    if inside.is_empty() {
        bail!("the agent state has no leaves `{prefix}.*`");
    }
    Ok(Tree::from_pairs(inside.into_iter().map(|(n, x)| (n[p.len()..].to_string(), x))))
}

/// Move network `name` and its Adam state out of `tree`.
fn take_net<T>(tree: &mut Tree<T>, name: &str) -> Result<Net<T>> {
    let params = take_subtree(tree, name)?;
    let m = take_subtree(tree, &format!("opt.{name}.m"))?;
    let v = take_subtree(tree, &format!("opt.{name}.v"))?;
    let Some(t) = tree.remove(&format!("opt.{name}.t")) else { bail!("the agent state has no leaf `opt.{name}.t`") };
    Ok(Net { params, adam: AdamState { m, v, t } })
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
        names.extend(["actor_target.l0.w", "critic_target.q0.l0.w", "critic_target.q1.l0.w", "rng"].map(String::from));
        let refs: Vec<&str> = names.iter().map(String::as_str).collect();
        let tree = leaf_tree(&refs);
        let state = AgentState::from_tree(tree.clone(), &layout).unwrap();
        assert_eq!(state.critics.len(), 2);
        assert_eq!(state.get("opt.critic.q1.t"), tree.get("opt.critic.q1.t"));
        assert_eq!(state.as_tree().names().collect::<Vec<_>>(), tree.names().collect::<Vec<_>>());
        assert_eq!(state.into_tree(), tree);

        let mut missing = tree.clone();
        missing.remove("opt.protester.t");
        let err = AgentState::from_tree(missing, &layout).unwrap_err().to_string();
        assert!(err.contains("`opt.protester.t`"), "{err}");
        let mut extra = tree.clone();
        extra.insert("n_updates", 9);
        let err = AgentState::from_tree(extra, &layout).unwrap_err().to_string();
        assert!(err.contains("`n_updates`"), "{err}");
        let no_protester = Layout { protester: false, ..layout };
        let err = AgentState::from_tree(tree, &no_protester).unwrap_err().to_string();
        assert!(err.contains("`opt.protester.m.l0.b`") || err.contains("protester"), "{err}");
    }
}
