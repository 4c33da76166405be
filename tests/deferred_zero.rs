//! Deferred gradient zeroing (src/optim/deferred_zero.rs) against eager zeroing: a small Phi
//! plus a head that one step leaves unused, trained five steps each way (one of them with two
//! micro-batches), the engine's loop (zero, backward, settle, bind, step). On the CPU (fp32)
//! every gradient of every step must be the same bit for bit; on a GPU (bf16, where cuBLAS may
//! pick another kernel for beta = 0) within bf16's rounding, the gap printed. Everywhere the
//! unused head's gradient must be zero where its step left it out, and the deferred run must
//! have overwritten gradients in its GEMMs (so the test cannot pass with the deferral off).

mod common;

use common::{kernel_gpu, serial};
use pwm::model::phi::Phi;
use pwm::model::PhiConfig;
use pwm::optim::{default_decay_rule, deferred_zero, FlatParams, SLOT_ALIGN};
use pwm::runtime::linear_grad;
use tch::{nn, Device, Kind, Tensor};

const STEPS: usize = 5;
/// The step that leaves the head out, and the one of two micro-batches.
const HEAD_UNUSED: usize = 2;
const TWO_MICRO: usize = 3;

struct Run {
    /// The flat gradient buffer after each step's backward(s).
    grads: Vec<Tensor>,
    /// The head weight's slot in the buffer.
    head: (i64, i64),
    overwrites: i64,
    deferred_slots: usize,
}

fn train(defer: bool, device: Device, kind: Kind) -> Run {
    std::env::set_var("PWM_DEFER_GRAD_ZERO", if defer { "1" } else { "0" });
    // Runs of written-in-place slots of at least 2^16 elements are deferred; the layers' weights make one.
    let cfg = PhiConfig { vocab_size: 96, hidden_size: 256, num_layers: 2, num_heads: 4, intermediate_size: 1024, rotary_dim: 8, max_position_embeddings: 64, ..PhiConfig::paper() };
    tch::manual_seed(11);
    let mut vs = nn::VarStore::new(device);
    let phi = Phi::new(&(vs.root() / "phi"), &cfg).unwrap();
    let _ = (vs.root() / "head").var("weight", &[256, 256], nn::Init::Randn { mean: 0.0, stdev: 0.05 });
    let _ = (vs.root() / "head").var("bias", &[256], nn::Init::Const(0.0));
    vs.set_kind(kind);
    let (head_w, head_b) = (vs.variables()["head.weight"].shallow_clone(), vs.variables()["head.bias"].shallow_clone());
    let mut vars: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    let mut flat = FlatParams::adopt_padded(vars, default_decay_rule, 1, SLOT_ALIGN).unwrap();
    let slot = flat.slots.iter().find(|s| s.name == "head.weight").unwrap();
    let head = (slot.offset, slot.numel);
    let before = deferred_zero::overwrites();
    let mut grads = Vec::new();
    let mut deferred_slots = 0;
    for step in 0..STEPS {
        flat.zero_grads();
        let micro = if step == TWO_MICRO { 2 } else { 1 };
        for m in 0..micro {
            let start = (7 * step + 3 * m) as i64;
            let ids = Tensor::arange_start(start, start + 48, (Kind::Int64, device)).remainder(96).view([2, 24]);
            let logits = phi.forward(&ids, None).unwrap();
            let mut loss = logits.log_softmax(-1, Kind::Float).mean(Kind::Float).neg();
            if step != HEAD_UNUSED {
                let x = Tensor::randn([6, 256], (kind, device));
                loss = loss + linear_grad::linear(&x, &head_w, Some(&head_b)).unwrap().square().mean(Kind::Float);
            }
            loss.backward();
            flat.settle_grads().unwrap();
            flat.bind_grads();
        }
        grads.push(flat.grad.copy().to_kind(Kind::Float));
        deferred_slots = deferred_slots.max(flat.deferred_slots());
        // A plain SGD step, so that every step's gradients differ from the last.
        tch::no_grad(|| {
            let _ = flat.data.g_sub_(&(&flat.grad * 0.05));
        });
    }
    std::env::remove_var("PWM_DEFER_GRAD_ZERO");
    Run { grads, head, overwrites: deferred_zero::overwrites() - before, deferred_slots }
}

