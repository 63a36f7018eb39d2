//! The report's input: the runs of a plan directory (`plan.json`, each run filling the study cells
//! the plan names) or of run directories (given, or found below a directory), each read as far
//! as it got: missing files, a damaged file and a non-finite score are a `problem` the report
//! shows, never an error; a run directory whose `config.toml` cannot be read is [`Unreadable`].
//! Configs from older builds read with the values their runs had (`config/mod.rs`).

use crate::config::{default_config, Algo, ProtesterActions, TrainConfig};
use crate::metrics::{read_rows, BiasRow, EvalRow, RunLog};
use crate::sweep::Plan;
use crate::train::Summary;
use anyhow::{anyhow, bail, Result};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// A study cell a run fills: (study, env, algo, variant), e.g. ("table4", "Ant-v4", tqc, "N=3").
pub type StudyCell = (String, String, Algo, String);

/// One run directory as read.
#[derive(Clone, Debug)]
pub struct Run {
    pub dir: PathBuf,
    pub name: String,
    pub algo: Algo,
    pub env: String,
    pub seeds: Vec<u64>,
    /// Env steps per seed planned.
    pub steps: u64,
    pub cells: Vec<StudyCell>,
    pub evals: Vec<EvalRow>,
    /// From `metrics.csv` ([`MetricsColumns`]).
    pub target_q: Vec<(u64, u64, f64)>,
    pub protester_v: Vec<(u64, u64, f64)>,
    pub updates_per_s: Vec<f64>,
    pub bias: Vec<BiasRow>,
    pub summary: Option<Summary>,
    /// What could not be read (missing directory, no evaluations yet, a damaged file).
    pub problems: Vec<String>,
    /// Left out by `--finished-only`: its logs are emptied, its cells filled by its group's
    /// other runs where it has any.
    pub left_out: bool,
}

impl Run {
    /// The last evaluation step every seed of this run reached (None without evaluations).
    pub fn last_common_step(&self) -> Option<u64> {
        self.seeds
            .iter()
            .map(|s| self.evals.iter().filter(|r| r.seed == *s).map(|r| r.step).max())
            .collect::<Option<Vec<u64>>>()?
            .into_iter()
            .min()
    }

    /// A run of `cfg` filling `cells`, with none of its logs read.
    pub(super) fn unread(dir: PathBuf, name: String, cfg: &TrainConfig, cells: Vec<StudyCell>) -> Run {
        Run {
            dir,
            name,
            algo: cfg.algo,
            env: cfg.env.clone(),
            seeds: cfg.seeds.clone(),
            steps: cfg.steps,
            cells,
            evals: vec![],
            target_q: vec![],
            protester_v: vec![],
            updates_per_s: vec![],
            bias: vec![],
            summary: None,
            problems: vec![],
            left_out: false,
        }
    }
}

/// Parses a plan cell label `study:env/algo[/variant][/seed=K]`.
fn parse_cell(label: &str) -> Option<StudyCell> {
    let (study, rest) = label.split_once(':')?;
    let mut parts = rest.split('/');
    let env = parts.next()?.to_string();
    let algo: Algo = parts.next()?.parse().ok()?;
    let variant: Vec<&str> = parts.filter(|p| !p.starts_with("seed=")).collect();
    Some((study.to_string(), env, algo, variant.join("/")))
}

