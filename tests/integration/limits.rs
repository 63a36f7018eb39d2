//! Inputs at the limits: configurations too large for the machine are refused up front (by the
//! estimate, never by allocating what is refused), env options that could only make NaN are
//! refused by the preflight, and a diverging run stops at the update that diverged, naming the
//! algorithm, seed, step and metric, with its last good checkpoint intact and resumable.

use moderate::config::{default_config, Algo, TrainConfig};
use moderate::train::memory::Available;
use moderate::train::{preflight, preflight_within, Trainer};
use std::process::Command;

fn pendulum(algo: Algo) -> TrainConfig {
    let mut c = default_config(algo, "Pendulum-v1");
    c.steps = 1000;
    c.learning_starts = 300;
    c.batch_size = 16;
    c.buffer_size = 2000;
    c.actor_hidden = vec![8];
    c.critic_hidden = vec![8];
    c.eval_every = 0;
    c.eval_episodes = 1;
    c.log_every = 100;
    c.checkpoint_every = 200;
    c
}

#[test]
fn a_replay_larger_than_memory_is_refused_before_the_run_directory_exists() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let o = Command::new(env!("CARGO_BIN_EXE_moderate"))
        .args(["train", "--algo", "sac", "--env", "Hopper-v4", "--buffer-size", "1e12", "--out"])
        .arg(&out)
        .current_dir(dir.path())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    // An allocation abort ends by a signal: no exit code.
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("buffer_size = 1000000000000: this run needs about 98.2 TiB"), "{err}");
    assert!(err.contains("is available"), "{err}");
    assert!(!out.exists(), "the run directory was created");
}

#[test]
fn huge_networks_are_refused_by_the_preflight_naming_the_field() {
    // The preflight only: nothing is allocated, also on a build without the check.
    let mut c = default_config(Algo::Sac, "Hopper-v4");
    c.actor_hidden = vec![1_000_000_000];
    let err = preflight(&c).unwrap_err().to_string();
    assert!(err.starts_with("actor_hidden = [1000000000]: this run needs about "), "{err}");
    assert!(err.contains("is available"), "{err}");

    // The same with a known budget: the default run fits in 1 GiB, a 10x wider critic does not.
    let gib = Some(Available { bytes: 1 << 30, source: "test" });
    let mut c = default_config(Algo::Td3, "Hopper-v4");
    preflight_within(&c, gib).unwrap();
    c.critic_hidden = vec![8000, 6000];
    let err = preflight_within(&c, gib).unwrap_err().to_string();
    assert!(err.starts_with("critic_hidden = [8000, 6000]: "), "{err}");
    assert!(err.contains("1.00 GiB is available (test)"), "{err}");

    // Widths whose product overflows 64 bits are refused, not wrapped to a small size.
    c.critic_hidden = vec![usize::MAX, usize::MAX];
    let err = preflight_within(&c, Some(Available { bytes: u64::MAX, source: "test" })).unwrap_err().to_string();
    assert!(err.contains("more than 16 EiB"), "{err}");
}

#[test]
fn env_options_that_can_only_diverge_are_refused_before_the_run_starts() {
    let cases: &[(&[&str], &str)] = &[
        (&["ctrl_cost_weight=NaN"], "option ctrl_cost_weight: \"NaN\" is not a number"),
        (&["reset_noise_scale=1e300"], "option reset_noise_scale = 1e300 is outside [0.0, 1.0]"),
        (&["ctrl_cost_weight=inf"], "option ctrl_cost_weight = inf is not a finite number"),
        (&["ctrl_cost_weight=0.1", "ctrl_cost_weight=0.2"], "option ctrl_cost_weight is given twice (0.1 and 0.2)"),
        (
            &["terminate_when_unhealthy=flase"],
            "option terminate_when_unhealthy expects a value like true, got \"flase\"",
        ),
        (&["ctrl_cost_weight=0.1x"], "option ctrl_cost_weight: \"0.1x\" is neither true/false, a number"),
        (&["healthy_z_range=2,1"], "option healthy_z_range = (2.0, 1.0) has low > high"),
    ];
    for (options, needle) in cases {
        let mut c = default_config(Algo::Sac, "Hopper-v4");
        c.env_options = options.iter().map(|s| s.to_string()).collect();
        let err = format!("{:#}", preflight(&c).expect_err(needle));
        assert!(err.contains(needle), "expected `{needle}` in `{err}`");
    }
}

#[test]
fn a_divergence_stops_at_its_update_naming_it_and_keeps_the_last_good_checkpoint() {
    // Learning rates of 1e30 move every parameter by about 1e30 in the first Adam step, so the
    // actor's loss on the updated critic overflows. An alpha_lr of 1e39 is inf in f32: the
    // temperature becomes inf while every loss of that update is still finite.
    let cases = [
        (1e30, 1e30, 3e-4, "at step 301 (update 1): actor_loss = inf"),
        (3e-4, 3e-4, 1e39, "at step 301 (update 1): some updated network parameters are non-finite"),
    ];
    for (actor_lr, critic_lr, alpha_lr, needle) in cases {
        let dir = tempfile::tempdir().unwrap();
        let mut c = pendulum(Algo::Sac);
        c.seeds = vec![4, 7];
        (c.actor_lr, c.critic_lr, c.alpha_lr) = (actor_lr, critic_lr, alpha_lr);
        let mut t = Trainer::new(c, dir.path()).unwrap();
        t.progress_bar = false;
        let err = format!("{:#}", t.run().expect_err(needle));
        assert!(err.contains("training diverged: sac seed 4 ") && err.contains(needle), "{err}");
        drop(t);

        // The checkpoint of step 200 is untouched, finite and resumes.
        let t = Trainer::resume(dir.path(), None).unwrap();
        assert_eq!(t.step(), 200);
        for (name, b) in t.state().unwrap().iter() {
            if b.aval().dtype == graphs::DType::F32 {
                assert!(b.to_host::<f32>().unwrap().iter().all(|x| x.is_finite()), "{name}");
            }
        }
    }
}
