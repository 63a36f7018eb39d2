//! Run-directory logs: `metrics.csv` + `metrics.jsonl` (training rows), `evaluations.csv` and
//! `bias.csv` (`train/bias.rs`), with fixed, named columns. A row of the last two is a serde
//! struct ([`EvalRow`], [`BiasRow`]) whose fields, in order, are the columns: the csv crate
//! writes header and rows and [`read_rows`] reads them back, all from that one definition.
//!
//! Every row is one `write` call straight to the file (no user-space buffer), so a crash leaves
//! at most one partial last line, which [`RunLog::resume`] drops. Resuming from a checkpoint at
//! step T keeps exactly the rows with `step <= T` (the host loop logs step T's rows before it
//! checkpoints step T) and appends from there, so an interrupted-and-resumed run leaves the same
//! files as an uninterrupted one, up to the timing columns (`updates_per_s`, `env_steps_per_s`).
//!
//! Column names follow CleanRL's namespacing (`charts/` episodes, `losses/`, `train/` other
//! update metrics, `perf/` speeds), from one list ([`UpdateMetrics`]); an empty CSV cell (a key
//! absent from the JSON line) is "not measured in this row": episode rows carry the episode's
//! return and length, periodic rows the losses and speeds.
//!
//! The rows can also go to TensorBoard (`tensorboard.rs`, [`RunLog::set_tensorboard`]): the tags
//! are the column names (`eval/<column>` and `bias/<column>` for the columns after `step` and
//! `seed` of `evaluations.csv` and `bias.csv`), each row one event of its seed at its step.
//!
//! Not here: when rows are written (the host loop). Next to read: `config.rs`.

use std::fmt::Write as _;
use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize, Serializer};

use crate::agents::UpdateMetrics;
use crate::tensorboard::TensorBoard;

/// Columns of `metrics.csv` before and after the update metrics.
const EPISODE_COLUMNS: [&str; 2] = ["charts/episodic_return", "charts/episodic_length"];
const PERF_COLUMNS: [&str; 2] = ["perf/updates_per_s", "perf/env_steps_per_s"];

/// The columns of `metrics.csv`, in order; also the keys of `metrics.jsonl`.
pub fn metric_columns() -> Vec<&'static str> {
    [&["step", "seed"][..], &EPISODE_COLUMNS, UpdateMetrics::<f64>::COLUMNS, &PERF_COLUMNS].concat()
}

/// One row of `bias.csv`: one seed's bias evaluation (`train/bias.rs`). Over the evaluation's
/// (s_t, a_t) pairs, with G_t their discounted (soft) Monte-Carlo return and Q_t the critics'
/// estimate: bias_t = Q_t - G_t, normalised bias_t = bias_t / max(|G_t|, 10).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct BiasRow {
    /// Env steps of this seed when evaluated.
    pub step: u64,
    pub seed: u64,
    pub episodes: usize,
    /// (s, a) pairs kept from them.
    pub pairs: usize,
    /// The temperature of the soft return (SAC/TQC families); `None` for the deterministic
    /// actors, whose return has no entropy term.
    #[serde(serialize_with = "display_option")]
    pub alpha: Option<f64>,
    /// Mean Q_t: the mean over the online critics (over all atoms of all critics for TQC/MQC).
    #[serde(serialize_with = "display")]
    pub mean_q: f64,
    /// Mean of the min over critics of Q(s_t, a_t) (each critic's mean atom for TQC/MQC);
    /// `None` with one critic.
    #[serde(serialize_with = "display_option")]
    pub mean_q_min: Option<f64>,
    /// Mean G_t.
    #[serde(serialize_with = "display")]
    pub mean_return: f64,
    /// Mean of bias_t (the stds here are population ones).
    #[serde(serialize_with = "display")]
    pub mean_bias: f64,
    #[serde(serialize_with = "display")]
    pub std_bias: f64,
    /// Mean |bias_t|.
    #[serde(serialize_with = "display")]
    pub mean_abs_bias: f64,
    #[serde(serialize_with = "display")]
    pub mean_normalised_bias: f64,
    #[serde(serialize_with = "display")]
    pub std_normalised_bias: f64,
}

/// One row of `metrics.csv`: `step` and `seed` always, the rest where measured.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct MetricsRow {
    /// Env steps of this seed so far.
    pub step: u64,
    /// The seed (its value, not its index).
    pub seed: u64,
    /// Undiscounted return and length of the episode that ended at `step`.
    pub episode_return: Option<f64>,
    pub episode_length: Option<u64>,
    /// The last update's metrics.
    pub update: UpdateMetrics<f64>,
    /// Gradient updates and env steps (this seed) per wall-clock second since the previous row.
    pub updates_per_s: Option<f64>,
    pub env_steps_per_s: Option<f64>,
}

