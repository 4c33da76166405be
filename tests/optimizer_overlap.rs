//! The optimizer step beside the next forward (`optim::PipelinedStep`, `runtime::param_gate`)
//! against the plain step: a tiny bf16 model trained a few steps each way, the training loop
//! the engine runs (gradients zeroed unless a step in flight does it, the first stage waited
//! for before the forward, the forward waiting layer by layer, the gate joined before the
//! backward) must end with the same parameters, master weights and moments, bit for bit, and
//! the pipelined run must have left every gradient zeroed behind its last step.
//!
//! Needs a CUDA device and a build with the kernels; elsewhere (CI) it prints why it skipped and
//! passes. The CPU parts (the stage plan, stepping a partition) are unit tests in src/optim.

mod common;

use common::{kernel_gpu, serial};
use pwm::model::phi::Phi;
use pwm::model::PhiConfig;
use pwm::optim::{clip_factor, default_decay_rule, grad_norm, AdamW, AdamWParams, FlatParams, PipelinedStep, SLOT_ALIGN};
use pwm::runtime::param_gate;
use tch::{Device, Kind, Tensor};

const LAYERS: i64 = 3;

/// `steps` training steps of a tiny seeded model, pipelined on `sms` multiprocessors or plain
/// (None): the parameters, the fp32 master, both moments, and the gradient buffer after the
/// last step has run.
fn train(device: Device, sms: Option<u32>, steps: usize) -> [Tensor; 5] {
    let cfg = PhiConfig { vocab_size: 96, hidden_size: 64, num_layers: LAYERS, num_heads: 4, intermediate_size: 256, rotary_dim: 8, max_position_embeddings: 64, ..PhiConfig::paper() };
    tch::manual_seed(7);
    let mut vs = tch::nn::VarStore::new(device);
    let phi = Phi::new(&vs.root(), &cfg).unwrap();
    vs.set_kind(Kind::BFloat16);
    // Name order: `variables()` is a HashMap, and both runs must lay the buffer out alike.
    let mut vars: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    let mut flat = FlatParams::adopt_padded(vars, default_decay_rule, 1, SLOT_ALIGN).unwrap();
    let hp = AdamWParams { beta1: 0.9, beta2: 0.95, eps: 1e-8, weight_decay: 0.1 };
    let mut opt = AdamW::new(hp, &flat.data, flat.decay_len, 0..flat.used_len(), false);
    let pipelined = sms.map(|sms| PipelinedStep::new(&flat, LAYERS as usize, device, sms).unwrap());
    for step in 0..steps {
        if !param_gate::pending() {
            flat.zero_grads();
        }
        param_gate::wait_stage(0).unwrap();
        let ids = Tensor::arange_start(step as i64, step as i64 + 48, (Kind::Int64, device)).remainder(96).view([2, 24]);
        let logits = phi.forward(&ids, None).unwrap();
        let loss = logits.to_kind(Kind::Float).log_softmax(-1, Kind::Float).mean(Kind::Float).neg();
        param_gate::join().unwrap();
        loss.backward();
        flat.bind_grads();
        let grad = flat.grad.narrow(0, 0, flat.used_len());
        // A clipping factor below 1 on some steps: it rides on the step's scale.
        let factor = clip_factor(grad_norm(&grad).double_value(&[]), 0.05);
        match &pipelined {
            Some(p) => p.step(&mut opt, 2e-3, &grad, factor, &flat).unwrap(),
            None => opt.step(2e-3, &grad, factor, &flat.data).unwrap(),
        }
    }
    param_gate::join().unwrap();
    tch::Cuda::synchronize(0);
    let master = opt.master_view(&flat.data).copy();
    [flat.data.copy(), master, opt.exp_avg.copy(), opt.exp_avg_sq.copy(), flat.grad.copy()]
}

#[test]
fn the_step_beside_the_next_forward_gives_the_plain_steps_values_bit_for_bit() {
    let _serial = serial();
    let Some(device) = kernel_gpu() else { return };
    let plain = train(device, None, 4);
    for sms in [1, 8] {
        let piped = train(device, Some(sms), 4);
        for (i, what) in ["parameters", "master weights", "first moment", "second moment"].iter().enumerate() {
            let gap = (&plain[i].to_kind(Kind::Float) - &piped[i].to_kind(Kind::Float)).abs().max().double_value(&[]);
            eprintln!("{sms} multiprocessors: {what} differ by at most {gap:e}");
            assert!(plain[i].equal(&piped[i]), "{sms} multiprocessors: the {what} differ from the plain step's (by up to {gap:e})");
        }
        // The plain run leaves its last gradients; the pipelined one zeroed them behind its step.
        assert!(plain[4].abs().max().double_value(&[]) > 0.0, "the plain run's gradients are all zero: the model did not train");
        assert_eq!(piped[4].abs().max().double_value(&[]), 0.0, "{sms} multiprocessors: the step left gradients unzeroed");
    }
}
