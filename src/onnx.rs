//! `moderate export --format onnx`: one seed's deterministic policy as an ONNX model, for
//! runtimes outside this crate (onnxruntime, tract, ...). The protobuf is encoded by hand (the
//! fields of ONNX's `onnx.proto` it writes are named below by number), from a checked [`Policy`], so the model
//! computes exactly the network [`Policy::act`] does.
//!
//! The model (ONNX IR version 7, opset 13 of the default domain `""`; every op used, MatMul, Add,
//! Relu, Tanh and Mul, has had its current form since opset 13 or before, so any runtime of
//! ONNX 1.8 or later loads it):
//! - input `obs`, float32 `[batch, obs]` (`batch` a symbolic dimension), the env's raw
//!   observation;
//! - for each layer `NAME` of the exported actor (`l0`, `l1`, ... of a deterministic actor;
//!   `trunk.l0`, ... then `mu` of a squashed-Gaussian one): initializers `NAME.w` `[in, out]` and
//!   `NAME.b` `[out]`, nodes `MatMul(x, NAME.w) -> NAME.matmul`, `Add(NAME.matmul, NAME.b) ->
//!   NAME.linear`, then `Relu -> NAME.relu` after every layer but the output one;
//! - on the output layer: `Tanh -> action_normalised` (in [-1, 1]), `Mul(.., action_half_range)`
//!   and `Add(.., action_mid)` -> output `action`, float32 `[batch, act]`, in the env's bounds:
//!   low + (a + 1)/2 (high - low) = a (high - low)/2 + (high + low)/2;
//! - a stochastic actor's `log_std` head is left out: the model is the deterministic policy,
//!   tanh(mu);
//! - `producer_name` "moderate", `producer_version` the crate's version, `metadata_props`
//!   `algo`, `env`, `env_options` (a JSON list), `seed`.
//!
//! Not here: the checks on the output path (`out_guard`), the safetensors export.

use crate::policy::{Dense, Policy};
use ndarray::Array1;

/// The ONNX IR version written: 7, that of ONNX 1.8, the release that brought opset 13.
pub const IR_VERSION: i64 = 7;
/// The opset of the default domain the model imports.
pub const OPSET: i64 = 13;

/// TensorProto.DataType FLOAT.
const FLOAT: i64 = 1;

/// A protobuf message written by hand, as `prost` would encode the `onnx.proto` messages used
/// here: fields in the order of their numbers, a string left out when empty (proto3's default),
/// repeated int64 packed.
#[derive(Default)]
struct Message(Vec<u8>);

impl Message {
    fn varint(&mut self, mut v: u64) {
        while v >= 0x80 {
            self.0.push(v as u8 | 0x80);
            v >>= 7;
        }
        self.0.push(v as u8);
    }

    /// Field `field` of wire type 0 (a varint).
    fn int(mut self, field: u64, v: i64) -> Message {
        self.varint(field << 3);
        self.varint(v as u64);
        self
    }

    /// Field `field` of wire type 2 (length-delimited: bytes, a string or a message).
    fn bytes(mut self, field: u64, bytes: &[u8]) -> Message {
        self.varint(field << 3 | 2);
        self.varint(bytes.len() as u64);
        self.0.extend_from_slice(bytes);
        self
    }

    fn str(self, field: u64, s: &str) -> Message {
        if s.is_empty() {
            self
        } else {
            self.bytes(field, s.as_bytes())
        }
    }

    fn msg(self, field: u64, m: Message) -> Message {
        self.bytes(field, &m.0)
    }
}

/// A float32 initializer (`TensorProto`: dims 1, data_type 2, name 8, raw_data 9), data
/// little-endian in `raw_data`.
fn initializer(name: &str, dims: &[usize], data: impl Iterator<Item = f64>) -> Message {
    let mut packed = Message::default();
    dims.iter().for_each(|&d| packed.varint(d as u64));
    let raw: Vec<u8> = data.flat_map(|x| (x as f32).to_le_bytes()).collect();
    Message::default().bytes(1, &packed.0).int(2, FLOAT).str(8, name).bytes(9, &raw)
}

/// A node of the default domain, named after its single output (`NodeProto`: input 1, output
/// 2, name 3, op_type 4).
fn node(op_type: &str, inputs: &[&str], output: &str) -> Message {
    inputs.iter().fold(Message::default(), |m, i| m.str(1, i)).str(2, output).str(3, output).str(4, op_type)
}

/// A float32 `[batch, width]` tensor, `batch` symbolic: `ValueInfoProto` (name 1, type 2) of a
/// `TypeProto` (tensor_type 1: elem_type 1, shape 2) whose `TensorShapeProto` has two `dim` (1):
/// `dim_param` (2) "batch", `dim_value` (1) width.
fn batch_of(name: &str, width: usize) -> Message {
    let shape =
        Message::default().msg(1, Message::default().str(2, "batch")).msg(1, Message::default().int(1, width as i64));
    let tensor_type = Message::default().int(1, FLOAT).msg(2, shape);
    Message::default().str(1, name).msg(2, Message::default().msg(1, tensor_type))
}

