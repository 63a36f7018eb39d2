//! Offscreen RGB frames of a MuJoCo env with MuJoCo's own renderer, as Gymnasium's
//! `render_mode="rgb_array"` draws them: an OpenGL context from EGL (headless), then
//! `mjv_updateScene` + `mjr_render` into MuJoCo's offscreen framebuffer and `mjr_readPixels`.
//!
//! * [`Renderer::new`]`(env, width, height)` makes the GL context and MuJoCo's scene and
//!   context for the env's model; [`Renderer::render`]`(env)` draws the env's current state
//!   and returns `height` rows of `width` RGB pixels, top row first.
//! * The camera is Gymnasium's default for the task ([`camera_config`], the
//!   `DEFAULT_CAMERA_CONFIG` of `<task>_v4.py`/`_v5.py`, identical in both versions), over
//!   MuJoCo's free camera defaults (`mjv_defaultCamera`) with `lookat` first set to the median
//!   geom position and `distance` to the model extent, as Gymnasium's `OffScreenViewer` does.
//!   One departure: where the config names a `trackbodyid`, the camera *tracks* that body
//!   (`mjCAMERA_TRACKING`). Gymnasium 1.4 sets the field but renders with a free camera, on
//!   which it has no effect, so its hopper walks out of the picture; tracking is what the
//!   config asks for.
//! * Headless GL comes from EGL's `libEGL.so.1`, loaded with `dlopen` at run time (nothing
//!   links against GL, so a machine without it only loses videos): the Mesa surfaceless platform
//!   (`EGL_PLATFORM_SURFACELESS_MESA`, no window system and no GPU needed: Mesa falls back to
//!   its software rasteriser llvmpipe), else the default display (e.g. NVIDIA's EGL). No
//!   environment variable is needed or set. Debian packages: libegl1, libegl-mesa0,
//!   libgl1-mesa-dri (`scripts/setup` installs them when it can).
//!
//! Not here: episodes and video files (`src/video.rs` of the root crate). Pendulum-v1 has no
//! MuJoCo model, so [`Renderer::new`] refuses it by name.
//!
//! A `Renderer` is not `Send`: its GL context is current on the thread that made it.
use crate::mujoco::Sim;
use crate::Env;
use anyhow::{bail, Result};
use mujoco_rs::mujoco_c as mj;
use std::ffi::{c_char, c_int, c_void, CStr};
use std::marker::PhantomData;
use std::mem::MaybeUninit;
use std::sync::OnceLock;

/// Gymnasium's `DEFAULT_SIZE` of rendered frames (480 x 480).
pub const DEFAULT_SIZE: (usize, usize) = (480, 480);

/// One task's `DEFAULT_CAMERA_CONFIG` (Gymnasium 1.4.0); `None` leaves Gymnasium's/MuJoCo's
/// default for that attribute.
#[derive(Clone, Debug, PartialEq)]
pub struct CameraConfig {
    pub trackbodyid: Option<i32>,
    pub distance: Option<f64>,
    pub lookat: Option<[f64; 3]>,
    pub elevation: Option<f64>,
}

/// The default camera of a task family (`Hopper`, `Walker2d`, ...), from its env id.
pub fn camera_config(id: &str) -> Option<CameraConfig> {
    let family = id.split_once("-v").map_or(id, |(f, _)| f);
    let free = |distance| CameraConfig { trackbodyid: None, distance: Some(distance), lookat: None, elevation: None };
    let track = |body, distance, z| CameraConfig {
        trackbodyid: Some(body),
        distance: Some(distance),
        lookat: Some([0.0, 0.0, z]),
        elevation: Some(-20.0),
    };
    Some(match family {
        "Hopper" => track(2, 3.0, 1.15),
        "Walker2d" => track(2, 4.0, 1.15),
        "Humanoid" => track(1, 4.0, 2.0),
        "HalfCheetah" | "Ant" => free(4.0),
        _ => return None,
    })
}

// ---- EGL, loaded at run time -------------------------------------------------------------

type EglDisplay = *mut c_void;
type EglConfig = *mut c_void;
type EglContext = *mut c_void;
type EglBoolean = u32;

