//! Smoke tests of the Slurm harness (`tests/slurm/mod.rs`).
mod slurm;

use std::time::{Duration, Instant};

#[test]
fn array_of_two_tasks_completes() {
    let Some(cluster) = slurm::Cluster::start_or_skip() else { return };
    let out = cluster.dir().join("out");
    std::fs::create_dir_all(&out).unwrap();
    let t0 = Instant::now();
    let wrap = format!("echo task $SLURM_ARRAY_TASK_ID > {}/$SLURM_ARRAY_TASK_ID.txt", out.display());
    let id = cluster.sbatch_wrap(&wrap, &["--array=0-1", "--mem=50M", "-o", "/dev/null"]).unwrap();
    let states = cluster.wait_done(id, Duration::from_secs(60)).unwrap();
    eprintln!("array {id} done in {:.1} s: {states:?}", t0.elapsed().as_secs_f64());
    let want: Vec<(String, String)> =
        (0..2).map(|t| (format!("{id}_{t}"), "COMPLETED".to_string())).collect();
    assert_eq!(states, want, "{}", cluster.log_tail());
    for t in 0..2 {
        let text = std::fs::read_to_string(out.join(format!("{t}.txt"))).unwrap();
        assert_eq!(text, format!("task {t}\n"));
    }
}
