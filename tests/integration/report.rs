//! `moderate report` end to end: a report of real short runs (DDPG and MPG on Pendulum-v1, two
//! seeds, made here with `moderate sweep`), checked for its links, its figures (PNGs decode at
//! the size they should and are not blank, SVGs parse) and its numbers (report.json's Table 1
//! equals the runs' evaluations.csv); then the bad inputs, which end in errors naming them or in
//! marked gaps, never a panic. (The statistics are tested beside them, `src/report/stats.rs`.)

use crate::small;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn moderate() -> Command {
    Command::new(env!("CARGO_BIN_EXE_moderate"))
}

/// The small run (`small.rs`), evaluated, checkpointed and bias-evaluated.
fn settings() -> Vec<String> {
    small::settings(&["eval_every=200", "checkpoint_every=200", "bias_every=300"])
}

fn text(o: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

fn ok(o: &Output) {
    assert!(o.status.success(), "exit {:?}:\n{}", o.status, text(o));
}

/// A plan of DDPG and MPG on Pendulum-v1, seeds 0 and 1, `steps` steps, run to the end.
fn planned_runs(root: &Path, steps: u64) -> PathBuf {
    let plan = root.join("plan");
    let mut c = moderate();
    c.args([
        "sweep",
        "plan",
        "table1",
        "--envs",
        "Pendulum-v1",
        "--algos",
        "ddpg,mpg",
        "--seeds",
        "0,1",
        "--steps",
        &steps.to_string(),
    ]);
    for s in settings() {
        c.args(["--set", &s]);
    }
    ok(&c.arg("--out").arg(&plan).output().unwrap());
    ok(&moderate().args(["sweep", "run"]).arg(&plan).arg("--quiet").output().unwrap());
    plan
}

fn report(inputs: &[&Path], out: &Path) -> Output {
    let mut c = moderate();
    c.arg("report");
    for i in inputs {
        c.arg(i);
    }
    c.arg("--out").arg(out).args(["--bootstrap-reps", "300"]).output().unwrap()
}

/// The local links of a markdown file: `](target)`.
fn links(md: &str) -> Vec<String> {
    md.split("](").skip(1).filter_map(|rest| rest.split(')').next()).map(String::from).collect()
}

/// (width, height, distinct colours) of a PNG.
fn decode_png(path: &Path) -> (u32, u32, usize) {
    let dec = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(path).unwrap()));
    let mut reader = dec.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).unwrap();
    let px = &buf[..info.buffer_size()];
    let colours: std::collections::BTreeSet<&[u8]> = px.chunks(info.color_type.samples()).collect();
    (info.width, info.height, colours.len())
}

/// `seed -> mean_return` of a run's last evaluation step.
fn final_evals(run: &Path) -> Vec<(u64, f64)> {
    let text = std::fs::read_to_string(run.join("evaluations.csv")).unwrap();
    let rows: Vec<(u64, u64, f64)> = text
        .lines()
        .skip(1)
        .map(|l| {
            let c: Vec<&str> = l.split(',').collect();
            (c[0].parse().unwrap(), c[1].parse().unwrap(), c[2].parse().unwrap())
        })
        .collect();
    let last = rows.iter().map(|r| r.0).max().unwrap();
    rows.iter().filter(|r| r.0 == last).map(|r| (r.1, r.2)).collect()
}

