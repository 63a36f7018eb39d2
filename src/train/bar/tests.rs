use super::*;

fn snapshot(seeds: usize) -> Snapshot {
    Snapshot {
        step: 4826,
        total: 20000,
        elapsed_s: 723.0,
        eta_s: Some(2890.4),
        steps_per_s: Some(5.53),
        updates_per_s: Some(5.4),
        returns: (0..seeds).map(|k| (k > 0).then_some(1000.0 + k as f64)).collect(),
        eval: Some((4000, (0..seeds).map(|k| 198.6 + k as f64).collect())),
        bias: Some((4000, (0..seeds).map(|k| (12.3 + k as f64, 0.05)).collect())),
    }
}

#[test]
fn durations_read_as_tqdm_writes_them() {
    for (s, shown) in [(0.0, "0:00"), (59.6, "1:00"), (723.0, "12:03"), (3600.0 * 25.0 + 61.0, "25:01:01")] {
        assert_eq!(duration(s), shown);
    }
}

#[test]
fn a_wide_terminal_shows_every_figure_of_every_seed() {
    let s = snapshot(2);
    let shown = fit(&s, 200);
    for part in [
        "█",
        "4826/20000 steps",
        "[12:03<48:10]",
        "5.53 steps/s 5.40 updates/s",
        "| return - 1001",
        "| eval 198.6 199.6",
        "| bias Q-G +12.3 (+0.05) +13.3 (+0.05)",
    ] {
        assert!(shown.contains(part), "{part:?} missing from {shown:?}");
    }
}

#[test]
fn the_bar_never_exceeds_the_width_and_always_shows_the_steps() {
    for seeds in [1, 5, 40] {
        let s = snapshot(seeds);
        for width in 16..240 {
            let shown = fit(&s, width);
            let len = shown.chars().count();
            assert!(len <= width, "{len} > {width}: {shown:?}");
            assert!(shown.contains("4826/20000 steps"), "{shown:?}");
        }
    }
    // Many seeds on an ordinary terminal: the lists become means, the time stays.
    let shown = fit(&snapshot(40), 100);
    assert!(shown.contains("[12:03<48:10]") && shown.contains("eval mean 218.1"), "{shown:?}");
    // The ETA outlasts the speeds, which outlast the evaluation.
    let narrow = fit(&snapshot(1), 40);
    assert!(narrow.contains("48:10") && !narrow.contains("eval"), "{narrow:?}");
    // The bar graphic gives way to the time and speeds only, not to the per-seed lists.
    let usual = fit(&snapshot(2), 79);
    assert!(usual.starts_with("████") && usual.contains("updates/s") && !usual.contains("| eval"), "{usual:?}");
    let wider = fit(&snapshot(2), 100);
    assert!(wider.starts_with("████") && wider.contains("| eval 198.6 199.6"), "{wider:?}");
}

#[test]
fn a_plain_line_has_every_field_in_seed_order() {
    let l = line(&snapshot(2));
    assert_eq!(
        l,
        "progress step=4826/20000 elapsed=12:03 eta=48:10 env_steps_per_s=5.53 updates_per_s=5.40 return=-,1001.0 \
         eval_step=4000 eval=198.6,199.6 bias_step=4000 bias=+12.3,+13.3 normalised_bias=+0.05,+0.05"
    );
    let early = Snapshot { step: 3, total: 10, returns: vec![None], ..Default::default() };
    assert_eq!(line(&early), "progress step=3/10 elapsed=0:00 eta=? env_steps_per_s=? updates_per_s=? return=-");
}

/// A run like the issue's: 20000 steps, warm-up to 2000 at 820 steps/s, then 55 steps/s.
fn hopper_like(evals: u64) -> (Schedule, impl Fn(u64) -> Duration) {
    let schedule = Schedule { total: 20_000, learning_starts: 2000, log_every: 1000, eval_every: evals, bias_every: 0 };
    let at =
        |step: u64| Duration::from_secs_f64(step.min(2000) as f64 / 820.0 + step.saturating_sub(2000) as f64 / 55.0);
    (schedule, at)
}

#[test]
fn the_eta_counts_each_remaining_step_at_the_rate_of_its_phase() {
    let (schedule, at) = hopper_like(0);
    let t0 = Instant::now();
    let mut eta = Eta::new(schedule, t0, 0);
    for step in 1..=3333 {
        eta.tick(t0 + at(step), step);
        if step == 1000 {
            // Still warming up: the training's rate is not known yet.
            assert_eq!(eta.remaining_s(t0 + at(step), step), None);
        }
    }
    // 13 seconds into the training: the rest at 55 steps/s, about 303 s (a rate smoothed
    // over the whole run still said about 20 s here).
    let left = eta.remaining_s(t0 + at(3333), 3333).unwrap();
    let want = (20_000.0 - 3333.0) / 55.0;
    assert!((left - want).abs() < 0.02 * want, "{left} s left, want {want}");
    // Resumed inside the warm-up, the two phases add up.
    let mut eta = Eta::new(schedule, t0, 1000);
    for step in 1001..=2100 {
        eta.tick(t0 + at(step) - at(1000), step);
    }
    let left = eta.remaining_s(t0 + at(2100) - at(1000), 2100).unwrap();
    let want = (20_000.0 - 2100.0) / 55.0;
    assert!((left - want).abs() < 0.02 * want, "{left} s left, want {want}");
}

#[test]
fn the_eta_adds_the_evaluations_to_come_and_keeps_them_out_of_the_rates() {
    let (schedule, at) = hopper_like(5000);
    let t0 = Instant::now();
    let mut eta = Eta::new(schedule, t0, 0);
    let pause = Duration::from_secs(10);
    for step in 1..=6000 {
        // One evaluation of 10 s at step 5000: every later step is that much later.
        let now = t0 + at(step) + if step > 5000 { pause } else { Duration::ZERO };
        eta.tick(now, step);
        if step == 5000 {
            eta.evaluated(pause, false);
        }
    }
    let now = t0 + at(6000) + pause;
    // Evaluations at 10000 and 15000 and the final one, 10 s each.
    let want = (20_000.0 - 6000.0) / 55.0 + 3.0 * 10.0;
    let left = eta.remaining_s(now, 6000).unwrap();
    assert!((left - want).abs() < 0.02 * want, "{left} s left, want {want}");
}

#[test]
fn rates_smooth_towards_the_current_speed() {
    let t0 = Instant::now();
    let mut r = Rates::new(t0, 0, 0);
    assert_eq!(r.get(t0, 0, 0), None);
    r.sample(t0 + Duration::from_millis(500), 50, 0);
    assert_eq!(r.get(t0 + Duration::from_secs(1), 100, 50), Some((100.0, 50.0)), "before a sample: since the start");
    r.sample(t0 + Duration::from_secs(1), 100, 50);
    assert_eq!(r.get(t0 + Duration::from_secs(1), 100, 50), Some((100.0, 50.0)));
    // Ten times faster for a second: part of the way there, no further.
    r.sample(t0 + Duration::from_secs(2), 1100, 550);
    let (s, u) = r.get(t0 + Duration::from_secs(2), 1100, 550).unwrap();
    assert!(s > 100.0 && s < 1000.0 && u > 50.0 && u < 500.0, "{s} {u}");
}