/// The ONNX model of `policy`'s deterministic action (layout in the module doc), as bytes:
/// `ModelProto` (ir_version 1, producer_name 2, producer_version 3, graph 7, opset_import 8,
/// metadata_props 14) of a `GraphProto` (node 1, name 2, initializer 5, input 11, output 12).
pub fn policy_model(policy: &Policy) -> Vec<u8> {
    let (mut nodes, mut initializers) = (vec![], vec![]);
    let (hidden, output) = policy.layers();
    let mut x = "obs".to_string();
    let mut dense = |nodes: &mut Vec<Message>, layer: &Dense, x: &str| -> String {
        let (w, b) = (format!("{}.w", layer.name), format!("{}.b", layer.name));
        initializers.push(initializer(&w, layer.w.shape(), layer.w.iter().copied()));
        initializers.push(initializer(&b, layer.b.shape(), layer.b.iter().copied()));
        let (matmul, linear) = (format!("{}.matmul", layer.name), format!("{}.linear", layer.name));
        nodes.push(node("MatMul", &[x, &w], &matmul));
        nodes.push(node("Add", &[&matmul, &b], &linear));
        linear
    };
    for layer in hidden {
        let linear = dense(&mut nodes, layer, &x);
        x = format!("{}.relu", layer.name);
        nodes.push(node("Relu", &[&linear], &x));
    }
    let linear = dense(&mut nodes, output, &x);
    nodes.push(node("Tanh", &[&linear], "action_normalised"));
    let (low, high) = (policy.action_low(), policy.action_high());
    let half_range: Array1<f64> = (&high - &low) * 0.5;
    let mid: Array1<f64> = (&high + &low) * 0.5;
    initializers.push(initializer("action_half_range", half_range.shape(), half_range.iter().copied()));
    initializers.push(initializer("action_mid", mid.shape(), mid.iter().copied()));
    nodes.push(node("Mul", &["action_normalised", "action_half_range"], "action_scaled"));
    nodes.push(node("Add", &["action_scaled", "action_mid"], "action"));

    let name = format!("moderate_{}_{}_seed{}", policy.algo(), policy.env(), policy.seed());
    let graph = nodes.into_iter().fold(Message::default(), |g, n| g.msg(1, n)).str(2, &name);
    let graph = initializers.into_iter().fold(graph, |g, t| g.msg(5, t));
    let graph = graph.msg(11, batch_of("obs", policy.obs_dim())).msg(12, batch_of("action", policy.act_dim()));
    let env_options = serde_json::to_string(policy.env_options()).expect("strings serialise");
    let metadata_props = [
        ("algo", policy.algo().to_string()),
        ("env", policy.env().to_string()),
        ("env_options", env_options),
        ("seed", policy.seed().to_string()),
    ];
    let model = Message::default()
        .int(1, IR_VERSION)
        .str(2, "moderate")
        .str(3, env!("CARGO_PKG_VERSION"))
        .msg(7, graph)
        .msg(8, Message::default().str(1, "").int(2, OPSET));
    metadata_props.iter().fold(model, |m, (k, v)| m.msg(14, Message::default().str(1, k).str(2, v))).0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_initializer_is_little_endian_float32_raw_data() {
        let t = initializer("w", &[1, 2], [1.0, -2.0].into_iter()).0;
        let raw: Vec<u8> = [1.0f32.to_le_bytes(), (-2.0f32).to_le_bytes()].concat();
        // dims (packed) = [1, 2], data_type = FLOAT, name = "w", raw_data.
        assert_eq!(t, [&[0x0a, 0x02, 0x01, 0x02, 0x10, 0x01, 0x42, 0x01, b'w', 0x4a, 0x08][..], &raw].concat());
    }

    #[test]
    fn a_symbolic_batch_dimension_is_a_dim_param() {
        // name "obs", type { tensor_type { elem_type FLOAT, shape { dim { dim_param "batch" } dim { dim_value 11 } } } }.
        let dims = [&[0x0a, 0x07, 0x12, 0x05][..], b"batch", &[0x0a, 0x02, 0x08, 0x0b]].concat();
        let shape = [&[0x12, dims.len() as u8][..], &dims].concat();
        let tensor = [&[0x08, 0x01][..], &shape].concat();
        let ty = [&[0x0a, tensor.len() as u8][..], &tensor].concat();
        assert_eq!(batch_of("obs", 11).0, [&[0x0a, 0x03][..], b"obs", &[0x12, ty.len() as u8], &ty].concat());
    }
}
