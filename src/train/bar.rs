//! What a run shows while it trains, on stderr (stdout keeps only the run's JSON summary): a
//! progress bar on a terminal, plain periodic lines otherwise (a log file, a Slurm job's output),
//! nothing with `--quiet`. Both show tqdm's `elapsed<remaining, it/s` plus the run's own figures:
//! steps done of the total, elapsed time and ETA (by phase, [`Eta`]), smoothed env steps/s and
//! updates/s ([`Rates`]), each seed's last training-episode return, last evaluation and last bias
//! evaluation. The bar fits the terminal's width ([`fit`]); a plain line ([`line`]) is written
//! every `log_every` steps, at most one per `every_s` seconds ([`PROGRESS_EVERY_S`] unless
//! `moderate train --progress-every` says otherwise).

use std::io::{IsTerminal, Write};
use std::time::{Duration, Instant};

/// Default least time between two plain progress lines, in seconds.
pub const PROGRESS_EVERY_S: f64 = 30.0;

/// Rates are sampled at most this often (seconds).
const SAMPLE_S: f64 = 1.0;
/// Time constant of the rates' exponential smoothing (seconds).
const SMOOTHING_S: f64 = 20.0;
/// The bar's message is redrawn at most this often.
const REDRAW: Duration = Duration::from_millis(200);
/// The bar graphic's widest and narrowest widths (a narrower one is left out).
const BAR_MAX: usize = 30;
const BAR_MIN: usize = 8;
/// Segments of this priority and lower-ranked ones (see [`fit`]) give way to the bar graphic.
const BAR_PRIORITY: u8 = 2;

/// How progress is shown.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Mode {
    /// Nothing (`--quiet`, tests, benchmarks).
    Hidden,
    Bar,
    /// A plain line every `log_every` steps, at least `every_s` seconds apart.
    Lines {
        every_s: f64,
    },
}

impl Mode {
    /// The bar when `show` and stderr is a terminal, plain lines when `show` and it is not.
    pub fn detect(show: bool, every_s: f64) -> Mode {
        match (show, std::io::stderr().is_terminal()) {
            (false, _) => Mode::Hidden,
            (true, true) => Mode::Bar,
            (true, false) => Mode::Lines { every_s },
        }
    }
}

/// `current` folded into the smoothed rate `prev` after `dt` seconds (exponential smoothing).
fn smooth(prev: Option<f64>, current: f64, dt: f64) -> f64 {
    prev.map_or(current, |r| r + (1.0 - (-dt / SMOOTHING_S).exp()) * (current - r))
}

/// Env steps/s and updates/s as shown, exponentially smoothed over about [`SMOOTHING_S`]
/// seconds and sampled at most every [`SAMPLE_S`] (the pauses of evaluations and checkpoints
/// count). The ETA is [`Eta`]'s, by phase.
#[derive(Debug)]
pub struct Rates {
    last: (Instant, u64, u64),
    smoothed: Option<(f64, f64)>,
}

impl Rates {
    fn new(now: Instant, step: u64, updates: u64) -> Rates {
        Rates { last: (now, step, updates), smoothed: None }
    }

    /// The seconds since the last sample and the rates over them.
    fn since_last(&self, now: Instant, step: u64, updates: u64) -> (f64, f64, f64) {
        let dt = now.duration_since(self.last.0).as_secs_f64();
        (dt, (step - self.last.1) as f64 / dt, (updates - self.last.2) as f64 / dt)
    }

    fn sample(&mut self, now: Instant, step: u64, updates: u64) {
        let (dt, s, u) = self.since_last(now, step, updates);
        if dt >= SAMPLE_S {
            let prev = self.smoothed;
            self.smoothed = Some((smooth(prev.map(|p| p.0), s, dt), smooth(prev.map(|p| p.1), u, dt)));
            self.last = (now, step, updates);
        }
    }

