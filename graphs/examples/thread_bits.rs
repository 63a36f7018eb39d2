//! Which dots give other bits at another XLA thread count: each matmul form, (k, m) x (k, n)
//! ("tn", every weight gradient's), (m, k) x (k, n) ("nn") and (m, k) x (n, k) ("nt"), compiled
//! alone over a grid of [m, n] result shapes with k = 256 (the batch), run once on fixed inputs,
//! its result hashed. Run it at two counts and compare the lines; `--traced` lowers every dot as
//! traced instead of with the default `DotForms` (docs/reproducing.md has what it found: at
//! several shapes the traced "tn" form differs, the default lowering never does):
//!
//!     cargo build --release -p graphs --example thread_bits
//!     for n in 1 2 16; do PJRT_NPROC=$n target/release/examples/thread_bits --traced > tn$n; done
//!
//! `--seeds S` puts a seed axis of S in front (the trainer's batched dots).

use graphs::pjrt::Client;
use graphs::prims::{with_dot_forms, DotForms};
use graphs::{DType, Graph};

const K: usize = 256;
const ROWS: [usize; 10] = [3, 6, 11, 17, 27, 32, 64, 128, 256, 400];
const COLUMNS: [usize; 15] = [1, 3, 4, 6, 7, 8, 12, 16, 22, 24, 32, 64, 128, 256, 400];

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let forms = if args.iter().any(|a| a == "--traced") { DotForms::AS_TRACED } else { DotForms::default() };
    let seeds: Option<usize> = args.iter().position(|a| a == "--seeds").map(|i| args[i + 1].parse().unwrap());
    let c = Client::cpu().unwrap();
    let mut state = 1u32;
    let mut uniform = |n: usize| -> Vec<f32> {
        (0..n)
            .map(|_| {
                state = state.wrapping_mul(1664525).wrapping_add(1013904223);
                (state >> 8) as f32 / (1u32 << 24) as f32 - 0.5
            })
            .collect()
    };
    for form in ["tn", "nn", "nt"] {
        for m in ROWS {
            for n in COLUMNS {
                let (a, b) = match form {
                    "tn" => (vec![K, m], vec![K, n]),
                    "nn" => (vec![m, K], vec![K, n]),
                    _ => (vec![m, K], vec![n, K]),
                };
                let lead: Vec<usize> = seeds.into_iter().collect();
                let (a, b) = ([lead.clone(), a].concat(), [lead.clone(), b].concat());
                let g = Graph::new();
                let (x, y) = (g.input(DType::F32, &a), g.input(DType::F32, &b));
                let (batch, last) = (if lead.is_empty() { vec![] } else { vec![0] }, a.len() - 1);
                let (lhs_contract, rhs_contract) = match form {
                    "tn" => (last - 1, last - 1),
                    "nn" => (last, last - 1),
                    _ => (last, last),
                };
                let out = x.dot_general(&y, &batch, &batch, &[lhs_contract], &[rhs_contract]);
                let exe = with_dot_forms(forms, || graphs::jit::compile(&c, &g, &[out], &[])).unwrap();
                let (bx, by) = (
                    c.buffer(&uniform(a.iter().product()), &a).unwrap(),
                    c.buffer(&uniform(b.iter().product()), &b).unwrap(),
                );
                let result: Vec<f32> = exe.execute_borrowed(&[&bx, &by]).unwrap()[0].to_host().unwrap();
                let hash = result
                    .iter()
                    .fold(0xcbf29ce484222325u64, |h, x| (h ^ x.to_bits() as u64).wrapping_mul(0x100000001b3));
                println!("{form} [{m}, {n}] {hash:016x}");
            }
        }
    }
}
