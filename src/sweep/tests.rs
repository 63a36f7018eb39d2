use super::*;
use clap::Parser;

#[derive(Parser)]
struct TestCli {
    #[command(flatten)]
    plan: PlanArgs,
}

/// The plan of `sweep plan ARGS`, words split at spaces.
fn plan_of(args: &str) -> Result<Plan> {
    let words = ["test"].into_iter().chain(args.split_whitespace()).chain(["--out", "unused"]);
    build_plan(&TestCli::try_parse_from(words).unwrap().plan, "test".into())
}

#[test]
fn table1_is_45_runs_of_5_seeds_with_the_papers_hyperparameters() {
    let plan = plan_of("table1").unwrap();
    assert_eq!(plan.runs.len(), 45);
    for (i, r) in plan.runs.iter().enumerate() {
        assert_eq!(r.index, i);
        let mut paper = default_config(r.algo, &r.env);
        paper.seeds = PAPER_SEEDS.to_vec();
        assert_eq!(r.config, paper, "{}", r.name);
        assert!(r.changes.is_empty(), "{:?}", r.changes);
        assert_eq!((r.config.eval_every, r.config.eval_episodes), (25_000, 5));
        assert_eq!(r.steps, if r.env == "Humanoid-v4" { 2_000_000 } else { 1_000_000 }, "{}", r.name);
        assert_eq!(r.cells, [format!("table1:{}/{}", r.env, r.algo)]);
    }
    // Appendix C, spot checks of the defaults the rows carry.
    let row = |algo: Algo, env: &str| plan.runs.iter().find(|r| r.algo == algo && r.env == env).unwrap().config.clone();
    assert_eq!(
        (row(Algo::Mac, "Ant-v4").omega, row(Algo::Mqc, "Ant-v4").omega, row(Algo::Mpg, "Ant-v4").omega),
        (0.13, 0.01, 0.2)
    );
    assert_eq!((row(Algo::Td3, "Hopper-v4").policy_delay, row(Algo::Tqc, "Hopper-v4").n_critics), (2, 2));
    assert_eq!((row(Algo::Ddpg, "Humanoid-v4").actor_lr, row(Algo::Ddpg, "Hopper-v4").actor_lr), (3e-4, 1e-3));
    let names: std::collections::BTreeSet<_> = plan.runs.iter().map(|r| &r.name).collect();
    assert_eq!(names.len(), 45);
}

#[test]
fn identical_runs_are_one_run_across_studies() {
    let all = plan_of("all").unwrap();
    let table1 = plan_of("table1").unwrap();
    let mac_ant = all.runs.iter().find(|r| r.algo == Algo::Mac && r.env == "Ant-v4" && r.changes.is_empty()).unwrap();
    assert_eq!(
        mac_ant.cells,
        ["table1:Ant-v4/mac", "table3:Ant-v4/mac", "omega:Ant-v4/mac/omega=0.13", "bias:Ant-v4/mac"]
    );
    let tqc2 = all.runs.iter().find(|r| r.algo == Algo::Tqc && r.env == "Hopper-v4" && r.changes.is_empty()).unwrap();
    assert!(tqc2.cells.contains(&"table4:Hopper-v4/tqc/N=2".to_string()), "{:?}", tqc2.cells);
    // table1 45 + table4's TQC N = 1, 3, 5 (15) + omega's 4 x 6 other weights x 5 tasks.
    assert_eq!(all.runs.len(), 45 + 15 + 4 * 6 * 5);
    // Table 3 and the bias study are table1's Ant-v4 column: the same names, so the same
    // directories under one --runs root.
    for study in ["table3", "bias"] {
        let p = plan_of(study).unwrap();
        assert_eq!(p.runs.len(), 9);
        for r in &p.runs {
            assert!(table1.runs.iter().any(|t| t.name == r.name && t.config == r.config), "{study}: {}", r.name);
        }
    }
    // A re-plan gives the same names; --steps does not change them (a longer plan extends).
    let longer = plan_of("table3 --steps 2e6").unwrap();
    let again = plan_of("table3").unwrap();
    assert_eq!(again, plan_of("table3").unwrap());
    for (a, b) in longer.runs.iter().zip(&again.runs) {
        assert_eq!((a.name.as_str(), a.steps), (b.name.as_str(), 2_000_000));
    }
    assert_ne!(longer.id, again.id);
}

