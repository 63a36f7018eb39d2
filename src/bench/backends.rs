//! `moderate bench backends`: XLA:CPU's matmul paths, and our oneDNN custom call
//! (`onednn_custom_call`, the trainer's `dot_backend = "onednn"`), measured on the real SAC
//! update. Every other candidate is a set of per-executable XLA debug options
//! (`Client::with_compile_options`), compiled, checked against the default (Eigen) path on the
//! same state and batch, and only then timed, interleaved with the default so that machine noise
//! hits both alike. One that does not compile or gives other numbers is reported so, with the
//! reason, untimed.
//!
//! The fusion-type options are repeated enums in XLA's DebugOptions; as compile options they
//! take a comma list of the enum's full names (`LIBRARY_FUSION_TYPE_DOT`); the lower-case flag
//! spelling of `XLA_FLAGS` (`dot`) is refused as "not a valid enum value".
//!
//! Each candidate runs at f32 and with bf16 operands and f32 accumulation (`--matmul-precision
//! bf16`). A bf16 candidate is checked against Eigen at bf16 with the same tolerance (the
//! backends must compute the same bf16 products; how far bf16 moves the state from f32 is
//! reported, not judged: learning parity is the learning tests' job) and timed against the f32
//! default, which it would replace. A path reaches AMX where its matmuls' GFLOP/s beat the f32
//! FMA peak: something other than the f32 FMA units did the work.

use super::cost::Roofline;
use super::{round, sac_programs, time_per_call, SacBench};
use crate::config::MatmulPrecision;
use anyhow::Result;
use graphs::ops::with_matmul_precision;
use graphs::pjrt::{Client, OptionValue};
use graphs::prims::{with_dot_backend, DotBackend};
use std::process::{Command, Stdio};

/// A named set of XLA options.
#[derive(Clone, Debug)]
pub struct Candidate {
    /// Its name in the JSON.
    pub name: String,
    /// The options every executable of the candidate is compiled with.
    pub options: Vec<(String, OptionValue)>,
    /// How its dots are lowered: XLA's `dot_general`, or our oneDNN custom call
    /// (`dot_backend = "onednn"`).
    pub dot_backend: DotBackend,
}

/// The paths the plugin's XLA carries: its default (Eigen GEMMs in XLA's thunks), oneDNN,
/// XNNPACK and YNNPACK, each as a whole backend and by fusion type where it has them.
pub fn candidates() -> Vec<Candidate> {
    use OptionValue::{Bool, Str};
    let xla = |name: &str, options| Candidate { name: name.into(), options, dot_backend: DotBackend::Xla };
    let uses = |library: &str| (format!("xla_cpu_use_{library}"), Bool(true));
    // The fusion types by their short names: `DOT,ELTWISE` is `LIBRARY_FUSION_TYPE_DOT,LIBRARY_FUSION_TYPE_ELTWISE`.
    let fusion = |library: &str, types: &str| {
        let full: Vec<String> = types.split(',').map(|t| format!("LIBRARY_FUSION_TYPE_{t}")).collect();
        (format!("xla_cpu_experimental_{library}_fusion_type"), Str(full.join(",")))
    };
    let max_isa = |isa: &str| vec![("xla_cpu_max_isa".to_string(), Str(isa.into()))];
    vec![
        xla("eigen", vec![]),
        // Ours, not XLA's: the dots as oneDNN matmuls in typed FFI custom calls (graphs'
        // `onednn.rs`), where XLA's own oneDNN paths never see bf16 operands.
        Candidate { dot_backend: DotBackend::OneDnn, ..xla("onednn_custom_call", vec![]) },
        xla("onednn", vec![uses("onednn")]),
        xla("onednn_fusion_dot", vec![uses("onednn"), fusion("onednn", "DOT")]),
        xla("onednn_fusion_dot_eltwise", vec![uses("onednn"), fusion("onednn", "DOT,ELTWISE")]),
        xla("xnnpack", vec![uses("xnnpack")]),
        xla("xnn_fusion_dot", vec![uses("xnnpack"), fusion("xnn", "DOT")]),
        xla("xnn_fusion_individual_dot", vec![uses("xnnpack"), fusion("xnn", "INDIVIDUAL_DOT")]),
        xla("xnn_fusion_dot_eltwise", vec![uses("xnnpack"), fusion("xnn", "DOT,ELTWISE")]),
        xla("ynn_fusion_dot", vec![fusion("ynn", "DOT")]),
        xla("ynn_fusion_individual_dot", vec![fusion("ynn", "INDIVIDUAL_DOT")]),
        xla("ynn_fusion_dot_eltwise", vec![fusion("ynn", "DOT,ELTWISE")]),
        // XLA's own codegen capped below the machine's ISA: 512-bit vectors can lower the clock,
        // so 256-bit code is sometimes faster. (The plugin accepts any string here and only
        // logs "Unknown CPU ISA", so these names were checked against its list by hand.)
        xla("max_isa_avx2", max_isa("AVX2")),
        xla("max_isa_avx512", max_isa("AVX512")),
    ]
}

