//! Episode videos (`src/video.rs`, `envs/src/render.rs`): a rendered Hopper episode is an MP4
//! whose samples are the frames rendered (one per reset and per step), at the env's rate, that
//! decode to moving pictures; `moderate eval --video` records a checkpoint's episodes with the
//! returns of `moderate eval`; unsupported formats and non-MuJoCo envs are refused by name.
//!
//! Needs libEGL.so.1 (Mesa: libegl1, libegl-mesa0, libgl1-mesa-dri; `scripts/setup` installs
//! them as root). Where it cannot be loaded the rendering tests print why and skip.

use envs::render::Renderer;
use moderate::video::{record_episodes, VideoSummary};
use std::path::Path;
use std::process::{Command, Output};

fn moderate(args: &[&str], cwd: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_moderate")).args(args).current_dir(cwd).output().expect("the binary runs")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).to_string()
}

/// False (with the reason printed) where this machine has no libEGL.so.1 to render with; any
/// other rendering failure fails the test.
fn can_render() -> bool {
    let env = envs::make("Hopper-v4", &Default::default()).unwrap();
    match Renderer::new(env.as_ref(), 16, 16) {
        Ok(_) => true,
        Err(e) if e.to_string().contains("cannot load libEGL.so.1") => {
            eprintln!("SKIPPED: no OpenGL to render with: {e}");
            false
        }
        Err(e) => panic!("the renderer failed: {e:#}"),
    }
}

/// What the MP4 holds: (width, height, track timescale, each sample's duration, decoded RGB
/// frames).
pub(crate) struct Decoded {
    pub(crate) size: (u16, u16),
    timescale: u32,
    durations: Vec<u32>,
    pub(crate) frames: Vec<Vec<u8>>,
}

/// Read the MP4's single video track and decode every sample with OpenH264 (AVCC samples turned
/// back into Annex B, the SPS/PPS of `avcC` before the first).
pub(crate) fn decode(path: &Path) -> Decoded {
    let bytes = std::fs::read(path).unwrap();
    let size = bytes.len() as u64;
    let mut reader = mp4::Mp4Reader::read_header(std::io::Cursor::new(bytes), size).expect("a readable MP4");
    assert_eq!(reader.tracks().len(), 1);
    let (&id, track) = reader.tracks().iter().next().unwrap();
    let (w, h) = (track.width(), track.height());
    let timescale = track.timescale();
    let mut annexb = vec![];
    for ps in [track.sequence_parameter_set().unwrap(), track.picture_parameter_set().unwrap()] {
        annexb.extend_from_slice(&[0, 0, 0, 1]);
        annexb.extend_from_slice(ps);
    }
    let n = reader.sample_count(id).unwrap();
    let mut decoder = openh264::decoder::Decoder::new().unwrap();
    let (mut durations, mut frames) = (vec![], vec![]);
    for i in 1..=n {
        let sample = reader.read_sample(id, i).unwrap().expect("every sample is there");
        durations.push(sample.duration);
        let mut rest = &sample.bytes[..];
        while !rest.is_empty() {
            let len = u32::from_be_bytes(rest[..4].try_into().unwrap()) as usize;
            annexb.extend_from_slice(&[0, 0, 0, 1]);
            annexb.extend_from_slice(&rest[4..4 + len]);
            rest = &rest[4 + len..];
        }
        if let Some(yuv) = decoder.decode(&annexb).expect("a decodable sample") {
            let mut rgb = vec![0; w as usize * h as usize * 3];
            yuv.write_rgb8(&mut rgb);
            frames.push(rgb);
        }
        annexb.clear();
    }
    for yuv in decoder.flush_remaining().unwrap() {
        let mut rgb = vec![0; w as usize * h as usize * 3];
        yuv.write_rgb8(&mut rgb);
        frames.push(rgb);
    }
    Decoded { size: (w, h), timescale, durations, frames }
}

fn mean_abs_diff(a: &[u8], b: &[u8]) -> f64 {
    a.iter().zip(b).map(|(&x, &y)| (x as f64 - y as f64).abs()).sum::<f64>() / a.len() as f64
}

#[test]
fn a_hopper_episode_is_an_mp4_with_one_frame_per_step() {
    if !can_render() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("hopper.mp4");
    let mut env = envs::make("Hopper-v4", &Default::default()).unwrap();
    let joints = env.action_space().low.len();
    let mut t = 0usize;
    // A swing of every joint over its whole range, so that the body moves in the picture.
    let policy = |_: &[f64]| {
        t += 1;
        Ok((0..joints).map(|j| (0.3 * t as f64 + j as f64).sin() as f32).collect())
    };
    let v: VideoSummary = record_episodes(env.as_mut(), &[7, 8], Some(40), (64, 48), &out, policy).unwrap();
    assert_eq!(v.steps.len(), 2);
    assert!(v.steps.iter().all(|&s| (1..=40).contains(&s)), "{:?}", v.steps);
    assert_eq!(v.frames, v.steps.iter().map(|s| s + 1).sum::<usize>(), "one frame per reset and per step");
    assert_eq!(v.fps, 125.0);
    let d = decode(&out);
    assert_eq!(d.size, (64, 48));
    assert_eq!(d.durations.len(), v.frames, "MP4 samples");
    assert_eq!(d.frames.len(), v.frames, "decoded frames");
    // Hopper's dt is 0.008 s: 125 frames per second of the track's clock.
    assert!(
        d.durations.iter().all(|&du| du as f64 / d.timescale as f64 == 0.008),
        "{} {:?}",
        d.timescale,
        &d.durations[..3]
    );
    let (first, last) = (&d.frames[0], &d.frames[v.steps[0]]);
    assert!(mean_abs_diff(first, last) > 1.0, "the first and last frames of episode 0 are alike");
    let mean = first.iter().map(|&x| x as f64).sum::<f64>() / first.len() as f64;
    let spread = first.iter().map(|&x| (x as f64 - mean).abs()).sum::<f64>() / first.len() as f64;
    assert!(spread > 5.0, "the first frame is flat (mean {mean}, spread {spread})");
    // Nothing but the video is left in the directory (the temporary file was renamed).
    let left: Vec<_> = std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert_eq!(left, vec![std::ffi::OsString::from("hopper.mp4")]);
}

