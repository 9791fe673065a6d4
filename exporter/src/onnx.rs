//! A small ONNX graph builder over `tract_onnx::pb` (prost types; no protoc, no Python).

use prost::Message;
use tract_onnx::pb::{
    AttributeProto, GraphProto, ModelProto, NodeProto, OperatorSetIdProto, TensorProto,
    TensorShapeProto, TypeProto, ValueInfoProto,
    attribute_proto::AttributeType,
    tensor_proto::DataType,
    tensor_shape_proto::{Dimension, dimension},
    type_proto,
};

use dynamind_firmware_config::model::{DType, TensorInfo};

/// The ONNX opset the graphs are written for (LayerNormalization needs 17).
pub const OPSET: i64 = 17;
/// ONNX IR version matching opset 17.
pub const IR_VERSION: i64 = 8;

/// An attribute value.
pub enum Attr {
    /// Integer.
    Int(i64),
    /// Float.
    Float(f32),
    /// Integer list.
    Ints(Vec<i64>),
}

/// Accumulates nodes and initialisers of one graph.
#[derive(Default)]
pub struct Builder {
    nodes: Vec<NodeProto>,
    inits: Vec<TensorProto>,
    inputs: Vec<ValueInfoProto>,
    outputs: Vec<ValueInfoProto>,
    counter: usize,
    /// Number of weight parameters added through [`Builder::weight_f32`] / [`Builder::weight_u8`].
    pub parameters: u64,
}

fn elem_type(d: DType) -> i32 {
    match d {
        DType::U8 => DataType::Uint8 as i32,
        DType::I8 => DataType::Int8 as i32,
        DType::F32 => DataType::Float as i32,
    }
}

fn value_info(t: &TensorInfo) -> ValueInfoProto {
    let dim = t
        .shape
        .iter()
        .map(|&d| Dimension {
            value: Some(dimension::Value::DimValue(d as i64)),
            ..Default::default()
        })
        .collect();
    ValueInfoProto {
        name: t.name.clone(),
        r#type: Some(TypeProto {
            value: Some(type_proto::Value::TensorType(type_proto::Tensor {
                elem_type: elem_type(t.dtype),
                shape: Some(TensorShapeProto { dim }),
            })),
            ..Default::default()
        }),
        ..Default::default()
    }
}

impl Builder {
    /// Declare a graph input.
    pub fn input(&mut self, t: &TensorInfo) -> String {
        self.inputs.push(value_info(t));
        t.name.clone()
    }

    /// Declare a graph output (a value some node already produces under that name).
    pub fn output(&mut self, t: &TensorInfo) {
        self.outputs.push(value_info(t));
    }

    fn fresh(&mut self, hint: &str) -> String {
        self.counter += 1;
        format!("{hint}_{}", self.counter)
    }

    fn init(&mut self, name: String, dims: &[usize], data_type: DataType, raw: Vec<u8>) -> String {
        self.inits.push(TensorProto {
            name: name.clone(),
            dims: dims.iter().map(|&d| d as i64).collect(),
            data_type: data_type as i32,
            raw_data: raw,
            ..Default::default()
        });
        name
    }

    /// A constant f32 tensor that is not a model weight (masks, scales).
    pub fn const_f32(&mut self, hint: &str, dims: &[usize], data: &[f32]) -> String {
        let name = self.fresh(hint);
        self.init(
            name,
            dims,
            DataType::Float,
            data.iter().flat_map(|v| v.to_le_bytes()).collect(),
        )
    }

    /// A constant i64 tensor (shapes, axes).
    pub fn const_i64(&mut self, hint: &str, data: &[i64]) -> String {
        let name = self.fresh(hint);
        self.init(
            name,
            &[data.len()],
            DataType::Int64,
            data.iter().flat_map(|v| v.to_le_bytes()).collect(),
        )
    }

    /// A constant u8 tensor (zero points).
    pub fn const_u8(&mut self, hint: &str, dims: &[usize], data: &[u8]) -> String {
        let name = self.fresh(hint);
        self.init(name, dims, DataType::Uint8, data.to_vec())
    }

