// Exact attention for the PWM mask without a mask tensor, for src/runtime/prefix_attention.rs
// (the method and its proof: docs/ATTENTION.md).
//
// Every row of a prefix-shaped layout sees the keys [0, i] (causal) plus, inside a frame span,
// the later keys of its own span (the lookahead). Both parts are causal flash attention calls:
// the whole sequence with is_causal, and each span's lookahead with its rows and keys reversed
// (row p sees keys p+1 .. end: reversed, that is a causal triangle once the span's last row and
// first key are dropped). The two results merge through their logsumexps; the backward is the
// flash backward of each part called with the MERGED output and logsumexp (the ring-attention
// identity: P = exp(S - lse_total) and D = rowsum(dO * O_total) are what each part's softmax
// gradient needs), then the span parts' gradients are scattered back.
//
// tch can neither define autograd functions nor call the flash entry points with an external
// output and logsumexp, hence a C++ `torch::autograd::Function`. Only ATen calls: the same file
// builds against CPU and CUDA libtorch. Every entry point catches all C++ exceptions and reports
// them as a message and status -1.
#include "shim_error.h"

#include <torch/csrc/autograd/custom_function.h>

#include <ATen/ATen.h>

#include <array>
#include <cstring>
#include <exception>
#include <stdexcept>
#include <string>
#include <tuple>
#include <vector>

