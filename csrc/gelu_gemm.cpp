// The MLP's GELU inside cuBLASLt's GEMM epilogues, for csrc/linear_grad.cpp's training node
// (SharedInputLinears with the MLP inside), handed over as function pointers like the column
// sums (that file builds against CPU libtorch too):
//
//   forward, fc1:  g = gelu(x W1ᵀ + b1), with a = x W1ᵀ + b1 written alongside  (GELU_AUX_BIAS)
//   backward, fc2: da = gelu'(a) ⊙ (dy W2)                                      (DGELU)
//
// Unfused, GELU and its backward are passes of their own over the [rows, F] activations (for
// the paper's fine-tuning step 4 × 1651 rows × 8192, 1.7 and 2.5 ms a step on an H100,
// benches/RESULTS.md round 31). The epilogue GEMMs cuBLASLt offers are slower than its plain
// ones of the same shapes (7.9 against 6.8 ms a step forward, 8.3 against 7.0 backward, round
// 37), so the MLP nets about 2 ms of the 4.2. cuBLASLt's GELU is the tanh approximation, the
// model's (`gelu_new`). Numerics differ from the composition only in rounding: the epilogue
// applies GELU (and its derivative) to the fp32 accumulator, the composition to its bf16
// rounding.
//
// Each entry returns false, having done nothing, where it does not take the operands (dtype,
// layout, alignment, or no cuBLASLt algorithm for them); the caller then runs the composition.
// `PWM_GELU_EPILOGUE=0` makes both decline (the A/B switch of the benchmarks).
#include <ATen/ATen.h>
#include <ATen/cuda/CUDAContext.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <cublasLt.h>
#include <cuda_runtime.h>

#include <atomic>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <map>
#include <mutex>
#include <stdexcept>
#include <string>
#include <tuple>

