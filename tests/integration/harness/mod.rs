//! The harness of `agents_math.rs`: host arrays, compiling and running a traced graph, an
//! agent's init and one update on the host, and the host reference networks in f64 that the
//! expected values are computed with (never the agents' graph code).
#![allow(dead_code)]

use graphs::pjrt::{Client, DeviceBuffer};
use graphs::pytree;
use graphs::random::{self, key_words, threefry2x32_host};
use graphs::{Aval, DType, Graph, Tensor, Tree};
use moderate::agents::common::split_keys;
use moderate::agents::tqc::quantile_huber_loss_masked;
use moderate::agents::{Agent, AgentState, Batch, Dims, Noise, UpdateMetrics, UpdateNoise};
use moderate::config::{default_config, Algo, TrainConfig};

// ---------------------------------------------------------------------------------------------
// Harness: host arrays, compile + run a traced graph, init + update an agent
// ---------------------------------------------------------------------------------------------

/// A host tensor, values held as f64 (exact for f32 and u32).
#[derive(Clone, Debug, PartialEq)]
pub struct Host {
    pub dtype: DType,
    pub shape: Vec<usize>,
    pub data: Vec<f64>,
}

impl Host {
    pub fn f32(shape: &[usize], data: Vec<f64>) -> Host {
        assert_eq!(shape.iter().product::<usize>(), data.len());
        Host { dtype: DType::F32, shape: shape.to_vec(), data }
    }
    pub fn aval(&self) -> Aval {
        Aval::new(self.dtype, &self.shape)
    }
    pub fn to_device(&self, c: &Client) -> DeviceBuffer {
        let d = &self.data;
        match self.dtype {
            DType::F32 => c.buffer(&d.iter().map(|&x| x as f32).collect::<Vec<_>>(), &self.shape),
            DType::U32 => c.buffer(&d.iter().map(|&x| x as u32).collect::<Vec<_>>(), &self.shape),
            other => panic!("test harness: dtype {other} not used"),
        }
        .unwrap()
    }
    pub fn from_device(b: &DeviceBuffer) -> Host {
        let a = b.aval().clone();
        let data = match a.dtype {
            DType::F32 => b.to_host::<f32>().unwrap().into_iter().map(f64::from).collect(),
            DType::U32 => b.to_host::<u32>().unwrap().into_iter().map(f64::from).collect(),
            other => panic!("test harness: dtype {other} not used"),
        };
        Host { dtype: a.dtype, shape: a.shape, data }
    }
    /// The scalar (or `[S]` entry) at seed `s`.
    pub fn at(&self, s: usize) -> f64 {
        self.data[s]
    }
}

pub fn client() -> Client {
    Client::cpu().expect("the CPU PJRT plugin loads (run scripts/setup)")
}

/// Trace `f` over inputs shaped like `inputs`, compile, run, return the outputs.
pub fn run(c: &Client, inputs: &[Host], f: impl FnOnce(&Graph, &[Tensor]) -> Vec<Tensor>) -> Vec<Host> {
    let g = Graph::new();
    let ins: Vec<Tensor> = inputs.iter().map(|h| g.input_aval(&h.aval())).collect();
    let outs = f(&g, &ins);
    g.finish().expect("the traced graph is well formed");
    let exe = graphs::jit::compile(c, &g, &outs, &[]).expect("compiles");
    let bufs: Vec<DeviceBuffer> = inputs.iter().map(|h| h.to_device(c)).collect();
    let refs: Vec<&DeviceBuffer> = bufs.iter().collect();
    exe.execute_borrowed(&refs).expect("runs").iter().map(Host::from_device).collect()
}

/// An init key `[S, 2]` (any fixed words per seed).
pub fn key_host(seeds: &[u64]) -> Host {
    let words: Vec<f64> =
        seeds.iter().flat_map(|&s| threefry2x32_host(key_words(s), [7, 0x696e])).map(f64::from).collect();
    Host { dtype: DType::U32, shape: vec![seeds.len(), 2], data: words }
}

