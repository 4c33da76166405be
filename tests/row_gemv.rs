//! The few-row GEMMs of a decode step against fp32 `linear`. The CUDA-core kernel
//! (csrc/row_gemv.cu): the paper's two packed GEMMs at one row (q|k|v|fc1, 14336 x 2048, and
//! dense|fc2, 2048 x 10240), each row count up to the limit, widths below one lane's chunk,
//! weight-row counts that leave warps idle, no bias, x read through a row stride, the
//! `[B, L, K]` entry point against bf16 `linear`; and its refusals. The tensor-core kernel
//! (csrc/row_mma.cu): both packed GEMMs at a frame step's 28 and 30 rows (dense|fc2 with K split
//! over CTAs), every x-row tile count (9 to 32 rows), no bias, strided x, repeated launches (the
//! split's counters must come back to zero), the entry point and its refusals.
//!
//! Needs a CUDA device and a build with the kernels; elsewhere (CI) each test prints why it
//! skipped and passes.

mod common;

use common::{kernel_gpu, serial};
use pwm::runtime::row_gemv;
use tch::{Kind, Tensor};

/// The largest error of `got` against the fp32 product, over the largest |product|.
fn relative_error(got: &Tensor, x: &Tensor, w: &Tensor, bias: Option<&Tensor>) -> f64 {
    let f = |t: &Tensor| t.to_kind(Kind::Float);
    let want = f(x).linear(&f(w), bias.map(f).as_ref());
    (f(got) - &want).abs().max().double_value(&[]) / want.abs().max().double_value(&[]).max(1e-12)
}

/// [`relative_error`] of `got` and, for comparison, of bf16 `linear` (cuBLAS) on the same inputs.
fn errors_beside_cublas(got: &Tensor, x: &Tensor, w: &Tensor, bias: Option<&Tensor>) -> (f64, f64) {
    let cublas = tch::no_grad(|| x.linear(w, bias));
    (relative_error(got, x, w, bias), relative_error(&cublas, x, w, bias))
}

#[test]
fn the_kernel_matches_the_fp32_product_rounded_to_bf16() {
    let _serial = serial();
    let Some(device) = kernel_gpu() else { return };
    // On by default (runtime::row_gemv); said explicitly in case the environment turned it off.
    std::env::set_var("PWM_ROW_GEMV", "1");
    let bf = (Kind::BFloat16, device);
    let mut bad = Vec::new();
    // (rows, weight rows, width, with bias)
    let cases = [(1, 14336, 2048, true), (1, 2048, 10240, true), (2, 2048, 10240, false), (3, 1000, 136, true), (8, 777, 2048, true), (5, 64, 64, false), (1, 1, 8, true), (4, 13, 1000, true)];
    for (i, &(rows, n, k, with_bias)) in cases.iter().enumerate() {
        tch::manual_seed(70 + i as i64);
        let w = (Tensor::randn([n, k], (Kind::Float, device)) * 0.05).to_kind(Kind::BFloat16);
        let bias = with_bias.then(|| (Tensor::randn([n], (Kind::Float, device)) * 0.1).to_kind(Kind::BFloat16));
        // Rows 2k apart (the first half of each row of a wider tensor).
        let x = Tensor::randn([rows, 2 * k], bf).narrow(1, 0, k);
        let got = tch::no_grad(|| row_gemv::row_gemv(&x, &w, bias.as_ref())).unwrap();
        assert_eq!((got.size(), got.kind()), (vec![rows, n], Kind::BFloat16));
        let (rel, cublas) = errors_beside_cublas(&got, &x, &w, bias.as_ref());
        eprintln!("case {i} (rows {rows}, n {n}, K {k}): {rel:.2e} from fp32 (bf16 linear: {cublas:.2e})");
        // One bf16 rounding of each output: at most half a step, 2^-9 of the largest, plus
        // the fp32 sums' order.
        if rel > 4e-3 {
            bad.push(format!("case {i} (rows {rows}, n {n}, K {k}): {rel:e}"));
        }
    }
    assert!(bad.is_empty(), "beyond one bf16 rounding of the fp32 product:\n{}", bad.join("\n"));

    // The model's entry point: a [1, 1, K] step on the kernel, a [1, 7, K] one (the action
    // queries, faster on cuBLAS) and a [1, 30, K] one (PWM_ROW_MMA unset) on `linear`.
    let w = Tensor::randn([300, 256], bf);
    let b = Tensor::randn([300], bf);
    let before = row_gemv::calls();
    let step = Tensor::randn([1, 1, 256], bf);
    let y = tch::no_grad(|| row_gemv::linear(&step, &w, Some(&b))).unwrap();
    assert_eq!(row_gemv::calls(), before + 1, "a one-row step did not take the kernel");
    assert_eq!(y.size(), [1, 1, 300]);
    assert!(relative_error(&y, &step, &w, Some(&b)) < 4e-3);
    let actions = Tensor::randn([1, 7, 256], bf);
    let y = tch::no_grad(|| row_gemv::linear(&actions, &w, Some(&b))).unwrap();
    assert_eq!((row_gemv::calls(), y.size()), (before + 1, vec![1, 7, 300]), "7 rows are cuBLAS's");
    let frame = Tensor::randn([1, 30, 256], bf);
    let y = tch::no_grad(|| row_gemv::linear(&frame, &w, Some(&b))).unwrap();
    assert_eq!((row_gemv::calls(), y.size()), (before + 1, vec![1, 30, 300]), "30 rows are cuBLAS's");

    // Refusals: more rows than the limit, fp32, a width not a multiple of 8, x beyond 48 KiB,
    // a gradient being recorded, the switch off.
    let refused = |x: &Tensor, w: &Tensor| !tch::no_grad(|| row_gemv::supported(x, w));
    assert!(refused(&Tensor::zeros([9, 64], bf), &Tensor::zeros([10, 64], bf)));
    assert!(refused(&Tensor::zeros([1, 64], (Kind::Float, device)), &Tensor::zeros([10, 64], (Kind::Float, device))));
    assert!(refused(&Tensor::zeros([1, 60], bf), &Tensor::zeros([10, 60], bf)));
    assert!(refused(&Tensor::zeros([3, 10240], bf), &Tensor::zeros([10, 10240], bf)));
    assert!(!row_gemv::supported(&Tensor::zeros([1, 64], bf), &Tensor::zeros([10, 64], bf)), "with grad mode on it must refuse");
    assert!(!refused(&Tensor::zeros([1, 64], bf), &Tensor::zeros([10, 64], bf)));
    std::env::set_var("PWM_ROW_GEMV", "0");
    assert!(refused(&Tensor::zeros([1, 64], bf), &Tensor::zeros([10, 64], bf)), "PWM_ROW_GEMV=0 turns it off");
    std::env::remove_var("PWM_ROW_GEMV");
}

