// Launcher of the fused three-way residual sum (csrc/fused_add.cu), called by csrc/fused_ops.cpp.
// Plain pointers and the stream as `void*`, like csrc/fused_qk.h. `dtype`: 0 fp32, 1 bf16, 2 fp16.
#pragma once

#include <cstdint>

namespace pwm_fused {

// out = a + b + c over `n` contiguous elements, summed in fp32 and rounded once.
// Returns nullptr, or a static message (unsupported dtype or a CUDA launch error).
const char* add3_forward(int dtype, int64_t n, const void* a, const void* b, const void* c, void* out, void* stream);

// The widest row `add3_layer_norm_forward` normalises (256 threads x 16 values).
constexpr int64_t kAdd3NormMaxDim = 4096;

// x_out = a + b + c (as `add3_forward`) and h_out = LayerNorm(x_out) with
// weight `w` and `bias` ([dim]) over each of `rows` contiguous rows of `dim`, statistics in fp32.
// `b_broadcast`: `b` is one row of `dim`, added to every row (a block's output-projection bias
// when its two output GEMMs run as one, src/model/block.rs).
const char* add3_layer_norm_forward(int dtype, int64_t rows, int64_t dim, const void* a, const void* b, bool b_broadcast,
                                    const void* c, const void* w, const void* bias, float eps, void* x_out, void* h_out,
                                    void* stream);

// The blocks `add3_layer_norm_backward` runs for `rows` rows on `device`: the rows of its fp32
// workspaces `part_w` and `part_b` [splits, dim].
int add3_layer_norm_backward_splits(int64_t rows, int device);

// The backward of `add3_layer_norm_forward` over `rows` contiguous rows of `dim` (a multiple of
// 8, at most kAdd3NormMaxDim; bf16 or fp16, 16-byte aligned): g_out = dx + LayerNorm's backward
// of dh at x (the gradient of each summand; `dx`, the gradient from x's other reader, may be
// null), and the weight and bias gradients dw, db [dim] in fp32, summed over the rows in an order
// fixed by `splits`. The statistics are recomputed from x. Returns nullptr, or a static message.
const char* add3_layer_norm_backward(int dtype, int64_t rows, int64_t dim, const void* x, const void* w, const void* dh,
                                     const void* dx, float eps, void* g_out, int splits, float* part_w, float* part_b,
                                     float* dw, float* db, void* stream);

}  // namespace pwm_fused
