//! The paper's published numbers as data: Table 1 (final evaluation of the nine algorithms),
//! Table 3 (training time and GPU memory on Ant-v4) and Table 4 (TQC with N = 1, 2, 3, 5 critics
//! against MQC), from "Moderate Actor-Critic Methods: Controlling Overestimation Bias via
//! Expectile Loss" (the LaTeX source's tables, named in [`SOURCE`]). Each cell is the mean +- std
//! the paper prints; its "Average" column is not stored: [`average`] recomputes it, equal to the
//! printed one to its two decimals (but TQC(N=1), whose printed std average, 1582.36, repeats
//! TQC(N=2)'s; its five stds give 1318.28).

use crate::config::Algo;

/// The tasks of Tables 1 and 4, in the paper's column order.
pub const TASKS: [&str; 5] = ["Ant-v4", "Walker2d-v4", "Hopper-v4", "HalfCheetah-v4", "Humanoid-v4"];

pub const SOURCE: &str = "the paper's Table 1 (table:simulation_performance_result), Table 3 (table:resource_result) and Table 4 (table:tqc_simulation)";

/// Table 1: (algo, [(mean, std); 5 tasks]).
const TABLE1: [(Algo, [(f64, f64); 5]); 9] = [
    (Algo::Ddpg, [(302.8, 1021.1), (956.3, 996.0), (2300.4, 924.5), (11660.5, 477.5), (1944.5, 1669.0)]),
    (Algo::DdpgMinQ, [(3541.4, 726.0), (4042.5, 1697.5), (2844.9, 885.4), (10279.1, 271.3), (5258.8, 422.9)]),
    (Algo::Mpg, [(5247.5, 539.1), (4826.2, 461.4), (3143.5, 718.4), (10754.5, 418.5), (5301.3, 79.5)]),
    (Algo::Td3, [(4315.9, 1499.1), (4703.3, 456.6), (3350.4, 391.2), (10401.4, 1668.8), (5524.8, 1007.1)]),
    (Algo::MpgSd, [(4687.4, 1147.5), (4953.3, 578.7), (3406.4, 308.4), (11282.1, 354.8), (5369.6, 195.0)]),
    (Algo::Sac, [(3908.3, 921.8), (4414.0, 409.5), (2750.5, 880.5), (10337.5, 1517.0), (5743.9, 1190.2)]),
    (Algo::Mac, [(4579.8, 833.5), (3933.1, 1023.9), (2905.8, 639.9), (11339.7, 280.4), (5826.4, 779.6)]),
    (Algo::Tqc, [(4575.5, 1960.3), (4856.3, 294.0), (2397.3, 1513.0), (11361.7, 2218.7), (6959.8, 1925.8)]),
    (Algo::Mqc, [(4861.3, 1577.9), (4418.9, 676.0), (3352.3, 596.1), (12029.1, 350.0), (7643.2, 1229.8)]),
];

/// Table 4's TQC rows: (N, [(mean, std); 5 tasks]); its MQC(N=2) row is Table 1's MQC and its
/// TQC(N=2) row Table 1's TQC.
const TABLE4_TQC: [(usize, [(f64, f64); 5]); 4] = [
    (1, [(2214.4, 1917.5), (3909.9, 1695.2), (2040.9, 1431.1), (11721.8, 450.6), (7696.9, 1097.0)]),
    (2, [(4575.5, 1960.3), (4856.3, 294.0), (2397.3, 1513.0), (11361.7, 2218.7), (6959.8, 1925.8)]),
    (3, [(4286.1, 1735.5), (4076.8, 1684.9), (2885.6, 1022.9), (12389.1, 215.6), (7254.6, 2570.6)]),
    (5, [(3645.9, 1842.6), (4711.2, 665.6), (3462.1, 125.4), (12036.4, 440.1), (8102.5, 314.7)]),
];

/// Table 3 (Ant-v4): (algo, training time in s, max GPU memory in MB).
pub const TABLE3: [(Algo, f64, f64); 9] = [
    (Algo::Ddpg, 8364.0, 24.0),
    (Algo::DdpgMinQ, 11576.0, 26.6),
    (Algo::Mpg, 12132.0, 26.0),
    (Algo::Td3, 8097.0, 26.6),
    (Algo::MpgSd, 8589.0, 26.0),
    (Algo::Sac, 20267.0, 23.1),
    (Algo::Mac, 20266.0, 22.3),
    (Algo::Tqc, 20964.0, 35.4),
    (Algo::Mqc, 24944.0, 36.5),
];

fn task_index(env: &str) -> Option<usize> {
    TASKS.iter().position(|t| *t == env)
}

/// Table 1's (mean, std) of `algo` on `env`, if the paper has it.
pub fn table1(algo: Algo, env: &str) -> Option<(f64, f64)> {
    let t = task_index(env)?;
    TABLE1.iter().find(|(a, _)| *a == algo).map(|(_, row)| row[t])
}

/// Table 4's (mean, std) of TQC with `n` critics on `env` (MQC: [`table1`]).
pub fn table4_tqc(n: usize, env: &str) -> Option<(f64, f64)> {
    let t = task_index(env)?;
    TABLE4_TQC.iter().find(|(k, _)| *k == n).map(|(_, row)| row[t])
}

pub fn table3(algo: Algo) -> Option<(f64, f64)> {
    TABLE3.iter().find(|(a, ..)| *a == algo).map(|&(_, s, mb)| (s, mb))
}

/// The paper's per-task reference score for normalisation: the mean of Table 1's nine
/// algorithms on the task (so 1.0 is the paper's average algorithm there).
pub fn reference(env: &str) -> Option<f64> {
    let t = task_index(env)?;
    Some(TABLE1.iter().map(|(_, row)| row[t].0).sum::<f64>() / TABLE1.len() as f64)
}

/// The paper's "Average" column: mean of the means +- mean of the stds.
pub fn average(cells: &[(f64, f64)]) -> (f64, f64) {
    let n = cells.len() as f64;
    (cells.iter().map(|c| c.0).sum::<f64>() / n, cells.iter().map(|c| c.1).sum::<f64>() / n)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn averages_match_the_printed_average_column() {
        // The paper's Average column, to its two decimals.
        let printed = [
            (Algo::Ddpg, 3432.90, 1017.62),
            (Algo::Mpg, 5854.60, 443.38),
            (Algo::MpgSd, 5939.76, 516.88),
            (Algo::Mac, 5716.96, 711.46),
            (Algo::Mqc, 6460.96, 885.96),
        ];
        for (algo, m, s) in printed {
            let cells: Vec<_> = TASKS.iter().map(|t| table1(algo, t).unwrap()).collect();
            let (am, asd) = average(&cells);
            assert!((am - m).abs() < 0.006 && (asd - s).abs() < 0.006, "{algo}: {am} {asd}");
        }
        let n5: Vec<_> = TASKS.iter().map(|t| table4_tqc(5, t).unwrap()).collect();
        let (m, s) = average(&n5);
        assert!((m - 6391.62).abs() < 0.006 && (s - 677.68).abs() < 0.006);
        assert_eq!(table4_tqc(2, "Hopper-v4"), table1(Algo::Tqc, "Hopper-v4"));
        assert_eq!(table1(Algo::Mac, "Pendulum-v1"), None);
        assert_eq!(table3(Algo::Mqc), Some((24944.0, 36.5)));
    }
}
