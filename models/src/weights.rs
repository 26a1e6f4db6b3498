//! Where the builder's weights come from: a `.safetensors` checkpoint keyed by the official
//! MonoFormer names (`model.depth_net.` prefix optional), or a documented seeded initialisation.
//!
//! Seeded initialisation follows PyTorch's defaults for the layer kind (uniform in
//! +-1/sqrt(fan_in) for convolutions and linears, ones/zeros for norms, 0.02-std normals for
//! ViT tokens and position embeddings, zeros for the ACM's alpha/beta), with one documented
//! exception: the final head convolution gets bias 1.0 so an untrained network predicts a finite,
//! non-zero inverse depth through its last ReLU. Every tensor is drawn from its own ChaCha8
//! stream seeded by (seed, key), so a weight does not change when the build order does.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::error::{Error, Result};

/// Key prefix of the depth network inside a full MonoFormer (PackNet-SfM) checkpoint.
pub const CHECKPOINT_PREFIX: &str = "model.depth_net.";

/// How a seeded weight is drawn.
#[derive(Debug, Clone, Copy)]
pub enum Init {
    /// Uniform in [-bound, bound].
    Uniform(f32),
    /// Normal with mean 0.
    Normal(f32),
    Const(f32),
}

impl Init {
    /// PyTorch's default for Conv/Linear weights and biases: bound 1/sqrt(fan_in).
    pub fn fan_in(fan_in: usize) -> Init {
        Init::Uniform(1.0 / (fan_in.max(1) as f32).sqrt())
    }
}

enum Source {
    Seeded(u64),
    /// Seeded, and every tensor handed out is kept (to export a checkpoint).
    Recording {
        seed: u64,
        tensors: Vec<(String, Vec<usize>, Vec<f32>)>,
    },
    Checkpoint {
        path: PathBuf,
        tensors: BTreeMap<String, (Vec<usize>, Vec<f32>)>,
    },
}

/// How the network's input was prepared in training: `(rgb / 255 - mean) / std` per channel.
/// It belongs to the weights (a network trained on ImageNet-normalised input sees a shifted
/// distribution without it), so it travels with them into the built model's metadata.
#[derive(Debug, Clone, PartialEq)]
pub struct InputNormalisation {
    pub mean: [f32; 3],
    pub std: [f32; 3],
    /// Where it was read from, for messages and the model's metadata.
    pub source: String,
}

impl Default for InputNormalisation {
    /// MonoFormer's own inference: RGB in [0, 1], no normalisation.
    fn default() -> Self {
        InputNormalisation { mean: [0.0; 3], std: [1.0; 3], source: "default".into() }
    }
}

/// Metadata keys of a safetensors file (and fields of its recipe) that carry the normalisation.
pub const MEAN_KEY: &str = "edge_depth.mean";
pub const STD_KEY: &str = "edge_depth.std";

fn parse_triple(text: &str) -> Option<[f32; 3]> {
    let v: Vec<f32> = text.split(',').map(|t| t.trim().parse().ok()).collect::<Option<_>>()?;
    <[f32; 3]>::try_from(v).ok().filter(|a| a.iter().all(|x| x.is_finite()))
}

/// The normalisation of a checkpoint: its own metadata (`edge_depth.mean` / `edge_depth.std`),
/// else its training recipe beside it (`<stem>.recipe.json`, field `input`), else the default.
fn normalisation_of(
    path: &Path,
    metadata: Option<&std::collections::HashMap<String, String>>,
) -> Result<InputNormalisation> {
    let bad = |where_: &Path, reason: String| Error::Safetensors { path: where_.into(), reason };
    if let Some(m) = metadata {
        match (m.get(MEAN_KEY), m.get(STD_KEY)) {
            (None, None) => {}
            (Some(mean), Some(std)) => {
                let (Some(mean), Some(std)) = (parse_triple(mean), parse_triple(std)) else {
                    return Err(bad(
                        path,
                        format!("metadata {MEAN_KEY}/{STD_KEY} are not three numbers each"),
                    ));
                };
                return checked(
                    InputNormalisation { mean, std, source: "safetensors metadata".into() },
                    path,
                );
            }
            _ => {
                return Err(bad(path, format!("metadata has only one of {MEAN_KEY} and {STD_KEY}")))
            }
        }
    }
    let recipe = path.with_extension("recipe.json");
    if !recipe.is_file() {
        return Ok(InputNormalisation::default());
    }
    let size = std::fs::metadata(&recipe)
        .map_err(|e| Error::Io { path: recipe.clone(), source: e })?
        .len();
    if size > MAX_RECIPE_BYTES {
        return Err(bad(&recipe, format!("{size} bytes: a recipe is at most {MAX_RECIPE_BYTES}")));
    }
    let text = std::fs::read(&recipe).map_err(|e| Error::Io { path: recipe.clone(), source: e })?;
    Ok(recipe_normalisation(&recipe, &text)?.unwrap_or_default())
}

/// A training recipe is a small JSON file; anything larger is refused before it is read.
pub const MAX_RECIPE_BYTES: u64 = 1 << 20;

