//! MonoFormer (Bae, Moon, Im, AAAI 2023), assembled as in the public `monoformer.py`:
//! encoder -> four levels -> per level `x_rn = ReLU(layerN_rn(x) + x + ACM(x))` -> 1x1
//! `conv_layer` -> fusion decoder from deep to shallow -> head.

use crate::blocks::reassemble::Resample;
use crate::blocks::{acm, fusion, head, reassemble, resnet, vit};
use crate::config::{Config, Encoder};
use crate::graph::Value;
use crate::layers::{Builder, Pads};

/// Seeded values for gates that PyTorch initialises to zero (see `weights.rs`).
const SEEDED_ATTENTION_GATE: f32 = 0.5;
const SEEDED_GCT_GAMMA_STD: f32 = 0.5;

/// The four encoder levels at 1/4, 1/8, 1/16 and 1/32 of the input.
fn encoder_levels(b: &mut Builder, cfg: &Config, image: &Value) -> [Value; 4] {
    let (gh, gw) = (cfg.height / 16, cfg.width / 16);
    let p = "pretrained";
    let m = "pretrained.model";
    let (level1, level2, mut x) = match &cfg.encoder {
        Encoder::Hybrid { stem_width, stage_widths, stage_depths, group_norm_groups } => {
            let bb = format!("{m}.patch_embed.backbone");
            let g = *group_norm_groups;
            let before = b.g.counts.parameters;
            let y = resnet::stem(b, &format!("{bb}.stem"), image, *stem_width, g);
            let s0 = resnet::stage(
                b,
                &format!("{bb}.stages.0"),
                &y,
                stage_widths[0],
                stage_depths[0],
                1,
                g,
            );
            let s1 = resnet::stage(
                b,
                &format!("{bb}.stages.1"),
                &s0,
                stage_widths[1],
                stage_depths[1],
                2,
                g,
            );
            let s2 = resnet::stage(
                b,
                &format!("{bb}.stages.2"),
                &s1,
                stage_widths[2],
                stage_depths[2],
                2,
                g,
            );
            b.g.counts.resnet_parameters = b.g.counts.parameters - before;
            let proj = b.conv(
                &format!("{m}.patch_embed.proj"),
                &s2,
                cfg.vit_width,
                1,
                1,
                Pads::sym(0),
                true,
            );
            let tokens = vit::tokens(b, m, &proj, cfg.pos_grid);
            (Some(s0), Some(s1), tokens)
        }
        Encoder::Vit { patch } => {
            let proj = b.conv(
                &format!("{m}.patch_embed.proj"),
                image,
                cfg.vit_width,
                *patch,
                *patch,
                Pads::sym(0),
                true,
            );
            (None, None, vit::tokens(b, m, &proj, cfg.pos_grid))
        }
    };
    // Every block output up to the deepest hook (names and shapes only).
    let mut blocks = Vec::new();
    for i in 0..=cfg.hooks.into_iter().max().unwrap_or(0) {
        x = vit::block(b, &format!("{m}.blocks.{i}"), &x, cfg.vit_heads, cfg.vit_mlp);
        blocks.push(x.clone());
    }
    let tap = |hook: usize| blocks[hook].clone();
    let lw = cfg.level_widths;
    let (l1, l2) = match (level1, level2) {
        (Some(a), Some(c)) => (a, c),
        _ => (
            reassemble::reassemble(
                b,
                &format!("{p}.act_postprocess1"),
                &tap(cfg.hooks[0]),
                gh,
                gw,
                lw[0],
                Resample::Up(4),
            ),
            reassemble::reassemble(
                b,
                &format!("{p}.act_postprocess2"),
                &tap(cfg.hooks[1]),
                gh,
                gw,
                lw[1],
                Resample::Up(2),
            ),
        ),
    };
    let l3 = reassemble::reassemble(
        b,
        &format!("{p}.act_postprocess3"),
        &tap(cfg.hooks[2]),
        gh,
        gw,
        lw[2],
        Resample::Keep,
    );
    let l4 = reassemble::reassemble(
        b,
        &format!("{p}.act_postprocess4"),
        &tap(cfg.hooks[3]),
        gh,
        gw,
        lw[3],
        Resample::Down,
    );
    [l1, l2, l3, l4]
}

/// Builds the whole network on `b`; returns the inverse-depth output [1, 1, H, W].
pub fn build(b: &mut Builder, cfg: &Config) -> Value {
    let image = b.g.input("image", &[1, 3, cfg.height, cfg.width]);
    let levels = encoder_levels(b, cfg, &image);
    let mut fused_in = Vec::new();
    for (i, x) in levels.iter().enumerate() {
        let k = i + 1;
        let c = x.shape[1];
        let rn = b.conv(&format!("scratch.layer{k}_rn"), x, c, 3, 1, Pads::sym(1), false);
        let da = acm::dual_attention(b, &format!("DA.layer{k}"), x, SEEDED_ATTENTION_GATE);
        let sum = b.add(&format!("level{k}.residual"), &rn, x);
        let sum = b.add(&format!("level{k}.attention"), &sum, &da);
        let act = b.relu(&format!("level{k}.relu"), &sum);
        fused_in.push(b.conv(
            &format!("conv_layer.layer{k}"),
            &act,
            cfg.fusion_widths[i],
            1,
            1,
            Pads::sym(0),
            true,
        ));
    }
    // The deepest fusion block has no path from below; each one above takes the one before.
    let mut path = fusion::fusion_block(
        b,
        "refinenet.layer4",
        None,
        &fused_in[3],
        cfg.fusion_out(3),
        SEEDED_GCT_GAMMA_STD,
    );
    for i in (0..3).rev() {
        let prefix = format!("refinenet.layer{}", i + 1);
        path = fusion::fusion_block(
            b,
            &prefix,
            Some(&path),
            &fused_in[i],
            cfg.fusion_out(i),
            SEEDED_GCT_GAMMA_STD,
        );
    }
    let out = head::head(b, "scratch.output_conv", &path, cfg.head_width);
    // Give the output a stable name.
    let out = b.g.node("Identity", "inv_depth", &[&out.name], vec![], out.shape.clone());
    b.g.output(&out);
    out
}
