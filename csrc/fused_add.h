// Launcher of the fused three-way residual sum (csrc/fused_add.cu), called by csrc/fused_ops.cpp.
// Plain pointers and the stream as `void*`, like csrc/fused_qk.h. `dtype`: 0 fp32, 1 bf16, 2 fp16.
#pragma once

#include <cstdint>

namespace pwm_fused {

// out = a + b + c over `n` contiguous elements, summed in fp32 and rounded once.
// Returns nullptr, or a static message (unsupported dtype or a CUDA launch error).
const char* add3_forward(int dtype, int64_t n, const void* a, const void* b, const void* c, void* out, void* stream);

}  // namespace pwm_fused