/// The candidates `only` names (all without it), the default always among them.
fn chosen(only: Option<&[String]>) -> impl Iterator<Item = Candidate> + '_ {
    candidates().into_iter().filter(move |c| c.name == "eigen" || only.is_none_or(|o| o.contains(&c.name)))
}

/// A row's first fields: seeds, candidate, precision and the candidate's options.
fn row_head(s: usize, c: &Candidate, precision: &str) -> serde_json::Value {
    serde_json::json!({"seeds": s, "candidate": c.name, "matmul_precision": precision,
        "options": c.options.iter().map(|(n, v)| format!("{n}={v}")).collect::<Vec<_>>()})
}

/// The f32 FMA peak of this machine's cores: CPUs x 2 FMA units x the f32 lanes of the widest
/// vectors this process may use (16 with AVX-512, 8 with AVX2, 4 without: [`graphs::cpu`]) x 2
/// FLOPs per cycle at the clock `/proc/cpuinfo` reports (an assumption about the core, stated in
/// the JSON: Xeons with AMX and AMD's Zen cores have two FMA units of that width, Zen 4 splits a
/// 512-bit one in two halves). Every logical CPU counts as a core, so with SMT this overstates
/// the peak by the SMT factor; without a clock in `/proc/cpuinfo` there is no peak.
fn f32_peak_gflops_per_s() -> Option<f64> {
    let info = std::fs::read_to_string("/proc/cpuinfo").ok()?;
    let mhz: Vec<f64> = info
        .lines()
        .filter(|l| l.starts_with("cpu MHz"))
        .filter_map(|l| l.split(':').nth(1)?.trim().parse().ok())
        .collect();
    if mhz.is_empty() {
        return None;
    }
    let cores = std::thread::available_parallelism().map_or(mhz.len(), |n| n.get());
    Some(cores as f64 * 2.0 * f32_lanes() * 2.0 * mhz.iter().sum::<f64>() / mhz.len() as f64 / 1e3)
}

/// The f32 lanes of the widest FMA this process may use.
fn f32_lanes() -> f64 {
    let cpu = graphs::cpu::visible();
    [(cpu.avx512, 16.0), (cpu.avx2, 8.0)].into_iter().find_map(|(has, lanes)| has.then_some(lanes)).unwrap_or(4.0)
}

/// A candidate's SAC programs and matmul roofline, traced at `precision` and lowered for
/// `backend`.
fn build(client: &Client, s: usize, precision: MatmulPrecision, backend: DotBackend) -> Result<(SacBench, Roofline)> {
    if backend == DotBackend::OneDnn {
        client.enable_onednn_dots()?;
    }
    with_dot_backend(backend, || {
        with_matmul_precision(precision.into(), || {
            let b = sac_programs(client, s, 1, &[])?;
            let r = Roofline::of(client, b.agent.as_ref(), &b.programs)?;
            Ok((b, r))
        })
    })
}

/// The f32 leaves of a state on the host, by name.
pub(super) type Snapshot = Vec<(String, Vec<f32>)>;