/// The `input` field of a training recipe (`{"input": {"mean": [..3], "std": [..3]}}`), if it
/// has one; `recipe` names the file in errors.
pub fn recipe_normalisation(recipe: &Path, text: &[u8]) -> Result<Option<InputNormalisation>> {
    let bad = |reason: String| Error::Safetensors { path: recipe.into(), reason };
    let v: serde_json::Value =
        serde_json::from_slice(text).map_err(|e| bad(format!("not JSON: {e}")))?;
    let Some(input) = v.get("input") else { return Ok(None) };
    let triple = |key: &str| -> Option<[f32; 3]> {
        let a = input.get(key)?.as_array()?;
        let v: Vec<f32> = a.iter().map(|x| x.as_f64().map(|f| f as f32)).collect::<Option<_>>()?;
        <[f32; 3]>::try_from(v).ok()
    };
    let (Some(mean), Some(std)) = (triple("mean"), triple("std")) else {
        return Err(bad("field input needs mean and std, three numbers each".into()));
    };
    checked(InputNormalisation { mean, std, source: format!("{}", recipe.display()) }, recipe)
        .map(Some)
}

fn checked(n: InputNormalisation, path: &Path) -> Result<InputNormalisation> {
    if n.std.iter().any(|&s| !(s.is_finite() && s > 0.0)) || n.mean.iter().any(|m| !m.is_finite()) {
        return Err(Error::Safetensors {
            path: path.into(),
            reason: format!("input normalisation mean {:?} std {:?} is not usable", n.mean, n.std),
        });
    }
    Ok(n)
}

/// Hands out weights by checkpoint key and checks, at the end, that the checkpoint and the graph
/// agree exactly.
pub struct Weights {
    /// How inputs were prepared when these weights were trained.
    pub input: InputNormalisation,
    source: Source,
    requested: BTreeSet<String>,
    missing: Vec<String>,
    misshaped: Vec<String>,
}

/// Keys of the public checkpoint that forward() never reads: they are accepted and ignored.
fn unused_in_forward(key: &str) -> bool {
    key.ends_with("num_batches_tracked")
        || key.contains(".resConfUnit2.")
        || key.starts_with("refinenet.layer4.resConfUnit1.")
        || key.starts_with("pretrained.model.norm.")
        || key.starts_with("pretrained.model.head.")
        || key.starts_with("pretrained.model.fc_norm.")
        || key.starts_with("pretrained.model.pre_logits.")
}

/// Draws `n` values for `key` from its own ChaCha8 stream.
fn seeded(seed: u64, key: &str, n: usize, init: Init) -> Vec<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ fnv1a(key));
    match init {
        Init::Const(c) => vec![c; n],
        Init::Uniform(b) => (0..n).map(|_| rng.gen_range(-b..=b)).collect(),
        Init::Normal(std) => (0..n)
            .map(|_| {
                // Box-Muller; 1-u keeps the logarithm finite.
                let u1: f32 = 1.0 - rng.gen::<f32>();
                let u2: f32 = rng.gen();
                std * (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
            })
            .collect(),
    }
}

/// Writes tensors to a safetensors file (f32), each key prefixed with `prefix`.
pub fn write_safetensors(
    path: &Path,
    tensors: &[(String, Vec<usize>, Vec<f32>)],
    prefix: &str,
) -> Result<()> {
    write_safetensors_with_metadata(path, tensors, prefix, None)
}

/// [`write_safetensors`] with header metadata (e.g. [`MEAN_KEY`] / [`STD_KEY`]).
pub fn write_safetensors_with_metadata(
    path: &Path,
    tensors: &[(String, Vec<usize>, Vec<f32>)],
    prefix: &str,
    metadata: Option<std::collections::HashMap<String, String>>,
) -> Result<()> {
    let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = tensors
        .iter()
        .map(|(k, s, v)| {
            (format!("{prefix}{k}"), s.clone(), v.iter().flat_map(|x| x.to_le_bytes()).collect())
        })
        .collect();
    let views = bytes
        .iter()
        .map(|(k, s, b)| {
            safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), b)
                .map(|v| (k.clone(), v))
                .map_err(|e| Error::Safetensors { path: path.into(), reason: e.to_string() })
        })
        .collect::<Result<Vec<_>>>()?;
    let data = safetensors::tensor::serialize(views, &metadata)
        .map_err(|e| Error::Safetensors { path: path.into(), reason: e.to_string() })?;
    std::fs::write(path, data).map_err(|e| Error::Io { path: path.into(), source: e })
}

fn fnv1a(s: &str) -> u64 {
    let mut h: u64 = 0xcbf29ce484222325;
    for b in s.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x100000001b3);
    }
    h
}

impl Weights {
    pub fn seeded(seed: u64) -> Self {
        Weights {
            input: InputNormalisation::default(),
            source: Source::Seeded(seed),
            requested: BTreeSet::new(),
            missing: vec![],
            misshaped: vec![],
        }
    }

