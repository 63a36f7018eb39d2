//! Bit-exact parity with Gymnasium 1.4.0: replay the fixtures of `scripts/gym_fixtures.py`
//! (tests/fixtures/gym/*.json) from their recorded reset states and require *equal* observations
//! and rewards (bit for bit), and equal terminated, truncated and info.
//! Fixture floats are parsed with serde_json's `float_roundtrip`, so they are Gymnasium's exact
//! doubles; one ulp of difference anywhere would show up here (and grow: the dynamics are chaotic).
use envs::{OptValue, Options};
use serde_json::Value;
use std::path::PathBuf;

fn fixture_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/gym")
}

fn floats(v: &Value) -> Vec<f64> {
    v.as_array().expect("a list").iter().map(|x| x.as_f64().expect("a number")).collect()
}

fn options(v: &Value) -> Options {
    let mut o = Options::new();
    for (k, v) in v.as_object().expect("options object") {
        let value = match v {
            Value::Bool(b) => OptValue::Bool(*b),
            Value::Number(n) => OptValue::Num(n.as_f64().unwrap()),
            Value::Array(a) => OptValue::Range(a[0].as_f64().unwrap(), a[1].as_f64().unwrap()),
            other => panic!("option {k}: unsupported value {other}"),
        };
        o.insert(k.clone(), value);
    }
    o
}

/// Bitwise equality, so that -0.0 vs 0.0 or a last-bit difference fails.
fn same(a: f64, b: f64) -> bool {
    a.to_bits() == b.to_bits()
}

fn first_diff(got: &[f64], want: &[f64]) -> Option<String> {
    if got.len() != want.len() {
        return Some(format!("length {} != {}", got.len(), want.len()));
    }
    got.iter()
        .zip(want)
        .position(|(a, b)| !same(*a, *b))
        .map(|i| format!("element {i}: got {:?}, want {:?}", got[i], want[i]))
}

/// Replay one fixture file; returns the number of steps checked.
fn replay(path: &PathBuf) -> usize {
    let name = path.file_name().unwrap().to_string_lossy().to_string();
    let doc: Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    let id = doc["id"].as_str().unwrap();
    let mut env = envs::make(id, &options(&doc["options"])).unwrap_or_else(|e| panic!("{name}: {e:#}"));
    let mut checked = 0;
    for (e, episode) in doc["episodes"].as_array().unwrap().iter().enumerate() {
        let obs = env.set_state(&floats(&episode["qpos"]), &floats(&episode["qvel"])).unwrap();
        if let Some(d) = first_diff(&obs, &floats(&episode["obs"])) {
            panic!("{name} episode {e}: reset obs differs at {d}");
        }
        for (t, want) in episode["steps"].as_array().unwrap().iter().enumerate() {
            let at = format!("{name} episode {e} step {t}");
            let step = env.step(&floats(&want["action"])).unwrap();
            if let Some(d) = first_diff(&step.obs, &floats(&want["obs"])) {
                panic!("{at}: obs differs at {d}");
            }
            let reward = want["reward"].as_f64().unwrap();
            assert!(same(step.reward, reward), "{at}: reward {:?} != {:?}", step.reward, reward);
            assert_eq!(step.terminated, want["terminated"].as_bool().unwrap(), "{at}: terminated");
            assert_eq!(step.truncated, want["truncated"].as_bool().unwrap(), "{at}: truncated");
            let info = want["info"].as_object().unwrap();
            let got_keys: Vec<&String> = step.info.keys().collect();
            let mut want_keys: Vec<&String> = info.keys().collect();
            want_keys.sort();
            assert_eq!(got_keys, want_keys, "{at}: info keys");
            for (k, v) in info {
                let (g, w) = (step.info[k], v.as_f64().unwrap());
                assert!(same(g, w), "{at}: info[{k}] {g:?} != {w:?}");
            }
            checked += 1;
        }
    }
    checked
}

#[test]
fn every_fixture_replays_exactly() {
    let mut paths: Vec<PathBuf> = std::fs::read_dir(fixture_dir())
        .expect("tests/fixtures/gym exists")
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "json"))
        .collect();
    paths.sort();
    // Every registered id must have its default-options fixture.
    for id in envs::ids() {
        assert!(paths.iter().any(|p| p.file_stem().unwrap() == *id), "no fixture for {id}");
    }
    let mut total = 0;
    for path in &paths {
        total += replay(path);
    }
    assert!(total >= 2000, "only {total} steps checked");
}
