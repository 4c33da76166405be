// Peak-memory statistics of libtorch's CUDA caching allocator, for `pwm bench`.
//
// tch exposes no allocator statistics, so this file reads them the way
// `torch.cuda.max_memory_allocated()` does: the device allocator registered for CUDA (the
// caching allocator of libc10_cuda) reports `DeviceStats`, whose `allocated_bytes[AGGREGATE]`
// and `reserved_bytes[AGGREGATE]` carry current and peak values.
//
// Only c10's core headers are used (no CUDA headers, no link to libc10_cuda at build time):
// `c10::getDeviceAllocator(kCUDA)` finds the allocator libc10_cuda registered when it was
// loaded. Every entry point catches all C++ exceptions (no CUDA device, allocator not
// registered or not initialised yet) and reports failure with a negative value, so the Rust
// side can fall back to another method.
#include <c10/core/CachingDeviceAllocator.h>
#include <c10/core/DeviceType.h>

#include <cstdint>

namespace {

c10::DeviceAllocator* cuda_allocator() {
  auto* a = c10::getDeviceAllocator(c10::DeviceType::CUDA);
  if (a == nullptr || !a->initialized()) {
    return nullptr;
  }
  return a;
}

constexpr size_t kAggregate = static_cast<size_t>(c10::CachingAllocator::StatType::AGGREGATE);

}  // namespace

extern "C" {

// Fills out[0..4] with allocated current, allocated peak, reserved current, reserved peak
// (bytes) of CUDA device `device`. Returns 0 on success, -1 when the statistics are not
// available (no CUDA allocator, not initialised, invalid device).
int pwm_cuda_memory_stats(int device, int64_t* out) {
  try {
    auto* a = cuda_allocator();
    if (a == nullptr || out == nullptr) {
      return -1;
    }
    const auto s = a->getDeviceStats(static_cast<c10::DeviceIndex>(device));
    out[0] = s.allocated_bytes[kAggregate].current;
    out[1] = s.allocated_bytes[kAggregate].peak;
    out[2] = s.reserved_bytes[kAggregate].current;
    out[3] = s.reserved_bytes[kAggregate].peak;
    return 0;
  } catch (...) {
    return -1;
  }
}

// Resets the peak statistics of CUDA device `device` to the current values. Returns 0 on
// success, -1 when the allocator is not available.
int pwm_cuda_reset_peak_stats(int device) {
  try {
    auto* a = cuda_allocator();
    if (a == nullptr) {
      return -1;
    }
    a->resetPeakStats(static_cast<c10::DeviceIndex>(device));
    return 0;
  } catch (...) {
    return -1;
  }
}

}  // extern "C"
