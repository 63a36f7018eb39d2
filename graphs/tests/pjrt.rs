//! Integration tests of `graphs::pjrt` on the CPU plugins that `scripts/setup` installs:
//! P2 (lammps-jax, API 0.115, the default) and P1 (xla_cpu_pjrt, API 0.81). Covers host/device
//! roundtrips, compiled numbers, donation without leaks, and every error the layer promises to
//! turn into an `Err` instead of a crash. The layer itself is `graphs/src/pjrt/`.

use std::path::PathBuf;
use std::sync::OnceLock;

use graphs::pjrt::{Arg, Client, DeviceBuffer};
use graphs::{Aval, DType};
use std::fmt::Write as _;

/// StableHLO text of `main(in_0..in_{n-1}: f32[4]) -> (in_k * 0.999)_k`, every input carrying
/// `tf.aliasing_output = k`, so output k reuses input k's memory (pjrt-stablehlo.md §2): written
/// by hand, so these tests exercise the PJRT layer without the tracer.
fn donated_chain_mlir(n_buffers: usize) -> String {
    let t = "tensor<4xf32>";
    let mut s = String::from("module @donated_chain {\n  func.func public @main(");
    for k in 0..n_buffers {
        let sep = if k == 0 { "" } else { ", " };
        write!(s, "{sep}%a{k}: {t} {{tf.aliasing_output = {k} : i32}}").unwrap();
    }
    s.push_str(") -> (");
    s.push_str(&vec![t; n_buffers].join(", "));
    writeln!(s, ") {{\n    %c = stablehlo.constant dense<0.999> : {t}").unwrap();
    for k in 0..n_buffers {
        writeln!(s, "    %o{k} = stablehlo.multiply %a{k}, %c : {t}").unwrap();
    }
    let outs: Vec<String> = (0..n_buffers).map(|k| format!("%o{k}")).collect();
    writeln!(s, "    return {} : {}\n  }}\n}}", outs.join(", "), vec![t; n_buffers].join(", ")).unwrap();
    s
}

/// One client per plugin for the whole test binary (creation costs a few ms, not more, but
/// sharing also exercises `Sync`).
fn p2() -> &'static Client {
    static C: OnceLock<Client> = OnceLock::new();
    C.get_or_init(|| Client::cpu().expect("default CPU plugin (run scripts/setup)"))
}

fn p1_path() -> PathBuf {
    let deps = std::env::var_os("MODERATE_DEPS_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../.deps")));
    deps.join("xla-cpu-pjrt/xla_plugins/xla_cpu_pjrt/xla_cpu_pjrt.so")
}

fn p1() -> &'static Client {
    static C: OnceLock<Client> = OnceLock::new();
    C.get_or_init(|| Client::load(&p1_path()).expect("P1 plugin (run scripts/setup)"))
}

fn f32a(shape: &[usize]) -> Aval {
    Aval::new(DType::F32, shape)
}

const ADD_DOT: &str = r#"
module @m {
  func.func public @main(%x: tensor<4x3xf32>, %w: tensor<3x2xf32>, %b: tensor<4x2xf32>) -> (tensor<4x2xf32>, tensor<4x3xf32>) {
    %0 = stablehlo.dot_general %x, %w, contracting_dims = [1] x [0] : (tensor<4x3xf32>, tensor<3x2xf32>) -> tensor<4x2xf32>
    %1 = stablehlo.add %0, %b : tensor<4x2xf32>
    %2 = stablehlo.add %x, %x : tensor<4x3xf32>
    return %1, %2 : tensor<4x2xf32>, tensor<4x3xf32>
  }
}
"#;

/// Runs ADD_DOT on `c` and returns both outputs.
fn run_add_dot(c: &Client) -> (Vec<f32>, Vec<f32>) {
    let exe = c
        .compile(ADD_DOT, &[f32a(&[4, 3]), f32a(&[3, 2]), f32a(&[4, 2])], &[f32a(&[4, 2]), f32a(&[4, 3])], &[])
        .unwrap();
    let x: Vec<f32> = (0..12).map(|i| i as f32).collect();
    let w: Vec<f32> = (0..6).map(|i| (i as f32) * 0.5 - 1.0).collect();
    let b: Vec<f32> = (0..8).map(|i| i as f32 * 10.0).collect();
    let xb = c.buffer(&x, &[4, 3]).unwrap();
    let wb = c.buffer(&w, &[3, 2]).unwrap();
    let bb = c.buffer(&b, &[4, 2]).unwrap();
    let outs = exe.execute_borrowed(&[&xb, &wb, &bb]).unwrap();
    assert_eq!(outs.len(), 2);
    assert_eq!(outs[0].aval(), &f32a(&[4, 2]));
    (outs[0].to_host::<f32>().unwrap(), outs[1].to_host::<f32>().unwrap())
}