/// Trains both ways on `device` in `kind` and checks the deferred run against the eager one:
/// bit for bit where `exact`, else within `tolerance` of the largest gradient.
fn compare(device: Device, kind: Kind, exact: bool, tolerance: f64) {
    let eager = train(false, device, kind);
    let deferred = train(true, device, kind);
    assert_eq!(eager.overwrites, 0, "eager zeroing overwrote gradients in the GEMMs");
    assert!(deferred.overwrites > 0, "no GEMM overwrote a deferred gradient: the deferral did not run");
    assert!(deferred.deferred_slots >= 13, "only {} slots deferred: expected the head and the layers' weights", deferred.deferred_slots);
    for (step, (e, d)) in eager.grads.iter().zip(&deferred.grads).enumerate() {
        let (gap, scale) = ((e - d).abs().max().double_value(&[]), e.abs().max().double_value(&[]));
        eprintln!("{device:?} {kind:?} step {step}: gradients differ by at most {gap:e} (largest {scale:e})");
        assert!(scale > 0.0, "step {step}: no gradient at all");
        if exact {
            assert!(e.equal(d), "step {step}: deferred zeroing's gradients differ from eager zeroing's by up to {gap:e}");
        } else {
            assert!(gap <= tolerance * scale, "step {step}: deferred zeroing's gradients differ from eager zeroing's by {gap:e} (largest {scale:e})");
        }
    }
    let (offset, numel) = deferred.head;
    let head_at = |run: &Run, step: usize| run.grads[step].narrow(0, offset, numel).abs().max().double_value(&[]);
    assert_eq!(head_at(&deferred, HEAD_UNUSED), 0.0, "the head's gradient kept the last step's values in the step that left it out");
    assert!(head_at(&deferred, HEAD_UNUSED + 1) > 0.0, "the head got no gradient after its unused step");
}

#[test]
fn deferred_zeroing_gives_eager_zeroings_gradients_bit_for_bit() {
    let _serial = serial();
    if !linear_grad::enabled() {
        eprintln!("skipped: this build has no linear_grad shim");
        return;
    }
    compare(Device::Cpu, Kind::Float, true, 0.0);
}

#[test]
fn on_a_gpu_deferred_zeroing_gives_eager_zeroings_gradients_in_bf16() {
    let _serial = serial();
    let Some(device) = kernel_gpu() else { return };
    if !linear_grad::enabled() {
        eprintln!("skipped: this build has no linear_grad shim");
        return;
    }
    // bf16 keeps 8 bits: a GEMM another kernel sums in another order rounds within 2^-7.
    compare(device, Kind::BFloat16, false, 1.0 / 128.0);
}

#[test]
fn a_caller_that_never_settles_keeps_eager_zeroing() {
    let _serial = serial();
    if !linear_grad::enabled() {
        eprintln!("skipped: this build has no linear_grad shim");
        return;
    }
    std::env::set_var("PWM_DEFER_GRAD_ZERO", "1");
    tch::manual_seed(5);
    let vs = nn::VarStore::new(Device::Cpu);
    let w = (vs.root() / "w").var("weight", &[256, 256], nn::Init::Randn { mean: 0.0, stdev: 0.05 });
    let mut flat = FlatParams::adopt_padded(vs.variables().into_iter().collect(), default_decay_rule, 1, SLOT_ALIGN).unwrap();
    let x = Tensor::randn([4, 256], (Kind::Float, Device::Cpu));
    for step in 0..4 {
        flat.zero_grads();
        if step < 2 {
            linear_grad::linear(&x, &w, None).unwrap().sum(Kind::Float).backward();
            flat.bind_grads();
        }
        // No settle_grads: every step must start from zeros, whatever the last one left.
        if step >= 2 {
            assert_eq!(flat.grad.abs().max().double_value(&[]), 0.0, "step {step}: gradients not zeroed for a caller that never settles");
        }
    }
    assert_eq!(flat.deferred_slots(), 0);
    std::env::remove_var("PWM_DEFER_GRAD_ZERO");
}