/// Three updates from the initial state (the state to go on timing from): its f32 leaves for
/// the correctness check.
fn three_updates(b: &mut SacBench) -> Result<Snapshot> {
    for _ in 0..3 {
        b.update()?;
    }
    super::snapshot(&*b.updater.state(&b.client)?)
}

/// The largest relative difference between two snapshots (per leaf: max |a - b| / max(|b|,
/// 1e-3)), and the leaf where it is; NaN counts as infinitely different.
pub(super) fn difference(a: &Snapshot, b: &Snapshot) -> (f64, String) {
    let mut worst = (0.0f64, String::new());
    for ((name, x), (_, y)) in a.iter().zip(b) {
        let scale = y.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-3) as f64;
        let d = x.iter().zip(y).fold(0f64, |m, (p, q)| {
            let e = ((p - q) as f64).abs();
            if e.is_nan() {
                f64::INFINITY
            } else {
                m.max(e)
            }
        }) / scale;
        if d > worst.0 {
            worst = (d, name.clone());
        }
    }
    worst
}

/// The note of a bf16 row of `onednn_custom_call` where oneDNN has no bf16 matmul: its dots
/// stayed on XLA's dot, so the row measures that (the trainer's fall-back, `train/matmuls.rs`).
pub const ONEDNN_BF16_FALL_BACK: &str =
    "oneDNN has no bf16 matmul on this CPU (neither AMX nor AVX-512 BF16); the bf16 dots ran on XLA's dot";

/// The relative tolerance of a candidate's state after three updates against the default's:
/// f32 GEMMs that block and accumulate differently differ by some ulps per dot, which Adam's
/// normalised steps turn into relative differences of ~1e-4 in the smallest parameters.
pub const TOLERANCE: f64 = 1e-2;

/// `moderate bench backends`, each candidate at each seed count and precision measured in a
/// process of its own (this binary with `--in-process`): some of XLA's experimental paths abort
/// the process when an executable is destroyed (a failed `CHECK` in XLA's object pool), and one
/// candidate's abort must not lose the others' figures. A child that fails is a row with status
/// `aborted the process` and the tail of its stderr.
pub fn bench_backends_isolated(
    seeds: &[usize],
    iters: usize,
    only: Option<&[String]>,
    precisions: &[MatmulPrecision],
) -> Result<serde_json::Value> {
    let exe = std::env::current_exe()?;
    let mut rows = vec![];
    let mut header = serde_json::Value::Null;
    for &s in seeds {
        for &precision in precisions {
            let name = precision.name();
            for c in chosen(only) {
                let args = format!(
                    "bench backends --in-process --seeds {s} --iters {iters} --precisions {name} --only {}",
                    c.name
                );
                let out = Command::new(&exe).args(args.split(' ')).stdin(Stdio::null()).output()?;
                let parsed: Option<serde_json::Value> =
                    out.status.success().then(|| serde_json::from_slice(&out.stdout).ok()).flatten();
                let Some(mut j) = parsed else {
                    let stderr = String::from_utf8_lossy(&out.stderr);
                    let tail: Vec<&str> = stderr
                        .lines()
                        .filter(|l| !l.trim_start().starts_with('@') && !l.starts_with("WARNING: All log"))
                        .collect();
                    let mut row = row_head(s, &c, name);
                    row["status"] = "aborted the process".into();
                    row["exit"] = out.status.to_string().into();
                    row["error"] = tail[tail.len().saturating_sub(3)..].join("\n").into();
                    rows.push(row);
                    continue;
                };
                let mine = j["rows"]
                    .take()
                    .as_array()
                    .and_then(|r| r.iter().find(|r| r["candidate"] == c.name.as_str()).cloned());
                rows.push(mine.unwrap_or_else(|| serde_json::json!({"seeds": s, "candidate": c.name, "matmul_precision": name, "status": "no row"})));
                header = j;
            }
        }
    }
    if header.is_null() {
        header = serde_json::json!({"bench": "backends"});
    }
    header["rows"] = rows.into();
    header["isolation"] = "each candidate in its own process".into();
    Ok(header)
}

