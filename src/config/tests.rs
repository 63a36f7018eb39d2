use super::*;
use clap::Parser;

#[derive(Parser)]
struct TestCli {
    #[arg(long)]
    config: Option<std::path::PathBuf>,
    #[command(flatten)]
    overrides: ConfigOverrides,
}

/// A change to a config.
type Edit = fn(&mut TrainConfig);

/// The flags of `args`, words split at spaces.
fn parse_flags(args: &str) -> ConfigOverrides {
    TestCli::try_parse_from(["test"].into_iter().chain(args.split_whitespace())).unwrap().overrides
}

#[test]
fn validate_names_field_and_value() {
    let base = default_config(Algo::Mpg, "Hopper-v4");
    let cases: [(Edit, &str); 17] = [
        (|c| c.omega = 1.5, "omega = 1.5"),
        (|c| c.omega = -0.1, "omega = -0.1"),
        (|c| c.expectile = 1.0, "expectile = 1"),
        (|c| c.expectile = 0.0, "expectile = 0"),
        (|c| c.gamma = 1.0, "gamma = 1"),
        (|c| c.tau = 0.0, "tau = 0"),
        (|c| c.batch_size = 0, "batch_size = 0"),
        (|c| (c.buffer_size, c.learning_starts) = (100, 1000), "buffer_size = 100"),
        (|c| c.learning_starts = 10, "learning_starts = 10"),
        (|c| c.actor_hidden = vec![64, 0], "actor_hidden = [64, 0]"),
        (|c| c.critic_hidden = vec![], "critic_hidden = []"),
        (|c| c.n_quantiles = 0, "n_quantiles = 0"),
        (|c| c.top_quantiles_to_drop_per_net = 25, "top_quantiles_to_drop_per_net = 25"),
        (|c| c.policy_delay = 0, "policy_delay = 0"),
        (|c| c.actor_lr = f64::NAN, "actor_lr = NaN"),
        (|c| c.seeds = vec![1, 1], "seed 1 twice"),
        (|c| c.initial_alpha = 0.0, "initial_alpha = 0"),
    ];
    for (edit, needle) in cases {
        let mut c = base.clone();
        edit(&mut c);
        crate::assert_contains(c.validate().unwrap_err(), &[needle]);
    }
}

#[test]
fn every_declared_range_rejects_a_value_just_outside_it() {
    for algo in Algo::ALL {
        let cases = default_config(algo, "Hopper-v4").each_field_just_outside();
        assert!(!cases.is_empty());
        for (name, c, own) in cases {
            // The field's own rule must be what refuses it, not a relation to another field.
            assert_eq!(c.validate().expect_err(name).to_string(), own, "{name}");
        }
    }
}

#[test]
fn toml_and_json_round_trip() {
    for a in Algo::ALL {
        let mut c = default_config(a, "Hopper-v4");
        c.target_entropy = if a == Algo::Sac { Some(-2.5) } else { None };
        c.actor_lr = 0.1 + 0.2; // not exactly representable in short decimal
        let toml = c.to_toml_string().unwrap();
        assert_eq!(TrainConfig::from_toml_str(&toml).unwrap(), c, "{toml}");
        assert_eq!(TrainConfig::from_json(&c.to_json()).unwrap(), c);
    }
    // An unknown key is named.
    let toml = default_config(Algo::Sac, "Hopper-v4").to_toml_string().unwrap() + "omgea = 0.3\n";
    crate::assert_contains(TrainConfig::from_toml_str(&toml).unwrap_err(), &["omgea"]);
}