/// The cells a run directory outside a plan fills, from its config: the omega study when a
/// moderate algorithm's omega differs from the paper's, Table 4 for TQC with N != 2 critics,
/// a Table 1 row of its own for the protester ablation (`protester_actions = "policy"`: the
/// variant `protester=policy`, beside the paper's algorithm), otherwise Table 1 (and Table 4's
/// N=2 rows for TQC and MQC).
fn cells_of_config(cfg: &TrainConfig) -> Vec<StudyCell> {
    let (a, env) = (cfg.algo, cfg.env.clone());
    let paper = default_config(a, &env);
    let cell = |study: &str, variant: String| (study.to_string(), env.clone(), a, variant);
    if a.is_moderate() && cfg.omega != paper.omega {
        return vec![cell("omega", format!("omega={}", cfg.omega))];
    }
    if cfg.protester_actions == ProtesterActions::Policy {
        return vec![cell("table1", "protester=policy".into())];
    }
    if a == Algo::Tqc && cfg.n_critics != paper.n_critics {
        return vec![cell("table4", format!("N={}", cfg.n_critics))];
    }
    let mut out = vec![cell("table1", String::new())];
    if matches!(a, Algo::Tqc | Algo::Mqc) {
        out.push(cell("table4", format!("N={}", cfg.n_critics)));
    }
    out
}

/// What the report reads of `metrics.csv`: (step, seed, value) rows of the batch mean target Q
/// and of the mean protester value V_psi(s) (moderate variants), and `perf/updates_per_s`. A
/// partial last line (a run being written) and rows without them are skipped.
type MetricsColumns = (Vec<(u64, u64, f64)>, Vec<(u64, u64, f64)>, Vec<f64>);

fn read_metrics(dir: &Path) -> Result<MetricsColumns> {
    let path = dir.join(RunLog::METRICS_CSV);
    let text = std::fs::read_to_string(&path).map_err(|e| anyhow!("cannot read {}: {e}", path.display()))?;
    // Flexible: a row with another number of cells is skipped, not an error.
    let mut reader = csv::ReaderBuilder::new().flexible(true).from_reader(text.as_bytes());
    let header = reader.headers()?.clone();
    let col = |name: &str| {
        header.iter().position(|h| h == name).ok_or_else(|| anyhow!("{} has no column `{name}`", path.display()))
    };
    let (step, seed, q, ups) = (col("step")?, col("seed")?, col("train/mean_target_q")?, col("perf/updates_per_s")?);
    let v = col("train/mean_protester_v").ok();
    let (mut target_q, mut protester_v, mut updates) = (vec![], vec![], vec![]);
    for record in reader.records() {
        let c = record.map_err(|e| anyhow!("{}: {e}", path.display()))?;
        if c.len() != header.len() {
            continue;
        }
        let num = |i: usize| c[i].parse::<f64>().ok();
        if let (Ok(t), Ok(s)) = (c[step].parse::<u64>(), c[seed].parse::<u64>()) {
            target_q.extend(num(q).map(|x| (t, s, x)));
            protester_v.extend(v.and_then(num).map(|x| (t, s, x)));
        }
        updates.extend(num(ups));
    }
    Ok((target_q, protester_v, updates))
}

/// Reads what there is of the run in `dir`.
fn read_run(dir: PathBuf, name: String, cfg: &TrainConfig, cells: Vec<StudyCell>) -> Run {
    let mut run = Run::unread(dir.clone(), name, cfg, cells);
    if !dir.is_dir() {
        run.problems.push("not started (no run directory)".into());
        return run;
    }
    // An unterminated last line is a run killed while writing it (which its resume drops) or
    // one being written: skipped.
    match read_rows::<EvalRow>(&dir.join(RunLog::EVALUATIONS_CSV), true) {
        _ if !dir.join(RunLog::EVALUATIONS_CSV).exists() => {
            run.problems.push(format!("no evaluations yet (no {})", RunLog::EVALUATIONS_CSV))
        }
        Ok(rows) if rows.is_empty() => run.problems.push("no evaluations yet".into()),
        Ok(rows) => run.evals = rows.into_iter().filter(|r| run.seeds.contains(&r.seed)).collect(),
        Err(e) => run.problems.push(format!("{e:#}")),
    }
    run.problems.extend(non_finite_scores(&run.evals));
    // No metrics.csv yet: no target Q curve (the missing evaluations say the rest).
    match read_metrics(&dir) {
        Ok((q, v, u)) => (run.target_q, run.protester_v, run.updates_per_s) = (q, v, u),
        Err(_) if !dir.join(RunLog::METRICS_CSV).exists() => {}
        Err(e) => run.problems.push(format!("{e:#}")),
    }
    match RunLog::read_bias(&dir) {
        Ok(rows) => run.bias = rows,
        Err(_) if !dir.join(RunLog::BIAS_CSV).exists() => {}
        Err(e) => run.problems.push(format!("{e:#}")),
    }
    let summary_path = dir.join("summary.json");
    if let Ok(text) = std::fs::read_to_string(&summary_path) {
        match serde_json::from_str::<Summary>(&text) {
            Ok(s) => {
                let mixed = crate::train::sessions::mixed(&s.sessions);
                run.problems.extend(mixed.map(|m| {
                    format!("its sessions ran under different settings ({m}): not the computation of one session")
                }));
                run.summary = Some(s);
            }
            Err(e) => run.problems.push(format!("{}: {e}", summary_path.display())),
        }
    }
    if !run.bias.is_empty() {
        add_bias_cell(&mut run.cells);
    }
    run
}

