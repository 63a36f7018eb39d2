//! Host replay: one f32 ring buffer per seed, uniform sampling with replacement from a seeded,
//! checkpointable RNG, and [`MultiReplay`], which gathers the [S, B, ...] batch of all seeds
//! into one contiguous buffer per field so the trainer makes one host-to-device copy per field.
//!
//! Conventions (Stable-Baselines3 `ReplayBuffer`, optimize_memory_usage = False): transitions
//! are stored raw (no normalisation); `next_obs` is the true successor, also at an episode end
//! (the trainer stores the final observation, not the reset one); `terminated` is 1.0 only for
//! a true terminal state, never for a time-limit truncation; indices are drawn uniformly from
//! [0, len) with replacement, `len` growing to `capacity` and then staying there while `pos`
//! wraps and overwrites the oldest transition.
//!
//! Memory: capacity x (2 obs_dim + action_dim + 2) f32 per seed, e.g. 1e6 x (2*11 + 3 + 2) x 4 B
//! = 108 MB for Hopper-v4, 3.1 GB for Humanoid-v4 (obs 376, action 17). The arrays are allocated
//! up front as zeroed memory; the allocator maps fresh zero pages that the OS commits only when
//! written, so resident memory grows with the fill (no reallocation, no copying), and a short
//! run with the default capacity costs only what it stores.
//!
//! Not here: what goes in (the host loop in `train`), device copies (the agents). Next to read:
//! `checkpoint.rs` (the tensors [`MultiReplay::to_tensors`] produces).

use anyhow::{bail, Context, Result};

use crate::agents::Batch;
use crate::checkpoint::{Checkpoint, HostTensor};

// ---- RNG

/// The replay's sampling generator: the envs crate's xoshiro256++ (checkpointable state).
pub use envs::rng::Rng;

// ---- One seed's ring buffer

/// The fields of a transition in storage (and checkpoint) order.
const FIELDS: [&str; 5] = ["obs", "action", "reward", "next_obs", "terminated"];

/// Transitions of one seed: structure of arrays, row i of each field is transition i.
#[derive(Clone, Debug, PartialEq)]
pub struct ReplayBuffer {
    capacity: usize,
    /// Each field's row width, [`FIELDS`] order (obs_dim, action_dim, 0, obs_dim, 0); 0 is a
    /// scalar field (one value a row, rank 1 in a checkpoint).
    widths: [usize; 5],
    /// Next row to write.
    pos: usize,
    /// Rows holding data: grows to `capacity`, then stays.
    len: usize,
    /// `[capacity, width]` each; terminated is 1.0 for a true terminal.
    data: [Vec<f32>; 5],
}

/// Bytes one transition takes: (2 obs_dim + action_dim + 2) f32.
pub fn bytes_per_transition(obs_dim: usize, action_dim: usize) -> usize {
    (2 * obs_dim + action_dim + 2) * std::mem::size_of::<f32>()
}

impl ReplayBuffer {
    /// An empty buffer of `capacity` transitions (see the module doc for memory).
    pub fn new(capacity: usize, obs_dim: usize, action_dim: usize) -> ReplayBuffer {
        assert!(capacity > 0, "replay capacity must be > 0");
        let widths = [obs_dim, action_dim, 0, obs_dim, 0];
        ReplayBuffer { capacity, widths, pos: 0, len: 0, data: widths.map(|w| vec![0.0; capacity * w.max(1)]) }
    }

