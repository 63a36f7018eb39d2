//! End-to-end checks of the library as a trainer uses it: PRNG, MLP + Adam fitting a
//! regression, Adam and Polyak against hand computation, donated state over many steps, the
//! seed axis, and trace-time errors.

mod common;
use common::{client, run, Host};
use graphs::jit::StepProgram;
use graphs::nn::Mlp;
use graphs::optim::{polyak, Adam};
use graphs::pytree::Pytree;
use graphs::random::{self, key_words, threefry2x32_host};
use graphs::{grad, Aval, DType, Graph, Tree};

fn key_host(seed: u64) -> Host {
    let w = key_words(seed);
    Host::new(DType::U32, &[2], vec![w[0] as f64, w[1] as f64])
}

#[test]
fn threefry_on_device_matches_the_host_reference() {
    let c = client();
    let n = 64;
    let out = run(&c, &[key_host(42)], |_, k| vec![random::bits(&k[0], &[n])]);
    let want: Vec<f64> = (0..n as u32).map(|i| threefry2x32_host(key_words(42), [i, 0])[0] as f64).collect();
    assert_eq!(out[0].data, want);
}

#[test]
fn uniform_and_normal_have_the_right_moments_and_split_keys_differ() {
    let c = client();
    let n = 100_000;
    let out = run(&c, &[key_host(7)], |_, k| {
        vec![
            random::uniform(&random::split_at(&k[0], 2, 0), &[n], DType::F32),
            random::normal(&random::split_at(&k[0], 2, 1), &[n], DType::F32),
        ]
    });
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let var = |v: &[f64]| {
        let m = mean(v);
        v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / v.len() as f64
    };
    let (u, z) = (&out[0].data, &out[1].data);
    assert!(u.iter().all(|&x| (0.0..1.0).contains(&x)));
    // Standard errors: uniform mean 0.0009, normal mean 0.0032; bounds at about 5 sigma.
    assert!((mean(u) - 0.5).abs() < 0.005, "uniform mean {}", mean(u));
    assert!((var(u) - 1.0 / 12.0).abs() < 0.002, "uniform var {}", var(u));
    assert!(mean(z).abs() < 0.016, "normal mean {}", mean(z));
    assert!((var(z) - 1.0).abs() < 0.03, "normal var {}", var(z));
    let frac_2sigma = z.iter().filter(|x| x.abs() > 2.0).count() as f64 / n as f64;
    assert!((frac_2sigma - 0.0455).abs() < 0.005, "P(|z| > 2) = {frac_2sigma}");
}

#[test]
fn a_batch_of_keys_draws_what_each_key_draws_alone() {
    let c = client();
    let keys = Host::new(DType::U32, &[3, 2], (0..3u64).flat_map(|s| key_words(s + 10)).map(|w| w as f64).collect());
    let batched = run(&c, &[keys], |_, k| vec![random::normal(&k[0], &[5], DType::F64)]).remove(0);
    for s in 0..3 {
        let alone = run(&c, &[key_host(s + 10)], |_, k| vec![random::normal(&k[0], &[5], DType::F64)]).remove(0);
        assert_eq!(&batched.data[s as usize * 5..(s as usize + 1) * 5], &alone.data[..]);
    }
}

