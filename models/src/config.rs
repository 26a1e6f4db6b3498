//! MonoFormer configurations as serde structs with named presets.
//!
//! `hybrid` and `vit` are the two encoders of the paper (Bae et al., AAAI 2023, Sec. 3) with the
//! widths of the public code; `tiny` keeps every block of `hybrid` but narrow and shallow, for
//! tests and small boards.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// The encoder in front of the ViT blocks.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Encoder {
    /// DPT-hybrid: ResNetV2 (StdConv + GroupNorm) stem and stages, the 1/16 map projected to
    /// tokens by a 1x1 conv. Levels 1 and 2 are ResNet stages 0 and 1.
    Hybrid {
        stem_width: usize,
        /// Output channels of the three stages (bottleneck ratio 1/4 inside).
        stage_widths: [usize; 3],
        stage_depths: [usize; 3],
        group_norm_groups: usize,
    },
    /// Plain ViT: 16x16 patch embedding; all four levels come from hooked blocks and are
    /// reassembled by 1x1 convs plus transposed convs (x4, x2), identity, and a stride-2 conv.
    Vit { patch: usize },
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Config {
    pub name: String,
    pub encoder: Encoder,
    /// Default input size (width, height); both must be multiples of 32.
    pub width: usize,
    pub height: usize,
    pub vit_width: usize,
    pub vit_depth: usize,
    pub vit_heads: usize,
    pub vit_mlp: usize,
    /// Side of the square grid the position embedding was trained on (24 for 384x384 / 16).
    pub pos_grid: usize,
    /// ViT blocks whose outputs feed levels 3 and 4 (and 1, 2 for the plain ViT).
    pub hooks: [usize; 4],
    /// Channels of the four levels after reassembly (what ACM and `layerN_rn` see).
    pub level_widths: [usize; 4],
    /// Channels after `conv_layer.layerN` (the fusion decoder's widths).
    pub fusion_widths: [usize; 4],
    /// Width of the head's middle convolution output (32 in the public code).
    pub head_width: usize,
}

impl Config {
    /// MonoFormer-Hybrid: `vitb_rn50_384` with hooks 0, 1, 8, 11 (public code, monoformer.py).
    pub fn hybrid() -> Self {
        Config {
            name: "hybrid".into(),
            encoder: Encoder::Hybrid {
                stem_width: 64,
                stage_widths: [256, 512, 1024],
                stage_depths: [3, 4, 9],
                group_norm_groups: 32,
            },
            width: 640,
            height: 192,
            vit_width: 768,
            vit_depth: 12,
            vit_heads: 12,
            vit_mlp: 3072,
            pos_grid: 24,
            hooks: [0, 1, 8, 11],
            level_widths: [256, 512, 768, 768],
            fusion_widths: [256, 512, 1024, 2048],
            head_width: 32,
        }
    }

    /// MonoFormer-ViT: `vitb16_384` with hooks 2, 5, 8, 11.
    pub fn vit() -> Self {
        Config {
            name: "vit".into(),
            encoder: Encoder::Vit { patch: 16 },
            level_widths: [96, 192, 384, 768],
            hooks: [2, 5, 8, 11],
            ..Config::hybrid()
        }
    }

    /// The hybrid graph, narrow and shallow: about 2M parameters, for tests and small boards.
    pub fn tiny() -> Self {
        Config {
            name: "tiny".into(),
            encoder: Encoder::Hybrid {
                stem_width: 16,
                stage_widths: [32, 64, 128],
                stage_depths: [1, 1, 1],
                group_norm_groups: 8,
            },
            width: 320,
            height: 96,
            vit_width: 128,
            vit_depth: 4,
            vit_heads: 4,
            vit_mlp: 512,
            pos_grid: 8,
            hooks: [0, 1, 1, 3],
            level_widths: [32, 64, 128, 128],
            fusion_widths: [32, 64, 128, 256],
            head_width: 8,
        }
    }

    pub fn preset(name: &str) -> Result<Self> {
        match name {
            "hybrid" => Ok(Self::hybrid()),
            "vit" => Ok(Self::vit()),
            "tiny" => Ok(Self::tiny()),
            other => Err(Error::Config(format!(
                "unknown configuration {other:?} (known: hybrid, vit, tiny)"
            ))),
        }
    }

    pub fn with_size(mut self, width: usize, height: usize) -> Self {
        self.width = width;
        self.height = height;
        self
    }

    /// Checks the invariants the graph relies on.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::Config(m));
        if self.width == 0
            || self.height == 0
            || !self.width.is_multiple_of(32)
            || !self.height.is_multiple_of(32)
        {
            return bad(format!(
                "input size {}x{} must be a non-zero multiple of 32 in both axes (level 4 is 1/32)",
                self.width, self.height
            ));
        }
        if !self.vit_width.is_multiple_of(self.vit_heads) {
            return bad(format!(
                "vit_width {} not divisible by {} heads",
                self.vit_width, self.vit_heads
            ));
        }
        if self.hooks.iter().any(|&h| h >= self.vit_depth) {
            return bad(format!("hooks {:?} beyond {} ViT blocks", self.hooks, self.vit_depth));
        }
        for (i, &c) in self.level_widths.iter().enumerate() {
            // ACM works at C/4 channels and the position attention at (C/4)/8.
            if c % 32 != 0 {
                return bad(format!(
                    "level {} width {c} must be a multiple of 32 (ACM uses C/4 and C/32)",
                    i + 1
                ));
            }
        }
        for level in 1..4 {
            if self.fusion_out(level) != self.fusion_widths[level - 1] {
                return bad(format!(
                    "fusion block {} outputs {} channels but level {} has {}",
                    level + 1,
                    self.fusion_out(level),
                    level,
                    self.fusion_widths[level - 1]
                ));
            }
        }
        if let Encoder::Hybrid { stage_widths, group_norm_groups, stem_width, .. } = &self.encoder {
            for &w in stage_widths.iter().chain([stem_width]) {
                if (w / 4) % group_norm_groups != 0 && w % group_norm_groups != 0 {
                    return bad(format!("width {w} not divisible into {group_norm_groups} groups"));
                }
            }
            if self.level_widths[0] != stage_widths[0] || self.level_widths[1] != stage_widths[1] {
                return bad(
                    "hybrid levels 1-2 are ResNet stages 0-1: level_widths must match stage_widths"
                        .into(),
                );
            }
        }
        Ok(())
    }

    /// Output channels of fusion block `level` (0-based): the public code halves the width when
    /// it exceeds 256, the width of its shallowest level; we keep that rule relative to level 1.
    pub fn fusion_out(&self, level: usize) -> usize {
        let c = self.fusion_widths[level];
        if c > self.fusion_widths[0] {
            c / 2
        } else {
            c
        }
    }
}