#[test]
fn subsets_seeds_settings_and_split_seeds() {
    let p = plan_of(
        "table1 --algos mac,sac --envs Hopper-v4 --seeds 3,4 --steps 5e4 --set batch_size=128 --set critic_hidden=64,64",
    )
    .unwrap();
    assert_eq!(p.runs.iter().map(|r| r.algo).collect::<Vec<_>>(), [Algo::Sac, Algo::Mac]);
    for r in &p.runs {
        assert_eq!((r.config.seeds.as_slice(), r.config.steps, r.config.batch_size), (&[3u64, 4][..], 50_000, 128));
        assert_eq!(r.config.critic_hidden, [64, 64]);
        assert_eq!(r.changes, ["batch_size = 128", "critic_hidden = [64,64]"]);
        let prefix = format!("{}_Hopper-v4_batch_size=128_critic_hidden=64,64_s3-4_", r.algo);
        assert!(r.name.starts_with(&prefix), "{}", r.name);
    }
    // -0.0 is 0.0: the same run, under the same name, as the default.
    let zero = plan_of("table1 --algos sac --envs Hopper-v4 --set action_noise=-0.0").unwrap();
    let default = plan_of("table1 --algos sac --envs Hopper-v4").unwrap();
    assert_eq!(zero.runs[0].name, default.runs[0].name);
    assert!(zero.runs[0].changes.is_empty() && zero.runs[0].config.action_noise.is_sign_positive());
    // The bias interval follows the evaluation interval unless set.
    let p = plan_of("table3 --set eval_every=5000").unwrap();
    assert!(p.runs.iter().all(|r| r.config.bias_every == 5000));
    let p = plan_of("table3 --set eval_every=5000 --set bias_every=0").unwrap();
    assert!(p.runs.iter().all(|r| r.config.bias_every == 0));
    let split = plan_of("table1 --envs Hopper-v4 --split-seeds").unwrap();
    assert_eq!(split.runs.len(), 9 * 5);
    assert!(split.runs.iter().all(|r| r.seeds.len() == 1));
    assert_eq!(split.runs[2].cells, ["table1:Hopper-v4/ddpg/seed=2"]);
    let t4 = plan_of("table4 --envs Ant-v4").unwrap();
    let critics: Vec<_> = t4.runs.iter().map(|r| (r.algo, r.config.n_critics)).collect();
    assert_eq!(critics, [(Algo::Tqc, 1), (Algo::Tqc, 2), (Algo::Tqc, 3), (Algo::Tqc, 5), (Algo::Mqc, 2)]);
    let omega = plan_of("omega --algos mpg --envs Hopper-v4 --omegas 0,0.2").unwrap();
    assert_eq!(omega.runs.iter().map(|r| r.config.omega).collect::<Vec<_>>(), [0.0, 0.2]);
}

#[test]
fn bad_input_is_named() {
    let err = |args: &str| format!("{:#}", plan_of(args).unwrap_err());
    assert!(err("table9").contains("unknown study `table9`"));
    assert!(err("table4 --algos ddpg").contains("the table4 study has no ddpg"));
    assert!(err("table1 --envs Hopper-v9").contains("Hopper-v9"));
    assert!(err("table1 --set omgea=0.1").contains("`omgea` is not a config field"));
    assert!(err("table1 --set omega").contains("expected KEY=VALUE"));
    assert!(err("table1 --set omega=abc").contains("`abc` is not a value of `omega`"));
    assert!(err("table1 --set omega=1.5").contains("omega = 1.5"));
    assert!(err("table1 --set seeds=[1]").contains("--seeds"));
    assert!(err("table4 --set n_critics=3").contains("varies `n_critics`"));
    assert!(err("omega --omegas 1.2").contains("1.2"));
    assert!(err("table1 --omegas 0.1").contains("omega study"));
}

#[test]
fn run_names_are_stable_and_readable() {
    let mut c = default_config(Algo::Mac, "Ant-v4");
    c.seeds = PAPER_SEEDS.to_vec();
    // Pinned: a change of the hash or of the config's JSON orphans the run directories of
    // existing plans (a new config field does too: say so in its change).
    assert_eq!(run_name(&c), "mac_Ant-v4_s0-4_e056006e7437");
    // FNV-1a's published 64-bit test vectors.
    assert_eq!(
        (fnv1a(b""), fnv1a(b"a"), fnv1a(b"foobar")),
        (0xcbf29ce484222325, 0xaf63dc4c8601ec8c, 0x85944171f73967e8)
    );
    c.seeds = vec![0, 2, 5];
    assert!(run_name(&c).contains("_s0.2.5_"));
    c.steps = 7;
    let a = run_name(&c);
    c.omega = 0.3;
    assert_ne!(run_name(&c), a);
    assert!(run_name(&c).starts_with("mac_Ant-v4_omega=0.3_s0.2.5_"));
}

/// A plan read back holds what it says: each edit a hand (or a damaged file) could make to a
/// row is refused, naming the row and what is wrong.
#[test]
fn an_edited_plan_is_refused_naming_the_row() {
    let plan = plan_of("table1 --algos td3,sac --envs Hopper-v4").unwrap();
    let path = Path::new("plan.json");
    check::rows_hold_what_they_say(&plan, path).unwrap();
    let refused = |edit: &dyn Fn(&mut Plan), needle: &str| {
        let mut p = plan.clone();
        edit(&mut p);
        let err = format!("{:#}", check::rows_hold_what_they_say(&p, path).unwrap_err());
        assert!(err.contains(needle), "{needle}: {err}");
    };
    refused(&|p| p.runs[0].config.algo = Algo::Sac, "row 0 says algo td3 but its config trains algo sac");
    refused(&|p| p.runs[1].config.steps = 1500, "row 1 says steps 1000000 but its config trains steps 1500");
    for name in ["../../escape", "/abs/run", "", "..", "a\nb"] {
        refused(&|p| p.runs[0].name = name.into(), "which is no plain directory name");
    }
    refused(&|p| p.runs[1].name = p.runs[0].name.clone(), "rows share the run name");
    // A plain name of another run, and a config changed where the row shows nothing: both
    // name a directory that is not the config's.
    refused(
        &|p| p.runs[0].name = "sac_Hopper-v4_s0-4_000000000000".into(),
        "but its config's run name is \"td3_Hopper-v4",
    );
    refused(&|p| p.runs[0].config.tau = 0.01, "has the run name \"td3_Hopper-v4_s0-4_");
    refused(
        &|p| p.runs[0].changes = vec!["tau = 0.01".into()],
        "lists the changes [\"tau = 0.01\"], but its config makes []",
    );
    // Steps edited in the row and its config alike: the id no longer is the rows'.
    refused(
        &|p| {
            p.runs[1].steps = 500;
            p.runs[1].config.steps = 500;
        },
        "is not the id of its rows",
    );
}