fn expected_add_dot() -> (Vec<f32>, Vec<f32>) {
    let x: Vec<f32> = (0..12).map(|i| i as f32).collect();
    let w: Vec<f32> = (0..6).map(|i| (i as f32) * 0.5 - 1.0).collect();
    let mut y = vec![0f32; 8];
    for i in 0..4 {
        for j in 0..2 {
            y[i * 2 + j] = (0..3).map(|k| x[i * 3 + k] * w[k * 2 + j]).sum::<f32>() + (i * 2 + j) as f32 * 10.0;
        }
    }
    (y, x.iter().map(|v| v + v).collect())
}

#[test]
fn client_reports_platform_and_version() {
    let c = p2();
    assert_eq!(c.platform_name(), "cpu");
    assert_eq!(c.api_version().0, 0);
    assert!(c.api_version().1 >= 81, "{:?}", c.api_version());
    assert!(c.plugin_path().exists());
}

#[test]
fn roundtrip_every_dtype() {
    let c = p2();
    let f = c.buffer(&[1.5f32, -2.0, 3.25], &[3]).unwrap();
    assert_eq!(f.to_host::<f32>().unwrap(), vec![1.5, -2.0, 3.25]);
    let d = c.buffer(&[1e-300f64, 2.5, -7.0, 0.0], &[2, 2]).unwrap();
    assert_eq!(d.aval(), &Aval::new(DType::F64, &[2, 2]));
    assert_eq!(d.to_host::<f64>().unwrap(), vec![1e-300, 2.5, -7.0, 0.0]);
    let i = c.buffer(&[i32::MIN, -1, 0, i32::MAX], &[4]).unwrap();
    assert_eq!(i.to_host::<i32>().unwrap(), vec![i32::MIN, -1, 0, i32::MAX]);
    let u = c.buffer(&[0u32, 7, u32::MAX], &[3, 1]).unwrap();
    assert_eq!(u.to_host::<u32>().unwrap(), vec![0, 7, u32::MAX]);
    let l = c.buffer(&[u64::MAX, 1u64 << 40], &[2]).unwrap();
    assert_eq!(l.to_host::<u64>().unwrap(), vec![u64::MAX, 1 << 40]);
    let b = c.buffer(&[true, false, true], &[3]).unwrap();
    assert_eq!(b.to_host::<bool>().unwrap(), vec![true, false, true]);
    assert_eq!(b.to_host_bytes().unwrap(), vec![1, 0, 1]);
    // Scalars (rank 0) and raw bytes.
    let s = c.buffer(&[42.0f32], &[]).unwrap();
    assert_eq!(s.to_host::<f32>().unwrap(), vec![42.0]);
    let raw = c.buffer_from_bytes(&Aval::new(DType::I32, &[2]), &[1, 0, 0, 0, 255, 255, 255, 255]).unwrap();
    assert_eq!(raw.to_host::<i32>().unwrap(), vec![1, -1]);
    assert_eq!(raw.to_host_bytes().unwrap(), vec![1, 0, 0, 0, 255, 255, 255, 255]);
}

#[test]
fn host_side_errors_are_clear() {
    let c = p2();
    let e = c.buffer(&[1.0f32, 2.0], &[3]).unwrap_err().to_string();
    assert!(e.contains("2 elements") && e.contains("[3]"), "{e}");
    let e = c.buffer_from_bytes(&f32a(&[2]), &[0; 7]).unwrap_err().to_string();
    assert!(e.contains("7 bytes"), "{e}");
    let b = c.buffer(&[1.0f32], &[1]).unwrap();
    let e = b.to_host::<i32>().unwrap_err().to_string();
    assert!(e.contains("i32") && e.contains("f32[1]"), "{e}");
}

