//! The `onednn` dot backend against XLA's own dot: the same traced matmuls and their gradients,
//! lowered once for each backend, agree to f32 accumulation-order noise, for bf16 and f32
//! operands, with and without the seed axis, in every transpose form the VJPs produce; and the
//! gradients through the custom call equal central finite differences of its own forward.

mod common;
use common::{client, run, Host, Rng};
use graphs::ops::{with_matmul_precision, MatmulPrecision};
use graphs::prims::{with_dot_backend, DotBackend};
use graphs::{grad, value_and_grad, DType, Graph, Tensor, Tree};

/// The handlers registered; a missing library is a set-up failure, not a skip.
fn enable() {
    client().enable_onednn_dots().unwrap_or_else(|e| panic!("{e:#}"));
}

fn random(rng: &mut Rng, shape: &[usize]) -> Host {
    let n = shape.iter().product();
    Host::new(DType::F32, shape, (0..n).map(|_| rng.uniform(-1.0, 1.0)).collect())
}

fn max_rel(a: &Host, b: &Host) -> f64 {
    let scale = b.data.iter().map(|x| x.abs()).fold(0.0, f64::max).max(1e-30);
    a.data.iter().zip(&b.data).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max) / scale
}

/// loss = sum(relu(x w1) w2) and its gradients with respect to x, w1 and w2: the forward dot
/// (NN), and the VJP's NT (d x) and TN (d w) forms.
fn mlp_and_grads(backend: DotBackend, precision: MatmulPrecision, inputs: &[Host]) -> Vec<Host> {
    let c = client();
    with_dot_backend(backend, || {
        with_matmul_precision(precision, || {
            run(&c, inputs, |_, t| {
                let mut params = Tree::new();
                params.insert("x", t[0].clone());
                params.insert("w1", t[1].clone());
                params.insert("w2", t[2].clone());
                let loss = params
                    .get("x")
                    .unwrap()
                    .matmul(params.get("w1").unwrap())
                    .relu()
                    .matmul(params.get("w2").unwrap())
                    .sum_all();
                let (value, grads) = value_and_grad(&loss, &params);
                let mut out = vec![value];
                out.extend(grads.values().cloned());
                out
            })
        })
    })
}

fn check(seeds: Option<usize>, precision: MatmulPrecision) {
    enable();
    let mut rng = Rng(7);
    let lead: Vec<usize> = seeds.into_iter().collect();
    let shape = |rest: &[usize]| lead.iter().chain(rest).copied().collect::<Vec<_>>();
    let inputs = [
        random(&mut rng, &shape(&[64, 96])),
        random(&mut rng, &shape(&[96, 128])),
        random(&mut rng, &shape(&[128, 48])),
    ];
    let xla = mlp_and_grads(DotBackend::Xla, precision, &inputs);
    let onednn = mlp_and_grads(DotBackend::OneDnn, precision, &inputs);
    for (i, (o, x)) in onednn.iter().zip(&xla).enumerate() {
        let err = max_rel(o, x);
        assert!(err < 1e-5, "seeds {seeds:?} {precision:?}: output {i} differs from XLA's dot by {err:.2e}");
    }
}

/// Where oneDNN has a bf16 matmul, the custom call runs it and equals XLA's dot; where it has
/// none (an AVX2-only CPU, or `MODERATE_MAX_CPU_ISA` hiding it), the same programs keep their
/// bf16 dots on XLA's dot: no custom call runs and the results are XLA's.
#[test]
fn bf16_matmuls_and_their_gradients_equal_xla_dot() {
    enable();
    let kernel = graphs::onednn::bf16_supported();
    let calls = graphs::onednn::calls();
    eprintln!(
        "ran: {} on {}",
        if kernel { "oneDNN's bf16 kernels" } else { "the fall-back of bf16 dots to XLA's dot" },
        graphs::cpu::describe()
    );
    check(Some(3), MatmulPrecision::Bf16);
    check(None, MatmulPrecision::Bf16);
    check(Some(1), MatmulPrecision::Bf16);
    // Other tests of this binary run oneDNN at f32 meanwhile: the count can only say that the
    // kernel ran. Where it did not, the lowering test below shows the dots stayed XLA's.
    if kernel {
        assert!(graphs::onednn::calls() > calls, "the bf16 dots did not reach oneDNN");
    } else {
        assert!(!graphs::cpu::visible().amx, "AMX visible but no bf16 kernel: {}", graphs::cpu::describe());
    }
}

#[test]
fn f32_matmuls_and_their_gradients_equal_xla_dot() {
    check(Some(3), MatmulPrecision::F32);
    check(None, MatmulPrecision::F32);
}

