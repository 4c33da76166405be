// Launchers of the bounded attention kernels (csrc/bounded_attention.cu), called by
// csrc/fused_ops.cpp. Attention where query row i of a sample sees exactly the keys
// 0 .. bound[b][i] - 1: the PWM mask (docs/ATTENTION.md), whose rows all see a prefix.
// Plain pointers and the stream as `void*`, like csrc/fused_qk.h; bf16 only (the training dtype).
#pragma once

#include <cstdint>

namespace pwm_fused {

// Query rows per forward tile and per backward step; keys per forward step and per backward
// tile. The host groups `bounds` by this many rows for the backward's tile skipping.
constexpr int kBoundedBlock = 64;

// Strides in elements of a [B, H, L, Dh] operand whose head dim is contiguous.
struct BhlStrides {
  int64_t b, h, l;
};

struct BoundedShape {
  int batch, heads, len, head_dim;
  // Softmax scale times log2(e): the kernels work in base 2.
  float scale_log2;
  // The natural scale (for dK and dQ).
  float scale;
  // Transposed operands through `ldmatrix.trans` (else 16-bit shared loads): the same values,
  // kept switchable (PWM_BOUNDED_LDMATRIX=0) for the A/B of benches/RESULTS.md.
  bool ldmatrix;
  // The forward in 128-row CTAs (else 64) and dQ added in 16-byte vector atomics on sm_90 (else
  // 8-byte ones): PWM_BOUNDED_WIDE_FWD=0 and PWM_BOUNDED_DQ_VEC4=0 turn them off for the A/B.
  bool wide_forward = true;
  bool vec4_dq = true;
  // The backward in 128-key CTAs of 8 warps (else 64 keys, 4 warps; PWM_BOUNDED_WIDE_BWD=0).
  bool wide_backward = true;
  // The forward's warps take 32 rows (else 16), where the CTA is 128 rows, the fragments come
  // through ldmatrix and, with 1 (the default), the grid is at least four waves;
  // PWM_BOUNDED_FWD_ROWS32=0 never, =2 whatever the grid (the GPU test's small shapes). The
  // backward's steps end without a second barrier (dSᵀ in two buffers; PWM_BOUNDED_ONE_BARRIER=0).
  int forward_rows32 = 1;
  bool one_barrier = true;
  // The backward leaves the bound test out where a query step's rows all reach past a warp's
  // keys (PWM_BOUNDED_MASK_SKIP=0 tests every element).
  bool mask_skip = true;
  // The backward's products two at a time (Sᵀ with dPᵀ, dV with dK) on its default path
  // (PWM_BOUNDED_BWD_PAIRED=0: one at a time).
  bool paired_products = true;
  // The paired backward holds its warp's K and V fragments in registers for the whole CTA
  // (PWM_BOUNDED_BWD_HOLD_KV=0: read at each use).
  bool hold_kv = true;
  // On sm_90 at Dh 64, the backward's Sᵀ and dPᵀ through wgmma (PWM_BOUNDED_WGMMA=0: mma.sync).
  bool wgmma = true;
  // With it, dV and dK through wgmma too (PWM_BOUNDED_WGMMA_RS=0: mma.sync), and with those dQ
  // (PWM_BOUNDED_WGMMA_DQ=0: mma.sync).
  bool wgmma_rs = true;
  bool wgmma_dq = true;
  // With dQ through wgmma and one barrier a step, the next step's Sᵀ and dPᵀ issued behind each
  // step's dQ (PWM_BOUNDED_BWD_AHEAD=0: at the step's own start).
  bool backward_ahead = true;
  // The forward through wgmma on sm_90 at Dh 64 (PWM_BOUNDED_WGMMA_FWD=0: mma.sync), with the
  // next tile's scores and softmax beside each tile's O += P V where PWM_BOUNDED_FWD_OVERLAP=1
  // (off by default: slower in round 51's A/B; else one product after the other).
  bool wgmma_forward = true;
  bool forward_overlap = false;
};

// Forward. q, k, v: bf16 [B, H, L, Dh] with the given strides (rows 16-byte aligned);
// bounds: int32 [B, L] in 1 ..= L; out: bf16 [B, L, H, Dh] contiguous; lse2: fp32 [B, H, L]
// (the base-2 log-sum-exp of each row's scaled scores, for the backward).
// Returns nullptr, or a static message (unsupported head dim or a CUDA launch error).
const char* bounded_attention_forward(const BoundedShape& s, const void* q, BhlStrides qs, const void* k, BhlStrides ks,
                                      const void* v, BhlStrides vs, const int32_t* bounds, void* out, float* lse2,
                                      void* stream);

// The backward's row statistic and dQ accumulator, in one pass over dO and O (both bf16
// [B, H, L, Dh], the given strides, rows 16-byte aligned): delta = rowsum(dO * O) in fp32
// ([B, H, L] contiguous), and dq_accum (fp32 [B, H, L, Dh] contiguous) zeroed.
const char* bounded_attention_prepare(const BoundedShape& s, const void* dout, BhlStrides dos, const void* out,
                                      BhlStrides os, float* delta, float* dq_accum, void* stream);

// Backward. dout: bf16 [B, H, L, Dh] with strides dos; delta: fp32 [B, H, L] = rowsum(dO * O);
// block_max, block_min: int32 [B, ceil(L / kBoundedBlock)], the largest and smallest bound of
// each row block (a partial last block counts its missing rows as 0);
// dq_accum: fp32 [B, H, L, Dh] contiguous, zeroed (dS K is added into it, unscaled);
// dk, dv: bf16 [B, H, L, Dh] with strides dks, dvs (rows 4-byte aligned; written).
const char* bounded_attention_backward(const BoundedShape& s, const void* q, BhlStrides qs, const void* k,
                                       BhlStrides ks, const void* v, BhlStrides vs, const void* dout, BhlStrides dos,
                                       const int32_t* bounds, const int32_t* block_max, const int32_t* block_min, const float* lse2,
                                       const float* delta, float* dq_accum, void* dk, BhlStrides dks, void* dv,
                                       BhlStrides dvs, void* stream);

// dq = scale * dq_accum rounded to bf16 (both [B, H, L, Dh] contiguous, 16-byte aligned).
const char* bounded_attention_finish_dq(const BoundedShape& s, const float* dq_accum, void* dq, void* stream);

}  // namespace pwm_fused
