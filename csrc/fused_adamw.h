// Launcher of the one-pass AdamW step (csrc/fused_adamw.cu), called by csrc/fused_ops.cpp.
// Plain pointers and the stream as `void*`, like csrc/fused_qk.h. Dtype codes: 0 fp32, 1 bf16,
// 2 fp16.
#pragma once

#include <cstdint>

namespace pwm_fused {

// The scalars of one step, computed on the host exactly as src/optim/adamw.rs does.
struct AdamWScalars {
  int64_t n;           // elements of the shard
  int64_t decay_end;   // elements [0, decay_end) of the shard are weight-decayed
  // Each scalar computed in double on the host and rounded to fp32, as libtorch rounds a
  // Scalar operand of an fp32 tensor op.
  float decay_factor;         // 1 - lr * weight_decay
  float lerp_weight;          // 1 - beta1
  float beta2;
  float one_minus_beta2;      // 1 - beta2
  float inv_bias_correction2; // 1 / sqrt(1 - beta2^t) (libtorch divides by a scalar so)
  float eps;
  float neg_step_size;        // -lr / (1 - beta1^t)
  // The gradient is multiplied by this as it is read: 1 / (loss scale × ranks) × the clipping
  // factor, so that neither is a pass of its own over the gradient.
  float grad_scale;
};

// master, exp_avg, exp_avg_sq: fp32 [n], updated in place; grad: [n] in `grad_dtype`;
// param_out: [n] in `param_dtype`, the rounded copy of the new master (nullptr when the master
// is the parameter buffer itself). `max_blocks` > 0 runs the step on at most that many blocks of
// 1024 threads (one an SM), leaving the other multiprocessors to kernels on other streams; 0
// fills the card. Returns nullptr, or a static message.
const char* adamw_step(int grad_dtype, int param_dtype, const AdamWScalars& s, const void* grad, float* master,
                       float* exp_avg, float* exp_avg_sq, void* param_out, int64_t max_blocks, void* stream);

}  // namespace pwm_fused
