//! `moderate export --format onnx`: one seed's deterministic policy as an ONNX model, for
//! runtimes outside this crate (onnxruntime, tract, ...). The protobuf is encoded by `prost` from
//! the subset of ONNX's `onnx.proto` declared below, from a checked [`Policy`], so the model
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
const FLOAT: i32 = 1;

// The messages of onnx.proto this export writes, with their field numbers there.

#[derive(Clone, PartialEq, prost::Message)]
struct ModelProto {
    #[prost(int64, tag = "1")]
    ir_version: i64,
    #[prost(string, tag = "2")]
    producer_name: String,
    #[prost(string, tag = "3")]
    producer_version: String,
    #[prost(message, optional, tag = "7")]
    graph: Option<GraphProto>,
    #[prost(message, repeated, tag = "8")]
    opset_import: Vec<OperatorSetIdProto>,
    #[prost(message, repeated, tag = "14")]
    metadata_props: Vec<StringStringEntryProto>,
}

#[derive(Clone, PartialEq, prost::Message)]
struct OperatorSetIdProto {
    #[prost(string, tag = "1")]
    domain: String,
    #[prost(int64, tag = "2")]
    version: i64,
}

#[derive(Clone, PartialEq, prost::Message)]
struct StringStringEntryProto {
    #[prost(string, tag = "1")]
    key: String,
    #[prost(string, tag = "2")]
    value: String,
}

#[derive(Clone, PartialEq, prost::Message)]
struct GraphProto {
    #[prost(message, repeated, tag = "1")]
    node: Vec<NodeProto>,
    #[prost(string, tag = "2")]
    name: String,
    #[prost(message, repeated, tag = "5")]
    initializer: Vec<TensorProto>,
    #[prost(message, repeated, tag = "11")]
    input: Vec<ValueInfoProto>,
    #[prost(message, repeated, tag = "12")]
    output: Vec<ValueInfoProto>,
}

#[derive(Clone, PartialEq, prost::Message)]
struct NodeProto {
    #[prost(string, repeated, tag = "1")]
    input: Vec<String>,
    #[prost(string, repeated, tag = "2")]
    output: Vec<String>,
    #[prost(string, tag = "3")]
    name: String,
    #[prost(string, tag = "4")]
    op_type: String,
}

#[derive(Clone, PartialEq, prost::Message)]
struct TensorProto {
    #[prost(int64, repeated, tag = "1")]
    dims: Vec<i64>,
    #[prost(int32, tag = "2")]
    data_type: i32,
    #[prost(string, tag = "8")]
    name: String,
    #[prost(bytes = "vec", tag = "9")]
    raw_data: Vec<u8>,
}

#[derive(Clone, PartialEq, prost::Message)]
struct ValueInfoProto {
    #[prost(string, tag = "1")]
    name: String,
    #[prost(message, optional, tag = "2")]
    r#type: Option<TypeProto>,
}

/// `TypeProto` with its `tensor_type` member (of the `value` oneof).
#[derive(Clone, PartialEq, prost::Message)]
struct TypeProto {
    #[prost(message, optional, tag = "1")]
    tensor_type: Option<TensorTypeProto>,
}

/// `TypeProto.Tensor`.
#[derive(Clone, PartialEq, prost::Message)]
struct TensorTypeProto {
    #[prost(int32, tag = "1")]
    elem_type: i32,
    #[prost(message, optional, tag = "2")]
    shape: Option<TensorShapeProto>,
}

#[derive(Clone, PartialEq, prost::Message)]
struct TensorShapeProto {
    #[prost(message, repeated, tag = "1")]
    dim: Vec<Dimension>,
}

/// `TensorShapeProto.Dimension`: `dim_value` or `dim_param` (its `value` oneof).
#[derive(Clone, PartialEq, prost::Message)]
struct Dimension {
    #[prost(int64, optional, tag = "1")]
    dim_value: Option<i64>,
    #[prost(string, optional, tag = "2")]
    dim_param: Option<String>,
}

/// A float32 initializer, data little-endian in `raw_data`.
fn initializer(name: &str, dims: &[usize], data: impl Iterator<Item = f64>) -> TensorProto {
    TensorProto {
        dims: dims.iter().map(|&d| d as i64).collect(),
        data_type: FLOAT,
        name: name.into(),
        raw_data: data.flat_map(|x| (x as f32).to_le_bytes()).collect(),
    }
}

/// A node of the default domain, named after its single output.
fn node(op_type: &str, inputs: &[&str], output: &str) -> NodeProto {
    NodeProto {
        input: inputs.iter().map(|i| i.to_string()).collect(),
        output: vec![output.into()],
        name: output.into(),
        op_type: op_type.into(),
    }
}

