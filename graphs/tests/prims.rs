//! One table row per primitive: the compiled forward pass against a plain-Rust reference on
//! random inputs, and (for differentiable rows) the VJP against central finite differences in
//! f64. `every_prim_has_a_row` fails when a primitive is added without a row.

mod common;
use common::{client, run, Host, Rng};
use graphs::primitive::{Cmp, Prim};
use graphs::{grad, DType, Graph, Tensor};

#[derive(Clone, Copy)]
enum Gen {
    Normal,
    Pos,
    Away0,
    Int(i64, i64),
    Bool,
    FloatBits,
}

struct Row {
    name: &'static str,
    inputs: Vec<(DType, Vec<usize>, Gen)>,
    f: fn(&Graph, &[Tensor]) -> Tensor,
    reference: fn(&[Host]) -> Vec<f64>,
    grad: bool,
}

fn row(
    name: &'static str,
    inputs: Vec<(DType, Vec<usize>, Gen)>,
    f: fn(&Graph, &[Tensor]) -> Tensor,
    reference: fn(&[Host]) -> Vec<f64>,
    grad: bool,
) -> Row {
    Row { name, inputs, f, reference, grad }
}

fn f64s(shape: &[usize], gen: Gen) -> (DType, Vec<usize>, Gen) {
    (DType::F64, shape.to_vec(), gen)
}

fn gen_host(rng: &mut Rng, (dtype, shape, gen): &(DType, Vec<usize>, Gen)) -> Host {
    let n: usize = shape.iter().product();
    let data = (0..n)
        .map(|_| match gen {
            Gen::Normal => rng.uniform(-2.0, 2.0),
            Gen::Pos => rng.uniform(0.3, 3.0),
            Gen::Away0 => {
                let m = rng.uniform(0.5, 2.0);
                if rng.next_f64() < 0.5 {
                    -m
                } else {
                    m
                }
            }
            Gen::Int(lo, hi) => (*lo + (rng.next_f64() * (*hi - *lo) as f64) as i64) as f64,
            Gen::Bool => (rng.next_f64() < 0.5) as u8 as f64,
            Gen::FloatBits => (rng.uniform(-4.0, 4.0) as f32).to_bits() as f64,
        })
        .collect();
    Host::new(*dtype, shape, data)
}

fn map1(h: &[Host], f: fn(f64) -> f64) -> Vec<f64> {
    h[0].data.iter().map(|&x| f(x)).collect()
}
fn map2(h: &[Host], f: fn(f64, f64) -> f64) -> Vec<f64> {
    h[0].data.iter().zip(&h[1].data).map(|(&a, &b)| f(a, b)).collect()
}
fn strides(shape: &[usize]) -> Vec<usize> {
    let mut s = vec![1; shape.len()];
    for i in (0..shape.len().saturating_sub(1)).rev() {
        s[i] = s[i + 1] * shape[i + 1];
    }
    s
}
fn unravel(mut i: usize, shape: &[usize]) -> Vec<usize> {
    let mut idx = vec![0; shape.len()];
    for a in (0..shape.len()).rev() {
        idx[a] = i % shape[a];
        i /= shape[a];
    }
    idx
}
fn at(h: &Host, idx: &[usize]) -> f64 {
    let s = strides(&h.shape);
    h.data[idx.iter().zip(&s).map(|(i, s)| i * s).sum::<usize>()]
}
/// Reference of a generic "output element from output index" rule.
fn build(shape: &[usize], f: impl Fn(&[usize]) -> f64) -> Vec<f64> {
    (0..shape.iter().product()).map(|i| f(&unravel(i, shape))).collect()
}
fn bits(x: f64) -> u32 {
    x as u32
}