#[test]
fn a_report_of_real_runs_and_its_bad_inputs() {
    let root = tempfile::tempdir().unwrap();
    let plan = planned_runs(root.path(), 600);
    let out = root.path().join("report");
    let o = report(&[&plan], &out);
    ok(&o);

    // index.md links only files that exist, among them every figure of report.json.
    let md = std::fs::read_to_string(out.join("index.md")).unwrap();
    let linked = links(&md);
    assert!(linked.iter().any(|l| l == "report.json"), "{md}");
    for l in &linked {
        assert!(out.join(l).is_file(), "index.md links {l}, which is missing");
    }
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    let figures = json["figures"].as_array().unwrap();
    let stems: Vec<&str> = figures.iter().map(|f| f["png"].as_str().unwrap()).collect();
    for want in [
        "curves/Pendulum-v1.png",
        "pairs/Pendulum-v1_mpg_vs_ddpg.png",
        "overestimation/target_q_Pendulum-v1.png",
        "overestimation/true_bias_Pendulum-v1.png",
    ] {
        assert!(stems.contains(&want), "no {want} in {stems:?}");
    }
    for f in figures {
        let (png, svg) = (f["png"].as_str().unwrap(), f["svg"].as_str().unwrap());
        assert!(linked.iter().any(|l| l == png) && linked.iter().any(|l| l == svg), "{png} not linked");
        let (w, h, colours) = decode_png(&out.join(png));
        // One 800 x 520 panel per figure, but the true bias (raw and normalised side by side).
        let panels = if png.contains("true_bias") { 2 } else { 1 };
        assert_eq!((w, h), (800 * panels, 520), "{png}");
        assert!(colours > 20, "{png} looks blank: {colours} colours");
        let svg_text = std::fs::read_to_string(out.join(svg)).unwrap();
        let doc = roxmltree::Document::parse(&svg_text).unwrap_or_else(|e| panic!("{svg}: {e}"));
        assert_eq!(doc.root_element().tag_name().name(), "svg");
        assert!(
            doc.descendants()
                .any(|n| n.tag_name().name() == "text" && n.text().is_some_and(|t| t.contains("Pendulum-v1"))),
            "{svg} has no title text"
        );
    }

    // Table 1's numbers are the runs' final evaluations.
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(plan.join("plan.json")).unwrap()).unwrap();
    let rows = json["table1"]["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 2);
    for run in manifest["runs"].as_array().unwrap() {
        let algo = run["algo"].as_str().unwrap();
        let evals = final_evals(&plan.join("runs").join(run["name"].as_str().unwrap()));
        let row = rows.iter().find(|r| r["algo"] == algo).unwrap_or_else(|| panic!("no row {algo}"));
        let cell = &row["cells"][0];
        assert_eq!(cell["step"], 600);
        let scores: Vec<f64> = cell["scores"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
        let want: Vec<f64> = evals.iter().map(|e| e.1).collect();
        assert_eq!(scores, want, "{algo}");
        let mean = want.iter().sum::<f64>() / 2.0;
        assert!((cell["mean"].as_f64().unwrap() - mean).abs() < 1e-9);
        let sd = (want.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / 2.0).sqrt();
        assert!((cell["std"].as_f64().unwrap() - sd).abs() < 1e-9);
        assert!(md.contains(&format!("{:.1} ± {:.1}", mean, sd)), "{algo}'s cell not in index.md");
    }
    let p = &json["intervals"]["improvement"][0];
    assert_eq!((p["moderate"].as_str(), p["base"].as_str()), (Some("mpg"), Some("ddpg")));
    let pr = &p["probability"];
    assert!(
        pr["low"].as_f64().unwrap() <= pr["value"].as_f64().unwrap()
            && pr["value"].as_f64().unwrap() <= pr["high"].as_f64().unwrap()
    );
    let r3 = &json["table3"][0];
    assert!(r3["wall_s"].as_f64().unwrap() > 0.0 && r3["peak_rss_mb"].as_f64().unwrap() > 10.0, "{r3}");
    // The same seed gives the same report.
    let again = root.path().join("again");
    ok(&report(&[&plan], &again));
    assert_eq!(
        std::fs::read_to_string(again.join("report.json")).unwrap(),
        std::fs::read_to_string(out.join("report.json")).unwrap()
    );

    // Run directories given one by one make the same Table 1.
    let dirs: Vec<PathBuf> = manifest["runs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| plan.join("runs").join(r["name"].as_str().unwrap()))
        .collect();
    let by_dir = root.path().join("by-dir");
    ok(&report(&[&dirs[0], &dirs[1]], &by_dir));
    let j2: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(by_dir.join("report.json")).unwrap()).unwrap();
    assert_eq!(j2["table1"], json["table1"]);

    // Partial data: a run cut back to its first evaluations is compared at the step both reached.
    let cut = root.path().join("cut");
    copy_dir(&dirs[1], &cut);
    let evals = std::fs::read_to_string(cut.join("evaluations.csv")).unwrap();
    let kept: Vec<&str> = evals
        .lines()
        .filter(|l| {
            !l.starts_with(|c: char| c.is_ascii_digit()) || l.split(',').next().unwrap().parse::<u64>().unwrap() <= 400
        })
        .collect();
    std::fs::write(cut.join("evaluations.csv"), kept.join("\n") + "\n").unwrap();
    std::fs::remove_file(cut.join("summary.json")).unwrap();
    let partial = root.path().join("partial");
    let o = report(&[&dirs[0], &cut], &partial);
    ok(&o);
    assert!(text(&o).contains("compared at step 400"), "{}", text(&o));
    let j3: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(partial.join("report.json")).unwrap()).unwrap();
    assert_eq!(j3["table1"]["rows"][0]["cells"][0]["step"], 400);
    assert!(std::fs::read_to_string(partial.join("index.md"))
        .unwrap()
        .contains("compared at step 400, 0.04% of the paper's 1000000 steps"));

    // `--note`: the study's own statement heads index.md and is in report.json; a note file
    // that cannot be read is an error naming it, before anything is written.
    let note = root.path().join("note.md");
    std::fs::write(&note, "A reduced study: 400 steps, *not* the paper's budget.\n").unwrap();
    let noted = root.path().join("noted");
    ok(&moderate().arg("report").arg(&dirs[0]).arg("--out").arg(&noted).arg("--note").arg(&note).output().unwrap());
    let md = std::fs::read_to_string(noted.join("index.md")).unwrap();
    assert!(md.contains("## About this study\n\nA reduced study: 400 steps, *not* the paper's budget."), "{md}");
    let jn: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(noted.join("report.json")).unwrap()).unwrap();
    assert_eq!(jn["note"], "A reduced study: 400 steps, *not* the paper's budget.\n");
    let unwritten = root.path().join("unwritten");
    let o = moderate()
        .arg("report")
        .arg(&dirs[0])
        .arg("--out")
        .arg(&unwritten)
        .arg("--note")
        .arg(root.path().join("no-note.md"))
        .output()
        .unwrap();
    assert!(
        !o.status.success() && text(&o).contains("no-note.md: cannot read the note file") && !unwritten.exists(),
        "{}",
        text(&o)
    );

    // A run without evaluations is a marked gap; an empty directory, a missing one and a plan
    // given with a run directory are errors naming them.
    let bare = root.path().join("bare");
    copy_dir(&dirs[1], &bare);
    std::fs::remove_file(bare.join("evaluations.csv")).unwrap();
    let gap = root.path().join("gap");
    let o = report(&[&dirs[0], &bare], &gap);
    ok(&o);
    let md = std::fs::read_to_string(gap.join("index.md")).unwrap();
    assert!(md.contains("missing") && md.contains("evaluations.csv"), "{md}");
    let empty = root.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    let cases: [(Vec<&Path>, String); 3] = [
        (vec![&empty], format!("{} is neither a plan directory", empty.display())),
        (vec![Path::new("no-such-dir")], "no-such-dir is not a directory".into()),
        (vec![&plan, &dirs[0]], format!("{} is a plan directory: give plan directories alone", plan.display())),
    ];
    for (inputs, want) in cases {
        let o = report(&inputs, &root.path().join("bad"));
        assert!(
            !o.status.success() && text(&o).contains(&want) && !text(&o).contains("panicked"),
            "{want}:\n{}",
            text(&o)
        );
    }
    // Mismatched envs: each task gets its own column and curves, never a mixed cell.
    let other = root.path().join("other-env");
    copy_dir(&dirs[1], &other);
    let cfg = std::fs::read_to_string(other.join("config.toml"))
        .unwrap()
        .replace("\"Pendulum-v1\"", "\"InvertedPendulum-v4\"");
    std::fs::write(other.join("config.toml"), cfg).unwrap();
    let mixed = root.path().join("mixed");
    ok(&report(&[&dirs[0], &other], &mixed));
    let j4: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(mixed.join("report.json")).unwrap()).unwrap();
    assert_eq!(j4["table1"]["tasks"].as_array().unwrap().len(), 2);
    // No run of the inputs is for the crossed cells: not reported, not missing.
    let md = std::fs::read_to_string(mixed.join("index.md")).unwrap();
    let table1: Vec<&str> = md
        .lines()
        .filter(|l| (l.starts_with("| ddpg |") || l.starts_with("| mpg |")) && l.contains("of 2 tasks)"))
        .collect();
    assert!(!table1.is_empty() && table1.iter().all(|l| l.contains("| - |") && !l.contains("missing")), "{md}");

    // A study planned in parts: a second plan over the same runs folder, sharing DDPG's run and
    // adding TD3's, not run yet. Both plans together: each run once, TD3's cell missing.
    let part = root.path().join("plan-part-2");
    let mut c = moderate();
    c.args([
        "sweep",
        "plan",
        "table1",
        "--envs",
        "Pendulum-v1",
        "--algos",
        "ddpg,td3",
        "--seeds",
        "0,1",
        "--steps",
        "600",
    ]);
    for s in settings() {
        c.args(["--set", &s]);
    }
    ok(&c.arg("--runs").arg(plan.join("runs")).arg("--out").arg(&part).output().unwrap());
    let parts = root.path().join("parts");
    ok(&report(&[&plan, &part], &parts));
    let j5: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(parts.join("report.json")).unwrap()).unwrap();
    let rows = j5["table1"]["rows"].as_array().unwrap();
    let algos: Vec<&str> = rows.iter().map(|r| r["algo"].as_str().unwrap()).collect();
    assert_eq!(algos, ["ddpg", "mpg", "td3"], "{}", j5["table1"]);
    let ddpg = &rows[0]["cells"][0];
    assert_eq!(ddpg["scores"].as_array().unwrap().len(), 2, "the shared run counted once: {ddpg}");
    assert!(rows[2]["cells"][0]["scores"].as_array().is_none_or(|s| s.is_empty()), "{}", rows[2]);
    // TD3's run is planned, not run: its cell is missing, where a cell no plan holds is not.
    let md = std::fs::read_to_string(parts.join("index.md")).unwrap();
    assert!(md.lines().any(|l| l.starts_with("| td3 | missing")), "{md}");
}