/// A run that measured the true bias is also a cell of the bias figures, unless its plan named
/// one: the cell of its own variant (its first cell's), so that an ablation's or an omega
/// variant's bias is not pooled with the paper configuration's runs of the algorithm.
fn add_bias_cell(cells: &mut Vec<StudyCell>) {
    if cells.iter().any(|c| c.0 == "bias") {
        return;
    }
    if let Some((_, env, algo, variant)) = cells.first().cloned() {
        cells.push(("bias".into(), env, algo, variant));
    }
}

/// One problem per seed whose evaluations hold a non-finite mean return (a diverged evaluation,
/// a hand-edited file): it stays in `evals`, so that the steps each seed reached do not change,
/// and is left out of every statistic and curve.
fn non_finite_scores(evals: &[EvalRow]) -> Vec<String> {
    let mut by_seed: BTreeMap<u64, Vec<String>> = BTreeMap::new();
    for r in evals.iter().filter(|r| !r.mean_return.is_finite()) {
        by_seed.entry(r.seed).or_default().push(format!("{} ({})", r.step, r.mean_return));
    }
    by_seed
        .into_iter()
        .map(|(seed, at)| format!("seed {seed}: the mean evaluation return is not a finite number at step {}: left out of the tables, intervals and curves", at.join(", ")))
        .collect()
}

/// A run directory whose `config.toml` is damaged or unreadable: a problem of the report.
#[derive(Clone, Debug)]
pub struct Unreadable {
    pub dir: PathBuf,
    pub name: String,
    pub problem: String,
}

/// The runs of a plan directory, in its row order.
fn plan_runs(plan_dir: &Path) -> Result<Vec<Run>> {
    let (plan, path) = (Plan::read(plan_dir)?, plan_dir.join(crate::sweep::PLAN_JSON));
    let mut runs = vec![];
    for r in &plan.runs {
        let unknown =
            |c: &String| anyhow!("{}: run {} has a cell `{c}` this build cannot read", path.display(), r.name);
        let cells = r.cells.iter().map(|c| parse_cell(c).ok_or_else(|| unknown(c))).collect::<Result<Vec<_>>>()?;
        let dir = plan.run_dir(plan_dir, r);
        // A directory that holds another run than the row's is no cell of it: its logs are
        // left out, and the reason is a note.
        let foreign = dir.is_dir().then(|| crate::sweep::not_the_planned_run(&dir, r)).flatten();
        runs.push(match foreign {
            Some(why) => {
                Run { problems: vec![format!("left out: {why}")], ..Run::unread(dir, r.name.clone(), &r.config, cells) }
            }
            None => read_run(dir, r.name.clone(), &r.config, cells),
        });
    }
    Ok(runs)
}

