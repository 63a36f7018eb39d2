//! Raw PJRT C API declarations, written by hand against the 0.81 `pjrt_c_api.h`
//! (`.deps/xla-cpu-pjrt/xla_plugins/xla_cpu_pjrt/include/pjrt_c_api.h`). Only the argument
//! structs this layer calls are declared; the vtable is declared whole so that its size and every
//! function's offset match the header (the vtable is append-only, so a newer plugin's table is a
//! superset). No logic lives here: the safe wrappers are its sibling modules (see `mod.rs`).
//!
//! Every `*_Args` struct is passed with `struct_size = size_of::<Self>()`, i.e. the 0.81
//! `*_STRUCT_SIZE`. Plugins accept any size at least as large as what they need, and the 0.115
//! plugin accepts all of these (pjrt-stablehlo.md §6). The size tests at the bottom pin them.
#![allow(non_snake_case, non_camel_case_types, missing_docs, dead_code)]

use std::ffi::{c_char, c_int, c_void};

/// Opaque plugin-owned objects.
#[repr(C)]
pub struct PJRT_Error {
    _p: [u8; 0],
}
#[repr(C)]
pub struct PJRT_Client {
    _p: [u8; 0],
}
#[repr(C)]
pub struct PJRT_Device {
    _p: [u8; 0],
}
#[repr(C)]
pub struct PJRT_Buffer {
    _p: [u8; 0],
}
#[repr(C)]
pub struct PJRT_Event {
    _p: [u8; 0],
}
#[repr(C)]
pub struct PJRT_LoadedExecutable {
    _p: [u8; 0],
}
#[repr(C)]
pub struct PJRT_Executable {
    _p: [u8; 0],
}

/// Every PJRT entry point except the two error accessors has the shape
/// `PJRT_Error* f(Args*)`; the args type is erased here and restored at the call site.
pub type ApiFn = unsafe extern "C" fn(*mut c_void) -> *mut PJRT_Error;
/// `PJRT_Error_Destroy` and `PJRT_Error_Message` return `void`.
pub type VoidFn = unsafe extern "C" fn(*mut c_void);

#[repr(C)]
pub struct PJRT_Api_Version {
    pub struct_size: usize,
    pub extension_start: *mut c_void,
    pub major_version: c_int,
    pub minor_version: c_int,
}

