use super::*;

fn names(text: &str) -> Vec<String> {
    parse_flags(text).into_iter().map(|f| f.name).collect()
}

#[test]
fn flags_split_as_xla_splits_them() {
    let flags =
        parse_flags(" --xla_a=1\t-xla_b --xla_dump_to='dumps/a b' --xla_c=\"x \\\"y\" --xla_a=2 -- --=x ---xla_d");
    let got: Vec<(&str, usize, Option<&str>)> =
        flags.iter().map(|f| (f.name.as_str(), f.dashes, f.value.as_deref())).collect();
    assert_eq!(
        got,
        [
            ("xla_a", 2, Some("1")),
            ("xla_b", 1, None),
            ("xla_dump_to", 2, Some("dumps/a b")),
            ("xla_c", 2, Some("x \"y")),
            ("xla_a", 2, Some("2")),
            ("", 2, None),
            ("", 2, Some("x")),
            ("xla_d", 3, None)
        ]
    );
    assert_eq!(flags[2].token, "--xla_dump_to='dumps/a b'");
    // XLA stops at the first token that is not a flag.
    assert_eq!(names("--xla_a=1 value --xla_b"), ["xla_a"]);
    assert_eq!(names("--xla_a:1"), ["xla_a:1"]);
    assert!(names("").is_empty());
}

/// What XLA would abort on for its dashes: refused by the token, before the plugin's file is
/// read (the "plugin" here is no plugin, so only that check can answer).
#[test]
fn a_flag_without_exactly_two_dashes_or_without_a_name_is_refused_by_its_token() {
    let file = std::env::temp_dir().join(format!("graphs-xla-flags-dashes-{}", std::process::id()));
    std::fs::write(&file, b"not a plugin").unwrap();
    for (flags, token) in [
        ("-xla_cpu_enable_fast_math=false", "-xla_cpu_enable_fast_math=false"),
        ("--xla_a=1 --", "--"),
        ("--=x", "--=x"),
        ("---xla_cpu_enable_fast_math", "---xla_cpu_enable_fast_math"),
    ] {
        let err = check_value(&file, flags).unwrap_err().to_string();
        assert!(
            err.contains(&format!("holds `{token}`, which is no flag of XLA's")) && err.contains("two dashes"),
            "{flags}: {err}"
        );
    }
    std::fs::remove_file(&file).unwrap();
}

#[test]
fn values_are_checked_as_xla_parses_them() {
    let fusion = Kind::Enum {
        names: vec![
            "LIBRARY_FUSION_TYPE_INVALID".into(),
            "LIBRARY_FUSION_TYPE_DOT".into(),
            "LIBRARY_FUSION_TYPE_ELTWISE".into(),
        ],
        repeated: true,
    };
    let mode = Kind::Enum {
        names: vec!["XNN_GRAPH_FUSION_MODE_DISABLED".into(), "XNN_GRAPH_FUSION_MODE_GREEDY".into()],
        repeated: false,
    };
    let good: &[(&Kind, Option<&str>)] = &[
        (&Kind::Bool, None),
        (&Kind::Bool, Some("TRUE")),
        (&Kind::Bool, Some("0")),
        (&Kind::Int(32), Some("-12")),
        (&Kind::Int(32), Some(" 7")),
        (&Kind::Int(64), Some("9000000000")),
        (&Kind::Float, Some("1e-3")),
        (&Kind::Float, Some("inf")),
        (&Kind::Text, Some("")),
        (&fusion, Some("dot,LIBRARY_FUSION_TYPE_ELTWISE")),
        (&fusion, Some("+dot,-eltwise")),
        (&fusion, Some("")),
        (&mode, Some("XNN_GRAPH_FUSION_MODE_GREEDY")),
        (&mode, Some("greedy")),
    ];
    for (kind, v) in good {
        assert_eq!(kind.check(*v), Ok(()), "{kind:?} {v:?}");
    }
    let bad: &[(&Kind, Option<&str>)] = &[
        (&Kind::Bool, Some("notabool")),
        (&Kind::Bool, Some("yes")),
        (&Kind::Bool, Some("")),
        (&Kind::Int(32), Some("12abc")),
        (&Kind::Int(32), Some("9000000000")),
        (&Kind::Int(64), Some("1.5")),
        (&Kind::Int(32), None),
        (&Kind::Float, Some("fast")),
        (&Kind::Text, None),
        (&fusion, Some("dot,matmul")),
        (&fusion, Some("+dot,eltwise")),
        (&mode, Some("fastest")),
    ];
    for (kind, v) in bad {
        assert!(kind.check(*v).is_err(), "{kind:?} {v:?} passed");
    }
    assert_eq!(common_prefix(&["A_B_C".into(), "A_B_D".into(), "A_BX".into()]), "A_");
}