    /// (env steps/s, updates/s): the smoothed ones, or before the first sample the rates since
    /// the start (none before any time has passed).
    fn get(&self, now: Instant, step: u64, updates: u64) -> Option<(f64, f64)> {
        let (dt, s, u) = self.since_last(now, step, updates);
        self.smoothed.or((dt > 0.0 && step > self.last.1).then_some((s, u)))
    }
}

/// What the remaining time depends on besides the rates: where the warm-up ends and when the
/// evaluations come.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Schedule {
    pub total: u64,
    pub learning_starts: u64,
    pub log_every: u64,
    pub eval_every: u64,
    pub bias_every: u64,
}

impl Schedule {
    pub fn of(cfg: &crate::config::TrainConfig) -> Schedule {
        Schedule {
            total: cfg.steps,
            learning_starts: cfg.learning_starts,
            log_every: cfg.log_every,
            eval_every: cfg.eval_every,
            bias_every: cfg.bias_every,
        }
    }
}

/// Steps per second of one phase of the run, smoothed as [`Rates`] are, over its own steps only:
/// the time of the other phase and of evaluations ([`PhaseRate::pause`]) is left out.
#[derive(Debug, Default)]
struct PhaseRate {
    /// The time and step the current sample started at; None outside the phase.
    origin: Option<(Instant, u64)>,
    smoothed: Option<f64>,
}

impl PhaseRate {
    /// After step `step` of this phase; `last`: the phase ends with it (its partial sample is
    /// kept however short, so a warm-up of a second still has a rate).
    fn observe(&mut self, now: Instant, step: u64, last: bool) {
        let Some((t0, s0)) = self.origin else {
            self.origin = Some((now, step));
            return;
        };
        let dt = now.duration_since(t0).as_secs_f64();
        if (dt >= SAMPLE_S || last) && dt > 0.0 && step > s0 {
            self.smoothed = Some(smooth(self.smoothed, (step - s0) as f64 / dt, dt));
            self.origin = Some((now, step));
        }
        if last {
            self.origin = None;
        }
    }

    /// Leaves `d` (an evaluation) out of the current sample.
    fn pause(&mut self, d: Duration) {
        if let Some((t0, _)) = &mut self.origin {
            *t0 += d;
        }
    }

    /// The smoothed rate, or before the first sample the rate of the current one.
    fn get(&self, now: Instant, step: u64) -> Option<f64> {
        self.smoothed.or_else(|| {
            let (t0, s0) = self.origin?;
            let dt = now.duration_since(t0).as_secs_f64();
            (dt > 0.0 && step > s0).then(|| (step - s0) as f64 / dt)
        })
    }
}

/// The remaining time of a run, from the phase each remaining step is in: warm-up steps
/// (random actions, no updates) at the warm-up's rate, steps with updates at theirs, plus the
/// evaluations and bias evaluations still to come at the duration of the last one of each kind
/// (none counted before the first). One smoothed rate over the whole run would carry the
/// warm-up's speed, often ten times the training's, well into the training.
#[derive(Debug)]
pub struct Eta {
    schedule: Schedule,
    warmup: PhaseRate,
    training: PhaseRate,
    eval_s: Option<f64>,
    bias_s: Option<f64>,
}

impl Eta {
    /// At `step` (where this session starts), at time `now`.
    pub fn new(schedule: Schedule, now: Instant, step: u64) -> Eta {
        let mut eta =
            Eta { schedule, warmup: PhaseRate::default(), training: PhaseRate::default(), eval_s: None, bias_s: None };
        let phase = if step < schedule.learning_starts { &mut eta.warmup } else { &mut eta.training };
        phase.origin = Some((now, step));
        eta
    }

    /// After env step `step` (and its updates).
    pub fn tick(&mut self, now: Instant, step: u64) {
        let ls = self.schedule.learning_starts;
        if step <= ls {
            self.warmup.observe(now, step, step == ls);
            if step == ls {
                self.training.origin = Some((now, step));
            }
        } else {
            self.training.observe(now, step, false);
        }
    }

