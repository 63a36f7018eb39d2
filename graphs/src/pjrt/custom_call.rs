//! Typed XLA FFI handlers registered into the plugin through PJRT's FFI extension
//! (`PJRT_Extension_Type_FFI` in the extension chain of `PJRT_Api`; the layout of its
//! `PJRT_FFI_Register_Handler_Args` is that of XLA's `pjrt_c_api_ffi_extension.h`, version 3,
//! which the plugin of jaxlib 0.11.2 carries). Registration is process-wide in XLA's handler
//! registry, so each target is registered once per plugin.

use std::ffi::c_void;
use std::sync::Mutex;

use anyhow::{bail, Result};

use super::call::take_error;
use super::ffi;

/// `PJRT_Extension_Type_FFI` (its place in the header's enum).
const EXTENSION_TYPE_FFI: i32 = 5;

#[repr(C)]
struct ExtensionBase {
    struct_size: usize,
    kind: i32,
    next: *const ExtensionBase,
}

#[repr(C)]
struct FfiExtension {
    base: ExtensionBase,
    type_register: *const c_void,
    user_data_add: *const c_void,
    register_handler: Option<unsafe extern "C" fn(*mut RegisterHandlerArgs) -> *mut ffi::PJRT_Error>,
}

#[repr(C)]
struct RegisterHandlerArgs {
    struct_size: usize,
    target_name: *const u8,
    target_name_size: usize,
    handler: *const c_void,
    platform_name: *const u8,
    platform_name_size: usize,
    traits: u32,
}

/// The size the header's `PJRT_DEFINE_STRUCT_TRAITS` gives: up to the end of `traits`.
const REGISTER_HANDLER_ARGS_SIZE: usize = std::mem::offset_of!(RegisterHandlerArgs, traits) + 4;

/// (plugin API table, target) pairs already registered.
static REGISTERED: Mutex<Vec<(usize, &'static str)>> = Mutex::new(Vec::new());

/// Registers `handler` (an `XLA_FFI_Handler*`) as the CPU FFI target `name` of the plugin `api`.
pub(super) fn register(api: &ffi::PJRT_Api, name: &'static str, handler: *const c_void) -> Result<()> {
    let mut done = REGISTERED.lock().unwrap_or_else(|p| p.into_inner());
    let key = (api as *const _ as usize, name);
    if done.contains(&key) {
        return Ok(());
    }
    let mut ext = api.extension_start as *const ExtensionBase;
    // SAFETY: the extension chain is a linked list of plugin-owned structs, each starting with
    // the base header.
    let ffi_ext = unsafe {
        while !ext.is_null() && (*ext).kind != EXTENSION_TYPE_FFI {
            ext = (*ext).next;
        }
        if ext.is_null() {
            bail!("this PJRT plugin has no FFI extension, so it cannot run custom calls");
        }
        &*(ext as *const FfiExtension)
    };
    if ffi_ext.base.struct_size < std::mem::size_of::<FfiExtension>() {
        bail!("this PJRT plugin's FFI extension is too old ({} bytes) to register handlers", ffi_ext.base.struct_size);
    }
    let Some(register) = ffi_ext.register_handler else {
        bail!("this PJRT plugin's FFI extension has no register_handler")
    };
    // XLA's handler registry names the CPU platform "Host".
    let platform = "Host";
    let mut args = RegisterHandlerArgs {
        struct_size: REGISTER_HANDLER_ARGS_SIZE,
        target_name: name.as_ptr(),
        target_name_size: name.len(),
        handler,
        platform_name: platform.as_ptr(),
        platform_name_size: platform.len(),
        traits: 0,
    };
    // SAFETY: the extension's function with the args struct its header declares.
    let err = unsafe { register(&mut args) };
    take_error(api, err, "PJRT_FFI_Register_Handler")?;
    done.push(key);
    Ok(())
}
