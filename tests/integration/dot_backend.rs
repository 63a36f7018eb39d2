//! `dot_backend = "onednn"`: a run's matmuls in oneDNN custom calls inside the compiled
//! update. It repeats bitwise, resumes bitwise, records the backend and the oneDNN kernels in
//! `summary.json`; where the library is missing it trains on XLA's dot exactly as an `xla` run
//! does, after a one-line note that names the file.

use moderate::config::{default_config, Algo, DotBackend, MatmulPrecision, TrainConfig};
use moderate::train::Trainer;
use std::path::Path;
use std::process::Command;

/// bf16 operands where oneDNN has a bf16 kernel (AMX or AVX-512 BF16), f32 elsewhere: either
/// way every hidden-layer dot of the 64-64 networks is a custom call.
fn onednn_run(algo: Algo, steps: u64) -> TrainConfig {
    let mut c = default_config(algo, "Pendulum-v1");
    c.dot_backend = DotBackend::Onednn;
    c.matmul_precision = if graphs::onednn::bf16_supported() { MatmulPrecision::Bf16 } else { MatmulPrecision::F32 };
    c.steps = steps;
    c.learning_starts = 200;
    c.batch_size = 64;
    c.buffer_size = 2000;
    c.actor_hidden = vec![64, 64];
    c.critic_hidden = vec![64, 64];
    c.eval_every = 0;
    c.eval_episodes = 1;
    c.log_every = 100;
    c.checkpoint_every = 0;
    c
}

fn state_bytes(t: &Trainer) -> Vec<(String, Vec<u8>)> {
    t.state().unwrap().iter().map(|(n, b)| (n.to_string(), b.to_host_bytes().unwrap())).collect()
}

/// metrics.csv without its two wall-clock columns.
fn deterministic_metrics(dir: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(dir.join("metrics.csv")).unwrap();
    text.lines().map(|l| l.rsplitn(3, ',').nth(2).unwrap_or(l).to_string()).collect()
}

fn summary(dir: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap()
}

#[test]
fn an_onednn_run_repeats_and_resumes_bitwise_and_records_its_kernels() {
    // A missing library here is a set-up failure (scripts/setup fetches it), not a skip.
    assert_eq!(graphs::onednn::unavailable(), None);
    for algo in [Algo::Td3, Algo::Mac] {
        let cfg = onednn_run(algo, 500);
        let (a, b, c) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
        let calls_before = graphs::onednn::calls();
        let mut ta = Trainer::new(cfg.clone(), a.path()).unwrap();
        ta.progress_bar = false;
        ta.run().unwrap();
        assert!(graphs::onednn::calls() > calls_before, "{algo}: no matmul ran on oneDNN");
        let mut tb = Trainer::new(cfg.clone(), b.path()).unwrap();
        tb.progress_bar = false;
        tb.run().unwrap();
        assert_eq!(state_bytes(&ta), state_bytes(&tb), "{algo}: same seed, different parameters");
        assert_eq!(deterministic_metrics(a.path()), deterministic_metrics(b.path()), "{algo}: different metrics");

        let mut tc = Trainer::new(cfg.clone(), c.path()).unwrap();
        tc.progress_bar = false;
        assert!(tc.run_until(333).unwrap().interrupted);
        drop(tc);
        let mut tc = Trainer::resume(c.path(), None).unwrap();
        tc.progress_bar = false;
        tc.run().unwrap();
        assert_eq!(state_bytes(&tc), state_bytes(&ta), "{algo}: the resumed run's parameters differ");
        assert_eq!(deterministic_metrics(c.path()), deterministic_metrics(a.path()), "{algo}: resumed metrics");

        let matmuls = &summary(a.path())["matmuls"];
        assert_eq!(matmuls["backend"], "onednn", "{matmuls}");
        let kernels = matmuls["onednn_kernels"].as_array().unwrap();
        assert!(!kernels.is_empty() && kernels.iter().all(|k| k.as_str().is_some_and(|k| !k.is_empty())), "{matmuls}");
        let config = std::fs::read_to_string(a.path().join("config.toml")).unwrap();
        assert!(config.contains("dot_backend = \"onednn\""), "{config}");
    }
}

