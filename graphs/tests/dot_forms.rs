//! `DotForms`: a network's forward dots and the VJP's transposed and outer-product dots, written
//! as broadcast multiplies, canonical (m, k) x (k, n) dots or without a transposed lhs (the
//! default), give the traced dots' results: the outer products bit for bit (one product per
//! element, no sum), the others to f32 accumulation-order noise; and the lowered text has the
//! rewritten forms. (That the default's bits do not depend on XLA's thread count is checked on
//! whole runs, `tests/integration/dot_backend.rs`, as the count is fixed per process.)

mod common;
use common::{client, run, Host, Rng};
use graphs::prims::{with_dot_forms, DotForms};
use graphs::{value_and_grad, DType, Graph, Tensor, Tree};

fn random(rng: &mut Rng, shape: &[usize]) -> Host {
    let n = shape.iter().product();
    Host::new(DType::F32, shape, (0..n).map(|_| rng.uniform(-1.0, 1.0)).collect())
}

/// loss = sum(relu(x w1) w2) with a one-wide last layer (a critic's): its gradients hold the NT
/// and TN forms and, through w2, an outer product (k = 1).
fn loss_and_grads(_: &Graph, t: &[Tensor]) -> Vec<Tensor> {
    let mut params = Tree::new();
    for (name, x) in ["x", "w1", "w2"].iter().zip(t) {
        params.insert(*name, x.clone());
    }
    let p = |n: &str| params.get(n).unwrap();
    let loss = p("x").matmul(p("w1")).relu().matmul(p("w2")).sum_all();
    let (value, grads) = value_and_grad(&loss, &params);
    std::iter::once(value).chain(grads.values().cloned()).collect()
}

fn inputs(seeds: Option<usize>) -> Vec<Host> {
    let mut rng = Rng(11);
    let lead: Vec<usize> = seeds.into_iter().collect();
    let shape = |rest: &[usize]| lead.iter().chain(rest).copied().collect::<Vec<_>>();
    vec![random(&mut rng, &shape(&[64, 24])), random(&mut rng, &shape(&[24, 96])), random(&mut rng, &shape(&[96, 1]))]
}

fn outputs(forms: DotForms, seeds: Option<usize>) -> Vec<Host> {
    with_dot_forms(forms, || run(&client(), &inputs(seeds), loss_and_grads))
}

fn lowered(forms: DotForms) -> String {
    let g = Graph::new();
    let ins: Vec<Tensor> = inputs(Some(2)).iter().map(|h| g.input_aval(&h.aval())).collect();
    let outs = loss_and_grads(&g, &ins);
    with_dot_forms(forms, || graphs::lower::lower_module(&g, &outs, &[])).unwrap()
}

const TRACED: DotForms = DotForms::AS_TRACED;

#[test]
fn rewritten_dots_give_the_traced_dots_results() {
    let outer = DotForms { outer_as_multiply: true, ..TRACED };
    let canonical = DotForms { canonical: true, ..TRACED };
    for seeds in [None, Some(1), Some(3)] {
        let plain = outputs(TRACED, seeds);
        let as_outer = outputs(outer, seeds);
        for (i, (a, b)) in as_outer.iter().zip(&plain).enumerate() {
            assert_eq!(a.data, b.data, "seeds {seeds:?}: output {i} changed when outer products became multiplies");
        }
        for (name, forms) in [("canonical", canonical), ("default", DotForms::default())] {
            for (i, (a, b)) in outputs(forms, seeds).iter().zip(&plain).enumerate() {
                let scale = b.data.iter().map(|x| x.abs()).fold(1e-30, f64::max);
                let err = a.data.iter().zip(&b.data).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max) / scale;
                assert!(err < 1e-5, "seeds {seeds:?}: output {i} differs by {err:.2e} with {name} dots");
            }
        }
    }
}

/// The default lowering has no dot that contracts its lhs's second-last axis (XLA:CPU runs that
/// form on its own dot, whose bits change with the thread count): the weight gradient x^T dy,
/// traced as such a dot, is written with its smaller side transposed behind a barrier.
#[test]
fn the_default_lowering_has_no_transposed_lhs_dot() {
    let dots = |text: &str| -> Vec<String> {
        text.lines().filter(|l| l.contains("stablehlo.dot_general")).map(|l| l.trim().to_string()).collect()
    };
    let traced = lowered(TRACED);
    let default = lowered(DotForms::default());
    // Seed axis first: the lhs's second-last axis is 1.
    let lhs_transposed = |line: &String| line.contains("contracting_dims = [1] x");
    assert!(dots(&traced).iter().any(lhs_transposed), "{traced}");
    assert_eq!(dots(&default).len(), dots(&traced).len(), "{default}");
    assert!(!dots(&default).iter().any(lhs_transposed), "{default}");
    assert!(default.matches("stablehlo.optimization_barrier").count() >= 1, "{default}");
}

#[test]
fn the_lowered_text_has_the_rewritten_forms() {
    let count = |text: &str, what: &str| text.matches(what).count();
    let plain = lowered(TRACED);
    let outer = lowered(DotForms { outer_as_multiply: true, ..TRACED });
    // With outer products as multiplies too: a canonical rewrite leaves k = 1 alone.
    let canonical = lowered(DotForms { outer_as_multiply: true, canonical: true, ..TRACED });
    // d relu-output = d y (k = 1) x w2^T: one dot fewer, one multiply more.
    assert_eq!(count(&outer, "stablehlo.dot_general"), count(&plain, "stablehlo.dot_general") - 1, "{outer}");
    assert_eq!(count(&outer, "stablehlo.multiply"), count(&plain, "stablehlo.multiply") + 1, "{outer}");
    // Every dot of canonical text contracts the lhs's last axis with the rhs's second-last.
    for line in canonical.lines().filter(|l| l.contains("stablehlo.dot_general")) {
        assert!(line.contains("contracting_dims = [2] x [1]"), "{line}");
    }
    assert!(count(&canonical, "stablehlo.transpose") > count(&plain, "stablehlo.transpose"), "{canonical}");
}