const EGL_NONE: i32 = 0x3038;
const EGL_RED_SIZE: i32 = 0x3024;
const EGL_GREEN_SIZE: i32 = 0x3023;
const EGL_BLUE_SIZE: i32 = 0x3022;
const EGL_ALPHA_SIZE: i32 = 0x3021;
const EGL_DEPTH_SIZE: i32 = 0x3025;
const EGL_STENCIL_SIZE: i32 = 0x3026;
const EGL_COLOR_BUFFER_TYPE: i32 = 0x303F;
const EGL_RGB_BUFFER: i32 = 0x308E;
const EGL_RENDERABLE_TYPE: i32 = 0x3040;
const EGL_OPENGL_BIT: i32 = 0x0008;
const EGL_SURFACE_TYPE: i32 = 0x3033;
const EGL_PBUFFER_BIT: i32 = 0x0001;
const EGL_EXTENSIONS: i32 = 0x3055;
const EGL_VENDOR: i32 = 0x3053;
const EGL_OPENGL_API: u32 = 0x30A2;
const EGL_PLATFORM_SURFACELESS_MESA: u32 = 0x31DD;

/// The EGL entry points used here, resolved once per process.
struct Egl {
    get_display: unsafe extern "C" fn(*mut c_void) -> EglDisplay,
    get_platform_display_ext: Option<unsafe extern "C" fn(u32, *mut c_void, *const i32) -> EglDisplay>,
    initialize: unsafe extern "C" fn(EglDisplay, *mut i32, *mut i32) -> EglBoolean,
    bind_api: unsafe extern "C" fn(u32) -> EglBoolean,
    choose_config: unsafe extern "C" fn(EglDisplay, *const i32, *mut EglConfig, i32, *mut i32) -> EglBoolean,
    create_context: unsafe extern "C" fn(EglDisplay, EglConfig, EglContext, *const i32) -> EglContext,
    make_current: unsafe extern "C" fn(EglDisplay, *mut c_void, *mut c_void, EglContext) -> EglBoolean,
    destroy_context: unsafe extern "C" fn(EglDisplay, EglContext) -> EglBoolean,
    query_string: unsafe extern "C" fn(EglDisplay, i32) -> *const c_char,
    get_error: unsafe extern "C" fn() -> i32,
}

/// What to install when there is no usable EGL.
const GL_PACKAGES: &str = "install Debian's libegl1, libegl-mesa0 and libgl1-mesa-dri \
    (apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri; scripts/setup does so when run as root)";

fn egl() -> Result<&'static Egl> {
    static EGL: OnceLock<std::result::Result<Egl, String>> = OnceLock::new();
    EGL.get_or_init(load_egl).as_ref().map_err(|e| anyhow::anyhow!("{e}"))
}

fn load_egl() -> std::result::Result<Egl, String> {
    let name = c"libEGL.so.1";
    // RTLD_GLOBAL: MuJoCo's GL loader looks up `eglGetProcAddress` among the symbols already
    // loaded in the process, to fetch the GL functions of the current EGL context.
    // SAFETY: dlopen of a system library by name; its initialisers are the library's own.
    let lib = unsafe { libc::dlopen(name.as_ptr(), libc::RTLD_NOW | libc::RTLD_GLOBAL) };
    if lib.is_null() {
        // SAFETY: dlerror returns a thread-local C string or null.
        let why = unsafe { libc::dlerror() };
        let why =
            if why.is_null() { String::new() } else { unsafe { CStr::from_ptr(why) }.to_string_lossy().into_owned() };
        return Err(format!("no OpenGL for rendering: cannot load libEGL.so.1 ({why}); {GL_PACKAGES}"));
    }
    let sym = |s: &CStr| -> std::result::Result<*mut c_void, String> {
        // SAFETY: lib is a live handle; s is NUL-terminated.
        let p = unsafe { libc::dlsym(lib, s.as_ptr()) };
        if p.is_null() {
            Err(format!("libEGL.so.1 lacks {}; {GL_PACKAGES}", s.to_string_lossy()))
        } else {
            Ok(p)
        }
    };
    // SAFETY (every transmute): each symbol is the EGL 1.4 function of that name, whose C
    // signature is the function pointer type of the field it goes into.
    // The target of each transmute is the type of the field it initialises.
    #[allow(clippy::missing_transmute_annotations)]
    unsafe {
        let get_proc: unsafe extern "C" fn(*const c_char) -> *mut c_void =
            std::mem::transmute(sym(c"eglGetProcAddress")?);
        let ext = get_proc(c"eglGetPlatformDisplayEXT".as_ptr());
        Ok(Egl {
            get_display: std::mem::transmute(sym(c"eglGetDisplay")?),
            get_platform_display_ext: if ext.is_null() { None } else { Some(std::mem::transmute(ext)) },
            initialize: std::mem::transmute(sym(c"eglInitialize")?),
            bind_api: std::mem::transmute(sym(c"eglBindAPI")?),
            choose_config: std::mem::transmute(sym(c"eglChooseConfig")?),
            create_context: std::mem::transmute(sym(c"eglCreateContext")?),
            make_current: std::mem::transmute(sym(c"eglMakeCurrent")?),
            destroy_context: std::mem::transmute(sym(c"eglDestroyContext")?),
            query_string: std::mem::transmute(sym(c"eglQueryString")?),
            get_error: std::mem::transmute(sym(c"eglGetError")?),
        })
    }
}