fn rows() -> Vec<Row> {
    let s23 = || vec![2usize, 3];
    vec![
        row("neg", vec![f64s(&s23(), Gen::Normal)], |_, x| x[0].neg(), |h| map1(h, |a| -a), true),
        row("abs", vec![f64s(&s23(), Gen::Away0)], |_, x| x[0].abs(), |h| map1(h, f64::abs), true),
        row("exp", vec![f64s(&s23(), Gen::Normal)], |_, x| x[0].exp(), |h| map1(h, f64::exp), true),
        row("log", vec![f64s(&s23(), Gen::Pos)], |_, x| x[0].log(), |h| map1(h, f64::ln), true),
        row("log1p", vec![f64s(&s23(), Gen::Pos)], |_, x| x[0].log1p(), |h| map1(h, f64::ln_1p), true),
        row("tanh", vec![f64s(&s23(), Gen::Normal)], |_, x| x[0].tanh(), |h| map1(h, f64::tanh), true),
        row(
            "logistic",
            vec![f64s(&s23(), Gen::Normal)],
            |_, x| x[0].logistic(),
            |h| map1(h, |a| 1.0 / (1.0 + (-a).exp())),
            true,
        ),
        row("sqrt", vec![f64s(&s23(), Gen::Pos)], |_, x| x[0].sqrt(), |h| map1(h, f64::sqrt), true),
        row("rsqrt", vec![f64s(&s23(), Gen::Pos)], |_, x| x[0].rsqrt(), |h| map1(h, |a| 1.0 / a.sqrt()), true),
        row("cos", vec![f64s(&s23(), Gen::Normal)], |_, x| x[0].cos(), |h| map1(h, f64::cos), true),
        row("sin", vec![f64s(&s23(), Gen::Normal)], |_, x| x[0].sin(), |h| map1(h, f64::sin), true),
        row("not", vec![(DType::Bool, s23(), Gen::Bool)], |_, x| x[0].not(), |h| map1(h, |a| 1.0 - a), false),
        row(
            "add",
            vec![f64s(&s23(), Gen::Normal), f64s(&s23(), Gen::Normal)],
            |_, x| &x[0] + &x[1],
            |h| map2(h, |a, b| a + b),
            true,
        ),
        row(
            "sub",
            vec![f64s(&s23(), Gen::Normal), f64s(&s23(), Gen::Normal)],
            |_, x| &x[0] - &x[1],
            |h| map2(h, |a, b| a - b),
            true,
        ),
        row(
            "mul",
            vec![f64s(&s23(), Gen::Normal), f64s(&s23(), Gen::Normal)],
            |_, x| &x[0] * &x[1],
            |h| map2(h, |a, b| a * b),
            true,
        ),
        row(
            "div",
            vec![f64s(&s23(), Gen::Normal), f64s(&s23(), Gen::Away0)],
            |_, x| &x[0] / &x[1],
            |h| map2(h, |a, b| a / b),
            true,
        ),
        row(
            "max",
            vec![f64s(&s23(), Gen::Normal), f64s(&s23(), Gen::Normal)],
            |_, x| x[0].maximum(&x[1]),
            |h| map2(h, f64::max),
            true,
        ),
        row(
            "min",
            vec![f64s(&s23(), Gen::Normal), f64s(&s23(), Gen::Normal)],
            |_, x| x[0].minimum(&x[1]),
            |h| map2(h, f64::min),
            true,
        ),
        row(
            "pow",
            vec![f64s(&s23(), Gen::Pos), f64s(&s23(), Gen::Normal)],
            |_, x| x[0].pow(&x[1]),
            |h| map2(h, f64::powf),
            true,
        ),
        row(
            "and",
            vec![(DType::Bool, s23(), Gen::Bool), (DType::Bool, s23(), Gen::Bool)],
            |_, x| x[0].and(&x[1]),
            |h| map2(h, |a, b| a * b),
            false,
        ),
        row(
            "or",
            vec![(DType::Bool, s23(), Gen::Bool), (DType::Bool, s23(), Gen::Bool)],
            |_, x| x[0].or(&x[1]),
            |h| map2(h, |a, b| a.max(b)),
            false,
        ),
        row(
            "xor",
            vec![(DType::U32, s23(), Gen::Int(0, 1 << 31)), (DType::U32, s23(), Gen::Int(0, 1 << 31))],
            |_, x| x[0].xor(&x[1]),
            |h| map2(h, |a, b| (bits(a) ^ bits(b)) as f64),
            false,
        ),
        row(
            "shift_left",
            vec![(DType::U32, s23(), Gen::Int(0, 1 << 31)), (DType::U32, s23(), Gen::Int(0, 32))],
            |_, x| x[0].shift_left(&x[1]),
            |h| map2(h, |a, b| (bits(a) << bits(b)) as f64),
            false,
        ),
        row(
            "shift_right_logical",
            vec![(DType::U32, s23(), Gen::Int(0, 1 << 31)), (DType::U32, s23(), Gen::Int(0, 32))],
            |_, x| x[0].shift_right_logical(&x[1]),
            |h| map2(h, |a, b| (bits(a) >> bits(b)) as f64),
            false,
        ),
        row(
            "compare",
            vec![f64s(&s23(), Gen::Normal), f64s(&s23(), Gen::Normal)],
            |_, x| x[0].lt(&x[1]),
            |h| map2(h, |a, b| (a < b) as u8 as f64),
            false,
        ),
        row(
            "select",
            vec![(DType::Bool, s23(), Gen::Bool), f64s(&s23(), Gen::Normal), f64s(&s23(), Gen::Normal)],
            |_, x| x[0].select(&x[1], &x[2]),
            |h| {
                h[0].data
                    .iter()
                    .zip(&h[1].data)
                    .zip(&h[2].data)
                    .map(|((&p, &a), &b)| if p != 0.0 { a } else { b })
                    .collect()
            },
            true,
        ),
        row(
            "clamp",
            vec![f64s(&[2, 4], Gen::Normal), f64s(&[2, 4], Gen::Normal), f64s(&[2, 4], Gen::Normal)],
            |_, x| {
                let lo = x[0].minimum(&x[2]) - 0.25;
                let hi = x[0].maximum(&x[2]) + 0.25;
                x[1].clamp_t(&lo, &hi)
            },
            |h| {
                (0..8)
                    .map(|i| {
                        let (a, c) = (h[0].data[i], h[2].data[i]);
                        h[1].data[i].clamp(a.min(c) - 0.25, a.max(c) + 0.25)
                    })
                    .collect()
            },
            true,
        ),
        row(
            "broadcast_in_dim",
            vec![f64s(&[3], Gen::Normal)],
            |_, x| x[0].broadcast_in_dim(&[2, 3], &[1]),
            |h| build(&[2, 3], |i| h[0].data[i[1]]),
            true,
        ),
        row(
            "broadcast_in_dim",
            vec![f64s(&[2, 1], Gen::Normal)],
            |_, x| x[0].broadcast_in_dim(&[4, 2, 3], &[1, 2]),
            |h| build(&[4, 2, 3], |i| h[0].data[i[1]]),
            true,
        ),
        row("reshape", vec![f64s(&[2, 3], Gen::Normal)], |_, x| x[0].reshape(&[3, 2]), |h| h[0].data.clone(), true),
        row(
            "transpose",
            vec![f64s(&[2, 3, 4], Gen::Normal)],
            |_, x| x[0].transpose(&[2, 0, 1]),
            |h| build(&[4, 2, 3], |i| at(&h[0], &[i[1], i[2], i[0]])),
            true,
        ),
        row(
            "slice",
            vec![f64s(&[4, 5], Gen::Normal)],
            |_, x| x[0].slice(&[1, 0], &[4, 5], &[2, 2]),
            |h| build(&[2, 3], |i| at(&h[0], &[1 + 2 * i[0], 2 * i[1]])),
            true,
        ),
        row(
            "pad",
            vec![f64s(&[2, 3], Gen::Normal), f64s(&[], Gen::Normal)],
            |g, x| Prim::Pad { low: vec![1, 0], high: vec![0, 2], interior: vec![1, 1] }.bind(g, &[&x[0], &x[1]]),
            |h| {
                build(&[4, 7], |i| {
                    if i[0] >= 1 && (i[0] - 1) % 2 == 0 && i[1] % 2 == 0 && i[1] / 2 < 3 {
                        at(&h[0], &[(i[0] - 1) / 2, i[1] / 2])
                    } else {
                        h[1].data[0]
                    }
                })
            },
            true,
        ),
        row(
            "concatenate",
            vec![f64s(&[2, 3], Gen::Normal), f64s(&[1, 3], Gen::Normal)],
            |g, x| g.concatenate(&[&x[0], &x[1]], 0),
            |h| {
                let mut d = h[0].data.clone();
                d.extend(&h[1].data);
                d
            },
            true,
        ),
        row(
            "reduce_sum",
            vec![f64s(&[2, 3, 4], Gen::Normal)],
            |_, x| x[0].sum(&[0, 2]),
            |h| {
                (0..3)
                    .map(|j| (0..2).flat_map(|i| (0..4).map(move |k| (i, k))).map(|(i, k)| at(&h[0], &[i, j, k])).sum())
                    .collect()
            },
            true,
        ),
        row(
            "reduce_max",
            vec![f64s(&[3, 4], Gen::Normal)],
            |_, x| x[0].max_over(&[1]),
            |h| (0..3).map(|i| (0..4).map(|k| at(&h[0], &[i, k])).fold(f64::MIN, f64::max)).collect(),
            true,
        ),
        row(
            "reduce_min",
            vec![f64s(&[3, 4], Gen::Normal)],
            |_, x| x[0].min_over(&[0]),
            |h| (0..4).map(|k| (0..3).map(|i| at(&h[0], &[i, k])).fold(f64::MAX, f64::min)).collect(),
            true,
        ),
        row(
            "dot_general",
            vec![f64s(&[2, 3, 4], Gen::Normal), f64s(&[2, 4, 5], Gen::Normal)],
            |_, x| x[0].matmul(&x[1]),
            |h| build(&[2, 3, 5], |i| (0..4).map(|k| at(&h[0], &[i[0], i[1], k]) * at(&h[1], &[i[0], k, i[2]])).sum()),
            true,
        ),
        row(
            "dot_general",
            vec![f64s(&[3, 2, 4], Gen::Normal), f64s(&[4, 5, 2], Gen::Normal)],
            |_, x| x[0].dot_general(&x[1], &[1], &[2], &[2], &[0]),
            |h| build(&[2, 3, 5], |i| (0..4).map(|k| at(&h[0], &[i[1], i[0], k]) * at(&h[1], &[k, i[2], i[0]])).sum()),
            true,
        ),
        row("constant", vec![], |g, _| g.scalar(2.5, DType::F64), |_| vec![2.5], false),
        row("iota", vec![], |g, _| g.iota(DType::I32, &[2, 3], 1), |_| build(&[2, 3], |i| i[1] as f64), false),
        row(
            "convert",
            vec![(DType::I32, s23(), Gen::Int(-50, 50))],
            |_, x| x[0].convert(DType::F64),
            |h| h[0].data.clone(),
            false,
        ),
        row(
            "convert",
            vec![f64s(&s23(), Gen::Normal)],
            |g, x| Prim::Convert { dtype: DType::F64 }.bind(g, &[&x[0]]),
            |h| h[0].data.clone(),
            true,
        ),
        row(
            "bitcast_convert",
            vec![(DType::U32, s23(), Gen::FloatBits)],
            |_, x| x[0].bitcast(DType::F32),
            |h| map1(h, |b| f32::from_bits(b as u32) as f64),
            false,
        ),
        row(
            "sort",
            vec![f64s(&[3, 5], Gen::Normal)],
            |_, x| x[0].sort(1),
            |h| {
                (0..3)
                    .flat_map(|i| {
                        let mut r: Vec<f64> = (0..5).map(|k| at(&h[0], &[i, k])).collect();
                        r.sort_by(f64::total_cmp);
                        r
                    })
                    .collect()
            },
            false,
        ),
        row(
            "gather_rows",
            vec![f64s(&[5, 3], Gen::Normal), (DType::I32, vec![4], Gen::Int(0, 5))],
            |_, x| x[0].gather_rows(&x[1]),
            |h| build(&[4, 3], |i| at(&h[0], &[h[1].data[i[0]] as usize, i[1]])),
            true,
        ),
        row(
            "scatter_add_rows",
            vec![f64s(&[4, 3], Gen::Normal), (DType::I32, vec![4], Gen::Int(0, 3))],
            |_, x| x[0].scatter_add_rows(&x[1], 3),
            |h| {
                build(&[3, 3], |i| {
                    (0..4).filter(|&k| h[1].data[k] as usize == i[0]).map(|k| at(&h[0], &[k, i[1]])).sum()
                })
            },
            true,
        ),
        row(
            "stop_gradient",
            vec![f64s(&s23(), Gen::Normal)],
            |_, x| x[0].stop_gradient(),
            |h| h[0].data.clone(),
            false,
        ),
    ]
}

