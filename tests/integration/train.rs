//! The training loop end to end: every algorithm on Hopper-v4 (finite losses, checkpoint,
//! resume, export), bitwise determinism, resume equals uninterrupted, and seed k of a
//! multi-seed run against the single-seed run of seed k. Small networks keep it fast; the
//! algorithms' math is checked in `agents_math.rs`, their learning in `learning.rs`.

use crate::small;
use moderate::config::{Algo, TrainConfig};
use moderate::policy::Policy;
use moderate::train::{act, Trainer};
use moderate::trained_actor::load_actor;
use std::path::Path;

fn small(algo: Algo, env: &str, steps: u64) -> TrainConfig {
    let mut c = small::config(algo, env, steps);
    c.learning_starts = 300;
    c.buffer_size = 5000;
    c
}

/// The metrics files without the wall-clock columns (the only ones allowed to differ).
fn deterministic_metrics(dir: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(dir.join("metrics.csv")).unwrap();
    text.lines()
        .map(|l| {
            let cells: Vec<&str> = l.split(',').collect();
            cells[..cells.len() - 2].join(",")
        })
        .collect()
}

fn state_bytes(t: &Trainer) -> Vec<(String, Vec<u8>)> {
    t.state().unwrap().iter().map(|(n, b)| (n.to_string(), b.to_host_bytes().unwrap())).collect()
}

/// `algo` trains on Hopper, and its checkpoint and export round trip. One test per algorithm
/// (below), so that the nine compiles and runs spread over the test threads.
fn trains_on_hopper_and_its_checkpoint_and_export_round_trip(algo: Algo) {
    {
        let dir = tempfile::tempdir().unwrap();
        let mut c = small(algo, "Hopper-v4", 2000);
        c.learning_starts = 1000;
        let mut t = Trainer::new(c, dir.path()).unwrap();
        t.progress_bar = false;
        let summary = t.run().unwrap_or_else(|e| panic!("{algo}: {e:#}"));
        assert_eq!(summary.steps, 2000);
        assert_eq!(summary.updates, 1000, "{algo}: one update per step after learning_starts");
        assert_eq!(summary.compiles, 0, "{algo}: nothing compiles inside the loop");
        // Every logged loss is finite, and the algorithm-specific ones are present.
        let text = std::fs::read_to_string(dir.path().join("metrics.csv")).unwrap();
        let header: Vec<&str> = text.lines().next().unwrap().split(',').collect();
        let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
        let rows: Vec<Vec<&str>> = text
            .lines()
            .skip(1)
            .map(|l| l.split(',').collect())
            .filter(|r: &Vec<&str>| !r[col("losses/critic_loss")].is_empty())
            .collect();
        assert!(!rows.is_empty(), "{algo}: no training rows");
        let mut names = vec!["losses/critic_loss", "losses/actor_loss", "train/mean_target_q"];
        if algo.is_moderate() {
            names.extend(["losses/protester_loss", "train/mean_protester_v"]);
        }
        if algo.uses_entropy() {
            names.extend(["losses/alpha_loss", "train/alpha", "train/entropy"]);
        }
        for r in &rows {
            for n in &names {
                let v: f64 = r[col(n)].parse().unwrap_or_else(|_| panic!("{algo}: {n} missing in a row"));
                assert!(v.is_finite(), "{algo}: {n} = {v}");
            }
        }
        // Resume loads the same state bitwise.
        let before = state_bytes(&t);
        drop(t);
        let t2 = Trainer::resume(dir.path(), None).unwrap();
        assert_eq!(state_bytes(&t2), before, "{algo}: resumed state differs");
        // The exported actor run on the host (`Policy`, ndarray) equals the compiled deterministic
        // actor, in the env's bounds.
        let ck = dir.path().join("checkpoints/latest.safetensors");
        let actor = load_actor(&ck, None).unwrap();
        let out = dir.path().join("actor.safetensors");
        moderate::export::export(&actor, &out).unwrap();
        let reloaded = moderate::checkpoint::Checkpoint::load_any(&out).unwrap();
        assert_eq!(reloaded.tensors.len(), graphs::pytree::leaves(&actor.actor).len());
        let obs: Vec<Vec<f64>> = vec![(0..11).map(|i| (i as f64 * 0.3).sin()).collect()];
        let compiled =
            act(t2.client(), &t2.programs().act_det, &t2.state().unwrap().actor.params, &obs, &[0, 0]).unwrap();
        let space = envs::make("Hopper-v4", &Default::default()).unwrap().action_space().clone();
        let policy = Policy::load(&out).unwrap_or_else(|e| panic!("{algo}: {e:#}"));
        let host = policy.act(&obs[0]);
        assert_eq!(host.len(), 3, "{algo}");
        for (a, b) in moderate::episodes::unscale(&compiled[0], &space).iter().zip(&host) {
            assert!((a - b).abs() < 1e-5, "{algo}: compiled {a} vs Policy {b}");
        }
    }
}