/// A file holding descriptors as protoc serialises them, among other bytes.
fn fake_plugin(dir: &Path) -> PathBuf {
    let field = |name: &str, number: u8, label: u8, ty: u8, type_name: Option<&str>| {
        let mut f = length_delimited(1, name.as_bytes());
        f.extend([3 << 3, number, 4 << 3, label, 5 << 3, ty]);
        if let Some(t) = type_name {
            f.extend(length_delimited(6, t.as_bytes()));
        }
        f.extend([9 << 3, 0]);
        f
    };
    let mut bytes = b"\0xla_fast\0 xla_count xla_types xla_name \x0axla_fast".to_vec();
    bytes.extend(field("xla_fast", 1, 1, 8, None));
    bytes.extend(vec![b'q'; 3 << 20]); // descriptors across read chunks
    bytes.extend(field("xla_count", 2, 1, 5, None));
    bytes.extend(field("xla_types", 3, 3, 14, Some(".xla.DebugOptions.Kinds")));
    bytes.extend(field("xla_name", 4, 1, 9, None));
    let mut e = length_delimited(1, b"Kinds");
    for v in ["KINDS_A", "KINDS_B"] {
        let mut value = length_delimited(1, v.as_bytes());
        value.extend([2 << 3, 0]);
        e.extend(length_delimited(2, &value));
    }
    bytes.extend(e);
    let file = dir.join("plugin.so");
    std::fs::write(&file, &bytes).unwrap();
    file
}

#[test]
fn field_kinds_come_from_the_descriptors_in_the_binary() {
    let dir = std::env::temp_dir().join(format!("graphs-xla-kinds-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let plugin = fake_plugin(&dir);
    let kinds = field_kinds(&plugin, &["xla_fast", "xla_count", "xla_types", "xla_name", "xla_absent"]).unwrap();
    assert_eq!(kinds["xla_fast"], Kind::Bool);
    assert_eq!(kinds["xla_count"], Kind::Int(32));
    assert_eq!(kinds["xla_types"], Kind::Enum { names: vec!["KINDS_A".into(), "KINDS_B".into()], repeated: true });
    assert_eq!(kinds["xla_name"], Kind::Text);
    assert!(!kinds.contains_key("xla_absent"));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn the_real_plugin_describes_the_flags_this_project_uses() {
    // The CPU plugins `scripts/setup` unpacks.
    let plugins = [
        "lammps-jax-pjrt-cpu/lammps_jax_pjrt_cpu/pjrt_c_api_cpu_plugin.so",
        "xla-cpu-pjrt/xla_plugins/xla_cpu_pjrt/xla_cpu_pjrt.so",
    ];
    let Some(plugin) = plugins.iter().map(|p| crate::deps::deps_dir().join(p)).find(|p| p.is_file()) else {
        eprintln!("no plugin under {}: skipped", crate::deps::deps_dir().display());
        return;
    };
    let kinds = field_kinds(
        &plugin,
        &[
            "xla_cpu_enable_fast_math",
            "xla_cpu_multi_thread_eigen",
            "xla_force_host_platform_device_count",
            "xla_cpu_experimental_onednn_fusion_type",
            "xla_cpu_max_isa",
        ],
    )
    .unwrap();
    assert_eq!(kinds["xla_cpu_enable_fast_math"], Kind::Bool);
    assert_eq!(kinds["xla_cpu_multi_thread_eigen"], Kind::Bool);
    assert_eq!(kinds["xla_force_host_platform_device_count"], Kind::Int(32));
    assert_eq!(kinds["xla_cpu_max_isa"], Kind::Text);
    let Kind::Enum { names, repeated: true } = &kinds["xla_cpu_experimental_onednn_fusion_type"] else {
        panic!("{kinds:?}")
    };
    assert!(names.iter().any(|n| n == "LIBRARY_FUSION_TYPE_DOT"), "{names:?}");
    assert!(kinds["xla_cpu_experimental_onednn_fusion_type"]
        .check(Some("LIBRARY_FUSION_TYPE_DOT,LIBRARY_FUSION_TYPE_ELTWISE"))
        .is_ok());
}

#[test]
fn words_are_whole_and_may_follow_a_length_byte() {
    let dir = std::env::temp_dir().join(format!("graphs-xla-flags-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("plugin.so");
    let mut bytes = b"\0xla_known\0 xla_known_longer\0--xla_in_help=1 \x0a5xla_after_a_digit\x18 axla_glued".to_vec();
    bytes.extend(vec![b'z'; 3 << 20]); // runs across read chunks
    bytes.extend(b" xla_last");
    std::fs::write(&file, &bytes).unwrap();
    let wanted: HashSet<&[u8]> =
        [&b"xla_known"[..], b"xla_in_help", b"xla_after_a_digit", b"xla_glued", b"xla_known_l", b"xla_last"].into();
    let found = words_in(&file, &wanted).unwrap();
    let mut found: Vec<String> = found.into_iter().map(|w| String::from_utf8(w).unwrap()).collect();
    found.sort();
    assert_eq!(found, ["xla_after_a_digit", "xla_in_help", "xla_known", "xla_last"]);
    std::fs::remove_dir_all(&dir).unwrap();
}