/// Figures of `moderate bench backends` at each of `seeds` and `precisions`, in this process.
pub fn bench_backends(
    client: &Client,
    seeds: &[usize],
    iters: usize,
    only: Option<&[String]>,
    precisions: &[MatmulPrecision],
) -> Result<serde_json::Value> {
    let mut rows = vec![];
    for &s in seeds {
        let (mut base, base_roofline) = build(client, s, MatmulPrecision::F32, DotBackend::Xla)?;
        let f32_after = three_updates(&mut base)?;
        for &precision in precisions {
            let reference = match precision {
                MatmulPrecision::F32 => f32_after.clone(),
                MatmulPrecision::Bf16 => three_updates(&mut build(client, s, precision, DotBackend::Xla)?.0)?,
            };
            for c in chosen(only) {
                let mut row = row_head(s, &c, precision.name());
                let cc = client.with_compile_options(c.options.clone());
                let (mut cand, roofline) = match build(&cc, s, precision, c.dot_backend) {
                    Ok(x) => x,
                    Err(e) => {
                        row["status"] = "does not compile".into();
                        row["error"] = format!("{e:#}").into();
                        rows.push(row);
                        continue;
                    }
                };
                let after = three_updates(&mut cand)?;
                let (diff, leaf) = difference(&after, &reference);
                row["max_relative_difference_after_3_updates"] = round(diff, 8).into();
                if precision == MatmulPrecision::Bf16 {
                    row["max_relative_difference_from_f32_eigen"] = round(difference(&after, &f32_after).0, 6).into();
                }
                if diff > TOLERANCE {
                    row["status"] = "wrong results".into();
                    row["worst_leaf"] = leaf.into();
                    rows.push(row);
                    continue;
                }
                let (mut t_base, mut t_cand, mut m_base, mut m_cand) = (f64::MAX, f64::MAX, f64::MAX, f64::MAX);
                for _ in 0..3 {
                    t_base = t_base.min(time_per_call(3, iters, || base.update())?);
                    t_cand = t_cand.min(time_per_call(3, iters, || cand.update())?);
                    m_base = m_base.min(base_roofline.time(iters)?);
                    m_cand = m_cand.min(roofline.time(iters)?);
                }
                row["status"] = "ok".into();
                if c.dot_backend == DotBackend::OneDnn {
                    row["onednn_kernels"] = graphs::onednn::implementations_used().into();
                    if precision == MatmulPrecision::Bf16 && !graphs::onednn::bf16_supported() {
                        row["dot_backend_note"] = ONEDNN_BF16_FALL_BACK.into();
                    }
                }
                row["update_ms"] = round(t_cand * 1e3, 3).into();
                row["eigen_update_ms"] = round(t_base * 1e3, 3).into();
                row["update_speedup_over_eigen"] = round(t_base / t_cand, 3).into();
                row["matmuls_alone_ms"] = round(m_cand * 1e3, 3).into();
                row["eigen_matmuls_alone_ms"] = round(m_base * 1e3, 3).into();
                row["matmuls_gflops_per_s"] = round(roofline.matmul_flops / m_cand / 1e9, 1).into();
                row["eigen_matmuls_gflops_per_s"] = round(base_roofline.matmul_flops / m_base / 1e9, 1).into();
                row["update_gflops_per_s"] = round(roofline.flops / t_cand / 1e9, 1).into();
                if let Some(peak) = f32_peak_gflops_per_s() {
                    row["matmuls_fraction_of_f32_peak"] = round(roofline.matmul_flops / m_cand / 1e9 / peak, 3).into();
                }
                rows.push(row);
            }
        }
    }
    Ok(
        serde_json::json!({"bench": "backends", "plugin": client.plugin_path().file_name().map(|n| n.to_string_lossy().to_string()),
        "iters": iters, "tolerance": TOLERANCE,
        "f32_peak_gflops_per_s": f32_peak_gflops_per_s().map(|p| round(p, 1)),
        "f32_peak_assumes": format!("logical CPUs (as cores, no SMT) x 2 FMA units x {} f32 lanes x 2 FLOPs x the clock in /proc/cpuinfo", f32_lanes()),
        "cpu": graphs::cpu::describe(),
        "baseline": "eigen at f32 (the default): every row's eigen_* figures and speedup", "rows": rows}),
    )
}
