// Launcher of the greedy text head of a decode step (csrc/greedy_head.cu), called by
// csrc/fused_ops.cpp for src/runtime/greedy_head.rs: the next token of each batch row as the
// argmax of its logits over a contiguous slice of the LM head's rows, without writing the logits.
#pragma once

#include <cstdint>

namespace pwm_fused {

// The most batch rows one launch takes (the batched planner's samples).
constexpr int kGreedyMaxBatch = 8;
// Rows of the head one CTA scores; the partial workspace holds one (value, index) pair per CTA
// and batch row.
constexpr int kGreedyRowsPerBlock = 64;

// ids[b] = lo + argmax_j bf16(h[b] . w[j] + bias[j]) for j < n (the first index among equal
// maxima, as torch.argmax), dot products in fp32, each logit rounded to bf16 before it is
// compared (what `linear` then `argmax` computes in bf16).
// h: bf16 [batch, dim] rows `h_stride` apart; w: bf16 [n, dim] rows `w_stride` apart; bias: bf16
// [n]. dim, h_stride and w_stride multiples of 8, h and w 16-byte aligned. partial_val,
// partial_idx: [batch, ceil(n / kGreedyRowsPerBlock)] workspace. ids: int64 [batch].
// Returns nullptr, or a static message (unsupported shape or a CUDA launch error).
const char* greedy_head(int batch, int64_t n, int dim, const void* h, int64_t h_stride, const void* w, int64_t w_stride,
                        const void* bias, int64_t lo, float* partial_val, int* partial_idx, int64_t* ids, void* stream);

}  // namespace pwm_fused
