//! The integration tests, one module per subject, in one test binary: one link of the crate
//! and its dependencies instead of one per file, which was most of the suite's build time.
//! Shared helpers: `harness` (agents' math), `small` (the small run most tests train),
//! `tb_reader` (TensorBoard files), `slurm` (a real one-node cluster), `sweep_common` (sweep
//! plans).

mod cli_output;
mod harness;
mod slurm;
mod small;
mod sweep_common;
mod tb_reader;

mod agents_math;
mod agents_steps;
mod bench;
mod best;
mod bias;
mod cli;
mod cli_io;
mod dot_backend;
mod env_cli;
mod gym;
mod init;
mod learning;
mod limits;
mod matmul_precision;
mod older_runs;
mod onnx;
mod out_guard;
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

/// Every Slurm scenario of this binary in turn (`slurm::in_turn` says why one test): the
/// harness's smoke tests, then `moderate sweep slurm`'s. Its name sorts before every other
/// test's because libtest starts tests in name order: started first, its two minutes, mostly
/// spent waiting on the daemons, overlap the other tests' compiles; started late, they were
/// the end of the run, on a machine otherwise idle.
#[test]
fn a_slurm_cluster_runs_every_scenario_in_turn() {
    // Each scenario by its path, as its test's name was.
    macro_rules! scenarios {
        ($($module:ident::$scenario:ident),* $(,)?) => {
            [$((concat!(stringify!($module), "::", stringify!($scenario)), $module::$scenario as fn())),*]
        };
    }
    slurm::in_turn(&scenarios![
        slurm_cluster::array_of_two_tasks_completes,
        slurm_cluster::requeue_from_outside_runs_the_job_again,
        slurm_cluster::job_requeues_itself_from_a_usr1_trap,
        slurm_cluster::array_task_requeues_itself_on_exit_75,
        slurm_cluster::time_limit_signal_reaches_the_batch_shell,
        slurm_cluster::a_panicking_scenario_stops_its_cluster_and_the_next_one_starts,
        sweep_slurm::a_two_task_array_of_pendulum_runs_completes_and_status_says_done,
        sweep_slurm::preempted_and_time_warned_tasks_requeue_resume_and_match_the_uninterrupted_runs,
    ]);
}