/// A current OpenGL (compatibility profile) context without a surface.
struct GlContext {
    egl: &'static Egl,
    display: EglDisplay,
    context: EglContext,
}

impl GlContext {
    fn new() -> Result<GlContext> {
        let egl = egl()?;
        // SAFETY: EGL calls with valid arguments per the EGL 1.4 spec; every pointer passed is
        // either null where allowed or points to a live, EGL_NONE-terminated array or an out
        // variable.
        unsafe {
            let err =
                |what: &str| anyhow::anyhow!("EGL: {what} failed (error 0x{:x}); {GL_PACKAGES}", (egl.get_error)());
            let client_ext = (egl.query_string)(std::ptr::null_mut(), EGL_EXTENSIONS);
            let surfaceless = !client_ext.is_null()
                && CStr::from_ptr(client_ext)
                    .to_string_lossy()
                    .split(' ')
                    .any(|e| e == "EGL_MESA_platform_surfaceless");
            let mut displays = vec![];
            if let (true, Some(get)) = (surfaceless, egl.get_platform_display_ext) {
                displays.push(get(EGL_PLATFORM_SURFACELESS_MESA, std::ptr::null_mut(), std::ptr::null()));
            }
            displays.push((egl.get_display)(std::ptr::null_mut()));
            let (mut major, mut minor) = (0, 0);
            let Some(display) =
                displays.into_iter().find(|&d| !d.is_null() && (egl.initialize)(d, &mut major, &mut minor) != 0)
            else {
                return Err(err("eglInitialize (surfaceless Mesa and default display)"));
            };
            if (egl.bind_api)(EGL_OPENGL_API) == 0 {
                return Err(err("eglBindAPI(EGL_OPENGL_API)"));
            }
            // EGL_SURFACE_TYPE defaults to EGL_WINDOW_BIT, which no surfaceless config has.
            let attribs = [
                EGL_SURFACE_TYPE,
                EGL_PBUFFER_BIT,
                EGL_RED_SIZE,
                8,
                EGL_GREEN_SIZE,
                8,
                EGL_BLUE_SIZE,
                8,
                EGL_ALPHA_SIZE,
                8,
                EGL_DEPTH_SIZE,
                24,
                EGL_STENCIL_SIZE,
                8,
                EGL_COLOR_BUFFER_TYPE,
                EGL_RGB_BUFFER,
                EGL_RENDERABLE_TYPE,
                EGL_OPENGL_BIT,
                EGL_NONE,
            ];
            let mut config: EglConfig = std::ptr::null_mut();
            let mut n = 0;
            if (egl.choose_config)(display, attribs.as_ptr(), &mut config, 1, &mut n) == 0 || n < 1 {
                return Err(err("eglChooseConfig (pbuffer, RGBA8, depth 24, stencil 8, OpenGL)"));
            }
            let context = (egl.create_context)(display, config, std::ptr::null_mut(), [EGL_NONE].as_ptr());
            if context.is_null() {
                return Err(err("eglCreateContext"));
            }
            let gl = GlContext { egl, display, context };
            gl.make_current()?;
            Ok(gl)
        }
    }

    fn make_current(&self) -> Result<()> {
        // SAFETY: display and context are live; EGL_NO_SURFACE (null) for both surfaces is
        // allowed with EGL_KHR_surfaceless_context, which Mesa and NVIDIA provide.
        let ok =
            unsafe { (self.egl.make_current)(self.display, std::ptr::null_mut(), std::ptr::null_mut(), self.context) };
        if ok == 0 {
            let code = unsafe { (self.egl.get_error)() };
            bail!("EGL: eglMakeCurrent without a surface failed (error 0x{code:x}); {GL_PACKAGES}");
        }
        Ok(())
    }