#[test]
fn add_and_dot_general_numbers() {
    let (y, x2) = run_add_dot(p2());
    let (ey, ex2) = expected_add_dot();
    assert_eq!(x2, ex2);
    for (a, b) in y.iter().zip(&ey) {
        assert!((a - b).abs() < 1e-4, "{y:?} vs {ey:?}");
    }
}

#[test]
fn both_plugins_give_identical_results() {
    let a = p1();
    let b = p2();
    assert_eq!(a.api_version(), (0, 81));
    assert!(b.api_version().1 > 81);
    assert_eq!(a.platform_name(), "cpu");
    assert_eq!(run_add_dot(a), run_add_dot(b));
}

#[test]
fn chained_donation_keeps_live_buffers_constant() {
    // Own client: `live_buffers` counts per client and other tests run in parallel.
    let c = Client::cpu().unwrap();
    let n = 3;
    let avals = vec![f32a(&[4]); n];
    let donated: Vec<usize> = (0..n).collect();
    let exe = c.compile(&donated_chain_mlir(n), &avals, &avals, &donated).unwrap();
    let mut bufs: Vec<DeviceBuffer> = (0..n).map(|k| c.buffer(&[k as f32 + 1.0; 4], &[4]).unwrap()).collect();
    assert_eq!(c.live_buffers(), n);
    for _ in 0..1000 {
        bufs = exe.execute(bufs.into_iter().map(Arg::Donated).collect()).unwrap();
        assert_eq!(c.live_buffers(), n);
    }
    for (k, b) in bufs.iter().enumerate() {
        let want = (k as f64 + 1.0) * 0.999f64.powi(1000);
        for v in b.to_host::<f32>().unwrap() {
            assert!((v as f64 - want).abs() < 1e-3 * want, "buffer {k}: {v} vs {want}");
        }
    }
    drop(bufs);
    assert_eq!(c.live_buffers(), 0);
}

#[test]
fn borrowed_inputs_survive_even_if_the_text_aliases_them() {
    // The MLIR aliases input 0, but `donated` is empty: the layer marks it non-donatable, so the
    // caller's buffer must stay readable.
    let c = p2();
    let exe = c.compile(&donated_chain_mlir(1), &[f32a(&[4])], &[f32a(&[4])], &[]).unwrap();
    let x = c.buffer(&[1.0f32; 4], &[4]).unwrap();
    let y = exe.execute_borrowed(&[&x]).unwrap();
    assert_eq!(x.to_host::<f32>().unwrap(), vec![1.0; 4]);
    assert_eq!(y[0].to_host::<f32>().unwrap(), vec![0.999; 4]);
}

