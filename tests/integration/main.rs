//! The integration tests, one module per subject, in one test binary: one link of the crate
//! and its dependencies instead of one per file, which was most of the suite's build time.
//! Shared helpers: `harness` (agents' math), `tb_reader` (TensorBoard files), `slurm` (a real
//! one-node cluster), `sweep_common` (sweep plans).

mod cli_output;
mod harness;
mod slurm;
mod sweep_common;
mod tb_reader;

mod agents_math;
mod bench;
mod best;
mod bias;
mod cli;
mod cli_io;
mod dot_backend;
mod env_cli;
mod learning;
mod limits;
mod matmul_precision;
mod onnx;
mod reliability;
mod report;
mod run_dir;
mod sb3_parity;
mod slurm_cluster;
mod sweep;
mod sweep_slurm;
mod tensorboard;
mod train;
mod ux;
mod video;