namespace {

using torch::autograd::AutogradContext;
using torch::autograd::variable_list;

using pwm_shim::guarded;

void require(bool ok, const std::string& what) {
  if (!ok) throw std::invalid_argument(what);
}

// Which causal kernel runs: the CPU flash kernel; on CUDA FlashAttention-2 (fp16/bf16) or the
// memory-efficient kernel (fp32, which flash does not take). All three return the logsumexp and
// have a backward that takes the output and logsumexp from outside.
enum class Backend { Cpu, Flash, Efficient };

Backend backend_of(const at::Tensor& q) {
  if (!q.is_cuda()) return Backend::Cpu;
  return q.scalar_type() == at::kFloat ? Backend::Efficient : Backend::Flash;
}

// The efficient kernel pads its logsumexp rows to a multiple of 32 (its backward reads that layout).
constexpr int64_t kEfficientLseAlign = 32;

struct Causal {
  at::Tensor out;  // [N, H, T, Dh]
  at::Tensor lse;  // [N, H, T] fp32, natural log
};

// Causal attention (top-left triangle, square) of [N, H, T, Dh] inputs.
Causal causal_forward(Backend be, const at::Tensor& q, const at::Tensor& k, const at::Tensor& v, double scale) {
  const int64_t t = q.size(2);
  switch (be) {
    case Backend::Cpu: {
      auto r = at::_scaled_dot_product_flash_attention_for_cpu(q, k, v, 0.0, true, {}, scale);
      return {std::get<0>(r), std::get<1>(r)};
    }
    case Backend::Flash: {
      auto r = at::_scaled_dot_product_flash_attention(q, k, v, 0.0, true, false, scale);
      return {std::get<0>(r), std::get<1>(r)};
    }
    case Backend::Efficient: {
      auto r = at::_scaled_dot_product_efficient_attention(q, k, v, {}, true, 0.0, true, scale);
      return {std::get<0>(r), std::get<1>(r).narrow(2, 0, t)};
    }
  }
  throw std::logic_error("unknown backend");
}

// The causal backward with an external output and logsumexp ([N, H, T] fp32).
std::tuple<at::Tensor, at::Tensor, at::Tensor> causal_backward(Backend be, const at::Tensor& dout, const at::Tensor& q,
                                                               const at::Tensor& k, const at::Tensor& v,
                                                               const at::Tensor& out, const at::Tensor& lse,
                                                               double scale) {
  const int64_t t = q.size(2);
  switch (be) {
    case Backend::Cpu:
      return at::_scaled_dot_product_flash_attention_for_cpu_backward(dout, q, k, v, out, lse.contiguous(), 0.0, true, {},
                                                                      scale);
    case Backend::Flash: {
      // Dense (not nested) inputs: no cumulative lengths; without dropout the RNG state is unused.
      const at::Tensor none;
      const at::Tensor rng = at::empty({}, q.options().dtype(at::kLong).device(at::kCPU));
      return at::_scaled_dot_product_flash_attention_backward(dout, q, k, v, out, lse.contiguous(), none, none, t, t,
                                                              0.0, true, rng, rng, scale);
    }
    case Backend::Efficient: {
      const int64_t padded = (t + kEfficientLseAlign - 1) / kEfficientLseAlign * kEfficientLseAlign;
      at::Tensor lse_pad = at::zeros({lse.size(0), lse.size(1), padded}, lse.options());
      lse_pad.narrow(2, 0, t).copy_(lse);
      const at::Tensor rng = at::empty({}, q.options().dtype(at::kLong).device(at::kCPU));
      auto r = at::_scaled_dot_product_efficient_attention_backward(dout, q, k, v, at::Tensor(), out, lse_pad, rng, rng,
                                                                    0.0, {true, true, true, false}, true, scale);
      return {std::get<0>(r), std::get<1>(r), std::get<2>(r)};
    }
  }
  throw std::logic_error("unknown backend");
}

// [B, H, L, Dh] → rows [B*L, H, Dh] (row b*L + i), the layout the span indices address.
at::Tensor rows_of(const at::Tensor& x) {
  return x.permute({0, 2, 1, 3}).reshape({x.size(0) * x.size(2), x.size(1), x.size(3)});
}

// Rows [B*L, H, Dh] → [B, H, L, Dh] (a view with [B, L, H, Dh] memory, as SDPA outputs are).
at::Tensor heads_of(const at::Tensor& rows, int64_t b, int64_t l) {
  return rows.view({b, l, rows.size(1), rows.size(2)}).permute({0, 2, 1, 3});
}

// Gathers `idx` (flattened [n * T] row indices) of rows [B*L, H, Dh] into [n, H, T, Dh].
at::Tensor gather(const at::Tensor& rows, const at::Tensor& idx, int64_t n) {
  const int64_t t = idx.numel() / n;
  return rows.index_select(0, idx).view({n, t, rows.size(1), rows.size(2)}).permute({0, 2, 1, 3});
}

// [n, H, T, Dh] → [n*T, H, Dh] in the order of the gather's indices.
at::Tensor flat(const at::Tensor& x) {
  return x.permute({0, 2, 1, 3}).reshape({x.size(0) * x.size(2), x.size(1), x.size(3)});
}

// One group of spans of equal length F: the lookahead's query rows and key rows, each [n*(F-1)].
struct Group {
  at::Tensor query_rows, key_rows;
  int64_t n;
};

// `spans`: int64 [n, F] flattened row indices (b*L + start + r, r ascending) of n spans.
// Reversed, row r' = F-1-r of a span sees r' - 1 .. 0 of the others: drop the reversed first
// row (the span's last, which has no lookahead) from the queries and the reversed last key (the
// span's first) from the keys, and the lookahead is a causal (F-1)×(F-1) triangle.
Group group_of(const at::Tensor& spans) {
  const int64_t f = spans.size(1);
  const at::Tensor rev = spans.flip({1});
  return {rev.narrow(1, 1, f - 1).reshape({-1}), rev.narrow(1, 0, f - 1).reshape({-1}), spans.size(0)};
}

void check_inputs(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v, const std::vector<at::Tensor>& spans) {
  require(q.dim() == 4 && q.sizes() == k.sizes() && q.sizes() == v.sizes(), "q, k and v must be [B, H, L, Dh] of one shape");
  for (const at::Tensor* t : {&k, &v}) {
    require(t->device() == q.device() && t->scalar_type() == q.scalar_type(), "q, k and v must share a device and a dtype");
  }
  // The caller checks the row indices on the host (reading them here would stall the GPU every layer).
  for (const at::Tensor& s : spans) {
    require(s.dim() == 2 && s.size(1) >= 2 && s.scalar_type() == at::kLong && s.device() == q.device(),
            "every span group must be int64 [n, F >= 2] on q's device");
  }
}

struct PrefixAttention : public torch::autograd::Function<PrefixAttention> {
  static at::Tensor forward(AutogradContext* ctx, const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
                            std::vector<at::Tensor> spans, double scale) {
    check_inputs(q, k, v, spans);
    const Backend be = backend_of(q);
    const int64_t b = q.size(0), l = q.size(2);
    const Causal whole = causal_forward(be, q, k, v, scale);
    at::Tensor out_rows = rows_of(whole.out).clone();
    at::Tensor lse_rows = whole.lse.permute({0, 2, 1}).reshape({b * l, q.size(1)}).clone();  // [B*L, H]
    const at::Tensor qr = rows_of(q), kr = rows_of(k), vr = rows_of(v);
    for (const at::Tensor& s : spans) {
      if (s.size(0) == 0) continue;
      const Group g = group_of(s);
      const Causal look = causal_forward(be, gather(qr, g.query_rows, g.n), gather(kr, g.key_rows, g.n),
                                         gather(vr, g.key_rows, g.n), scale);
      const at::Tensor lse2 = look.lse.permute({0, 2, 1}).reshape({-1, q.size(1)});
      const at::Tensor lse1 = lse_rows.index_select(0, g.query_rows);
      const at::Tensor lse = at::logaddexp(lse1, lse2);
      const at::Tensor w1 = (lse1 - lse).exp().unsqueeze(-1), w2 = (lse2 - lse).exp().unsqueeze(-1);
      const at::Tensor o1 = out_rows.index_select(0, g.query_rows).to(at::kFloat);
      const at::Tensor merged = o1 * w1 + flat(look.out).to(at::kFloat) * w2;
      out_rows.index_copy_(0, g.query_rows, merged.to(q.scalar_type()));
      lse_rows.index_copy_(0, g.query_rows, lse);
    }
    const at::Tensor out = heads_of(out_rows, b, l);
    ctx->save_for_backward({q, k, v, out_rows, lse_rows});
    ctx->saved_data["spans"] = spans;
    ctx->saved_data["scale"] = scale;
    return out;
  }

  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    const auto saved = ctx->get_saved_variables();
    const at::Tensor &q = saved[0], &k = saved[1], &v = saved[2], &out_rows = saved[3], &lse_rows = saved[4];
    const std::vector<at::Tensor> spans = ctx->saved_data["spans"].toTensorVector();
    const double scale = ctx->saved_data["scale"].toDouble();
    const Backend be = backend_of(q);
    const int64_t b = q.size(0), h = q.size(1), l = q.size(2);
    // Undefined where autograd knows the gradient is zero.
    const at::Tensor dout = grads[0].defined() ? grads[0].to(q.scalar_type()) : at::zeros_like(q);
    const at::Tensor lse = lse_rows.view({b, l, h}).permute({0, 2, 1});
    auto [dq, dk, dv] = causal_backward(be, dout, q, k, v, heads_of(out_rows, b, l), lse, scale);
    if (spans.empty()) return {dq, dk, dv, at::Tensor(), at::Tensor()};
    at::Tensor dqr = rows_of(dq), dkr = rows_of(dk), dvr = rows_of(dv);
    const at::Tensor qr = rows_of(q), kr = rows_of(k), vr = rows_of(v), dor = rows_of(dout);
    for (const at::Tensor& s : spans) {
      if (s.size(0) == 0) continue;
      const Group g = group_of(s);
      const at::Tensor lse_g = lse_rows.index_select(0, g.query_rows).view({g.n, -1, h}).permute({0, 2, 1});
      auto [gq, gk, gv] = causal_backward(be, gather(dor, g.query_rows, g.n), gather(qr, g.query_rows, g.n),
                                          gather(kr, g.key_rows, g.n), gather(vr, g.key_rows, g.n),
                                          gather(out_rows, g.query_rows, g.n), lse_g, scale);
      // Rows are distinct within and across groups, so the adds never collide.
      dqr = dqr.index_add(0, g.query_rows, flat(gq).to(dqr.scalar_type()));
      dkr = dkr.index_add(0, g.key_rows, flat(gk).to(dkr.scalar_type()));
      dvr = dvr.index_add(0, g.key_rows, flat(gv).to(dvr.scalar_type()));
    }
    // No gradient for the span indices nor the scale.
    return {heads_of(dqr, b, l), heads_of(dkr, b, l), heads_of(dvr, b, l), at::Tensor(), at::Tensor()};
  }
};

}  // namespace

extern "C" {

// Attention of q, k, v (`at::Tensor*` [B, H, L, Dh] of one dtype and device) over the prefix
// layout given by `n_groups` span groups (`at::Tensor*` int64 [n, F], see `group_of`), with
// autograd; on success `*out` is a new `at::Tensor*` [B, H, L, Dh] the caller owns. Returns 0, or
// -1 with a message in `err`.
int pwm_prefix_attention(void* q, void* k, void* v, void** groups, int64_t n_groups, double scale, void** out,
                         char* err, size_t err_len) {
  return guarded(err, err_len, "prefix attention", [&] {
    std::vector<at::Tensor> spans;
    spans.reserve(size_t(n_groups));
    for (int64_t i = 0; i < n_groups; ++i) spans.push_back(*static_cast<at::Tensor*>(groups[i]));
    at::Tensor y = PrefixAttention::apply(*static_cast<at::Tensor*>(q), *static_cast<at::Tensor*>(k),
                                          *static_cast<at::Tensor*>(v), std::move(spans), scale);
    *out = new at::Tensor(std::move(y));
    return 0;
  });
}

}  // extern "C"