    /// Reads every tensor of a safetensors file as f32 (f32, f16, bf16 and f64 are accepted).
    pub fn from_safetensors(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| Error::Io { path: path.into(), source: e })?;
        Self::from_safetensors_bytes(path, &bytes)
    }

    /// [`Weights::from_safetensors`] on the file's bytes; `path` names it in errors and locates
    /// its recipe.
    pub fn from_safetensors_bytes(path: &Path, bytes: &[u8]) -> Result<Self> {
        let bad = |reason: String| Error::Safetensors { path: path.into(), reason };
        let st = safetensors::SafeTensors::deserialize(bytes).map_err(|e| bad(e.to_string()))?;
        let (_, header) =
            safetensors::SafeTensors::read_metadata(bytes).map_err(|e| bad(e.to_string()))?;
        let input = normalisation_of(path, header.metadata().as_ref())?;
        let mut tensors = BTreeMap::new();
        for (name, view) in st.tensors() {
            let data = view.data();
            use safetensors::Dtype;
            let values: Vec<f32> = match view.dtype() {
                Dtype::F32 => data
                    .chunks_exact(4)
                    .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                    .collect(),
                Dtype::F16 => data
                    .chunks_exact(2)
                    .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
                    .collect(),
                Dtype::BF16 => data
                    .chunks_exact(2)
                    .map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32())
                    .collect(),
                Dtype::F64 => data
                    .chunks_exact(8)
                    .map(|c| {
                        f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]) as f32
                    })
                    .collect(),
                // Integer bookkeeping tensors (num_batches_tracked) carry no weights.
                _ if name.ends_with("num_batches_tracked") => continue,
                other => {
                    return Err(bad(format!(
                        "tensor {name} has dtype {other:?}, expected a float type"
                    )))
                }
            };
            let key = name.strip_prefix(CHECKPOINT_PREFIX).unwrap_or(&name).to_string();
            tensors.insert(key, (view.shape().to_vec(), values));
        }
        Ok(Weights {
            input,
            source: Source::Checkpoint { path: path.into(), tensors },
            requested: BTreeSet::new(),
            missing: vec![],
            misshaped: vec![],
        })
    }

    /// Seeded weights that are also kept, so the builder's exact checkpoint can be written out.
    pub fn recording(seed: u64) -> Self {
        Weights {
            input: InputNormalisation::default(),
            source: Source::Recording { seed, tensors: vec![] },
            requested: BTreeSet::new(),
            missing: vec![],
            misshaped: vec![],
        }
    }

    /// The tensors handed out so far, in build order (only for [`Weights::recording`]).
    pub fn into_recorded(self) -> Vec<(String, Vec<usize>, Vec<f32>)> {
        match self.source {
            Source::Recording { tensors, .. } => tensors,
            _ => vec![],
        }
    }

    pub fn is_seeded(&self) -> bool {
        matches!(self.source, Source::Seeded(_) | Source::Recording { .. })
    }

    /// The tensor stored under `key` with `shape`. Problems are recorded, not raised, so that
    /// `finish` can list them all; a placeholder of zeros keeps the build going meanwhile.
    pub fn take(&mut self, key: &str, shape: &[usize], init: Init) -> Vec<f32> {
        self.requested.insert(key.to_string());
        let n: usize = shape.iter().product();
        match &mut self.source {
            Source::Recording { seed, tensors } => {
                let v = seeded(*seed, key, n, init);
                tensors.push((key.to_string(), shape.to_vec(), v.clone()));
                v
            }
            Source::Seeded(seed) => seeded(*seed, key, n, init),
            Source::Checkpoint { tensors, .. } => match tensors.remove(key) {
                None => {
                    self.missing.push(format!("{key} {shape:?}"));
                    vec![0.0; n]
                }
                Some((got, values)) => {
                    // A 1-element tensor may be stored as a scalar or with any all-ones shape.
                    let same = got == shape || (got.iter().product::<usize>() == n && n == 1);
                    if !same {
                        self.misshaped
                            .push(format!("{key}: checkpoint {got:?}, graph needs {shape:?}"));
                        vec![0.0; n]
                    } else {
                        values
                    }
                }
            },
        }
    }

    /// Fails with one message listing every missing, unexpected and mis-shaped key.
    pub fn finish(&mut self, config: &str) -> Result<()> {
        let Source::Checkpoint { path, tensors } = &mut self.source else { return Ok(()) };
        let path = path.clone();
        let unexpected: Vec<String> =
            std::mem::take(tensors).into_keys().filter(|k| !unused_in_forward(k)).collect();
        if self.missing.is_empty() && self.misshaped.is_empty() && unexpected.is_empty() {
            return Ok(());
        }
        let mut details = String::new();
        let mut section = |title: &str, items: &[String]| {
            if !items.is_empty() {
                details.push_str(&format!("  {} {title}:\n", items.len()));
                for it in items.iter().take(50) {
                    details.push_str(&format!("    {it}\n"));
                }
                if items.len() > 50 {
                    details.push_str(&format!("    ... and {} more\n", items.len() - 50));
                }
            }
        };
        section("missing keys", &self.missing);
        section("unexpected keys", &unexpected);
        section("mis-shaped keys", &self.misshaped);
        Err(Error::WeightMismatch {
            path,
            config: config.into(),
            details: details.trim_end().into(),
        })
    }
}