/// Run directories (holding `config.toml`) at or below `dir`, three levels deep at most.
fn find_run_dirs(dir: &Path, depth: usize, out: &mut Vec<PathBuf>) {
    if dir.join("config.toml").is_file() {
        out.push(dir.to_path_buf());
        return;
    }
    if depth == 0 {
        return;
    }
    let Ok(entries) = std::fs::read_dir(dir) else { return };
    let mut subdirs: Vec<PathBuf> = entries.flatten().map(|e| e.path()).filter(|p| p.is_dir()).collect();
    subdirs.sort();
    for d in subdirs {
        find_run_dirs(&d, depth - 1, out);
    }
}

/// The runs of plan directories (a study planned in parts) in their order, a run shared by plans
/// (plans with one `--runs` folder share their identical runs) once.
fn plans_runs(plan_dirs: &[PathBuf]) -> Result<Vec<Run>> {
    let mut runs: Vec<Run> = vec![];
    for dir in plan_dirs {
        for run in plan_runs(dir)? {
            match runs.iter_mut().find(|r| r.dir == run.dir) {
                Some(shared) => {
                    for c in run.cells {
                        if !shared.cells.contains(&c) {
                            shared.cells.push(c);
                        }
                    }
                }
                None => runs.push(run),
            }
        }
    }
    Ok(runs)
}