namespace {

bool epilogue_enabled() {
  const char* v = std::getenv("PWM_GELU_EPILOGUE");
  return v == nullptr || std::strcmp(v, "0") != 0;
}

// Whether each shape's algorithm is chosen by timing the candidates (pwm_gelu_gemm_tuning; off
// in the deterministic mode: the heuristic's first choice, the same in every process).
std::atomic<bool> tuning{true};

// GEMMs that ran with a GELU epilogue (for the tests: that the fused path runs at all).
std::atomic<int64_t> epilogue_gemms{0};

void check(cublasStatus_t s, const char* what) {
  if (s != CUBLAS_STATUS_SUCCESS) throw std::runtime_error(std::string("cuBLASLt ") + what + ": status " + std::to_string(int(s)));
}

// A GEMM in cuBLAS's column-major terms: D [m, n] (leading dimension ldd) = op(A) op(B) with
// the epilogue's bias [m] and auxiliary matrix [m, n] (leading dimension ldd too). A row-major
// [r, c] tensor is a column-major [c, r] one.
struct Gemm {
  cublasOperation_t ta, tb;
  int64_t m, n, k;
  const void* a;
  int64_t lda;
  const void* b;
  int64_t ldb;
  void* d;
  int64_t ldd;
  cublasLtEpilogue_t epilogue;
  const void* bias;
  void* aux;
};

// RAII holders of the descriptors one call creates.
struct Descriptors {
  cublasLtMatmulDesc_t op = nullptr;
  cublasLtMatrixLayout_t a = nullptr, b = nullptr, d = nullptr;
  ~Descriptors() {
    if (d) cublasLtMatrixLayoutDestroy(d);
    if (b) cublasLtMatrixLayoutDestroy(b);
    if (a) cublasLtMatrixLayoutDestroy(a);
    if (op) cublasLtMatmulDescDestroy(op);
  }
};

template <typename T>
void set(cublasLtMatmulDesc_t desc, cublasLtMatmulDescAttributes_t attr, const T& value, const char* what) {
  check(cublasLtMatmulDescSetAttribute(desc, attr, &value, sizeof(value)), what);
}

// The algorithm for a problem, chosen once per shape and device (pointers are all 16-byte
// aligned here, which the key therefore leaves out): the fastest on the card of the heuristic's
// first kCandidates, timed at first use. The heuristic's own first choice was slower than
// cuBLAS's plain GEMMs of the same shapes: 8.0 against 6.8 ms a fine-tuning step forward, 8.6
// against 7.0 backward (benches/RESULTS.md round 35).
using AlgoKey = std::tuple<int, int, int, int64_t, int64_t, int64_t, int64_t, int64_t, int64_t, int>;
struct Choice {
  bool ok;
  cublasLtMatmulAlgo_t algo;
};
std::mutex algo_mutex;
std::map<AlgoKey, Choice> algos;
constexpr int kCandidates = 8;

cublasStatus_t launch(const Gemm& g, const Descriptors& ds, const cublasLtMatmulAlgo_t& algo, cudaStream_t stream) {
  const float one = 1.0f, zero = 0.0f;
  return cublasLtMatmul(at::cuda::getCurrentCUDABlasLtHandle(), ds.op, &one, g.a, ds.a, g.b, ds.b, &zero, g.d, ds.d, g.d,
                        ds.d, &algo, at::cuda::getCUDABlasLtWorkspace(), at::cuda::getCUDABlasLtWorkspaceSize(), stream);
}

// Device time of one launch of `algo` (the second of two, after one to warm up), or a negative
// value where it does not run.
float time_launch(const Gemm& g, const Descriptors& ds, const cublasLtMatmulAlgo_t& algo, cudaStream_t stream) {
  cudaEvent_t start, stop;
  if (cudaEventCreate(&start) != cudaSuccess) return -1.f;
  if (cudaEventCreate(&stop) != cudaSuccess) {
    cudaEventDestroy(start);
    return -1.f;
  }
  float ms = -1.f;
  if (launch(g, ds, algo, stream) == CUBLAS_STATUS_SUCCESS && cudaEventRecord(start, stream) == cudaSuccess &&
      launch(g, ds, algo, stream) == CUBLAS_STATUS_SUCCESS && cudaEventRecord(stop, stream) == cudaSuccess &&
      cudaEventSynchronize(stop) == cudaSuccess) {
    cudaEventElapsedTime(&ms, start, stop);
  }
  cudaEventDestroy(start);
  cudaEventDestroy(stop);
  cudaGetLastError();  // a candidate that failed to launch leaves no error behind
  return ms;
}

// The algorithm for `g` (looked up, or chosen now), or none where cuBLASLt has none for it.
Choice choose(const Gemm& g, const Descriptors& ds, int device, cudaStream_t stream) {
  const AlgoKey key{device, int(g.ta) * 2 + int(g.tb), int(g.epilogue), g.m, g.n, g.k, g.lda, g.ldb, g.ldd, g.bias != nullptr};
  std::lock_guard<std::mutex> lock(algo_mutex);
  auto it = algos.find(key);
  if (it != algos.end()) return it->second;
  cublasLtMatmulPreference_t pref = nullptr;
  check(cublasLtMatmulPreferenceCreate(&pref), "preference");
  const size_t workspace_size = at::cuda::getCUDABlasLtWorkspaceSize();
  cublasLtMatmulHeuristicResult_t results[kCandidates] = {};
  int found = 0;
  const bool asked = cublasLtMatmulPreferenceSetAttribute(pref, CUBLASLT_MATMUL_PREF_MAX_WORKSPACE_BYTES, &workspace_size,
                                                          sizeof(workspace_size)) == CUBLAS_STATUS_SUCCESS &&
                     cublasLtMatmulAlgoGetHeuristic(at::cuda::getCurrentCUDABlasLtHandle(), ds.op, ds.a, ds.b, ds.d, ds.d,
                                                    pref, kCandidates, results, &found) == CUBLAS_STATUS_SUCCESS;
  cublasLtMatmulPreferenceDestroy(pref);
  Choice choice{asked && found > 0, {}};
  if (choice.ok) {
    choice.algo = results[0].algo;
    // Timing needs the host to wait for the device: never inside a CUDA graph's capture, where
    // the heuristic's choice stands.
    cudaStreamCaptureStatus capturing = cudaStreamCaptureStatusNone;
    cudaStreamIsCapturing(stream, &capturing);
    float best = -1.f;
    const bool timed = tuning.load(std::memory_order_relaxed) && found > 1 && capturing == cudaStreamCaptureStatusNone;
    for (int i = 0; timed && i < found; ++i) {
      const float ms = time_launch(g, ds, results[i].algo, stream);
      if (ms >= 0.f && (best < 0.f || ms < best)) {
        best = ms;
        choice.algo = results[i].algo;
      }
    }
  }
  algos.emplace(key, choice);
  return choice;
}

// Runs `g` in bf16 with fp32 accumulation on the current stream; false where cuBLASLt has no
// algorithm for it (nothing launched).
bool run(const Gemm& g, int device) {
  Descriptors ds;
  check(cublasLtMatmulDescCreate(&ds.op, CUBLAS_COMPUTE_32F, CUDA_R_32F), "matmul descriptor");
  set(ds.op, CUBLASLT_MATMUL_DESC_TRANSA, g.ta, "transa");
  set(ds.op, CUBLASLT_MATMUL_DESC_TRANSB, g.tb, "transb");
  set(ds.op, CUBLASLT_MATMUL_DESC_EPILOGUE, g.epilogue, "epilogue");
  if (g.bias != nullptr) set(ds.op, CUBLASLT_MATMUL_DESC_BIAS_POINTER, g.bias, "bias pointer");
  set(ds.op, CUBLASLT_MATMUL_DESC_EPILOGUE_AUX_POINTER, g.aux, "aux pointer");
  set(ds.op, CUBLASLT_MATMUL_DESC_EPILOGUE_AUX_LD, g.ldd, "aux leading dimension");
  set(ds.op, CUBLASLT_MATMUL_DESC_EPILOGUE_AUX_DATA_TYPE, CUDA_R_16BF, "aux data type");
  const bool ta = g.ta == CUBLAS_OP_T, tb = g.tb == CUBLAS_OP_T;
  check(cublasLtMatrixLayoutCreate(&ds.a, CUDA_R_16BF, ta ? g.k : g.m, ta ? g.m : g.k, g.lda), "layout A");
  check(cublasLtMatrixLayoutCreate(&ds.b, CUDA_R_16BF, tb ? g.n : g.k, tb ? g.k : g.n, g.ldb), "layout B");
  check(cublasLtMatrixLayoutCreate(&ds.d, CUDA_R_16BF, g.m, g.n, g.ldd), "layout D");
  cudaStream_t stream = c10::cuda::getCurrentCUDAStream(device).stream();
  const Choice choice = choose(g, ds, device, stream);
  if (!choice.ok) return false;
  check(launch(g, ds, choice.algo, stream), "matmul");
  epilogue_gemms.fetch_add(1, std::memory_order_relaxed);
  return true;
}

bool aligned(const at::Tensor& t) { return reinterpret_cast<uintptr_t>(t.data_ptr()) % 16 == 0; }

// A bf16 CUDA matrix on `device` whose rows are contiguous, 16-byte aligned and a multiple of 8
// elements apart (cuBLASLt's fast kernels and its epilogue's auxiliary matrix need that).
bool operand(const at::Tensor& t, const at::Device& device, int64_t rows, int64_t cols) {
  return t.defined() && t.is_cuda() && t.device() == device && t.scalar_type() == at::kBFloat16 && t.dim() == 2 &&
         t.size(0) == rows && t.size(1) == cols && t.stride(1) == 1 && t.stride(0) == cols && cols % 8 == 0 && aligned(t);
}

// `GeluLinear` (csrc/linear_grad.cpp): g_out = gelu(x2 w1ᵀ + b1) and a_out = x2 w1ᵀ + b1 for
// x2 [rows, in], w1 [F, in], b1 [F]; g_out and a_out [rows, F], contiguous.
bool gelu_linear(const at::Tensor& x2, const at::Tensor& w1, const at::Tensor& b1, const at::Tensor& g_out,
                 const at::Tensor& a_out) {
  if (!epilogue_enabled() || !x2.defined() || !x2.is_cuda() || x2.dim() != 2 || w1.dim() != 2) return false;
  const at::Device device = x2.device();
  const int64_t rows = x2.size(0), in = x2.size(1), f = w1.size(0);
  const bool ok = operand(x2, device, rows, in) && operand(w1, device, f, in) && operand(g_out, device, rows, f) &&
                  operand(a_out, device, rows, f) && b1.defined() && b1.device() == device &&
                  b1.scalar_type() == at::kBFloat16 && b1.is_contiguous() && b1.numel() == f && aligned(b1) && rows > 0;
  if (!ok) return false;
  const c10::cuda::CUDAGuard guard(device);
  // Column-major: D [F, rows] = W1ᵀ-as-stored [in, F]ᵀ · X-as-stored [in, rows].
  const Gemm g{CUBLAS_OP_T, CUBLAS_OP_N, f, rows, in, w1.data_ptr(), in, x2.data_ptr(), in, g_out.data_ptr(), f,
               CUBLASLT_EPILOGUE_GELU_AUX_BIAS, b1.data_ptr(), a_out.data_ptr()};
  return run(g, device.index());
}

// Whether the backward's epilogue also forms fc1's bias gradient (DGELU_BGRAD): off unless
// PWM_GELU_BGRAD=1. It is correct (tests/linear_grad.rs) but cuBLASLt's kernels for it made the
// fine-tuning step 7 ms slower on an H200 (131.8 against 124.6 ms, benches/RESULTS.md round 40),
// where the column sums it replaces take about 0.9 ms.
bool bgrad_enabled() {
  const char* v = std::getenv("PWM_GELU_BGRAD");
  return v != nullptr && std::strcmp(v, "0") != 0;
}

// GEMMs that formed fc1's bias gradient in their epilogue (for the tests).
std::atomic<int64_t> bgrad_gemms{0};

// `DgeluLinear` (csrc/linear_grad.cpp): da_out = gelu'(a) ⊙ (dy2 w2) for dy2 [rows, out],
// w2 [out, F] and the pre-activation a [rows, F]; da_out [rows, F], contiguous. With db_out
// defined ([F], bf16, contiguous) and PWM_GELU_BGRAD=1 the same epilogue also writes db_out =
// Σ_rows da_out, fc1's bias gradient (DGELU_BGRAD), where cuBLASLt has an algorithm for that.
// Returns 0 (declined, nothing done), 1 (da_out written) or 2 (da_out and db_out written).
int dgelu_linear(const at::Tensor& dy2, const at::Tensor& w2, const at::Tensor& a, const at::Tensor& da_out,
                 const at::Tensor& db_out) {
  if (!epilogue_enabled() || !dy2.defined() || !dy2.is_cuda() || dy2.dim() != 2 || w2.dim() != 2) return 0;
  const at::Device device = dy2.device();
  const int64_t rows = dy2.size(0), out = dy2.size(1), f = w2.size(1);
  const bool ok = operand(dy2, device, rows, out) && operand(w2, device, out, f) && operand(a, device, rows, f) &&
                  operand(da_out, device, rows, f) && rows > 0;
  if (!ok) return 0;
  const c10::cuda::CUDAGuard guard(device);
  // Column-major: D [F, rows] = W2-as-stored [F, out] · dY-as-stored [out, rows]; the bias
  // gradient sums D over its columns, i.e. over the rows of da.
  Gemm g{CUBLAS_OP_N, CUBLAS_OP_N, f, rows, out, w2.data_ptr(), f, dy2.data_ptr(), out, da_out.data_ptr(), f,
         CUBLASLT_EPILOGUE_DGELU, nullptr, const_cast<void*>(a.data_ptr())};
  const bool db_ok = db_out.defined() && db_out.device() == device && db_out.scalar_type() == at::kBFloat16 &&
                     db_out.is_contiguous() && db_out.numel() == f && aligned(db_out);
  if (db_ok && bgrad_enabled()) {
    Gemm with_db = g;
    with_db.epilogue = CUBLASLT_EPILOGUE_DGELU_BGRAD;
    with_db.bias = db_out.data_ptr();
    if (run(with_db, device.index())) {
      bgrad_gemms.fetch_add(1, std::memory_order_relaxed);
      return 2;
    }
  }
  return run(g, device.index()) ? 1 : 0;
}

}  // namespace

extern "C" {

// The two epilogue GEMMs, for pwm_linear_grad_use_gelu_gemms (csrc/linear_grad.cpp).
void* pwm_fused_gelu_linear() { return reinterpret_cast<void*>(&gelu_linear); }
void* pwm_fused_dgelu_linear() { return reinterpret_cast<void*>(&dgelu_linear); }

// Chooses each new shape's algorithm by timing (on != 0) or by the heuristic's first choice.
void pwm_gelu_gemm_tuning(int on) { tuning.store(on != 0, std::memory_order_relaxed); }

// How many backward GEMMs formed fc1's bias gradient in their epilogue so far.
int64_t pwm_gelu_bgrad_gemms() { return bgrad_gemms.load(std::memory_order_relaxed); }

// How many GEMMs ran with a GELU epilogue so far.
int64_t pwm_gelu_epilogue_gemms() { return epilogue_gemms.load(std::memory_order_relaxed); }

}  // extern "C"
