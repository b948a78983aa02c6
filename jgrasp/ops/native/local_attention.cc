// XLA FFI handlers for Eq. 11's window aggregation in float32, forward and backward: the two ops
// of jgrasp/ops/native/local_attention.py.
//
// For every sample n and position p of an [H, W] map, over the k x k window of offsets o
// (row-major, the centre in the middle; positions outside the map take no part):
//   l_o(p) = s[n] * <q(p), k(p + o)>,  w_o(p) = softmax_o l_o(p),  out(p) = sum_o w_o(p) v(p + o)
// q, k [N, H, W, D], v [N, H, W, C], s [N] (the temperature times 1/sqrt(D), per sample so that a
// vmapped sweep's replicas, folded into the batch, keep their own). The forward also returns the
// weights w [N, H, W, k^2] (0 outside the map), the backward's residual.
//
// One map row of one sample is one work item and every output element is written by one
// thread from a fixed order of terms, so results do not depend on the thread count (bitwise
// reproducible); the temperature's gradient adds the rows' partial sums in row order.
// A change to a handler's signature must bump kAbiVersion (conv.cc: one version for the library).
#include <omp.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <initializer_list>
#include <limits>
#include <memory>
#include <string>
#include <vector>

#include "vector_math.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

struct Dims {
  int64_t N, H, W, D, C, window;
  int64_t r() const { return window / 2; }
  int64_t taps() const { return window * window; }
};

// Threads for one call: all of them for a map big enough to pay for waking the team.
constexpr int64_t kElementsPerThread = 1 << 15;
const int kMaxThreads = omp_get_max_threads();

int ThreadsFor(const Dims& d) {
  const int64_t t = d.N * d.H * d.W * (d.C + d.D) / kElementsPerThread;
  return static_cast<int>(std::max<int64_t>(1, std::min<int64_t>(kMaxThreads, t)));
}

bool Same(ffi::Span<const int64_t> a, std::initializer_list<int64_t> b) {
  return a.size() == b.size() && std::equal(a.begin(), a.end(), b.begin());
}

std::string Shape(ffi::Span<const int64_t> a) {
  std::string s = "[";
  for (size_t i = 0; i < a.size(); ++i) s += (i ? ", " : "") + std::to_string(a[i]);
  return s + "]";
}

ffi::Error CheckDims(ffi::Span<const int64_t> q, ffi::Span<const int64_t> k,
                     ffi::Span<const int64_t> v, ffi::Span<const int64_t> s, int64_t window,
                     Dims* d) {
  const std::string shapes = " (q " + Shape(q) + ", k " + Shape(k) + ", v " + Shape(v) + ", s " +
                             Shape(s) + ", window " + std::to_string(window) + ")";
  if (q.size() != 4 || v.size() != 4)
    return ffi::Error::InvalidArgument("local attention wants q, k [N, H, W, D], v [N, H, W, C]" +
                                       shapes);
  *d = Dims{q[0], q[1], q[2], q[3], v[3], window};
  if (window < 1 || window % 2 != 1)
    return ffi::Error::InvalidArgument("local attention: the window must be odd" + shapes);
  if (!Same(k, {d->N, d->H, d->W, d->D}) || !Same(v, {d->N, d->H, d->W, d->C}) ||
      !Same(s, {d->N}))
    return ffi::Error::InvalidArgument(
        "local attention: k must have q's shape, v q's [N, H, W] and s [N]" + shapes);
  return ffi::Error::Success();
}

// The taps of position (y, x) that lie inside the map: their index t in the window and their
// flat position; returns how many.
int Taps(const Dims& d, int64_t y, int64_t x, int* tap, int64_t* pos) {
  int n = 0;
  for (int64_t dy = -d.r(); dy <= d.r(); ++dy) {
    for (int64_t dx = -d.r(); dx <= d.r(); ++dx) {
      const int64_t yy = y + dy, xx = x + dx;
      if (yy >= 0 && yy < d.H && xx >= 0 && xx < d.W) {
        tap[n] = static_cast<int>((dy + d.r()) * d.window + dx + d.r());
        pos[n] = yy * d.W + xx;
        ++n;
      }
    }
  }
  return n;
}

inline float Dot(const float* a, const float* b, int64_t n) {
  float acc = 0.0f;
#pragma omp simd reduction(+ : acc)
  for (int64_t i = 0; i < n; ++i) acc += a[i] * b[i];
  return acc;
}

// y[i] += a * x[i]
inline void Axpy(float a, const float* x, int64_t n, float* y) {
#pragma omp simd
  for (int64_t i = 0; i < n; ++i) y[i] += a * x[i];
}