/// `PJRT_Api` of the 0.81 header: 118 function pointers, 984 bytes.
#[repr(C)]
pub struct PJRT_Api {
    pub struct_size: usize,
    pub extension_start: *mut c_void,
    pub pjrt_api_version: PJRT_Api_Version,
    pub Error_Destroy: Option<VoidFn>,
    pub Error_Message: Option<VoidFn>,
    pub Error_GetCode: Option<ApiFn>,
    pub Plugin_Initialize: Option<ApiFn>,
    pub Plugin_Attributes: Option<ApiFn>,
    pub Event_Destroy: Option<ApiFn>,
    pub Event_IsReady: Option<ApiFn>,
    pub Event_Error: Option<ApiFn>,
    pub Event_Await: Option<ApiFn>,
    pub Event_OnReady: Option<ApiFn>,
    pub Client_Create: Option<ApiFn>,
    pub Client_Destroy: Option<ApiFn>,
    pub Client_PlatformName: Option<ApiFn>,
    pub Client_ProcessIndex: Option<ApiFn>,
    pub Client_PlatformVersion: Option<ApiFn>,
    pub Client_Devices: Option<ApiFn>,
    pub Client_AddressableDevices: Option<ApiFn>,
    pub Client_LookupDevice: Option<ApiFn>,
    pub Client_LookupAddressableDevice: Option<ApiFn>,
    pub Client_AddressableMemories: Option<ApiFn>,
    pub Client_Compile: Option<ApiFn>,
    pub Client_DefaultDeviceAssignment: Option<ApiFn>,
    pub Client_BufferFromHostBuffer: Option<ApiFn>,
    pub DeviceDescription_Id: Option<ApiFn>,
    pub DeviceDescription_ProcessIndex: Option<ApiFn>,
    pub DeviceDescription_Attributes: Option<ApiFn>,
    pub DeviceDescription_Kind: Option<ApiFn>,
    pub DeviceDescription_DebugString: Option<ApiFn>,
    pub DeviceDescription_ToString: Option<ApiFn>,
    pub Device_GetDescription: Option<ApiFn>,
    pub Device_IsAddressable: Option<ApiFn>,
    pub Device_LocalHardwareId: Option<ApiFn>,
    pub Device_AddressableMemories: Option<ApiFn>,
    pub Device_DefaultMemory: Option<ApiFn>,
    pub Device_MemoryStats: Option<ApiFn>,
    pub Memory_Id: Option<ApiFn>,
    pub Memory_Kind: Option<ApiFn>,
    pub Memory_DebugString: Option<ApiFn>,
    pub Memory_ToString: Option<ApiFn>,
    pub Memory_AddressableByDevices: Option<ApiFn>,
    pub Executable_Destroy: Option<ApiFn>,
    pub Executable_Name: Option<ApiFn>,
    pub Executable_NumReplicas: Option<ApiFn>,
    pub Executable_NumPartitions: Option<ApiFn>,
    pub Executable_NumOutputs: Option<ApiFn>,
    pub Executable_SizeOfGeneratedCodeInBytes: Option<ApiFn>,
    pub Executable_GetCostAnalysis: Option<ApiFn>,
    pub Executable_OutputMemoryKinds: Option<ApiFn>,
    pub Executable_OptimizedProgram: Option<ApiFn>,
    pub Executable_Serialize: Option<ApiFn>,
    pub LoadedExecutable_Destroy: Option<ApiFn>,
    pub LoadedExecutable_GetExecutable: Option<ApiFn>,
    pub LoadedExecutable_AddressableDevices: Option<ApiFn>,
    pub LoadedExecutable_Delete: Option<ApiFn>,
    pub LoadedExecutable_IsDeleted: Option<ApiFn>,
    pub LoadedExecutable_Execute: Option<ApiFn>,
    pub Executable_DeserializeAndLoad: Option<ApiFn>,
    pub LoadedExecutable_Fingerprint: Option<ApiFn>,
    pub Buffer_Destroy: Option<ApiFn>,
    pub Buffer_ElementType: Option<ApiFn>,
    pub Buffer_Dimensions: Option<ApiFn>,
    pub Buffer_UnpaddedDimensions: Option<ApiFn>,
    pub Buffer_DynamicDimensionIndices: Option<ApiFn>,
    pub Buffer_GetMemoryLayout: Option<ApiFn>,
    pub Buffer_OnDeviceSizeInBytes: Option<ApiFn>,
    pub Buffer_Device: Option<ApiFn>,
    pub Buffer_Memory: Option<ApiFn>,
    pub Buffer_Delete: Option<ApiFn>,
    pub Buffer_IsDeleted: Option<ApiFn>,
    pub Buffer_CopyToDevice: Option<ApiFn>,
    pub Buffer_ToHostBuffer: Option<ApiFn>,
    pub Buffer_IsOnCpu: Option<ApiFn>,
    pub Buffer_ReadyEvent: Option<ApiFn>,
    pub Buffer_UnsafePointer: Option<ApiFn>,
    pub Buffer_IncreaseExternalReferenceCount: Option<ApiFn>,
    pub Buffer_DecreaseExternalReferenceCount: Option<ApiFn>,
    pub Buffer_OpaqueDeviceMemoryDataPointer: Option<ApiFn>,
    pub CopyToDeviceStream_Destroy: Option<ApiFn>,
    pub CopyToDeviceStream_AddChunk: Option<ApiFn>,
    pub CopyToDeviceStream_TotalBytes: Option<ApiFn>,
    pub CopyToDeviceStream_GranuleSize: Option<ApiFn>,
    pub CopyToDeviceStream_CurrentBytes: Option<ApiFn>,
    pub TopologyDescription_Create: Option<ApiFn>,
    pub TopologyDescription_Destroy: Option<ApiFn>,
    pub TopologyDescription_PlatformName: Option<ApiFn>,
    pub TopologyDescription_PlatformVersion: Option<ApiFn>,
    pub TopologyDescription_GetDeviceDescriptions: Option<ApiFn>,
    pub TopologyDescription_Serialize: Option<ApiFn>,
    pub TopologyDescription_Attributes: Option<ApiFn>,
    pub Compile: Option<ApiFn>,
    pub Executable_OutputElementTypes: Option<ApiFn>,
    pub Executable_OutputDimensions: Option<ApiFn>,
    pub Buffer_CopyToMemory: Option<ApiFn>,
    pub Client_CreateViewOfDeviceBuffer: Option<ApiFn>,
    pub Executable_Fingerprint: Option<ApiFn>,
    pub Client_TopologyDescription: Option<ApiFn>,
    pub Executable_GetCompiledMemoryStats: Option<ApiFn>,
    pub Memory_Kind_Id: Option<ApiFn>,
    pub ExecuteContext_Create: Option<ApiFn>,
    pub ExecuteContext_Destroy: Option<ApiFn>,
    pub Buffer_CopyRawToHost: Option<ApiFn>,
    pub AsyncHostToDeviceTransferManager_Destroy: Option<ApiFn>,
    pub AsyncHostToDeviceTransferManager_TransferData: Option<ApiFn>,
    pub Client_CreateBuffersForAsyncHostToDevice: Option<ApiFn>,
    pub AsyncHostToDeviceTransferManager_RetrieveBuffer: Option<ApiFn>,
    pub AsyncHostToDeviceTransferManager_Device: Option<ApiFn>,
    pub AsyncHostToDeviceTransferManager_BufferCount: Option<ApiFn>,
    pub AsyncHostToDeviceTransferManager_BufferSize: Option<ApiFn>,
    pub AsyncHostToDeviceTransferManager_SetBufferError: Option<ApiFn>,
    pub AsyncHostToDeviceTransferManager_AddMetadata: Option<ApiFn>,
    pub Client_DmaMap: Option<ApiFn>,
    pub Client_DmaUnmap: Option<ApiFn>,
    pub Client_CreateUninitializedBuffer: Option<ApiFn>,
    pub Client_UpdateGlobalProcessInfo: Option<ApiFn>,
    pub TopologyDescription_Deserialize: Option<ApiFn>,
    pub Client_CreateAliasBuffer: Option<ApiFn>,
    pub Client_FulfillAliasBuffer: Option<ApiFn>,
    pub LoadedExecutable_GetDeviceAssignment: Option<ApiFn>,
}

