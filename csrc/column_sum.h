// Launcher of the bias gradients' column sums (csrc/column_sum.cu), called by csrc/fused_ops.cpp
// for csrc/linear_grad.cpp. Plain pointers and the stream as `void*`, like csrc/fused_qk.h.
#pragma once

#include <cstdint>

namespace pwm_fused {

// The row chunks `column_sum_bf16` splits a [rows, cols] input into on `device`: the rows of its
// fp32 workspace [splits, cols].
int column_sum_splits(int64_t rows, int64_t cols, int device);

// out[c] = (accumulate ? out[c] : 0) + Σ_r x[r][c] for a bf16 [rows, cols] matrix whose rows are
// `ld` elements apart: each of `splits` chunks of rows summed in fp32 into `partial`, then the
// chunks in order (the same result at every launch), rounded once to bf16 into `out` [cols].
// x 16-byte aligned, cols and ld multiples of 8. Returns nullptr, or a static message.
const char* column_sum_bf16(const void* x, int64_t rows, int64_t cols, int64_t ld, int splits, float* partial,
                            void* out, bool accumulate, void* stream);

}  // namespace pwm_fused