    /// The EGL vendor string, e.g. "Mesa Project".
    fn vendor(&self) -> String {
        // SAFETY: display is initialised; the returned string is static in EGL.
        let s = unsafe { (self.egl.query_string)(self.display, EGL_VENDOR) };
        if s.is_null() {
            return String::new();
        }
        unsafe { CStr::from_ptr(s) }.to_string_lossy().into_owned()
    }
}

impl Drop for GlContext {
    fn drop(&mut self) {
        // The display stays initialised: EGL displays are per process, another Renderer may
        // use it.
        // SAFETY: live handles; releasing the current context, then destroying it.
        unsafe {
            (self.egl.make_current)(self.display, std::ptr::null_mut(), std::ptr::null_mut(), std::ptr::null_mut());
            (self.egl.destroy_context)(self.display, self.context);
            let _ = (self.egl.get_error)();
        }
    }
}

// ---- the renderer ------------------------------------------------------------------------

/// MuJoCo's renderer for one env's model: a private copy of the model (its offscreen buffer
/// grown to the frame size, as Gymnasium does) and of the data it draws, a scene and a GL
/// context. See the module doc.
pub struct Renderer {
    width: usize,
    height: usize,
    env_id: String,
    model: *mut mj::mjModel,
    data: *mut mj::mjData,
    scene: Box<mj::mjvScene>,
    context: Box<mj::mjrContext>,
    option: Box<mj::mjvOption>,
    perturb: Box<mj::mjvPerturb>,
    camera: Box<mj::mjvCamera>,
    gl: GlContext,
    /// Not Send: the GL context is current on this thread.
    _not_send: PhantomData<*mut ()>,
}

/// Gymnasium's `max_geom` for the scene.
const MAX_GEOM: c_int = 1000;

fn sim_of(env: &dyn Env) -> Result<&Sim> {
    match env.mujoco_sim() {
        Some(sim) => Ok(sim),
        None => bail!("{} has no MuJoCo renderer (it is not a MuJoCo env)", env.id()),
    }
}

/// SAFETY: `T` must be a MuJoCo struct that its `mj*_default*` function fully initialises.
unsafe fn defaulted<T>(init: unsafe extern "C" fn(*mut T)) -> Box<T> {
    let mut b: Box<MaybeUninit<T>> = Box::new_uninit();
    init(b.as_mut_ptr());
    b.assume_init()
}

impl Renderer {
    /// A renderer for `env`'s model drawing `width` x `height` frames with the task's camera.
    /// Errors: not a MuJoCo env (Pendulum-v1), a size of 0 or beyond 8192, no EGL.
    pub fn new(env: &dyn Env, width: usize, height: usize) -> Result<Renderer> {
        let sim = sim_of(env)?;
        let Some(cam_cfg) = camera_config(env.id()) else {
            bail!("{} has no default camera configured for rendering", env.id());
        };
        if !(1..=8192).contains(&width) || !(1..=8192).contains(&height) {
            bail!("frame size {width}x{height}: each side must be 1 to 8192 pixels");
        }
        let gl = GlContext::new()?;
        // SAFETY: MuJoCo calls per its API reference: the model copy and data are allocated by
        // MuJoCo and freed in Drop; the scene/context/option/perturb/camera are initialised by
        // their default functions before use; the GL context is current (GlContext::new).
        unsafe {
            let model = mj::mj_copyModel(std::ptr::null_mut(), sim.model.ffi());
            if model.is_null() {
                bail!("MuJoCo could not copy the model of {}", env.id());
            }
            let vis = &mut (*model).vis.global;
            vis.offwidth = vis.offwidth.max(width as c_int);
            vis.offheight = vis.offheight.max(height as c_int);
            let data = mj::mj_makeData(model);
            if data.is_null() {
                mj::mj_deleteModel(model);
                bail!("MuJoCo could not allocate data for rendering {}", env.id());
            }
            mj::mj_copyData(data, model, sim.data.ffi());
            // Positions for the camera's start below, also for an env not reset yet (fresh data
            // has none); Gymnasium takes them at its first render, after a reset.
            mj::mj_forward(model, data);
            let mut scene = defaulted(mj::mjv_defaultScene);
            mj::mjv_makeScene(model, &mut *scene, MAX_GEOM);
            let mut context = defaulted(mj::mjr_defaultContext);
            mj::mjr_makeContext(model, &mut *context, mj::mjtFontScale::mjFONTSCALE_150 as c_int);
            mj::mjr_setBuffer(mj::mjtFramebuffer::mjFB_OFFSCREEN as c_int, &mut *context);
            let mut camera = defaulted(mj::mjv_defaultCamera);
            // Gymnasium's OffScreenViewer._init_camera, then its _set_cam_config.
            let ngeom = (*model).ngeom as usize;
            let xpos = std::slice::from_raw_parts((*data).geom_xpos, 3 * ngeom);
            for (i, l) in camera.lookat.iter_mut().enumerate() {
                *l = median((0..ngeom).map(|g| xpos[3 * g + i]).collect());
            }
            camera.distance = (*model).stat.extent;
            if let Some(d) = cam_cfg.distance {
                camera.distance = d;
            }
            if let Some(l) = cam_cfg.lookat {
                camera.lookat = l;
            }
            if let Some(e) = cam_cfg.elevation {
                camera.elevation = e;
            }
            if let Some(b) = cam_cfg.trackbodyid {
                camera.type_ = mj::mjtCamera::mjCAMERA_TRACKING as c_int;
                camera.trackbodyid = b;
            }
            let renderer = Renderer {
                width,
                height,
                env_id: env.id().to_string(),
                model,
                data,
                scene,
                context,
                option: defaulted(mj::mjv_defaultOption),
                perturb: defaulted(mj::mjv_defaultPerturb),
                camera,
                gl,
                _not_send: PhantomData,
            };
            if renderer.context.currentBuffer != mj::mjtFramebuffer::mjFB_OFFSCREEN as c_int {
                bail!("MuJoCo could not make its offscreen framebuffer (GL vendor {:?})", renderer.gl.vendor());
            }
            Ok(renderer)
        }
    }

