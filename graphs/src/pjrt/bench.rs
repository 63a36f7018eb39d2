//! Donation-overhead benchmark: `n` f32[4] buffers, each aliased input k -> output k, chained
//! call to call. Measures the per-call cost of the Rust layer plus the plugin's dispatch; the
//! arithmetic is negligible. The program is the `gen_alias.py` one of pjrt-stablehlo.md §2
//! (`out_k = in_k * 0.999`), where the C driver measured 77 µs (P1) and 94 µs (P2) for 150 buffers.
//! The executable itself lives in `mod.rs`.

use std::fmt::Write as _;
use std::time::Instant;

use anyhow::{ensure, Result};

use super::{Arg, Client, DeviceBuffer};
use crate::aval::{Aval, DType};

/// StableHLO text of `main(in_0..in_{n-1}: f32[4]) -> (in_k * 0.999)_k`, every input carrying
/// `tf.aliasing_output = k`, so output k reuses input k's memory (doc §2).
pub fn donated_chain_mlir(n_buffers: usize) -> String {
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

/// Mean µs per call of `calls` chained executions of [`donated_chain_mlir`]`(n_buffers)`, each
/// donating all `n_buffers` inputs, after `max(10, calls / 10)` warm-up calls. Fails if the
/// chained result is numerically wrong.
pub fn bench_donated_chain(client: &Client, n_buffers: usize, calls: usize) -> Result<f64> {
    ensure!(n_buffers > 0 && calls > 0, "bench_donated_chain needs n_buffers > 0 and calls > 0");
    let aval = Aval::new(DType::F32, &[4]);
    let avals = vec![aval; n_buffers];
    let donated: Vec<usize> = (0..n_buffers).collect();
    let exe = client.compile(&donated_chain_mlir(n_buffers), &avals, &avals, &donated)?;
    let mut bufs: Vec<DeviceBuffer> =
        (0..n_buffers).map(|_| client.buffer(&[1.0f32; 4], &[4])).collect::<Result<_>>()?;
    let step = |bufs: Vec<DeviceBuffer>| exe.execute(bufs.into_iter().map(Arg::Donated).collect());
    let warm = (calls / 10).max(10);
    for _ in 0..warm {
        bufs = step(bufs)?;
    }
    let t0 = Instant::now();
    for _ in 0..calls {
        bufs = step(bufs)?;
    }
    let us = t0.elapsed().as_secs_f64() * 1e6 / calls as f64;
    let want = 0.999f64.powi((warm + calls) as i32);
    let got = bufs[n_buffers - 1].to_host::<f32>()?[0] as f64;
    ensure!((got - want).abs() <= 1e-3 * want.max(1e-3), "chained result {got}, expected {want}");
    Ok(us)
}
