// libtorch's Kineto profiler around pwm's own steps, for `pwm bench --profile`.
//
// tch exposes no profiler, and pwm's GPU time can only be explained from its own kernels (the
// PyTorch reference's profile says what PyTorch runs, not what pwm runs). This file starts and
// stops the same profiler `torch.profiler.profile` drives (CPU operator events, plus CUDA kernels
// through CUPTI when asked), hands every event (name, whether it ran on a device, duration) to a
// callback for the Rust side to aggregate, and can save the Chrome trace that Perfetto and
// TensorBoard's profiler plugin read.
//
// Only libtorch_cpu's headers are needed (no CUDA headers): the CUDA activity is Kineto's. Every
// entry point catches all C++ exceptions and reports them as a message and a negative status.
#include "shim_error.h"

#include <torch/csrc/autograd/profiler_kineto.h>

#include <cstdint>
#include <cstring>
#include <exception>
#include <set>
#include <string>

namespace {

namespace prof = torch::autograd::profiler;
namespace impl = torch::profiler::impl;

using pwm_shim::guarded;
using pwm_shim::write_error;

std::set<impl::ActivityType> activities(int with_cuda) {
  std::set<impl::ActivityType> a{impl::ActivityType::CPU};
  if (with_cuda != 0) {
    a.insert(impl::ActivityType::CUDA);
  }
  return a;
}

}  // namespace

extern "C" {

// One profiled event: its name, 1 when it ran on a device (a CUDA kernel, copy or memset),
// 0 for a CPU operator, and its duration in nanoseconds.
typedef void (*pwm_profile_event_fn)(void* ctx, const char* name, int on_device, uint64_t duration_ns);

// Starts collecting: CPU operators, plus CUDA activity when `with_cuda` is non-zero. Returns 0,
// or -1 with a message in `err` (e.g. a profiler already running).
int pwm_profiler_start(int with_cuda, char* err, size_t err_len) {
  return guarded(err, err_len, "starting the profiler", [&] {
    // Input shapes on: the trace then says which tensors a kernel's operator had (how a copy
    // or cast is told from another); profiled steps are never the measured ones.
    impl::ProfilerConfig config(impl::ProfilerState::KINETO, /*report_input_shapes=*/true);
    auto acts = activities(with_cuda);
    prof::prepareProfiler(config, acts);
    prof::enableProfiler(config, acts);
    return 0;
  });
}

// Stops collecting, calls `on_event` once per event, and saves the Chrome trace to
// `trace_path` unless it is null. Returns 0, or -1 with a message in `err`.
int pwm_profiler_stop(const char* trace_path, pwm_profile_event_fn on_event, void* ctx, char* err, size_t err_len) {
  return guarded(err, err_len, "stopping the profiler", [&] {
    auto result = prof::disableProfiler();
    if (!result) {
      write_error(err, err_len, "the profiler returned no result (was it started?)");
      return -1;
    }
    for (const auto& e : result->events()) {
      const std::string name = e.name();
      on_event(ctx, name.c_str(), e.deviceType() == c10::DeviceType::CPU ? 0 : 1, e.durationNs());
    }
    if (trace_path != nullptr) {
      result->save(trace_path);
    }
    return 0;
  });
}

}  // extern "C"
