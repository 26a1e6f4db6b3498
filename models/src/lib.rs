//! edge-depth-models: MonoFormer as a standard ONNX graph, owned by the project.
//!
//! The builder follows the public PyTorch code (`sjg02122/MonoFormer`, on timm's
//! `vit_base_resnet50_384` and DPT) block by block; each ONNX node is named by the checkpoint key
//! path of the module that emits it. Weights come from a `.safetensors` checkpoint or from a
//! documented seeded initialisation (see [`weights`]).

pub mod blocks;
pub mod config;
pub mod error;
pub mod graph;
pub mod layers;
pub mod monoformer;
pub mod weights;

pub use config::{Config, Encoder};
pub use error::{Error, Result};
pub use graph::Counts;
pub use weights::{InputNormalisation, Weights};

use tract_onnx::pb::ModelProto;

/// Metadata keys edge-depth writes into every model it builds; the runtime reads them back.
pub mod meta {
    pub const CONFIG: &str = "edge_depth.config";
    pub const MEAN: &str = "edge_depth.mean";
    pub const STD: &str = "edge_depth.std";
    pub const WEIGHTS: &str = "edge_depth.weights";
    pub const PARAMETERS: &str = "edge_depth.parameters";
    pub const MACS: &str = "edge_depth.macs";
    pub const RESNET_PARAMETERS: &str = "edge_depth.resnet_parameters";
    pub const OUTPUT: &str = "edge_depth.output";
}

/// A built graph with its accounting.
pub struct BuiltModel {
    pub model: ModelProto,
    pub counts: Counts,
    pub config: Config,
    /// The weights as handed out, when built with [`Weights::recording`].
    pub recorded: Vec<(String, Vec<usize>, Vec<f32>)>,
}

/// Builds `config` with `weights`; `weights_label` goes into the metadata (e.g. `seed:42`).
pub fn build(config: &Config, weights: Weights, weights_label: &str) -> Result<BuiltModel> {
    config.validate()?;
    let input = weights.input.clone();
    let mut b = layers::Builder { g: graph::Graph::default(), w: weights };
    monoformer::build(&mut b, config);
    let layers::Builder { g, w: mut weights } = b;
    weights.finish(&config.name)?;
    let recorded = weights.into_recorded();
    let counts = g.counts;
    let config_json = serde_json::to_string(config).map_err(|e| Error::Config(e.to_string()))?;
    let metadata = vec![
        (meta::CONFIG.to_string(), config_json),
        // MonoFormer's inference takes RGB in [0, 1] without normalisation; weights trained
        // otherwise say so (`Weights::input`).
        (meta::MEAN.to_string(), triple(&input.mean)),
        (meta::STD.to_string(), triple(&input.std)),
        (meta::WEIGHTS.to_string(), weights_label.to_string()),
        (meta::PARAMETERS.to_string(), counts.parameters.to_string()),
        (meta::MACS.to_string(), counts.macs.to_string()),
        (meta::RESNET_PARAMETERS.to_string(), counts.resnet_parameters.to_string()),
        (meta::OUTPUT.to_string(), "inverse_depth".to_string()),
    ];
    let model = g.into_model(&format!("monoformer_{}", config.name), metadata);
    Ok(BuiltModel { model, counts, config: config.clone(), recorded })
}

fn triple(v: &[f32; 3]) -> String {
    v.iter().map(|x| x.to_string()).collect::<Vec<_>>().join(",")
}

/// Encodes a model to ONNX protobuf bytes.
pub fn encode(model: &ModelProto) -> Vec<u8> {
    prost::Message::encode_to_vec(model)
}