/// The agent's initial state, read back to the host.
pub fn init_state(c: &Client, agent: &dyn Agent, seeds: &[u64]) -> Tree<Host> {
    let key = key_host(seeds);
    let g = Graph::new();
    let k = g.input_aval(&key.aval());
    let state = agent.init(&k);
    let (names, outs): (Vec<String>, Vec<Tensor>) = state.iter().map(|(n, t)| (n, t.clone())).unzip();
    g.finish().expect("init traces");
    let exe = graphs::jit::compile(c, &g, &outs, &[]).expect("init compiles");
    let kb = key.to_device(c);
    let res = exe.execute_borrowed(&[&kb]).expect("init runs");
    Tree::unflatten(names, res.iter().map(Host::from_device).collect()).unwrap()
}

/// A batch on the host: obs `[S, B, obs]`, action `[S, B, act]`, reward `[S, B]`,
/// next_obs `[S, B, obs]`, terminated `[S, B]`.
pub struct HostBatch {
    pub obs: Host,
    pub action: Host,
    pub reward: Host,
    pub next_obs: Host,
    pub terminated: Host,
}

/// The test inputs' generator: the envs crate's seeded xoshiro256++.
pub use envs::rng::Rng;

/// `n` values uniform in [lo, hi).
pub fn uniform_vec(r: &mut Rng, n: usize, lo: f64, hi: f64) -> Vec<f64> {
    (0..n).map(|_| r.uniform(lo, hi)).collect()
}

/// A hand-made batch; one transition per seed terminates (index 1), the rest bootstrap.
pub fn make_batch(d: Dims, seed: u64) -> HostBatch {
    let mut r = Rng::new(0x9E37_79B9_7F4A_7C15 ^ seed);
    let (s, b) = (d.seeds, d.batch);
    let term: Vec<f64> = (0..s * b).map(|i| if i % b == 1 { 1.0 } else { 0.0 }).collect();
    HostBatch {
        obs: Host::f32(&[s, b, d.obs], uniform_vec(&mut r, s * b * d.obs, -1.0, 1.0)),
        action: Host::f32(&[s, b, d.act], uniform_vec(&mut r, s * b * d.act, -1.0, 1.0)),
        reward: Host::f32(&[s, b], uniform_vec(&mut r, s * b, -2.0, 2.0)),
        next_obs: Host::f32(&[s, b, d.obs], uniform_vec(&mut r, s * b * d.obs, -1.0, 1.0)),
        terminated: Host::f32(&[s, b], term),
    }
}

/// Trace `agent.update` over this state and batch (nothing donated), run it once: the next
/// state and the metrics, on the host.
pub fn run_update(
    c: &Client,
    agent: &dyn Agent,
    state: &Tree<Host>,
    b: &HostBatch,
    policy_step: bool,
) -> (Tree<Host>, Tree<Host>) {
    run_update_with(c, agent, state, b, policy_step, None)
}

/// The leaves of `tree` (a state by its checkpoint names) in the structure of `agent`'s state,
/// found by the names of that structure, as a resume reads a checkpoint.
fn structured(agent: &dyn Agent, tree: &Tree<Tensor>) -> AgentState<Tensor> {
    let scratch = Graph::new();
    let key = tree.get("rng").expect("the state has its update key").aval();
    let template = agent.init(&scratch.input_aval(key));
    let names = pytree::names(&template);
    assert_eq!(names.len(), tree.names().count(), "the state has the leaves of the agent's layout");
    let leaves = names.iter().map(|n| tree.get(n).unwrap_or_else(|| panic!("the state has no leaf {n}")).clone());
    pytree::rebuild(&template, leaves.collect()).unwrap()
}

