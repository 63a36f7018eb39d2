//! The up-front memory estimate of a run, checked by the trainer's [`preflight`](super::preflight)
//! before any run directory, replay or compiled program exists, so that a configuration that
//! cannot fit is an error naming its field, not an allocation abort or the kernel's OOM killer.
//!
//! The estimate, in bytes, with `S` seeds, f32 = 4 B, `P(net)` a network's parameter count
//! (`sum over layers a x b + b` of its sizes `[in, hidden..., out]`) and `W(net)` the sum of its
//! sizes (the activations of one sample in one forward pass):
//!
//! - replay: `S x buffer_size x (2 obs + act + 2) x 4` (`replay::bytes_per_transition`), in
//!   full: the zeroed arrays are committed page by page as they fill, but a run that fills its
//!   buffer needs all of it, and Linux refuses a zeroed allocation far beyond RAM + swap anyway.
//! - state: `S x 4 x (3 P + targets)`: parameters and both Adam moments of the actor, every
//!   critic and the protester, plus a target copy of every critic (and of the deterministic
//!   actor); log(alpha) and the counters are noise.
//! - update temporaries (XLA's, a rough factor): one gradient per parameter, `S x 4 x P`, plus
//!   the activations kept for the backward pass and their gradients,
//!   `S x batch_size x 4 x 2 x passes x W` per network, with 3 passes for each critic (target,
//!   loss, actor loss) and for the actor (next action, action, its loss), 2 for the protester.
//! - the batch: `S x batch_size x (2 obs + act + 2) x 4`, twice (the host copy and the device's).
//!
//! Available: the kernel's `MemAvailable` (/proc/meminfo), or the cgroup's room if less (its
//! limit minus its usage less the reclaimable inactive file cache); where neither can be read
//! (not Linux) nothing is refused. Sizes use checked arithmetic: an absurd width or capacity is
//! "more than 16 EiB", never a wrapped small number.

use anyhow::{bail, Result};

use crate::config::{Family, TrainConfig};
use crate::replay::bytes_per_transition;

/// Bytes, or `None` when the count does not fit in 64 bits.
type Bytes = Option<u64>;

fn add(a: Bytes, b: Bytes) -> Bytes {
    a?.checked_add(b?)
}

fn mul(a: Bytes, b: u64) -> Bytes {
    a?.checked_mul(b)
}

/// `[in, hidden..., out]`.
fn sizes(input: usize, hidden: &[usize], output: usize) -> Vec<u64> {
    std::iter::once(input).chain(hidden.iter().copied()).chain([output]).map(|n| n as u64).collect()
}

/// Parameters of an MLP of these sizes.
fn params(sizes: &[u64]) -> Bytes {
    sizes.windows(2).try_fold(0u64, |acc, w| acc.checked_add(w[0].checked_mul(w[1])?.checked_add(w[1])?))
}

/// Activations of one sample through an MLP of these sizes.
fn width(sizes: &[u64]) -> Bytes {
    sizes.iter().try_fold(0u64, |acc, &n| acc.checked_add(n))
}

const F32: u64 = 4;

/// One network's share: its state (parameters, Adam moments, target copies) and temporaries
/// (its gradient, its activations over `passes` forward passes and their gradients).
fn network(sizes: &[u64], copies: u64, passes: u64, batch: u64) -> (Bytes, Bytes) {
    let p = params(sizes);
    let state = mul(mul(p, copies), F32);
    let grads = mul(p, F32);
    let activations = mul(mul(mul(mul(width(sizes), batch), passes), 2), F32);
    (state, add(grads, activations))
}

