// CUDA graphs for pwm's decode steps: capture one call of a Rust closure that issues libtorch
// kernels, then replay it with one launch. Also the stream plumbing both graphs and the
// optimizer's pipelined step (src/optim/pipeline.rs) use: markers (events) on the current
// stream, the current stream waiting for one, and switching libtorch's current stream to a side
// stream and back.
//
// tch 0.24 exposes no `at::cuda::CUDAGraph`, so this shim wraps it the way
// `torch.cuda.graph` does:
// 1. switch the current stream to a side stream from libtorch's pool (capture is illegal on
//    the legacy default stream) after it has waited for the current one;
// 2. run the step a few times there eagerly (warm-up: cuBLAS handles and workspaces for that
//    stream, lazily initialised kernels), then capture one run into a graph whose memory comes
//    from the graph's private pool of the caching allocator;
// 3. restore the previous stream, which waits for the side stream.
// `replay` launches the graph on the current stream, so it is ordered with the kernels tch
// issues before and after it.
//
// The step is a C callback (the Rust side passes a trampoline over its closure). Every entry
// point catches all C++ exceptions and reports them as text: nothing unwinds into Rust.
//
// Only device-generic c10 guards and events are used (they dispatch through libc10_cuda's
// registered guard implementation), so the shim references no CUDA runtime symbol itself and
// links against nothing but libtorch_cuda and libc10_cuda.
#include <ATen/cuda/CUDAGraph.h>
#include <c10/core/DeviceGuard.h>
#include <c10/core/Event.h>
#include <c10/core/StreamGuard.h>
#include <c10/cuda/CUDAStream.h>

#include <cstdint>
#include <cstring>
#include <exception>
#include <map>
#include <mutex>
#include <memory>
#include <string>

namespace {

void write_error(char* err, size_t err_len, const std::string& what) {
  if (err == nullptr || err_len == 0) {
    return;
  }
  const size_t n = std::min(what.size(), err_len - 1);
  std::memcpy(err, what.data(), n);
  err[n] = '\0';
}

// Runs `f`, turning any C++ exception into a message in `err`: returns f's result, or `failed`.
template <typename R, typename F>
R catching(char* err, size_t err_len, R failed, F f) {
  try {
    return f();
  } catch (const std::exception& e) {
    write_error(err, err_len, e.what());
  } catch (...) {
    write_error(err, err_len, "unknown C++ exception");
  }
  return failed;
}

// Makes `waiter` wait for the work queued so far on `producer` (device-side, no host sync).
void stream_wait(const c10::Stream& waiter, const c10::Stream& producer) {
  c10::Event ev(c10::DeviceType::CUDA);
  ev.record(producer);
  ev.block(waiter);
}

}  // namespace

