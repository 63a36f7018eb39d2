//! The paper's studies as cells: an algorithm on a task with changes to the paper's
//! hyperparameters, and the table or figure it fills. A cell has no config of its own: `mod.rs`
//! resolves it through `default_config` and the `key = value` settings `--set` gives, so a cell and
//! a hand-made run with the same settings are one run. Where the paper leaves a choice open (the
//! omega grid and tasks), [`Study::about`] says it is ours. Next to read: `run.rs`.

use crate::config::Algo;
use anyhow::{bail, Result};

/// The five MuJoCo v4 tasks of the paper's Tables 1 and 4, in its column order.
pub const PAPER_TASKS: [&str; 5] = ["Ant-v4", "Walker2d-v4", "Hopper-v4", "HalfCheetah-v4", "Humanoid-v4"];

/// The task of the paper's resource table (Table 3) and overestimation figure (Fig. 3).
pub const ANT: &str = "Ant-v4";

/// The omega ablation's cautious weights: each moderate algorithm's own (0.2 MPG and MPG-SD, 0.13
/// MAC, 0.01 MQC, paper §5), 0 (the protester trained, not used), and points between and beyond.
pub const OMEGA_GRID: [f64; 7] = [0.0, 0.01, 0.05, 0.1, 0.13, 0.2, 0.3];

/// TQC's critic counts of the paper's Table 4 (appendix): TQC(N = 1, 2, 3, 5).
pub const TQC_CRITICS: [usize; 4] = [1, 2, 3, 5];

/// A study of the paper.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Study {
    Table1,
    Table3,
    Table4,
    Omega,
    Bias,
}

impl Study {
    pub const ALL: [Study; 5] = [Study::Table1, Study::Table3, Study::Table4, Study::Omega, Study::Bias];

    pub fn name(self) -> &'static str {
        match self {
            Study::Table1 => "table1",
            Study::Table3 => "table3",
            Study::Table4 => "table4",
            Study::Omega => "omega",
            Study::Bias => "bias",
        }
    }

    /// One line on what the study is and where its runs come from, for `sweep plan`'s header.
    pub fn about(self) -> &'static str {
        match self {
            Study::Table1 => "Table 1: the nine algorithms on the five v4 tasks, final evaluation over 5 episodes (paper: 5 seeds, 1e6 steps, 2e6 on Humanoid)",
            Study::Table3 => "Table 3: training time and peak memory of the nine on Ant-v4; these are Table 1's Ant-v4 runs, shared, not run twice",
            Study::Table4 => "Table 4: TQC with N = 1, 2, 3, 5 critics against MQC (N = 2) on the five tasks; TQC(N=2) and MQC are Table 1's runs",
            Study::Omega => "omega ablation: MPG, MPG-SD, MAC, MQC over omega in {0, 0.01, 0.05, 0.1, 0.13, 0.2, 0.3} on the five tasks (grid and tasks are ours: the paper lists neither); each one's chosen omega is its Table 1 run",
            Study::Bias => "Fig. 3: the overestimation bias of the nine during training on Ant-v4; these are Table 1's Ant-v4 runs (their logs carry the target Q and the bias)",
        }
    }

    /// The algorithms the study compares, in the paper's order.
    pub fn algos(self) -> Vec<Algo> {
        match self {
            Study::Table1 | Study::Table3 | Study::Bias => Algo::ALL.to_vec(),
            Study::Table4 => vec![Algo::Tqc, Algo::Mqc],
            Study::Omega => vec![Algo::Mpg, Algo::MpgSd, Algo::Mac, Algo::Mqc],
        }
    }

    /// The tasks the study runs on, unless `--envs` replaces them.
    pub fn tasks(self) -> Vec<&'static str> {
        match self {
            Study::Table1 | Study::Table4 | Study::Omega => PAPER_TASKS.to_vec(),
            Study::Table3 | Study::Bias => vec![ANT],
        }
    }

    /// The config field the study varies, if any: `--set` may not fix it.
    pub fn varied_field(self) -> Option<&'static str> {
        match self {
            Study::Table4 => Some("n_critics"),
            Study::Omega => Some("omega"),
            _ => None,
        }
    }

    /// The variants of `algo` this study runs on every task: (label within the study, `N=3`,
    /// `omega=0.05`; settings, none for the paper's hyperparameters).
    fn variants(self, algo: Algo, omegas: &[f64]) -> Vec<(String, Vec<(String, String)>)> {
        match self {
            Study::Table4 if algo == Algo::Tqc => {
                TQC_CRITICS.iter().map(|n| (format!("N={n}"), vec![("n_critics".to_string(), n.to_string())])).collect()
            }
            Study::Table4 => vec![("N=2".into(), vec![])],
            Study::Omega => {
                omegas.iter().map(|w| (format!("omega={w}"), vec![("omega".to_string(), w.to_string())])).collect()
            }
            _ => vec![(String::new(), vec![])],
        }
    }
}