// ---- enums (C enums are `int`) ----

pub type PJRT_Buffer_Type = c_int;
pub const BUFFER_TYPE_PRED: PJRT_Buffer_Type = 1;
pub const BUFFER_TYPE_S32: PJRT_Buffer_Type = 4;
pub const BUFFER_TYPE_U32: PJRT_Buffer_Type = 8;
pub const BUFFER_TYPE_U64: PJRT_Buffer_Type = 9;
pub const BUFFER_TYPE_F32: PJRT_Buffer_Type = 11;
pub const BUFFER_TYPE_F64: PJRT_Buffer_Type = 12;
pub const BUFFER_TYPE_BF16: PJRT_Buffer_Type = 13;

pub type PJRT_HostBufferSemantics = c_int;
/// Second enumerator: the runtime may read `data` until `done_with_host_buffer` fires.
pub const HOST_BUFFER_IMMUTABLE_UNTIL_TRANSFER_COMPLETES: PJRT_HostBufferSemantics = 1;

pub type PJRT_NamedValue_Type = c_int;
pub const NAMED_VALUE_INT64: PJRT_NamedValue_Type = 1;
pub const NAMED_VALUE_BOOL: PJRT_NamedValue_Type = 4;

// ---- argument structs ----

#[repr(C)]
pub struct PJRT_Error_Destroy_Args {
    pub struct_size: usize,
    pub extension_start: *mut c_void,
    pub error: *mut PJRT_Error,
}
#[repr(C)]
pub struct PJRT_Error_Message_Args {
    pub struct_size: usize,
    pub extension_start: *mut c_void,
    pub error: *const PJRT_Error,
    pub message: *const c_char,
    pub message_size: usize,
}
#[repr(C)]
pub struct PJRT_Error_GetCode_Args {
    pub struct_size: usize,
    pub extension_start: *mut c_void,
    pub error: *const PJRT_Error,
    pub code: c_int,
}
#[repr(C)]
pub struct PJRT_Plugin_Initialize_Args {
    pub struct_size: usize,
    pub extension_start: *mut c_void,
}
#[repr(C)]
pub struct PJRT_Event_Destroy_Args {
    pub struct_size: usize,
    pub extension_start: *mut c_void,
    pub event: *mut PJRT_Event,
}
#[repr(C)]
pub struct PJRT_Event_Await_Args {
    pub struct_size: usize,
    pub extension_start: *mut c_void,
    pub event: *mut PJRT_Event,
}
#[repr(C)]
#[derive(Clone, Copy)]
pub union PJRT_NamedValue_Value {
    pub string_value: *const c_char,
    pub int64_value: i64,
    pub int64_array_value: *const i64,
    pub float_value: f32,
    pub bool_value: bool,
}
#[repr(C)]
pub struct PJRT_NamedValue {
    pub struct_size: usize,
    pub extension_start: *mut c_void,
    pub name: *const c_char,
    pub name_size: usize,
    pub type_: PJRT_NamedValue_Type,
    pub value: PJRT_NamedValue_Value,
    pub value_size: usize,
}
#[repr(C)]
pub struct PJRT_Client_Create_Args {
    pub struct_size: usize,
    pub extension_start: *mut c_void,
    pub create_options: *const PJRT_NamedValue,
    pub num_options: usize,
    pub kv_get_callback: *mut c_void,
    pub kv_get_user_arg: *mut c_void,
    pub kv_put_callback: *mut c_void,
    pub kv_put_user_arg: *mut c_void,
    pub client: *mut PJRT_Client,
    pub kv_try_get_callback: *mut c_void,
    pub kv_try_get_user_arg: *mut c_void,
}
#[repr(C)]
pub struct PJRT_Client_Destroy_Args {
    pub struct_size: usize,
    pub extension_start: *mut c_void,
    pub client: *mut PJRT_Client,
}
#[repr(C)]
pub struct PJRT_Client_PlatformName_Args {
    pub struct_size: usize,
    pub extension_start: *mut c_void,
    pub client: *mut PJRT_Client,
    pub platform_name: *const c_char,
    pub platform_name_size: usize,
}
#[repr(C)]
pub struct PJRT_Client_AddressableDevices_Args {
    pub struct_size: usize,
    pub extension_start: *mut c_void,
    pub client: *mut PJRT_Client,
    pub addressable_devices: *const *mut PJRT_Device,
    pub num_addressable_devices: usize,
}
#[repr(C)]
pub struct PJRT_Program {
    pub struct_size: usize,
    pub extension_start: *mut c_void,
    pub code: *mut c_char,
    pub code_size: usize,
    pub format: *const c_char,
    pub format_size: usize,
}
#[repr(C)]
pub struct PJRT_Client_Compile_Args {
    pub struct_size: usize,
    pub extension_start: *mut c_void,
    pub client: *mut PJRT_Client,
    pub program: *const PJRT_Program,
    pub compile_options: *const c_char,
    pub compile_options_size: usize,
    pub executable: *mut PJRT_LoadedExecutable,
}
#[repr(C)]
pub struct PJRT_Client_BufferFromHostBuffer_Args {
    pub struct_size: usize,
    pub extension_start: *mut c_void,
    pub client: *mut PJRT_Client,
    pub data: *const c_void,
    pub type_: PJRT_Buffer_Type,
    pub dims: *const i64,
    pub num_dims: usize,
    pub byte_strides: *const i64,
    pub num_byte_strides: usize,
    pub host_buffer_semantics: PJRT_HostBufferSemantics,
    pub device: *mut PJRT_Device,
    pub memory: *mut c_void,
    pub device_layout: *mut c_void,
    pub done_with_host_buffer: *mut PJRT_Event,
    pub buffer: *mut PJRT_Buffer,
}
#[repr(C)]
pub struct PJRT_LoadedExecutable_Destroy_Args {
    pub struct_size: usize,
    pub extension_start: *mut c_void,
    pub executable: *mut PJRT_LoadedExecutable,
}
#[repr(C)]
pub struct PJRT_LoadedExecutable_GetExecutable_Args {
    pub struct_size: usize,
    pub extension_start: *mut c_void,
    pub loaded_executable: *mut PJRT_LoadedExecutable,
    pub executable: *mut PJRT_Executable,
}
#[repr(C)]
pub struct PJRT_ExecuteOptions {
    pub struct_size: usize,
    pub extension_start: *mut c_void,
    pub send_callbacks: *mut c_void,
    pub recv_callbacks: *mut c_void,
    pub num_send_ops: usize,
    pub num_recv_ops: usize,
    pub launch_id: c_int,
    pub non_donatable_input_indices: *const i64,
    pub num_non_donatable_input_indices: usize,
    pub context: *mut c_void,
    pub call_location: *const c_char,
    pub num_tasks: usize,
    pub task_ids: *mut c_int,
    pub incarnation_ids: *mut i64,
}
#[repr(C)]
pub struct PJRT_LoadedExecutable_Execute_Args {
    pub struct_size: usize,
    pub extension_start: *mut c_void,
    pub executable: *mut PJRT_LoadedExecutable,
    pub options: *mut PJRT_ExecuteOptions,
    pub argument_lists: *const *const *mut PJRT_Buffer,
    pub num_devices: usize,
    pub num_args: usize,
    pub output_lists: *const *mut *mut PJRT_Buffer,
    pub device_complete_events: *mut *mut PJRT_Event,
    pub execute_device: *mut PJRT_Device,
}
#[repr(C)]
pub struct PJRT_Executable_Destroy_Args {
    pub struct_size: usize,
    pub extension_start: *mut c_void,
    pub executable: *mut PJRT_Executable,
}
#[repr(C)]
pub struct PJRT_Executable_Serialize_Args {
    pub struct_size: usize,
    pub extension_start: *mut c_void,
    pub executable: *const PJRT_Executable,
    pub serialized_bytes: *const c_char,
    pub serialized_bytes_size: usize,
    pub serialized_executable: *mut c_void,
    pub serialized_executable_deleter: Option<unsafe extern "C" fn(*mut c_void)>,
}
#[repr(C)]
pub struct PJRT_Executable_DeserializeAndLoad_Args {
    pub struct_size: usize,
    pub extension_start: *mut c_void,
    pub client: *mut PJRT_Client,
    pub serialized_executable: *const c_char,
    pub serialized_executable_size: usize,
    pub loaded_executable: *mut PJRT_LoadedExecutable,
    pub overridden_serialized_compile_options: *const c_char,
    pub overridden_serialized_compile_options_size: usize,
}
#[repr(C)]
pub struct PJRT_Executable_NumOutputs_Args {
    pub struct_size: usize,
    pub extension_start: *mut c_void,
    pub executable: *mut PJRT_Executable,
    pub num_outputs: usize,
}
#[repr(C)]
pub struct PJRT_Executable_OutputElementTypes_Args {
    pub struct_size: usize,
    pub extension_start: *mut c_void,
    pub executable: *mut PJRT_Executable,
    pub output_types: *const PJRT_Buffer_Type,
    pub num_output_types: usize,
}
#[repr(C)]
pub struct PJRT_Executable_OutputDimensions_Args {
    pub struct_size: usize,
    pub extension_start: *mut c_void,
    pub executable: *mut PJRT_Executable,
    pub num_outputs: usize,
    pub dims: *const i64,
    pub dim_sizes: *const usize,
}
#[repr(C)]
pub struct PJRT_Buffer_Destroy_Args {
    pub struct_size: usize,
    pub extension_start: *mut c_void,
    pub buffer: *mut PJRT_Buffer,
}
#[repr(C)]
pub struct PJRT_Buffer_ToHostBuffer_Args {
    pub struct_size: usize,
    pub extension_start: *mut c_void,
    pub src: *mut PJRT_Buffer,
    pub host_layout: *mut c_void,
    pub dst: *mut c_void,
    pub dst_size: usize,
    pub event: *mut PJRT_Event,
}

