//! The Env API beyond parity: spaces and dt, TimeLimit truncation, seeded resets (distributions
//! and draw order), determinism, bad inputs, and MuJoCo warnings surfacing in info.
use envs::rng::Rng;
use envs::{make, Options};

fn opts(pairs: &[&str]) -> Options {
    envs::parse_options(pairs).unwrap()
}

#[test]
fn spaces_dt_and_frame_skip_match_gymnasium() {
    // (id, obs size, action size, dt, frame_skip)
    let table = [
        ("Hopper-v4", 11, 3, 0.008, 4),
        ("Hopper-v5", 11, 3, 0.008, 4),
        ("Walker2d-v4", 17, 6, 0.008, 4),
        ("Walker2d-v5", 17, 6, 0.008, 4),
        ("HalfCheetah-v4", 17, 6, 0.05, 5),
        ("HalfCheetah-v5", 17, 6, 0.05, 5),
        ("Ant-v4", 27, 8, 0.05, 5),
        ("Ant-v5", 105, 8, 0.05, 5),
        ("Humanoid-v4", 376, 17, 0.015, 5),
        ("Humanoid-v5", 348, 17, 0.015, 5),
        ("Pendulum-v1", 3, 1, 0.05, 1),
    ];
    assert_eq!(envs::ids().len(), table.len());
    for (id, n_obs, n_act, dt, frame_skip) in table {
        let mut env = make(id, &Options::new()).unwrap();
        assert_eq!(env.observation_space().shape, vec![n_obs], "{id}");
        assert_eq!(env.action_space().shape, vec![n_act], "{id}");
        assert!((env.dt() - dt).abs() < 1e-12, "{id}: dt {}", env.dt());
        assert_eq!(env.frame_skip(), frame_skip, "{id}");
        assert_eq!(env.reset(0).unwrap().len(), n_obs, "{id}");
    }
    // Gymnasium's float32 Box: Humanoid's ctrlrange 0.4 is 0.4f32.
    let h = make("Humanoid-v4", &Options::new()).unwrap();
    assert_eq!(h.action_space().high[0], 0.4000000059604645);
    let p = make("Pendulum-v1", &Options::new()).unwrap();
    assert_eq!((p.action_space().low[0], p.action_space().high[0]), (-2.0, 2.0));
    assert_eq!(p.observation_space().high, vec![1.0, 1.0, 8.0]);
    // Options change the observation size as in Gymnasium.
    let sizes = [
        ("Ant-v4", "use_contact_forces=true", 111),
        ("Ant-v5", "include_cfrc_ext_in_observation=false", 27),
        ("Humanoid-v5", "include_cinert_in_observation=false", 218),
        ("Hopper-v4", "exclude_current_positions_from_observation=false", 12),
    ];
    for (id, opt, n) in sizes {
        assert_eq!(make(id, &opts(&[opt])).unwrap().observation_space().size(), n, "{id} {opt}");
    }
}

#[test]
fn time_limit_truncates_not_terminates() {
    for (id, limit) in [("HalfCheetah-v4", 1000), ("Pendulum-v1", 200)] {
        let mut env = make(id, &Options::new()).unwrap();
        assert_eq!(env.max_episode_steps(), limit);
        env.reset(3).unwrap();
        let zero = vec![0.0; env.action_space().size()];
        for t in 1..=limit {
            let s = env.step(&zero).unwrap();
            assert!(!s.terminated, "{id} step {t}");
            assert_eq!(s.truncated, t == limit, "{id} step {t}");
        }
    }
    let mut env = make("Hopper-v5", &opts(&["max_episode_steps=5"])).unwrap();
    env.reset(0).unwrap();
    let truncated: Vec<bool> = (0..5).map(|_| env.step(&[0.0; 3]).unwrap().truncated).collect();
    assert_eq!(truncated, [false, false, false, false, true]);
    assert!(make("Hopper-v5", &opts(&["max_episode_steps=0"])).is_err());
}

