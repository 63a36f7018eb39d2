//! The init program as runs execute it, its integer part folded on the host (`graphs::fold`),
//! against the same traced init compiled whole: bit for bit, for a deterministic-actor agent
//! (MPG-SD: actor and critic targets, twin critics, protester) and a distributional stochastic
//! one (MQC: Gaussian actor, five atom critics, protester, log-alpha), two seeds each. The
//! seconds each took to compile and run are printed.

use graphs::jit::{compile, run_init};
use graphs::pytree::{self, Pytree};
use graphs::random::{key_words, threefry2x32_host};
use graphs::{DType, Graph};
use moderate::agents::{make_agent, Dims};
use moderate::config::{default_config, Algo};
use std::time::Instant;

fn folded_init_equals_the_whole_program(algo: Algo) {
    let client = graphs::pjrt::Client::cpu().unwrap();
    let mut cfg = default_config(algo, "Pendulum-v1");
    cfg.actor_hidden = vec![16, 16];
    cfg.critic_hidden = vec![16, 16];
    let dims = Dims { seeds: 2, obs: 3, act: 1, batch: 8 };
    let agent = make_agent(&cfg, dims);
    let words: Vec<u32> = [3u64, 4].iter().flat_map(|&s| threefry2x32_host(key_words(s), [0, 0x696e_6974])).collect();
    let key = client.buffer(&words, &[2, 2]).unwrap();

    let t = Instant::now();
    let g = Graph::new();
    let k = g.input(DType::U32, &[2, 2]);
    let state = agent.init(&k);
    let names = pytree::names(&state.map_ref(&mut |t| t.aval().clone()));
    let outs: Vec<_> = pytree::leaves(&state).into_iter().cloned().collect();
    let whole = compile(&client, &g, &outs, &[]).unwrap().execute_borrowed(&[&key]).unwrap();
    let whole_s = t.elapsed().as_secs_f64();

    let t = Instant::now();
    let folded = pytree::into_leaves(run_init(&client, &[&key], |_, k| agent.init(&k[0])).unwrap());
    let folded_s = t.elapsed().as_secs_f64();
    println!("INIT {algo}: whole {whole_s:.2} s, folded {folded_s:.2} s ({} leaves)", names.len());

    assert_eq!(folded.len(), whole.len());
    for ((a, b), name) in folded.iter().zip(&whole).zip(&names) {
        assert_eq!(a.aval(), b.aval(), "{name}");
        assert_eq!(a.to_host_bytes().unwrap(), b.to_host_bytes().unwrap(), "{name} ({}) differs", a.aval());
    }
}

#[test]
fn mpg_sd_init_folded_equals_the_whole_program() {
    folded_init_equals_the_whole_program(Algo::MpgSd)
}

#[test]
fn mqc_init_folded_equals_the_whole_program() {
    folded_init_equals_the_whole_program(Algo::Mqc)
}
