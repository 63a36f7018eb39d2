//! Donation-overhead benchmark: `n` f32[4] buffers, input k donated to output k = input k *
//! 0.999, chained call to call. It measures the per-call cost of our PJRT layer plus the plugin's
//! dispatch; the arithmetic is negligible. The program is the one of pjrt-stablehlo.md §2, here
//! traced and lowered by `graphs` (the C driver there measured 77 µs on P1, 94 µs on P2 for 150
//! buffers).

use anyhow::{ensure, Result};
use graphs::pjrt::{Arg, Client, DeviceBuffer};
use graphs::{DType, Graph, Tensor};
use std::time::Instant;

/// Mean µs per call of `calls` chained executions donating all `n_buffers` inputs, after
/// `max(10, calls / 10)` warm-up calls. Fails if the chained result is numerically wrong.
pub fn bench_donated_chain(client: &Client, n_buffers: usize, calls: usize) -> Result<f64> {
    ensure!(n_buffers > 0 && calls > 0, "bench_donated_chain needs n_buffers > 0 and calls > 0");
    let g = Graph::new();
    let outs: Vec<Tensor> = (0..n_buffers).map(|_| g.input(DType::F32, &[4]) * 0.999).collect();
    let aliases: Vec<(usize, usize)> = (0..n_buffers).map(|k| (k, k)).collect();
    let exe = graphs::jit::compile(client, &g, &outs, &aliases)?;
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

#[cfg(test)]
mod tests {
    #[test]
    fn donated_chain_runs_and_checks_its_result() {
        let us = super::bench_donated_chain(&graphs::pjrt::Client::cpu().unwrap(), 8, 50).unwrap();
        assert!(us > 0.0 && us.is_finite());
    }
}
