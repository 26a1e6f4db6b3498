//! A small ONNX graph writer that tracks static shapes, so every block can be emitted as plain
//! ONNX nodes while the builder counts parameters and multiply-adds the way the paper does.
//!
//! Opset 17 is used throughout: it has `LayerNormalization`, keeps `ReduceMean`/`ReduceMax` axes
//! as attributes, and both tract 0.23 and ONNX Runtime implement every op we emit.

use tract_onnx::pb::{
    attribute_proto::AttributeType, tensor_proto::DataType, tensor_shape_proto, type_proto,
    AttributeProto, GraphProto, ModelProto, NodeProto, OperatorSetIdProto, StringStringEntryProto,
    TensorProto, TensorShapeProto, TypeProto, ValueInfoProto,
};

pub const OPSET: i64 = 17;
pub const IR_VERSION: i64 = 8;

/// A value in the graph: its name and static shape.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Value {
    pub name: String,
    pub shape: Vec<usize>,
}

impl Value {
    /// The size of the last axis (1 for a scalar, as broadcasting treats it).
    pub fn last_dim(&self) -> usize {
        self.shape.last().copied().unwrap_or(1)
    }

    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }
}

/// An ONNX attribute value.
pub enum Attr {
    Int(i64),
    Ints(Vec<i64>),
    Float(f32),
    Str(&'static str),
}

/// Parameter and compute accounting: what `edge-depth info` and the tests compare against the
/// public code (148.1M parameters in forward, 259.2 GFLOPs for hybrid at 640x192).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct Counts {
    /// Float values stored as initializers of rank >= 1 (weights after folding); rank-0 scalars
    /// (epsilons, 0.5, ...) and int64 shape constants are not parameters.
    pub parameters: u64,
    /// Multiply-adds of Conv, ConvTranspose and MatMul nodes.
    pub macs: u64,
    /// Of `parameters`, those of the weight-standardised ResNet (hybrid only). A constant-folded
    /// PyTorch export keeps these convolutions' weights behind training-mode BatchNorm nodes, and
    /// the public code's 148.1M count leaves them out; the paper's 159M includes them.
    pub resnet_parameters: u64,
}

impl Counts {
    pub fn gflops(&self) -> f64 {
        2.0 * self.macs as f64 / 1e9
    }
}

#[derive(Default)]
pub struct Graph {
    nodes: Vec<NodeProto>,
    initializers: Vec<TensorProto>,
    inputs: Vec<ValueInfoProto>,
    outputs: Vec<ValueInfoProto>,
    used_names: std::collections::HashSet<String>,
    pub counts: Counts,
}

fn value_info(v: &Value) -> ValueInfoProto {
    let dims = v
        .shape
        .iter()
        .map(|&d| tensor_shape_proto::Dimension {
            denotation: String::new(),
            value: Some(tensor_shape_proto::dimension::Value::DimValue(d as i64)),
        })
        .collect();
    ValueInfoProto {
        name: v.name.clone(),
        r#type: Some(TypeProto {
            denotation: String::new(),
            value: Some(type_proto::Value::TensorType(type_proto::Tensor {
                elem_type: DataType::Float as i32,
                shape: Some(TensorShapeProto { dim: dims }),
            })),
        }),
        doc_string: String::new(),
    }
}

impl Graph {
    /// A name not used yet: `base`, or `base_1`, `base_2`, ...
    fn unique(&mut self, base: &str) -> String {
        let mut name = base.to_string();
        let mut i = 1;
        while self.used_names.contains(&name) {
            name = format!("{base}_{i}");
            i += 1;
        }
        self.used_names.insert(name.clone());
        name
    }

    pub fn input(&mut self, name: &str, shape: &[usize]) -> Value {
        let v = Value { name: self.unique(name), shape: shape.to_vec() };
        self.inputs.push(value_info(&v));
        v
    }

    pub fn output(&mut self, v: &Value) {
        self.outputs.push(value_info(v));
    }

    /// A float weight. Counted as a parameter.
    pub fn weight(&mut self, name: &str, shape: &[usize], data: Vec<f32>) -> Value {
        debug_assert_eq!(shape.iter().product::<usize>(), data.len());
        self.counts.parameters += data.len() as u64;
        self.float_initializer(name, shape, data)
    }

    /// A float constant that is not a learned parameter (epsilons, 1.0, 0.5, ...).
    pub fn scalar(&mut self, name: &str, value: f32) -> Value {
        self.float_initializer(name, &[], vec![value])
    }

    fn float_initializer(&mut self, name: &str, shape: &[usize], data: Vec<f32>) -> Value {
        let name = self.unique(name);
        let raw: Vec<u8> = data.iter().flat_map(|x| x.to_le_bytes()).collect();
        self.initializers.push(TensorProto {
            name: name.clone(),
            dims: shape.iter().map(|&d| d as i64).collect(),
            data_type: DataType::Float as i32,
            raw_data: raw,
            ..Default::default()
        });
        Value { name, shape: shape.to_vec() }
    }

    /// An int64 constant (shapes, axes, sizes). Not a parameter.
    pub fn ints(&mut self, name: &str, data: &[i64]) -> Value {
        let name = self.unique(name);
        self.initializers.push(TensorProto {
            name: name.clone(),
            dims: vec![data.len() as i64],
            data_type: DataType::Int64 as i32,
            raw_data: data.iter().flat_map(|x| x.to_le_bytes()).collect(),
            ..Default::default()
        });
        Value { name, shape: vec![data.len()] }
    }

    /// Appends a node with one output of the given shape. An empty input name means "absent".
    pub fn node(
        &mut self,
        op: &str,
        name: &str,
        inputs: &[&str],
        attrs: Vec<(&str, Attr)>,
        out_shape: Vec<usize>,
    ) -> Value {
        let name = self.unique(name);
        let out = Value { name: name.clone(), shape: out_shape };
        let attribute = attrs
            .into_iter()
            .map(|(k, a)| {
                let mut p = AttributeProto { name: k.to_string(), ..Default::default() };
                match a {
                    Attr::Int(i) => {
                        p.r#type = AttributeType::Int as i32;
                        p.i = i;
                    }
                    Attr::Ints(v) => {
                        p.r#type = AttributeType::Ints as i32;
                        p.ints = v;
                    }
                    Attr::Float(f) => {
                        p.r#type = AttributeType::Float as i32;
                        p.f = f;
                    }
                    Attr::Str(s) => {
                        p.r#type = AttributeType::String as i32;
                        p.s = s.as_bytes().to_vec();
                    }
                }
                p
            })
            .collect();
        self.nodes.push(NodeProto {
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: vec![name.clone()],
            name,
            op_type: op.to_string(),
            domain: String::new(),
            attribute,
            doc_string: String::new(),
        });
        out
    }

    pub fn add_macs(&mut self, macs: usize) {
        self.counts.macs += macs as u64;
    }

    pub fn into_model(self, graph_name: &str, metadata: Vec<(String, String)>) -> ModelProto {
        ModelProto {
            ir_version: IR_VERSION,
            opset_import: vec![OperatorSetIdProto { domain: String::new(), version: OPSET }],
            producer_name: "edge-depth".into(),
            producer_version: env!("CARGO_PKG_VERSION").into(),
            graph: Some(GraphProto {
                node: self.nodes,
                name: graph_name.into(),
                initializer: self.initializers,
                input: self.inputs,
                output: self.outputs,
                ..Default::default()
            }),
            metadata_props: metadata
                .into_iter()
                .map(|(key, value)| StringStringEntryProto { key, value })
                .collect(),
            ..Default::default()
        }
    }
}