#[test]
fn the_onednn_run_follows_the_xla_run_to_rounding() {
    // Same config but the backend: the logged losses agree closely (the same math; bf16
    // products are exact in f32, so the two differ only in the order of the sums, and may
    // even agree bitwise), and the oneDNN run's matmuls ran in the custom call.
    let critic_losses = |backend| {
        let mut cfg = onednn_run(Algo::Sac, 400);
        cfg.dot_backend = backend;
        let dir = tempfile::tempdir().unwrap();
        let calls_before = graphs::onednn::calls();
        let mut t = Trainer::new(cfg, dir.path()).unwrap();
        t.progress_bar = false;
        t.run().unwrap();
        let calls = graphs::onednn::calls() - calls_before;
        let text = std::fs::read_to_string(dir.path().join("metrics.csv")).unwrap();
        let header: Vec<&str> = text.lines().next().unwrap().split(',').collect();
        let col = header.iter().position(|h| *h == "losses/critic_loss").unwrap();
        let losses: Vec<f64> =
            text.lines().skip(1).filter_map(|l| l.split(',').nth(col).and_then(|v| v.parse().ok())).collect();
        (losses, calls)
    };
    let ((xla, _), (onednn, onednn_calls)) = (critic_losses(DotBackend::Xla), critic_losses(DotBackend::Onednn));
    assert!(onednn_calls > 0, "the onednn run's matmuls did not run on oneDNN");
    assert!(!xla.is_empty() && xla.len() == onednn.len(), "{xla:?} {onednn:?}");
    for (x, o) in xla.iter().zip(&onednn) {
        assert!((x - o).abs() <= 0.05 * x.abs().max(1e-3), "critic losses: xla {xla:?}, onednn {onednn:?}");
    }
}