    /// An evaluation (`bias`: a bias evaluation) that took `d`.
    pub fn evaluated(&mut self, d: Duration, bias: bool) {
        self.warmup.pause(d);
        self.training.pause(d);
        *(if bias { &mut self.bias_s } else { &mut self.eval_s }) = Some(d.as_secs_f64());
    }

    /// Seconds left after `step`, None while a phase still ahead has no rate yet.
    pub fn remaining_s(&self, now: Instant, step: u64) -> Option<f64> {
        let Schedule { total, learning_starts: ls, eval_every, bias_every, .. } = self.schedule;
        let warmup_left = ls.min(total).saturating_sub(step);
        let training_left = total.saturating_sub(step.max(ls));
        let mut s = 0.0;
        for (left, phase) in [(warmup_left, &self.warmup), (training_left, &self.training)] {
            if left > 0 {
                s += left as f64 / phase.get(now, step).filter(|&r| r > 0.0)?;
            }
        }
        // Multiples of `every` in (step, last].
        let between = |every: u64, last: u64| if every == 0 || last <= step { 0 } else { last / every - step / every };
        if step < total {
            // The periodic ones before the end, and the final one.
            s += self.eval_s.unwrap_or(0.0) * (between(eval_every, total - 1) + 1) as f64;
        }
        s += self.bias_s.unwrap_or(0.0) * between(bias_every, total) as f64;
        Some(s)
    }
}

/// Everything shown, at one moment.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Snapshot {
    pub step: u64,
    pub total: u64,
    pub elapsed_s: f64,
    /// None until a rate is known.
    pub eta_s: Option<f64>,
    pub steps_per_s: Option<f64>,
    pub updates_per_s: Option<f64>,
    /// Per seed, the last finished training episode's return.
    pub returns: Vec<Option<f64>>,
    /// The step of the last evaluation and its mean return per seed, of the last bias evaluation
    /// and its (mean bias, mean normalised bias) per seed.
    pub eval: Option<(u64, Vec<f64>)>,
    pub bias: Option<(u64, Vec<(f64, f64)>)>,
}

/// `M:SS` under an hour, `H:MM:SS` from there (tqdm's form).
pub fn duration(s: f64) -> String {
    let s = s.max(0.0).round() as u64;
    let (h, m, s) = (s / 3600, s / 60 % 60, s % 60);
    if h > 0 {
        format!("{h}:{m:02}:{s:02}")
    } else {
        format!("{m}:{s:02}")
    }
}

/// A rate with about three significant digits.
fn rate(x: f64) -> String {
    let decimals = match x {
        _ if x >= 100.0 => 0,
        _ if x >= 10.0 => 1,
        _ => 2,
    };
    format!("{x:.decimals$}")
}

fn list(xs: impl Iterator<Item = String>) -> String {
    xs.collect::<Vec<_>>().join(",")
}

fn mean(xs: impl Iterator<Item = f64>) -> Option<f64> {
    let (n, sum) = xs.fold((0, 0.0), |(n, s), x| (n + 1, s + x));
    (n > 0).then(|| sum / n as f64)
}

/// The plain progress line: `key=value` fields separated by spaces, per-seed values separated
/// by commas in the run's seed order (`-`: no finished episode yet), `?` for a figure not yet
/// known, e.g. `progress step=4000/20000 elapsed=12:03 eta=48:10 env_steps_per_s=5.53
/// updates_per_s=5.53 return=198.6,-  eval_step=3000 eval=198.6,201.0 bias_step=3000
/// bias=+12.3,+1.0 normalised_bias=+0.05,+0.01`. The eval and bias fields appear once there
/// has been an evaluation of each kind.
pub fn line(s: &Snapshot) -> String {
    let opt = |x: Option<f64>, f: fn(f64) -> String| x.map_or("?".to_string(), f);
    let mut out = format!(
        "progress step={}/{} elapsed={} eta={} env_steps_per_s={} updates_per_s={} return={}",
        s.step,
        s.total,
        duration(s.elapsed_s),
        opt(s.eta_s, duration),
        opt(s.steps_per_s, rate),
        opt(s.updates_per_s, rate),
        list(s.returns.iter().map(|r| r.map_or("-".into(), |r| format!("{r:.1}"))))
    );
    if let Some((step, r)) = &s.eval {
        out += &format!(" eval_step={step} eval={}", list(r.iter().map(|m| format!("{m:.1}"))));
    }
    if let Some((step, b)) = &s.bias {
        out += &format!(
            " bias_step={step} bias={} normalised_bias={}",
            list(b.iter().map(|(m, _)| format!("{m:+.1}"))),
            list(b.iter().map(|(_, n)| format!("{n:+.2}")))
        );
    }
    out
}

