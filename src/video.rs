//! Episode videos: `moderate eval --checkpoint CK --video out.mp4` renders episodes of a policy
//! offscreen ([`envs::render::Renderer`], MuJoCo's renderer on a headless EGL context) and
//! writes them as one H.264 video in an MP4 file.
//!
//! * [`record_episodes`] runs episodes of any policy (`obs -> action` in [-1, 1]) and
//!   writes the file; `moderate eval --video` (`eval.rs`) gives it a checkpoint's compiled
//!   actor or an exported policy, with the same episodes (reset seeds) and returns as
//!   `moderate eval` without `--video`.
//! * Frames: one after each reset and one after each step, as Gymnasium's `RecordVideo` takes
//!   them, so an episode of T steps gives T + 1 frames. They play at the env's rate, one frame
//!   per `dt` (Gymnasium's `render_fps` = 1/dt, e.g. Hopper 125 fps, HalfCheetah 20 fps).
//! * Encoding: OpenH264 (the `openh264` crate, built from its bundled source), constrained
//!   baseline profile, a fixed quantiser, no skipped frames, a key frame every 2 s; muxed by the `mp4` crate
//!   (ISO-BMFF: `ftyp`, `mdat`, `moov` with an `avcC` holding the SPS/PPS, samples as
//!   length-prefixed NAL units). The whole file is built in memory and written atomically.
//! * The format follows the extension: only `.mp4`; another one is refused before any work.
//!
//! Not here: the pixels (`envs/src/render.rs`), the policy and its episodes (`eval.rs`).

use crate::atomic::write_target;
use crate::episodes::{run_lockstep, Event, Then};
use crate::out_guard::{Kind, Output};
use anyhow::{anyhow, bail, Context, Result};
use envs::render::Renderer;
use envs::Env;
use std::path::{Path, PathBuf};

/// Clock ticks per second of the video track (the MPEG convention); a frame lasts
/// `round(dt * 90000)` ticks, exact for every task's dt here.
const TIMESCALE: u32 = 90_000;

/// Seconds between key frames.
const KEY_FRAME_EVERY_S: f64 = 2.0;

/// What [`record_episodes`] did.
#[derive(Clone, Debug, PartialEq)]
pub struct VideoSummary {
    pub path: PathBuf,
    /// Frames in the video (the sum of each episode's steps + 1).
    pub frames: usize,
    /// Frames per second (1 / dt).
    pub fps: f64,
    pub steps: Vec<usize>,
    /// Each episode's undiscounted return (over the steps run).
    pub returns: Vec<f64>,
}

/// Parse `--video-size WxH` (e.g. `480x480`).
pub fn parse_size(s: &str) -> std::result::Result<(usize, usize), String> {
    let bad = || format!("`{s}` is not a frame size WIDTHxHEIGHT (e.g. 480x480)");
    let (w, h) = s.split_once(['x', 'X']).ok_or_else(bad)?;
    let (w, h) = (w.trim().parse().map_err(|_| bad())?, h.trim().parse().map_err(|_| bad())?);
    check_size((w, h))?;
    Ok((w, h))
}

/// H.264 in 4:2:0 needs even sides; OpenH264 encodes up to 3840x2160 (level 5.2), either way.
fn check_size((w, h): (usize, usize)) -> std::result::Result<(), String> {
    let ok = |s: usize| (16..=3840).contains(&s) && s.is_multiple_of(2);
    if !ok(w) || !ok(h) || w.min(h) > 2160 {
        return Err(format!("video size {w}x{h}: width and height must be even numbers from 16 to 3840, the smaller at most 2160 (H.264 4:2:0, OpenH264's limit)"));
    }
    Ok(())
}

