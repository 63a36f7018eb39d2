//! What XLA:CPU's f32 -> bf16 convert costs at a hidden layer's size, standing alone: 35
//! converts of f32[256, 256] in one program, against 35 f32 multiplies (the same memory traffic
//! plus half again) and against the same rounding done on the host by a plain loop. In SAC's
//! compiled bf16 update most roundings are not standalone: XLA fuses 47 of its 58 into the
//! elementwise pass that makes the operand, and only 11 run as converts of their own
//! (docs/benchmarks.md, "Rounding once").
//!
//! Fresh output buffers make glibc map and fault in new pages on every call, which costs more
//! than the work; run with the allocator told to keep its memory, as the update's own temporary
//! buffers are kept:
//!
//!     GLIBC_TUNABLES=glibc.malloc.mmap_threshold=67108864:glibc.malloc.trim_threshold=268435456 \
//!       cargo run --release -p graphs --example convert_cost

use graphs::pjrt::Client;
use graphs::{DType, Graph, Tensor};
use std::time::Instant;

const N: usize = 35;

/// Round-to-nearest-even f32 -> bf16 bits, as XLA's convert (NaN aside).
fn to_bf16(x: &[f32], out: &mut [u16]) {
    for (o, v) in out.iter_mut().zip(x) {
        let u = v.to_bits();
        *o = ((u + 0x7fff + ((u >> 16) & 1)) >> 16) as u16;
    }
}

fn main() {
    let c = Client::cpu().unwrap();
    let build = |convert: bool| {
        let g = Graph::new();
        let ins: Vec<Tensor> = (0..N).map(|_| g.input(DType::F32, &[256, 256])).collect();
        let outs: Vec<Tensor> = ins.iter().map(|x| if convert { x.convert(DType::BF16) } else { x * 2.0 }).collect();
        graphs::jit::compile(&c, &g, &outs, &[]).unwrap()
    };
    let programs = [build(true), build(false)];
    let host: Vec<f32> = (0..65536).map(|i| i as f32 * 1e-3).collect();
    let bufs: Vec<_> = (0..N).map(|_| c.buffer(&host, &[256, 256]).unwrap()).collect();
    let refs: Vec<_> = bufs.iter().collect();
    let mut rounded = vec![0u16; 65536];
    let mut best = [f64::MAX; 3];
    // Interleaved rounds, best of each, so that machine noise hits all three alike.
    for _ in 0..7 {
        for (k, p) in programs.iter().enumerate() {
            let t = Instant::now();
            for _ in 0..100 {
                p.execute_borrowed(&refs).unwrap();
            }
            best[k] = best[k].min(t.elapsed().as_secs_f64() / 100.0 / N as f64 * 1e6);
        }
        let t = Instant::now();
        for _ in 0..100 {
            to_bf16(std::hint::black_box(&host), &mut rounded);
            std::hint::black_box(&rounded);
        }
        best[2] = best[2].min(t.elapsed().as_secs_f64() / 100.0 * 1e6);
    }
    println!(
        "per f32[256, 256]: XLA convert to bf16 {:.1} us, XLA multiply {:.1} us, host rounding loop {:.1} us",
        best[0], best[1], best[2]
    );
}
