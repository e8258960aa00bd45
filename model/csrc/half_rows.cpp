// Products of f16 feature rows with f32 vectors, as autograd functions whose backward
// reads the same f16 rows: the follower's attention over views and candidates without a
// copy of the features, neither made for the forward nor held for the backward. Row
// (b, n) is D values of an f16 `table` starting at `offsets[b, n]` (-1: an all-zero
// row), each kept where bit (b·N + n)·D + d of `mask` is set (an empty mask: all kept):
//
//   rows_dot(v, x, s)[b, n] = s · Σ_d v[b, n, d] · x[b, d]      (attention scores)
//   rows_mix(v, w, s)[b, d] = s · Σ_n w[b, n] · v[b, n, d]      (attended feature)
//
// Each is the other's backward: ∂rows_dot/∂x is rows_mix with the output gradient as w,
// ∂rows_mix/∂w is rows_dot with the output gradient as x. `v` never requires gradient
// (features are inputs). Accumulation is in f32; AVX2 + F16C when the CPU has them, a
// scalar loop otherwise; over the batch on libtorch's OpenMP threads. Called from Rust through the C functions at the end, which take
// and return tch's tensor handles (`at::Tensor*`) and never let an exception cross.

#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <c10/util/Half.h>
#include <torch/csrc/autograd/custom_function.h>

#include <cstdint>
#include <cstring>
#include <string>

#if defined(__x86_64__)
#include <immintrin.h>
#endif