/// The true-bias table (its mean, sample std and interval recomputed from its per-seed values,
/// its convention stated), and `--check-note`, which fails on a number of the note that the
/// report did not print and passes once the note quotes only printed ones.
#[test]
fn the_true_bias_table_and_a_note_checked_against_the_report() {
    let root = tempfile::tempdir().unwrap();
    let plan = planned_runs(root.path(), 600);
    let out = root.path().join("report");
    ok(&report(&[&plan], &out));
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    let table = &json["true_bias"];
    assert_eq!(table["std"], "sample standard deviation over seeds (divided by n - 1)", "{table}");
    let cell = &table["rows"][0]["cells"][0];
    let per_seed: Vec<f64> = cell["per_seed"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
    assert_eq!(per_seed.len(), 2, "{cell}");
    let mean = per_seed.iter().sum::<f64>() / 2.0;
    let std = ((per_seed[0] - mean).powi(2) + (per_seed[1] - mean).powi(2)).sqrt(); // n - 1 = 1
    let (m, s) = (cell["mean"]["value"].as_f64().unwrap(), cell["std"].as_f64().unwrap());
    assert!((m - mean).abs() < 1e-9 && (s - std).abs() < 1e-9, "{cell}");
    let (lo, hi) = (cell["mean"]["low"].as_f64().unwrap(), cell["mean"]["high"].as_f64().unwrap());
    assert!(lo <= m && m <= hi && lo >= per_seed[0].min(per_seed[1]) - 1e-9, "{cell}");
    let md = std::fs::read_to_string(out.join("index.md")).unwrap();
    assert!(md.contains("## True bias") && md.contains("(divided by n - 1)"), "{md}");

    let note = root.path().join("note.md");
    let checked = |text: &str| {
        std::fs::write(&note, text).unwrap();
        moderate()
            .arg("report")
            .arg(&plan)
            .arg("--out")
            .arg(&out)
            .arg("--note")
            .arg(&note)
            .arg("--check-note")
            .output()
            .unwrap()
    };
    let o = checked(&format!("The DDPG bias is {m:.1} ± {s:.1}, and 12,345.6 was never printed (`seed 77`)."));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("1 number(s)") && err.contains("line 1: 12345.6"), "{err}");
    let o = checked(&format!("The DDPG bias is {m:.1} ± {s:.1} (`seed 77`)."));
    ok(&o);
    assert!(text(&o).contains("every number of"), "{}", text(&o));
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        if e.path().is_file() {
            std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
        }
    }
}

