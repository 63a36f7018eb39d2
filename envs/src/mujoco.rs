//! The only module that talks to MuJoCo (through mujoco-rs): finding and loading Gymnasium's model
//! XMLs, the log handler, and the `MujocoEnv` machinery every MuJoCo task shares.
//!
//! What lives here mirrors Gymnasium's `mujoco_env.py`: `init_qpos/init_qvel` taken from fresh
//! data, `set_state` (write qpos/qvel, then `mj_forward`), and one env step = write `ctrl`,
//! `mj_step` `frame_skip` times, then `mj_rnePostConstraint` once (which fills `cfrc_ext`).
//! Task-specific observation and reward code lives in `tasks/`; the Env API in `lib.rs`.
//!
//! Files come from `.deps/` (unpacked by `scripts/setup`), located at run time as
//! `$MODERATE_DEPS_DIR` if set, else `<workspace>/.deps` fixed at compile time.
use anyhow::{bail, Context, Result};
use mujoco_rs::prelude::{MjData, MjLogMessage, MjModel, MjtLogLevel};
use std::collections::{BTreeMap, HashMap, VecDeque};
use std::path::PathBuf;
use std::sync::{Arc, Mutex, Once, OnceLock};

/// Where `scripts/setup` unpacked the wheels: `$MODERATE_DEPS_DIR`, else the workspace's `.deps`.
pub fn deps_dir() -> PathBuf {
    match std::env::var_os("MODERATE_DEPS_DIR") {
        Some(dir) if !dir.is_empty() => PathBuf::from(dir),
        _ => PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../.deps")),
    }
}

/// The path of one of Gymnasium's model XMLs inside the unpacked gymnasium wheel.
pub fn asset_path(xml: &str) -> PathBuf {
    deps_dir().join("gymnasium/gymnasium/envs/mujoco/assets").join(xml)
}

/// MuJoCo messages (warnings at load or step time) kept for `mujoco_messages`; the oldest are
/// dropped past this many, because a long unstable run could otherwise grow without bound.
const MAX_MESSAGES: usize = 256;

static MESSAGES: Mutex<VecDeque<String>> = Mutex::new(VecDeque::new());
static LOG_HANDLER: Once = Once::new();

/// MuJoCo's own handler prints to the console *and* appends to `MUJOCO_LOG.TXT` in the current
/// working directory (half_cheetah.xml's `settotalmass` deprecation warning does so on every
/// load). This one keeps the text in memory instead, and echoes it to stderr only when
/// `MODERATE_MUJOCO_LOG=stderr`, or always for an error (MuJoCo exits the process after one).
fn log_handler(message: &MjLogMessage) {
    // mujoco-rs enables every topic, so MuJoCo also sends info messages (compile timings).
    if matches!(message.level(), MjtLogLevel::mjLOG_DEBUG | MjtLogLevel::mjLOG_INFO) {
        return;
    }
    let text = format!("{:?}: {}", message.level(), message.subject());
    let text = match message.body() {
        Some(body) if !body.is_empty() => format!("{text} {body}"),
        _ => text,
    };
    let echo = std::env::var("MODERATE_MUJOCO_LOG").is_ok_and(|v| v == "stderr");
    if echo || message.level() == MjtLogLevel::mjLOG_ERROR {
        eprintln!("mujoco: {text}");
    }
    if let Ok(mut messages) = MESSAGES.lock() {
        if messages.len() == MAX_MESSAGES {
            messages.pop_front();
        }
        messages.push_back(text);
    }
}

/// The MuJoCo log messages seen so far in this process (oldest first, at most 256).
pub fn mujoco_messages() -> Vec<String> {
    MESSAGES.lock().map(|m| m.iter().cloned().collect()).unwrap_or_default()
}

fn install_log_handler() {
    // SAFETY (of `set_log_handler`): no other thread may use MuJoCo during the call. Every MuJoCo
    // use in this crate starts from `load_model`, which runs this Once first, and Once makes
    // concurrent callers wait until it has completed.
    LOG_HANDLER.call_once(|| unsafe { mujoco_rs::prelude::set_log_handler(log_handler) });
}

/// Loaded models by path: a vectorised runner builds S envs of one task, and they share one
/// immutable `MjModel` (it is `Sync`); each env owns its own `MjData`.
static MODELS: OnceLock<Mutex<HashMap<PathBuf, Arc<MjModel>>>> = OnceLock::new();

/// Load (or fetch from the cache) one of Gymnasium's model XMLs, with errors that name the file.
pub fn load_model(xml: &str) -> Result<Arc<MjModel>> {
    install_log_handler();
    let path = asset_path(xml);
    let cache = MODELS.get_or_init(|| Mutex::new(HashMap::new()));
    if let Some(model) = cache.lock().unwrap().get(&path) {
        return Ok(model.clone());
    }
    if !path.is_file() {
        bail!(
            "model file {} not found: run scripts/setup (it unpacks gymnasium==1.4.0 into .deps/), \
             or point MODERATE_DEPS_DIR at a directory that holds the unpacked wheel",
            path.display()
        );
    }
    let model = MjModel::from_xml(&path).map_err(|e| {
        anyhow::anyhow!(
            "MuJoCo could not load model file {}: {e:?}; the file may be corrupt: run scripts/setup \
             again (delete .deps/gymnasium first to re-fetch it)",
            path.display()
        )
    })?;
    let model = Arc::new(model);
    cache.lock().unwrap().insert(path, model.clone());
    Ok(model)
}