#[test]
fn load_order_defaults_file_flags() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("mac_hopper.toml");
    std::fs::write(
        &path,
        "algo = \"mac\"\nenv = \"Hopper-v4\"\nomega = 0.3\nbatch_size = 128\n\
         target_entropy = \"auto\"\nactor_hidden = [64, 64]\n",
    )
    .unwrap();
    let c = resolve(Some(&path), &parse_flags("--omega 0.4 --learning-starts 1e4 --seeds 0,1,2")).unwrap();
    assert_eq!(c.algo, Algo::Mac);
    assert_eq!(c.omega, 0.4); // flag beats file
    assert_eq!(c.batch_size, 128); // file beats default
    assert_eq!(c.actor_hidden, vec![64, 64]);
    assert_eq!(c.critic_hidden, vec![256, 256]); // default
    assert_eq!(c.learning_starts, 10_000);
    assert_eq!(c.seeds, vec![0, 1, 2]);

    // A flag's algo wins over the file's, and re-derives the defaults.
    let c = resolve(Some(&path), &parse_flags("--algo mqc --env Ant-v4")).unwrap();
    assert_eq!(
        (c.algo, c.env.as_str(), c.omega, c.critic_hidden.as_slice()),
        (Algo::Mqc, "Ant-v4", 0.3, &[256, 256][..])
    );
    // The file's omega on an algorithm that does not read it is refused.
    let err = resolve(Some(&path), &parse_flags("--algo tqc")).unwrap_err().to_string();
    assert!(err.contains("omega = 0.3 has no effect on tqc"), "{err}");

    std::fs::write(&path, "algo = \"mac\"\nenv = \"Hopper-v4\"\nbatch_sise = 1\n").unwrap();
    let err = format!("{:#}", resolve(Some(&path), &ConfigOverrides::default()).unwrap_err());
    assert!(err.contains("batch_sise") && err.contains("mac_hopper.toml"), "{err}");

    std::fs::write(&path, "algo = \"moderate\"\n").unwrap();
    let err = format!("{:#}", resolve(Some(&path), &ConfigOverrides::default()).unwrap_err());
    assert!(err.contains("moderate") && err.contains("mpg-sd"), "{err}");

    // A config.toml written by a run is itself a valid --config file.
    let full = default_config(Algo::Td3, "Hopper-v4");
    std::fs::write(&path, full.to_toml_string().unwrap()).unwrap();
    assert_eq!(resolve(Some(&path), &ConfigOverrides::default()).unwrap(), full);
}

#[test]
fn flags_parse() {
    let f = parse_flags(
        "--algo ddpg-minq --env Humanoid-v4 --seed 7 --target-entropy -3 --steps 2e6 --critic-hidden 64,32 \
         --top-quantiles-to-drop-per-net 5",
    );
    assert_eq!(f.algo, Some(Algo::DdpgMinQ));
    assert_eq!(f.seeds, Some(vec![7]));
    assert_eq!(f.target_entropy, Some(TargetEntropy(Some(-3.0))));
    assert_eq!(f.steps, Some(2_000_000));
    assert_eq!(f.critic_hidden, Some(vec![64, 32]));
    assert_eq!(f.top_quantiles_to_drop_per_net, Some(5));
    // DDPG(min-Q) reads neither the temperature's nor the atoms' fields.
    crate::assert_contains(resolve(None, &f).unwrap_err(), &["target_entropy = -3.0 has no effect on ddpg-minq"]);
    let c = resolve(None, &ConfigOverrides { target_entropy: None, top_quantiles_to_drop_per_net: None, ..f.clone() })
        .unwrap();
    assert_eq!((c.actor_lr, c.critic_hidden.as_slice()), (3e-4, &[64, 32][..]));
    let f = parse_flags("--algo sac --env Humanoid-v4 --target-entropy -3");
    assert_eq!(resolve(None, &f).unwrap().target_entropy, Some(-3.0));

    crate::assert_contains(TestCli::try_parse_from(["test", "--algo", "sac3"]).err().unwrap(), &["ddpg-minq"]);
    let err = resolve(None, &parse_flags("--algo mac --env Hopper-v4 --omega 2")).unwrap_err().to_string();
    assert!(err.contains("omega = 2"), "{err}");
    crate::assert_contains(resolve(None, &ConfigOverrides::default()).unwrap_err(), &["--algo"]);
}

#[test]
fn bias_every_follows_eval_every_unless_given() {
    let with = |extra: &str| resolve(None, &parse_flags(&format!("--algo sac --env Hopper-v4 {extra}"))).unwrap();
    assert_eq!(with("").bias_every, 25_000);
    assert_eq!(with("--eval-every 5000").bias_every, 5000);
    assert_eq!(with("--eval-every 5000 --bias-every 0").bias_every, 0);
    assert_eq!(with("--bias-every 1e5").eval_every, 25_000);
}

#[test]
fn every_field_has_a_flag() {
    use clap::CommandFactory;
    let cmd = TestCli::command();
    for name in FIELD_NAMES {
        let long = name.replace('_', "-");
        let arg =
            cmd.get_arguments().find(|a| a.get_long() == Some(&long)).unwrap_or_else(|| panic!("no flag --{long}"));
        assert!(arg.get_help().is_some(), "--{long} has no help");
    }
}