/// `Prim::NAMES` comes from the macro that declares `Prim`, so a new variant lands in it and this
/// fails until the variant has a row; a row naming no primitive (a typo) fails too.
#[test]
fn every_prim_has_a_row() {
    let names: std::collections::BTreeSet<&str> = rows().iter().map(|r| r.name).collect();
    let missing: Vec<&str> = Prim::NAMES.iter().copied().filter(|n| !names.contains(n)).collect();
    assert!(missing.is_empty(), "primitives without a test row: {missing:?}");
    let unknown: Vec<&str> = names.iter().copied().filter(|n| !Prim::NAMES.contains(n)).collect();
    assert!(unknown.is_empty(), "rows naming no primitive: {unknown:?}");
}

#[test]
fn forward_matches_reference() {
    let c = client();
    let mut rng = Rng(0x9E37_79B9_7F4A_7C15);
    for r in rows() {
        let inputs: Vec<Host> = r.inputs.iter().map(|s| gen_host(&mut rng, s)).collect();
        let f = r.f;
        let out = run(&c, &inputs, |g, x| vec![f(g, x)]).remove(0);
        let want = (r.reference)(&inputs);
        assert_eq!(out.data.len(), want.len(), "{}: output size", r.name);
        for (i, (a, b)) in out.data.iter().zip(&want).enumerate() {
            assert!(
                (a - b).abs() <= 1e-12 * b.abs().max(1.0),
                "{}: element {i}: got {a}, want {b} (inputs {inputs:?})",
                r.name
            );
        }
    }
}