impl MetricsRow {
    /// The cells after `step` and `seed`, in [`metric_columns`] order.
    fn values(&self) -> Vec<Option<f64>> {
        let mut v = vec![self.episode_return, self.episode_length.map(|v| v as f64)];
        v.extend(self.update.clone().into_vec());
        v.extend([self.updates_per_s, self.env_steps_per_s]);
        v
    }
}

/// One row of `evaluations.csv`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EvalRow {
    /// Env steps of this seed when evaluated.
    pub step: u64,
    pub seed: u64,
    /// Mean and population std of the undiscounted returns of the episodes (deterministic policy).
    #[serde(serialize_with = "display")]
    pub mean_return: f64,
    #[serde(serialize_with = "display")]
    pub std_return: f64,
    pub episodes: usize,
}

/// A float cell as Rust's `Display` writes it, the shortest text that parses back to the same
/// f64 (`1`, `0.0000001`, `NaN`), as `metrics.csv` writes its cells, so that every CSV file
/// writes its numbers alike and as they always had them: the csv crate's own would be `1.0`, `1e-7`.
fn display<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
    s.collect_str(v)
}

/// [`display`] for a cell that may be unmeasured: `None` is an empty cell.
fn display_option<S: Serializer>(v: &Option<f64>, s: S) -> Result<S::Ok, S::Error> {
    match v {
        Some(v) => s.collect_str(v),
        None => s.serialize_none(),
    }
}

/// `row`'s CSV line as the csv crate writes it, after the header line when `with_header`.
fn csv_text<T: Serialize>(row: &T, with_header: bool) -> Result<String> {
    let mut writer = csv::WriterBuilder::new().has_headers(with_header).from_writer(vec![]);
    writer.serialize(row)?;
    Ok(String::from_utf8(writer.into_inner()?)?)
}

/// The header line (without its newline) of a CSV file of `T` rows: `T`'s field names, in order.
fn csv_header<T: Serialize + Default>() -> Result<String> {
    // The csv crate writes the header before the first row only, so it is cut from a row's text.
    Ok(csv_text(&T::default(), true)?.lines().next().unwrap_or_default().to_string())
}

/// The rows of `path`, a CSV file of `T` rows, whose header must be `T`'s; an error names the
/// file and the line. With `skip_unterminated`, a last line without its newline (a run being
/// written, or killed while writing it, which its resume drops) is skipped instead of read.
pub fn read_rows<T: Serialize + DeserializeOwned + Default>(path: &Path, skip_unterminated: bool) -> Result<Vec<T>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let text = if skip_unterminated { complete_lines(&text) } else { &text };
    let expected = csv_header::<T>()?;
    // Flexible, so that a row with a wrong number of cells is named here with its text.
    let mut reader = csv::ReaderBuilder::new().flexible(true).from_reader(text.as_bytes());
    let columns = reader.headers()?.clone();
    let header = columns.iter().collect::<Vec<_>>().join(",");
    if header != expected {
        bail!("{} has the columns `{header}`; expected `{expected}`", path.display());
    }
    reader
        .records()
        .map(|record| {
            let record = record.with_context(|| format!("cannot read {}", path.display()))?;
            let line = record.position().map_or(0, |p| p.line());
            let bad = |why: String| {
                let cells = record.iter().collect::<Vec<_>>().join(",");
                anyhow!("{} line {line}: `{cells}` is not a row of its columns ({why})", path.display())
            };
            if record.len() != columns.len() {
                return Err(bad(format!("{} cells, not {}", record.len(), columns.len())));
            }
            // The header is checked: the cells are the fields in order.
            record.deserialize(None).map_err(|e| match e.kind() {
                csv::ErrorKind::Deserialize { err, .. } => {
                    let column = err.field().and_then(|i| columns.get(i as usize)).unwrap_or("?");
                    bad(format!("{column}: {}", err.kind()))
                }
                _ => bad(e.to_string()),
            })
        })
        .collect()
}

/// The newline-terminated lines of `text`: without a partial last line.
fn complete_lines(text: &str) -> &str {
    text.rfind('\n').map_or("", |i| &text[..=i])
}

/// An append-only line file whose lines each start with a step.
struct LineLog {
    path: PathBuf,
    file: File,
}

impl LineLog {
    /// Creates (or empties) `path` and writes `header` (no header for JSONL: pass None).
    fn create(path: PathBuf, header: Option<&str>) -> Result<LineLog> {
        let mut file = File::create(&path).with_context(|| format!("cannot create {}", path.display()))?;
        if let Some(h) = header {
            file.write_all(format!("{h}\n").as_bytes()).with_context(|| format!("cannot write {}", path.display()))?;
        }
        Ok(LineLog { path, file })
    }

