// Launcher of the split-key decode attention kernels (csrc/decode_attention.cu), called by
// csrc/fused_ops.cpp for the fixed-shape steps of src/model/decode.rs: a chunk of T <= 32 query
// rows (one text token, a 30-token frame, the action queries) attends over the whole KV-cache
// capacity with an additive mask. At batch 1 the masked SDPA runs such a step on one tile of
// queries per head, i.e. 32 CTAs walking all cached keys in turn; here every 64-key split of
// every head is its own CTA (hundreds of them), and a second kernel merges the splits by their
// log-sum-exp. Splits at or beyond the filled length (read on the device) do no work.
#pragma once

#include <cstdint>

namespace pwm_fused {

// Keys per split and the most query rows a step may have.
constexpr int kDecodeSplitKeys = 64;
constexpr int kDecodeMaxRows = 32;

struct DecodeShape {
  int batch, heads, rows, capacity, head_dim;
  // Nonzero: the split kernel on the tensor cores (mma.sync, sm_80 and later), else on the
  // CUDA cores.
  int tensor_cores;
  float scale;
  // Strides in elements: q [B, H, T, Dh], k and v [B, H, M, Dh] (head dim contiguous);
  // the mask [B or 1, 1, T, M] (key dim contiguous; batch stride 0 when shared); the output
  // [B, T, H * Dh] (heads side by side; its rows may lie wider apart, inside a larger buffer).
  int64_t q_b, q_h, q_t, k_b, k_h, k_m, v_b, v_h, v_m, mask_b, mask_t, out_b, out_t;
};

// q, k, v, mask: bf16. kv_end: int64 scalar on the device, the first key column no row can see
// (the filled length plus T). partial: fp32 [B, H, S, T, Dh] and stats: fp32 [B, H, S, T, 2]
// workspace, S = ceil(M / kDecodeSplitKeys); out: bf16 [B, T, H * Dh] with the strides of `s`.
// Returns nullptr, or a static message (unsupported shape or a CUDA launch error).
const char* decode_attention(const DecodeShape& s, const void* q, const void* k, const void* v, const void* mask,
                             const int64_t* kv_end, float* partial, float* stats, void* out, void* stream);

}  // namespace pwm_fused
