//! Parity of pwm's transformer with Hugging Face transformers' `PhiForCausalLM` (qk-layernorm,
//! partial rotary), through the `pwm logits` tool, for the HF, Show-o and pwm-checkpoint layouts,
//! with and without a 4-D block mask (bool and additive). Also checks that a model saved by pwm
//! (`save_hf`) loads in transformers and gives the same logits.
//!
//! The reference data comes from `tests/python/phi_parity.py` run with the project venv's Python
//! (`<crate>/.venv/bin/python`, or `$PWM_PYTHON`). When that Python or its `transformers` is
//! missing the test prints why and passes without checking anything.

use pwm::io::safetensors::load_all;
use pwm::model::{load_phi, logits_tool, save_hf, CheckpointLayout, LoadOptions, ModelDir};
use std::path::{Path, PathBuf};
use std::process::Command;
use tch::Tensor;

/// Max |a − b| / max |b|: the error relative to the scale of the reference logits.
fn max_rel(a: &Tensor, b: &Tensor) -> f64 {
    assert_eq!(a.size(), b.size());
    let diff = (a - b).abs().max().double_value(&[]);
    diff / b.abs().max().double_value(&[])
}

fn python() -> Option<PathBuf> {
    let candidates = [std::env::var_os("PWM_PYTHON").map(PathBuf::from), Some(Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python"))];
    let py = candidates.into_iter().flatten().find(|p| p.is_file());
    let Some(py) = py else {
        eprintln!("SKIPPED phi_parity: no venv python at <crate>/.venv/bin/python and PWM_PYTHON unset");
        return None;
    };
    let ok = Command::new(&py).args(["-c", "import torch, transformers, safetensors"]).status().map(|s| s.success()).unwrap_or(false);
    if !ok {
        eprintln!("SKIPPED phi_parity: {} cannot import torch, transformers and safetensors", py.display());
        return None;
    }
    Some(py)
}

fn script() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/phi_parity.py")
}

fn run(py: &Path, args: &[&str]) {
    let out = Command::new(py).arg(script()).args(args).output().expect("running phi_parity.py");
    assert!(out.status.success(), "phi_parity.py {args:?} failed:\n{}\n{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    eprintln!("phi_parity.py {}: {}", args[0], String::from_utf8_lossy(&out.stdout).trim());
}

/// Runs `pwm logits` on `model` and returns the error against `reference`.
fn check(work: &Path, model: &Path, mask: Option<&str>, reference: &Tensor, what: &str) -> f64 {
    let out = work.join(format!("{what}.safetensors"));
    let mask_path = mask.map(|m| work.join(m));
    logits_tool(model, &work.join("ids.safetensors"), &out, mask_path.as_deref()).unwrap_or_else(|e| panic!("{what}: {e:#}"));
    let got = load_all(&out).unwrap().into_iter().find(|(k, _)| k == "logits").expect("logits written").1;
    assert_eq!(got.kind(), tch::Kind::Float);
    let err = max_rel(&got, reference);
    eprintln!("{what:<32} max rel err {err:.3e}");
    assert!(err < 1e-4, "{what}: max relative error {err:e} >= 1e-4");
    err
}

#[test]
fn phi_matches_transformers() {
    let Some(py) = python() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let work = tmp.path();
    run(&py, &["make", work.to_str().unwrap()]);
    let refs: std::collections::HashMap<String, Tensor> = load_all(&work.join("ref.safetensors")).unwrap().into_iter().collect();
    let (causal, masked) = (&refs["logits_causal"], &refs["logits_masked"]);

    let hf = work.join("hf");
    let showo = work.join("showo");
    assert_eq!(ModelDir::open(&hf).unwrap().layout, CheckpointLayout::HuggingFace);
    let s = ModelDir::open(&showo).unwrap();
    assert_eq!((s.layout, s.prefix.as_str()), (CheckpointLayout::ShowO, "showo."));
    // Inferred from the Show-o weights: the architecture equals the HF config.json (positions and
    // init std cannot be inferred and take Phi-1.5's 2048 / 0.02).
    let h = ModelDir::open(&hf).unwrap().config;
    let inferred = pwm::model::PhiConfig { max_position_embeddings: h.max_position_embeddings, initializer_range: h.initializer_range, ..s.config.clone() };
    assert_eq!(inferred, h, "architecture inferred from Show-o weights");

    for (dir, name) in [(&hf, "hf"), (&showo, "showo")] {
        check(work, dir, None, causal, &format!("{name} causal"));
        check(work, dir, Some("mask_bool.safetensors"), masked, &format!("{name} bool mask"));
        check(work, dir, Some("mask_additive.safetensors"), masked, &format!("{name} additive mask"));
    }

    // A pwm checkpoint directory: manifest.json + model.safetensors (HF names) + model_config.json.
    let loaded = load_phi(&showo, &LoadOptions::default()).unwrap();
    let ckpt = work.join("step-00000001");
    std::fs::create_dir_all(&ckpt).unwrap();
    std::fs::write(ckpt.join("model_config.json"), serde_json::to_string(&loaded.config).unwrap()).unwrap();
    std::fs::copy(hf.join("model.safetensors"), ckpt.join("model.safetensors")).unwrap();
    write_sealed_manifest(&ckpt, &["model.safetensors", "model_config.json"]);
    assert_eq!(ModelDir::open(&ckpt).unwrap().layout, CheckpointLayout::Pwm);
    check(work, &ckpt, Some("mask_bool.safetensors"), masked, "pwm checkpoint bool mask");

    // pwm -> HF: what save_hf writes loads in transformers with the same logits.
    let resaved = work.join("resaved");
    save_hf(&resaved, &loaded.config, &loaded.vs).unwrap();
    let out = work.join("transformers_on_resaved.safetensors");
    run(&py, &["logits", resaved.to_str().unwrap(), work.join("ids.safetensors").to_str().unwrap(), out.to_str().unwrap()]);
    let back = load_all(&out).unwrap().into_iter().find(|(k, _)| k == "logits").expect("logits").1;
    let err = max_rel(&back, causal);
    eprintln!("{:<32} max rel err {err:.3e}", "transformers on pwm save_hf");
    assert!(err < 1e-6, "transformers on pwm-saved weights: {err:e}");
}

/// A manifest as pwm's store writes it, listing `files` with their sizes and checksums: the
/// model loader verifies every file it reads against it.
fn write_sealed_manifest(dir: &Path, files: &[&str]) {
    use pwm::checkpoint::{FileEntry, Manifest};
    let files = files
        .iter()
        .map(|name| {
            let bytes = std::fs::read(dir.join(name)).unwrap();
            (name.to_string(), FileEntry { bytes: bytes.len() as u64, crc32c: crc32c::crc32c(&bytes), rank: 0 })
        })
        .collect();
    let mut m = Manifest {
        format: "pwm-checkpoint".into(),
        version: 1,
        step: 1,
        world_size: 1,
        code_version: "test".into(),
        created_unix: 0.0,
        trainer: serde_json::Value::Null,
        config: String::new(),
        files,
        tensors: Default::default(),
        ranks: vec![],
        manifest_crc32c: None,
    };
    m.seal();
    std::fs::write(dir.join("manifest.json"), serde_json::to_vec(&m).unwrap()).unwrap();
}