#[test]
fn adam_and_polyak_match_hand_computation_for_two_steps() {
    let c = client();
    let p0 = Host::new(DType::F64, &[2], vec![1.0, -2.0]);
    let out = run(&c, &[p0], |g, x| {
        // loss = sum(p^2): grad = 2p. Two Adam steps with lr 0.1, then Polyak tau 0.5 toward 0.
        let adam = Adam::new(0.1);
        let mut p = Tree::new();
        p.insert("w", x[0].clone());
        let mut m = p.map(|_, t| g.zeros(t.dtype(), t.shape()));
        let mut v = m.clone();
        let mut t = g.scalar(0.0, DType::F64);
        for _ in 0..2 {
            let loss = p.get("w").unwrap().square().sum_all();
            let gw = grad(&loss, &[p.get("w").unwrap()]).remove(0);
            let mut gr = Tree::new();
            gr.insert("w", gw);
            let (p2, m2, v2, t2) = adam.step(&p, &gr, &m, &v, &t).unwrap();
            (p, m, v, t) = (p2, m2, v2, t2);
        }
        let zeros = p.map(|_, t| g.zeros(t.dtype(), t.shape()));
        let avg = polyak(&zeros, &p, 0.5).unwrap();
        vec![p.get("w").unwrap().clone(), avg.get("w").unwrap().clone()]
    });
    // By hand, per element, PyTorch's formulas in f64.
    let (b1, b2, eps, lr) = (0.9f64, 0.999f64, 1e-8, 0.1);
    for (i, &p_init) in [1.0f64, -2.0].iter().enumerate() {
        let (mut p, mut m, mut v) = (p_init, 0.0, 0.0);
        for t in 1..=2 {
            let g = 2.0 * p;
            m = b1 * m + (1.0 - b1) * g;
            v = b2 * v + (1.0 - b2) * g * g;
            let bc1 = 1.0 - b1.powi(t);
            let bc2 = 1.0 - b2.powi(t);
            p -= (lr / bc1) * m / (v.sqrt() / bc2.sqrt() + eps);
        }
        assert!((out[0].data[i] - p).abs() < 1e-12, "adam: {} vs {p}", out[0].data[i]);
        assert!((out[1].data[i] - 0.5 * p).abs() < 1e-12, "polyak: {} vs {}", out[1].data[i], 0.5 * p);
    }
    // The first step of Adam moves each weight by about lr against its gradient's sign.
    assert!((out[0].data[0] - (1.0 - 0.2)).abs() < 0.01);
}

/// The state of the trainer in miniature below: an MLP and its Adam state.
#[derive(Clone)]
struct Fit<T> {
    params: Mlp<T>,
    m: Mlp<T>,
    v: Mlp<T>,
    /// Adam's step count, a scalar.
    t: T,
}

impl<T> Pytree<T> for Fit<T> {
    type With<U> = Fit<U>;
    fn map_ref<'a, U>(&'a self, f: &mut dyn FnMut(&'a T) -> U) -> Fit<U> {
        Fit { params: self.params.map_ref(f), m: self.m.map_ref(f), v: self.v.map_ref(f), t: f(&self.t) }
    }
    fn map_owned<U>(self, f: &mut dyn FnMut(T) -> U) -> Fit<U> {
        Fit { params: self.params.map_owned(f), m: self.m.map_owned(f), v: self.v.map_owned(f), t: f(self.t) }
    }
    fn leaf_names(&self, prefix: &str, out: &mut Vec<String>) {
        self.params.leaf_names(&format!("{prefix}params"), out);
        self.m.leaf_names(&format!("{prefix}m"), out);
        self.v.leaf_names(&format!("{prefix}v"), out);
        out.push(format!("{prefix}t"));
    }
}

/// The regression's inputs and targets, a step program's extra inputs.
struct Samples<T> {
    x: T,
    y: T,
}

graphs::pytree_struct!(Samples { leaf x: "x", leaf y: "y" });

/// A trainer in miniature: an MLP fitted with Adam as a step program over a typed state, the
/// whole state donated every step.
#[test]
fn mlp_with_adam_fits_a_regression_and_donated_state_does_not_leak() {
    let c = client();
    let (n, sizes) = (128usize, [1usize, 32, 32, 1]);
    let kbuf = key_host(3).to_device(&c);
    let state = graphs::jit::run_init(&c, &[&kbuf], |g, k| {
        let params = Mlp::init(&k[0], &sizes, DType::F32);
        let zeros = params.map_ref(&mut |p| g.zeros(p.dtype(), p.shape()));
        Fit { m: zeros.clone(), v: zeros, params, t: g.scalar(0.0, DType::F32) }
    })
    .unwrap();
    let avals = state.map_ref(&mut |b| b.aval().clone());
    assert_eq!(graphs::pytree::names(&avals)[..3], ["params.l0.w", "params.l0.b", "params.l1.w"]);
    let data = Samples { x: Aval::new(DType::F32, &[n, 1]), y: Aval::new(DType::F32, &[n, 1]) };
    let step = StepProgram::build(&c, &avals, &data, |_, s, xy| {
        let loss = (s.params.apply(&xy.x) - &xy.y).square().mean_all();
        let (_, grads) = graphs::value_and_grad(&loss, &s.params);
        let (params, m, v, t) = Adam::new(3e-3).step(&s.params, &grads, &s.m, &s.v, &s.t).unwrap();
        (Fit { params, m, v, t }, vec![loss])
    })
    .unwrap();
    let wrong = StepProgram::build(&c, &avals, &data, |_, mut s, _| {
        s.t = s.t.reshape(&[1]);
        (s, vec![])
    });
    let err = wrong.err().expect("a state of other avals is refused").to_string();
    assert!(err.contains("t:f32[1]"), "{err}");

    let xs: Vec<f32> = (0..n).map(|i| -2.0 + 4.0 * i as f32 / (n - 1) as f32).collect();
    let ys: Vec<f32> = xs.iter().map(|x| x.sin() + 0.3 * x).collect();
    let samples = Samples { x: c.buffer(&xs, &[n, 1]).unwrap(), y: c.buffer(&ys, &[n, 1]).unwrap() };
    let mut state = state;
    let mut first = None;
    let mut last = 0.0;
    let mut live_after_first = 0;
    for i in 0..1000 {
        let (next, mut out) = step.run(state, &samples).unwrap();
        let l = out.pop().unwrap().to_host::<f32>().unwrap()[0];
        first.get_or_insert(l);
        last = l;
        state = next;
        if i == 0 {
            live_after_first = c.live_buffers();
        }
        assert_eq!(c.live_buffers(), live_after_first, "step {i}: live buffers grew");
    }
    let first = first.unwrap();
    assert!(last < first / 100.0, "loss {first} -> {last}: less than a 100x drop");
}

