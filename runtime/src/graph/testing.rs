//! Small graphs for the rules' tests: a builder that names every value itself, and a runner
//! that applies some rules as one stage.

use prost::Message;
use tract_onnx::pb::{
    tensor_proto::DataType, tensor_shape_proto, type_proto, AttributeProto, GraphProto, ModelProto,
    NodeProto, OperatorSetIdProto, TensorProto, TensorShapeProto, TypeProto, ValueInfoProto,
};

use super::proto::{f32_tensor, i8_tensor, int_attr, ints_attr};
use super::rewrite::{run_stage, Rule, StageReport};

fn value_info(name: &str, dims: &[i64]) -> ValueInfoProto {
    let dim = dims
        .iter()
        .map(|&d| tensor_shape_proto::Dimension {
            value: Some(tensor_shape_proto::dimension::Value::DimValue(d)),
            ..Default::default()
        })
        .collect();
    let tensor = type_proto::Tensor {
        elem_type: DataType::Float as i32,
        shape: Some(TensorShapeProto { dim }),
    };
    ValueInfoProto {
        name: name.into(),
        r#type: Some(TypeProto {
            value: Some(type_proto::Value::TensorType(tensor)),
            ..Default::default()
        }),
        ..Default::default()
    }
}

/// A graph being built: input `image`, values `v1`, `v2`, ... in order.
pub(crate) struct Net {
    g: GraphProto,
    next: usize,
}

impl Net {
    pub fn new(input_dims: &[i64]) -> Net {
        Net {
            g: GraphProto {
                name: "test".into(),
                input: vec![value_info("image", input_dims)],
                ..Default::default()
            },
            next: 0,
        }
    }

    fn fresh(&mut self) -> String {
        self.next += 1;
        format!("v{}", self.next)
    }

    pub fn init(&mut self, mut t: TensorProto, name: &str) -> String {
        t.name = name.into();
        self.g.initializer.push(t);
        name.into()
    }

    pub fn f32_const(&mut self, name: &str, dims: &[i64], values: &[f32]) -> String {
        self.init(f32_tensor(dims.to_vec(), values), name)
    }

    pub fn i64_const(&mut self, name: &str, values: &[i64]) -> String {
        let t = TensorProto {
            dims: vec![values.len() as i64],
            data_type: DataType::Int64 as i32,
            raw_data: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
            ..Default::default()
        };
        self.init(t, name)
    }

    /// A node with attributes; returns its output.
    pub fn node_attrs(
        &mut self,
        op: &str,
        inputs: &[&str],
        attribute: Vec<AttributeProto>,
    ) -> String {
        let out = self.fresh();
        let name = format!("{}_{}", op.to_lowercase(), self.next);
        self.g.node.push(NodeProto {
            op_type: op.into(),
            name,
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: vec![out.clone()],
            attribute,
            ..Default::default()
        });
        out
    }

    /// A node with `ints` attributes.
    pub fn node(&mut self, op: &str, inputs: &[&str], ints: &[(&str, Vec<i64>)]) -> String {
        let attrs = ints.iter().map(|(n, v)| ints_attr(n, v.clone())).collect();
        self.node_attrs(op, inputs, attrs)
    }

    /// A node with `int` attributes.
    pub fn node_with_ints(&mut self, op: &str, inputs: &[&str], ints: &[(&str, i64)]) -> String {
        let attrs = ints.iter().map(|(n, v)| int_attr(n, *v)).collect();
        self.node_attrs(op, inputs, attrs)
    }

    /// `DQ(Q(x))` with scale 0.02 and a uint8 zero point of 128.
    pub fn quantized(&mut self, x: &str) -> String {
        self.quantized_as(x, 0.02, DataType::Uint8, vec![128], "")
    }

    /// `DQ(Q(x))` with 16-bit codes (scale 0.0001, int16 zero point 0) in ONNX Runtime's contrib
    /// domain, as calibration writes them.
    pub fn quantized16(&mut self, x: &str) -> String {
        self.quantized_as(x, 0.0001, DataType::Int16, vec![0, 0], super::proto::CONTRIB_DOMAIN)
    }

