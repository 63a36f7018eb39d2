//! The host-folded init program (`graphs/src/fold.rs`, `jit::run_init`) against the same graph
//! compiled whole: bit for bit on every output, with only the float part left to XLA.

mod common;
use common::{client, Host};
use graphs::jit::{compile, run_init};
use graphs::nn::Mlp;
use graphs::pytree;
use graphs::random::{self, key_words};
use graphs::{DType, Graph, Tensor, Tree};

/// An init-like program over a key `[3, 2]` (three seeds): an MLP's parameters, normals, split
/// keys, and every u32 op and layout the fold evaluates, each reaching an output.
fn init_like(g: &Graph, key: &Tensor) -> Vec<Tensor> {
    let keys = random::split(key, 3); // [3, 3, 2]
    let k = |i: usize| keys.slice_axis(1, i, i + 1).reshape(&[3, 2]);
    let mlp = Mlp::init(&k(0), &[5, 7, 3], DType::F32);
    let normal = random::normal(&k(1), &[4, 6], DType::F32);
    let bits = random::bits(&k(2), &[4, 6]); // [3, 4, 6] u32
    let u32c = |v: i64| g.scalar_int(v, DType::U32);
    let mixed = (&bits - &u32c(7)) * &u32c(0x9E37_79B9);
    let mixed = mixed.and(&u32c(0xFFFF_00FF)).not().maximum(&bits).minimum(&mixed);
    let turned = mixed.transpose(&[2, 0, 1]); // [6, 3, 4]
    let strided = turned.slice(&[1, 0, 0], &[6, 3, 4], &[2, 1, 3]); // [3, 3, 2]
    let joined = g.concatenate(&[&strided, &keys], 2); // [3, 3, 4]
    let spread = joined.slice_axis(1, 0, 1).broadcast_in_dim(&[3, 5, 4], &[0, 1, 2]);
    let as_float = spread.shift_right_logical(&u32c(9)).or(&u32c(0x3F80_0000)).bitcast(DType::F32) - 1.0;
    let mut outs: Vec<Tensor> = pytree::into_leaves(mlp);
    outs.extend([normal, bits, joined, as_float, key.clone(), g.zeros(DType::F32, &[2, 2])]);
    outs
}

#[test]
fn a_folded_init_gives_bitwise_the_outputs_of_the_whole_program() {
    let c = client();
    let w: Vec<f64> = [5u64, 6, 7].iter().flat_map(|&s| key_words(s)).map(f64::from).collect();
    let key = Host::new(DType::U32, &[3, 2], w).to_device(&c);

    let g = Graph::new();
    let k = g.input(DType::U32, &[3, 2]);
    let outs = init_like(&g, &k);
    let whole = compile(&c, &g, &outs, &[]).unwrap().execute_borrowed(&[&key]).unwrap();

    let named =
        |outs: Vec<Tensor>| Tree::from_pairs(outs.into_iter().enumerate().map(|(i, t)| (format!("o{i:02}"), t)));
    let folded = run_init(&c, &[&key], |g, k| named(init_like(g, &k[0]))).unwrap();
    assert_eq!(folded.len(), whole.len());
    for (i, (a, b)) in folded.values().zip(&whole).enumerate() {
        assert_eq!(a.aval(), b.aval(), "output {i}");
        assert_eq!(a.to_host_bytes().unwrap(), b.to_host_bytes().unwrap(), "output {i} ({}) differs", a.aval());
    }
}

#[test]
fn the_fold_leaves_xla_only_the_float_part() {
    let g = Graph::new();
    let k = g.input(DType::U32, &[3, 2]);
    let outs = init_like(&g, &k);
    let vars: Vec<_> = outs.iter().map(Tensor::var).collect();
    let cut = graphs::fold::fold(&g, vec![(k.var(), vec![1, 2, 3, 4, 5, 6])], &vars).unwrap();
    let inputs: Vec<_> = cut.values.iter().map(|(v, _)| *v).collect();
    for (v, x) in &cut.values {
        assert_eq!(x.len(), g.aval(*v).numel(), "a cut value holds its variable's elements");
        assert_eq!(g.aval(*v).dtype, DType::U32);
    }
    let module = graphs::lower::lower_module_at(&g, &inputs, &outs, &[]).unwrap();
    for op in ["xor", "shift_left", "iota", "concatenate", "transpose"] {
        assert!(!module.contains(&format!("stablehlo.{op}")), "{op} is left to XLA:\n{module}");
    }
    let whole = graphs::lower::lower_module(&g, &outs, &[]).unwrap();
    assert!(module.len() * 10 < whole.len(), "folded {} chars against {} whole", module.len(), whole.len());
}