    /// Keeps the header and the complete lines whose step (from `step_of`) is <= `step`,
    /// replacing the file atomically, then opens it for appending. A missing file starts fresh.
    fn resume(
        path: PathBuf,
        header: Option<&str>,
        step: u64,
        step_of: impl Fn(&str) -> Option<u64>,
    ) -> Result<LineLog> {
        let text = match std::fs::read_to_string(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return LineLog::create(path, header),
            Err(e) => return Err(e).with_context(|| format!("cannot read {}", path.display())),
        };
        // A crash may leave a partial last line.
        let complete = complete_lines(&text);
        let mut lines = complete.lines();
        let mut kept = String::with_capacity(complete.len());
        if let Some(h) = header {
            if let Some(first) = lines.next().filter(|&first| first != h) {
                bail!(
                    "{} has the columns `{first}`; this build writes `{h}`: resume it with the build that wrote it",
                    path.display()
                );
            }
            kept.push_str(&format!("{h}\n"));
        }
        for (n, line) in lines.enumerate().filter(|(_, line)| !line.is_empty()) {
            let s = step_of(line).ok_or_else(|| {
                anyhow!("{} line {}: no step in `{line}`", path.display(), n + 1 + header.is_some() as usize)
            })?;
            if s <= step {
                kept.push_str(line);
                kept.push('\n');
            }
        }
        crate::atomic::write_atomic(&path, kept.as_bytes())?;
        LineLog::append_to(path)
    }

    /// Opens `path` for appending as it is (created empty if missing).
    fn append_to(path: PathBuf) -> Result<LineLog> {
        let file = OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .with_context(|| format!("cannot open {}", path.display()))?;
        Ok(LineLog { path, file })
    }

    /// Appends one line (the text must end in a newline) in a single write.
    fn append(&mut self, line: &str) -> Result<()> {
        self.file
            .write_all(line.as_bytes())
            .and_then(|_| self.file.flush())
            .with_context(|| format!("cannot append to {}", self.path.display()))
    }
}

/// The `step` of a CSV line: all these files' first column.
fn csv_step(line: &str) -> Option<u64> {
    line.split(',').next()?.parse().ok()
}

fn json_step(line: &str) -> Option<u64> {
    serde_json::from_str::<serde_json::Value>(line).ok()?.get("step")?.as_u64()
}

/// The log files of a run directory.
pub struct RunLog {
    metrics_csv: LineLog,
    metrics_jsonl: LineLog,
    evaluations: LineLog,
    bias: LineLog,
    /// Where the rows also go, when on.
    tensorboard: Option<TensorBoard>,
}

/// The TensorBoard tags of `evaluations.csv` and `bias.csv` rows: the prefix, then the column.
pub const EVAL_TAG_PREFIX: &str = "eval/";
pub const BIAS_TAG_PREFIX: &str = "bias/";

/// The (tag, value) pairs of a row's measured cells (`None`: not measured, no scalar).
fn scalars(prefix: &str, columns: &[&str], values: impl IntoIterator<Item = Option<f64>>) -> Vec<(String, f64)> {
    columns.iter().zip(values).filter_map(|(c, v)| Some((format!("{prefix}{c}"), v?))).collect()
}

/// [`scalars`] of a CSV row from its header and line, the cells after `step` and `seed`. Split
/// on commas: the cells are numbers, never quoted.
fn csv_scalars(prefix: &str, header: &str, line: &str) -> Vec<(String, f64)> {
    let columns: Vec<&str> = header.split(',').skip(2).collect();
    scalars(prefix, &columns, line.trim_end().split(',').skip(2).map(|cell| cell.parse().ok()))
}

impl RunLog {
    /// File names inside the run directory. `bias.csv` is written with a header by every run,
    /// rows only where `bias_every` is on.
    pub const METRICS_CSV: &'static str = "metrics.csv";
    pub const METRICS_JSONL: &'static str = "metrics.jsonl";
    pub const EVALUATIONS_CSV: &'static str = "evaluations.csv";
    pub const BIAS_CSV: &'static str = "bias.csv";

    /// The four logs of `dir`, each opened by `open(path, header, step_of)` (`header`: None for JSONL).
    fn open_each(
        dir: &Path,
        open: impl Fn(PathBuf, Option<&str>, fn(&str) -> Option<u64>) -> Result<LineLog>,
    ) -> Result<RunLog> {
        Ok(RunLog {
            metrics_csv: open(dir.join(Self::METRICS_CSV), Some(&metric_columns().join(",")), csv_step)?,
            metrics_jsonl: open(dir.join(Self::METRICS_JSONL), None, json_step)?,
            evaluations: open(dir.join(Self::EVALUATIONS_CSV), Some(&csv_header::<EvalRow>()?), csv_step)?,
            bias: open(dir.join(Self::BIAS_CSV), Some(&csv_header::<BiasRow>()?), csv_step)?,
            tensorboard: None,
        })
    }