#[test]
fn wrong_inputs_give_clear_errors() {
    let c = p2();
    let exe = c
        .compile(ADD_DOT, &[f32a(&[4, 3]), f32a(&[3, 2]), f32a(&[4, 2])], &[f32a(&[4, 2]), f32a(&[4, 3])], &[])
        .unwrap();
    let x = c.buffer(&[0f32; 12], &[4, 3]).unwrap();
    let xt = c.buffer(&[0f32; 12], &[3, 4]).unwrap(); // same byte size: the plugin would accept it
    let w = c.buffer(&[0f32; 6], &[3, 2]).unwrap();
    let wi = c.buffer(&[0i32; 6], &[3, 2]).unwrap();
    let b = c.buffer(&[0f32; 8], &[4, 2]).unwrap();

    let e = exe.execute_borrowed(&[&xt, &w, &b]).unwrap_err().to_string();
    assert!(e.contains("input 0") && e.contains("f32[4, 3]") && e.contains("f32[3, 4]"), "{e}");
    let e = exe.execute_borrowed(&[&x, &wi, &b]).unwrap_err().to_string();
    assert!(e.contains("input 1") && e.contains("i32[3, 2]"), "{e}");
    let e = exe.execute_borrowed(&[&x, &w]).unwrap_err().to_string();
    assert!(e.contains("3 inputs") && e.contains("2 were given"), "{e}");
    let e = exe
        .execute(vec![Arg::Borrowed(&x), Arg::Donated(c.buffer(&[0f32; 6], &[3, 2]).unwrap()), Arg::Borrowed(&b)])
        .unwrap_err()
        .to_string();
    assert!(e.contains("input 1") && e.contains("Arg::Borrowed"), "{e}");

    let don = c.compile(&donated_chain_mlir(2), &[f32a(&[4]), f32a(&[4])], &[f32a(&[4]), f32a(&[4])], &[0, 1]).unwrap();
    let a0 = c.buffer(&[1f32; 4], &[4]).unwrap();
    let a1 = c.buffer(&[1f32; 4], &[4]).unwrap();
    let e = don
        .execute(vec![Arg::Donated(c.buffer(&[1f32; 4], &[4]).unwrap()), Arg::Borrowed(&a1)])
        .unwrap_err()
        .to_string();
    assert!(e.contains("input 1") && e.contains("Arg::Donated"), "{e}");
    let e = don.execute_borrowed(&[&a0, &a1]).unwrap_err().to_string();
    assert!(e.contains("donated"), "{e}");
    // The borrowed buffers are intact after the refused calls.
    assert_eq!(a1.to_host::<f32>().unwrap(), vec![1.0; 4]);

    // Compile-time checks: output count and donated index range.
    let e = c.compile(ADD_DOT, &[f32a(&[4, 3]), f32a(&[3, 2]), f32a(&[4, 2])], &[f32a(&[4, 2])], &[]).unwrap_err();
    assert!(e.to_string().contains("returns 2 results"), "{e}");
    let e = c.compile(&donated_chain_mlir(1), &[f32a(&[4])], &[f32a(&[4])], &[3]).unwrap_err();
    assert!(e.to_string().contains("donated index 3"), "{e}");
}

#[test]
fn missing_plugin_and_non_plugin_give_clear_errors() {
    let e = Client::load(std::path::Path::new("/nonexistent/plugin.so")).unwrap_err().to_string();
    assert!(
        e.contains("/nonexistent/plugin.so") && e.contains("scripts/setup") && e.contains("MODERATE_PJRT_PLUGIN"),
        "{e}"
    );

    let e = Client::load(std::path::Path::new("/bin/ls")).unwrap_err().to_string();
    assert!(e.contains("/bin/ls") && e.contains("scripts/setup"), "{e}");

    let junk = std::env::temp_dir().join(format!("graphs-pjrt-not-a-plugin-{}.so", std::process::id()));
    std::fs::write(&junk, b"this is not an ELF file").unwrap();
    let e = Client::load(&junk).unwrap_err().to_string();
    std::fs::remove_file(&junk).ok();
    assert!(e.contains("not-a-plugin") && e.contains("MODERATE_PJRT_PLUGIN"), "{e}");

    // A real shared library without GetPjrtApi.
    let libm = ["/lib/x86_64-linux-gnu/libm.so.6", "/usr/lib/x86_64-linux-gnu/libm.so.6", "/lib64/libm.so.6"]
        .iter()
        .map(std::path::Path::new)
        .find(|p| p.exists());
    if let Some(libm) = libm {
        let e = Client::load(libm).unwrap_err().to_string();
        assert!(e.contains("GetPjrtApi"), "{e}");
    }
}

#[test]
fn mlir_syntax_error_carries_plugin_message() {
    let c = p2();
    let bad = "module @m {\n  func.func public @main(%x: tensor<4xf32>) -> tensor<4xf32> {\n    %0 = stablehlo.bogus_op %x : tensor<4xf32>\n    return %0 : tensor<4xf32>\n  }\n}\n";
    let e = format!("{:#}", c.compile(bad, &[f32a(&[4])], &[f32a(&[4])], &[]).unwrap_err());
    assert!(e.contains("PJRT_Client_Compile"), "{e}");
    assert!(e.contains("bogus_op"), "{e}");
    assert!(e.contains("code 2") || e.contains("code 3"), "{e}");
}

/// Prints the error texts, for reading them: `-- --ignored --nocapture show_errors`.
#[test]
#[ignore]
fn show_errors() {
    let c = p2();
    println!("{:#}", Client::load(std::path::Path::new("/nonexistent/plugin.so")).unwrap_err());
    println!("{:#}", Client::load(std::path::Path::new("/bin/ls")).unwrap_err());
    println!("{:#}", c.compile("module @m { bad", &[], &[], &[]).unwrap_err());
    let exe = c.compile(&donated_chain_mlir(1), &[f32a(&[4])], &[f32a(&[4])], &[0]).unwrap();
    let x = c.buffer(&[0f32; 4], &[2, 2]).unwrap();
    println!("{:#}", exe.execute(vec![Arg::Donated(x)]).unwrap_err());
}