macro_rules! trains_on_hopper {
    ($($name:ident: $algo:expr),* $(,)?) => {$(
        #[test]
        fn $name() {
            trains_on_hopper_and_its_checkpoint_and_export_round_trip($algo);
        }
    )*};
}

// Every algorithm (`Algo::ALL`, checked by the last test).
trains_on_hopper! {
    ddpg_trains_on_hopper_and_its_checkpoint_and_export_round_trip: Algo::Ddpg,
    ddpg_minq_trains_on_hopper_and_its_checkpoint_and_export_round_trip: Algo::DdpgMinQ,
    mpg_trains_on_hopper_and_its_checkpoint_and_export_round_trip: Algo::Mpg,
    td3_trains_on_hopper_and_its_checkpoint_and_export_round_trip: Algo::Td3,
    mpg_sd_trains_on_hopper_and_its_checkpoint_and_export_round_trip: Algo::MpgSd,
    sac_trains_on_hopper_and_its_checkpoint_and_export_round_trip: Algo::Sac,
    mac_trains_on_hopper_and_its_checkpoint_and_export_round_trip: Algo::Mac,
    tqc_trains_on_hopper_and_its_checkpoint_and_export_round_trip: Algo::Tqc,
    mqc_trains_on_hopper_and_its_checkpoint_and_export_round_trip: Algo::Mqc,
}

#[test]
fn the_hopper_tests_cover_every_algorithm() {
    let covered =
        [Algo::Ddpg, Algo::DdpgMinQ, Algo::Mpg, Algo::Td3, Algo::MpgSd, Algo::Sac, Algo::Mac, Algo::Tqc, Algo::Mqc];
    assert_eq!(covered.len(), Algo::ALL.len());
    assert!(Algo::ALL.iter().all(|a| covered.contains(a)));
}

#[test]
fn same_seed_twice_gives_identical_runs_and_resume_equals_uninterrupted() {
    for algo in [Algo::Td3, Algo::Mac] {
        let cfg = small(algo, "Hopper-v4", 900);
        let a = tempfile::tempdir().unwrap();
        let b = tempfile::tempdir().unwrap();
        let c = tempfile::tempdir().unwrap();
        let mut ta = Trainer::new(cfg.clone(), a.path()).unwrap();
        ta.run().unwrap();
        let mut tb = Trainer::new(cfg.clone(), b.path()).unwrap();
        tb.run().unwrap();
        assert_eq!(state_bytes(&ta), state_bytes(&tb), "{algo}: same seed, different parameters");
        assert_eq!(
            deterministic_metrics(a.path()),
            deterministic_metrics(b.path()),
            "{algo}: same seed, different metrics"
        );

        // Interrupted mid-episode at step 555, resumed in a fresh process state.
        let mut tc = Trainer::new(cfg.clone(), c.path()).unwrap();
        let s = tc.run_until(555).unwrap();
        assert!(s.interrupted);
        drop(tc);
        let mut tc = Trainer::resume(c.path(), None).unwrap();
        assert_eq!(tc.step(), 555);
        tc.run().unwrap();
        assert_eq!(state_bytes(&tc), state_bytes(&ta), "{algo}: resumed run's parameters differ");
        assert_eq!(
            deterministic_metrics(c.path()),
            deterministic_metrics(a.path()),
            "{algo}: resumed run's metrics differ"
        );
        assert_eq!(
            std::fs::read_to_string(c.path().join("evaluations.csv")).unwrap(),
            std::fs::read_to_string(a.path().join("evaluations.csv")).unwrap()
        );
    }
}

#[test]
fn seed_k_of_a_multi_seed_run_follows_the_single_seed_run() {
    for algo in [Algo::Sac, Algo::MpgSd] {
        let mut multi = small(algo, "Hopper-v4", 400);
        multi.seeds = vec![3, 7];
        let mut single = multi.clone();
        single.seeds = vec![7];
        let (dm, ds) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
        let mut tm = Trainer::new(multi, dm.path()).unwrap();
        tm.run().unwrap();
        let mut ts = Trainer::new(single, ds.path()).unwrap();
        ts.run().unwrap();
        // Episode rows (returns, lengths) of seed 7 are identical: same env stream, same actions
        // up to float reassociation in the batched matmuls.
        let rows = |dir: &Path| -> Vec<String> {
            std::fs::read_to_string(dir.join("metrics.csv"))
                .unwrap()
                .lines()
                .filter(|l| l.split(',').nth(1) == Some("7") && l.split(',').nth(3).is_some_and(|c| !c.is_empty()))
                .map(|l| l.split(',').take(4).collect::<Vec<_>>().join(","))
                .collect()
        };
        let (rm, rs) = (rows(dm.path()), rows(ds.path()));
        assert!(!rs.is_empty());
        let close = |a: &str, b: &str| {
            let (x, y): (Vec<&str>, Vec<&str>) = (a.split(',').collect(), b.split(',').collect());
            x[0] == y[0]
                && x[3] == y[3]
                && (x[2].parse::<f64>().unwrap() - y[2].parse::<f64>().unwrap()).abs()
                    < 1e-3 * y[2].parse::<f64>().unwrap().abs().max(1.0)
        };
        assert_eq!(rm.len(), rs.len(), "{algo}: episode count of seed 7");
        for (a, b) in rm.iter().zip(&rs) {
            assert!(close(a, b), "{algo}: {a} vs {b}");
        }
        // Parameters of seed 7 (row 1 of the multi-seed state) after 100 updates.
        let (sm, ss) = (tm.state().unwrap(), ts.state().unwrap());
        for ((name, bm), (single, bs)) in sm.iter().zip(ss.iter()) {
            assert_eq!(name, single, "{algo}: the two states' leaves");
            if bm.aval().dtype != graphs::DType::F32 || bm.aval().rank() == 0 {
                continue;
            }
            let vm = bm.to_host::<f32>().unwrap();
            let vs = bs.to_host::<f32>().unwrap();
            let per = vs.len();
            for (i, (x, y)) in vm[per..2 * per].iter().zip(&vs).enumerate() {
                assert!(
                    (x - y).abs() <= 1e-4 * y.abs().max(1e-2),
                    "{algo}: {name}[{i}]: multi-seed {x} vs single-seed {y}"
                );
            }
        }
    }
}