    /// Stores one transition, overwriting the oldest when full. Panics on a wrong slice length
    /// (a caller bug).
    pub fn push(&mut self, obs: &[f32], action: &[f32], reward: f32, next_obs: &[f32], terminated: bool) {
        let (i, done) = (self.pos, if terminated { 1.0 } else { 0.0 });
        for (k, src) in [obs, action, &[reward], next_obs, &[done]].into_iter().enumerate() {
            let w = self.widths[k].max(1);
            assert_eq!(src.len(), w, "{} length", FIELDS[k]);
            self.data[k][i * w..(i + 1) * w].copy_from_slice(src);
        }
        self.pos = (i + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
    }

    /// Draws `out.len()` indices uniformly from [0, len) with replacement (SB3
    /// `np.random.randint(0, upper_bound, size=batch_size)`). Panics when empty.
    pub fn sample_indices(&self, rng: &mut Rng, out: &mut [usize]) {
        assert!(self.len > 0, "sampling from an empty replay buffer");
        out.fill_with(|| rng.below(self.len as u64) as usize);
    }

    /// Copies the rows `indices` into the batch slices, [`FIELDS`] order: obs and next_obs
    /// [B, obs_dim], action [B, action_dim], reward and terminated [B].
    pub fn gather(&self, indices: &[usize], out: [&mut [f32]; 5]) {
        for (k, dst) in out.into_iter().enumerate() {
            let (w, src) = (self.widths[k].max(1), &self.data[k]);
            assert_eq!(dst.len(), indices.len() * w, "{} slot size", FIELDS[k]);
            for (j, &i) in indices.iter().enumerate() {
                debug_assert!(i < self.len);
                dst[j * w..(j + 1) * w].copy_from_slice(&src[i * w..(i + 1) * w]);
            }
        }
    }

    /// The next observation of the transition stored last, if any.
    pub fn last_next_obs(&self) -> Option<&[f32]> {
        let (last, o) = ((self.pos + self.capacity - 1) % self.capacity, self.widths[3]);
        (self.len > 0).then(|| &self.data[3][last * o..(last + 1) * o])
    }

    /// Each field's shape with `len` rows: `[len, width]`, or `[len]` for a scalar field.
    fn shape(&self, k: usize, len: usize) -> Vec<usize> {
        if self.widths[k] == 0 {
            vec![len]
        } else {
            vec![len, self.widths[k]]
        }
    }

    /// The filled part as checkpoint tensors under `prefix` (`{prefix}.obs` [len, obs_dim], ...,
    /// `{prefix}.pos_len_capacity` u64 [3]), borrowing the data: nothing is copied. Rows are in
    /// storage order, so a full buffer is written whole and `pos` says where the ring resumes.
    pub fn to_tensors(&self, prefix: &str) -> Vec<(String, HostTensor<'_>)> {
        let n = self.len;
        let mut out: Vec<_> = (0..5)
            .map(|k| {
                let rows = &self.data[k][..n * self.widths[k].max(1)];
                (format!("{prefix}.{}", FIELDS[k]), HostTensor::borrowed(self.shape(k, n), rows))
            })
            .collect();
        let meta = [self.pos as u64, n as u64, self.capacity as u64];
        out.push((format!("{prefix}.pos_len_capacity"), HostTensor::from_slice(vec![3], &meta)));
        out
    }

    /// Rebuilds a buffer from [`ReplayBuffer::to_tensors`]'s tensors, taking them out of `ckpt`
    /// one at a time so each is freed once copied. Errors name the tensor and what is wrong
    /// (another capacity or width than this run's, an inconsistent position).
    pub fn from_tensors(
        ckpt: &mut Checkpoint<'_>,
        prefix: &str,
        capacity: usize,
        obs_dim: usize,
        action_dim: usize,
    ) -> Result<ReplayBuffer> {
        let meta = ckpt
            .take(&format!("{prefix}.pos_len_capacity"))?
            .to_vec::<u64>()
            .with_context(|| format!("tensor `{prefix}.pos_len_capacity`"))?;
        let [pos, len, cap] = <[u64; 3]>::try_from(meta.as_slice())
            .map_err(|_| anyhow::anyhow!("tensor `{prefix}.pos_len_capacity` must hold 3 values"))?
            .map(|v| v as usize);
        if cap != capacity {
            bail!("replay `{prefix}` has capacity {cap}, this run's buffer_size is {capacity}");
        }
        if len > cap || pos >= cap || (len < cap && pos != len) {
            bail!("replay `{prefix}`: pos {pos}, len {len} are inconsistent with capacity {cap}");
        }
        let mut buf = ReplayBuffer::new(capacity, obs_dim, action_dim);
        (buf.pos, buf.len) = (pos, len);
        for (k, field) in FIELDS.iter().enumerate() {
            let name = format!("{prefix}.{field}");
            let t = ckpt.take(&name)?;
            let want = buf.shape(k, len);
            if t.shape != want {
                bail!("tensor `{name}` has shape {:?}, this run expects {want:?}", t.shape);
            }
            t.copy_to(&mut buf.data[k][..t.numel()]).with_context(|| format!("tensor `{name}`"))?;
        }
        Ok(buf)
    }
}

// ---- Batches and the multi-seed replay

/// Seed `k`'s rows of a host batch `[S, B, ...]` of `seeds` seeds: B rows of each field.
fn slot(batch: &mut Batch<Vec<f32>>, seeds: usize, k: usize) -> [&mut [f32]; 5] {
    [&mut batch.obs, &mut batch.action, &mut batch.reward, &mut batch.next_obs, &mut batch.terminated].map(|v| {
        let n = v.len() / seeds;
        &mut v[k * n..(k + 1) * n]
    })
}

/// The stream id of replay sampling in [`Rng::from_stream`] ("replay").
pub const REPLAY_STREAM: u64 = 0x7265_706c_6179;

/// S independent replay buffers, one per seed, each with its own sampling RNG seeded from the
/// seed alone: seed k samples the same indices whether it trains alone or beside others.
#[derive(Clone, Debug)]
pub struct MultiReplay {
    buffers: Vec<ReplayBuffer>,
    rngs: Vec<Rng>,
    /// Scratch for one seed's sampled indices (reused; not state).
    indices: Vec<usize>,
}

impl PartialEq for MultiReplay {
    /// Equal stored transitions, positions and RNG states (the scratch is ignored).
    fn eq(&self, other: &Self) -> bool {
        self.buffers == other.buffers && self.rngs == other.rngs
    }
}

impl MultiReplay {
    /// Empty buffers for `seeds` (each `capacity` transitions).
    pub fn new(seeds: &[u64], capacity: usize, obs_dim: usize, action_dim: usize) -> MultiReplay {
        MultiReplay {
            buffers: seeds.iter().map(|_| ReplayBuffer::new(capacity, obs_dim, action_dim)).collect(),
            rngs: seeds.iter().map(|&s| Rng::from_stream(s, REPLAY_STREAM)).collect(),
            indices: Vec::new(),
        }
    }