// The forward over map row y of sample n (base = n * H * W): logits, softmax, weighted sum.
__attribute__((target_clones("avx512f", "avx2", "default")))
void FwdRow(const Dims& d, int64_t n, int64_t y, float sn, const float* qp, const float* kp,
            const float* vp, float* op, float* wp, int* tap, int64_t* pos, float* logit) {
  const int64_t K2 = d.taps(), base = n * d.H * d.W;
  for (int64_t x = 0; x < d.W; ++x) {
    const int64_t p = base + y * d.W + x;
    const int m = Taps(d, y, x, tap, pos);
    float top = -std::numeric_limits<float>::infinity();
    bool nan = false;
    for (int i = 0; i < m; ++i) {
      logit[i] = sn * Dot(qp + p * d.D, kp + (base + pos[i]) * d.D, d.D);
      nan |= std::isnan(logit[i]);
      top = std::max(top, logit[i]);
    }
    float* wrow = wp + p * K2;
    float* orow = op + p * d.C;
    if (nan) {  // as XLA's softmax: a NaN logit makes the position's weights and output NaN
      std::fill(wrow, wrow + K2, std::numeric_limits<float>::quiet_NaN());
      std::fill(orow, orow + d.C, std::numeric_limits<float>::quiet_NaN());
      continue;
    }
    float total = 0.0f;
    for (int i = 0; i < m; ++i) {
      logit[i] = jgrasp::Exp(logit[i] - top);
      total += logit[i];
    }
    std::fill(wrow, wrow + K2, 0.0f);
    std::fill(orow, orow + d.C, 0.0f);
    for (int i = 0; i < m; ++i) {
      const float wi = logit[i] / total;
      wrow[tap[i]] = wi;
      Axpy(wi, vp + (base + pos[i]) * d.C, d.C, orow);
    }
  }
}

// Backward pass 1 over row y of sample n, per position p: the logits' gradient
// dl_o(p) = w_o(p) (<g(p), v(p + o)> - sum_o' w_o'(p) <g(p), v(p + o')>), dq(p) = s sum_o dl_o(p)
// k(p + o); returns the row's sum of dl_o(p) <q(p), k(p + o)> (ds = that over the sample).
__attribute__((target_clones("avx512f", "avx2", "default")))
double BwdRowLogits(const Dims& d, int64_t n, int64_t y, float sn, const float* qp,
                    const float* kp, const float* vp, const float* wp, const float* gp,
                    float* dlogit, float* dqp, int* tap, int64_t* pos, float* dot_gv) {
  const int64_t K2 = d.taps(), base = n * d.H * d.W;
  double ds_acc = 0.0;
  for (int64_t x = 0; x < d.W; ++x) {
    const int64_t p = base + y * d.W + x;
    const int m = Taps(d, y, x, tap, pos);
    const float* wrow = wp + p * K2;
    float mean = 0.0f;
    for (int i = 0; i < m; ++i) {
      dot_gv[i] = Dot(gp + p * d.C, vp + (base + pos[i]) * d.C, d.C);
      mean += wrow[tap[i]] * dot_gv[i];
    }
    float* dl = dlogit + p * K2;
    float* dqrow = dqp + p * d.D;
    std::fill(dqrow, dqrow + d.D, 0.0f);
    float ds_p = 0.0f;
    for (int i = 0; i < m; ++i) {
      const float dli = wrow[tap[i]] * (dot_gv[i] - mean);
      dl[tap[i]] = dli;
      const float* krow = kp + (base + pos[i]) * d.D;
      ds_p += dli * Dot(qp + p * d.D, krow, d.D);
      Axpy(sn * dli, krow, d.D, dqrow);
    }
    ds_acc += ds_p;
  }
  return ds_acc;
}

// Backward pass 2 over row y of sample n, per position u: the taps that read u are those of
// p = u - o, inside the map exactly where u + (-o) is, so dv(u) = sum_o w_o(u - o) g(u - o) and
// dk(u) = s sum_o dl_o(u - o) q(u - o).
__attribute__((target_clones("avx512f", "avx2", "default")))
void BwdRowInputs(const Dims& d, int64_t n, int64_t y, float sn, const float* qp,
                  const float* wp, const float* gp, const float* dlogit, float* dkp, float* dvp,
                  int* tap, int64_t* pos) {
  const int64_t K2 = d.taps(), base = n * d.H * d.W;
  for (int64_t x = 0; x < d.W; ++x) {
    const int64_t u = base + y * d.W + x;
    const int m = Taps(d, y, x, tap, pos);
    float* dvrow = dvp + u * d.C;
    float* dkrow = dkp + u * d.D;
    std::fill(dvrow, dvrow + d.C, 0.0f);
    std::fill(dkrow, dkrow + d.D, 0.0f);
    for (int i = 0; i < m; ++i) {
      // pos[i] = u + o' at tap[i]; p = u - o for o = -o', whose tap is the mirrored index.
      const int64_t p = base + pos[i];
      const int64_t t = K2 - 1 - tap[i];
      Axpy(wp[p * K2 + t], gp + p * d.C, d.C, dvrow);
      Axpy(sn * dlogit[p * K2 + t], qp + p * d.D, d.D, dkrow);
    }
  }
}