/// Table 3's inputs: `summary.json` records the training loop's wall time, summed over the
/// sessions of a resumed run, and the largest peak RSS of them.
#[test]
fn summary_records_wall_time_and_peak_rss_across_a_resume() {
    let root = tempfile::tempdir().unwrap();
    let cfg = root.path().join("small.toml");
    std::fs::write(&cfg, "algo = \"ddpg\"\nenv = \"Pendulum-v1\"\nseeds = [0]\nlearning_starts = 200\nbatch_size = 32\nbuffer_size = 3000\nactor_hidden = [32, 32]\ncritic_hidden = [32, 32]\neval_every = 0\neval_episodes = 1\nbias_every = 0\ncheckpoint_every = 500\n").unwrap();
    let run = root.path().join("run");
    let usage = || {
        let s: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(run.join("summary.json")).unwrap()).unwrap();
        (s["wall_s"].as_f64().unwrap(), s["peak_rss_bytes"].as_u64().unwrap())
    };
    ok(&moderate()
        .args(["train", "--quiet", "--steps", "400", "--config"])
        .arg(&cfg)
        .arg("--out")
        .arg(&run)
        .output()
        .unwrap());
    let (wall1, rss1) = usage();
    assert!(wall1 > 0.0 && rss1 > 10 << 20, "{wall1} s, {rss1} bytes");
    ok(&moderate().args(["train", "--quiet", "--steps", "800", "--resume"]).arg(&run).output().unwrap());
    let (wall2, rss2) = usage();
    assert!(wall2 > wall1 && rss2 >= rss1, "{wall1} -> {wall2} s, {rss1} -> {rss2} bytes");

    // A session killed (SIGKILL: no summary.json of its own) after a checkpoint still counts up
    // to that checkpoint: it trains 800 -> 6000+ before the kill, the resume only the rest (under
    // 2000 steps). Loop times are compared with loop times, never with a process's own clock:
    // had the resume started again from summary.json's figure, its total would stay below the
    // killed session's, which trained more than twice the steps.
    let mut long = moderate()
        .args(["train", "--quiet", "--steps", "8000", "--resume"])
        .arg(&run)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let latest = run.join("checkpoints").join("latest.safetensors");
    let step = || moderate::checkpoint::Checkpoint::load(&latest).ok().and_then(|c| c.step().ok()).unwrap_or(0);
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(600);
    // Killed once a checkpoint at 6000+ steps and its loop_usage.json are both written.
    let usage_step = || {
        let text = std::fs::read_to_string(run.join("checkpoints").join("loop_usage.json")).unwrap_or_default();
        serde_json::from_str::<serde_json::Value>(&text).ok().and_then(|u| u["step"].as_u64())
    };
    while !(step() >= 6000 && usage_step() == Some(step())) {
        assert!(long.try_wait().unwrap().is_none(), "the run ended before it could be killed");
        assert!(std::time::Instant::now() < deadline, "no checkpoint at 6000 steps in 10 minutes");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    long.kill().unwrap();
    long.wait().unwrap();
    assert_eq!(usage().0, wall2, "the killed session wrote a summary");
    let text = std::fs::read_to_string(run.join("checkpoints").join("loop_usage.json")).unwrap();
    let killed = serde_json::from_str::<serde_json::Value>(&text).unwrap()["loop_wall_s"].as_f64().unwrap();
    assert!(killed > wall2, "the killed session's loop time {killed} s does not add to the run's {wall2} s");
    ok(&moderate().args(["train", "--quiet", "--resume"]).arg(&run).output().unwrap());
    let (wall3, _) = usage();
    assert!(wall3 > killed, "{wall2} -> {wall3} s: the resume dropped the killed session's {killed} s");
}

