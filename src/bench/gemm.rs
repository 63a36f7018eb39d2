//! The reference GEMM of issue 36: each distinct dot of an update, timed alone on this core by
//! every f32 GEMM at hand — XLA's own dot, oneDNN's matmul (the custom call, taking every dot of
//! a form it has) and, given a Python with numpy, OpenBLAS's sgemm (`gemm_reference.py`)
//! — and the fastest of them per dot, summed over the update: the time the update's matmuls
//! would take if each ran at the best speed this core reaches on its shape. The loop's fraction
//! of that roofline is what the targets are stated in.

use super::{filled, time_per_call};
use anyhow::{Context, Result};
use graphs::lower::live_eqn_indices;
use graphs::pjrt::{Client, DeviceBuffer};
use graphs::primitive::Prim;
use graphs::prims::DotBackend;
use graphs::{Aval, Graph, Tensor};
use std::path::Path;

/// One distinct dot of a program: its operands, its dimension numbers, and how often it occurs.
#[derive(Clone, Debug)]
pub struct Dot {
    prim: Prim,
    lhs: Aval,
    rhs: Aval,
    pub count: usize,
    /// FLOPs of one occurrence (2 per multiply-add).
    pub flops: f64,
}

/// The distinct dot_generals `outputs` depend on, with their counts, in first-use order.
pub fn distinct_dots(graph: &Graph, outputs: &[Tensor]) -> Vec<Dot> {
    let eqns = graph.eqns();
    let mut dots: Vec<Dot> = vec![];
    for i in live_eqn_indices(graph, outputs) {
        let e = &eqns[i];
        let Prim::DotGeneral { lhs_contract, .. } = &e.prim else { continue };
        let (lhs, rhs) = (graph.aval(e.ins[0]), graph.aval(e.ins[1]));
        let k: usize = lhs_contract.iter().map(|&a| lhs.shape[a]).product();
        let flops = 2.0 * graph.aval(e.out).numel() as f64 * k as f64;
        match dots.iter_mut().find(|d| d.prim == e.prim && d.lhs == lhs && d.rhs == rhs) {
            Some(d) => d.count += 1,
            None => dots.push(Dot { prim: e.prim.clone(), lhs, rhs, count: 1, flops }),
        }
    }
    dots
}

/// Seconds per dot of each of `dots` on `backend`: each compiled alone, repeated on operands of
/// its own copies so that one call does about half a millisecond of work (the call's fixed cost,
/// some microseconds, is then a small part), timed as the best of three rounds of about 20 ms.
fn time_dots(client: &Client, dots: &[Dot], backend: DotBackend) -> Result<Vec<f64>> {
    dots.iter()
        .map(|d| {
            // Copies at about 30 GFLOP/s to reach half a millisecond, at most 32.
            let copies = ((0.5e-3 * 30e9 / d.flops).ceil() as usize).clamp(1, 32);
            let g = Graph::new();
            let mut outs = vec![];
            for _ in 0..copies {
                let (l, r) = (g.input_aval(&d.lhs), g.input_aval(&d.rhs));
                outs.push(d.prim.clone().bind(&g, &[&l, &r]));
            }
            // As traced: the reference is the GEMM alone, without the transposes the trainer's
            // lowering adds to keep its bits thread-invariant (`DotForms::thread_invariant`).
            let exe = graphs::prims::with_dot_forms(graphs::prims::DotForms::AS_TRACED, || {
                graphs::prims::with_dot_backend(backend, || {
                    graphs::prims::with_onednn_every_dot(|| graphs::jit::compile(client, &g, &outs, &[]))
                })
            })?;
            let inputs: Vec<DeviceBuffer> =
                g.inputs().iter().map(|v| filled(client, &g.aval(*v), 0.01)).collect::<Result<_>>()?;
            let refs: Vec<&DeviceBuffer> = inputs.iter().collect();
            // Rounds of about 20 ms at the speed of a first call (thin dots run far below 30 GFLOP/s).
            let first = time_per_call(1, 1, || exe.execute_borrowed(&refs).map(drop))?;
            let iters = ((0.02 / first) as usize).clamp(3, 100);
            let mut best = f64::MAX;
            for _ in 0..3 {
                best = best.min(time_per_call(0, iters, || exe.execute_borrowed(&refs).map(drop))?);
            }
            Ok(best / copies as f64)
        })
        .collect()
}

/// The numpy side of the OpenBLAS reference, run with `python -c`.
const OPENBLAS_REFERENCE: &str = include_str!("gemm_reference.py");

/// Seconds per dot of each of `dots` in OpenBLAS's sgemm through numpy on `python`, on one
/// thread.
fn time_dots_openblas(python: &Path, dots: &[Dot]) -> Result<Vec<f64>> {
    let spec: Vec<serde_json::Value> = dots
        .iter()
        .map(|d| {
            let Prim::DotGeneral { lhs_batch, rhs_batch, lhs_contract, rhs_contract } = &d.prim else {
                unreachable!("distinct_dots keeps dot_generals only")
            };
            serde_json::json!({"lhs": d.lhs.shape, "rhs": d.rhs.shape, "lhs_batch": lhs_batch, "rhs_batch": rhs_batch,
                "lhs_contract": lhs_contract, "rhs_contract": rhs_contract, "flops": d.flops})
        })
        .collect();
    let out = std::process::Command::new(python)
        .args(["-c", OPENBLAS_REFERENCE])
        .arg(serde_json::to_string(&spec)?)
        .env("OPENBLAS_NUM_THREADS", "1")
        .env("OMP_NUM_THREADS", "1")
        .output()
        .with_context(|| format!("bench: running the OpenBLAS reference with {}", python.display()))?;
    anyhow::ensure!(
        out.status.success(),
        "bench: the OpenBLAS reference (numpy on {}) failed: {}",
        python.display(),
        String::from_utf8_lossy(&out.stderr).trim()
    );
    let seconds: Vec<f64> = serde_json::from_slice(&out.stdout).context("bench: the OpenBLAS reference's output")?;
    anyhow::ensure!(
        seconds.len() == dots.len(),
        "bench: the OpenBLAS reference timed {} of {} dots",
        seconds.len(),
        dots.len()
    );
    Ok(seconds)
}