    /// A constant i32 tensor (quantised biases).
    pub fn const_i32(&mut self, hint: &str, dims: &[usize], data: &[i32]) -> String {
        let name = self.fresh(hint);
        self.init(
            name,
            dims,
            DataType::Int32,
            data.iter().flat_map(|v| v.to_le_bytes()).collect(),
        )
    }

    /// A model weight in f32 under its safetensors name (counted in [`Builder::parameters`]).
    pub fn weight_f32(&mut self, name: &str, dims: &[usize], data: &[f32]) -> String {
        self.parameters += data.len() as u64;
        self.init(
            name.to_string(),
            dims,
            DataType::Float,
            data.iter().flat_map(|v| v.to_le_bytes()).collect(),
        )
    }

    /// A model weight quantised to u8 under `name` (counted in [`Builder::parameters`]).
    pub fn weight_u8(&mut self, name: &str, dims: &[usize], data: Vec<u8>) -> String {
        self.parameters += data.len() as u64;
        self.init(name.to_string(), dims, DataType::Uint8, data)
    }

    /// A second stored form of a weight already counted in [`Builder::parameters`] (a u8
    /// rounding residual), in u8 under `name`.
    pub fn weight_u8_extra(&mut self, name: &str, dims: &[usize], data: Vec<u8>) -> String {
        self.init(name.to_string(), dims, DataType::Uint8, data)
    }

    /// Add a node with one output named after `hint`; returns the output name.
    pub fn op(&mut self, op_type: &str, inputs: &[&str], attrs: Vec<(&str, Attr)>) -> String {
        let out = self.fresh(&op_type.to_ascii_lowercase());
        self.op_to(op_type, inputs, &out, attrs);
        out
    }

    /// Add a node with several outputs.
    pub fn op_multi(&mut self, op_type: &str, inputs: &[&str], n_out: usize) -> Vec<String> {
        let outs: Vec<String> = (0..n_out)
            .map(|_| self.fresh(&op_type.to_ascii_lowercase()))
            .collect();
        self.nodes.push(NodeProto {
            name: outs[0].clone(),
            op_type: op_type.to_string(),
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: outs.clone(),
            ..Default::default()
        });
        outs
    }

    /// Add a node whose single output has the given name (graph outputs).
    pub fn op_to(&mut self, op_type: &str, inputs: &[&str], out: &str, attrs: Vec<(&str, Attr)>) {
        let attribute = attrs
            .into_iter()
            .map(|(name, a)| {
                let mut p = AttributeProto {
                    name: name.to_string(),
                    ..Default::default()
                };
                match a {
                    Attr::Int(i) => {
                        p.i = i;
                        p.r#type = AttributeType::Int as i32;
                    }
                    Attr::Float(f) => {
                        p.f = f;
                        p.r#type = AttributeType::Float as i32;
                    }
                    Attr::Ints(v) => {
                        p.ints = v;
                        p.r#type = AttributeType::Ints as i32;
                    }
                }
                p
            })
            .collect();
        self.nodes.push(NodeProto {
            name: out.to_string(),
            op_type: op_type.to_string(),
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: vec![out.to_string()],
            attribute,
            ..Default::default()
        });
    }

    /// Reshape `x` to `shape`.
    pub fn reshape(&mut self, x: &str, shape: &[i64]) -> String {
        let s = self.const_i64("shape", shape);
        self.op("Reshape", &[x, &s], vec![])
    }

    /// Serialise as an ONNX model file.
    pub fn finish(self, graph_name: &str) -> Vec<u8> {
        let model = ModelProto {
            ir_version: IR_VERSION,
            opset_import: vec![OperatorSetIdProto {
                domain: String::new(),
                version: OPSET,
            }],
            producer_name: "dynamind-exporter".into(),
            producer_version: env!("CARGO_PKG_VERSION").into(),
            graph: Some(GraphProto {
                name: graph_name.to_string(),
                node: self.nodes,
                initializer: self.inits,
                input: self.inputs,
                output: self.outputs,
                ..Default::default()
            }),
            ..Default::default()
        };
        model.encode_to_vec()
    }
}
