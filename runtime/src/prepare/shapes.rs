//! Shapes of graph values before tract builds the graph: what the file declares, completed by
//! tract's own inference-level analysis (which evaluates the shape arithmetic exporters emit).

use std::collections::HashMap;

use tract_onnx::pb::{GraphProto, ModelProto};

pub(crate) type Dims = Vec<Option<i64>>;

/// Shapes of graph values, from what the file declares (inputs, outputs, value_info,
/// initializers) and, when that is not enough, from tract's own shape analysis of the graph.
pub(crate) struct Shapes<'a> {
    model: &'a ModelProto,
    declared: HashMap<String, Dims>,
    analysed: Option<HashMap<String, Dims>>,
}

impl<'a> Shapes<'a> {
    pub(crate) fn new(model: &'a ModelProto, graph: &GraphProto) -> Shapes<'a> {
        let mut declared = HashMap::new();
        for vi in graph.input.iter().chain(&graph.value_info).chain(&graph.output) {
            if let Some(dims) = value_info_dims(vi) {
                declared.insert(vi.name.clone(), dims);
            }
        }
        for init in &graph.initializer {
            declared.insert(init.name.clone(), init.dims.iter().map(|&d| Some(d)).collect());
        }
        Shapes { model, declared, analysed: None }
    }

    pub(crate) fn dims(&mut self, name: &str) -> Option<Dims> {
        let declared = self.declared.get(name).cloned();
        if declared.as_ref().is_some_and(|d| d.iter().all(|x| x.is_some())) {
            return declared;
        }
        let model = self.model;
        let analysed = self.analysed.get_or_insert_with(|| tract_shapes(model));
        match (declared, analysed.get(name).cloned()) {
            (Some(d), Some(a)) if d.len() == a.len() => {
                Some(d.iter().zip(&a).map(|(x, y)| x.or(*y)).collect())
            }
            (Some(d), _) => Some(d),
            (None, a) => a,
        }
    }

    pub(crate) fn rank(&mut self, name: &str) -> Option<usize> {
        self.dims(name).map(|d| d.len())
    }

    pub(crate) fn last_dim(&mut self, name: &str) -> Option<i64> {
        self.dims(name).and_then(|d| d.last().copied().flatten())
    }
}

fn value_info_dims(vi: &tract_onnx::pb::ValueInfoProto) -> Option<Dims> {
    use tract_onnx::pb::tensor_shape_proto::dimension::Value as DimValue;
    use tract_onnx::pb::type_proto::Value;
    let Value::TensorType(t) = vi.r#type.as_ref()?.value.as_ref()?;
    let shape = t.shape.as_ref()?;
    Some(
        shape
            .dim
            .iter()
            .map(|d| match &d.value {
                Some(DimValue::DimValue(v)) if *v >= 0 => Some(*v),
                _ => None,
            })
            .collect(),
    )
}

/// Runs tract's inference-level analysis on the graph (tolerating failures: whatever facts it
/// reached are used) and collects the shapes of labelled outlets.
pub(crate) fn tract_shapes(model: &ModelProto) -> HashMap<String, Dims> {
    use tract_onnx::prelude::*;
    use tract_onnx::tract_hir::infer::Factoid;
    let mut out = HashMap::new();
    let Ok(mut m) = tract_onnx::onnx().model_for_proto_model(model) else {
        return out;
    };
    let _ = m.analyse(true);
    for node in m.nodes() {
        for (slot, o) in node.outputs.iter().enumerate() {
            let Some(label) = m.outlet_label(OutletId::new(node.id, slot)) else { continue };
            if o.fact.shape.is_open() {
                continue;
            }
            let dims =
                o.fact.shape.dims().map(|d| d.concretize().and_then(|d| d.to_i64().ok())).collect();
            out.insert(label.to_string(), dims);
        }
    }
    out
}