    /// `DQ(Q(x))` with one scale and a zero point of `zero_type` (`zero_bytes`, little-endian),
    /// both nodes in `domain`.
    fn quantized_as(
        &mut self,
        x: &str,
        scale: f32,
        zero_type: DataType,
        zero_bytes: Vec<u8>,
        domain: &str,
    ) -> String {
        let k = self.next;
        let s = self.f32_const(&format!("s{k}"), &[], &[scale]);
        let z = self.init(
            TensorProto { data_type: zero_type as i32, raw_data: zero_bytes, ..Default::default() },
            &format!("z{k}"),
        );
        let q = self.node("QuantizeLinear", &[x, &s, &z], &[]);
        let dq = self.node("DequantizeLinear", &[&q, &s, &z], &[]);
        let n = self.g.node.len();
        for node in &mut self.g.node[n - 2..] {
            node.domain = domain.into();
        }
        dq
    }

    /// `DQ(W)` of an int8 weight with one scale per output channel (axis `axis`).
    pub fn int8_weight(&mut self, name: &str, dims: &[i64], axis: i64) -> String {
        let count: i64 = dims.iter().product();
        let values: Vec<i8> = (0..count).map(|i| ((i * 37 % 255) - 127) as i8).collect();
        let w = self.init(i8_tensor(dims.to_vec(), &values), name);
        let channels = dims[axis as usize] as usize;
        let s = self.f32_const(&format!("{name}_scale"), &[channels as i64], &vec![0.01; channels]);
        self.node_attrs("DequantizeLinear", &[&w, &s], vec![int_attr("axis", axis)])
    }

    /// `DQ(W)` of an int16 weight (codes up to +-32767, as ONNX Runtime's `QInt16`) in the
    /// contrib domain, one scale per output channel (axis `axis`).
    pub fn int16_weight(&mut self, name: &str, dims: &[i64], axis: i64) -> String {
        let count: i64 = dims.iter().product();
        let codes: Vec<u8> = (0..count)
            .map(|i| if i == 0 { 32767 } else { ((i * 9973) % 65535 - 32767) as i16 })
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let w = TensorProto {
            dims: dims.to_vec(),
            data_type: DataType::Int16 as i32,
            raw_data: codes,
            ..Default::default()
        };
        let w = self.init(w, name);
        let channels = dims[axis as usize] as usize;
        let s = self.f32_const(&format!("{name}_scale"), &[channels as i64], &vec![1e-5; channels]);
        let dq = self.node_attrs("DequantizeLinear", &[&w, &s], vec![int_attr("axis", axis)]);
        self.g.node.last_mut().expect("the node just added").domain =
            super::proto::CONTRIB_DOMAIN.into();
        dq
    }

    /// A 2x linear `Resize` of `x` with the given coordinate mode.
    pub fn upsample(&mut self, x: &str, mode: &[u8]) -> String {
        let scales = self.f32_const(&format!("scales_{x}"), &[4], &[1.0, 1.0, 2.0, 2.0]);
        let attrs = vec![
            super::proto::string_attr("mode", b"linear"),
            super::proto::string_attr("coordinate_transformation_mode", mode),
        ];
        self.node_attrs("Resize", &[x, "", &scales], attrs)
    }

    /// A float convolution of `x` with a constant weight of `dims`.
    pub fn f32_conv(&mut self, x: &str, name: &str, dims: &[i64]) -> String {
        let count: i64 = dims.iter().product();
        let w = self.f32_const(
            name,
            dims,
            &(0..count).map(|i| (i % 7) as f32 * 0.1 - 0.3).collect::<Vec<_>>(),
        );
        self.node("Conv", &[x, &w], &[])
    }

    /// The model with `output` as its graph output.
    pub fn finish(mut self, output: &str) -> Built {
        self.g.output = vec![value_info(output, &[])];
        Built(ModelProto {
            ir_version: 8,
            opset_import: vec![OperatorSetIdProto { domain: String::new(), version: 17 }],
            graph: Some(self.g),
            ..Default::default()
        })
    }

    /// The op types of a model's nodes, in order.
    pub fn ops(model: &ModelProto) -> Vec<String> {
        model.graph.iter().flat_map(|g| g.node.iter().map(|n| n.op_type.clone())).collect()
    }
}

pub(crate) struct Built(pub ModelProto);

impl Built {
    /// `rules` as one stage.
    pub fn run(&self, rules: &[&dyn Rule]) -> (ModelProto, StageReport) {
        let (model, report) =
            run_stage(std::borrow::Cow::Borrowed(&self.0), rules).expect("the stage runs");
        // What a rule writes must encode (a test would not catch a malformed node otherwise).
        assert!(!model.encode_to_vec().is_empty());
        (model, report)
    }
}
