//! The greedy text head (csrc/greedy_head.cu) against `linear` then `argmax`: the paper's text
//! head (50295 rows of 2048) at batch 1, batches up to the limit, a width below one lane's
//! chunk, rows read through a stride (the last row of a step), an offset `lo`, exact ties (the
//! lower id wins, as argmax) and all-equal logits; its refusals; and `Phi::greedy_ids` on the
//! kernel against its `PWM_GREEDY_HEAD=0` composition.
//!
//! Needs a CUDA device and a build with the kernels; elsewhere (CI) each test prints why it
//! skipped and passes.

mod common;

use common::{kernel_gpu, serial};
use pwm::model::{phi::Phi, PhiConfig};
use pwm::runtime::greedy_head;
use tch::{Kind, Tensor};

/// The composition's ids (`lo + argmax` of the bf16 logits) and the fp32 logits.
fn reference(h: &Tensor, w: &Tensor, bias: &Tensor, lo: i64) -> (Tensor, Tensor) {
    let ids = h.linear(w, Some(bias)).argmax(1, false) + lo;
    let f = |t: &Tensor| t.to_kind(Kind::Float);
    (ids, f(h).linear(&f(w), Some(&f(bias))))
}

/// Rows where the kernel's pick differs from the composition's by more than bf16 rounding: its
/// fp32 logit below the row's fp32 maximum by more than one bf16 step of it.
fn bad_rows(got: &Tensor, want: &Tensor, logits32: &Tensor, lo: i64) -> Vec<String> {
    let mut bad = Vec::new();
    for b in 0..got.size()[0] {
        let (g, w) = (got.int64_value(&[b]), want.int64_value(&[b]));
        if g == w {
            continue;
        }
        let row = logits32.get(b);
        let (picked, best) = (row.double_value(&[g - lo]), row.max().double_value(&[]));
        if g < lo || picked < best - best.abs() / 128.0 - 1e-6 {
            bad.push(format!("row {b}: picked {g} (logit {picked}), argmax {w} (logit {best})"));
        }
    }
    bad
}

#[test]
fn the_kernel_picks_the_argmax_of_the_bf16_logits() {
    let _serial = serial();
    let Some(device) = kernel_gpu() else { return };
    let bf = (Kind::BFloat16, device);
    let mut bad = Vec::new();
    // (batch, rows, width, lo)
    for (i, &(b, n, d, lo)) in [(1, 50295, 2048, 0), (3, 1000, 136, 7), (8, 777, 64, 0), (5, 64, 2048, 100), (1, 1, 8, 0), (2, 65, 2048, 3)].iter().enumerate() {
        tch::manual_seed(40 + i as i64);
        let w = (Tensor::randn([n, d], (Kind::Float, device)) * 0.05).to_kind(Kind::BFloat16);
        let bias = (Tensor::randn([n], (Kind::Float, device)) * 0.1).to_kind(Kind::BFloat16);
        // The last row of a 3-row step: rows 3 * d apart.
        let h = Tensor::randn([b, 3, d], bf).select(1, 2);
        let got = tch::no_grad(|| greedy_head::next_ids(&h, &w, &bias, lo)).unwrap();
        assert_eq!((got.size(), got.kind()), (vec![b], Kind::Int64));
        let (want, logits32) = reference(&h, &w, &bias, lo);
        let agree = got.eq_tensor(&want).sum(Kind::Int64).int64_value(&[]);
        eprintln!("case {i} (B {b}, n {n}, D {d}): {agree} of {b} picks equal to the composition's");
        bad.extend(bad_rows(&got, &want, &logits32, lo).into_iter().map(|m| format!("case {i}: {m}")));
    }
    // Exact ties: row 9 duplicated at 20 and 700, scaled up so it is the maximum; the lower id wins.
    let (n, d) = (1000, 256);
    let w = (Tensor::randn([n, d], (Kind::Float, device)) * 0.01).to_kind(Kind::BFloat16);
    let h = Tensor::randn([2, d], bf);
    let top = h.get(0).to_kind(Kind::Float) / 4.0;
    for row in [9, 20, 700] {
        w.get(row).copy_(&top);
    }
    let bias = Tensor::zeros([n], bf);
    let got = tch::no_grad(|| greedy_head::next_ids(&h.narrow(0, 0, 1), &w, &bias, 0)).unwrap();
    assert_eq!(got.int64_value(&[0]), 9, "of equal maxima the lowest id wins");
    // All logits equal (zero weights and bias): id lo + 0, as argmax.
    let zeros = Tensor::zeros([300, d], bf);
    let got = tch::no_grad(|| greedy_head::next_ids(&h, &zeros, &Tensor::zeros([300], bf), 11)).unwrap();
    assert_eq!(Vec::<i64>::try_from(&got).unwrap(), vec![11, 11]);
    assert!(bad.is_empty(), "picks beyond bf16 rounding of the argmax:\n{}", bad.join("\n"));

    // Refusals: more rows than the limit, fp32, a width not a multiple of 8.
    assert!(!greedy_head::supported(&Tensor::zeros([9, 64], bf), &Tensor::zeros([10, 64], bf)));
    assert!(!greedy_head::supported(&Tensor::zeros([1, 64], (Kind::Float, device)), &Tensor::zeros([10, 64], (Kind::Float, device))));
    assert!(!greedy_head::supported(&Tensor::zeros([1, 60], bf), &Tensor::zeros([10, 60], bf)));
    std::env::set_var("PWM_GREEDY_HEAD", "0");
    assert!(!greedy_head::supported(&Tensor::zeros([1, 64], bf), &Tensor::zeros([10, 64], bf)), "PWM_GREEDY_HEAD=0 turns it off");
    std::env::remove_var("PWM_GREEDY_HEAD");
}

#[test]
fn a_models_greedy_ids_on_the_kernel_match_the_composition() {
    let _serial = serial();
    let Some(device) = kernel_gpu() else { return };
    let cfg = PhiConfig { vocab_size: 3000, hidden_size: 128, num_layers: 1, num_heads: 2, intermediate_size: 256, rotary_dim: 16, max_position_embeddings: 64, ..PhiConfig::paper() };
    tch::manual_seed(9);
    let mut vs = tch::nn::VarStore::new(device);
    let phi = Phi::new(&vs.root(), &cfg).unwrap();
    vs.bfloat16();
    let h = Tensor::randn([4, 1, 128], (Kind::BFloat16, device));
    let (lo, n) = (500, 2000);
    let got = tch::no_grad(|| phi.greedy_ids(&h, lo, n)).unwrap();
    std::env::set_var("PWM_GREEDY_HEAD", "0");
    let want = tch::no_grad(|| phi.greedy_ids(&h, lo, n)).unwrap();
    std::env::remove_var("PWM_GREEDY_HEAD");
    assert_eq!(got.size(), [4, 1]);
    let logits32 = tch::no_grad(|| phi.lm_head_columns(&h, lo, n)).unwrap().to_kind(Kind::Float).squeeze_dim(1);
    let bad = bad_rows(&got.squeeze_dim(1), &want.squeeze_dim(1), &logits32, lo);
    assert!(bad.is_empty(), "{}", bad.join("\n"));
    // Several rows a sample (a frame step's head) keep the composition.
    let rows = Tensor::randn([1, 5, 128], (Kind::BFloat16, device));
    assert_eq!(tch::no_grad(|| phi.greedy_ids(&rows, lo, n)).unwrap().size(), [1, 5]);
}