/// Refuse what the video cannot be written as or to, before any episode runs: an extension
/// other than `.mp4`, a missing directory, and what the output guard refuses
/// ([`out_guard`](crate::out_guard): a run's files, a checkpoint, one of `inputs`, a non-file,
/// and unless `overwrite` a file that is not an MP4). Returns the file to replace (a symlink's
/// target).
pub fn check_out(out: &Path, inputs: &[(&str, &Path)], overwrite: bool) -> Result<PathBuf> {
    let extension = out.extension().map(|e| e.to_string_lossy().to_lowercase());
    if extension.as_deref() != Some("mp4") {
        let p = extension.map_or("no file extension".into(), |e| format!("unsupported video format .{e}"));
        bail!("--video {}: {p}; the only format is MP4 (H.264): name the file *.mp4", out.display());
    }
    let target = write_target(out).with_context(|| format!("--video {}", out.display()))?;
    let dir = crate::atomic::parent_dir(&target);
    if !dir.is_dir() {
        bail!("--video {}: the directory {} does not exist", out.display(), dir.display());
    }
    Output { flag: "--video", path: out, kind: Kind::Mp4, inputs, overwrite }.check()
}

/// Run one episode per reset seed with `policy` (observation -> action in [-1, 1], mapped to
/// the env's bounds as in every evaluation), each capped at `max_steps` steps if given (else
/// the env's TimeLimit ends it), rendering `size` (width, height) frames, and write them as an
/// MP4 video to `out`, refused before any episode as [`check_out`] refuses it, except for the
/// kind of a file already there (that is the command's to check, which knows `--overwrite`).
pub fn record_episodes(
    env: &mut dyn Env,
    reset_seeds: &[u64],
    max_steps: Option<usize>,
    size: (usize, usize),
    out: &Path,
    mut policy: impl FnMut(&[f64]) -> Result<Vec<f32>>,
) -> Result<VideoSummary> {
    if reset_seeds.is_empty() {
        bail!("a video needs at least one episode");
    }
    let target = check_out(out, &[], true)?;
    check_size(size).map_err(|e| anyhow!(e))?;
    // The built-in MuJoCo tasks are drawn here; a Gymnasium env made for a video draws its own.
    let mut renderer = (!env.draws_frames()).then(|| Renderer::new(env, size.0, size.1)).transpose()?;
    let mut encoder = H264::new(size, env.dt())?;
    let (mut steps, mut returns) = (vec![0], vec![0.0]);
    let space = env.action_space().clone();
    let mut envs = [env];
    run_lockstep(
        &mut envs,
        &space,
        |_, i: u64| reset_seeds[i as usize],
        |obs| Ok((vec![policy(&obs[0])?], ())),
        |event| {
            let (env, step) = match event {
                Event::Reset { env, .. } => (env, None),
                Event::Step { env, step, .. } => (env, Some(step)),
            };
            match renderer.as_mut() {
                Some(r) => encoder.frame(&r.render(env)?)?,
                None => encoder.frame(&own_frame(env, size)?)?,
            }
            let Some(step) = step else { return Ok(Then::Go) };
            let (t, ret) = (steps.last_mut().expect("one entry per episode"), returns.last_mut().expect("likewise"));
            *t += 1;
            *ret += step.reward;
            if !(step.terminated || step.truncated || max_steps.is_some_and(|m| *t >= m)) {
                return Ok(Then::Go);
            }
            if steps.len() == reset_seeds.len() {
                return Ok(Then::Stop);
            }
            steps.push(0);
            returns.push(0.0);
            Ok(Then::EndEpisode)
        },
    )?;
    let frames = encoder.samples.len();
    crate::atomic::write_atomic(&target, &encoder.finish()?)?;
    Ok(VideoSummary { path: out.to_path_buf(), frames, fps: 1.0 / envs[0].dt(), steps, returns })
}

/// Refuses an env that cannot be recorded (one without a MuJoCo model), naming it.
pub fn renderable(env: &dyn Env, id: &str) -> Result<()> {
    if env.mujoco_sim().is_none() && !env.draws_frames() {
        bail!("{id} has no MuJoCo renderer (it is not a MuJoCo env): --video needs one");
    }
    Ok(())
}