    /// Seed `k`'s buffer.
    pub fn buffer(&self, k: usize) -> &ReplayBuffer {
        &self.buffers[k]
    }

    /// Stores one transition of seed `k`.
    pub fn push(&mut self, k: usize, obs: &[f32], action: &[f32], reward: f32, next_obs: &[f32], terminated: bool) {
        self.buffers[k].push(obs, action, reward, next_obs, terminated);
    }

    /// Samples B transitions per seed (uniform, with replacement, from each seed's own RNG)
    /// into `batch` (`[S, B, ...]`, B from its size), seed k at rows [k B, (k+1) B).
    pub fn sample(&mut self, batch: &mut Batch<Vec<f32>>) {
        let seeds = self.buffers.len();
        let batch_size = batch.reward.len() / seeds;
        assert_eq!(batch.reward.len(), seeds * batch_size, "batch seeds");
        self.indices.resize(batch_size, 0);
        for (k, (buf, rng)) in self.buffers.iter().zip(&mut self.rngs).enumerate() {
            buf.sample_indices(rng, &mut self.indices);
            buf.gather(&self.indices, slot(batch, seeds, k));
        }
    }

    /// Every buffer and RNG state as checkpoint tensors: `replay.{k}.*` (borrowed, see
    /// [`ReplayBuffer::to_tensors`]) and `replay.{k}.rng` (u64 [4]).
    pub fn to_tensors(&self) -> Vec<(String, HostTensor<'_>)> {
        let mut out = Vec::new();
        for (k, (buf, rng)) in self.buffers.iter().zip(&self.rngs).enumerate() {
            out.extend(buf.to_tensors(&format!("replay.{k}")));
            out.push((format!("replay.{k}.rng"), HostTensor::from_slice(vec![4], &rng.state())));
        }
        out
    }