/// The runs of plan directories or of run directories (given, or found below a given one), and
/// the run directories whose config could not be read. Errors name an input that is neither, or
/// a mix of the two kinds.
pub fn load(inputs: &[PathBuf]) -> Result<(Vec<Run>, Vec<Unreadable>)> {
    if inputs.is_empty() {
        bail!("no input: give plan directories (`moderate sweep plan --out`) or run directories");
    }
    let is_plan = |p: &PathBuf| p.join(crate::sweep::PLAN_JSON).is_file();
    if inputs.iter().all(is_plan) {
        return Ok((plans_runs(inputs)?, vec![]));
    }
    let (mut runs, mut unreadable) = (vec![], vec![]);
    for input in inputs {
        if is_plan(input) {
            let dir = input.display();
            bail!("{dir} is a plan directory: give plan directories alone, not together with run directories");
        }
        if !input.is_dir() {
            bail!("{} is not a directory (give a plan directory or run directories)", input.display());
        }
        let mut dirs = vec![];
        find_run_dirs(input, 3, &mut dirs);
        if dirs.is_empty() {
            bail!("{} is neither a plan directory (no plan.json) nor a run directory (no config.toml), and no run directory is below it", input.display());
        }
        for dir in dirs {
            let path = dir.join("config.toml");
            let name = dir.file_name().map_or_else(|| dir.display().to_string(), |n| n.to_string_lossy().into_owned());
            let cfg = std::fs::read_to_string(&path)
                .map_err(|e| anyhow!("cannot read {}: {e}", path.display()))
                .and_then(|text| TrainConfig::from_toml_str(&text).map_err(|e| anyhow!("{}: {e:#}", path.display())));
            match cfg {
                Ok(cfg) => runs.push(read_run(dir, name, &cfg, cells_of_config(&cfg))),
                Err(e) => {
                    let problem = format!("{e:#}: the run is left out of the report");
                    unreadable.push(Unreadable { dir, name, problem })
                }
            }
        }
    }
    // A seed of one cell in two directories would be counted twice.
    let mut seen: BTreeMap<(StudyCell, u64), PathBuf> = BTreeMap::new();
    for r in &runs {
        for c in r.cells.iter().filter(|c| c.0 != "bias") {
            for &s in &r.seeds {
                if let Some(other) = seen.insert((c.clone(), s), r.dir.clone()) {
                    let (algo, env, here) = (r.algo, &r.env, r.dir.display());
                    bail!(
                        "seed {s} of {algo} on {env} is in two run directories, {} and {here}: give one of them",
                        other.display()
                    );
                }
            }
        }
    }
    Ok((runs, unreadable))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_unterminated_last_evaluation_line_is_skipped_and_a_bad_one_named() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(RunLog::EVALUATIONS_CSV);
        std::fs::write(&path, "step,seed,mean_return,std_return,episodes\n100,0,1.5,0,1\n200,0,2.").unwrap();
        let rows = read_rows::<EvalRow>(&path, true).unwrap();
        assert_eq!(rows.iter().map(|r| (r.step, r.mean_return)).collect::<Vec<_>>(), [(100, 1.5)]);
        std::fs::write(&path, "step,seed,mean_return,std_return,episodes\n100,0,x,0,1\n").unwrap();
        let err = read_rows::<EvalRow>(&path, true).unwrap_err().to_string();
        assert!(err.contains("line 2") && err.contains("100,0,x,0,1"), "{err}");
    }

    #[test]
    fn a_non_finite_score_is_a_problem_of_its_seed_naming_each_step() {
        let row = |step, seed, mean_return| EvalRow { step, seed, mean_return, std_return: 0.0, episodes: 1 };
        let evals = [row(100, 0, f64::INFINITY), row(100, 1, 2.0), row(200, 0, 3.0), row(300, 0, f64::NAN)];
        let p = non_finite_scores(&evals);
        assert_eq!(p, ["seed 0: the mean evaluation return is not a finite number at step 100 (inf), 300 (NaN): left out of the tables, intervals and curves"]);
        assert!(non_finite_scores(&evals[1..3]).is_empty());
    }

    #[test]
    fn cell_labels_parse() {
        assert_eq!(
            parse_cell("table1:Hopper-v4/mac"),
            Some(("table1".into(), "Hopper-v4".into(), Algo::Mac, String::new()))
        );
        assert_eq!(
            parse_cell("table4:Ant-v4/tqc/N=3/seed=2"),
            Some(("table4".into(), "Ant-v4".into(), Algo::Tqc, "N=3".into()))
        );
        assert_eq!(parse_cell("omega:Hopper-v4/mpg/omega=0.05").unwrap().3, "omega=0.05");
        assert_eq!(parse_cell("table1:Hopper-v4/sac3"), None);
    }

    #[test]
    fn cells_of_a_run_directory_follow_its_config_and_its_bias_cell_is_its_own_variants() {
        let cfg = |algo, edit: fn(&mut TrainConfig)| {
            let mut c = default_config(algo, "Hopper-v4");
            edit(&mut c);
            c
        };
        let cases = [
            (cfg(Algo::Tqc, |_| {}), "table1/ table4/N=2", "bias/"),
            (cfg(Algo::Tqc, |c| c.n_critics = 5), "table4/N=5", "bias/N=5"),
            (cfg(Algo::Mac, |_| {}), "table1/", "bias/"),
            (cfg(Algo::Mac, |c| c.omega = 0.05), "omega/omega=0.05", "bias/omega=0.05"),
            (cfg(Algo::Mac, |c| c.omega = 0.3), "omega/omega=0.3", "bias/omega=0.3"),
            (
                cfg(Algo::Mac, |c| c.protester_actions = ProtesterActions::Policy),
                "table1/protester=policy",
                "bias/protester=policy",
            ),
        ];
        let studies =
            |cells: &[StudyCell]| cells.iter().map(|c| format!("{}/{}", c.0, c.3)).collect::<Vec<_>>().join(" ");
        for (c, cells, bias) in cases {
            let mut got = cells_of_config(&c);
            assert_eq!(studies(&got), cells);
            add_bias_cell(&mut got);
            assert_eq!(studies(&got), format!("{cells} {bias}"));
        }
        // A plan's own bias cell stands.
        let mut cells = vec![("bias".to_string(), "Hopper-v4".to_string(), Algo::Mac, String::new())];
        add_bias_cell(&mut cells);
        assert_eq!(cells.len(), 1);
    }
}
