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

// Inference only: x_out = a + b + c (as `add3_forward`) and h_out = LayerNorm(x_out) with
// weight `w` and `bias` ([dim]) over each of `rows` contiguous rows of `dim`, statistics in fp32.
// `b_broadcast`: `b` is one row of `dim`, added to every row (a block's output-projection bias
// when its two output GEMMs run as one, src/model/block.rs).
const char* add3_layer_norm_forward(int dtype, int64_t rows, int64_t dim, const void* a, const void* b, bool b_broadcast,
                                    const void* c, const void* w, const void* bias, float eps, void* x_out, void* h_out,
                                    void* stream);

}  // namespace pwm_fused