/// [`run_update`] with its standard-normal samples given (`[S, B, act]` at s' and at s)
/// instead of drawn from the state's key.
pub fn run_update_with(
    c: &Client,
    agent: &dyn Agent,
    state: &Tree<Host>,
    b: &HostBatch,
    policy_step: bool,
    noise: Option<&UpdateNoise<Host>>,
) -> (Tree<Host>, Tree<Host>) {
    let g = Graph::new();
    let st = state.map(|_, h| g.input_aval(&h.aval()));
    let mut hb = vec![&b.obs, &b.action, &b.reward, &b.next_obs, &b.terminated];
    let input = |h: &Host| g.input_aval(&h.aval());
    let batch = Batch {
        obs: input(&b.obs),
        action: input(&b.action),
        reward: input(&b.reward),
        next_obs: input(&b.next_obs),
        terminated: input(&b.terminated),
    };
    let given = noise.map(|n| {
        hb.extend([&n.next_obs, &n.obs]);
        UpdateNoise { next_obs: g.input_aval(&n.next_obs.aval()), obs: g.input_aval(&n.obs.aval()) }
    });
    let st = structured(agent, &st);
    let (next, metrics) = agent.update(&st, &batch, policy_step, given.as_ref().map_or(Noise::FromKey, Noise::Given));
    g.finish().expect("update traces");
    let (sn, mut outs): (Vec<String>, Vec<Tensor>) = next.iter().map(|(n, t)| (n, t.clone())).unzip();
    // Metrics under their column names without the namespace (`losses/critic_loss` -> `critic_loss`).
    let named = UpdateMetrics::<Tensor>::COLUMNS
        .iter()
        .map(|c| c.rsplit('/').next().unwrap().to_string())
        .zip(metrics.into_vec());
    let (mn, mo): (Vec<String>, Vec<Tensor>) = named.filter_map(|(n, m)| Some((n, m?))).unzip();
    let n_state = outs.len();
    outs.extend(mo);
    let exe = graphs::jit::compile(c, &g, &outs, &[]).expect("update compiles");
    let mut bufs: Vec<DeviceBuffer> = state.values().map(|h| h.to_device(c)).collect();
    bufs.extend(hb.iter().map(|h| h.to_device(c)));
    let refs: Vec<&DeviceBuffer> = bufs.iter().collect();
    let mut res: Vec<Host> = exe.execute_borrowed(&refs).expect("update runs").iter().map(Host::from_device).collect();
    let m = res.split_off(n_state);
    (Tree::unflatten(sn, res).unwrap(), Tree::unflatten(mn, m).unwrap())
}

/// Standard normal noise `[S, B, act]` exactly as an update draws it: key i of the 3-way
/// split of the state's `rng` (SAC / TQC: 1 at s, 2 at s').
pub fn update_noise(c: &Client, state: &Tree<Host>, d: Dims, i: usize) -> Host {
    let key = state.get("rng").unwrap().clone();
    run(c, &[key], |_, k| vec![random::normal(&split_keys(&k[0], 3)[i], &[d.batch, d.act], DType::F32)]).remove(0)
}

/// sb3-contrib's truncation, the reference for `tqc::truncation_mask`: pool `[S, B, N, M]`
/// atoms, sort ascending, keep the lowest `kept`: `[S, B, kept]`.
pub fn truncated_atoms(atoms: &Tensor, kept: usize) -> Tensor {
    let s = atoms.shape();
    let pooled = atoms.reshape(&[s[0], s[1], s[2] * s[3]]);
    pooled.sort(2).slice_axis(2, 0, kept)
}

/// The quantile Huber loss over every target (an all-ones mask).
pub fn quantile_huber_loss(current: &Tensor, target: &Tensor) -> Tensor {
    let mask = target.graph().full(1.0, DType::F32, target.shape());
    quantile_huber_loss_masked(current, target, &mask, target.shape()[2])
}

// ---------------------------------------------------------------------------------------------
// Host reference networks (f64), parameters `w` [S, in, out] row-major, `b` [S, out]
// ---------------------------------------------------------------------------------------------

/// y_j = sum_i x_i w[s, i, j] + b[s, j].
pub fn dense_host(p: &Tree<Host>, prefix: &str, s: usize, x: &[f64]) -> Vec<f64> {
    let w = p.get(&format!("{prefix}.w")).unwrap_or_else(|| panic!("no {prefix}.w"));
    let b = p.get(&format!("{prefix}.b")).unwrap();
    let (n_in, n_out) = (w.shape[1], w.shape[2]);
    assert_eq!(x.len(), n_in, "{prefix}: input size");
    (0..n_out)
        .map(|j| b.data[s * n_out + j] + (0..n_in).map(|i| x[i] * w.data[(s * n_in + i) * n_out + j]).sum::<f64>())
        .collect()
}

/// SB3 MLP: ReLU after every layer but the last (`{prefix}.l{i}`).
pub fn mlp_host(p: &Tree<Host>, prefix: &str, s: usize, x: &[f64]) -> Vec<f64> {
    let depth = (0..).take_while(|i| p.get(&format!("{prefix}.l{i}.w")).is_some()).count();
    assert!(depth > 0, "no MLP under {prefix}");
    let mut h = x.to_vec();
    for i in 0..depth {
        h = dense_host(p, &format!("{prefix}.l{i}"), s, &h);
        if i + 1 < depth {
            h.iter_mut().for_each(|v| *v = v.max(0.0));
        }
    }
    h
}