/// The estimate per part, in bytes for all seeds.
#[derive(Clone, Debug, PartialEq)]
pub struct Estimate {
    pub replay: Bytes,
    pub batch: Bytes,
    /// Parameters, Adam moments and targets of the actor.
    pub actor_state: Bytes,
    /// Those of every critic and the protester.
    pub critics_state: Bytes,
    pub actor_temporaries: Bytes,
    pub critic_temporaries: Bytes,
    /// The whole: the sum of the parts.
    pub total: Bytes,
    /// The field to change, (name, value as written): the one whose default saves the most
    /// (`--n-critics 100000` names n_critics, not the batch its critics' temporaries scale
    /// with), or for a config at its defaults the field behind the largest part.
    pub field: (&'static str, String),
}

/// The estimate of `cfg` for an env with observations of `obs` and actions of `act` values.
pub fn estimate(cfg: &TrainConfig, obs: usize, act: usize) -> Estimate {
    let mut e = parts(cfg, obs, act);
    e.field = blame(cfg, obs, act, e.total).unwrap_or_else(|| largest_part_field(cfg, &e));
    e
}

/// The estimate's parts and total (its `field` left empty).
fn parts(cfg: &TrainConfig, obs: usize, act: usize) -> Estimate {
    let seeds = cfg.seeds.len() as u64;
    let batch = cfg.batch_size as u64;
    let transition = mul(add(mul(Some(obs as u64), 2), Some(act as u64 + 2)), F32);
    let per_seed = |b: Bytes| mul(b, seeds);
    debug_assert_eq!(transition, Some(bytes_per_transition(obs, act) as u64));

    let family = cfg.algo.family();
    let deterministic = matches!(family, Family::Ddpg | Family::Td3);
    // The Gaussian actor's two heads are one output layer of 2 act values.
    let actor_out = if deterministic { act } else { 2 * act };
    let critic_out = if family == Family::Tqc { cfg.n_quantiles } else { 1 };
    let (actor_state, actor_tmp) =
        network(&sizes(obs, &cfg.actor_hidden, actor_out), if deterministic { 4 } else { 3 }, 3, batch);
    let (critic_state, critic_tmp) = network(&sizes(obs + act, &cfg.critic_hidden, critic_out), 4, 3, batch);
    let n = cfg.n_critics as u64;
    let (mut critics_state, mut critics_tmp) = (mul(critic_state, n), mul(critic_tmp, n));
    if cfg.algo.is_moderate() {
        let (s, t) = network(&sizes(obs, &cfg.critic_hidden, 1), 3, 2, batch);
        (critics_state, critics_tmp) = (add(critics_state, s), add(critics_tmp, t));
    }
    let mut e = Estimate {
        replay: per_seed(mul(transition, cfg.buffer_size as u64)),
        batch: per_seed(mul(mul(transition, batch), 2)),
        actor_state: per_seed(actor_state),
        critics_state: per_seed(critics_state),
        actor_temporaries: per_seed(actor_tmp),
        critic_temporaries: per_seed(critics_tmp),
        total: None,
        field: ("", String::new()),
    };
    e.total = [e.replay, e.batch, e.actor_state, e.critics_state, e.actor_temporaries, e.critic_temporaries]
        .into_iter()
        .fold(Some(0), add);
    e
}

/// An overflowed size is larger than any that fits.
fn key(b: Bytes) -> u128 {
    b.map_or(u128::MAX, u128::from)
}

/// The field whose return to its default (`default_config`'s, one seed for `seeds`) shrinks
/// the total most, as `(name, value as written)`: the field to change. None when no field is
/// off its default in a way that costs memory.
fn blame(cfg: &TrainConfig, obs: usize, act: usize, total: Bytes) -> Option<(&'static str, String)> {
    let paper = crate::config::default_config(cfg.algo, &cfg.env);
    type Reset = fn(&mut TrainConfig, &TrainConfig);
    let resets: [(&'static str, String, Reset); 7] = [
        ("buffer_size", cfg.buffer_size.to_string(), |c, p| c.buffer_size = p.buffer_size),
        ("batch_size", cfg.batch_size.to_string(), |c, p| c.batch_size = p.batch_size),
        ("n_critics", cfg.n_critics.to_string(), |c, p| c.n_critics = p.n_critics),
        ("n_quantiles", cfg.n_quantiles.to_string(), |c, p| c.n_quantiles = p.n_quantiles),
        ("actor_hidden", format!("{:?}", cfg.actor_hidden), |c, p| c.actor_hidden = p.actor_hidden.clone()),
        ("critic_hidden", format!("{:?}", cfg.critic_hidden), |c, p| c.critic_hidden = p.critic_hidden.clone()),
        ("seeds", format!("{:?}", cfg.seeds), |c, _| c.seeds.truncate(1)),
    ];
    let mut best: Option<(u128, &'static str, String)> = None;
    for (name, value, reset) in resets {
        let mut c = cfg.clone();
        reset(&mut c, &paper);
        let saved = key(total).saturating_sub(key(parts(&c, obs, act).total));
        if saved > 0 && best.as_ref().is_none_or(|b| saved > b.0) {
            best = Some((saved, name, value));
        }
    }
    best.map(|(_, name, value)| (name, value))
}

/// The field behind the largest part (replay, batch, actor state, critics' state, actor and
/// critic temporaries, in that order), for a config at its defaults that still does not fit.
fn largest_part_field(cfg: &TrainConfig, p: &Estimate) -> (&'static str, String) {
    let temporaries_field = |hidden: &'static str, h: &[usize]| {
        if cfg.batch_size >= h.iter().copied().max().unwrap_or(0) {
            ("batch_size", cfg.batch_size.to_string())
        } else {
            (hidden, format!("{h:?}"))
        }
    };
    let parts = [
        (key(p.replay), ("buffer_size", cfg.buffer_size.to_string())),
        (key(p.batch), ("batch_size", cfg.batch_size.to_string())),
        (key(p.actor_state), ("actor_hidden", format!("{:?}", cfg.actor_hidden))),
        (key(p.critics_state), ("critic_hidden", format!("{:?}", cfg.critic_hidden))),
        (key(p.actor_temporaries), temporaries_field("actor_hidden", &cfg.actor_hidden)),
        (key(p.critic_temporaries), temporaries_field("critic_hidden", &cfg.critic_hidden)),
    ];
    parts.into_iter().max_by_key(|(k, _)| *k).expect("six parts").1
}

/// Memory the run may use, and where the figure comes from.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Available {
    pub bytes: u64,
    pub source: &'static str,
}

/// `MemAvailable`, or the cgroup's room where that is smaller; `None` where neither is known.
pub fn available() -> Option<Available> {
    let meminfo = std::fs::read_to_string("/proc/meminfo").ok().and_then(|t| {
        let line = t.lines().find(|l| l.starts_with("MemAvailable:"))?;
        let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
        Some(Available { bytes: kib.saturating_mul(1024), source: "MemAvailable in /proc/meminfo" })
    });
    [meminfo, cgroup_room()].into_iter().flatten().min_by_key(|a| a.bytes)
}

/// The cgroup's limit minus its usage not counting inactive file cache (v2, then v1).
fn cgroup_room() -> Option<Available> {
    let read = |p: &str| std::fs::read_to_string(p).ok();
    let num = |p: &str| read(p)?.trim().parse::<u64>().ok();
    let stat = |p: &str, key: &str| {
        read(p)?.lines().find_map(|l| l.strip_prefix(key)?.strip_prefix(' ')?.trim().parse::<u64>().ok())
    };
    let room = |limit: u64, usage: u64, inactive: Option<u64>, source| Available {
        bytes: limit.saturating_sub(usage.saturating_sub(inactive.unwrap_or(0))),
        source,
    };
    // v2: "max" (no limit) does not parse, which is what it means here.
    if let (Some(limit), Some(usage)) = (num("/sys/fs/cgroup/memory.max"), num("/sys/fs/cgroup/memory.current")) {
        let inactive = stat("/sys/fs/cgroup/memory.stat", "inactive_file");
        return Some(room(limit, usage, inactive, "the cgroup's memory.max less memory.current"));
    }
    let v1 = "/sys/fs/cgroup/memory";
    let (limit, usage) = (num(&format!("{v1}/memory.limit_in_bytes"))?, num(&format!("{v1}/memory.usage_in_bytes"))?);
    // v1 writes "no limit" as a huge number near i64::MAX.
    (limit < 1 << 60).then(|| {
        let inactive = stat(&format!("{v1}/memory.stat"), "total_inactive_file");
        room(limit, usage, inactive, "the cgroup's memory.limit_in_bytes less its usage")
    })
}

/// Bytes in binary units, three significant digits: `108 MiB`, `1.50 TiB`.
pub fn show(b: Bytes) -> String {
    let Some(b) = b else { return "more than 16 EiB".into() };
    const UNITS: [&str; 7] = ["B", "KiB", "MiB", "GiB", "TiB", "PiB", "EiB"];
    let mut x = b as f64;
    let mut u = 0;
    while x >= 1024.0 && u + 1 < UNITS.len() {
        x /= 1024.0;
        u += 1;
    }
    match u {
        0 => format!("{b} B"),
        _ if x >= 100.0 => format!("{x:.0} {}", UNITS[u]),
        _ if x >= 10.0 => format!("{x:.1} {}", UNITS[u]),
        _ => format!("{x:.2} {}", UNITS[u]),
    }
}

/// Refuses `cfg` when its estimate exceeds `available`, naming the field to change
/// ([`Estimate::field`]), the bytes needed and the bytes available.
pub fn check(cfg: &TrainConfig, obs: usize, act: usize, available: Option<Available>) -> Result<()> {
    let e = estimate(cfg, obs, act);
    let Some(avail) = available else { return Ok(()) };
    if e.total.is_some_and(|t| t <= avail.bytes) {
        return Ok(());
    }
    let (name, value) = &e.field;
    let seeds = cfg.seeds.len();
    bail!(
        "{name} = {value}: this run needs about {} of memory, but {} is available ({}): \
         replay {} ({seeds} seed(s) x buffer_size {} x {} B per transition of {}), networks and \
         Adam state {}, update temporaries about {} (actor {}, critics {}), batches {}",
        show(e.total),
        show(Some(avail.bytes)),
        avail.source,
        show(e.replay),
        cfg.buffer_size,
        bytes_per_transition(obs, act),
        cfg.env,
        show(add(e.actor_state, e.critics_state)),
        show(add(e.actor_temporaries, e.critic_temporaries)),
        show(e.actor_temporaries),
        show(e.critic_temporaries),
        show(e.batch),
    );
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{default_config, Algo};

    const GIB: u64 = 1 << 30;

    fn budget(bytes: u64) -> Option<Available> {
        Some(Available { bytes, source: "test" })
    }

    #[test]
    fn the_estimate_counts_what_the_doc_says() {
        // SAC on Hopper-v4 (obs 11, act 3), one seed, the paper's sizes.
        let c = default_config(Algo::Sac, "Hopper-v4");
        let e = estimate(&c, 11, 3);
        assert_eq!(e.replay, Some(1_000_000 * 108));
        let actor = (11 * 256 + 256) + (256 * 256 + 256) + (256 * 6 + 6);
        let critic = (14 * 256 + 256) + (256 * 256 + 256) + (256 + 1);
        assert_eq!(add(e.actor_state, e.critics_state), Some(4 * (3 * actor + 2 * 4 * critic)));
        let actor_tmp = 4 * actor + 256 * 3 * 2 * 4 * (11 + 256 + 256 + 6);
        assert_eq!(e.actor_temporaries, Some(actor_tmp));
        assert_eq!(e.batch, Some(2 * 256 * 108));
        assert_eq!(e.field.0, "buffer_size");
        check(&c, 11, 3, budget(GIB)).unwrap();
        check(&c, 11, 3, None).unwrap();
    }

    #[test]
    fn absurd_sizes_overflow_to_a_refusal_naming_the_field() {
        let mut c = default_config(Algo::Td3, "Hopper-v4");
        c.critic_hidden = vec![usize::MAX, usize::MAX];
        let e = estimate(&c, 11, 3);
        assert_eq!((e.total, e.field.0), (None, "critic_hidden"));
        let err = check(&c, 11, 3, budget(u64::MAX)).unwrap_err().to_string();
        assert!(err.starts_with("critic_hidden = [18446744073709551615, 18446744073709551615]: "), "{err}");
        assert!(err.contains("more than 16 EiB"), "{err}");

        let mut c = default_config(Algo::Sac, "Hopper-v4");
        c.buffer_size = 1_000_000_000_000;
        let err = check(&c, 11, 3, budget(64 * GIB)).unwrap_err().to_string();
        assert!(err.starts_with("buffer_size = 1000000000000: this run needs about 98.2 TiB"), "{err}");
        assert!(err.contains("64.0 GiB is available (test)"), "{err}");

        let mut c = default_config(Algo::Sac, "Hopper-v4");
        c.batch_size = 100_000_000;
        c.buffer_size = c.batch_size;
        assert_eq!(estimate(&c, 11, 3).field.0, "batch_size");
    }

    #[test]
    fn the_field_named_is_the_one_whose_default_saves_the_most() {
        // 100 critics of the paper's sizes: their temporaries scale with batch_size too, but
        // batch_size is at its default; n_critics is what makes the run large.
        let mut c = default_config(Algo::Sac, "Hopper-v4");
        c.n_critics = 100;
        let err = check(&c, 11, 3, budget(64 << 20)).unwrap_err().to_string();
        assert!(err.starts_with("n_critics = 100: this run needs about "), "{err}");
        // Five seeds of the default sizes that do not fit: the seeds multiply every part.
        let mut c = default_config(Algo::Sac, "Hopper-v4");
        c.seeds = vec![0, 1, 2, 3, 4];
        assert_eq!(estimate(&c, 11, 3).field, ("seeds", "[0, 1, 2, 3, 4]".to_string()));
        // At its defaults, the largest part's field.
        assert_eq!(estimate(&default_config(Algo::Sac, "Hopper-v4"), 11, 3).field.0, "buffer_size");
    }

    #[test]
    fn bytes_are_shown_in_binary_units() {
        assert_eq!(show(Some(999)), "999 B");
        assert_eq!(show(Some(108_000_000)), "103 MiB");
        assert_eq!(show(Some(3 * GIB / 2)), "1.50 GiB");
        assert_eq!(show(None), "more than 16 EiB");
    }
}
