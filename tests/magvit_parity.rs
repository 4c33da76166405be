//! Cross-language parity of the tokenizer: a small random MAGVIT-v2 (Q_h) and PWM low-resolution
//! branch (Q_l) built in PyTorch by `tests/python/magvit_parity.py`, loaded into pwm from the
//! PyTorch-layout safetensors files, must give the same latents, features and reconstructions
//! (relative error ≤ 1e-4 in the max norm) and exactly the same code indices.
//!
//! Python: `$PWM_PYTHON` if set, else `<crate>/.venv/bin/python` (the project venv with torch).
use std::path::{Path, PathBuf};
use std::process::Command;

use pwm::image_tokenizer::{ContextTokenizer, DecoderContext, EncoderContext, LfqConfig, LowResConfig, MagvitConfig, TokenizerConfig};
use tch::{Device, Kind, Tensor};

fn python() -> PathBuf {
    std::env::var_os("PWM_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python"))
}

/// A config with several blocks per level (channel changes, shortcut convs) and distinct
/// encoder/decoder depths, so that any indexing mistake shows; Q_l has a different bit count.
fn parity_config() -> TokenizerConfig {
    let high = MagvitConfig {
        image_size: [32, 48],
        base_channels: 8,
        image_channels: 3,
        encoder_channel_mult: vec![1, 2, 2],
        encoder_res_blocks: vec![2, 1, 2],
        decoder_channel_mult: vec![1, 1, 2],
        decoder_res_blocks: vec![1, 2, 1],
        latent_channels: 6,
        norm_groups: 4,
        norm_eps: 1e-6,
        dropout: 0.0,
        lfq: LfqConfig::default(),
    };
    let arch = MagvitConfig {
        image_size: [16, 24],
        encoder_res_blocks: vec![1, 2, 1],
        decoder_res_blocks: vec![2, 1, 1],
        latent_channels: 5,
        ..high.clone()
    };
    let low = LowResConfig { arch, patch_size: 2, mlp_hidden: 16, mlp_dropout: 0.005, context_frames: 2, ..LowResConfig::default() };
    TokenizerConfig { high, low, train_high: false }
}

fn get(io: &[(String, Tensor)], name: &str) -> Tensor {
    io.iter().find(|(k, _)| k == name).unwrap_or_else(|| panic!("io.safetensors has no {name}")).1.shallow_clone()
}

fn assert_close(what: &str, got: &Tensor, want: &Tensor) {
    assert_eq!(got.size(), want.size(), "{what}: shape");
    let got = got.to_kind(Kind::Double);
    let want = want.to_kind(Kind::Double);
    let err = (&got - &want).abs().max().double_value(&[]);
    let scale = want.abs().max().double_value(&[]).max(1e-12);
    assert!(err / scale <= 1e-4, "{what}: max error {err:e}, relative {:e}", err / scale);
}

#[test]
fn magvit_and_low_branch_match_pytorch() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = parity_config();
    let cfg_path = dir.path().join("config.json");
    std::fs::write(&cfg_path, serde_json::to_string(&cfg).unwrap()).unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/magvit_parity.py");
    let py = python();
    let out = Command::new(&py)
        .arg(&script)
        .arg("--config")
        .arg(&cfg_path)
        .arg("--out")
        .arg(dir.path())
        .output()
        .unwrap_or_else(|e| panic!("cannot run {} (set PWM_PYTHON to a python with torch): {e}", py.display()));
    assert!(out.status.success(), "parity script failed:\n{}", String::from_utf8_lossy(&out.stderr));

    let mut tok = ContextTokenizer::new(&cfg, Device::Cpu).unwrap();
    let rep = tok.load_high(&dir.path().join("magvit.safetensors"), "").unwrap();
    assert_eq!(rep.ignored, vec!["quantize.embedding".to_string(), "quantize.power_vals".to_string()]);
    tok.load_low(&dir.path().join("pwm.safetensors"), "").unwrap();
    let io = Tensor::read_safetensors(dir.path().join("io.safetensors")).unwrap();

    // Q_h: encoder latent, codes, LFQ losses, features, decoder from codes.
    let enc = tch::no_grad(|| tok.high.encode(&get(&io, "ctx_img"), false)).unwrap();
    assert_close("Q_h pre-quant latent", &enc.latent_BDHW, &get(&io, "z_hi"));
    assert!(enc.quant.codes_BN.equal(&get(&io, "codes_hi")), "Q_h code indices differ");
    assert_close("Q_h commitment loss", &enc.quant.commit_loss.reshape([1]), &get(&io, "commit_hi"));
    assert_close("Q_h entropy loss", &enc.quant.entropy_loss.reshape([1]), &get(&io, "entropy_hi"));
    assert_close("Q_h encoder last-down feature", &enc.features.last_down_BCHW, &get(&io, "enc_last_down"));
    assert_close("Q_h encoder mid feature", &enc.features.mid_BCHW, &get(&io, "enc_mid"));
    let recon_hi = tok.decode_context(&enc.quant.codes_BN).unwrap();
    assert_close("Q_h decoder output", &recon_hi, &get(&io, "recon_hi"));
    let (_, dfeat) = tch::no_grad(|| tok.high.decode_latent(&enc.quant.zq_BDHW, false)).unwrap();
    assert_close("Q_h decoder mid feature", &dfeat.mid_BCHW, &get(&io, "dec_mid"));
    assert_close("Q_h decoder first-up feature", &dfeat.first_up_BCHW, &get(&io, "dec_first_up"));

    // Q_l: 2 samples × 2 futures, each attending to its sample's 2 context frames.
    let ectx = EncoderContext::group(&enc.features, 2, 2).unwrap();
    let dctx = DecoderContext::group(&dfeat, 2, 2).unwrap();
    let low = tch::no_grad(|| tok.low.encode(&get(&io, "future_img"), &ectx, false)).unwrap();
    assert_close("Q_l pre-quant latent", &low.latent_BDhw, &get(&io, "z_lo"));
    assert!(low.quant.codes_BN.equal(&get(&io, "codes_lo")), "Q_l code indices differ");
    assert_close("Q_l commitment loss", &low.quant.commit_loss.reshape([1]), &get(&io, "commit_lo"));
    assert_close("Q_l entropy loss", &low.quant.entropy_loss.reshape([1]), &get(&io, "entropy_lo"));
    let recon_lo = tch::no_grad(|| tok.decode_dynamic(&low.quant.codes_BN, &dctx)).unwrap();
    assert_close("Q_l decoder output", &recon_lo, &get(&io, "recon_lo"));

    // The same Q_h from the combined PWM file (prefix `context_vq_model.`).
    let mut tok2 = ContextTokenizer::new(&cfg, Device::Cpu).unwrap();
    tok2.load_high(&dir.path().join("pwm.safetensors"), "context_vq_model.").unwrap();
    let codes2 = tch::no_grad(|| tok2.encode_context(&get(&io, "ctx_img"))).unwrap().codes_BN;
    assert!(codes2.equal(&enc.quant.codes_BN));
}