/// The reference GEMM's figures for `dots`: per library the seconds of all the update's dots,
/// the best per dot summed, and a row per distinct dot.
pub struct Reference {
    /// Seconds of the update's dots at the best library per dot.
    pub best_s: f64,
    /// FLOPs of the update's dots (counts included).
    pub flops: f64,
    pub json: serde_json::Value,
}

/// Times `dots` on XLA's dot, on oneDNN (when it loads) and on OpenBLAS (when `python` is
/// given) in this process and core, and takes the best per dot.
pub fn reference(client: &Client, dots: &[Dot], python: Option<&Path>) -> Result<Reference> {
    let mut libraries: Vec<(&str, Vec<f64>)> = vec![("xla", time_dots(client, dots, DotBackend::Xla)?)];
    match client.enable_onednn_dots() {
        Ok(()) => libraries.push(("onednn", time_dots(client, dots, DotBackend::OneDnn)?)),
        Err(e) => eprintln!("bench: the reference GEMM leaves oneDNN out: {e:#}"),
    }
    if let Some(python) = python {
        libraries.push(("openblas", time_dots_openblas(python, dots)?));
    }
    let total = |secs: &[f64]| dots.iter().zip(secs).map(|(d, s)| d.count as f64 * s).sum::<f64>();
    let best: Vec<(usize, f64)> = (0..dots.len())
        .map(|i| (0..libraries.len()).map(|l| (l, libraries[l].1[i])).min_by(|a, b| a.1.total_cmp(&b.1)))
        .collect::<Option<_>>()
        .expect("XLA is always timed");
    let best_s: f64 = dots.iter().zip(&best).map(|(d, (_, s))| d.count as f64 * s).sum();
    let flops: f64 = dots.iter().map(|d| d.count as f64 * d.flops).sum();
    let rows: Vec<serde_json::Value> = dots
        .iter()
        .zip(&best)
        .enumerate()
        .map(|(i, (d, (l, _)))| {
            let mut row = serde_json::json!({"lhs": d.lhs.shape, "rhs": d.rhs.shape, "dims": format!("{:?}", d.prim),
                "count": d.count, "best": libraries[*l].0});
            for (name, secs) in &libraries {
                row[format!("{name}_gflops_per_s")] = super::round(d.flops / secs[i] / 1e9, 1).into();
            }
            row
        })
        .collect();
    let mut json = serde_json::json!({"dots": rows, "best_ms": super::round(best_s * 1e3, 3),
        "best_gflops_per_s": super::round(flops / best_s / 1e9, 1)});
    for (name, secs) in &libraries {
        json[format!("{name}_ms")] = super::round(total(secs) * 1e3, 3).into();
    }
    Ok(Reference { best_s, flops, json })
}

#[cfg(test)]
mod tests {
    use graphs::Graph;

    /// Two dots of one shape and form and one of another: two distinct dots, counted, each
    /// timed on every library (OpenBLAS through the numpy that `scripts/setup` installs), the
    /// best per dot no slower than any library's.
    #[test]
    fn the_reference_times_each_distinct_dot_on_every_library() {
        let g = Graph::new();
        let (x, w, v) = (
            g.input(graphs::DType::F32, &[64, 48]),
            g.input(graphs::DType::F32, &[48, 32]),
            g.input(graphs::DType::F32, &[64, 32]),
        );
        let dots = super::distinct_dots(&g, &[x.matmul(&w), x.matmul(&w).relu(), x.transpose(&[1, 0]).matmul(&v)]);
        assert_eq!(dots.iter().map(|d| d.count).collect::<Vec<_>>(), [2, 1], "{dots:?}");
        assert_eq!(dots[0].flops, 2.0 * 64.0 * 48.0 * 32.0);
        let client = graphs::pjrt::Client::cpu().unwrap();
        let r = super::reference(&client, &dots, Some(&envs::gym::python())).unwrap();
        let rows = r.json["dots"].as_array().unwrap();
        assert_eq!(rows.len(), 2);
        for row in rows {
            for lib in ["xla", "onednn", "openblas"] {
                let gflops = row[format!("{lib}_gflops_per_s")].as_f64().unwrap_or_else(|| panic!("{lib}: {row}"));
                assert!(gflops > 0.0 && gflops.is_finite(), "{lib}: {row}");
            }
        }
        for lib in ["xla", "onednn", "openblas"] {
            assert!(r.best_s * 1e3 <= r.json[format!("{lib}_ms")].as_f64().unwrap() + 1e-3, "{}", r.json);
        }
        assert_eq!(r.flops, 3.0 * 2.0 * 64.0 * 48.0 * 32.0);
    }
}