namespace {

using torch::autograd::AutogradContext;
using torch::autograd::variable_list;

inline float half_to_float(uint16_t h) { return c10::detail::fp16_ieee_to_fp32_value(h); }

// One row's view: its values and, when masked, its first mask bit.
struct Row {
  const uint16_t* v;
  const uint8_t* mask;  // null: every value kept
  int64_t bit;          // bit index of the row's first value in `mask`
};

inline bool kept(const Row& r, int64_t d) {
  if (!r.mask) return true;
  const int64_t b = r.bit + d;
  return (r.mask[b >> 3] >> (b & 7)) & 1;
}

float dot_scalar(const Row& r, const float* x, int64_t from, int64_t n) {
  float acc = 0.0f;
  for (int64_t i = from; i < n; ++i)
    if (kept(r, i)) acc += half_to_float(r.v[i]) * x[i];
  return acc;
}

void axpy_scalar(float w, const Row& r, float* acc, int64_t from, int64_t n) {
  for (int64_t i = from; i < n; ++i)
    if (kept(r, i)) acc[i] += w * half_to_float(r.v[i]);
}

#if defined(__x86_64__)
// Eight values from v + i, zero where the row's mask drops them. Byte-aligned rows only.
__attribute__((target("avx2,fma,f16c"))) inline __m256 load8(const Row& r, int64_t i) {
  __m256 v = _mm256_cvtph_ps(_mm_loadu_si128(reinterpret_cast<const __m128i*>(r.v + i)));
  if (!r.mask) return v;
  const __m256i bits = _mm256_setr_epi32(1, 2, 4, 8, 16, 32, 64, 128);
  const __m256i byte = _mm256_set1_epi32(r.mask[(r.bit + i) >> 3]);
  const __m256i keep = _mm256_cmpeq_epi32(_mm256_and_si256(byte, bits), bits);
  return _mm256_and_ps(v, _mm256_castsi256_ps(keep));
}

__attribute__((target("avx2,fma,f16c"))) float dot_avx2(const Row& r, const float* x, int64_t n) {
  __m256 a0 = _mm256_setzero_ps(), a1 = _mm256_setzero_ps();
  int64_t i = 0;
  for (; i + 16 <= n; i += 16) {
    a0 = _mm256_fmadd_ps(load8(r, i), _mm256_loadu_ps(x + i), a0);
    a1 = _mm256_fmadd_ps(load8(r, i + 8), _mm256_loadu_ps(x + i + 8), a1);
  }
  __m256 a = _mm256_add_ps(a0, a1);
  __m128 s = _mm_add_ps(_mm256_castps256_ps128(a), _mm256_extractf128_ps(a, 1));
  s = _mm_add_ps(s, _mm_movehl_ps(s, s));
  s = _mm_add_ss(s, _mm_shuffle_ps(s, s, 1));
  return _mm_cvtss_f32(s) + dot_scalar(r, x, i, n);
}

__attribute__((target("avx2,fma,f16c"))) void axpy_avx2(float w, const Row& r, float* acc, int64_t n) {
  const __m256 ww = _mm256_set1_ps(w);
  int64_t i = 0;
  for (; i + 8 <= n; i += 8)
    _mm256_storeu_ps(acc + i, _mm256_fmadd_ps(ww, load8(r, i), _mm256_loadu_ps(acc + i)));
  axpy_scalar(w, r, acc, i, n);
}

const bool kHasAvx2 = __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma") &&
                      __builtin_cpu_supports("f16c");
#else
const bool kHasAvx2 = false;
#endif

// The vector paths read mask bytes whole: rows must start on a byte.
inline bool vector_path(const Row& r) { return kHasAvx2 && (!r.mask || (r.bit & 7) == 0); }

float dot(const Row& r, const float* x, int64_t n) {
#if defined(__x86_64__)
  if (vector_path(r)) return dot_avx2(r, x, n);
#endif
  return dot_scalar(r, x, 0, n);
}

void axpy(float w, const Row& r, float* acc, int64_t n) {
#if defined(__x86_64__)
  if (vector_path(r)) return axpy_avx2(w, r, acc, n);
#endif
  axpy_scalar(w, r, acc, 0, n);
}

// Checks the rows' description against a D-wide f32 operand; returns (B, N).
std::pair<int64_t, int64_t> check(const at::Tensor& table, const at::Tensor& offsets, const at::Tensor& mask,
                                  int64_t d) {
  TORCH_CHECK(table.dim() == 1 && table.scalar_type() == at::kHalf && table.device().is_cpu() &&
                  table.is_contiguous(),
              "rows: table must be a contiguous 1-d f16 CPU tensor, got ", table.sizes(), " ",
              table.scalar_type());
  TORCH_CHECK(offsets.dim() == 2 && offsets.scalar_type() == at::kLong && offsets.is_contiguous() &&
                  offsets.device().is_cpu(),
              "rows: offsets must be a contiguous [B, N] i64 tensor, got ", offsets.sizes(), " ",
              offsets.scalar_type());
  const int64_t b = offsets.size(0), n = offsets.size(1);
  if (mask.numel() > 0)
    TORCH_CHECK(mask.dim() == 1 && mask.scalar_type() == at::kByte && mask.is_contiguous() && mask.device().is_cpu() &&
                    mask.numel() * 8 >= b * n * d,
                "rows: mask must be a contiguous u8 tensor of at least B·N·D bits, got ", mask.sizes());
  const int64_t len = table.numel();
  const int64_t* op = offsets.data_ptr<int64_t>();
  for (int64_t i = 0; i < b * n; ++i)
    TORCH_CHECK(op[i] == -1 || (op[i] >= 0 && op[i] + d <= len), "rows: row ", i, " at offset ", op[i],
                " does not fit a table of ", len, " values (D = ", d, ")");
  return {b, n};
}

inline Row row_of(const at::Tensor& table, const at::Tensor& offsets, const at::Tensor& mask, int64_t flat,
                  int64_t d) {
  const int64_t at = offsets.data_ptr<int64_t>()[flat];
  if (at < 0) return Row{nullptr, nullptr, 0};
  return Row{reinterpret_cast<const uint16_t*>(table.data_ptr<at::Half>()) + at,
             mask.numel() > 0 ? mask.data_ptr<uint8_t>() : nullptr, flat * d};
}

void check_f32(const at::Tensor& t, int64_t b, int64_t cols, const char* what) {
  TORCH_CHECK(t.dim() == 2 && t.scalar_type() == at::kFloat && t.device().is_cpu() && t.size(0) == b &&
                  t.size(1) == cols,
              "rows: ", what, " must be a [", b, ", ", cols, "] f32 CPU tensor, got ", t.sizes(), " ",
              t.scalar_type());
}

// [B, N] = s · v[b] x[b]
at::Tensor rows_dot_kernel(const at::Tensor& table, const at::Tensor& offsets, const at::Tensor& mask,
                           const at::Tensor& x_in, double scale) {
  TORCH_CHECK(x_in.dim() == 2, "rows_dot: x must be [B, D], got ", x_in.sizes());
  const int64_t d = x_in.size(1);
  const auto [b, n] = check(table, offsets, mask, d);
  check_f32(x_in, b, d, "rows_dot: x");
  const at::Tensor x = x_in.contiguous();
  at::Tensor out = at::empty({b, n}, x.options());
  const float* xp = x.data_ptr<float>();
  float* op = out.data_ptr<float>();
  const float s = static_cast<float>(scale);
  // Over the batch on libtorch's own OpenMP threads (the binary links the one runtime).
  at::parallel_for(0, b, 1, [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i)
      for (int64_t j = 0; j < n; ++j) {
        const Row r = row_of(table, offsets, mask, i * n + j, d);
        op[i * n + j] = r.v ? s * dot(r, xp + i * d, d) : 0.0f;
      }
  });
  return out;
}