    /// Frame size (width, height) in pixels.
    pub fn size(&self) -> (usize, usize) {
        (self.width, self.height)
    }

    /// Draw `env`'s current state: `height * width * 3` bytes, RGB, rows top to bottom.
    pub fn render(&mut self, env: &dyn Env) -> Result<Vec<u8>> {
        let sim = sim_of(env)?;
        if env.id() != self.env_id {
            bail!("this renderer was made for {}, not {}", self.env_id, env.id());
        }
        self.gl.make_current()?;
        let mut rgb = vec![0u8; self.width * self.height * 3];
        // SAFETY: the model copy has the sizes of sim's model (same env id, and the renderer's
        // copy was taken from it), so mj_copyData fits; the scene, context and GL context are
        // live and current; rgb holds width * height * 3 bytes, what mjr_readPixels writes for
        // this viewport; depth may be null.
        unsafe {
            mj::mj_copyData(self.data, self.model, sim.data.ffi());
            mj::mjv_updateScene(
                self.model,
                self.data,
                &*self.option,
                &*self.perturb,
                &mut *self.camera,
                mj::mjtCatBit::mjCAT_ALL as c_int,
                &mut *self.scene,
            );
            let viewport = mj::mjrRect { left: 0, bottom: 0, width: self.width as c_int, height: self.height as c_int };
            mj::mjr_render(viewport, &mut *self.scene, &*self.context);
            mj::mjr_readPixels(rgb.as_mut_ptr(), std::ptr::null_mut(), viewport, &*self.context);
        }
        // OpenGL's rows start at the bottom.
        let row = self.width * 3;
        let mut flipped = Vec::with_capacity(rgb.len());
        for r in rgb.chunks_exact(row).rev() {
            flipped.extend_from_slice(r);
        }
        Ok(flipped)
    }
}

impl Drop for Renderer {
    fn drop(&mut self) {
        // SAFETY: each object was made in `new` and is freed once; the context is freed with
        // its GL context current.
        unsafe {
            if self.gl.make_current().is_ok() {
                mj::mjr_freeContext(&mut *self.context);
            }
            mj::mjv_freeScene(&mut *self.scene);
            mj::mj_deleteData(self.data);
            mj::mj_deleteModel(self.model);
        }
    }
}

/// numpy's median: the middle value, or the mean of the two middle values.
fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn median_like_numpy() {
        assert_eq!(median(vec![3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(vec![4.0, 1.0, 2.0, 3.0]), 2.5);
    }

    #[test]
    fn every_mujoco_task_has_a_camera() {
        for id in crate::ids() {
            assert_eq!(camera_config(id).is_some(), *id != "Pendulum-v1", "{id}");
        }
        assert_eq!(camera_config("Hopper-v5").unwrap().trackbodyid, Some(2));
    }
}