/// Row `i` of seed `s` of a `[S, B, F]` host tensor.
pub fn row(h: &Host, s: usize, i: usize) -> Vec<f64> {
    let (b, f) = (h.shape[1], h.shape[2]);
    h.data[(s * b + i) * f..(s * b + i + 1) * f].to_vec()
}

/// Element `i` of seed `s` of a `[S, B]` host tensor.
pub fn el(h: &Host, s: usize, i: usize) -> f64 {
    h.data[s * h.shape[1] + i]
}

/// Q(s, a) of the critic under `prefix`: MLP on concat(s, a), all outputs (1 or M atoms).
pub fn critic_host(p: &Tree<Host>, prefix: &str, s: usize, obs: &[f64], act: &[f64]) -> Vec<f64> {
    let x: Vec<f64> = obs.iter().chain(act).copied().collect();
    mlp_host(p, prefix, s, &x)
}

/// SB3's deterministic actor: tanh(MLP(s)).
pub fn det_actor_host(p: &Tree<Host>, prefix: &str, s: usize, obs: &[f64]) -> Vec<f64> {
    mlp_host(p, prefix, s, obs).iter().map(|v| v.tanh()).collect()
}

/// SB3's SAC actor: trunk with ReLU after every layer, linear mu and log-std heads, log-std
/// clamped to [-20, 2].
pub fn gauss_actor_host(p: &Tree<Host>, s: usize, obs: &[f64]) -> (Vec<f64>, Vec<f64>) {
    let h: Vec<f64> = mlp_host(p, "actor.trunk", s, obs).iter().map(|v| v.max(0.0)).collect();
    let mu = dense_host(p, "actor.mu", s, &h);
    let ls = dense_host(p, "actor.log_std", s, &h).iter().map(|v| v.clamp(-20.0, 2.0)).collect();
    (mu, ls)
}

/// Closed form of the tanh-squashed diagonal Gaussian at u = mu + exp(log_std) eps:
/// a = tanh(u), log pi(a) = sum_j [ -0.5 ((u_j - mu_j) / sigma_j)^2 - log sigma_j - 0.5 log(2 pi) ]
///                          - sum_j log(1 - tanh(u_j)^2 + 1e-6).
pub fn squashed_host(mu: &[f64], log_std: &[f64], eps: &[f64]) -> (Vec<f64>, f64) {
    let mut a = vec![];
    let mut logp = 0.0;
    for j in 0..mu.len() {
        let sigma = log_std[j].exp();
        let u = mu[j] + sigma * eps[j];
        let z = (u - mu[j]) / sigma;
        logp += -0.5 * z * z - sigma.ln() - 0.5 * (2.0 * std::f64::consts::PI).ln();
        logp -= (1.0 - u.tanh().powi(2) + 1e-6).ln();
        a.push(u.tanh());
    }
    (a, logp)
}

/// Host expectile loss: mean over i of w_i (y_i - x_i)^2, w = tau if y >= x else 1 - tau.
pub fn expectile_host(y: &[f64], x: &[f64], tau: f64) -> f64 {
    y.iter().zip(x).map(|(y, x)| if y >= x { tau } else { 1.0 - tau } * (y - x).powi(2)).sum::<f64>() / y.len() as f64
}

/// Host quantile Huber loss (kappa 1) of current atoms `cur[n][m]` against targets `tgt[k]`
/// for one transition: sum over n, m, k of |tau_m - 1{delta < 0}| huber(delta), delta =
/// tgt_k - cur_nm, tau_m = (m + 0.5) / M, huber = 0.5 delta^2 if |delta| <= 1 else |delta| - 0.5.
/// (The caller divides by the count for the mean.)
pub fn qhuber_sum_host(cur: &[Vec<f64>], tgt: &[f64]) -> f64 {
    let mut total = 0.0;
    for atoms in cur {
        let m_count = atoms.len() as f64;
        for (m, &z) in atoms.iter().enumerate() {
            let tau = (m as f64 + 0.5) / m_count;
            for &t in tgt {
                let d = t - z;
                let h = if d.abs() > 1.0 { d.abs() - 0.5 } else { 0.5 * d * d };
                total += (tau - if d < 0.0 { 1.0 } else { 0.0 }).abs() * h;
            }
        }
    }
    total
}