/// Zero-initialised args with `struct_size` filled in, like the C idiom
/// `PJRT_X_Args a = {PJRT_X_Args_STRUCT_SIZE};`.
pub trait Args: Sized {
    /// `offsetof(last field) + sizeof(last field)`, which equals `size_of` except where C leaves
    /// tail padding (`PJRT_Error_GetCode_Args`: 28).
    const STRUCT_SIZE: usize = std::mem::size_of::<Self>();
    fn new() -> Self {
        // SAFETY: every Args struct is plain old data (integers, raw pointers, a bool inside a
        // union); all-zero is the value the C API documents as "unset".
        let mut a: Self = unsafe { std::mem::zeroed() };
        // SAFETY: every Args struct starts with `size_t struct_size`.
        unsafe { *(&mut a as *mut Self as *mut usize) = Self::STRUCT_SIZE };
        a
    }
}
macro_rules! impl_args { ($($t:ty),*) => { $(impl Args for $t {})* } }
impl_args!(
    PJRT_Error_Destroy_Args,
    PJRT_Error_Message_Args,
    PJRT_Plugin_Initialize_Args,
    PJRT_Event_Destroy_Args,
    PJRT_Event_Await_Args,
    PJRT_NamedValue,
    PJRT_Client_Create_Args,
    PJRT_Client_Destroy_Args,
    PJRT_Client_PlatformName_Args,
    PJRT_Client_AddressableDevices_Args,
    PJRT_Program,
    PJRT_Client_Compile_Args,
    PJRT_Client_BufferFromHostBuffer_Args,
    PJRT_LoadedExecutable_Destroy_Args,
    PJRT_LoadedExecutable_GetExecutable_Args,
    PJRT_ExecuteOptions,
    PJRT_LoadedExecutable_Execute_Args,
    PJRT_Executable_Destroy_Args,
    PJRT_Executable_Serialize_Args,
    PJRT_Executable_DeserializeAndLoad_Args,
    PJRT_Executable_NumOutputs_Args,
    PJRT_Executable_OutputElementTypes_Args,
    PJRT_Executable_OutputDimensions_Args,
    PJRT_Buffer_Destroy_Args,
    PJRT_Buffer_ToHostBuffer_Args
);