    /// Restores what [`MultiReplay::to_tensors`] wrote, for `seeds` seeds of this run's sizes,
    /// removing the tensors from `ckpt` as it goes.
    pub fn from_tensors(
        ckpt: &mut Checkpoint<'_>,
        seeds: usize,
        capacity: usize,
        obs_dim: usize,
        action_dim: usize,
    ) -> Result<MultiReplay> {
        let mut buffers = Vec::with_capacity(seeds);
        let mut rngs = Vec::with_capacity(seeds);
        for k in 0..seeds {
            let prefix = format!("replay.{k}");
            buffers.push(ReplayBuffer::from_tensors(ckpt, &prefix, capacity, obs_dim, action_dim)?);
            let state = ckpt.take(&format!("{prefix}.rng"))?.to_vec::<u64>()?;
            let state = <[u64; 4]>::try_from(state.as_slice())
                .map_err(|_| anyhow::anyhow!("tensor `{prefix}.rng` must hold 4 values"))?;
            rngs.push(Rng::from_state(state).with_context(|| format!("tensor `{prefix}.rng`"))?);
        }
        if ckpt.tensors.contains_key(&format!("replay.{seeds}.obs")) {
            bail!("checkpoint has replay buffers for more than {seeds} seeds");
        }
        Ok(MultiReplay { buffers, rngs, indices: Vec::new() })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn transition(i: usize) -> ([f32; 3], [f32; 2], f32, [f32; 3], bool) {
        let x = i as f32;
        ([x, x + 0.1, x + 0.2], [-x, x * 2.0], x * 10.0, [x + 1.0, x + 1.1, x + 1.2], i.is_multiple_of(7))
    }

    fn push(buf: &mut ReplayBuffer, i: usize) {
        let (o, a, r, n, d) = transition(i);
        buf.push(&o, &a, r, &n, d);
    }

    /// A zeroed batch of obs width 3 and action width 2.
    fn host_batch(seeds: usize, batch: usize) -> Batch<Vec<f32>> {
        Batch::zeros(crate::agents::Dims { seeds, obs: 3, act: 2, batch })
    }

    #[test]
    fn ring_wraps_around() {
        let mut buf = ReplayBuffer::new(4, 3, 2);
        assert_eq!(buf.len, 0);
        (0..3).for_each(|i| push(&mut buf, i));
        assert_eq!((buf.len, buf.pos), (3, 3));
        (3..6).for_each(|i| push(&mut buf, i));
        // Rows now hold transitions 4, 5, 2, 3.
        assert_eq!((buf.len, buf.pos), (4, 2));
        let mut batch = host_batch(1, 4);
        buf.gather(&[0, 1, 2, 3], slot(&mut batch, 1, 0));
        assert_eq!(batch.reward, vec![40.0, 50.0, 20.0, 30.0]);
        assert_eq!(batch.obs[..3], [4.0, 4.1, 4.2]);
        assert_eq!(batch.next_obs[3..6], [6.0, 6.1, 6.2]);
        assert_eq!(batch.action[4..6], [-2.0, 4.0]);
        assert_eq!(batch.terminated, vec![0.0, 0.0, 0.0, 0.0]);
        push(&mut buf, 7); // terminal, goes to row 2
        buf.gather(&[2], slot(&mut host_batch(1, 1), 1, 0));
        assert_eq!(buf.data[4][2], 1.0);
    }

    #[test]
    fn sampling_stays_within_fill() {
        let mut buf = ReplayBuffer::new(1000, 3, 2);
        (0..10).for_each(|i| push(&mut buf, i));
        let mut rng = Rng::new(0);
        let mut idx = vec![0; 5000];
        buf.sample_indices(&mut rng, &mut idx);
        assert!(idx.iter().all(|&i| i < 10));
        assert!((0..10).all(|v| idx.contains(&v)), "with replacement over the whole fill");
    }

    #[test]
    fn multi_seed_matches_single_seed() {
        let mut multi = MultiReplay::new(&[3, 5], 50, 3, 2);
        let mut single = MultiReplay::new(&[5], 50, 3, 2);
        for i in 0..80 {
            multi.push(0, &[0.0; 3], &[0.0; 2], -1.0, &[0.0; 3], false);
            let (o, a, r, n, d) = transition(i);
            multi.push(1, &o, &a, r, &n, d);
            single.push(0, &o, &a, r, &n, d);
        }
        let mut bm = host_batch(2, 16);
        let mut bs = host_batch(1, 16);
        for _ in 0..5 {
            multi.sample(&mut bm);
            single.sample(&mut bs);
            assert_eq!(slot(&mut bm, 2, 1), slot(&mut bs, 1, 0));
            assert!(bm.reward[..16].iter().all(|&r| r == -1.0));
        }
    }

    /// The bytes of a checkpoint holding `replay`'s tensors.
    fn to_bytes(replay: &MultiReplay) -> Vec<u8> {
        let mut ckpt = Checkpoint::default();
        replay.to_tensors().into_iter().for_each(|(name, t)| ckpt.insert(name, t));
        ckpt.to_bytes().unwrap()
    }

    #[test]
    fn checkpoint_round_trip_continues_identically() {
        for pushes in [0usize, 7, 23] {
            let mut a = MultiReplay::new(&[0, 1], 10, 3, 2);
            for i in 0..pushes {
                let (o, act, r, n, d) = transition(i);
                a.push(i % 2, &o, &act, r, &n, d);
            }
            let mut batch = host_batch(2, 4);
            if pushes > 2 {
                a.sample(&mut batch); // advance the RNGs
            }
            let mut loaded = Checkpoint::from_bytes(&to_bytes(&a)).unwrap();
            let mut b = MultiReplay::from_tensors(&mut loaded, 2, 10, 3, 2).unwrap();
            assert!(loaded.tensors.is_empty(), "every replay tensor consumed");
            let fill = |r: &MultiReplay| r.buffers.iter().map(|x| (x.len, x.pos)).collect::<Vec<_>>();
            assert_eq!(fill(&b), fill(&a));
            for i in 100..113 {
                let (o, act, r, n, d) = transition(i);
                a.push(i % 2, &o, &act, r, &n, d);
                b.push(i % 2, &o, &act, r, &n, d);
            }
            assert_eq!(a, b, "after {pushes} pushes");
            let mut batch_b = batch.clone();
            a.sample(&mut batch);
            b.sample(&mut batch_b);
            assert_eq!(batch, batch_b);
        }
    }

    #[test]
    fn checkpoint_mismatch_is_refused() {
        let mut a = MultiReplay::new(&[0], 10, 3, 2);
        a.push(0, &[1.0; 3], &[1.0; 2], 1.0, &[1.0; 3], false);
        let bytes = to_bytes(&a);
        let load = || Checkpoint::from_bytes(&bytes).unwrap();
        let err = MultiReplay::from_tensors(&mut load(), 1, 20, 3, 2).unwrap_err().to_string();
        assert!(err.contains("capacity 10") && err.contains("buffer_size is 20"), "{err}");
        let err = MultiReplay::from_tensors(&mut load(), 1, 10, 4, 2).unwrap_err().to_string();
        assert!(err.contains("replay.0.obs") && err.contains("[1, 4]"), "{err}");
        let err = MultiReplay::from_tensors(&mut load(), 2, 10, 3, 2).unwrap_err().to_string();
        assert!(err.contains("replay.1.pos_len_capacity"), "{err}");
    }

    #[test]
    fn bytes_per_transition_documented() {
        assert_eq!(bytes_per_transition(11, 3), 108);
        assert_eq!(bytes_per_transition(376, 17), 3084);
    }
}