extern "C" {

// The step to capture: returns 0 on success. `ctx` is the Rust closure.
typedef int (*pwm_graph_step)(void* ctx);

// Warms `step` up `warmup` times on a side stream of CUDA device `device`, captures one more
// call and returns the graph (free it with pwm_cuda_graph_free), or null with a message in
// `err` when the step failed or could not be captured (e.g. it synchronised with the host).
void* pwm_cuda_graph_capture(int device, pwm_graph_step step, void* ctx, int warmup, char* err, size_t err_len) {
  return catching<void*>(err, err_len, nullptr, [&]() -> void* {
    const auto dev = static_cast<c10::DeviceIndex>(device);
    c10::DeviceGuard device_guard(c10::Device(c10::DeviceType::CUDA, dev));
    const c10::Stream previous = c10::cuda::getCurrentCUDAStream(dev).unwrap();
    const c10::Stream side = c10::cuda::getStreamFromPool(false, dev).unwrap();
    stream_wait(side, previous);
    auto graph = std::make_unique<at::cuda::CUDAGraph>();
    {
      c10::StreamGuard stream_guard(side);
      for (int i = 0; i < warmup; ++i) {
        if (step(ctx) != 0) {
          write_error(err, err_len, "the step failed during warm-up");
          return nullptr;
        }
      }
      graph->capture_begin();
      const int rc = step(ctx);
      // End the capture even after a failed step, so the stream leaves capture mode.
      try {
        graph->capture_end();
      } catch (const std::exception& e) {
        write_error(err, err_len, rc != 0 ? "the step failed during capture" : e.what());
        return nullptr;
      }
      if (rc != 0) {
        write_error(err, err_len, "the step failed during capture");
        return nullptr;
      }
    }
    stream_wait(previous, side);
    return graph.release();
  });
}

// Replays a captured graph on the current stream. Returns 0, or -1 with a message in `err`.
int pwm_cuda_graph_replay(void* graph, char* err, size_t err_len) {
  return catching(err, err_len, -1, [&] {
    static_cast<at::cuda::CUDAGraph*>(graph)->replay();
    return 0;
  });
}

void pwm_cuda_graph_free(void* graph) {
  try {
    delete static_cast<at::cuda::CUDAGraph*>(graph);
  } catch (...) {
  }
}

// A marker recorded on the current stream of CUDA device `device` (free it with
// pwm_stream_marker_free), or null with a message in `err`. pwm_stream_marker_wait blocks the
// host until the work queued before the marker has finished, not the work queued after it: a
// decode loop reads one step's token while the next step already runs.
void* pwm_stream_marker_record(int device, char* err, size_t err_len) {
  return catching<void*>(err, err_len, nullptr, [&]() -> void* {
    const auto dev = static_cast<c10::DeviceIndex>(device);
    c10::DeviceGuard device_guard(c10::Device(c10::DeviceType::CUDA, dev));
    auto ev = std::make_unique<c10::Event>(c10::DeviceType::CUDA);
    ev->record(c10::cuda::getCurrentCUDAStream(dev).unwrap());
    return ev.release();
  });
}

int pwm_stream_marker_wait(void* marker, char* err, size_t err_len) {
  return catching(err, err_len, -1, [&] {
    static_cast<c10::Event*>(marker)->synchronize();
    return 0;
  });
}

// Makes the current stream of the marker's device wait (device-side, the host does not block)
// for the work queued before the marker.
int pwm_stream_marker_block_current(void* marker, char* err, size_t err_len) {
  return catching(err, err_len, -1, [&] {
    auto* ev = static_cast<c10::Event*>(marker);
    ev->block(c10::cuda::getCurrentCUDAStream(ev->device_index()).unwrap());
    return 0;
  });
}

// Makes a side stream of CUDA device `device` the current one, after it has waited for the work
// queued so far on the stream that was current; returns that stream (give it to
// pwm_side_stream_leave), or null with a message in `err`. The side stream is the same one at
// every call (one per device, from libtorch's pool of non-blocking streams), so the work issued
// there runs in order from one call to the next; libtorch's kernels on the current stream run
// beside it.
void* pwm_side_stream_enter(int device, char* err, size_t err_len) {
  return catching<void*>(err, err_len, nullptr, [&]() -> void* {
    const auto dev = static_cast<c10::DeviceIndex>(device);
    static std::mutex lock;
    static std::map<c10::DeviceIndex, c10::Stream> sides;
    c10::Stream side = [&] {
      std::lock_guard<std::mutex> guard(lock);
      auto it = sides.find(dev);
      if (it == sides.end()) it = sides.emplace(dev, c10::cuda::getStreamFromPool(false, dev).unwrap()).first;
      return it->second;
    }();
    auto previous = std::make_unique<c10::Stream>(c10::cuda::getCurrentCUDAStream(dev).unwrap());
    stream_wait(side, *previous);
    c10::cuda::setCurrentCUDAStream(c10::cuda::CUDAStream(side));
    return previous.release();
  });
}

// Makes `previous` (from pwm_side_stream_enter, freed here) the current stream again. It does
// not wait for the side stream: a marker recorded there says when its work is done.
int pwm_side_stream_leave(void* previous, char* err, size_t err_len) {
  std::unique_ptr<c10::Stream> stream(static_cast<c10::Stream*>(previous));
  return catching(err, err_len, -1, [&] {
    c10::cuda::setCurrentCUDAStream(c10::cuda::CUDAStream(*stream));
    return 0;
  });
}

void pwm_stream_marker_free(void* marker) {
  try {
    delete static_cast<c10::Event*>(marker);
  } catch (...) {
  }
}

}  // extern "C"
