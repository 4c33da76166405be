//! pwm's flat-buffer AdamW against PyTorch's `torch.optim.AdamW` on the same inputs.

mod common;
use pwm::io::safetensors as st;
use pwm::optim::{AdamW, AdamWParams};
use tch::{Device, Kind, Tensor};

#[test]
fn adamw_matches_torch_optim_adamw() {
    let d = tempfile::tempdir().unwrap();
    let (n, k) = (1000i64, 25i64);
    tch::manual_seed(11);
    let p0 = Tensor::randn([n], (Kind::Float, Device::Cpu));
    let grads = Tensor::randn([k, n], (Kind::Float, Device::Cpu)) * 0.1;
    // The first 600 elements are decayed (pwm orders decayed parameters first).
    let decay_len = 600;
    let mask = Tensor::arange(n, (Kind::Int64, Device::Cpu)).lt(decay_len).to_kind(Kind::Uint8);
    let hp = AdamWParams { beta1: 0.9, beta2: 0.95, eps: 1e-8, weight_decay: 0.1 };
    let lr = 3e-3;
    let hp_t = Tensor::from_slice(&[lr, hp.beta1, hp.beta2, hp.eps, hp.weight_decay]);
    let inp = d.path().join("in.safetensors");
    let out = d.path().join("out.safetensors");
    st::save(&inp, &[("p0".into(), p0.shallow_clone()), ("grads".into(), grads.shallow_clone()), ("decay_mask".into(), mask), ("hp".into(), hp_t)], None).unwrap();
    common::run_python("adamw_reference.py", &[inp.to_str().unwrap(), out.to_str().unwrap()]);

    let params = p0.copy();
    let mut opt = AdamW::new(hp, &params, decay_len, 0..n, false);
    for i in 0..k {
        opt.step(lr, &grads.get(i), 1.0, &params).unwrap();
    }
    let reference = st::SafetensorsFile::open(&out).unwrap();
    for (name, ours) in [("params", &params), ("exp_avg", &opt.exp_avg), ("exp_avg_sq", &opt.exp_avg_sq)] {
        let theirs = reference.tensor(name).unwrap();
        let err = (ours - &theirs).abs().max().double_value(&[]);
        let scale = theirs.abs().max().double_value(&[]);
        assert!(err <= 1e-6 * scale.max(1e-3), "{name}: max abs diff {err:e} (scale {scale:e})");
    }
    // The update did something: the parameters moved.
    assert!((&params - &p0).abs().max().double_value(&[]) > 1e-3);
}
