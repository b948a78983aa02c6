// XLA FFI handlers for GroupNorm (+ SiLU) over NHWC in float32: forward and backward, the two
// ops of jgrasp/ops/native/group_norm.py.
//
// x is [N, P, C] (P = H * W, channels minor); scale and bias are [R, C], sample n using row
// n / (N / R) (R = 1 for one model, R replicas when a vmapped sweep folds its replica axis
// into the batch). One sample is one work item: its statistics pass and its output pass run
// back to back on one thread, so the second pass mostly reads the sample from that core's
// cache, and every sum is taken in a fixed order whatever the thread count or the thread a
// sample lands on (bitwise reproducible). Samples are handed out dynamically: a thread slowed
// by another process (the input pipeline's worker on the same cores) does not hold up the rest.
// Each float32 partial sum adds up kBlock values; partial sums add up in double.
// A change to a handler's signature must bump kAbiVersion (conv.cc: one version for the library).
#include <omp.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <initializer_list>
#include <string>
#include <vector>

#include "vector_math.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;
using jgrasp::Sigmoid;

namespace {

constexpr int64_t kBlock = 32;

struct Dims {
  int64_t N, P, C, G, R;
  int64_t per_replica() const { return N / R; }
  int64_t cg() const { return C / G; }
};

// Per-sample, per-channel affine of the normalisation: z = x * a[c] + shift[c].
void Affine(const Dims& d, const float* scale, const float* bias, const float* mean,
            const float* rstd, float* a, float* shift) {
  for (int64_t c = 0; c < d.C; ++c) {
    const int64_t g = c / d.cg();
    a[c] = rstd[g] * scale[c];
    shift[c] = bias[c] - mean[g] * a[c];
  }
}

// Rows are processed R at a time as one contiguous run of T = R * C floats with per-channel
// coefficients tiled to T, so the inner loop stays long when C is small (C = 16 is one AVX-512
// vector: a loop per row spends more on its own overhead than on the row).
constexpr int64_t kTileFloats = 256;

int64_t TileFor(int64_t C) { return std::max<int64_t>(1, kTileFloats / C) * C; }

void Tile(const float* per_channel, int64_t C, int64_t T, float* tiled) {
  for (int64_t k = 0; k < T; ++k) tiled[k] = per_channel[k % C];
}

// Floats per float32 partial sum: kBlock tiles, so each float32 lane adds up kBlock values.
int64_t BlockFor(int64_t T) { return kBlock * T; }

// s[c] += Σ_r acc[r * C + c] over the T / C rows of a tile, in double.
void Fold(const float* acc, int64_t C, int64_t T, double* s) {
  for (int64_t r = 0; r < T; r += C)
    for (int64_t c = 0; c < C; ++c) s[c] += acc[r + c];
}

// y = x * a + shift (then SiLU) over n floats, a and shift tiled to T.
__attribute__((target_clones("avx512f", "avx2", "default")))
void Normalize(const float* x, int64_t n, int64_t T, const float* a, const float* shift, bool act,
               float* y) {
  for (int64_t j = 0; j < n; j += T) {
    const float* r = x + j;
    float* out = y + j;
    const int64_t len = std::min(T, n - j);
    if (act) {
#pragma omp simd
      for (int64_t k = 0; k < len; ++k) {
        const float z = r[k] * a[k] + shift[k];
        out[k] = z * Sigmoid(z);
      }
    } else {
#pragma omp simd
      for (int64_t k = 0; k < len; ++k) out[k] = r[k] * a[k] + shift[k];
    }
  }
}

// dz = dy * d(SiLU)/dz at z = x * a + shift (dz = dy without the activation); per-channel sums
// of dz (s1) and dz * x (s2) over the n floats of x, dy [P, C]: float32 within a block, double
// across blocks; acc1, acc2: T floats of scratch. With dy = x and no activation (a, shift unused):
// the forward's sums of x and x^2.
__attribute__((target_clones("avx512f", "avx2", "default")))
void GradSums(const float* x, const float* dy, int64_t n, int64_t C, int64_t T, const float* a,
              const float* shift, bool act, float* acc1, float* acc2, double* s1, double* s2) {
  std::fill(s1, s1 + C, 0.0);
  std::fill(s2, s2 + C, 0.0);
  const int64_t block = BlockFor(T);
  for (int64_t i0 = 0; i0 < n; i0 += block) {
    std::fill(acc1, acc1 + T, 0.0f);
    std::fill(acc2, acc2 + T, 0.0f);
    const int64_t i1 = std::min(n, i0 + block);
    for (int64_t j = i0; j < i1; j += T) {
      const float* xr = x + j;
      const float* gr = dy + j;
      const int64_t len = std::min(T, i1 - j);
      if (act) {
#pragma omp simd
        for (int64_t k = 0; k < len; ++k) {
          const float z = xr[k] * a[k] + shift[k];
          const float s = Sigmoid(z);
          const float dz = gr[k] * (s * (1.0f + z * (1.0f - s)));
          acc1[k] += dz;
          acc2[k] += dz * xr[k];
        }
      } else {
#pragma omp simd
        for (int64_t k = 0; k < len; ++k) {
          acc1[k] += gr[k];
          acc2[k] += gr[k] * xr[k];
        }
      }
    }
    Fold(acc1, C, T, s1);
    Fold(acc2, C, T, s2);
  }
}

// dx = dz * a + x * coef_x + coef_c over n floats (coefficients tiled to T), dz as GradSums'.
__attribute__((target_clones("avx512f", "avx2", "default")))
void GradInput(const float* x, const float* dy, int64_t n, int64_t T, const float* a,
               const float* shift, bool act, const float* coef_x, const float* coef_c,
               float* dx) {
  for (int64_t j = 0; j < n; j += T) {
    const float* xr = x + j;
    const float* gr = dy + j;
    float* out = dx + j;
    const int64_t len = std::min(T, n - j);
    if (act) {
#pragma omp simd
      for (int64_t k = 0; k < len; ++k) {
        const float z = xr[k] * a[k] + shift[k];
        const float s = Sigmoid(z);
        const float dz = gr[k] * (s * (1.0f + z * (1.0f - s)));
        out[k] = dz * a[k] + xr[k] * coef_x[k] + coef_c[k];
      }
    } else {
#pragma omp simd
      for (int64_t k = 0; k < len; ++k) out[k] = gr[k] * a[k] + xr[k] * coef_x[k] + coef_c[k];
    }
  }
}

// Threads for one call: all of them (OMP_NUM_THREADS, else the cores) for a tensor big enough
// to pay for waking the team, never more than one per sample.
constexpr int64_t kElementsPerThread = 1 << 16;

// Read when the library loads, on the loading thread: conv.cc's omp_set_num_threads on XLA's
// threads must not lower this.
const int kMaxThreads = omp_get_max_threads();

int ThreadsFor(const Dims& d) {
  const int64_t t = std::min<int64_t>(d.N, d.N * d.P * d.C / kElementsPerThread);
  return static_cast<int>(std::max<int64_t>(1, std::min<int64_t>(kMaxThreads, t)));
}

ffi::Error CheckDims(ffi::Span<const int64_t> x, ffi::Span<const int64_t> scale,
                     ffi::Span<const int64_t> bias, int64_t groups, Dims* d) {
  if (x.size() != 3 || scale.size() != 2 || bias.size() != 2)
    return ffi::Error::InvalidArgument("group norm wants x [N, P, C], scale and bias [R, C]");
  *d = Dims{x[0], x[1], x[2], groups, scale[0]};
  const std::string shape = " (x [" + std::to_string(d->N) + ", " + std::to_string(d->P) + ", " +
                            std::to_string(d->C) + "], scale [" + std::to_string(scale[0]) +
                            ", " + std::to_string(scale[1]) + "], groups " +
                            std::to_string(groups) + ")";
  if (d->C <= 0 || d->P <= 0)
    return ffi::Error::InvalidArgument("group norm: empty channels or rows" + shape);
  if (scale[1] != d->C || bias[0] != d->R || bias[1] != d->C)
    return ffi::Error::InvalidArgument("group norm: scale and bias must be [R, C]" + shape);
  if (d->G <= 0 || d->C % d->G != 0)
    return ffi::Error::InvalidArgument("group norm: groups must divide the channels" + shape);
  if (d->R <= 0 || d->N % d->R != 0)
    return ffi::Error::InvalidArgument("group norm: the replicas R must divide the batch" + shape);
  return ffi::Error::Success();
}

// y [N, P, C], mean and rstd [N, G] (the backward's residuals) from x [N, P, C].
ffi::Error Fwd(ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> scale, ffi::Buffer<ffi::F32> bias,
               ffi::ResultBuffer<ffi::F32> y, ffi::ResultBuffer<ffi::F32> mean_out,
               ffi::ResultBuffer<ffi::F32> rstd_out, int64_t groups, float eps, int64_t act) {
  Dims d;
  ffi::Error e = CheckDims(x.dimensions(), scale.dimensions(), bias.dimensions(), groups, &d);
  if (e.failure()) return e;
  const float* xp = x.typed_data();
  float* yp = y->typed_data();
  float* mp = mean_out->typed_data();
  float* rp = rstd_out->typed_data();
  const double count = static_cast<double>(d.P * d.cg());
#pragma omp parallel num_threads(ThreadsFor(d))
  {
    const int64_t T = TileFor(d.C), n_floats = d.P * d.C;
    std::vector<float> acc(2 * T), affine(2 * d.C), tiled(2 * T);
    std::vector<double> sums(2 * d.C);
#pragma omp for schedule(dynamic, 1)
    for (int64_t n = 0; n < d.N; ++n) {
      const float* xs = xp + n * n_floats;
      GradSums(xs, xs, n_floats, d.C, T, nullptr, nullptr, false, acc.data(), acc.data() + T,
               sums.data(), sums.data() + d.C);
      for (int64_t g = 0; g < d.G; ++g) {
        double m = 0.0, msq = 0.0;
        for (int64_t c = g * d.cg(); c < (g + 1) * d.cg(); ++c) {
          m += sums[c];
          msq += sums[d.C + c];
        }
        m /= count;
        const double var = std::max(msq / count - m * m, 0.0);
        mp[n * d.G + g] = static_cast<float>(m);
        rp[n * d.G + g] = static_cast<float>(1.0 / std::sqrt(var + eps));
      }
      const int64_t r = n / d.per_replica();
      Affine(d, scale.typed_data() + r * d.C, bias.typed_data() + r * d.C, mp + n * d.G,
             rp + n * d.G, affine.data(), affine.data() + d.C);
      Tile(affine.data(), d.C, T, tiled.data());
      Tile(affine.data() + d.C, d.C, T, tiled.data() + T);
      Normalize(xs, n_floats, T, tiled.data(), tiled.data() + T, act != 0, yp + n * n_floats);
    }
  }
  return ffi::Error::Success();
}

// dx [N, P, C], dscale and dbias [R, C] from dy [N, P, C] and the forward's x, scale, bias,
// mean and rstd.
ffi::Error Bwd(ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> dy, ffi::Buffer<ffi::F32> scale,
               ffi::Buffer<ffi::F32> bias, ffi::Buffer<ffi::F32> mean, ffi::Buffer<ffi::F32> rstd,
               ffi::ResultBuffer<ffi::F32> dx, ffi::ResultBuffer<ffi::F32> dscale,
               ffi::ResultBuffer<ffi::F32> dbias, int64_t groups, int64_t act) {
  Dims d;
  ffi::Error e = CheckDims(x.dimensions(), scale.dimensions(), bias.dimensions(), groups, &d);
  if (e.failure()) return e;
  auto same = [](ffi::Span<const int64_t> a, std::initializer_list<int64_t> b) {
    return a.size() == b.size() && std::equal(a.begin(), a.end(), b.begin());
  };
  if (!same(dy.dimensions(), {d.N, d.P, d.C}) || !same(mean.dimensions(), {d.N, d.G}) ||
      !same(rstd.dimensions(), {d.N, d.G}))
    return ffi::Error::InvalidArgument(
        "group norm backward: dy must have x's shape, mean and rstd [N, G]");
  const float* xp = x.typed_data();
  const float* gp = dy.typed_data();
  const float* mp = mean.typed_data();
  const float* rp = rstd.typed_data();
  const float count = static_cast<float>(d.P * d.cg());
  // Per-sample Σ dz·x̂ and Σ dz per channel, reduced over each replica's samples afterwards in
  // sample order.
  std::vector<double> part(2 * d.N * d.C);
#pragma omp parallel num_threads(ThreadsFor(d))
  {
    const int64_t T = TileFor(d.C), n_floats = d.P * d.C;
    std::vector<float> acc(2 * T), affine(2 * d.C), coef(2 * d.C), tiled(4 * T);
    std::vector<double> sums(2 * d.C);
#pragma omp for schedule(dynamic, 1)
    for (int64_t n = 0; n < d.N; ++n) {
      const int64_t r = n / d.per_replica();
      const float* sc = scale.typed_data() + r * d.C;
      const float* mn = mp + n * d.G;
      const float* rs = rp + n * d.G;
      const float* xs = xp + n * n_floats;
      const float* gs = gp + n * n_floats;
      Affine(d, sc, bias.typed_data() + r * d.C, mn, rs, affine.data(), affine.data() + d.C);
      float* a = tiled.data();
      float* shift = tiled.data() + T;
      Tile(affine.data(), d.C, T, a);
      Tile(affine.data() + d.C, d.C, T, shift);
      GradSums(xs, gs, n_floats, d.C, T, a, shift, act != 0, acc.data(), acc.data() + T,
               sums.data(), sums.data() + d.C);
      double* s_dz_xhat = part.data() + 2 * n * d.C;
      double* s_dz = s_dz_xhat + d.C;
      for (int64_t c = 0; c < d.C; ++c) {
        const int64_t g = c / d.cg();
        s_dz[c] = sums[c];
        s_dz_xhat[c] = rs[g] * (sums[d.C + c] - mn[g] * sums[c]);
      }
      // dx = (dx̂ - mean_g(dx̂) - x̂ mean_g(dx̂ x̂)) rstd with dx̂ = dz scale, as a per-channel
      // dz * a + x * coef_x + coef_c.
      for (int64_t g = 0; g < d.G; ++g) {
        double m1 = 0.0, m2 = 0.0;
        for (int64_t c = g * d.cg(); c < (g + 1) * d.cg(); ++c) {
          m1 += sc[c] * s_dz[c];
          m2 += sc[c] * s_dz_xhat[c];
        }
        const float f1 = static_cast<float>(m1) / count, f2 = static_cast<float>(m2) / count;
        const float coef_x = -rs[g] * rs[g] * f2;
        const float coef_c = rs[g] * rs[g] * mn[g] * f2 - rs[g] * f1;
        for (int64_t c = g * d.cg(); c < (g + 1) * d.cg(); ++c) {
          coef[c] = coef_x;
          coef[d.C + c] = coef_c;
        }
      }
      Tile(coef.data(), d.C, T, tiled.data() + 2 * T);
      Tile(coef.data() + d.C, d.C, T, tiled.data() + 3 * T);
      GradInput(xs, gs, n_floats, T, a, shift, act != 0, tiled.data() + 2 * T,
                tiled.data() + 3 * T, dx->typed_data() + n * n_floats);
    }
  }
  for (int64_t r = 0; r < d.R; ++r) {
    for (int64_t c = 0; c < d.C; ++c) {
      double ds = 0.0, db = 0.0;
      for (int64_t n = r * d.per_replica(); n < (r + 1) * d.per_replica(); ++n) {
        ds += part[2 * n * d.C + c];
        db += part[2 * n * d.C + d.C + c];
      }
      dscale->typed_data()[r * d.C + c] = static_cast<float>(ds);
      dbias->typed_data()[r * d.C + c] = static_cast<float>(db);
    }
  }
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(JgraspGroupNormFwd, Fwd,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Attr<int64_t>("groups")
                                  .Attr<float>("eps")
                                  .Attr<int64_t>("act"));
XLA_FFI_DEFINE_HANDLER_SYMBOL(JgraspGroupNormBwd, Bwd,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Attr<int64_t>("groups")
                                  .Attr<int64_t>("act"));
