//! Times one MLP training step's matmuls (forward and VJP, a [256, 256] ReLU MLP on a batch of
//! 256, as SAC's critic) under XLA's dot and the onednn backend, each at f32 and bf16 operands
//! (f32 accumulation), S = 1 and 5, interleaved so that load on a shared machine hits all four
//! alike. Prints one line per case, each time also as a ratio to XLA's f32 (the default).
//!
//!     cargo run --release -p graphs --example dot_backends

use graphs::ops::{with_matmul_precision, MatmulPrecision};
use graphs::pjrt::{Client, DeviceBuffer};
use graphs::prims::{with_dot_backend, DotBackend};
use graphs::{value_and_grad, DType, Graph, Tree};
use std::time::Instant;

fn program(
    c: &Client,
    backend: DotBackend,
    precision: MatmulPrecision,
    seeds: usize,
    sizes: &[usize],
    batch: usize,
) -> (graphs::pjrt::Executable, Vec<DeviceBuffer>) {
    let g = Graph::new();
    let x = g.input(DType::F32, &[seeds, batch, sizes[0]]);
    let mut params = Tree::new();
    let mut inputs = vec![c.buffer(&vec![0.1f32; seeds * batch * sizes[0]], &[seeds, batch, sizes[0]]).unwrap()];
    for (i, w) in sizes.windows(2).enumerate() {
        params.insert(format!("w{i}"), g.input(DType::F32, &[seeds, w[0], w[1]]));
        let data: Vec<f32> = (0..seeds * w[0] * w[1]).map(|j| ((j % 17) as f32 - 8.0) / (8.0 * w[0] as f32)).collect();
        inputs.push(c.buffer(&data, &[seeds, w[0], w[1]]).unwrap());
    }
    // The precision applies where dots are traced: the forward pass and its VJP.
    let (loss, grads) = with_matmul_precision(precision, || {
        let mut h = x.clone();
        for i in 0..sizes.len() - 1 {
            h = h.matmul(params.get(&format!("w{i}")).unwrap());
            if i + 2 < sizes.len() {
                h = h.relu();
            }
        }
        value_and_grad(&h.sum_all(), &params)
    });
    let mut outs = vec![loss];
    outs.extend(grads.values().cloned());
    let exe = with_dot_backend(backend, || graphs::jit::compile(c, &g, &outs, &[])).unwrap();
    (exe, inputs)
}

fn main() {
    let c = Client::cpu().unwrap();
    c.enable_onednn_dots().unwrap();
    let reps = 200;
    for (name, sizes) in [
        ("SAC critic 23-256-256-1", vec![23, 256, 256, 1]),
        ("TD3 critic 23-400-300-1", vec![23, 400, 300, 1]),
        ("hidden 256x256 only", vec![256, 256, 256]),
    ] {
        for seeds in [1, 5] {
            let cases = [
                ("xla f32", DotBackend::Xla, MatmulPrecision::F32),
                ("onednn f32", DotBackend::OneDnn, MatmulPrecision::F32),
                ("xla bf16", DotBackend::Xla, MatmulPrecision::Bf16),
                ("onednn bf16", DotBackend::OneDnn, MatmulPrecision::Bf16),
            ];
            let progs: Vec<_> = cases.iter().map(|&(_, b, p)| program(&c, b, p, seeds, &sizes, 256)).collect();
            let mut best = [f64::INFINITY; 4];
            for _ in 0..5 {
                for (i, (exe, inputs)) in progs.iter().enumerate() {
                    let refs: Vec<&DeviceBuffer> = inputs.iter().collect();
                    exe.execute_borrowed(&refs).unwrap();
                    let t = Instant::now();
                    for _ in 0..reps {
                        exe.execute_borrowed(&refs).unwrap();
                    }
                    best[i] = best[i].min(t.elapsed().as_secs_f64() / reps as f64 * 1e6);
                }
            }
            let shown: Vec<String> = cases
                .iter()
                .zip(&best)
                .map(|((label, _, _), us)| format!("{label} {us:.0} us ({:.2}x)", best[0] / us))
                .collect();
            println!("{name}, S={seeds}: {}", shown.join(", "));
        }
    }
}