// out [N, H, W, C] and w [N, H, W, k^2] from q, k, v and s.
ffi::Error Fwd(ffi::Buffer<ffi::F32> q, ffi::Buffer<ffi::F32> k, ffi::Buffer<ffi::F32> v,
               ffi::Buffer<ffi::F32> s, ffi::ResultBuffer<ffi::F32> out,
               ffi::ResultBuffer<ffi::F32> w, int64_t window) {
  Dims d;
  ffi::Error e = CheckDims(q.dimensions(), k.dimensions(), v.dimensions(), s.dimensions(), window,
                           &d);
  if (e.failure()) return e;
  const float* qp = q.typed_data();
  const float* kp = k.typed_data();
  const float* vp = v.typed_data();
  float* op = out->typed_data();
  float* wp = w->typed_data();
  const int64_t K2 = d.taps();
#pragma omp parallel num_threads(ThreadsFor(d))
  {
    std::vector<int> tap(K2);
    std::vector<int64_t> pos(K2);
    std::vector<float> logit(K2);
#pragma omp for schedule(dynamic, 1)
    for (int64_t row = 0; row < d.N * d.H; ++row) {
      const int64_t n = row / d.H, y = row % d.H;
      const float sn = s.typed_data()[n];
      FwdRow(d, n, y, sn, qp, kp, vp, op, wp, tap.data(), pos.data(), logit.data());
    }
  }
  return ffi::Error::Success();
}

// dq, dk [N, H, W, D], dv [N, H, W, C] and ds [N] from the forward's operands, its weights w and
// the output gradient g [N, H, W, C].
ffi::Error Bwd(ffi::Buffer<ffi::F32> q, ffi::Buffer<ffi::F32> k, ffi::Buffer<ffi::F32> v,
               ffi::Buffer<ffi::F32> s, ffi::Buffer<ffi::F32> w, ffi::Buffer<ffi::F32> g,
               ffi::ResultBuffer<ffi::F32> dq, ffi::ResultBuffer<ffi::F32> dk,
               ffi::ResultBuffer<ffi::F32> dv, ffi::ResultBuffer<ffi::F32> ds, int64_t window) {
  Dims d;
  ffi::Error e = CheckDims(q.dimensions(), k.dimensions(), v.dimensions(), s.dimensions(), window,
                           &d);
  if (e.failure()) return e;
  const int64_t K2 = d.taps(), HW = d.H * d.W;
  if (!Same(w.dimensions(), {d.N, d.H, d.W, K2}) || !Same(g.dimensions(), {d.N, d.H, d.W, d.C}))
    return ffi::Error::InvalidArgument(
        "local attention backward: w must be [N, H, W, k^2] and g v's shape (w " +
        Shape(w.dimensions()) + ", g " + Shape(g.dimensions()) + ")");
  const float* qp = q.typed_data();
  const float* kp = k.typed_data();
  const float* vp = v.typed_data();
  const float* wp = w.typed_data();
  const float* gp = g.typed_data();
  const float* sp = s.typed_data();
  float* dqp = dq->typed_data();
  float* dkp = dk->typed_data();
  float* dvp = dv->typed_data();
  // The logits' gradient (pass 1's output, pass 2's input: it reads only the taps pass 1
  // wrote, so no zero fill) and each row's share of ds.
  std::unique_ptr<float[]> dlogit(new float[d.N * HW * K2]);
  std::vector<double> ds_row(d.N * d.H, 0.0);
#pragma omp parallel num_threads(ThreadsFor(d))
  {
    std::vector<int> tap(K2);
    std::vector<int64_t> pos(K2);
    std::vector<float> dot_gv(K2);
#pragma omp for schedule(dynamic, 1)
    for (int64_t row = 0; row < d.N * d.H; ++row) {
      const int64_t n = row / d.H, y = row % d.H;
      ds_row[row] = BwdRowLogits(d, n, y, sp[n], qp, kp, vp, wp, gp, dlogit.get(), dqp,
                                 tap.data(), pos.data(), dot_gv.data());
    }
#pragma omp for schedule(dynamic, 1)
    for (int64_t row = 0; row < d.N * d.H; ++row) {
      const int64_t n = row / d.H, y = row % d.H;
      BwdRowInputs(d, n, y, sp[n], qp, wp, gp, dlogit.get(), dkp, dvp, tap.data(), pos.data());
    }
  }
  for (int64_t n = 0; n < d.N; ++n) {
    double acc = 0.0;
    for (int64_t y = 0; y < d.H; ++y) acc += ds_row[n * d.H + y];
    ds->typed_data()[n] = static_cast<float>(acc);
  }
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(JgraspLocalAttentionFwd, Fwd,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Attr<int64_t>("window"));
XLA_FFI_DEFINE_HANDLER_SYMBOL(JgraspLocalAttentionBwd, Bwd,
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
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Attr<int64_t>("window"));