/// The version of the linked libmujoco, e.g. 3017000 for 3.17.0.
pub fn mujoco_version() -> i32 {
    // SAFETY: mj_version reads a compile-time constant of the library.
    unsafe { mujoco_rs::mujoco_c::mj_version() }
}

/// Names of MuJoCo's warning counters (`mjtWarning`, in order), as reported in step info with
/// the prefix `mujoco_warning_`.
pub const WARNING_NAMES: [&str; 7] =
    ["inertia", "contactfull", "cnstrfull", "badqpos", "badqvel", "badqacc", "badctrl"];

/// One MuJoCo simulation as Gymnasium's `MujocoEnv` drives it.
pub struct Sim {
    pub model: Arc<MjModel>,
    pub data: MjData<Arc<MjModel>>,
    pub frame_skip: usize,
    /// qpos/qvel of fresh data (model qpos0, and zeros), the centre of the reset noise.
    pub init_qpos: Vec<f64>,
    pub init_qvel: Vec<f64>,
    /// Warning counters at the last reset or step, so each step reports only its new warnings.
    warnings_seen: Vec<i32>,
    pub xml: &'static str,
}

impl Sim {
    pub fn new(xml: &'static str, frame_skip: usize) -> Result<Sim> {
        let model = load_model(xml)?;
        let data =
            MjData::try_new(model.clone()).with_context(|| format!("could not allocate MuJoCo data for {xml}"))?;
        let init_qpos = data.qpos().to_vec();
        let init_qvel = data.qvel().to_vec();
        let warnings_seen = data.warning().iter().map(|w| w.number).collect();
        Ok(Sim { model, data, frame_skip, init_qpos, init_qvel, warnings_seen, xml })
    }

    pub fn nq(&self) -> usize {
        self.init_qpos.len()
    }
    pub fn nv(&self) -> usize {
        self.init_qvel.len()
    }
    pub fn nu(&self) -> usize {
        self.data.ctrl().len()
    }
    pub fn dt(&self) -> f64 {
        self.model.opt().timestep * self.frame_skip as f64
    }

    /// The action bounds, `actuator_ctrlrange` cast to float32 as Gymnasium's Box does (so
    /// Humanoid's 0.4 becomes 0.4000000059604645).
    pub fn action_bounds(&self) -> (Vec<f64>, Vec<f64>) {
        let range = self.model.actuator_ctrlrange();
        let low = range.iter().map(|r| r[0] as f32 as f64).collect();
        let high = range.iter().map(|r| r[1] as f32 as f64).collect();
        (low, high)
    }

    /// `mj_resetData` followed by Gymnasium's `set_state(qpos, qvel)` (write, then `mj_forward`).
    /// The models have no actuator activations (na = 0), so there is no `act` to clear.
    pub fn reset_to(&mut self, qpos: &[f64], qvel: &[f64]) -> Result<()> {
        if qpos.len() != self.nq() || qvel.len() != self.nv() {
            bail!(
                "{}: a state needs {} qpos and {} qvel values, got {} and {}",
                self.xml,
                self.nq(),
                self.nv(),
                qpos.len(),
                qvel.len()
            );
        }
        self.data.reset();
        self.data.qpos_mut().copy_from_slice(qpos);
        self.data.qvel_mut().copy_from_slice(qvel);
        self.data.forward();
        self.warnings_seen = self.data.warning().iter().map(|w| w.number).collect();
        Ok(())
    }

    /// Gymnasium's `do_simulation`: ctrl = action (MuJoCo clamps to ctrlrange inside the physics),
    /// `frame_skip` physics steps, then `mj_rnePostConstraint` for `cfrc_ext`.
    pub fn do_simulation(&mut self, action: &[f64]) {
        self.data.ctrl_mut().copy_from_slice(action);
        for _ in 0..self.frame_skip {
            self.data.step();
        }
        self.data.rne_post_constraint();
    }

    /// Add `mujoco_warning_<name>` = number of new warnings of that kind since the last call
    /// (or reset) to `info`. MuJoCo recovers from a bad qacc by resetting the data, which would
    /// otherwise go unnoticed by the caller.
    pub fn report_warnings(&mut self, info: &mut BTreeMap<String, f64>) {
        for (i, w) in self.data.warning().iter().enumerate() {
            let new = w.number - self.warnings_seen[i];
            if new != 0 {
                let name = WARNING_NAMES.get(i).copied().unwrap_or("other");
                info.insert(format!("mujoco_warning_{name}"), new as f64);
                self.warnings_seen[i] = w.number;
            }
        }
    }
}