/// Every f32 parameter of `a` within `rel` of `b`'s (relative, with a floor of 1e-2).
fn assert_states_close(a: &Trainer, b: &Trainer, rel: f32, what: &str) {
    let (sa, sb) = (a.state().unwrap(), b.state().unwrap());
    let mut compared = 0;
    for ((name, ba), (other, bb)) in sa.iter().zip(sb.iter()) {
        assert_eq!(name, other, "{what}: the two states' leaves");
        assert_eq!(ba.aval(), bb.aval(), "{what}: {name}");
        if ba.aval().dtype != graphs::DType::F32 {
            continue;
        }
        for (i, (x, y)) in ba.to_host::<f32>().unwrap().iter().zip(bb.to_host::<f32>().unwrap()).enumerate() {
            assert!((x - y).abs() <= rel * y.abs().max(1e-2), "{what}: {name}[{i}]: {x} vs {y}");
            compared += 1;
        }
    }
    assert!(compared > 10_000, "{what}: only {compared} values compared");
}

// Three seeds in two groups (one and two seeds): uneven rows, the critic-only variant (TD3)
// and the protester and temperature (MAC), each a test of its own.
#[test]
fn td3_seed_groups_follow_the_batched_run_and_resume_bitwise() {
    seed_groups_follow_the_batched_run_and_resume_bitwise(Algo::Td3);
}

#[test]
fn mac_seed_groups_follow_the_batched_run_and_resume_bitwise() {
    seed_groups_follow_the_batched_run_and_resume_bitwise(Algo::Mac);
}

fn seed_groups_follow_the_batched_run_and_resume_bitwise(algo: Algo) {
    {
        let mut grouped = small(algo, "Hopper-v4", 900);
        grouped.seeds = vec![0, 1, 2];
        grouped.seed_groups = 2;
        // Bias evaluations (and the final evaluation) read the state assembled from the groups.
        grouped.bias_every = 450;
        let mut batched = grouped.clone();
        batched.seed_groups = 1;
        let (dg, db, dr) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
        // After 100 updates, as the multi-seed test above: float reassociation grows with them.
        let mut tg = Trainer::new(grouped.clone(), dg.path()).unwrap();
        assert_eq!(tg.seed_groups(), 2);
        tg.run_until(400).unwrap();
        let mut tb = Trainer::new(batched, db.path()).unwrap();
        assert_eq!(tb.seed_groups(), 1);
        tb.run_until(400).unwrap();
        assert_states_close(&tg, &tb, 1e-4, &format!("{algo}: grouped vs batched after 100 updates"));
        tg.run().unwrap();

        // A grouped run interrupted mid-episode and resumed continues bitwise.
        let mut tr = Trainer::new(grouped, dr.path()).unwrap();
        assert!(tr.run_until(555).unwrap().interrupted);
        drop(tr);
        let mut tr = Trainer::resume(dr.path(), None).unwrap();
        tr.run().unwrap();
        assert_eq!(state_bytes(&tr), state_bytes(&tg), "{algo}: resumed grouped run's parameters differ");
        assert_eq!(
            deterministic_metrics(dr.path()),
            deterministic_metrics(dg.path()),
            "{algo}: resumed grouped run's metrics differ"
        );
        for file in ["bias.csv", "evaluations.csv"] {
            let read = |dir: &Path| std::fs::read_to_string(dir.join(file)).unwrap();
            assert_eq!(read(dr.path()), read(dg.path()), "{algo}: resumed grouped run's {file} differs");
            assert!(read(dg.path()).lines().count() > 1, "{algo}: {file} has no rows");
        }
    }
}