// [B, D] = s · Σ_n w[b, n] v[b, n]
at::Tensor rows_mix_kernel(const at::Tensor& table, const at::Tensor& offsets, const at::Tensor& mask,
                           const at::Tensor& w_in, int64_t d, double scale) {
  const auto [b, n] = check(table, offsets, mask, d);
  check_f32(w_in, b, n, "rows_mix: w");
  const at::Tensor w = w_in.contiguous();
  at::Tensor out = at::zeros({b, d}, w.options());
  const float* wp = w.data_ptr<float>();
  float* op = out.data_ptr<float>();
  const float s = static_cast<float>(scale);
  at::parallel_for(0, b, 1, [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) {
      float* row = op + i * d;
      for (int64_t j = 0; j < n; ++j) {
        const float wij = wp[i * n + j];
        const Row r = row_of(table, offsets, mask, i * n + j, d);
        if (wij != 0.0f && r.v) axpy(wij, r, row, d);
      }
      if (s != 1.0f)
        for (int64_t k = 0; k < d; ++k) row[k] *= s;
    }
  });
  return out;
}

struct RowsDot : public torch::autograd::Function<RowsDot> {
  static at::Tensor forward(AutogradContext* ctx, at::Tensor x, at::Tensor table, at::Tensor offsets,
                            at::Tensor mask, double scale) {
    ctx->save_for_backward({table, offsets, mask});
    ctx->saved_data["scale"] = scale;
    ctx->saved_data["d"] = x.size(1);
    return rows_dot_kernel(table, offsets, mask, x, scale);
  }
  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    const auto saved = ctx->get_saved_variables();
    const double scale = ctx->saved_data["scale"].toDouble();
    at::Tensor g = rows_mix_kernel(saved[0], saved[1], saved[2], grads[0], ctx->saved_data["d"].toInt(), scale);
    return {g, at::Tensor(), at::Tensor(), at::Tensor(), at::Tensor()};
  }
};

struct RowsMix : public torch::autograd::Function<RowsMix> {
  static at::Tensor forward(AutogradContext* ctx, at::Tensor w, at::Tensor table, at::Tensor offsets,
                            at::Tensor mask, int64_t d, double scale) {
    ctx->save_for_backward({table, offsets, mask});
    ctx->saved_data["scale"] = scale;
    return rows_mix_kernel(table, offsets, mask, w, d, scale);
  }
  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    const auto saved = ctx->get_saved_variables();
    const double scale = ctx->saved_data["scale"].toDouble();
    at::Tensor g = rows_dot_kernel(saved[0], saved[1], saved[2], grads[0], scale);
    return {g, at::Tensor(), at::Tensor(), at::Tensor(), at::Tensor(), at::Tensor()};
  }
};

thread_local std::string last_error;

template <typename F>
at::Tensor* guarded(F f) {
  try {
    return new at::Tensor(f());
  } catch (const std::exception& e) {
    last_error = e.what();
    return nullptr;
  }
}

}  // namespace

extern "C" {

at::Tensor* envdrop_rows_dot(const at::Tensor* table, const at::Tensor* offsets, const at::Tensor* mask,
                             const at::Tensor* x, double scale) {
  return guarded([&] { return RowsDot::apply(*x, *table, *offsets, mask ? *mask : at::empty({0}, at::kByte), scale); });
}

at::Tensor* envdrop_rows_mix(const at::Tensor* table, const at::Tensor* offsets, const at::Tensor* mask,
                             const at::Tensor* w, int64_t d, double scale) {
  return guarded([&] { return RowsMix::apply(*w, *table, *offsets, mask ? *mask : at::empty({0}, at::kByte), d, scale); });
}

// A 1-d f16 tensor over `len` values at `data` that owns nothing but `keep`, released
// through `release` when the last tensor (or autograd node) referring to it is gone.
at::Tensor* envdrop_table(void* data, int64_t len, void* keep, void (*release)(void*)) {
  return guarded([&] {
    return at::from_blob(
        data, {len}, [keep, release](void*) { release(keep); }, at::TensorOptions().dtype(at::kHalf));
  });
}

// The message of the last failed call on this thread (valid until the next call).
const char* envdrop_rows_error() { return last_error.c_str(); }
}