#[test]
fn the_custom_call_is_in_the_lowered_program() {
    let g = graphs::Graph::new();
    let x = g.input(DType::F32, &[2, 64, 96]);
    let w = g.input(DType::F32, &[2, 96, 128]);
    let y = x.matmul(&w);
    let text = with_dot_backend(DotBackend::OneDnn, || graphs::lower::lower_module(&g, std::slice::from_ref(&y), &[]))
        .unwrap();
    assert!(text.contains("stablehlo.custom_call @moderate_onednn_matmul_nn"), "{text}");
    // A small contracted size stays on XLA's dot.
    let g = graphs::Graph::new();
    let x = g.input(DType::F32, &[2, 64, 11]);
    let w = g.input(DType::F32, &[2, 11, 128]);
    let y = x.matmul(&w);
    let text = with_dot_backend(DotBackend::OneDnn, || graphs::lower::lower_module(&g, &[y], &[])).unwrap();
    assert!(text.contains("stablehlo.dot_general") && !text.contains("custom_call"), "{text}");
    // bf16 operands go to oneDNN only where it has a bf16 matmul.
    let g = graphs::Graph::new();
    let x = g.input(DType::BF16, &[2, 64, 96]);
    let w = g.input(DType::BF16, &[2, 96, 128]);
    let y = x.matmul(&w);
    let text = with_dot_backend(DotBackend::OneDnn, || graphs::lower::lower_module(&g, &[y], &[])).unwrap();
    assert_eq!(text.contains("custom_call"), graphs::onednn::bf16_supported(), "{text}");
}

/// loss = sum(ct * (tanh(x w1) w2)): its three dots (the forward NN, the VJP's NT and TN) on
/// oneDNN at f32, its gradients against central differences of the same compiled loss. f32
/// rounding of the loss (about 1e-5 here) over 2h = 2e-2 bounds the differences' noise near
/// 5e-4; a wrong transpose or stride in the custom call errs by O(1).
#[test]
fn gradients_through_the_custom_call_match_central_differences() {
    enable();
    let c = client();
    let mut rng = Rng(11);
    for lead in [vec![], vec![2]] {
        let shape = |rest: &[usize]| lead.iter().chain(rest).copied().collect::<Vec<_>>();
        let inputs = [
            random(&mut rng, &shape(&[8, 40])),
            random(&mut rng, &shape(&[40, 36])),
            random(&mut rng, &shape(&[36, 33])),
            random(&mut rng, &shape(&[8, 33])),
        ];
        let loss_of = |t: &[Tensor]| (t[0].matmul(&t[1]).tanh().matmul(&t[2]) * &t[3]).sum_all();
        with_dot_backend(DotBackend::OneDnn, || {
            let calls_before = graphs::onednn::calls();
            let analytic = run(&c, &inputs, |_, t| {
                let loss = loss_of(t);
                let mut outs = vec![loss.clone()];
                outs.extend(grad(&loss, &[&t[0], &t[1], &t[2]]));
                outs
            });
            let g = Graph::new();
            let xs: Vec<Tensor> = inputs.iter().map(|h| g.input_aval(&h.aval())).collect();
            let loss_exe = graphs::jit::compile(&c, &g, &[loss_of(&xs)], &[]).unwrap();
            let loss_at = |hs: &[Host]| {
                let bufs: Vec<_> = hs.iter().map(|h| h.to_device(&c)).collect();
                let refs: Vec<_> = bufs.iter().collect();
                Host::from_device(&loss_exe.execute_borrowed(&refs).unwrap()[0]).data[0]
            };
            let h = 1e-2;
            for (i, name) in ["x", "w1", "w2"].iter().enumerate() {
                // Every 7th element: 7 is prime to each row length (40, 36, 33), so the sample
                // meets every row and column of each operand.
                for e in (0..inputs[i].data.len()).step_by(7) {
                    let mut moved = inputs.clone();
                    moved[i].data[e] += h;
                    let plus = loss_at(&moved);
                    moved[i].data[e] -= 2.0 * h;
                    let fd = (plus - loss_at(&moved)) / (2.0 * h);
                    let an = analytic[1 + i].data[e];
                    assert!(
                        (fd - an).abs() <= 5e-3 * an.abs().max(1.0),
                        "seed axis {lead:?}: d loss / d {name}[{e}]: through oneDNN {an}, finite differences {fd}"
                    );
                }
            }
            assert!(graphs::onednn::calls() > calls_before, "the dots did not run on oneDNN");
        });
    }
}
