// Products of f16 feature rows with f32 vectors, as autograd functions whose backward
// reads the same f16 rows: the follower's attention over views and candidates without an
// f32 copy of the features, neither made for the forward nor held for the backward.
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

float dot_scalar(const uint16_t* v, const float* x, int64_t n) {
  float acc = 0.0f;
  for (int64_t i = 0; i < n; ++i) acc += half_to_float(v[i]) * x[i];
  return acc;
}

void axpy_scalar(float w, const uint16_t* v, float* acc, int64_t n) {
  for (int64_t i = 0; i < n; ++i) acc[i] += w * half_to_float(v[i]);
}

#if defined(__x86_64__)
__attribute__((target("avx2,fma,f16c"))) float dot_avx2(const uint16_t* v, const float* x, int64_t n) {
  __m256 a0 = _mm256_setzero_ps(), a1 = _mm256_setzero_ps();
  int64_t i = 0;
  for (; i + 16 <= n; i += 16) {
    __m256 v0 = _mm256_cvtph_ps(_mm_loadu_si128(reinterpret_cast<const __m128i*>(v + i)));
    __m256 v1 = _mm256_cvtph_ps(_mm_loadu_si128(reinterpret_cast<const __m128i*>(v + i + 8)));
    a0 = _mm256_fmadd_ps(v0, _mm256_loadu_ps(x + i), a0);
    a1 = _mm256_fmadd_ps(v1, _mm256_loadu_ps(x + i + 8), a1);
  }
  __m256 a = _mm256_add_ps(a0, a1);
  __m128 s = _mm_add_ps(_mm256_castps256_ps128(a), _mm256_extractf128_ps(a, 1));
  s = _mm_add_ps(s, _mm_movehl_ps(s, s));
  s = _mm_add_ss(s, _mm_shuffle_ps(s, s, 1));
  return _mm_cvtss_f32(s) + dot_scalar(v + i, x + i, n - i);
}

__attribute__((target("avx2,fma,f16c"))) void axpy_avx2(float w, const uint16_t* v, float* acc, int64_t n) {
  const __m256 ww = _mm256_set1_ps(w);
  int64_t i = 0;
  for (; i + 8 <= n; i += 8) {
    __m256 vv = _mm256_cvtph_ps(_mm_loadu_si128(reinterpret_cast<const __m128i*>(v + i)));
    _mm256_storeu_ps(acc + i, _mm256_fmadd_ps(ww, vv, _mm256_loadu_ps(acc + i)));
  }
  axpy_scalar(w, v + i, acc + i, n - i);
}

const bool kHasAvx2 = __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma") &&
                      __builtin_cpu_supports("f16c");
#else
const bool kHasAvx2 = false;
#endif

float dot(const uint16_t* v, const float* x, int64_t n) {
#if defined(__x86_64__)
  if (kHasAvx2) return dot_avx2(v, x, n);
#endif
  return dot_scalar(v, x, n);
}

void axpy(float w, const uint16_t* v, float* acc, int64_t n) {
#if defined(__x86_64__)
  if (kHasAvx2) return axpy_avx2(w, v, acc, n);
#endif
  axpy_scalar(w, v, acc, n);
}

void check(const at::Tensor& v, const at::Tensor& other, const char* what) {
  TORCH_CHECK(v.dim() == 3 && v.scalar_type() == at::kHalf && v.device().is_cpu(),
              "rows: values must be a [B, N, D] f16 CPU tensor, got ", v.sizes(), " ", v.scalar_type());
  TORCH_CHECK(other.dim() == 2 && other.scalar_type() == at::kFloat && other.device().is_cpu(),
              "rows: ", what, " must be a 2-d f32 CPU tensor, got ", other.sizes(), " ", other.scalar_type());
}