#[test]
fn seed_axis_runs_independent_networks_in_one_program() {
    let c = client();
    let keys = Host::new(DType::U32, &[3, 2], (0..3u64).flat_map(key_words).map(|w| w as f64).collect());
    let x = Host::new(DType::F64, &[3, 4, 2], (0..24).map(|i| (i as f64 * 0.37).sin()).collect());
    let batched =
        run(&c, &[keys, x.clone()], |_, a| vec![Mlp::init(&a[0], &[2, 8, 1], DType::F64).apply(&a[1])]).remove(0);
    for s in 0..3u64 {
        let xs = Host::new(DType::F64, &[4, 2], x.data[s as usize * 8..(s as usize + 1) * 8].to_vec());
        let alone =
            run(&c, &[key_host(s), xs], |_, a| vec![Mlp::init(&a[0], &[2, 8, 1], DType::F64).apply(&a[1])]).remove(0);
        let got = &batched.data[s as usize * 4..(s as usize + 1) * 4];
        for (a, b) in got.iter().zip(&alone.data) {
            assert!((a - b).abs() < 1e-12, "seed {s}: {a} vs {b}");
        }
    }
}

#[test]
fn pytorch_default_init_bounds() {
    let c = client();
    let out = run(&c, &[key_host(1)], |_, k| {
        let p = Mlp::init(&k[0], &[16, 64], DType::F32);
        vec![p.layers[0].w.clone(), p.layers[0].b.clone()]
    });
    for h in &out {
        let max = h.data.iter().fold(0.0f64, |a, &x| a.max(x.abs()));
        assert!(max <= 0.25 && max > 0.2, "U(-1/sqrt(16), 1/sqrt(16)) max |x| = {max}");
    }
}

#[test]
fn trace_time_errors_name_the_op_and_the_shapes() {
    let g = Graph::new();
    let a = g.input(DType::F32, &[2, 3]);
    let b = g.input(DType::F32, &[4, 5]);
    let _ = (&a + &b).exp();
    let err = g.finish().unwrap_err().to_string();
    assert!(err.contains("add") && err.contains("[2, 3]") && err.contains("[4, 5]"), "{err}");

    let g = Graph::new();
    let a = g.input(DType::F32, &[2, 3]);
    let b = g.input(DType::F32, &[4, 5]);
    let _ = a.matmul(&b);
    let err = g.finish().unwrap_err().to_string();
    assert!(err.contains("dot_general") && err.contains("f32[2, 3]") && err.contains("f32[4, 5]"), "{err}");

    let g = Graph::new();
    let a = g.input(DType::I32, &[3]);
    let _ = a.exp();
    let err = g.finish().unwrap_err().to_string();
    assert!(err.contains("exp") && err.contains("float"), "{err}");

    // Lowering refuses a graph with an error instead of emitting bad text.
    let c = client();
    let g = Graph::new();
    let a = g.input(DType::F32, &[2]);
    let bad = a.reshape(&[3]);
    let err = graphs::jit::compile(&c, &g, &[bad], &[]).unwrap_err().to_string();
    assert!(err.contains("reshape") && err.contains("[3]"), "{err}");
}