#[test]
fn a_missing_onednn_library_trains_on_xla_dot_after_a_note_naming_the_file() {
    let tmp = tempfile::tempdir().unwrap();
    let missing = tmp.path().join("no-such-libdnnl.so.3");
    let train = |dir: &Path, extra: &[&str]| {
        let mut c = Command::new(env!("CARGO_BIN_EXE_moderate"));
        c.args(["train", "--algo", "td3", "--env", "Pendulum-v1", "--steps", "300", "--learning-starts", "100"])
            .args([
                "--batch-size",
                "32",
                "--buffer-size",
                "1000",
                "--actor-hidden",
                "64,64",
                "--critic-hidden",
                "64,64",
            ])
            .args(["--eval-every", "0", "--eval-episodes", "1", "--log-every", "100", "--tensorboard", "false"])
            .args(["--quiet", "--out"])
            .arg(dir)
            .args(extra)
            .env("MODERATE_ONEDNN_LIB", &missing);
        let o = c.output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        String::from_utf8_lossy(&o.stderr).into_owned()
    };
    let (xla, fallback) = (tmp.path().join("xla"), tmp.path().join("fallback"));
    train(&xla, &[]);
    let stderr = train(&fallback, &["--dot-backend", "onednn"]);
    let notes: Vec<&str> = stderr.lines().filter(|l| l.contains("dot_backend")).collect();
    assert_eq!(notes.len(), 1, "{stderr}");
    assert!(notes[0].contains("no-such-libdnnl.so.3") && notes[0].contains("XLA's dot"), "{stderr}");
    assert_eq!(summary(&fallback)["matmuls"]["backend"], "xla");
    assert_eq!(deterministic_metrics(&fallback), deterministic_metrics(&xla), "the fall-back is the xla run");

    // Resumed with the library there, the run goes on on oneDNN: the resume says so in one
    // line, summary.json records each session, and `report` names the run as mixed.
    let o = Command::new(env!("CARGO_BIN_EXE_moderate"))
        .args(["train", "--quiet", "--resume"])
        .arg(&fallback)
        .args(["--steps", "400"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    let said: Vec<&str> = err.lines().filter(|l| l.contains("under other settings than its last session")).collect();
    assert_eq!(said.len(), 1, "{err}");
    assert!(said[0].contains("matmuls on onednn (steps 0-300: xla)"), "{err}");
    let sessions = summary(&fallback)["sessions"].clone();
    let got: Vec<(u64, u64, &str)> = sessions
        .as_array()
        .unwrap()
        .iter()
        .map(|s| (s["from_step"].as_u64().unwrap(), s["to_step"].as_u64().unwrap(), s["dot_backend"].as_str().unwrap()))
        .collect();
    assert_eq!(got, [(0, 300, "xla"), (300, 400, "onednn")], "{sessions}");
    let out = tmp.path().join("report");
    let o = Command::new(env!("CARGO_BIN_EXE_moderate"))
        .arg("report")
        .arg(&fallback)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report = std::fs::read_to_string(out.join("index.md")).unwrap();
    assert!(report.contains("its sessions ran under different settings (from step 300: matmuls on onednn"), "{report}");
}

/// The tensors of a run's last checkpoint, by name (its metadata, which names the thread
/// count, aside).
fn checkpoint_tensors(run: &Path) -> Vec<(String, Vec<u8>)> {
    let bytes = std::fs::read(run.join("checkpoints/latest.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut out: Vec<(String, Vec<u8>)> = st.tensors().into_iter().map(|(n, t)| (n, t.data().to_vec())).collect();
    out.sort();
    out
}

/// A run's bits depend neither on XLA's thread count nor on pinning, on either backend: SAC (a
/// Gaussian actor) and TD3 (a deterministic one) at the paper's sizes on Hopper-v4, 100
/// updates, give the same checkpoint and metrics at 1 thread pinned to one CPU as at 2 and 4
/// unpinned. (XLA's dot of the traced weight-gradient form did not: 85 of SAC's 102 tensors
/// differed at 2 threads; docs/reproducing.md.)
#[test]
fn runs_have_the_same_bits_at_any_xla_thread_count() {
    let dir = tempfile::tempdir().unwrap();
    let train = |algo: &str, backend: &str, threads: &str| {
        let out = dir.path().join(format!("{algo}-{backend}-{threads}"));
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_moderate"));
        cmd.args(["train", "--algo", algo, "--env", "Hopper-v4", "--steps", "400", "--learning-starts", "300"])
            .args(["--dot-backend", backend, "--quiet", "--out"])
            .arg(&out)
            .env("PJRT_NPROC", threads);
        if threads == "1" {
            pin_to_the_last_cpu(&mut cmd);
        }
        let o = cmd.output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        assert_eq!(summary(&out)["matmuls"]["xla_threads"], threads.parse::<u64>().unwrap());
        out
    };
    for (algo, backend, threads) in [("sac", "xla", "4"), ("td3", "xla", "2"), ("sac", "onednn", "2")] {
        let (one, more) = (train(algo, backend, "1"), train(algo, backend, threads));
        assert_eq!(summary(&one)["matmuls"]["backend"], backend);
        let (a, b) = (checkpoint_tensors(&one), checkpoint_tensors(&more));
        let differing: Vec<&String> = a.iter().zip(&b).filter(|(x, y)| x != y).map(|(x, _)| &x.0).collect();
        assert!(
            a.len() > 30 && differing.is_empty(),
            "{algo} on {backend} at {threads} threads: {} of {} tensors differ: {differing:?}",
            differing.len(),
            a.len()
        );
        assert_eq!(deterministic_metrics(&one), deterministic_metrics(&more), "{algo} on {backend}");
        assert_eq!(summary(&one)["matmuls"]["cpu_affinity"].as_array().map(Vec::len), Some(1));
    }
}

/// `cmd` runs on the last CPU of this process's affinity mask only.
fn pin_to_the_last_cpu(cmd: &mut Command) {
    use std::os::unix::process::CommandExt;
    let size = std::mem::size_of::<libc::cpu_set_t>();
    // SAFETY: a zeroed cpu_set_t is a valid empty set, filled by the kernel.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    assert_eq!(unsafe { libc::sched_getaffinity(0, size, &mut set) }, 0);
    let last = (0..libc::CPU_SETSIZE as usize).rev().find(|&c| unsafe { libc::CPU_ISSET(c, &set) }).unwrap();
    let mut one: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    // SAFETY: `last` is below CPU_SETSIZE.
    unsafe { libc::CPU_SET(last, &mut one) };
    // SAFETY: between fork and exec the closure makes one async-signal-safe system call.
    unsafe {
        cmd.pre_exec(move || match libc::sched_setaffinity(0, size, &one) {
            0 => Ok(()),
            _ => Err(std::io::Error::last_os_error()),
        });
    }
}