/// A float32 `[batch, width]` tensor, `batch` symbolic.
fn batch_of(name: &str, width: usize) -> ValueInfoProto {
    let dim = vec![
        Dimension { dim_value: None, dim_param: Some("batch".into()) },
        Dimension { dim_value: Some(width as i64), dim_param: None },
    ];
    let tensor_type = TensorTypeProto { elem_type: FLOAT, shape: Some(TensorShapeProto { dim }) };
    ValueInfoProto { name: name.into(), r#type: Some(TypeProto { tensor_type: Some(tensor_type) }) }
}

/// The ONNX model of `policy`'s deterministic action (layout in the module doc), as bytes.
pub fn policy_model(policy: &Policy) -> Vec<u8> {
    let mut graph = GraphProto {
        name: format!("moderate_{}_{}_seed{}", policy.algo(), policy.env(), policy.seed()),
        ..Default::default()
    };
    let (hidden, output) = policy.layers();
    let mut x = "obs".to_string();
    let dense = |graph: &mut GraphProto, layer: &Dense, x: &str| -> String {
        let (w, b) = (format!("{}.w", layer.name), format!("{}.b", layer.name));
        graph.initializer.push(initializer(&w, layer.w.shape(), layer.w.iter().copied()));
        graph.initializer.push(initializer(&b, layer.b.shape(), layer.b.iter().copied()));
        let (matmul, linear) = (format!("{}.matmul", layer.name), format!("{}.linear", layer.name));
        graph.node.push(node("MatMul", &[x, &w], &matmul));
        graph.node.push(node("Add", &[&matmul, &b], &linear));
        linear
    };
    for layer in hidden {
        let linear = dense(&mut graph, layer, &x);
        x = format!("{}.relu", layer.name);
        graph.node.push(node("Relu", &[&linear], &x));
    }
    let linear = dense(&mut graph, output, &x);
    graph.node.push(node("Tanh", &[&linear], "action_normalised"));
    let (low, high) = (policy.action_low(), policy.action_high());
    let half_range: Array1<f64> = (&high - &low) * 0.5;
    let mid: Array1<f64> = (&high + &low) * 0.5;
    graph.initializer.push(initializer("action_half_range", half_range.shape(), half_range.iter().copied()));
    graph.initializer.push(initializer("action_mid", mid.shape(), mid.iter().copied()));
    graph.node.push(node("Mul", &["action_normalised", "action_half_range"], "action_scaled"));
    graph.node.push(node("Add", &["action_scaled", "action_mid"], "action"));
    graph.input.push(batch_of("obs", policy.obs_dim()));
    graph.output.push(batch_of("action", policy.act_dim()));

    let env_options = serde_json::to_string(policy.env_options()).expect("strings serialise");
    let metadata_props = [
        ("algo", policy.algo().to_string()),
        ("env", policy.env().to_string()),
        ("env_options", env_options),
        ("seed", policy.seed().to_string()),
    ]
    .into_iter()
    .map(|(key, value)| StringStringEntryProto { key: key.into(), value })
    .collect();
    let model = ModelProto {
        ir_version: IR_VERSION,
        producer_name: "moderate".into(),
        producer_version: env!("CARGO_PKG_VERSION").into(),
        graph: Some(graph),
        opset_import: vec![OperatorSetIdProto { domain: String::new(), version: OPSET }],
        metadata_props,
    };
    prost::Message::encode_to_vec(&model)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_initializer_is_little_endian_float32_raw_data() {
        let t = prost::Message::encode_to_vec(&initializer("w", &[1, 2], [1.0, -2.0].into_iter()));
        let raw: Vec<u8> = [1.0f32.to_le_bytes(), (-2.0f32).to_le_bytes()].concat();
        // dims (packed) = [1, 2], data_type = FLOAT, name = "w", raw_data.
        let want: Vec<u8> = [&[0x0a, 0x02, 0x01, 0x02, 0x10, 0x01, 0x42, 0x01, b'w', 0x4a, 0x08][..], &raw].concat();
        assert_eq!(t, want);
    }

    #[test]
    fn a_symbolic_batch_dimension_is_a_dim_param() {
        let v = prost::Message::encode_to_vec(&batch_of("obs", 11));
        // name "obs", type { tensor_type { elem_type FLOAT, shape { dim { dim_param "batch" } dim { dim_value 11 } } } }.
        let dims = [&[0x0a, 0x07, 0x12, 0x05][..], b"batch", &[0x0a, 0x02, 0x08, 0x0b]].concat();
        let shape = [&[0x12, dims.len() as u8][..], &dims].concat();
        let tensor = [&[0x08, 0x01][..], &shape].concat();
        let ty = [&[0x0a, tensor.len() as u8][..], &tensor].concat();
        let want = [&[0x0a, 0x03][..], b"obs", &[0x12, ty.len() as u8], &ty].concat();
        assert_eq!(v, want);
    }
}
