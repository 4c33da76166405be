// One-pass AdamW over a shard of the flat buffer (src/optim/adamw.rs has the maths and the
// composition it replaces).
//
// Unfused, a step is about a dozen full passes over the 1.5 B-element shard (the gradient's
// cast to fp32, decay, lerp, two for the second moment, sqrt, divide, add, scale, addcdiv, the
// copy back into the bf16 parameters): 25-30 ms of element-wise and copy kernels on an H100 at
// the paper's size. Here each element is read once (gradient, master, both moments) and written
// once (master, moments, the rounded parameter), 28 bytes for a bf16 model, all in fp32 in
// registers, in the composition's order of operations.
#include "fused_adamw.h"

#include <cuda_bf16.h>
#include <cuda_fp16.h>
#include <cuda_runtime.h>

#include "fused_convert.cuh"

namespace pwm_fused {
namespace {

template <typename G, typename P>
__global__ void adamw_kernel(AdamWScalars s, const G* __restrict__ grad, float* __restrict__ master,
                             float* __restrict__ exp_avg, float* __restrict__ exp_avg_sq, P* __restrict__ param_out) {
  for (int64_t i = int64_t(blockIdx.x) * blockDim.x + threadIdx.x; i < s.n; i += int64_t(gridDim.x) * blockDim.x) {
    const float g = to_f(grad[i]) * s.grad_scale;
    float p = master[i];
    if (i < s.decay_end) p *= s.decay_factor;
    // lerp(m, g, w) with libtorch's two branches (exact at both ends).
    const float m0 = exp_avg[i], w = s.lerp_weight;
    const float m = w < 0.5f ? m0 + w * (g - m0) : g - (g - m0) * (1.f - w);
    const float v = exp_avg_sq[i] * s.beta2 + (g * s.one_minus_beta2) * g;
    const float denom = sqrtf(v) * s.inv_bias_correction2 + s.eps;
    p += (m * s.neg_step_size) / denom;
    exp_avg[i] = m;
    exp_avg_sq[i] = v;
    master[i] = p;
    if (param_out != nullptr) param_out[i] = from_f<P>(p);
  }
}

template <typename G, typename P>
const char* launch(const AdamWScalars& s, const void* grad, float* master, float* m, float* v, void* param_out,
                   cudaStream_t st) {
  constexpr int kThreads = 256;
  // Grid-stride, as csrc/fused_add.cu: enough blocks to fill any card.
  const int64_t blocks = (s.n + kThreads - 1) / kThreads;
  const unsigned grid = unsigned(blocks < 65536 ? blocks : 65536);
  adamw_kernel<G, P><<<grid, kThreads, 0, st>>>(s, static_cast<const G*>(grad), master, m, v, static_cast<P*>(param_out));
  const cudaError_t e = cudaGetLastError();
  return e == cudaSuccess ? nullptr : cudaGetErrorString(e);
}

template <typename G>
const char* with_param(int param_dtype, const AdamWScalars& s, const void* grad, float* master, float* m, float* v,
                       void* param_out, cudaStream_t st) {
  switch (param_dtype) {
    case 0: return launch<G, float>(s, grad, master, m, v, param_out, st);
    case 1: return launch<G, __nv_bfloat16>(s, grad, master, m, v, param_out, st);
    case 2: return launch<G, __half>(s, grad, master, m, v, param_out, st);
    default: return "unsupported parameter dtype (expected fp32, bf16 or fp16)";
  }
}

}  // namespace

const char* adamw_step(int grad_dtype, int param_dtype, const AdamWScalars& s, const void* grad, float* master,
                       float* exp_avg, float* exp_avg_sq, void* param_out, void* stream) {
  if (s.n == 0) return nullptr;
  auto st = static_cast<cudaStream_t>(stream);
  switch (grad_dtype) {
    case 0: return with_param<float>(param_dtype, s, grad, master, exp_avg, exp_avg_sq, param_out, st);
    case 1: return with_param<__nv_bfloat16>(param_dtype, s, grad, master, exp_avg, exp_avg_sq, param_out, st);
    case 2: return with_param<__half>(param_dtype, s, grad, master, exp_avg, exp_avg_sq, param_out, st);
    default: return "unsupported gradient dtype (expected fp32, bf16 or fp16)";
  }
}

}  // namespace pwm_fused
