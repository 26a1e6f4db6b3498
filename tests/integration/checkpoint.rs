//! Loading weights from a safetensors checkpoint keyed by the official MonoFormer names.

use edge_depth_models::{self as models, weights, Config, Weights};

fn tiny_checkpoint() -> Vec<(String, Vec<usize>, Vec<f32>)> {
    models::build(&Config::tiny(), Weights::recording(3), "seed:3").unwrap().recorded
}

#[test]
fn checkpoint_round_trip_gives_the_same_graph() {
    let dir = tempfile::tempdir().unwrap();
    let tensors = tiny_checkpoint();
    assert!(tensors.iter().any(|(k, _, _)| k == "pretrained.model.blocks.0.attn.qkv.weight"));
    assert!(tensors.iter().any(|(k, _, _)| k == "DA.layer1.pam.conv_b.weight"));
    assert!(tensors.iter().any(|(k, _, _)| k == "refinenet.layer1.gct.alpha"));
    // With the full checkpoint prefix, and without.
    for prefix in [weights::CHECKPOINT_PREFIX, ""] {
        let path = dir.path().join(format!("ckpt{}.safetensors", prefix.len()));
        weights::write_safetensors(&path, &tensors, prefix).unwrap();
        let from_file =
            models::build(&Config::tiny(), Weights::from_safetensors(&path).unwrap(), "x").unwrap();
        let seeded = models::build(&Config::tiny(), Weights::seeded(3), "x").unwrap();
        assert_eq!(
            models::encode(&from_file.model),
            models::encode(&seeded.model),
            "prefix {prefix:?}"
        );
    }
}

#[test]
fn mismatched_checkpoint_lists_every_bad_key() {
    let dir = tempfile::tempdir().unwrap();
    let mut tensors = tiny_checkpoint();
    tensors.retain(|(k, _, _)| k != "scratch.layer2_rn.weight");
    for (k, s, v) in tensors.iter_mut() {
        if k == "pretrained.model.patch_embed.proj.bias" {
            s[0] += 1;
            v.push(0.0);
        }
    }
    tensors.push(("some.unknown.weight".into(), vec![2], vec![0.0, 1.0]));
    // Keys the public checkpoint has but forward() never uses are accepted.
    tensors.push(("refinenet.layer1.resConfUnit2.conv1.bias".into(), vec![1], vec![0.0]));
    let path = dir.path().join("bad.safetensors");
    weights::write_safetensors(&path, &tensors, weights::CHECKPOINT_PREFIX).unwrap();
    let err = models::build(&Config::tiny(), Weights::from_safetensors(&path).unwrap(), "x")
        .err()
        .expect("mismatch must fail");
    let msg = err.to_string();
    assert!(msg.contains("bad.safetensors"), "{msg}");
    assert!(msg.contains("scratch.layer2_rn.weight"), "missing key not listed: {msg}");
    assert!(msg.contains("some.unknown.weight"), "unexpected key not listed: {msg}");
    assert!(
        msg.contains("pretrained.model.patch_embed.proj.bias"),
        "mis-shaped key not listed: {msg}"
    );
    assert!(!msg.contains("resConfUnit2"), "unused-in-forward keys must be accepted: {msg}");
}

#[test]
fn garbage_checkpoint_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("junk.safetensors");
    std::fs::write(&path, b"definitely not safetensors").unwrap();
    let err = Weights::from_safetensors(&path).err().expect("must fail");
    assert!(err.to_string().contains("junk.safetensors"), "{err}");
}

#[test]
fn the_input_normalisation_travels_from_the_weights_into_the_model_and_the_session() {
    use edge_depth_runtime::session::{Session, SessionOptions};
    let dir = tempfile::tempdir().unwrap();
    let tensors = tiny_checkpoint();
    let meta = |m: &models::BuiltModel, key: &str| {
        m.model.metadata_props.iter().find(|p| p.key == key).map(|p| p.value.clone()).unwrap()
    };
    let build = |path: &std::path::Path| {
        Weights::from_safetensors(path).map(|w| models::build(&Config::tiny(), w, "x").unwrap())
    };
    // In the file's own metadata (what models/train/train.py writes).
    let with_meta = dir.path().join("trained.safetensors");
    let imagenet = std::collections::HashMap::from([
        (weights::MEAN_KEY.to_string(), "0.485,0.456,0.406".to_string()),
        (weights::STD_KEY.to_string(), "0.229, 0.224, 0.225".to_string()),
    ]);
    weights::write_safetensors_with_metadata(&with_meta, &tensors, "", Some(imagenet)).unwrap();
    let built = build(&with_meta).unwrap();
    assert_eq!(meta(&built, "edge_depth.mean"), "0.485,0.456,0.406");
    assert_eq!(meta(&built, "edge_depth.std"), "0.229,0.224,0.225");
    let onnx = dir.path().join("trained.onnx");
    std::fs::write(&onnx, models::encode(&built.model)).unwrap();
    let session = Session::load(&onnx, &SessionOptions::default()).unwrap();
    assert_eq!(session.preprocess.mean, [0.485, 0.456, 0.406]);
    assert_eq!(session.preprocess.std, [0.229, 0.224, 0.225]);

    // In the training recipe beside the file (the shipped model: models/weights/tiny.recipe.json).
    let plain = dir.path().join("plain.safetensors");
    weights::write_safetensors(&plain, &tensors, "").unwrap();
    assert_eq!(
        meta(&build(&plain).unwrap(), "edge_depth.mean"),
        "0,0,0",
        "MonoFormer's own default"
    );
    let recipe = dir.path().join("plain.recipe.json");
    std::fs::write(&recipe, r#"{"input": {"mean": [0.5, 0.5, 0.5], "std": [0.25, 0.5, 1.0]}}"#)
        .unwrap();
    let built = build(&plain).unwrap();
    assert_eq!(meta(&built, "edge_depth.mean"), "0.5,0.5,0.5");
    assert_eq!(meta(&built, "edge_depth.std"), "0.25,0.5,1");

    // Broken descriptions are errors naming the file, never a silent default.
    std::fs::write(&recipe, r#"{"input": {"mean": [0.5, 0.5]}}"#).unwrap();
    let err = build(&plain).err().unwrap().to_string();
    assert!(err.contains("plain.recipe.json") && err.contains("mean and std"), "{err}");
    std::fs::write(&recipe, r#"{"input": {"mean": [0, 0, 0], "std": [1, 0, 1]}}"#).unwrap();
    let err = build(&plain).err().unwrap().to_string();
    assert!(err.contains("plain.recipe.json") && err.contains("not usable"), "{err}");
    let big = format!(
        "{{\"input\": {{\"mean\": [0, 0, 0], \"std\": [1, 1, 1]}}, \"pad\": \"{}\"}}",
        "x".repeat(1 << 20)
    );
    std::fs::write(&recipe, big).unwrap();
    let err = build(&plain).err().unwrap().to_string();
    assert!(err.contains("plain.recipe.json") && err.contains("a recipe is at most"), "{err}");
    let half = dir.path().join("half.safetensors");
    let only_mean =
        std::collections::HashMap::from([(weights::MEAN_KEY.to_string(), "0,0,0".to_string())]);
    weights::write_safetensors_with_metadata(&half, &tensors, "", Some(only_mean)).unwrap();
    let err = build(&half).err().unwrap().to_string();
    assert!(err.contains("half.safetensors") && err.contains("only one of"), "{err}");
}