#[test]
fn handles_are_send_and_sync_and_usable_across_threads() {
    fn assert_send_sync<T: Send + Sync>() {}
    assert_send_sync::<Client>();
    assert_send_sync::<DeviceBuffer>();
    assert_send_sync::<graphs::pjrt::Executable>();
    let c = p2().clone();
    let exe = std::sync::Arc::new(c.compile(&donated_chain_mlir(1), &[f32a(&[4])], &[f32a(&[4])], &[]).unwrap());
    let x = std::sync::Arc::new(c.buffer(&[2.0f32; 4], &[4]).unwrap());
    let threads: Vec<_> = (0..4)
        .map(|_| {
            let (exe, x) = (exe.clone(), x.clone());
            std::thread::spawn(move || exe.execute_borrowed(&[&x]).unwrap()[0].to_host::<f32>().unwrap())
        })
        .collect();
    for t in threads {
        assert_eq!(t.join().unwrap(), vec![2.0 * 0.999; 4]);
    }
}

#[test]
fn the_compile_cache_loads_what_it_compiled_and_recompiles_what_it_cannot_load() {
    let dir = std::env::temp_dir().join(format!("graphs-compile-cache-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    // A client of its own: the hit counter is per client, and the shared one may have a cache
    // from GRAPHS_COMPILE_CACHE.
    let c = Client::cpu().unwrap().with_compile_cache(Some(dir.clone()));
    let entries = || -> Vec<PathBuf> {
        let mut v: Vec<PathBuf> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.extension().is_some_and(|x| x == "xla"))
            .collect();
        v.sort();
        v
    };

    assert_eq!(run_add_dot(&c), expected_add_dot(), "a miss compiles");
    assert_eq!((c.compile_cache_hits(), entries().len()), (0, 1), "and writes one entry");
    let written = std::fs::read(&entries()[0]).unwrap();

    assert_eq!(run_add_dot(&c), expected_add_dot(), "a hit runs the same program");
    assert_eq!((c.compile_cache_hits(), entries().len()), (1, 1));

    // An entry whose executable part is damaged (its digest no longer matches) is a miss: the
    // program is compiled, runs right, and its entry is written again.
    let mut damaged = written.clone();
    let n = damaged.len();
    damaged[n - 4096..].fill(0xAB);
    std::fs::write(&entries()[0], &damaged).unwrap();
    assert_eq!(run_add_dot(&c), expected_add_dot());
    assert_eq!(c.compile_cache_hits(), 1);
    assert_eq!(run_add_dot(&c), expected_add_dot());
    assert_eq!(c.compile_cache_hits(), 2, "the rewritten entry loads");

    // Other options are another program; no cache is no cache.
    let other =
        c.with_compile_options(vec![("xla_cpu_multi_thread_eigen".into(), graphs::pjrt::OptionValue::Bool(false))]);
    assert_eq!(run_add_dot(&other), expected_add_dot());
    assert_eq!((c.compile_cache_hits(), entries().len()), (2, 2));
    assert_eq!(run_add_dot(&c.with_compile_cache(None)), expected_add_dot());
    assert_eq!((c.compile_cache_hits(), entries().len()), (2, 2));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_program_compiled_by_two_threads_at_once_is_compiled_once() {
    let dir = std::env::temp_dir().join(format!("graphs-compile-cache-race-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let c = Client::cpu().unwrap().with_compile_cache(Some(dir.clone()));
    let start = std::sync::Barrier::new(2);
    std::thread::scope(|s| {
        for _ in 0..2 {
            s.spawn(|| {
                start.wait();
                assert_eq!(run_add_dot(&c), expected_add_dot());
            });
        }
    });
    // Whichever thread came second waited for the first one's compile and loaded its entry.
    assert_eq!(c.compile_cache_hits(), 1, "one compile, one load");
    std::fs::remove_dir_all(&dir).unwrap();
}