impl Args for PJRT_Error_GetCode_Args {
    const STRUCT_SIZE: usize = 28;
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::mem::{offset_of, size_of};

    /// Sizes are the 0.81 `*_STRUCT_SIZE` values (pjrt-stablehlo.md §6 table).
    #[test]
    fn struct_sizes_match_081_header() {
        assert_eq!(size_of::<PJRT_Api>(), 984);
        assert_eq!(size_of::<PJRT_Plugin_Initialize_Args>(), 16);
        assert_eq!(size_of::<PJRT_Client_Create_Args>(), 88);
        assert_eq!(size_of::<PJRT_NamedValue>(), 56);
        assert_eq!(size_of::<PJRT_Client_AddressableDevices_Args>(), 40);
        assert_eq!(size_of::<PJRT_Client_PlatformName_Args>(), 40);
        assert_eq!(size_of::<PJRT_Program>(), 48);
        assert_eq!(size_of::<PJRT_Client_Compile_Args>(), 56);
        assert_eq!(size_of::<PJRT_Client_BufferFromHostBuffer_Args>(), 120);
        assert_eq!(size_of::<PJRT_ExecuteOptions>(), 112);
        assert_eq!(size_of::<PJRT_LoadedExecutable_Execute_Args>(), 80);
        assert_eq!(size_of::<PJRT_LoadedExecutable_GetExecutable_Args>(), 32);
        assert_eq!(size_of::<PJRT_Executable_NumOutputs_Args>(), 32);
        assert_eq!(size_of::<PJRT_Executable_Serialize_Args>(), 56);
        assert_eq!(size_of::<PJRT_Executable_DeserializeAndLoad_Args>(), 64);
        assert_eq!(size_of::<PJRT_Executable_OutputElementTypes_Args>(), 40);
        assert_eq!(size_of::<PJRT_Executable_OutputDimensions_Args>(), 48);
        assert_eq!(size_of::<PJRT_Buffer_ToHostBuffer_Args>(), 56);
        assert_eq!(size_of::<PJRT_Event_Await_Args>(), 24);
        assert_eq!(size_of::<PJRT_Event_Destroy_Args>(), 24);
        assert_eq!(size_of::<PJRT_Buffer_Destroy_Args>(), 24);
        assert_eq!(size_of::<PJRT_Error_Message_Args>(), 40);
        assert_eq!(<PJRT_Error_GetCode_Args as Args>::STRUCT_SIZE, 28);
        assert_eq!(size_of::<PJRT_Error_Destroy_Args>(), 24);
    }

    /// Offsets quoted in pjrt-stablehlo.md §6 (identical in the 0.54 and 0.81 headers).
    #[test]
    fn vtable_offsets_match_header() {
        assert_eq!(offset_of!(PJRT_Api, Client_Create), 120);
        assert_eq!(offset_of!(PJRT_Api, Client_Compile), 200);
        assert_eq!(offset_of!(PJRT_Api, Client_BufferFromHostBuffer), 216);
        assert_eq!(offset_of!(PJRT_Api, LoadedExecutable_Execute), 480);
        assert_eq!(offset_of!(PJRT_Api, Buffer_ToHostBuffer), 600);
        assert_eq!(offset_of!(PJRT_Api, Buffer_UnsafePointer), 624);
    }
}