/// |got - want| <= atol + rtol |want|, with a message.
pub fn close(what: &str, got: f64, want: f64, rtol: f64, atol: f64) {
    assert!((got - want).abs() <= atol + rtol * want.abs(), "{what}: got {got}, want {want} (diff {:e})", got - want);
}

/// f32 tolerance for values computed through a few small layers; under [`at_bf16`] the bf16
/// tolerances instead.
pub fn close32(what: &str, got: f64, want: f64) {
    if AT_BF16.get() {
        BF16_WORST.set(BF16_WORST.get().max((got - want).abs() / want.abs().max(1.0)));
        close(&format!("{what} (bf16 matmuls)"), got, want, BF16_RTOL, BF16_ATOL);
    } else {
        close(what, got, want, 1e-5, 1e-6);
    }
}

/// Relative tolerance of a value computed through bf16 matmuls against the f64 host reference
/// on the same (f32) parameters. Rounding both operands to bf16's 8 significant bits moves each
/// product by up to 2^-8 relative; the sums in a dot average much of that out. Measured on these
/// tiny networks, the worst value of any check was 6.5e-4 relative (MPG's target): 5e-3 leaves
/// room for other seeds and is still far below an error of the math itself.
pub const BF16_RTOL: f64 = 5e-3;
/// Absolute tolerance for values near zero under bf16 matmuls.
pub const BF16_ATOL: f64 = 5e-4;

thread_local! {
    static AT_BF16: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
    static BF16_WORST: std::cell::Cell<f64> = const { std::cell::Cell::new(0.0) };
}

/// Runs a test body with every matmul it traces at bf16 operand precision (the agents'
/// `matmul_precision = "bf16"`) and `close32` at the bf16 tolerances. The body must also
/// differ from the reference by more than f32's tolerance somewhere: otherwise the matmuls were
/// not rounded and the test would pass vacuously.
pub fn at_bf16(body: impl FnOnce()) {
    AT_BF16.set(true);
    BF16_WORST.set(0.0);
    graphs::ops::with_matmul_precision(graphs::ops::MatmulPrecision::Bf16, body);
    AT_BF16.set(false);
    let worst = BF16_WORST.get();
    assert!(
        worst > 1e-5,
        "under bf16 matmuls every value matched f32's tolerance (worst {worst:e}): bf16 was not in effect"
    );
    println!("bf16: worst relative difference from the f64 reference {worst:.2e} (tolerance {BF16_RTOL:e})");
}

/// Runs a test body with every dot it lowers in oneDNN custom calls (`dot_backend = "onednn"`,
/// tiny dots included), at bf16 operands where oneDNN has a bf16 kernel ([`at_bf16`]'s
/// tolerances) and at f32 otherwise. At least one oneDNN matmul must run, or the test would pass
/// on XLA's dot.
pub fn at_onednn(body: impl FnOnce()) {
    client().enable_onednn_dots().unwrap_or_else(|e| panic!("{e:#}"));
    let calls_before = graphs::onednn::calls();
    graphs::prims::with_dot_backend(graphs::prims::DotBackend::OneDnn, || {
        graphs::prims::with_onednn_every_dot(|| if graphs::onednn::bf16_supported() { at_bf16(body) } else { body() })
    });
    let calls = graphs::onednn::calls() - calls_before;
    assert!(calls > 0, "no matmul ran on oneDNN");
    println!("onednn: {calls} matmuls, kernels {:?}", graphs::onednn::implementations_used());
}

pub fn metric<'a>(m: &'a Tree<Host>, name: &str) -> &'a Host {
    m.get(name).unwrap_or_else(|| panic!("metric {name} missing (have: {:?})", m.names().collect::<Vec<_>>()))
}

/// The tiny config of `algo` on Pendulum (obs 3, act 1): hidden [8], seeds as given.
pub fn tiny_config(algo: Algo, seeds: &[u64]) -> (TrainConfig, Dims) {
    let mut cfg = default_config(algo, "Pendulum-v1");
    cfg.actor_hidden = vec![8];
    cfg.critic_hidden = vec![8];
    cfg.seeds = seeds.to_vec();
    cfg.batch_size = 4;
    (cfg, Dims { seeds: seeds.len(), obs: 3, act: 1, batch: 4 })
}
