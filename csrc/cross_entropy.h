// Launchers of the row-wise cross-entropy kernels (csrc/cross_entropy.cu), called by
// csrc/cross_entropy_ops.cpp. Plain pointers and the stream as `void*`, like csrc/fused_qk.h.
#pragma once

#include <cstdint>

namespace pwm_fused {

// loss[r] = logsumexp(x[r]) - x[r][label[r]] (0 where label[r] == ignore_index, NaN where the
// label is outside 0 .. V-1) and lse[r] = logsumexp(x[r]), in fp32, for bf16 logits x [rows, V]
// whose rows are `ld` elements apart (unit column stride). Returns nullptr, or a static message.
const char* cross_entropy_forward(const void* x, int64_t rows, int64_t V, int64_t ld, const int64_t* labels,
                                  int64_t ignore_index, float* loss, float* lse, void* stream);

// dx[r][v] = g[r] * (exp(x[r][v] - lse[r]) - [v == label[r]]) in bf16 (0 for an ignored row),
// with the columns V .. ld_out-1 of each row set to 0. dx rows are `ld_out` >= V apart.
const char* cross_entropy_backward(const void* x, int64_t rows, int64_t V, int64_t ld, const int64_t* labels,
                                   int64_t ignore_index, const float* g, const float* lse, void* dx, int64_t ld_out,
                                   void* stream);

}  // namespace pwm_fused