/// The frame an env draws itself ([`Env::rgb_frame`]), which must have the video's size (a
/// Gymnasium env that takes no `width` and `height` draws at its own size).
fn own_frame(env: &dyn Env, size: (usize, usize)) -> Result<Vec<u8>> {
    let (w, h, rgb) = env.rgb_frame().expect("an env that draws its own frames")?;
    if (w, h) != size {
        let (id, (sw, sh)) = (env.id(), size);
        bail!("{id} draws {w}x{h} frames (its render() takes no width and height), not --video-size {sw}x{sh}: give --video-size {w}x{h}");
    }
    Ok(rgb)
}

/// An H.264 stream being encoded, and its samples for the MP4 file.
struct H264 {
    encoder: openh264::encoder::Encoder,
    size: (usize, usize),
    /// Ticks of [`TIMESCALE`] per frame.
    frame_ticks: u32,
    /// The first SPS and PPS NAL units (without start codes), for the `avcC` box.
    sps: Option<Vec<u8>>,
    pps: Option<Vec<u8>>,
    /// Each frame: AVCC sample bytes (4-byte big-endian length before each NAL unit), key frame.
    samples: Vec<(Vec<u8>, bool)>,
    yuv: openh264::formats::YUVBuffer,
}

impl H264 {
    fn new(size: (usize, usize), dt: f64) -> Result<H264> {
        use openh264::encoder::{BitRate, EncoderConfig, FrameRate, IntraFramePeriod, Profile, RateControlMode};
        let fps = 1.0 / dt;
        let frame_ticks = (dt * TIMESCALE as f64).round() as u32;
        if frame_ticks == 0 {
            bail!("env step of {dt} s is too short for a video frame");
        }
        // A fixed quantiser (rate control off): OpenH264 can only hold a bit rate by skipping
        // frames, and every frame must be in the video. The bit rate is a hint for the levels.
        let bps = (size.0 * size.1) as f64 * fps * 0.1;
        let config = EncoderConfig::new()
            .profile(Profile::Baseline)
            .max_frame_rate(FrameRate::from_hz(fps as f32))
            .bitrate(BitRate::from_bps(bps.clamp(100e3, 20e6) as u32))
            .rate_control_mode(RateControlMode::Off)
            .skip_frames(false)
            .intra_frame_period(IntraFramePeriod::from_num_frames((KEY_FRAME_EVERY_S * fps).round().max(1.0) as u32));
        let encoder = openh264::encoder::Encoder::with_api_config(openh264::OpenH264API::from_source(), config)
            .map_err(|e| anyhow!("cannot start the H.264 encoder: {e}"))?;
        let yuv = openh264::formats::YUVBuffer::new(size.0, size.1);
        Ok(H264 { encoder, size, frame_ticks, sps: None, pps: None, samples: vec![], yuv })
    }

    /// Encode one RGB frame (rows top to bottom).
    fn frame(&mut self, rgb: &[u8]) -> Result<()> {
        use openh264::encoder::FrameType;
        self.yuv.read_rgb8(openh264::formats::RgbSliceU8::new(rgb, self.size));
        let ms = (self.samples.len() as u64 * self.frame_ticks as u64 * 1000) / TIMESCALE as u64;
        let stream = self
            .encoder
            .encode_at(&self.yuv, openh264::Timestamp::from_millis(ms))
            .map_err(|e| anyhow!("H.264 encoding of frame {} failed: {e}", self.samples.len()))?;
        let mut sample = vec![];
        for nal in openh264::nal_units(&stream.to_vec()) {
            let nal = strip_start_code(nal);
            // NAL unit types 7 and 8 are the SPS and PPS, kept for the `avcC` box.
            let param_set = match nal.first().map(|h| h & 0x1f) {
                None => continue,
                Some(7) => &mut self.sps,
                Some(8) => &mut self.pps,
                Some(_) => {
                    sample.extend_from_slice(&(nal.len() as u32).to_be_bytes());
                    sample.extend_from_slice(nal);
                    continue;
                }
            };
            param_set.get_or_insert_with(|| nal.to_vec());
        }
        if sample.is_empty() {
            bail!("the H.264 encoder returned no picture for frame {}", self.samples.len());
        }
        self.samples.push((sample, matches!(stream.frame_type(), FrameType::IDR | FrameType::I)));
        Ok(())
    }