#[test]
fn seeded_resets_are_deterministic_and_draw_qpos_then_qvel() {
    let mut a = make("Ant-v5", &Options::new()).unwrap();
    let mut b = make("Ant-v5", &Options::new()).unwrap();
    assert_eq!(a.reset(42).unwrap(), b.reset(42).unwrap());
    assert_ne!(a.reset(42).unwrap(), a.reset(43).unwrap());
    // The noise is exactly: qpos0 + U(-0.1, 0.1) for 15 coordinates, then 0.1 * N(0,1) for 14.
    a.reset(7).unwrap();
    let (qpos, qvel) = a.state();
    let mut rng = Rng::new(7);
    let qpos0 = [0.0, 0.0, 0.75, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
    let want_qpos: Vec<f64> = qpos0.iter().map(|q| q + rng.uniform(-0.1, 0.1)).collect();
    let want_qvel: Vec<f64> = (0..14).map(|_| 0.0 + 0.1 * rng.standard_normal()).collect();
    assert_eq!(qpos, want_qpos);
    assert_eq!(qvel, want_qvel);
    // reset_unseeded continues the stream: two episodes differ, and replaying the seed repeats them.
    let first = (a.reset(9).unwrap(), a.reset_unseeded().unwrap());
    assert_ne!(first.0, first.1);
    assert_eq!(first, (a.reset(9).unwrap(), a.reset_unseeded().unwrap()));
}

/// Mean and standard deviation of qpos/qvel over many seeded resets.
fn moments(id: &str, n: u64) -> (Vec<f64>, Vec<f64>, Vec<f64>, Vec<f64>) {
    let mut env = make(id, &Options::new()).unwrap();
    let states: Vec<(Vec<f64>, Vec<f64>)> = (0..n)
        .map(|s| {
            env.reset(s).unwrap();
            env.state()
        })
        .collect();
    type State = (Vec<f64>, Vec<f64>);
    let stat = |pick: &dyn Fn(&State) -> &Vec<f64>| {
        let dim = pick(&states[0]).len();
        let mean: Vec<f64> = (0..dim).map(|i| states.iter().map(|s| pick(s)[i]).sum::<f64>() / n as f64).collect();
        let std: Vec<f64> = (0..dim)
            .map(|i| (states.iter().map(|s| (pick(s)[i] - mean[i]).powi(2)).sum::<f64>() / n as f64).sqrt())
            .collect();
        (mean, std)
    };
    let (qm, qs) = stat(&|s| &s.0);
    let (vm, vs) = stat(&|s| &s.1);
    (qm, qs, vm, vs)
}

#[test]
fn reset_noise_has_the_documented_distributions() {
    let n = 4000;
    let uniform_std = |scale: f64| scale / 3f64.sqrt();
    // (id, qpos0, qpos noise std, qvel noise std)
    let cases: [(&str, Vec<f64>, f64, f64); 6] = [
        ("Hopper-v4", vec![0.0, 1.25, 0.0, 0.0, 0.0, 0.0], uniform_std(5e-3), uniform_std(5e-3)),
        ("Walker2d-v5", [vec![0.0, 1.25], vec![0.0; 7]].concat(), uniform_std(5e-3), uniform_std(5e-3)),
        ("HalfCheetah-v4", vec![0.0; 9], uniform_std(0.1), 0.1),
        ("Ant-v4", [vec![0.0, 0.0, 0.75, 1.0], vec![0.0; 11]].concat(), uniform_std(0.1), 0.1),
        ("Humanoid-v5", [vec![0.0, 0.0, 1.4, 1.0], vec![0.0; 20]].concat(), uniform_std(0.01), uniform_std(0.01)),
        ("Pendulum-v1", vec![0.0], uniform_std(std::f64::consts::PI), uniform_std(1.0)),
    ];
    for (id, qpos0, qpos_std, qvel_std) in cases {
        let (qm, qs, vm, vs) = moments(id, n);
        let tol_mean = |std: f64| 4.0 * std / (n as f64).sqrt();
        for i in 0..qm.len() {
            assert!((qm[i] - qpos0[i]).abs() < tol_mean(qpos_std), "{id} qpos[{i}] mean {}", qm[i]);
            assert!((qs[i] / qpos_std - 1.0).abs() < 0.06, "{id} qpos[{i}] std {} vs {qpos_std}", qs[i]);
        }
        for i in 0..vm.len() {
            assert!(vm[i].abs() < tol_mean(qvel_std), "{id} qvel[{i}] mean {}", vm[i]);
            assert!((vs[i] / qvel_std - 1.0).abs() < 0.06, "{id} qvel[{i}] std {} vs {qvel_std}", vs[i]);
        }
    }
}

#[test]
fn bad_actions_name_the_env_and_the_index() {
    let mut env = make("Hopper-v4", &Options::new()).unwrap();
    let err = env.step(&[0.0; 3]).unwrap_err().to_string();
    assert!(err.contains("Hopper-v4") && err.contains("before reset"), "{err}");
    env.reset(0).unwrap();
    let err = env.step(&[0.0; 2]).unwrap_err().to_string();
    assert!(err.contains("Hopper-v4") && err.contains("2 values, expected 3"), "{err}");
    let err = env.step(&[0.0, f64::NAN, 0.0]).unwrap_err().to_string();
    assert!(err.contains("Hopper-v4") && err.contains("action[1]") && err.contains("NaN"), "{err}");
    let err = env.step(&[0.0, 0.0, f64::NEG_INFINITY]).unwrap_err().to_string();
    assert!(err.contains("action[2]") && err.contains("inf"), "{err}");
    let mut p = make("Pendulum-v1", &Options::new()).unwrap();
    p.reset(0).unwrap();
    assert!(p.step(&[f64::INFINITY]).unwrap_err().to_string().contains("Pendulum-v1: action[0]"));
    // A bad state length is an error too.
    let err = env.set_state(&[0.0; 5], &[0.0; 6]).unwrap_err();
    assert!(format!("{err:#}").contains("6 qpos"), "{err:#}");
}

#[test]
fn unknown_ids_and_options_list_the_known_ones() {
    let err = make("Hopper-v3", &Options::new()).err().unwrap().to_string();
    assert!(err.contains("Hopper-v3") && err.contains("Hopper-v4") && err.contains("Pendulum-v1"), "{err}");
    let err = make("Ant-v4", &opts(&["include_cfrc_ext_in_observation=true"])).err().unwrap().to_string();
    assert!(err.contains("Ant-v4") && err.contains("use_contact_forces"), "{err}");
    let err = make("Hopper-v4", &opts(&["healthy_z_range=1.0"])).err().unwrap().to_string();
    assert!(err.contains("healthy_z_range"), "{err}");
}

#[test]
fn unstable_simulation_is_reported_in_info() {
    // A huge joint velocity makes MuJoCo's accelerations blow up; MuJoCo then resets the data
    // and counts a warning, which must reach the caller instead of passing silently.
    let mut env = make("Hopper-v5", &Options::new()).unwrap();
    env.reset(0).unwrap();
    let (qpos, mut qvel) = env.state();
    qvel[3] = 1e160;
    env.set_state(&qpos, &qvel).unwrap();
    let step = env.step(&[0.0; 3]).unwrap();
    let warned: Vec<&String> = step.info.keys().filter(|k| k.starts_with("mujoco_warning_")).collect();
    assert!(!warned.is_empty(), "info {:?}", step.info);
    // The next, ordinary step reports nothing new.
    env.reset(0).unwrap();
    let step = env.step(&[0.0; 3]).unwrap();
    assert!(step.info.keys().all(|k| !k.starts_with("mujoco_warning_")), "{:?}", step.info);
}

#[test]
fn options_report_gymnasium_defaults() {
    let env = make("Ant-v4", &Options::new()).unwrap();
    let get = |name: &str| env.options().iter().find(|(n, _)| n == name).map(|(_, v)| v.clone());
    assert_eq!(get("use_contact_forces"), Some(envs::OptValue::Bool(false)));
    assert_eq!(get("healthy_z_range"), Some(envs::OptValue::Range(0.2, 1.0)));
    assert_eq!(get("ctrl_cost_weight"), Some(envs::OptValue::Num(0.5)));
    assert_eq!(get("max_episode_steps"), Some(envs::OptValue::Num(1000.0)));
}
