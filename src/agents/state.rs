//! The agent state's schema: [`AgentState`] holds every network, target copy, Adam state, the
//! temperature and the update key of an agent, generic over the leaf type. The same struct is
//! the traced state (`Tensor`), the compile signature (`Aval`) and the device state
//! (`DeviceBuffer`). It is a [`Pytree`]: a compiled update takes and returns its leaves in field
//! order and the trainer gets the same struct back, so no name is built or looked up between
//! updates. Networks are typed too ([`Mlp`], [`GaussianActor`], [`LogAlpha`]): traced code
//! reaches a layer through a field, never through a string.
//!
//! Names exist only where a checkpoint is written or read: [`AgentState::iter`] gives each
//! leaf's dotted name (the checkpoint key without `state.`); a resume reads a checkpoint's
//! leaves by the names of the state its programs were compiled for (`train/open.rs`).

use anyhow::Result;
use graphs::nn::{Dense, Mlp};
use graphs::pytree::{self, join, Pytree};
use graphs::Tree;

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

graphs::pytree_struct!(GaussianActor { tree trunk: "trunk", tree mu: "mu", tree log_std: "log_std" });

/// An agent's actor: SB3's deterministic one (an MLP with tanh on its output: DDPG / TD3
/// families) or its squashed Gaussian (SAC / TQC families).
#[derive(Clone, Debug, PartialEq)]
pub enum Actor<T> {
    /// Layers `l{i}`.
    Deterministic(Mlp<T>),
    /// `trunk`, `mu`, `log_std`.
    Gaussian(GaussianActor<T>),
}

graphs::pytree_enum!(Actor { Deterministic, Gaussian });

impl<T> Actor<T> {
    /// The deterministic actor's layers. Panics on a Gaussian actor: the algorithm that built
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
        let shape = if deterministic {
            Actor::Deterministic(Mlp::stored_in(tree, prefix)?)
        } else {
            let head = Dense { w: (), b: () };
            let trunk = Mlp::stored_in(tree, &join(prefix, "trunk"))?;
            Actor::Gaussian(GaussianActor { trunk, mu: head.clone(), log_std: head })
        };
        pytree::take(&shape, tree, prefix)
    }
}

/// The temperature's parameter log(alpha) `[S]`, a one-leaf network (`log_alpha.value`).
#[derive(Clone, Debug, PartialEq)]
pub struct LogAlpha<T> {
    /// log(alpha).
    pub value: T,
}

graphs::pytree_struct!(LogAlpha { leaf value: "value" });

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

graphs::pytree_struct!([T, P: Pytree<T>] AdamState<P, T> => AdamState<P::With<U>, U> {
    tree m: "m",
    tree v: "v",
    leaf t: "t",
});

// A network named `name` has its parameters under `name.*` and their Adam state under
// `opt.name.*`: the names do not nest under one prefix, so a `Net` only names itself right at the
// top of a state.
graphs::pytree_struct!([T, P: Pytree<T>] Net<P, T> => Net<P::With<U>, U> {
    tree params: (|p| p.to_string()),
    tree adam: (|p| format!("opt.{p}")),
});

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

// The checkpoint's names, without `state.`: the state is the top of its tree.
graphs::pytree_struct!(AgentState {
    tree actor: "actor",
    tree actor_target: "actor_target",
    list critics: "critic.q",
    list critic_targets: "critic_target.q",
    tree protester: "protester",
    tree log_alpha: "log_alpha",
    leaf rng: "rng",
});

impl<T> AgentState<T> {
    /// (name, leaf) pairs, borrowed, in the leaves' order: the checkpoint's tensors.
    pub fn iter(&self) -> impl Iterator<Item = (String, &T)> {
        pytree::named(self).into_iter()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A one-layer network of leaves 0 (the leaves' values do not matter here).
    fn mlp() -> Mlp<u32> {
        Mlp { layers: vec![Dense { w: 0, b: 0 }] }
    }

    fn net<P: Clone>(params: P) -> Net<P, u32> {
        Net { params: params.clone(), adam: AdamState { m: params.clone(), v: params, t: 0 } }
    }

    /// The checkpoint names of network `name` with one layer: its parameters and Adam state.
    fn net_names(name: &str) -> Vec<String> {
        [name.to_string(), format!("opt.{name}.m"), format!("opt.{name}.v")]
            .iter()
            .flat_map(|p| [format!("{p}.l0.w"), format!("{p}.l0.b")])
            .chain([format!("opt.{name}.t")])
            .collect()
    }

    #[test]
    fn leaves_are_named_as_checkpoints_name_them_in_field_order() {
        let state = AgentState {
            actor: net(Actor::Deterministic(mlp())),
            actor_target: Some(Actor::Deterministic(mlp())),
            critics: vec![net(mlp()), net(mlp())],
            critic_targets: vec![mlp(), mlp()],
            protester: Some(net(mlp())),
            log_alpha: None,
            rng: 0,
        };
        let mut expected = net_names("actor");
        expected.extend(["actor_target.l0.w", "actor_target.l0.b"].map(String::from));
        expected.extend(net_names("critic.q0"));
        expected.extend(net_names("critic.q1"));
        expected.extend(
            ["critic_target.q0.l0.w", "critic_target.q0.l0.b", "critic_target.q1.l0.w", "critic_target.q1.l0.b"]
                .map(String::from),
        );
        expected.extend(net_names("protester"));
        expected.push("rng".into());
        assert_eq!(pytree::names(&state), expected);
        let numbered = pytree::rebuild(&state, (0..expected.len() as u32).collect()).unwrap();
        let pairs: Vec<(String, u32)> = numbered.iter().map(|(n, x)| (n, *x)).collect();
        assert_eq!(pairs, expected.into_iter().zip(0..).collect::<Vec<_>>());

        let gaussian = GaussianActor { trunk: mlp(), mu: Dense { w: 0, b: 0 }, log_std: Dense { w: 0, b: 0 } };
        let names = pytree::names(&Actor::Gaussian(gaussian));
        assert_eq!(names, ["trunk.l0.w", "trunk.l0.b", "mu.w", "mu.b", "log_std.w", "log_std.b"]);
        let alpha = Net {
            params: LogAlpha { value: 1 },
            adam: AdamState { m: LogAlpha { value: 2 }, v: LogAlpha { value: 3 }, t: 4 },
        };
        let mut names = vec![];
        alpha.leaf_names("log_alpha", &mut names);
        assert_eq!(names, ["log_alpha.value", "opt.log_alpha.m.value", "opt.log_alpha.v.value", "opt.log_alpha.t"]);
    }
}