// [B, N] = s · v[b] x[b]
at::Tensor rows_dot_kernel(const at::Tensor& values, const at::Tensor& x_in, double scale) {
  check(values, x_in, "x");
  const int64_t b = values.size(0), n = values.size(1), d = values.size(2);
  TORCH_CHECK(x_in.size(0) == b && x_in.size(1) == d, "rows_dot: x ", x_in.sizes(), " for values ",
              values.sizes());
  const at::Tensor v = values.contiguous();
  const at::Tensor x = x_in.contiguous();
  at::Tensor out = at::empty({b, n}, x.options());
  const auto* vp = reinterpret_cast<const uint16_t*>(v.data_ptr<at::Half>());
  const float* xp = x.data_ptr<float>();
  float* op = out.data_ptr<float>();
  const float s = static_cast<float>(scale);
  // Over the batch on libtorch's own OpenMP threads (the binary links the one runtime).
  at::parallel_for(0, b, 1, [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i)
      for (int64_t j = 0; j < n; ++j) op[i * n + j] = s * dot(vp + (i * n + j) * d, xp + i * d, d);
  });
  return out;
}

// [B, D] = s · Σ_n w[b, n] v[b, n]
at::Tensor rows_mix_kernel(const at::Tensor& values, const at::Tensor& w_in, double scale) {
  check(values, w_in, "w");
  const int64_t b = values.size(0), n = values.size(1), d = values.size(2);
  TORCH_CHECK(w_in.size(0) == b && w_in.size(1) == n, "rows_mix: w ", w_in.sizes(), " for values ",
              values.sizes());
  const at::Tensor v = values.contiguous();
  const at::Tensor w = w_in.contiguous();
  at::Tensor out = at::zeros({b, d}, w.options());
  const auto* vp = reinterpret_cast<const uint16_t*>(v.data_ptr<at::Half>());
  const float* wp = w.data_ptr<float>();
  float* op = out.data_ptr<float>();
  const float s = static_cast<float>(scale);
  at::parallel_for(0, b, 1, [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) {
      float* row = op + i * d;
      for (int64_t j = 0; j < n; ++j) {
        const float wij = wp[i * n + j];
        if (wij != 0.0f) axpy(wij, vp + (i * n + j) * d, row, d);
      }
      if (s != 1.0f)
        for (int64_t k = 0; k < d; ++k) row[k] *= s;
    }
  });
  return out;
}

struct RowsDot : public torch::autograd::Function<RowsDot> {
  static at::Tensor forward(AutogradContext* ctx, at::Tensor x, at::Tensor values, double scale) {
    ctx->save_for_backward({values});
    ctx->saved_data["scale"] = scale;
    return rows_dot_kernel(values, x, scale);
  }
  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    const at::Tensor values = ctx->get_saved_variables()[0];
    const double scale = ctx->saved_data["scale"].toDouble();
    return {rows_mix_kernel(values, grads[0], scale), at::Tensor(), at::Tensor()};
  }
};

struct RowsMix : public torch::autograd::Function<RowsMix> {
  static at::Tensor forward(AutogradContext* ctx, at::Tensor w, at::Tensor values, double scale) {
    ctx->save_for_backward({values});
    ctx->saved_data["scale"] = scale;
    return rows_mix_kernel(values, w, scale);
  }
  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    const at::Tensor values = ctx->get_saved_variables()[0];
    const double scale = ctx->saved_data["scale"].toDouble();
    return {rows_dot_kernel(values, grads[0], scale), at::Tensor(), at::Tensor()};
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

at::Tensor* envdrop_rows_dot(const at::Tensor* values, const at::Tensor* x, double scale) {
  return guarded([&] { return RowsDot::apply(*x, *values, scale); });
}

at::Tensor* envdrop_rows_mix(const at::Tensor* values, const at::Tensor* w, double scale) {
  return guarded([&] { return RowsMix::apply(*w, *values, scale); });
}

// The message of the last failed call on this thread (valid until the next call).
const char* envdrop_rows_error() { return last_error.c_str(); }
}