    /// Starts fresh logs in `dir` (created if needed), replacing any existing ones.
    pub fn create(dir: &Path) -> Result<RunLog> {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        Self::open_each(dir, |path, header, _| LineLog::create(path, header))
    }

    /// Reopens the logs of `dir` for a run resumed from a checkpoint at `step`: rows with a
    /// larger step (written after that checkpoint) and any partial last line are removed, and
    /// new rows are appended. A file with other columns is an error; a missing one (`bias.csv`
    /// of a build before bias evaluations) starts fresh.
    pub fn resume(dir: &Path, step: u64) -> Result<RunLog> {
        Self::open_each(dir, |path, header, step_of| LineLog::resume(path, header, step, step_of))
    }

    /// Opens the logs of `dir` for appending without changing them (a finished run resumed
    /// with nothing to do); a missing `bias.csv` is created with its header.
    pub fn append(dir: &Path) -> Result<RunLog> {
        Self::open_each(dir, |path, header, _| match path.ends_with(Self::BIAS_CSV) && !path.exists() {
            true => LineLog::create(path, header),
            false => LineLog::append_to(path),
        })
    }

    /// From now on, every row also goes to `sink` (after its CSV line).
    pub fn set_tensorboard(&mut self, sink: TensorBoard) {
        self.tensorboard = Some(sink);
    }

    pub fn has_tensorboard(&self) -> bool {
        self.tensorboard.is_some()
    }

    fn write_tensorboard(&mut self, seed: u64, step: u64, scalars: impl FnOnce() -> Vec<(String, f64)>) -> Result<()> {
        self.tensorboard.as_mut().map_or(Ok(()), |tb| tb.write(seed, step, &scalars()))
    }

    /// The rows of `dir`'s `evaluations.csv` (an error names the file and line).
    pub fn read_evaluations(dir: &Path) -> Result<Vec<EvalRow>> {
        read_rows(&dir.join(Self::EVALUATIONS_CSV), false)
    }

    /// The rows of `dir`'s `bias.csv` (an error names the file and line).
    pub fn read_bias(dir: &Path) -> Result<Vec<BiasRow>> {
        read_rows(&dir.join(Self::BIAS_CSV), false)
    }

    /// Appends a bias row to `bias.csv`.
    pub fn log_bias(&mut self, row: &BiasRow) -> Result<()> {
        self.log_csv_row(row, row.seed, row.step, BIAS_TAG_PREFIX)
    }

    /// Appends an evaluation row to `evaluations.csv`.
    pub fn log_eval(&mut self, row: &EvalRow) -> Result<()> {
        self.log_csv_row(row, row.seed, row.step, EVAL_TAG_PREFIX)
    }

    /// Appends a row to `bias.csv` (`prefix` [`BIAS_TAG_PREFIX`]) or `evaluations.csv`, and to TensorBoard.
    fn log_csv_row<T: Serialize + Default>(&mut self, row: &T, seed: u64, step: u64, prefix: &str) -> Result<()> {
        let line = csv_text(row, false)?;
        let log = if prefix == BIAS_TAG_PREFIX { &mut self.bias } else { &mut self.evaluations };
        log.append(&line)?;
        let header = csv_header::<T>()?;
        self.write_tensorboard(seed, step, || csv_scalars(prefix, &header, &line))
    }

    /// Appends a training row to `metrics.csv` and `metrics.jsonl`.
    pub fn log(&mut self, row: &MetricsRow) -> Result<()> {
        let values = row.values();
        let mut csv = format!("{},{}", row.step, row.seed);
        let mut json = serde_json::Map::from_iter([("step".into(), row.step.into()), ("seed".into(), row.seed.into())]);
        for (name, v) in metric_columns()[2..].iter().zip(values.iter().copied()) {
            csv.push(',');
            if let Some(v) = v {
                let _ = write!(csv, "{v}");
                // JSON has no NaN or infinity: serde_json writes them as null.
                json.insert((*name).into(), if *name == EPISODE_COLUMNS[1] { (v as u64).into() } else { v.into() });
            }
        }
        csv.push('\n');
        let mut json = serde_json::to_string(&json)?;
        json.push('\n');
        self.metrics_csv.append(&csv)?;
        self.metrics_jsonl.append(&json)?;
        self.write_tensorboard(row.seed, row.step, || scalars("", &metric_columns()[2..], values))
    }
}

/// Mean and population standard deviation of `returns` (for [`EvalRow`]); (NaN, NaN) when
/// empty.
pub fn mean_std(returns: &[f64]) -> (f64, f64) {
    let n = returns.len() as f64;
    let mean = returns.iter().sum::<f64>() / n;
    let var = returns.iter().map(|r| (r - mean) * (r - mean)).sum::<f64>() / n;
    (mean, var.sqrt())
}

#[cfg(test)]
mod tests;