#[test]
fn vjp_matches_central_differences() {
    let c = client();
    let mut rng = Rng(0x2545_F491_4F6C_DD1D);
    for r in rows().into_iter().filter(|r| r.grad) {
        let inputs: Vec<Host> = r.inputs.iter().map(|s| gen_host(&mut rng, s)).collect();
        let f = r.f;
        let g0 = Graph::new();
        let probe: Vec<Tensor> = inputs.iter().map(|h| g0.input_aval(&h.aval())).collect();
        let out_aval = f(&g0, &probe).aval().clone();
        let ct = gen_host(&mut rng, &(DType::F64, out_aval.shape.clone(), Gen::Normal));
        let float_ix: Vec<usize> = (0..inputs.len()).filter(|&i| inputs[i].dtype == DType::F64).collect();

        // loss = sum(ct * f(x)); outputs [loss, d loss / d x_i for float x_i]
        let mut all = inputs.clone();
        all.push(ct.clone());
        let fi = float_ix.clone();
        let analytic = run(&c, &all, move |g, x| {
            let n = x.len() - 1;
            let loss = (f(g, &x[..n]) * &x[n]).sum_all();
            let wrt: Vec<&Tensor> = fi.iter().map(|&i| &x[i]).collect();
            let mut outs = vec![loss.clone()];
            outs.extend(grad(&loss, &wrt));
            outs
        });
        let gl = Graph::new();
        let xs: Vec<Tensor> = all.iter().map(|h| gl.input_aval(&h.aval())).collect();
        let n = xs.len() - 1;
        let loss = (f(&gl, &xs[..n]) * &xs[n]).sum_all();
        let loss_exe = graphs::jit::compile(&c, &gl, &[loss], &[]).unwrap();
        let loss_at = |hs: &[Host]| {
            let bufs: Vec<_> = hs.iter().map(|h| h.to_device(&c)).collect();
            let refs: Vec<_> = bufs.iter().collect();
            Host::from_device(&loss_exe.execute_borrowed(&refs).unwrap()[0]).data[0]
        };
        for (k, &i) in float_ix.iter().enumerate() {
            for e in 0..inputs[i].data.len() {
                let x = inputs[i].data[e];
                let h = 1e-6 * x.abs().max(1.0);
                let mut plus = all.clone();
                plus[i].data[e] = x + h;
                let mut minus = all.clone();
                minus[i].data[e] = x - h;
                let fd = (loss_at(&plus) - loss_at(&minus)) / (2.0 * h);
                let an = analytic[1 + k].data[e];
                assert!(
                    (fd - an).abs() <= 1e-6 * an.abs().max(1.0),
                    "{}: d/d input {i} element {e}: analytic {an}, finite differences {fd}",
                    r.name
                );
            }
        }
    }
}