#[test]
fn eval_video_records_the_checkpoints_episodes_with_its_returns() {
    if !can_render() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let mut train = crate::small::train_args("td3", "Hopper-v4", 300, &[("--out", run.to_str().unwrap())]);
    train.push("--quiet".into());
    let o = moderate(&train.iter().map(String::as_str).collect::<Vec<_>>(), dir.path());
    assert!(o.status.success(), "{}", stderr(&o));
    let ck = run.join("checkpoints/latest.safetensors");
    let ck = ck.to_str().unwrap();
    let last_json = |o: &Output| -> serde_json::Value {
        assert!(o.status.success(), "{}", stderr(o));
        serde_json::from_str(String::from_utf8_lossy(&o.stdout).lines().last().unwrap()).unwrap()
    };
    let plain = last_json(&moderate(&["eval", "--checkpoint", ck, "--episodes", "2", "--env-seed", "5"], dir.path()));
    let o = moderate(
        &[
            "eval",
            "--checkpoint",
            ck,
            "--episodes",
            "2",
            "--env-seed",
            "5",
            "--video",
            "ep.mp4",
            "--video-size",
            "32x32",
        ],
        dir.path(),
    );
    let video = last_json(&o);
    assert_eq!(video["returns"], plain["returns"], "the recorded episodes are the evaluated ones");
    let steps: Vec<u64> = video["video"]["steps"].as_array().unwrap().iter().map(|s| s.as_u64().unwrap()).collect();
    let frames = video["video"]["frames"].as_u64().unwrap();
    assert_eq!(frames, steps.iter().map(|s| s + 1).sum::<u64>());
    let d = decode(&dir.path().join("ep.mp4"));
    assert_eq!((d.size, d.durations.len() as u64, d.frames.len() as u64), ((32, 32), frames, frames));

    // The exported actor, run on the host, records the same episodes.
    assert!(moderate(&["export", "--checkpoint", ck, "--out", "actor.safetensors"], dir.path()).status.success());
    let o = moderate(
        &[
            "eval",
            "--policy",
            "actor.safetensors",
            "--episodes",
            "2",
            "--env-seed",
            "5",
            "--video",
            "policy.mp4",
            "--video-size",
            "32x32",
        ],
        dir.path(),
    );
    let from_policy = last_json(&o);
    assert_eq!(from_policy["video"]["steps"], video["video"]["steps"]);
    for (p, c) in from_policy["returns"].as_array().unwrap().iter().zip(plain["returns"].as_array().unwrap()) {
        let (p, c) = (p.as_f64().unwrap(), c.as_f64().unwrap());
        assert!((p - c).abs() <= 1e-5 * (1.0 + c.abs()), "policy return {p} vs checkpoint return {c}");
    }
    assert_eq!(decode(&dir.path().join("policy.mp4")).frames.len() as u64, frames);
}

#[test]
fn unsupported_formats_sizes_and_envs_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let refused = |args: &[&str], needle: &str| {
        let o = moderate(args, dir.path());
        assert!(!o.status.success() && stderr(&o).contains(needle), "{args:?}: {}", stderr(&o));
        assert!(!stderr(&o).contains("panicked"), "{}", stderr(&o));
    };
    // Refused before the checkpoint is read (there is none).
    refused(&["eval", "--checkpoint", "none.safetensors", "--video", "out.gif"], "unsupported video format .gif");
    refused(&["eval", "--checkpoint", "none.safetensors", "--video", "out"], "no file extension");
    refused(
        &["eval", "--checkpoint", "none.safetensors", "--video", "out.mp4", "--video-size", "63x64"],
        "must be even",
    );
    refused(&["eval", "--checkpoint", "none.safetensors", "--video-size", "64x64"], "--video");
    let left: Vec<_> = std::fs::read_dir(dir.path()).unwrap().collect();
    assert!(left.is_empty(), "{left:?}");

    let mut pendulum = envs::make("Pendulum-v1", &Default::default()).unwrap();
    let err = Renderer::new(pendulum.as_ref(), 64, 64).err().expect("Pendulum has no renderer");
    assert!(err.to_string().contains("Pendulum-v1 has no MuJoCo renderer"), "{err}");
    let out = dir.path().join("p.mp4");
    let err = record_episodes(pendulum.as_mut(), &[0], Some(3), (64, 64), &out, |_| Ok(vec![0.0])).unwrap_err();
    assert!(err.to_string().contains("Pendulum-v1 has no MuJoCo renderer"), "{err}");
    assert!(!out.exists());
}