#[test]
fn jit_compiles_once_per_signature() {
    use graphs::pjrt::Arg;
    let c = client();
    let mut f = graphs::jit::Jit::new("double", vec![], |_, x| vec![&x[0] * 2.0]);
    let a = c.buffer(&[1.0f32, 2.0], &[2]).unwrap();
    let b = c.buffer(&[3.0f32, 4.0, 5.0], &[3]).unwrap();
    let before = graphs::jit::compile_count();
    for _ in 0..3 {
        let out = f.call(&c, vec![Arg::Borrowed(&a)]).unwrap();
        assert_eq!(out[0].to_host::<f32>().unwrap(), [2.0, 4.0]);
    }
    assert_eq!(graphs::jit::compile_count() - before, 1);
    let out = f.call(&c, vec![Arg::Borrowed(&b)]).unwrap();
    assert_eq!(out[0].to_host::<f32>().unwrap(), [6.0, 8.0, 10.0]);
    assert_eq!(graphs::jit::compile_count() - before, 2);
}

#[test]
fn composites_match_their_closed_forms_and_value_and_grad_names_leaves() {
    let c = client();
    let xs = vec![-30.0, -1.5, -0.2, 0.0, 0.7, 2.5, 40.0];
    let x = Host::new(DType::F64, &[7], xs.clone());
    let out = run(&c, &[x], |_, t| {
        let x = &t[0];
        let mut p = Tree::new();
        p.insert("x", x.clone());
        let (_, g) = graphs::value_and_grad(&x.softplus().sum_all(), &p);
        vec![
            x.softplus(),
            graphs::nn::huber(x, 1.0),
            graphs::nn::logsumexp(&x.reshape(&[1, 7]), 1),
            x.mean_all(),
            g.get("x").unwrap().clone(),
        ]
    });
    for (i, &v) in xs.iter().enumerate() {
        let softplus = if v > 0.0 { v + (-v).exp().ln_1p() } else { v.exp().ln_1p() };
        assert!((out[0].data[i] - softplus).abs() < 1e-12, "softplus({v})");
        let huber = if v.abs() <= 1.0 { 0.5 * v * v } else { v.abs() - 0.5 };
        assert!((out[1].data[i] - huber).abs() < 1e-12, "huber({v})");
        // d softplus / dx = logistic(x)
        assert!((out[4].data[i] - 1.0 / (1.0 + (-v).exp())).abs() < 1e-12, "softplus'({v})");
    }
    let m = xs.iter().cloned().fold(f64::MIN, f64::max);
    let lse = m + xs.iter().map(|v| (v - m).exp()).sum::<f64>().ln();
    assert!((out[2].data[0] - lse).abs() < 1e-12);
    assert!((out[3].data[0] - xs.iter().sum::<f64>() / 7.0).abs() < 1e-12);
}

#[test]
fn per_executable_xla_options_work_and_an_unknown_one_is_a_clean_error() {
    let c = client();
    let g = Graph::new();
    let x = g.input(DType::F32, &[64, 64]);
    let y = x.matmul(&x).tanh();
    let plain = graphs::jit::compile(&c, &g, std::slice::from_ref(&y), &[]).unwrap();
    let single =
        graphs::jit::compile_with(&c, &g, std::slice::from_ref(&y), &[], &[("xla_cpu_multi_thread_eigen", false)])
            .unwrap();
    let data: Vec<f32> = (0..64 * 64).map(|i| ((i % 13) as f32 - 6.0) * 0.01).collect();
    let b = c.buffer(&data, &[64, 64]).unwrap();
    let a1 = plain.execute_borrowed(&[&b]).unwrap()[0].to_host::<f32>().unwrap();
    let a2 = single.execute_borrowed(&[&b]).unwrap()[0].to_host::<f32>().unwrap();
    assert_eq!(a1, a2);
    let err = graphs::jit::compile_with(&c, &g, &[y], &[], &[("xla_bogus_option", true)]).unwrap_err().to_string();
    assert!(err.contains("xla_bogus_option"), "{err}");
}