#[test]
fn every_comparison_direction() {
    let c = client();
    let a = Host::new(DType::F64, &[3], vec![1.0, 2.0, 3.0]);
    let b = Host::new(DType::F64, &[3], vec![2.0, 2.0, 2.0]);
    let dirs = [
        (Cmp::Lt, [1., 0., 0.]),
        (Cmp::Le, [1., 1., 0.]),
        (Cmp::Gt, [0., 0., 1.]),
        (Cmp::Ge, [0., 1., 1.]),
        (Cmp::Eq, [0., 1., 0.]),
        (Cmp::Ne, [1., 0., 1.]),
    ];
    for (cmp, want) in dirs {
        let out = run(&c, &[a.clone(), b.clone()], move |_, x| vec![x[0].compare(cmp, &x[1])]);
        assert_eq!(out[0].data, want, "{cmp:?}");
    }
}

#[test]
fn stop_gradient_blocks_and_sort_refuses_gradients() {
    let c = client();
    let x = Host::new(DType::F64, &[3], vec![1.0, -2.0, 3.0]);
    let out = run(&c, std::slice::from_ref(&x), |_, x| {
        let loss = (x[0].stop_gradient() * &x[0]).sum_all();
        grad(&loss, &[&x[0]])
    });
    assert_eq!(out[0].data, x.data, "d/dx sum(sg(x) x) = sg(x)");

    let g = Graph::new();
    let t = g.input(DType::F64, &[4]);
    let loss = t.sort(0).sum_all();
    let _ = grad(&loss, &[&t]);
    let err = g.finish().unwrap_err().to_string();
    assert!(err.contains("sort: not differentiable"), "{err}");
}

#[test]
fn max_tie_splits_the_cotangent_and_relu_has_zero_derivative_at_zero() {
    let c = client();
    let x = Host::new(DType::F64, &[3], vec![0.0, 1.0, -1.0]);
    let out = run(&c, &[x], |_, x| {
        let m = x[0].maximum(&x[0].lit(0.0)).sum_all();
        let r = x[0].relu().sum_all();
        let mut o = grad(&m, &[&x[0]]);
        o.extend(grad(&r, &[&x[0]]));
        o
    });
    assert_eq!(out[0].data, [0.5, 1.0, 0.0]);
    assert_eq!(out[1].data, [0.0, 1.0, 0.0]);
}
