//! Cross-language parity of the LPIPS-VGG16 perceptual loss: random weights written by
//! `tests/python/lpips_parity.py` in the torchvision + LPIPS layout, loaded through the loss
//! config, must give the same per-sample distances (relative error ≤ 1e-4).
//!
//! Python: `$PWM_PYTHON` if set, else `<crate>/.venv/bin/python`.
use std::path::{Path, PathBuf};
use std::process::Command;

use pwm::image_tokenizer::perceptual::Lpips;
use tch::{Device, Kind, Tensor};

fn python() -> PathBuf {
    std::env::var_os("PWM_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python"))
}

#[test]
fn lpips_matches_pytorch() {
    let dir = tempfile::tempdir().unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/lpips_parity.py");
    let py = python();
    let out = Command::new(&py)
        .arg(&script)
        .args(["--widths", "4,8,8,16,16", "--size", "32", "--out"])
        .arg(dir.path())
        .output()
        .unwrap_or_else(|e| panic!("cannot run {} (set PWM_PYTHON to a python with torch): {e}", py.display()));
    assert!(out.status.success(), "lpips script failed:\n{}", String::from_utf8_lossy(&out.stderr));
    let net = Lpips::load(&dir.path().join("lpips.safetensors"), &[4, 8, 8, 16, 16], Device::Cpu).unwrap();
    let io: std::collections::HashMap<String, Tensor> =
        Tensor::read_safetensors(dir.path().join("lpips_io.safetensors")).unwrap().into_iter().collect();
    let d = net.forward(&io["x"], &io["y"]).unwrap().to_kind(Kind::Double);
    let want = io["d"].to_kind(Kind::Double);
    let rel = (&d - &want).abs().max().double_value(&[]) / want.abs().max().double_value(&[]);
    assert!(rel <= 1e-4, "LPIPS relative error {rel:e}: {d:?} vs {want:?}");
}