/// Each committed study whose note is checked, the inputs of its report below `results/` (its
/// kept run logs, and for the protester ablation the reduced-50k cells it sits beside), then
/// the report's other flags (decisive-200k's probabilities during training, which its note
/// quotes).
const COMMITTED_STUDIES: &[(&str, &[&str], &[&str])] = &[
    ("reduced-50k", &["reduced-50k/runs"], &[]),
    ("decisive-200k", &["decisive-200k/runs"], &["--improvement-at", "50000,100000"]),
    (
        "protester-ablation",
        &[
            "protester-ablation/runs",
            "reduced-50k/runs/sac_HalfCheetah-v4_eval_every=5000_bias_every=5000_checkpoint_every=5000_s0-4_c34201312175",
            "reduced-50k/runs/mac_HalfCheetah-v4_eval_every=5000_bias_every=5000_checkpoint_every=5000_s0-4_5c5d373e752c",
            "reduced-50k/runs/sac_Hopper-v4_eval_every=5000_bias_every=5000_checkpoint_every=5000_s0-4_fe921d0bce43",
            "reduced-50k/runs/mac_Hopper-v4_eval_every=5000_bias_every=5000_checkpoint_every=5000_s0-4_be40426b41af",
        ],
        &[],
    ),
];

/// The committed study reports' notes quote only numbers their reports print: each report,
/// rebuilt from its kept run logs, passes `--check-note`.
#[test]
fn the_committed_notes_pass_the_check_against_their_reports() {
    let root = env!("CARGO_MANIFEST_DIR");
    for (study, inputs, flags) in COMMITTED_STUDIES {
        let out = tempfile::tempdir().unwrap();
        let o = moderate()
            .arg("report")
            .args(inputs.iter().map(|input| format!("{root}/results/{input}")))
            .args(*flags)
            // A study in progress keeps the logs of its unfinished runs too: only finished runs count.
            .arg("--finished-only")
            .arg("--out")
            .arg(out.path())
            .arg("--note")
            .arg(format!("{root}/results/notes/{study}.md"))
            .arg("--check-note")
            .output()
            .unwrap();
        ok(&o);
        assert!(text(&o).contains("every number of"), "{study}: {}", text(&o));
    }
}