    /// The MP4 file's bytes.
    fn finish(self) -> Result<Vec<u8>> {
        use mp4::{AvcConfig, FourCC, MediaConfig, Mp4Config, Mp4Sample, Mp4Writer, TrackConfig, TrackType};
        let (Some(sps), Some(pps)) = (self.sps, self.pps) else {
            bail!("the H.264 encoder wrote no SPS/PPS");
        };
        let brand = |s: &[u8; 4]| FourCC::from(*s);
        let config = Mp4Config {
            major_brand: brand(b"isom"),
            minor_version: 512,
            compatible_brands: vec![brand(b"isom"), brand(b"iso2"), brand(b"avc1"), brand(b"mp41")],
            timescale: 1000,
        };
        let mux = |e: mp4::Error| anyhow!("MP4 muxing failed: {e}");
        let mut w = Mp4Writer::write_start(std::io::Cursor::new(Vec::new()), &config).map_err(mux)?;
        let avc =
            AvcConfig { width: self.size.0 as u16, height: self.size.1 as u16, seq_param_set: sps, pic_param_set: pps };
        w.add_track(&TrackConfig {
            track_type: TrackType::Video,
            timescale: TIMESCALE,
            language: "und".into(),
            media_conf: MediaConfig::AvcConfig(avc),
        })
        .map_err(mux)?;
        for (i, (bytes, is_sync)) in self.samples.into_iter().enumerate() {
            let sample = Mp4Sample {
                start_time: i as u64 * self.frame_ticks as u64,
                duration: self.frame_ticks,
                rendering_offset: 0,
                is_sync,
                bytes: bytes.into(),
            };
            w.write_sample(1, &sample).map_err(mux)?;
        }
        w.write_end().map_err(mux)?;
        Ok(w.into_writer().into_inner())
    }
}

/// A NAL unit without its Annex B start code (`00 00 01` or `00 00 00 01`).
fn strip_start_code(nal: &[u8]) -> &[u8] {
    let zeros = nal.iter().take_while(|&&b| b == 0).count();
    if zeros >= 2 && nal.get(zeros) == Some(&1) {
        &nal[zeros + 1..]
    } else {
        nal
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes() {
        assert_eq!(parse_size("480x480"), Ok((480, 480)));
        assert_eq!(parse_size("64X32"), Ok((64, 32)));
        assert!(parse_size("63x64").is_err());
        assert!(parse_size("8x8").is_err());
        assert!(parse_size("480").is_err());
    }

    #[test]
    fn start_codes() {
        assert_eq!(strip_start_code(&[0, 0, 0, 1, 0x67, 5]), &[0x67, 5]);
        assert_eq!(strip_start_code(&[0, 0, 1, 0x68]), &[0x68]);
        assert_eq!(strip_start_code(&[0x65, 1]), &[0x65, 1]);
    }

    #[test]
    fn extensions() {
        let dir = std::env::temp_dir();
        let err = check_out(&dir.join("a.gif"), &[], false).unwrap_err();
        crate::assert_contains(err, &["unsupported video format .gif"]);
        assert!(check_out(&dir.join("a"), &[], false).unwrap_err().to_string().contains("no file extension"));
        assert!(check_out(&dir.join("a.MP4"), &[], false).is_ok());
    }
}
