//! `moderate`: moderate actor-critic methods and their baselines, each update step one XLA computation.
//!
//! Module map, one line each (reference documentation: `docs/`; one training step across these
//! modules: `docs/architecture.md`):
//!
//! - [`cli`]: the command line (clap): parses every subcommand, dispatches it and prints.
//! - [`env_cmd`]: `moderate env`: list, inspect, replay and benchmark the `envs` crate's tasks.
//! - [`checkpoint`]: checkpoint files: named host tensors plus provenance metadata, as safetensors.
//! - [`config`]: the training config: typed fields with the paper's defaults, load order, validation.
//! - [`metrics`]: the run's logs: `metrics.csv` / `.jsonl`, `evaluations.csv`, `bias.csv`.
//! - [`replay`]: per-seed host ring buffers and the `[S, B, ...]` batch of all seeds.
//! - [`report`]: `moderate report`: the paper's tables and figures from runs, with interval estimates.
//! - [`atomic`]: atomic file replacement, used by every writer of a whole file.
//! - [`output`]: the commands' standard output, which ends quietly when its reader goes away.
//! - [`out_guard`]: the one check of every file a command writes: never a run's file or an input.
//! - [`agents`]: the nine algorithms (one file per family), the moderate target, the typed state.
//! - [`bench`]: `moderate bench`: the array library, the training loop, seed groups, XLA:CPU backends.
//! - [`episodes`]: episodes of a fixed policy: reset seeds, the action map, the shared episode runner.
//! - [`eval`]: `moderate eval`: one entry point for a checkpoint, best actor or exported policy, with or without video.
//! - [`export`]: `moderate export`: a trained actor out of a checkpoint, written as a file.
//! - [`onnx`]: `moderate export --format onnx`: one seed's deterministic policy as an ONNX model.
//! - [`policy`]: an exported actor as a plain-Rust policy on the host (`ndarray`, no XLA).
//! - [`trained_actor`]: one seed's actor out of a checkpoint or best-actors file, as its type.
//! - [`sweep`]: `moderate sweep`: the paper's studies as plans of runs, here or as Slurm job arrays.
//! - [`tensorboard`]: TensorBoard event files, one directory per seed, fed the CSVs' rows.
//! - [`train`]: the one host training loop: programs, run directory, resume, seed groups, bias.
//! - [`video`]: `moderate eval --video`: episodes rendered offscreen into an H.264 MP4.
pub mod agents;
pub mod atomic;
pub mod bench;
pub mod checkpoint;
pub mod cli;
pub mod config;
pub mod env_cmd;
pub mod episodes;
pub mod eval;
pub mod export;
pub mod metrics;
pub mod onnx;
pub mod out_guard;
pub mod output;
pub mod policy;
pub mod replay;
pub mod report;
pub mod sweep;
pub mod tensorboard;
pub mod train;
pub mod trained_actor;
pub mod video;

/// Test helper: panics unless `text` (an error message, say) contains each of `needles`, and shows it.
#[cfg(test)]
pub(crate) fn assert_contains(text: impl std::fmt::Display, needles: &[&str]) {
    let text = text.to_string();
    for needle in needles {
        assert!(text.contains(needle), "`{needle}` not in `{text}`");
    }
}