#[test]
fn the_tensor_core_kernel_matches_the_fp32_product_rounded_to_bf16() {
    let _serial = serial();
    let Some(device) = kernel_gpu() else { return };
    // Opt-in: slower than cuBLAS so far (runtime::row_gemv).
    std::env::set_var("PWM_ROW_MMA", "1");
    let bf = (Kind::BFloat16, device);
    let mut bad = Vec::new();
    // (rows, weight rows, width, with bias): the frame steps' two packed GEMMs, then every
    // count of 8-row x tiles with partly filled ones, a width of one warp step per warp, and
    // a weight of 32 rows (one CTA: split K).
    let cases = [(30, 14336, 2048, true), (28, 2048, 10240, true), (30, 2048, 10240, false), (9, 64, 256, true), (16, 96, 512, true),
        (17, 4096, 2048, false), (25, 320, 768, true), (32, 32, 2048, true), (31, 14336, 2048, true)];
    for (i, &(rows, n, k, with_bias)) in cases.iter().enumerate() {
        tch::manual_seed(90 + i as i64);
        let w = (Tensor::randn([n, k], (Kind::Float, device)) * 0.05).to_kind(Kind::BFloat16);
        let bias = with_bias.then(|| (Tensor::randn([n], (Kind::Float, device)) * 0.1).to_kind(Kind::BFloat16));
        let x = Tensor::randn([rows, 2 * k], bf).narrow(1, 0, k);
        // Three launches: the split kernel's counters must be back at zero after each.
        let runs: Vec<Tensor> = (0..3).map(|_| tch::no_grad(|| row_gemv::row_gemv(&x, &w, bias.as_ref())).unwrap()).collect();
        let got = &runs[0];
        assert_eq!((got.size(), got.kind()), (vec![rows, n], Kind::BFloat16));
        let (rel, cublas) = errors_beside_cublas(got, &x, &w, bias.as_ref());
        let repeat = runs.iter().map(|r| (r - got).abs().max().double_value(&[])).fold(0.0, f64::max);
        eprintln!("tensor cores, case {i} (rows {rows}, n {n}, K {k}): {rel:.2e} from fp32 (bf16 linear: {cublas:.2e}), repeats differ by {repeat}");
        if rel > 4e-3 || repeat != 0.0 {
            bad.push(format!("case {i} (rows {rows}, n {n}, K {k}): {rel:e}, repeats differ by {repeat}"));
        }
    }
    assert!(bad.is_empty(), "beyond one bf16 rounding of the fp32 product, or not repeatable:\n{}", bad.join("\n"));

    // The model's entry point: a [1, 30, K] frame step on the kernel.
    let w = Tensor::randn([320, 512], bf);
    let b = Tensor::randn([320], bf);
    let before = row_gemv::calls();
    let frame = Tensor::randn([1, 30, 512], bf);
    let y = tch::no_grad(|| row_gemv::linear(&frame, &w, Some(&b))).unwrap();
    assert_eq!((row_gemv::calls(), y.size()), (before + 1, vec![1, 30, 320]), "a 30-row step did not take the kernel");
    assert!(relative_error(&y, &frame, &w, Some(&b)) < 4e-3);

    // Refusals: 33 rows, a width not a multiple of 256, weight rows not a multiple of 32, fp32,
    // a gradient being recorded, the switch off.
    let refused = |x: &Tensor, w: &Tensor| !tch::no_grad(|| row_gemv::supported(x, w));
    assert!(refused(&Tensor::zeros([33, 256], bf), &Tensor::zeros([32, 256], bf)));
    assert!(refused(&Tensor::zeros([30, 264], bf), &Tensor::zeros([32, 264], bf)));
    assert!(refused(&Tensor::zeros([30, 256], bf), &Tensor::zeros([48, 256], bf)));
    assert!(refused(&Tensor::zeros([30, 256], (Kind::Float, device)), &Tensor::zeros([32, 256], (Kind::Float, device))));
    assert!(!row_gemv::supported(&Tensor::zeros([30, 256], bf), &Tensor::zeros([32, 256], bf)), "with grad mode on it must refuse");
    assert!(!refused(&Tensor::zeros([30, 256], bf), &Tensor::zeros([32, 256], bf)));
    std::env::set_var("PWM_ROW_MMA", "0");
    assert!(refused(&Tensor::zeros([30, 256], bf), &Tensor::zeros([32, 256], bf)), "PWM_ROW_MMA=0 turns it off");
    std::env::remove_var("PWM_ROW_MMA");
}
