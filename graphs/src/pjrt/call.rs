//! Calling the plugin's vtable: the `call!` macro (slot lookup bounded by the plugin's table size,
//! then the call), the conversion of every returned `PJRT_Error*` into an `anyhow` error that is
//! destroyed exactly once (header, `PJRT_Error_Destroy`), awaiting events, and slices over
//! plugin-owned arrays. Every other pjrt module talks to the plugin through these.

use std::ffi::c_void;

use anyhow::{anyhow, bail, Result};

use super::ffi::{self, Args};

/// Absl status code names, indexed by `PJRT_Error_Code` (header: the enum follows absl).
const CODE_NAMES: [&str; 17] = [
    "OK",
    "CANCELLED",
    "UNKNOWN",
    "INVALID_ARGUMENT",
    "DEADLINE_EXCEEDED",
    "NOT_FOUND",
    "ALREADY_EXISTS",
    "PERMISSION_DENIED",
    "RESOURCE_EXHAUSTED",
    "FAILED_PRECONDITION",
    "ABORTED",
    "OUT_OF_RANGE",
    "UNIMPLEMENTED",
    "INTERNAL",
    "UNAVAILABLE",
    "DATA_LOSS",
    "UNAUTHENTICATED",
];

/// Turns a returned `PJRT_Error*` into an `anyhow` error carrying the plugin's message, the code
/// (number and absl name) and the API function name, destroying the error exactly once.
pub(super) fn take_error(api: &ffi::PJRT_Api, err: *mut ffi::PJRT_Error, func: &str) -> Result<()> {
    if err.is_null() {
        return Ok(());
    }
    // The three error entry points are the first slots of every vtable version.
    let mut m = ffi::PJRT_Error_Message_Args::new();
    m.error = err;
    let mut c = ffi::PJRT_Error_GetCode_Args::new();
    c.error = err;
    let mut msg = String::from("<no message>");
    // SAFETY: `err` is a live error returned by the plugin; the message points into it and is
    // copied out before the error is destroyed below.
    unsafe {
        if let Some(f) = api.Error_Message {
            f(&mut m as *mut _ as *mut c_void);
            if !m.message.is_null() {
                let bytes = plugin_slice(m.message as *const u8, m.message_size);
                msg = String::from_utf8_lossy(bytes).into_owned();
            }
        }
        let mut code = -1;
        if let Some(f) = api.Error_GetCode {
            let e2 = f(&mut c as *mut _ as *mut c_void);
            if e2.is_null() {
                code = c.code;
            }
            // A failing GetCode would hand us a second error; there is nothing sane to report
            // about it, and destroying it could recurse, so it is left alone (never observed).
        }
        let mut d = ffi::PJRT_Error_Destroy_Args::new();
        d.error = err;
        if let Some(f) = api.Error_Destroy {
            f(&mut d as *mut _ as *mut c_void);
        }
        let name = usize::try_from(code).ok().and_then(|i| CODE_NAMES.get(i)).unwrap_or(&"?");
        Err(anyhow!("{func} failed: {name} (code {code}): {msg}"))
    }
}

/// Looks up a vtable slot, refusing slots beyond the plugin's `PJRT_Api.struct_size`: an older
/// plugin's table is a prefix of ours (append-only, doc §6), so reading past its end is UB.
pub(super) fn slot(api: &ffi::PJRT_Api, offset: usize, f: Option<ffi::ApiFn>, func: &str) -> Result<ffi::ApiFn> {
    if offset + std::mem::size_of::<usize>() > api.struct_size {
        bail!("{func} is not provided by this plugin (PJRT_Api.struct_size {} <= offset {offset})", api.struct_size);
    }
    f.ok_or_else(|| anyhow!("{func} is a null pointer in this plugin's PJRT_Api"))
}

/// `call!(api, Client_Create, &mut args)` calls `PJRT_Client_Create` and converts its error.
macro_rules! call {
    ($api:expr, $f:ident, $args:expr) => {{
        let api: &$crate::pjrt::ffi::PJRT_Api = $api;
        let name = concat!("PJRT_", stringify!($f));
        match $crate::pjrt::call::slot(api, std::mem::offset_of!($crate::pjrt::ffi::PJRT_Api, $f), api.$f, name) {
            // SAFETY: the slot is inside the plugin's table, and `$args` is the `*_Args` struct
            // the header declares for this function, with `struct_size` set by `Args::new`.
            Ok(f) => $crate::pjrt::call::take_error(api, unsafe { f($args as *mut _ as *mut std::ffi::c_void) }, name),
            Err(e) => Err(e),
        }
    }};
}
pub(super) use call;

/// Awaits an event and destroys it (both always, so it is destroyed exactly once).
pub(super) fn await_event(api: &ffi::PJRT_Api, ev: *mut ffi::PJRT_Event) -> Result<()> {
    if ev.is_null() {
        return Ok(());
    }
    let mut a = ffi::PJRT_Event_Await_Args::new();
    a.event = ev;
    let awaited = call!(api, Event_Await, &mut a);
    let mut d = ffi::PJRT_Event_Destroy_Args::new();
    d.event = ev;
    let destroyed = call!(api, Event_Destroy, &mut d);
    awaited.and(destroyed)
}

/// A slice over plugin-owned memory. Plugins return a null pointer for empty arrays (e.g. the
/// dims of an all-scalar output list), which `from_raw_parts` must never see.
///
/// # Safety
/// When `len > 0`, `ptr` must point to `len` initialised values that outlive the slice.
pub(super) unsafe fn plugin_slice<'a, T>(ptr: *const T, len: usize) -> &'a [T] {
    if len == 0 || ptr.is_null() {
        &[]
    } else {
        std::slice::from_raw_parts(ptr, len)
    }
}
