//! `gym:ID` envs through the Python worker: Gymnasium's own Pendulum-v1 and Hopper-v4 against
//! the built-in tasks, which are Gymnasium's bit for bit from the same state (lib.rs), so any
//! byte the protocol drops or reorders shows; and what is refused before any step.

use envs::{make, Options};

/// Actions every f32 holds exactly (multiples of 1/16 in [-1, 1]), so that Gymnasium's float32
/// action space sees the very values the f64 built-in task does.
fn exact_actions(step: usize, n: usize, high: f64) -> Vec<f64> {
    (0..n).map(|i| ((((step * 7 + i * 5) % 33) as f64 - 16.0) / 16.0) * high.min(1.0)).collect()
}

/// From the built-in task's seeded reset state, both envs step the same actions to the end of
/// the episode (or `steps`): equal observations and flags at every step, and rewards within
/// float32 rounding: Gymnasium computes the control cost from the float32 action it is given
/// in float32 (NumPy 2 keeps a Python float times a float32 in float32), the built-in task in
/// f64 (compared with f64 actions it is equal, `tests/parity.rs`).
fn same_as_built_in(id: &str, steps: usize) -> usize {
    let mut native = make(id, &Options::new()).unwrap();
    let mut gym = make(&format!("gym:{id}"), &Options::new()).unwrap();
    assert_eq!(gym.observation_space(), native.observation_space(), "{id}");
    assert_eq!(gym.action_space(), native.action_space(), "{id}");
    assert_eq!(gym.max_episode_steps(), native.max_episode_steps(), "{id}");
    assert_eq!((gym.dt(), gym.frame_skip()), (native.dt(), native.frame_skip()), "{id}");
    native.reset(5).unwrap();
    gym.reset(5).unwrap();
    let (qpos, qvel) = native.state();
    let start = native.set_state(&qpos, &qvel).unwrap();
    assert_eq!(gym.set_state(&qpos, &qvel).unwrap(), start, "{id}: the observation of the same state");
    let high = native.action_space().high[0];
    for t in 0..steps {
        let a = exact_actions(t, native.action_space().size(), high);
        let (n, g) = (native.step(&a).unwrap(), gym.step(&a).unwrap());
        assert_eq!((&g.obs, g.terminated, g.truncated), (&n.obs, n.terminated, n.truncated), "{id} step {t}");
        let close = (g.reward - n.reward).abs() <= 1e-6 * n.reward.abs().max(1.0);
        assert!(close, "{id} step {t}: reward {} through the worker, {} built in", g.reward, n.reward);
        if n.terminated || n.truncated {
            return t + 1;
        }
    }
    steps
}

#[test]
fn gymnasiums_own_envs_step_as_the_built_in_tasks_through_the_worker() {
    // 200 steps: Pendulum's TimeLimit truncates the last one, in both.
    assert_eq!(same_as_built_in("Pendulum-v1", 300), 200);
    let hopper = same_as_built_in("Hopper-v4", 1000);
    assert!(hopper > 5, "Hopper-v4 ended after {hopper} steps");
    // A seeded reset is Gymnasium's: the same seed, the same first observation.
    let mut a = make("gym:Hopper-v4", &Options::new()).unwrap();
    let mut b = make("gym:Hopper-v4", &Options::new()).unwrap();
    assert_eq!(a.reset(11).unwrap(), b.reset(11).unwrap());
    assert_ne!(a.reset(11).unwrap(), a.reset(12).unwrap());
}

#[test]
fn what_cannot_be_trained_on_is_refused_at_make_naming_it() {
    let err = |id: &str, options: &Options| format!("{:#}", make(id, options).err().unwrap());
    let e = err("gym:CartPole-v1", &Options::new());
    assert!(e.contains("gym:CartPole-v1") && e.contains("action space is Discrete(2)"), "{e}");
    let e = err("gym:NoSuchEnv-v0", &Options::new());
    assert!(e.contains("gym:NoSuchEnv-v0") && e.contains("NameNotFound"), "{e}");
    let e = err("gym:Pendulum-v1", &envs::parse_options(&["no_such_keyword=1"]).unwrap());
    assert!(e.contains("gym:Pendulum-v1") && e.contains("no_such_keyword"), "{e}");
    // The keyword arguments reach gymnasium.make, typed.
    let typed = ["g=9.0", "max_episode_steps=50", "render_mode=rgb_array"];
    let env = make("gym:Pendulum-v1", &envs::parse_options(&typed).unwrap()).unwrap();
    assert_eq!(env.max_episode_steps(), 50);
}