impl std::fmt::Display for Study {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Parses `table1`, `table1,table4` or `all` (every study); a name repeated counts once.
pub fn parse_studies(text: &str) -> Result<Vec<Study>> {
    let known = || Study::ALL.iter().map(|s| s.name()).collect::<Vec<_>>().join(", ");
    let mut out = Vec::new();
    for word in text.split(',').map(str::trim) {
        if word.eq_ignore_ascii_case("all") {
            out.extend(Study::ALL);
            continue;
        }
        match Study::ALL.into_iter().find(|s| s.name().eq_ignore_ascii_case(word)) {
            Some(s) => out.push(s),
            None => bail!("unknown study `{word}`: the studies are {} (or `all`)", known()),
        }
    }
    out.sort();
    out.dedup();
    Ok(out)
}

/// One cell of a study before resolution, with the label `study:task/algo[/variant]` it fills.
#[derive(Clone, Debug, PartialEq)]
pub struct Cell {
    pub algo: Algo,
    pub env: String,
    pub settings: Vec<(String, String)>,
    pub label: String,
}

/// The cells of `study`: its algorithms (or those of `algos`, which it must have) times its tasks
/// (or `envs`) times its variants (`omegas` replaces the omega grid).
pub fn cells(
    study: Study,
    algos: Option<&[Algo]>,
    envs: Option<&[String]>,
    omegas: Option<&[f64]>,
) -> Result<Vec<Cell>> {
    let own = study.algos();
    let algos = match algos {
        Some(list) => {
            if let Some(a) = list.iter().find(|a| !own.contains(a)) {
                let names: Vec<_> = own.iter().map(|a| a.name()).collect();
                bail!("--algos {a}: the {study} study has no {a} (its algorithms: {})", names.join(", "));
            }
            own.into_iter().filter(|a| list.contains(a)).collect()
        }
        None => own,
    };
    let tasks: Vec<String> = envs.map_or_else(|| study.tasks().into_iter().map(String::from).collect(), <[_]>::to_vec);
    let omegas = omegas.unwrap_or(&OMEGA_GRID);
    let mut out = Vec::new();
    for env in &tasks {
        for &algo in &algos {
            for (variant, settings) in study.variants(algo, omegas) {
                let sep = if variant.is_empty() { "" } else { "/" };
                let label = format!("{study}:{env}/{algo}{sep}{variant}");
                out.push(Cell { algo, env: env.clone(), settings, label });
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn study_names_parse_and_unknown_ones_are_named() {
        assert_eq!(parse_studies("table1").unwrap(), vec![Study::Table1]);
        assert_eq!(parse_studies("omega, Table1,omega").unwrap(), vec![Study::Table1, Study::Omega]);
        assert_eq!(parse_studies("all").unwrap(), Study::ALL.to_vec());
        let err = parse_studies("table2").unwrap_err().to_string();
        assert!(err.contains("`table2`") && err.contains("table4") && err.contains("all"), "{err}");
    }

    #[test]
    fn each_study_has_the_papers_cells() {
        let n = |s: Study| cells(s, None, None, None).unwrap().len();
        // Table1, Table3, Table4, Omega, Bias.
        assert_eq!(Study::ALL.map(n), [45, 9, 5 * 5, 4 * OMEGA_GRID.len() * 5, 9]);
        // Every moderate algorithm's chosen omega, and 0, are on the grid.
        for w in [0.0, 0.2, 0.13, 0.01] {
            assert!(OMEGA_GRID.contains(&w), "{w}");
        }
    }

    #[test]
    fn subsets_and_their_errors() {
        let c = cells(Study::Omega, Some(&[Algo::Mac]), Some(&["Hopper-v4".into()]), Some(&[0.0, 0.5])).unwrap();
        let labels: Vec<_> = c.iter().map(|c| c.label.as_str()).collect();
        assert_eq!(labels, ["omega:Hopper-v4/mac/omega=0", "omega:Hopper-v4/mac/omega=0.5"]);
        let err = cells(Study::Table4, Some(&[Algo::Sac]), None, None).unwrap_err().to_string();
        assert!(err.contains("sac") && err.contains("tqc, mqc"), "{err}");
    }
}