/// One bar segment's forms, the fullest first; [`fit`] takes the first that fits.
struct Segment {
    /// Lower drops first.
    priority: u8,
    forms: Vec<String>,
}

/// The bar's line for a terminal `width` columns wide: never wider (a wrapped line breaks the
/// redraw), with the steps always shown. Segments are added by priority (time and speeds, the
/// bar graphic's narrowest 8 columns, then the evaluation, the returns, the bias); a per-seed
/// list that does not fit is shown as its mean over the seeds, and the bar graphic takes what is
/// left (up to 30 columns).
pub fn fit(s: &Snapshot, width: usize) -> String {
    let n = s.returns.len();
    let per_seed = |priority: u8, name: &str, xs: Vec<String>, mean: Option<String>| {
        let mut forms = vec![format!("| {name} {}", xs.join(" "))];
        forms.extend(mean.filter(|_| n > 1).map(|m| format!("| {name} mean {m}")));
        Segment { priority, forms }
    };
    let steps = format!("{}/{} steps", s.step, s.total);
    let eta = s.eta_s.map_or("?".into(), duration);
    let speeds = match (s.steps_per_s, s.updates_per_s) {
        (Some(a), Some(b)) => vec![format!("{} steps/s {} updates/s", rate(a), rate(b)), format!("{}/s", rate(a))],
        _ => vec![],
    };
    let mut segments = vec![
        Segment { priority: 0, forms: vec![format!("[{}<{eta}]", duration(s.elapsed_s)), format!("<{eta}")] },
        Segment { priority: 1, forms: speeds },
    ];
    if s.returns.iter().any(Option::is_some) {
        let xs = s.returns.iter().map(|r| r.map_or("-".into(), |r| format!("{r:.0}"))).collect();
        let m = mean(s.returns.iter().flatten().copied()).map(|m| format!("{m:.0}"));
        segments.push(per_seed(3, "return", xs, m));
    }
    if let Some((_, r)) = &s.eval {
        let m = mean(r.iter().copied()).map(|m| format!("{m:.1}"));
        segments.push(per_seed(2, "eval", r.iter().map(|m| format!("{m:.1}")).collect(), m));
    }
    if let Some((_, b)) = &s.bias {
        let xs = b.iter().map(|(m, nb)| format!("{m:+.1} ({nb:+.2})")).collect();
        let m = mean(b.iter().map(|(m, _)| *m))
            .zip(mean(b.iter().map(|(_, nb)| *nb)))
            .map(|(m, nb)| format!("{m:+.1} ({nb:+.2})"));
        segments.push(per_seed(4, "bias Q-G", xs, m));
    }
    // Choose each segment's form, by priority, within the width left after the steps; the bar
    // graphic's narrowest width is reserved after the time and speeds.
    let mut chosen: Vec<Option<&str>> = vec![None; segments.len()];
    let mut used = steps.chars().count();
    let mut order: Vec<usize> = (0..segments.len()).collect();
    order.sort_by_key(|&i| segments[i].priority);
    let mut reserved = 0;
    for i in order {
        if segments[i].priority >= BAR_PRIORITY && reserved == 0 && used + 1 + BAR_MIN <= width {
            reserved = BAR_MIN + 1;
            used += reserved;
        }
        if let Some(f) = segments[i].forms.iter().find(|f| used + 1 + f.chars().count() <= width) {
            used += 1 + f.chars().count();
            chosen[i] = Some(f.as_str());
        }
    }
    // The bar graphic takes the rest, from its reserved width up to its widest.
    let text = used - reserved;
    let bar = width.saturating_sub(text + 1).min(BAR_MAX);
    let mut out = String::new();
    if bar >= BAR_MIN && s.total > 0 {
        let done = ((s.step.min(s.total) as f64 / s.total as f64) * bar as f64).round() as usize;
        out += &format!("{}{} ", "█".repeat(done), "░".repeat(bar - done));
    }
    out + &std::iter::once(steps.as_str()).chain(chosen.into_iter().flatten()).collect::<Vec<_>>().join(" ")
}

