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

#include <cstdlib>
#include <cstring>

namespace pwm_fused {
namespace {

// The four-element kernel where the arrays allow it: on unless PWM_ADAMW_VECTOR=0 (the A/B of
// benches/RESULTS.md).
bool adamw_vector_enabled() {
  const char* e = std::getenv("PWM_ADAMW_VECTOR");
  return e == nullptr || std::strcmp(e, "0") != 0;
}

// One element's step, in the composition's order of operations (src/optim/adamw.rs). Every
// rounding is spelled out (`__f*_rn`, never contracted by the compiler), so the one- and the
// four-element kernels round alike wherever their code is scheduled; the products the
// composition's own kernels fuse (lerp's, addcmul's) are the explicit FMAs.
__device__ __forceinline__ void adamw_element(const AdamWScalars& s, int64_t i, float g_raw, float& p, float& m, float& v) {
  const float g = __fmul_rn(g_raw, s.grad_scale);
  if (i < s.decay_end) p = __fmul_rn(p, s.decay_factor);
  // lerp(m, g, w) with libtorch's two branches (exact at both ends).
  const float m0 = m, w = s.lerp_weight, diff = __fsub_rn(g, m0);
  m = w < 0.5f ? __fmaf_rn(w, diff, m0) : __fmaf_rn(-diff, __fsub_rn(1.f, w), g);
  // v β2 + (1 - β2) g², as mul_ then addcmul_.
  v = __fmaf_rn(__fmul_rn(g, s.one_minus_beta2), g, __fmul_rn(v, s.beta2));
  const float denom = __fadd_rn(__fmul_rn(__fsqrt_rn(v), s.inv_bias_correction2), s.eps);
  p = __fadd_rn(p, __fdiv_rn(__fmul_rn(m, s.neg_step_size), denom));
}

// Element i's step, read and written in place.
template <typename G, typename P>
__device__ __forceinline__ void adamw_at(const AdamWScalars& s, int64_t i, const G* grad, float* master, float* exp_avg,
                                         float* exp_avg_sq, P* param_out) {
  float p = master[i], m = exp_avg[i], v = exp_avg_sq[i];
  adamw_element(s, i, to_f(grad[i]), p, m, v);
  exp_avg[i] = m;
  exp_avg_sq[i] = v;
  master[i] = p;
  if (param_out != nullptr) param_out[i] = from_f<P>(p);
}

template <typename G, typename P>
__global__ void adamw_kernel(AdamWScalars s, const G* __restrict__ grad, float* __restrict__ master,
                             float* __restrict__ exp_avg, float* __restrict__ exp_avg_sq, P* __restrict__ param_out) {
  for (int64_t i = int64_t(blockIdx.x) * blockDim.x + threadIdx.x; i < s.n; i += int64_t(gridDim.x) * blockDim.x) {
    adamw_at(s, i, grad, master, exp_avg, exp_avg_sq, param_out);
  }
}

// Four consecutive values of a gradient or parameter array in one access (8 bytes of a 16-bit
// dtype, 16 of fp32), as fp32.
template <typename T>
__device__ __forceinline__ void load4(const T* p, float (&out)[4]) {
  if constexpr (sizeof(T) == 4) {
    const float4 q = *reinterpret_cast<const float4*>(p);
    out[0] = q.x, out[1] = q.y, out[2] = q.z, out[3] = q.w;
  } else {
    const uint2 raw = *reinterpret_cast<const uint2*>(p);
    const T* e = reinterpret_cast<const T*>(&raw);
#pragma unroll
    for (int k = 0; k < 4; ++k) out[k] = to_f(e[k]);
  }
}

template <typename T>
__device__ __forceinline__ void store4(T* p, const float (&in)[4]) {
  if constexpr (sizeof(T) == 4) {
    *reinterpret_cast<float4*>(p) = make_float4(in[0], in[1], in[2], in[3]);
  } else {
    uint2 raw;
    T* e = reinterpret_cast<T*>(&raw);
#pragma unroll
    for (int k = 0; k < 4; ++k) e[k] = from_f<T>(in[k]);
    *reinterpret_cast<uint2*>(p) = raw;
  }
}

// The same step four elements a thread: every access a vector load or store (the scalar
// kernel's 2-, 4-byte accesses held an H100 at 2.7 TB/s, round 25's profile). Block 0 also does
// the last n % 4 elements one by one.
template <typename G, typename P>
__global__ void adamw_vec4_kernel(AdamWScalars s, const G* __restrict__ grad, float* __restrict__ master,
                                  float* __restrict__ exp_avg, float* __restrict__ exp_avg_sq, P* __restrict__ param_out) {
  const int64_t groups = s.n / 4;
  for (int64_t q = int64_t(blockIdx.x) * blockDim.x + threadIdx.x; q < groups; q += int64_t(gridDim.x) * blockDim.x) {
    const int64_t i0 = 4 * q;
    float g[4], p[4], m[4], v[4];
    load4(grad + i0, g);
    load4(master + i0, p);
    load4(exp_avg + i0, m);
    load4(exp_avg_sq + i0, v);
#pragma unroll
    for (int k = 0; k < 4; ++k) adamw_element(s, i0 + k, g[k], p[k], m[k], v[k]);
    store4(exp_avg + i0, m);
    store4(exp_avg_sq + i0, v);
    store4(master + i0, p);
    if (param_out != nullptr) store4(param_out + i0, p);
  }
  if (blockIdx.x == 0 && threadIdx.x < s.n % 4) adamw_at(s, 4 * groups + threadIdx.x, grad, master, exp_avg, exp_avg_sq, param_out);
}

// Whether every array of the step allows the four-element accesses (a shard's offset into the
// flat buffer need not).
template <typename G, typename P>
bool vector_aligned(const void* grad, const float* master, const float* m, const float* v, const void* param_out) {
  auto ok = [](const void* p, size_t bytes) { return reinterpret_cast<uintptr_t>(p) % bytes == 0; };
  return ok(grad, 4 * sizeof(G)) && ok(master, 16) && ok(m, 16) && ok(v, 16) && (param_out == nullptr || ok(param_out, 4 * sizeof(P)));
}

template <typename G, typename P>
const char* launch(const AdamWScalars& s, const void* grad, float* master, float* m, float* v, void* param_out,
                   int64_t max_blocks, cudaStream_t st) {
  // Grid-stride, as csrc/fused_add.cu: enough blocks to fill any card; or, capped (the step
  // beside the next forward, src/optim/pipeline.rs), few wide blocks, so that each holds one
  // multiprocessor with enough loads in flight and the rest stay free for the forward's GEMMs.
  const int kThreads = max_blocks > 0 ? 1024 : 256;
  const int64_t cap = max_blocks > 0 ? (max_blocks < 65536 ? max_blocks : 65536) : 65536;
  const bool vector = vector_aligned<G, P>(grad, master, m, v, param_out) && adamw_vector_enabled();
  const int64_t blocks = ((vector ? s.n / 4 : s.n) + kThreads - 1) / kThreads;
  const unsigned grid = unsigned(blocks < 1 ? 1 : (blocks < cap ? blocks : cap));
  if (vector) {
    adamw_vec4_kernel<G, P><<<grid, kThreads, 0, st>>>(s, static_cast<const G*>(grad), master, m, v, static_cast<P*>(param_out));
  } else {
    adamw_kernel<G, P><<<grid, kThreads, 0, st>>>(s, static_cast<const G*>(grad), master, m, v, static_cast<P*>(param_out));
  }
  const cudaError_t e = cudaGetLastError();
  return e == cudaSuccess ? nullptr : cudaGetErrorString(e);
}

template <typename G>
const char* with_param(int param_dtype, const AdamWScalars& s, const void* grad, float* master, float* m, float* v,
                       void* param_out, int64_t max_blocks, cudaStream_t st) {
  switch (param_dtype) {
    case 0: return launch<G, float>(s, grad, master, m, v, param_out, max_blocks, st);
    case 1: return launch<G, __nv_bfloat16>(s, grad, master, m, v, param_out, max_blocks, st);
    case 2: return launch<G, __half>(s, grad, master, m, v, param_out, max_blocks, st);
    default: return "unsupported parameter dtype (expected fp32, bf16 or fp16)";
  }
}

}  // namespace

const char* adamw_step(int grad_dtype, int param_dtype, const AdamWScalars& s, const void* grad, float* master,
                       float* exp_avg, float* exp_avg_sq, void* param_out, int64_t max_blocks, void* stream) {
  if (s.n == 0) return nullptr;
  auto st = static_cast<cudaStream_t>(stream);
  switch (grad_dtype) {
    case 0: return with_param<float>(param_dtype, s, grad, master, exp_avg, exp_avg_sq, param_out, max_blocks, st);
    case 1: return with_param<__nv_bfloat16>(param_dtype, s, grad, master, exp_avg, exp_avg_sq, param_out, max_blocks, st);
    case 2: return with_param<__half>(param_dtype, s, grad, master, exp_avg, exp_avg_sq, param_out, max_blocks, st);
    default: return "unsupported gradient dtype (expected fp32, bf16 or fp16)";
  }
}

}  // namespace pwm_fused
