//! Loading a plugin: `dlopen` the file, find `GetPjrtApi`, check the API's major version, and
//! run `PJRT_Plugin_Initialize` once per plugin per process. Creating a client from the loaded
//! API is `client.rs`.

use std::ffi::{CStr, CString};
use std::path::Path;
use std::sync::Mutex;

use anyhow::{bail, Context, Result};

use super::call::call;
use super::ffi::{self, Args};

/// Major version of the header we were written against (`PJRT_API_MAJOR`); a different major is
/// a breaking change per the header's versioning comment.
const HEADER_MAJOR: i32 = 0;

/// Plugins already opened and initialised, as (dlopen handle, `PJRT_Api*`). The header asks for
/// `PJRT_Plugin_Initialize` once per plugin, and `dlopen` of the same file returns the same
/// handle, so the handle is the key. Plugins are never `dlclose`d: XLA starts threads and
/// registers static state that would dangle after unloading, and the process keeps at most a
/// couple of plugins, so keeping them mapped is both the safe and the cheap choice. This is what
/// keeps the plugin alive while any handle lives.
static PLUGINS: Mutex<Vec<(usize, usize)>> = Mutex::new(Vec::new());

fn hint() -> &'static str {
    "run `scripts/setup` to fetch the plugins, or set MODERATE_PJRT_PLUGIN to a PJRT plugin .so"
}

fn dlerror_string() -> String {
    // SAFETY: dlerror returns null or a NUL-terminated thread-local string.
    unsafe {
        let e = libc::dlerror();
        if e.is_null() {
            "unknown dlopen error".into()
        } else {
            CStr::from_ptr(e).to_string_lossy().into_owned()
        }
    }
}

pub(super) fn open_plugin(path: &Path) -> Result<&'static ffi::PJRT_Api> {
    if !path.is_file() {
        bail!("PJRT plugin not found at {}: {}", path.display(), hint());
    }
    let cpath = CString::new(path.as_os_str().as_encoded_bytes())
        .with_context(|| format!("plugin path {} contains a NUL byte", path.display()))?;
    let mut plugins = PLUGINS.lock().unwrap_or_else(|p| p.into_inner());
    // SAFETY: plain dlopen of a path; RTLD_LOCAL keeps the plugin's (large, XLA-internal)
    // symbols out of the global namespace so two different plugins can coexist.
    let handle = unsafe { libc::dlopen(cpath.as_ptr(), libc::RTLD_NOW | libc::RTLD_LOCAL) };
    if handle.is_null() {
        bail!("{} is not a loadable PJRT plugin (dlopen: {}): {}", path.display(), dlerror_string(), hint());
    }
    if let Some(&(_, api)) = plugins.iter().find(|(h, _)| *h == handle as usize) {
        // SAFETY: stored below from GetPjrtApi of this still-mapped handle.
        return Ok(unsafe { &*(api as *const ffi::PJRT_Api) });
    }
    // SAFETY: looking up a symbol in a handle we just opened.
    let sym = unsafe { libc::dlsym(handle, c"GetPjrtApi".as_ptr()) };
    if sym.is_null() {
        // SAFETY: not a plugin, and nothing of it is referenced: unloading is fine here.
        unsafe { libc::dlclose(handle) };
        bail!("{} is not a PJRT plugin (no GetPjrtApi symbol): {}", path.display(), hint());
    }
    // SAFETY: the header declares `const PJRT_Api* GetPjrtApi(void)`.
    let get: unsafe extern "C" fn() -> *const ffi::PJRT_Api = unsafe { std::mem::transmute(sym) };
    let api_ptr = unsafe { get() };
    if api_ptr.is_null() {
        bail!("GetPjrtApi of {} returned null", path.display());
    }
    // SAFETY: the plugin owns the table for the life of the mapping, which is the process.
    let api: &'static ffi::PJRT_Api = unsafe { &*api_ptr };
    let v = &api.pjrt_api_version;
    if v.major_version != HEADER_MAJOR {
        bail!(
            "{} speaks PJRT API {}.{}, but this layer was written for major version {HEADER_MAJOR}",
            path.display(),
            v.major_version,
            v.minor_version
        );
    }
    let mut init = ffi::PJRT_Plugin_Initialize_Args::new();
    call!(api, Plugin_Initialize, &mut init)?;
    plugins.push((handle as usize, api_ptr as usize));
    Ok(api)
}