/// What the loop calls: it keeps the figures and shows them in the [`Mode`].
pub struct Bar {
    mode: Mode,
    bar: indicatif::ProgressBar,
    log_every: u64,
    start: Instant,
    rates: Rates,
    eta: Eta,
    snapshot: Snapshot,
    last_draw: Option<Instant>,
    last_line: Option<Instant>,
}

impl Bar {
    /// At step `step` (with `updates` done) of the run `schedule` describes, for `seeds` seeds;
    /// plain lines come at multiples of its `log_every`.
    pub fn new(mode: Mode, schedule: Schedule, step: u64, updates: u64, seeds: usize) -> Bar {
        let total = schedule.total;
        let bar = if mode == Mode::Bar { indicatif::ProgressBar::new(total) } else { indicatif::ProgressBar::hidden() };
        bar.set_style(indicatif::ProgressStyle::with_template("{msg}").expect("a valid template"));
        let start = Instant::now();
        Bar {
            mode,
            bar,
            log_every: schedule.log_every,
            start,
            rates: Rates::new(start, step, updates),
            eta: Eta::new(schedule, start, step),
            snapshot: Snapshot { step, total, returns: vec![None; seeds], ..Default::default() },
            last_draw: None,
            last_line: None,
        }
    }

    /// After every env step (and the updates, evaluations and checkpoint of that step).
    pub fn tick(&mut self, step: u64, updates: u64, returns: &[Option<f64>]) {
        if self.mode == Mode::Hidden {
            return;
        }
        let now = Instant::now();
        self.rates.sample(now, step, updates);
        self.eta.tick(now, step);
        let s = &mut self.snapshot;
        s.step = step;
        s.returns.clone_from_slice(returns);
        match self.mode {
            Mode::Bar if self.last_draw.is_none_or(|t| now.duration_since(t) >= REDRAW) => self.draw(now, updates),
            Mode::Lines { every_s }
                if self.log_every > 0
                    && step.is_multiple_of(self.log_every)
                    && self.last_line.is_none_or(|t| now.duration_since(t).as_secs_f64() >= every_s) =>
            {
                self.update_figures(now, updates);
                // Not eprintln!: it panics when stderr is closed.
                let _ = writeln!(std::io::stderr(), "{}", line(&self.snapshot));
                self.last_line = Some(now);
            }
            _ => {}
        }
    }

    /// An evaluation at `step` that took `took`: each seed's (mean, std) return.
    pub fn eval(&mut self, step: u64, returns: &[(f64, f64)], took: Duration) {
        self.snapshot.eval = Some((step, returns.iter().map(|(m, _)| *m).collect()));
        self.eta.evaluated(took, false);
        self.last_draw = None;
    }

    /// A bias evaluation at `step` that took `took`: each seed's (mean bias, mean normalised
    /// bias).
    pub fn bias(&mut self, step: u64, bias: Vec<(f64, f64)>, took: Duration) {
        self.snapshot.bias = Some((step, bias));
        self.eta.evaluated(took, true);
        self.last_draw = None;
    }

    pub fn finish(&self) {
        self.bar.finish_and_clear();
    }

    fn update_figures(&mut self, now: Instant, updates: u64) {
        let s = &mut self.snapshot;
        s.elapsed_s = now.duration_since(self.start).as_secs_f64();
        let r = self.rates.get(now, s.step, updates);
        (s.steps_per_s, s.updates_per_s) = (r.map(|r| r.0), r.map(|r| r.1));
        s.eta_s = self.eta.remaining_s(now, s.step);
    }

