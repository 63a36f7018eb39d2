//! The vectorised runner: same results for 1 and 2 threads, and SAME_STEP autoreset that keeps
//! the true final observation.
use envs::{make, Options, VecEnv};

fn actions(rng: &mut envs::rng::Rng, n_envs: usize, high: &[f64]) -> Vec<Vec<f64>> {
    (0..n_envs).map(|_| high.iter().map(|&h| rng.uniform(-h, h)).collect()).collect()
}

fn rollout(id: &str, threads: usize, steps: usize) -> Vec<envs::VecStep> {
    let seeds = [11, 12, 13, 14, 15];
    let mut venv = VecEnv::new(id, &Options::new(), &seeds, threads).unwrap();
    venv.reset().unwrap();
    let high = venv.action_space().high.clone();
    let mut rng = envs::rng::Rng::new(99);
    (0..steps).map(|_| venv.step(&actions(&mut rng, seeds.len(), &high)).unwrap()).collect()
}

#[test]
fn one_and_two_threads_give_identical_results() {
    for id in ["Hopper-v4", "Pendulum-v1"] {
        let (a, b) = (rollout(id, 1, 250), rollout(id, 2, 250));
        for (t, (x, y)) in a.iter().zip(&b).enumerate() {
            assert_eq!(x.steps, y.steps, "{id} step {t}");
            assert_eq!(x.reset_obs, y.reset_obs, "{id} step {t}");
        }
    }
}

#[test]
fn autoreset_keeps_the_final_observation_and_matches_a_single_env() {
    let steps = rollout("Hopper-v4", 2, 200);
    let ended: usize = steps.iter().map(|s| s.reset_obs.iter().flatten().count()).sum();
    assert!(ended > 0, "random Hopper actions should end some episodes in 200 steps");
    // Env 0 of the vector must behave exactly like a lone env with seed 11 that is reset with
    // reset_unseeded after every episode end.
    let mut env = make("Hopper-v4", &Options::new()).unwrap();
    let mut obs = env.reset(11).unwrap();
    let mut rng = envs::rng::Rng::new(99);
    let high = env.action_space().high.clone();
    for (t, vs) in steps.iter().enumerate() {
        let all = actions(&mut rng, 5, &high);
        let step = env.step(&all[0]).unwrap();
        assert_eq!(step, vs.steps[0], "step {t}");
        assert_ne!(obs, step.obs);
        if step.terminated || step.truncated {
            obs = env.reset_unseeded().unwrap();
            assert_eq!(vs.reset_obs[0].as_deref(), Some(&obs[..]), "step {t}");
            assert_eq!(vs.next_obs(0), &obs[..]);
        } else {
            assert!(vs.reset_obs[0].is_none());
            obs = step.obs.clone();
            assert_eq!(vs.next_obs(0), &obs[..]);
        }
    }
}

#[test]
fn wrong_action_count_and_bad_action_are_errors() {
    let mut venv = VecEnv::new("Hopper-v5", &Options::new(), &[1, 2], 2).unwrap();
    venv.reset().unwrap();
    assert!(venv.step(&[vec![0.0; 3]]).is_err());
    let err = venv.step(&[vec![0.0; 3], vec![0.0, f64::NAN, 0.0]]).unwrap_err();
    let text = format!("{err:#}");
    assert!(text.contains("vector env 1") && text.contains("Hopper-v5: action[1]"), "{text}");
    assert!(VecEnv::new("Hopper-v5", &Options::new(), &[], 1).is_err());
}

#[test]
fn step_each_steps_in_parallel_and_leaves_resets_to_the_caller() {
    // Two threads, seeded resets chosen by the caller: each env must follow a lone env that is
    // reset with the same seeds, and an ended episode is not restarted by step_each.
    let seeds = [3, 4];
    let mut venv = VecEnv::new("Hopper-v4", &Options::new(), &seeds, 2).unwrap();
    let mut lone: Vec<_> = seeds.iter().map(|_| make("Hopper-v4", &Options::new()).unwrap()).collect();
    for (i, &s) in seeds.iter().enumerate() {
        assert_eq!(venv.envs_mut()[i].reset(s).unwrap(), lone[i].reset(s).unwrap());
    }
    let high = venv.action_space().high.clone();
    let mut rng = envs::rng::Rng::new(5);
    let mut ended = 0;
    for t in 0..300u64 {
        let a = actions(&mut rng, seeds.len(), &high);
        let steps = venv.step_each(&a).unwrap();
        for (i, st) in steps.iter().enumerate() {
            assert_eq!(*st, lone[i].step(&a[i]).unwrap(), "env {i} step {t}");
            if st.terminated || st.truncated {
                ended += 1;
                let seed = 100 + t;
                assert_eq!(venv.envs_mut()[i].reset(seed).unwrap(), lone[i].reset(seed).unwrap());
            }
        }
    }
    assert!(ended > 0, "random Hopper actions should end some episodes in 300 steps");
    assert!(venv.step_each(&[vec![0.0; 3]]).is_err());
}