/// The enum fields whose default is left out of config.toml and the JSON, so that older configs
/// read and existing runs keep their names: (field, its other value, that value's TOML/JSON form,
/// the flag setting it, a value the flag refuses).
#[test]
fn enum_fields_are_left_out_at_their_default_so_older_configs_read_and_runs_keep_their_names() {
    let c = default_config(Algo::Sac, "Hopper-v4");
    assert_eq!((c.matmul_precision, c.dot_backend), (MatmulPrecision::F32, DotBackend::Xla));
    let cases: [(&str, Edit, &str, &str, &str); 2] = [
        (
            "matmul_precision",
            |c| c.matmul_precision = MatmulPrecision::Bf16,
            "\"bf16\"",
            "--matmul-precision bf16",
            "f16",
        ),
        ("dot_backend", |c| c.dot_backend = DotBackend::Onednn, "\"onednn\"", "--dot-backend onednn", "mkl"),
    ];
    let (toml, json) = (c.to_toml_string().unwrap(), c.to_json());
    // A config.toml written before the fields existed is exactly such a file.
    assert_eq!(TrainConfig::from_toml_str(&toml).unwrap(), c);
    for (field, set, value, flag, bad) in cases {
        assert!(!toml.contains(field) && !json.contains(field), "{json}");
        let mut b = c.clone();
        set(&mut b);
        assert!(b.to_toml_string().unwrap().contains(&format!("{field} = {value}")));
        assert!(b.to_json().contains(&format!("\"{field}\":{value}")));
        assert_eq!(TrainConfig::from_toml_str(&b.to_toml_string().unwrap()).unwrap(), b);
        let mut flagged = c.clone();
        parse_flags(flag).apply(&mut flagged);
        assert_eq!(flagged, b);
        let long = format!("--{}", field.replace('_', "-"));
        let err = TestCli::try_parse_from(["test", &long, bad]).err().unwrap().to_string();
        assert!(err.contains(&value[1..value.len() - 1]), "{err}");
    }
}

#[test]
fn a_config_of_an_older_layout_reads_with_the_values_its_runs_had() {
    // config.toml and the checkpoints' JSON before the bias fields (070ab52), and before
    // env_options (432d09d): those runs had no bias evaluations and Gymnasium's defaults.
    let c = default_config(Algo::Td3, "Hopper-v4");
    let added = ["env_options", "bias_every", "bias_pairs_per_episode", "bias_min_pairs"];
    let toml = c.to_toml_string().unwrap();
    let old: String = toml
        .lines()
        .filter(|l| !added.iter().any(|k| l.starts_with(&format!("{k} ="))))
        .map(|l| format!("{l}\n"))
        .collect();
    let mut json: serde_json::Map<String, serde_json::Value> = serde_json::from_str(&c.to_json()).unwrap();
    json.retain(|k, _| !added.contains(&k.as_str()));
    let want = TrainConfig { bias_every: 0, ..c.clone() };
    assert_eq!(TrainConfig::from_toml_str(&old).unwrap(), want, "{old}");
    assert_eq!(TrainConfig::from_json(&serde_json::to_string(&json).unwrap()).unwrap(), want);
    // A field that was never optional is still required.
    let err = TrainConfig::from_toml_str(&old.replace("gamma = 0.99\n", "")).unwrap_err().to_string();
    assert!(err.contains("missing field `gamma`"), "{err}");
}

#[test]
fn seed_groups_are_left_out_at_one_and_never_more_than_the_seeds() {
    let mut c = default_config(Algo::Sac, "Hopper-v4");
    assert_eq!(c.seed_groups, 1);
    assert!(!c.to_json().contains("seed_groups"));
    // A config.toml written before the field existed is exactly such a file.
    assert_eq!(TrainConfig::from_toml_str(&c.to_toml_string().unwrap()).unwrap(), c);
    c.seed_groups = 0;
    assert_eq!(c.seed_group_count(), 1, "one seed is one group");
    assert!(c.to_toml_string().unwrap().contains("seed_groups = 0"));
    c.seeds = vec![0, 1, 2];
    assert_eq!(c.seed_group_count(), std::thread::available_parallelism().map_or(1, |n| n.get()).min(3));
    c.seed_groups = 3;
    assert_eq!(c.seed_group_count(), 3);
    assert!(c.to_toml_string().unwrap().contains("seed_groups = 3"));
    c.validate_alone().unwrap();
    c.seed_groups = 4;
    crate::assert_contains(c.validate_alone().unwrap_err(), &["seed_groups = 4", "3 seed(s)"]);
    assert_eq!(parse_flags("--seed-groups 2").seed_groups, Some(2));
}