#[test]
fn a_clients_compile_options_reach_every_compile_with_their_types() {
    use graphs::pjrt::OptionValue;
    let c = client();
    let g = Graph::new();
    let x = g.input(DType::F32, &[32, 32]);
    let y = x.matmul(&x);
    let data: Vec<f32> = (0..32 * 32).map(|i| ((i % 11) as f32 - 5.0) * 0.02).collect();
    let b = c.buffer(&data, &[32, 32]).unwrap();
    let plain = graphs::jit::compile(&c, &g, std::slice::from_ref(&y), &[]).unwrap().execute_borrowed(&[&b]).unwrap()
        [0]
    .to_host::<f32>()
    .unwrap();
    // A string (a repeated enum in the flag syntax), an int and a bool, all accepted.
    let onednn = c.with_compile_options(vec![
        ("xla_cpu_use_onednn".into(), OptionValue::Bool(true)),
        ("xla_cpu_experimental_onednn_fusion_type".into(), OptionValue::Str("LIBRARY_FUSION_TYPE_DOT".into())),
        ("xla_cpu_prefer_vector_width".into(), OptionValue::Int(256)),
    ]);
    let out =
        graphs::jit::compile(&onednn, &g, std::slice::from_ref(&y), &[]).unwrap().execute_borrowed(&[&b]).unwrap()[0]
            .to_host::<f32>()
            .unwrap();
    for (p, q) in plain.iter().zip(&out) {
        assert!((p - q).abs() <= 1e-5 * (1.0 + p.abs()), "{p} vs {q}");
    }
    // The handle's options are sent: a bad value is refused by name, cleanly, and the original
    // handle is unaffected.
    let bad =
        c.with_compile_options(vec![("xla_cpu_experimental_xnn_fusion_type".into(), OptionValue::Str("dot".into()))]);
    let err = format!("{:#}", graphs::jit::compile(&bad, &g, std::slice::from_ref(&y), &[]).unwrap_err());
    assert!(err.contains("xla_cpu_experimental_xnn_fusion_type") && err.contains("not a valid enum value"), "{err}");
    assert!(graphs::jit::compile(&c, &g, &[y], &[]).is_ok());
    assert!(c.compile_options().is_empty() && bad.compile_options().len() == 1);
}

#[test]
fn bf16_matmuls_accumulate_in_f32_and_their_gradients_stay_within_bf16_rounding() {
    use graphs::ops::{with_matmul_precision, MatmulPrecision};
    let c = client();
    let (m, k, n) = (8, 64, 4);
    let x = Host::new(DType::F32, &[m, k], (0..m * k).map(|i| ((i * 37 % 101) as f64 - 50.0) * 0.013).collect());
    let w = Host::new(DType::F32, &[k, n], (0..k * n).map(|i| ((i * 53 % 97) as f64 - 48.0) * 0.011).collect());
    let program = |precision| {
        run(&c, &[x.clone(), w.clone()], move |_, ins| {
            with_matmul_precision(precision, || {
                let y = ins[0].matmul(&ins[1]);
                let loss = y.tanh().sum_all();
                let g = grad(&loss, &[&ins[0], &ins[1]]);
                assert_eq!(y.dtype(), DType::F32, "a bf16 matmul has an f32 result");
                vec![y, g[0].clone(), g[1].clone()]
            })
        })
    };
    let (f32s, bf16s) = (program(MatmulPrecision::F32), program(MatmulPrecision::Bf16));
    // bf16 keeps 8 significant bits: each operand is off by up to 2^-9 relative, so a product
    // of k terms by about 2^-8 of the sum of |terms|; the gradients round once more.
    for (what, a, b, tol) in
        [("y", &f32s[0], &bf16s[0], 2e-2), ("dx", &f32s[1], &bf16s[1], 3e-2), ("dw", &f32s[2], &bf16s[2], 3e-2)]
    {
        let scale = a.data.iter().fold(0f64, |s, v| s.max(v.abs()));
        let worst = a.data.iter().zip(&b.data).fold(0f64, |s, (p, q)| s.max((p - q).abs())) / scale;
        assert!(worst < tol, "{what}: bf16 differs from f32 by {worst} of its scale");
        assert!(worst > 0.0, "{what}: bf16 equals f32 exactly: the operands were not rounded");
    }
    // The precision is per thread and restored afterwards.
    assert_eq!(graphs::ops::matmul_precision(), MatmulPrecision::F32);
}