    fn draw(&mut self, now: Instant, updates: u64) {
        self.update_figures(now, updates);
        // One column spare: some terminals wrap at the last one.
        let width = console::Term::stderr().size_checked().map_or(80, |(_, w)| w as usize).saturating_sub(1);
        self.bar.set_message(fit(&self.snapshot, width));
        self.bar.set_position(self.snapshot.step);
        self.last_draw = Some(now);
    }
}

/// Figures of one `moderate train` session that [`super::Summary`] does not hold, for
/// [`end_of_run`].
#[derive(Clone, Debug, Default)]
pub struct Session {
    /// Seconds of the whole command, start-up and compilation included.
    pub wall_s: f64,
    /// Seconds of the training loop alone (evaluations and checkpoints included).
    pub loop_s: f64,
    /// Env steps per seed and updates this session ran.
    pub steps: u64,
    pub updates: u64,
    /// The process's peak resident memory, MiB (None where `/proc` is missing).
    pub peak_rss_mib: Option<f64>,
}

/// The human summary `moderate train` prints on stderr at the end of a run, before the JSON
/// line on stdout: what ran, the final evaluation per seed, wall time, speeds, peak memory and
/// where the files are.
pub fn end_of_run(
    cfg: &crate::config::TrainConfig,
    summary: &super::Summary,
    session: &Session,
    dir: &std::path::Path,
) -> String {
    use crate::tensorboard::TB_DIR;
    let seeds = cfg.seeds.iter().map(u64::to_string).collect::<Vec<_>>().join(",");
    let stopped = match (summary.interrupted, &summary.signal) {
        (false, _) => "finished".to_string(),
        (true, Some(sig)) => format!("interrupted by {sig}"),
        (true, None) => "stopped early".to_string(),
    };
    let mut out = format!(
        "{} on {}, seed(s) {seeds}: {stopped} at step {}/{} per seed, {} updates\n",
        cfg.algo, cfg.env, summary.steps, cfg.steps, summary.updates
    );
    if summary.final_eval.is_empty() {
        out += "  final evaluation: none (the run stopped before its end; resuming it evaluates at the end)\n";
    } else {
        let per_seed: Vec<String> =
            summary.final_eval.iter().map(|(k, m, sd)| format!("seed {k} {m:.1} ± {sd:.1}")).collect();
        let n = cfg.eval_episodes;
        let plural = if n == 1 { "" } else { "s" };
        out += &format!("  final evaluation ({n} episode{plural} per seed): {}\n", per_seed.join(", "));
    }
    let per_s = |n: u64| if session.loop_s > 0.0 { rate(n as f64 / session.loop_s) } else { "?".into() };
    out += &format!(
        "  wall time {} (compiling {:.1} s), {} updates/s, {} env steps/s per seed, peak RSS {}\n",
        duration(session.wall_s),
        summary.compile_s,
        per_s(session.updates),
        per_s(session.steps),
        session.peak_rss_mib.map_or("?".into(), |m| format!("{m:.0} MiB"))
    );
    // The checkpoint and the event files have lines of their own.
    let files: Vec<&str> = std::iter::once("config.toml")
        .chain(super::rundir::OUTPUTS.into_iter().filter(|f| !f.starts_with("checkpoints/") && *f != TB_DIR))
        .filter(|f| dir.join(f).is_file())
        .collect();
    out += &format!("  files in {}: {}\n", dir.display(), files.join(", "));
    let ck = dir.join("checkpoints").join("latest.safetensors");
    if ck.is_file() {
        out += &format!("  checkpoint {} (moderate eval --checkpoint {})\n", ck.display(), ck.display());
    }
    let tb = dir.join(TB_DIR);
    if tb.is_dir() {
        out += &format!("  TensorBoard event files in {} (tensorboard --logdir {})\n", tb.display(), tb.display());
    }
    out
}

#[cfg(test)]
mod tests;
