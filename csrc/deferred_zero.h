// Gradients whose zeroing is deferred to the GEMM that writes them, for csrc/linear_grad.cpp
// (included there only: the registry lives in that shim).
//
// The engine zeroes its whole flat gradient buffer before every step's first backward: at the
// paper size 3 GB of bf16, 0.88 ms of an H100's step (benches/RESULTS.md, round 52), only for
// the weight-gradient GEMMs to add into those zeros (beta = 1) right after. With a gradient
// registered here as *deferred* (not zeroed), the first GEMM that writes it this step uses
// beta = 0 (it overwrites whatever the last step left, NaN included: ATen's addmm ignores the
// input at beta = 0), later ones add; `settle` zeroes the deferred gradients nothing wrote (a
// layer a task did not use) and says which gradients were written only in place, which the
// caller defers next time. A write this shim does not make in place (its fallback, where
// autograd adds the returned gradient) zeroes a still-deferred gradient first and disqualifies
// it.
//
// The first in-place write of a step overwrites every *registered* gradient, deferred or
// zeroed: the same sum either way, and the same GEMM kernels, which cuBLAS picks by beta
// (nvjet's `bz` and `badd` variants). So the first step after a start or a resume, which
// zeroes everything (nothing learned yet), runs the kernels of every later step, and a resumed
// run stays bit for bit on the uninterrupted one.
//
// What no registry can see: autograd adding into a deferred `.grad` through another node (a
// weight used outside these layers too, e.g. tied). src/optim/deferred_zero.rs defers only what
// the last step wrote in place and its tests compare every gradient against eager zeroing.
//
// Keyed by the gradient's data pointer (each slot of the flat buffer starts at its own
// address); registrations of several flat buffers may be pending at once.
#pragma once

#include <ATen/ATen.h>

#include <cstdint>
#include <mutex>
#include <unordered_map>

namespace deferred_zero {

struct Entry {
  at::Tensor grad;        // the slot's view, for zeroing it at settle
  bool pending = false;   // deferred (not zeroed) and not yet written this step
  bool touched = false;   // written this step
  bool in_place = true;   // every write this step was this shim's, in place
};

inline std::mutex& lock() {
  static std::mutex m;
  return m;
}

inline std::unordered_map<const void*, Entry>& entries() {
  static std::unordered_map<const void*, Entry> e;
  return e;
}

// Registers `grad` (deferred when `defer`) for the coming step.
inline void watch(const at::Tensor& grad, bool defer) {
  std::lock_guard<std::mutex> g(lock());
  Entry& e = entries()[grad.data_ptr()];
  e.grad = grad;
  e.pending = defer;
  e.touched = false;
  e.in_place = true;
}

// Whether the in-place write about to happen into `grad` overwrites it (beta = 0): it is
// registered and nothing wrote it yet this step (deferred, or zeroed at the step's start).
// Records the write.
inline bool overwrite(const at::Tensor& grad) {
  if (!grad.defined()) return false;
  std::lock_guard<std::mutex> g(lock());
  auto it = entries().find(grad.data_ptr());
  if (it == entries().end()) return false;
  const bool first = !it->second.touched;
  it->second.pending = false;
  it->second.touched = true;
  return first;
}

// Before autograd adds a gradient into `grad` the usual way: zeroes it if it is still deferred,
// and disqualifies it from deferral next step.
inline void before_autograd_adds(const at::Tensor& grad) {
  if (!grad.defined()) return;
  std::lock_guard<std::mutex> g(lock());
  auto it = entries().find(grad.data_ptr());
  if (it == entries().end()) return;
  if (it->second.pending) it->second.grad.zero_();
  it->second.pending = false;
  it->second.touched = true;
  it->second.in_place = false;
}

// After a backward: zeroes the gradients of `grads` still deferred, unregisters them and
// returns whether each was written this step, only in place by this shim (the ones worth
// deferring next step). Gradients never registered give false.
inline bool settle(const at::Tensor& grad, int64_t* zeroed) {
  std::lock_guard<std::mutex> g(lock());
  auto it = entries().find(grad.data_ptr());
  if (it == entries().end()) return false;
  if (it->second.pending) {
    it->second.grad.zero_();
    ++*zeroed;
  }
  const bool in_place = it->second.touched && it->second.in_place;
  entries().erase(it);
  return in_place;
}

}  // namespace deferred_zero
