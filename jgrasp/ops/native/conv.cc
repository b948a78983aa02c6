// XLA FFI handlers for 2-D convolution on oneDNN's CPU engine: forward,
// backward-data and backward-weights, the three ops of jgrasp/ops/native/conv.py.
//
// Layouts are XLA's: activations NHWC, weights HWIO with I = C / groups (the
// `feature_group_count` convention). Padding is explicit (lo/hi per spatial
// dim), dilation is XLA's (1 = dense). f32 or bf16 inputs, f32 accumulation;
// the output dtype is the result buffer's. Primitives are created once per
// geometry and cached. One mutex serialises calls, which share one
// user-managed scratchpad: oneDNN's library-managed one is per creating
// thread, and XLA runs a handler on whichever pool thread is free.
#include <omp.h>
#include <oneapi/dnnl/dnnl.hpp>

#include <algorithm>
#include <cstdlib>
#include <new>
#include <cstdint>
#include <map>
#include <memory>
#include <mutex>
#include <string>
#include <tuple>
#include <utility>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;
using dnnl::memory;
using dt = dnnl::memory::data_type;

namespace {

// Bumped whenever a handler is added or its signature changes, here, in group_norm.cc or in
// local_attention.cc; library.py refuses a stale build.
constexpr int64_t kAbiVersion = 5;

dnnl::engine& Engine() {
  static dnnl::engine e(dnnl::engine::kind::cpu, 0);
  return e;
}
dnnl::stream& Stream() {
  static dnnl::stream s(Engine());
  return s;
}
std::mutex g_mu;

dnnl::primitive_attr UserScratchpad() {
  dnnl::primitive_attr attr;
  attr.set_scratchpad_mode(dnnl::scratchpad_mode::user);
  return attr;
}

// The shared scratchpad, grown to the largest request (callers hold g_mu).
struct Scratchpad {
  void* data = nullptr;
  size_t size = 0;
  memory For(const memory::desc& md) {
    size_t need = md.get_size();
    if (need > size) {
      std::free(data);
      size = (need + 4095) / 4096 * 4096;
      data = std::aligned_alloc(64, size);
      if (data == nullptr) throw std::bad_alloc();
    }
    return memory(md, Engine(), data);
  }
};
Scratchpad g_scratch;

bool ToDnnl(ffi::DataType t, dt* out) {
  switch (t) {
    case ffi::DataType::F32: *out = dt::f32; return true;
    case ffi::DataType::BF16: *out = dt::bf16; return true;
    default: return false;
  }
}

struct Attrs {
  int64_t sh, sw, pt, pb, pl, pr, dh, dw, groups;
};

// Geometry of one convolution; C and O are the total channel counts.
struct Geo {
  int64_t N, H, W, C, KH, KW, O, OH, OW;
  Attrs a;
};

int64_t OutSize(int64_t in, int64_t k, int64_t s, int64_t lo, int64_t hi, int64_t d) {
  return (in + lo + hi - ((k - 1) * d + 1)) / s + 1;
}

// x [N, H, W, C], w [KH, KW, C / groups, O].
Geo MakeGeo(ffi::Span<const int64_t> x, ffi::Span<const int64_t> w, const Attrs& a) {
  Geo g{x[0], x[1], x[2], x[3], w[0], w[1], w[3], 0, 0, a};
  g.OH = OutSize(g.H, g.KH, a.sh, a.pt, a.pb, a.dh);
  g.OW = OutSize(g.W, g.KW, a.sw, a.pl, a.pr, a.dw);
  return g;
}

// OpenMP threads for one call: all of them (OMP_NUM_THREADS, else the cores) only for a
// convolution big enough to pay for waking them. A small one runs on the calling XLA thread
// alone: a team of two spends longer starting and spinning, next to XLA's own pool, than the
// work takes (measured: a 2.4 MFLOP backward 20x slower on two threads than on one).
constexpr double kFlopsPerThread = 32e6;

// Read when the library loads, before any omp_set_num_threads below lowers it on a thread.
const int kMaxThreads = omp_get_max_threads();

int ThreadsFor(const Geo& g) {
  const int max_threads = kMaxThreads;
  double flops = 2.0 * g.N * g.OH * g.OW * g.O * g.KH * g.KW * (g.C / g.a.groups);
  int t = static_cast<int>(flops / kFlopsPerThread);
  return std::max(1, std::min(max_threads, t));
}

memory::desc Act(int64_t n, int64_t c, int64_t h, int64_t w, dt t) {
  return memory::desc({n, c, h, w}, t, memory::format_tag::nhwc);
}

// XLA's HWIO weights ([KH, KW, C/G, O], O = G * O/G group-major) as oneDNN dims.
memory::desc UserWeights(const Geo& g, dt t) {
  const int64_t G = g.a.groups, Og = g.O / G, Cg = g.C / G;
  const int64_t skw = Cg * g.O, skh = g.KW * skw;
  if (G == 1) return memory::desc({g.O, g.C, g.KH, g.KW}, t, {1, g.O, skh, skw});
  return memory::desc({G, Og, Cg, g.KH, g.KW}, t, {Og, 1, g.O, skh, skw});
}

memory::desc AnyWeights(const Geo& g, dt t) {
  const int64_t G = g.a.groups;
  if (G == 1) return memory::desc({g.O, g.C, g.KH, g.KW}, t, memory::format_tag::any);
  return memory::desc({G, g.O / G, g.C / G, g.KH, g.KW}, t, memory::format_tag::any);
}

dnnl::memory::dims Strides(const Geo& g) { return {g.a.sh, g.a.sw}; }
dnnl::memory::dims Dilation(const Geo& g) { return {g.a.dh - 1, g.a.dw - 1}; }
dnnl::memory::dims PadLo(const Geo& g) { return {g.a.pt, g.a.pl}; }
dnnl::memory::dims PadHi(const Geo& g) { return {g.a.pb, g.a.pr}; }

dnnl::convolution_forward::primitive_desc FwdPd(const Geo& g, dt tin, dt tout) {
  return dnnl::convolution_forward::primitive_desc(
      Engine(), dnnl::prop_kind::forward_training, dnnl::algorithm::convolution_direct,
      Act(g.N, g.C, g.H, g.W, tin), AnyWeights(g, tin), Act(g.N, g.O, g.OH, g.OW, tout),
      Strides(g), Dilation(g), PadLo(g), PadHi(g), UserScratchpad());
}

// A primitive with the reorder between XLA's weight layout and the one it chose.
struct Entry {
  dnnl::primitive prim;
  memory::desc scratch;  // the primitive's scratchpad
  memory::desc user_weights;
  bool reorder_weights = false;
  dnnl::reorder reorder;
  memory::desc reorder_scratch;
  memory weights;  // the primitive's layout
};

using Key = std::tuple<int, int64_t, int64_t, int64_t, int64_t, int64_t, int64_t, int64_t,
                       int64_t, int64_t, int64_t, int64_t, int64_t, int64_t, int64_t, int64_t,
                       int64_t, int, int>;
std::map<Key, std::unique_ptr<Entry>> g_cache;

Key MakeKey(int kind, const Geo& g, dt a, dt b) {
  return Key{kind, g.N, g.H, g.W, g.C, g.KH, g.KW, g.O, g.a.sh, g.a.sw, g.a.pt, g.a.pb,
             g.a.pl, g.a.pr, g.a.dh, g.a.dw, g.a.groups, static_cast<int>(a),
             static_cast<int>(b)};
}

// `to_user`: the primitive writes weights (backward-weights) rather than reads them.
Entry* Finish(std::unique_ptr<Entry> e, const memory::desc& prim_weights,
              const memory::desc& user, bool to_user, const Key& key) {
  e->user_weights = user;
  if (prim_weights != user) {
    e->reorder_weights = true;
    e->weights = memory(prim_weights, Engine());
    auto pd = to_user ? dnnl::reorder::primitive_desc(Engine(), prim_weights, Engine(), user,
                                                       UserScratchpad())
                      : dnnl::reorder::primitive_desc(Engine(), user, Engine(), prim_weights,
                                                       UserScratchpad());
    e->reorder = dnnl::reorder(pd);
    e->reorder_scratch = pd.scratchpad_desc();
  }
  return (g_cache[key] = std::move(e)).get();
}

Entry* GetFwd(const Geo& g, dt tin, dt tout) {
  Key key = MakeKey(0, g, tin, tout);
  if (auto it = g_cache.find(key); it != g_cache.end()) return it->second.get();
  auto pd = FwdPd(g, tin, tout);
  auto e = std::make_unique<Entry>();
  e->prim = dnnl::convolution_forward(pd);
  e->scratch = pd.scratchpad_desc();
  return Finish(std::move(e), pd.weights_desc(), UserWeights(g, tin), false, key);
}

Entry* GetBwdData(const Geo& g, dt tin, dt tout) {
  Key key = MakeKey(1, g, tin, tout);
  if (auto it = g_cache.find(key); it != g_cache.end()) return it->second.get();
  auto pd = dnnl::convolution_backward_data::primitive_desc(
      Engine(), dnnl::algorithm::convolution_direct, Act(g.N, g.C, g.H, g.W, tout),
      AnyWeights(g, tin), Act(g.N, g.O, g.OH, g.OW, tin), Strides(g), Dilation(g), PadLo(g),
      PadHi(g), FwdPd(g, tin, tin), UserScratchpad());
  auto e = std::make_unique<Entry>();
  e->prim = dnnl::convolution_backward_data(pd);
  e->scratch = pd.scratchpad_desc();
  return Finish(std::move(e), pd.weights_desc(), UserWeights(g, tin), false, key);
}

Entry* GetBwdWeights(const Geo& g, dt tin, dt tout) {
  Key key = MakeKey(2, g, tin, tout);
  if (auto it = g_cache.find(key); it != g_cache.end()) return it->second.get();
  auto pd = dnnl::convolution_backward_weights::primitive_desc(
      Engine(), dnnl::algorithm::convolution_direct, Act(g.N, g.C, g.H, g.W, tin),
      AnyWeights(g, tout), Act(g.N, g.O, g.OH, g.OW, tin), Strides(g), Dilation(g), PadLo(g),
      PadHi(g), FwdPd(g, tin, tin), UserScratchpad());
  auto e = std::make_unique<Entry>();
  e->prim = dnnl::convolution_backward_weights(pd);
  e->scratch = pd.scratchpad_desc();
  return Finish(std::move(e), pd.diff_weights_desc(), UserWeights(g, tout), true, key);
}

ffi::Error Check(const ffi::AnyBuffer& a, const ffi::AnyBuffer& b, ffi::DataType out, dt* tin,
                 dt* tout) {
  if (a.dimensions().size() != 4 || b.dimensions().size() != 4)
    return ffi::Error::InvalidArgument("oneDNN conv: operands must be rank 4");
  if (a.element_type() != b.element_type() || !ToDnnl(a.element_type(), tin) ||
      !ToDnnl(out, tout))
    return ffi::Error::InvalidArgument("oneDNN conv: dtypes must be f32 or bf16, operands equal");
  return ffi::Error::Success();
}

Attrs MakeAttrs(int64_t sh, int64_t sw, int64_t pt, int64_t pb, int64_t pl, int64_t pr,
                int64_t dh, int64_t dw, int64_t groups) {
  return Attrs{sh, sw, pt, pb, pl, pr, dh, dw, groups};
}

#define JG_TRY(expr)                          \
  do {                                        \
    ffi::Error _e = (expr);                   \
    if (_e.failure()) return _e;              \
  } while (0)

// y [N, OH, OW, O] = conv(x [N, H, W, C], w [KH, KW, C/G, O]).
ffi::Error Fwd(ffi::AnyBuffer x, ffi::AnyBuffer w, ffi::Result<ffi::AnyBuffer> y, int64_t sh,
               int64_t sw, int64_t pt, int64_t pb, int64_t pl, int64_t pr, int64_t dh,
               int64_t dw, int64_t groups) {
  dt tin, tout;
  JG_TRY(Check(x, w, y->element_type(), &tin, &tout));
  Geo g = MakeGeo(x.dimensions(), w.dimensions(), MakeAttrs(sh, sw, pt, pb, pl, pr, dh, dw, groups));
  try {
    std::lock_guard<std::mutex> lock(g_mu);
    omp_set_num_threads(ThreadsFor(g));
    Entry* e = GetFwd(g, tin, tout);
    memory xm(Act(g.N, g.C, g.H, g.W, tin), Engine(), x.untyped_data());
    memory wm(e->user_weights, Engine(), w.untyped_data());
    memory ym(Act(g.N, g.O, g.OH, g.OW, tout), Engine(), y->untyped_data());
    if (e->reorder_weights) {
      e->reorder.execute(Stream(), {{DNNL_ARG_FROM, wm},
                                    {DNNL_ARG_TO, e->weights},
                                    {DNNL_ARG_SCRATCHPAD, g_scratch.For(e->reorder_scratch)}});
      wm = e->weights;
    }
    e->prim.execute(Stream(), {{DNNL_ARG_SRC, xm},
                               {DNNL_ARG_WEIGHTS, wm},
                               {DNNL_ARG_DST, ym},
                               {DNNL_ARG_SCRATCHPAD, g_scratch.For(e->scratch)}});
    Stream().wait();
  } catch (const dnnl::error& err) {
    return ffi::Error::Internal(std::string("oneDNN conv forward: ") + err.what());
  }
  return ffi::Error::Success();
}

// dx [N, H, W, C] from dy [N, OH, OW, O] and w [KH, KW, C/G, O].
ffi::Error BwdData(ffi::AnyBuffer dy, ffi::AnyBuffer w, ffi::Result<ffi::AnyBuffer> dx,
                   int64_t sh, int64_t sw, int64_t pt, int64_t pb, int64_t pl, int64_t pr,
                   int64_t dh, int64_t dw, int64_t groups) {
  dt tin, tout;
  JG_TRY(Check(dy, w, dx->element_type(), &tin, &tout));
  Geo g = MakeGeo(dx->dimensions(), w.dimensions(), MakeAttrs(sh, sw, pt, pb, pl, pr, dh, dw, groups));
  try {
    std::lock_guard<std::mutex> lock(g_mu);
    omp_set_num_threads(ThreadsFor(g));
    Entry* e = GetBwdData(g, tin, tout);
    memory dym(Act(g.N, g.O, g.OH, g.OW, tin), Engine(), dy.untyped_data());
    memory wm(e->user_weights, Engine(), w.untyped_data());
    memory dxm(Act(g.N, g.C, g.H, g.W, tout), Engine(), dx->untyped_data());
    if (e->reorder_weights) {
      e->reorder.execute(Stream(), {{DNNL_ARG_FROM, wm},
                                    {DNNL_ARG_TO, e->weights},
                                    {DNNL_ARG_SCRATCHPAD, g_scratch.For(e->reorder_scratch)}});
      wm = e->weights;
    }
    e->prim.execute(Stream(), {{DNNL_ARG_DIFF_DST, dym},
                               {DNNL_ARG_WEIGHTS, wm},
                               {DNNL_ARG_DIFF_SRC, dxm},
                               {DNNL_ARG_SCRATCHPAD, g_scratch.For(e->scratch)}});
    Stream().wait();
  } catch (const dnnl::error& err) {
    return ffi::Error::Internal(std::string("oneDNN conv backward-data: ") + err.what());
  }
  return ffi::Error::Success();
}

// dw [KH, KW, C/G, O] from x [N, H, W, C] and dy [N, OH, OW, O].
ffi::Error BwdWeights(ffi::AnyBuffer x, ffi::AnyBuffer dy, ffi::Result<ffi::AnyBuffer> dw_out,
                      int64_t sh, int64_t sw, int64_t pt, int64_t pb, int64_t pl, int64_t pr,
                      int64_t dh, int64_t dw, int64_t groups) {
  dt tin, tout;
  JG_TRY(Check(x, dy, dw_out->element_type(), &tin, &tout));
  Geo g = MakeGeo(x.dimensions(), dw_out->dimensions(), MakeAttrs(sh, sw, pt, pb, pl, pr, dh, dw, groups));
  try {
    std::lock_guard<std::mutex> lock(g_mu);
    omp_set_num_threads(ThreadsFor(g));
    Entry* e = GetBwdWeights(g, tin, tout);
    memory xm(Act(g.N, g.C, g.H, g.W, tin), Engine(), x.untyped_data());
    memory dym(Act(g.N, g.O, g.OH, g.OW, tin), Engine(), dy.untyped_data());
    memory dwm(e->user_weights, Engine(), dw_out->untyped_data());
    memory target = e->reorder_weights ? e->weights : dwm;
    e->prim.execute(Stream(), {{DNNL_ARG_SRC, xm},
                               {DNNL_ARG_DIFF_DST, dym},
                               {DNNL_ARG_DIFF_WEIGHTS, target},
                               {DNNL_ARG_SCRATCHPAD, g_scratch.For(e->scratch)}});
    if (e->reorder_weights)
      e->reorder.execute(Stream(), {{DNNL_ARG_FROM, e->weights},
                                    {DNNL_ARG_TO, dwm},
                                    {DNNL_ARG_SCRATCHPAD, g_scratch.For(e->reorder_scratch)}});
    Stream().wait();
  } catch (const dnnl::error& err) {
    return ffi::Error::Internal(std::string("oneDNN conv backward-weights: ") + err.what());
  }
  return ffi::Error::Success();
}

template <typename B>
auto WithAttrs(B bind) {
  return std::move(bind).template Attr<int64_t>("sh").template Attr<int64_t>("sw")
      .template Attr<int64_t>("pt").template Attr<int64_t>("pb")
      .template Attr<int64_t>("pl").template Attr<int64_t>("pr")
      .template Attr<int64_t>("dh").template Attr<int64_t>("dw")
      .template Attr<int64_t>("groups");
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(JgraspOnednnConvFwd, Fwd,
                              WithAttrs(ffi::Ffi::Bind().Arg<ffi::AnyBuffer>()
                                            .Arg<ffi::AnyBuffer>().Ret<ffi::AnyBuffer>()));
XLA_FFI_DEFINE_HANDLER_SYMBOL(JgraspOnednnConvBwdData, BwdData,
                              WithAttrs(ffi::Ffi::Bind().Arg<ffi::AnyBuffer>()
                                            .Arg<ffi::AnyBuffer>().Ret<ffi::AnyBuffer>()));
XLA_FFI_DEFINE_HANDLER_SYMBOL(JgraspOnednnConvBwdWeights, BwdWeights,
                              WithAttrs(ffi::Ffi::Bind().Arg<ffi::AnyBuffer>()
                                            .Arg<ffi::AnyBuffer>().Ret<ffi::AnyBuffer>()));

extern "C" int64_t jgrasp_onednn_abi_version() { return kAbiVersion; }

// The ISA oneDNN dispatches to on this CPU, for the benchmark's report.
extern "C" int jgrasp_onednn_isa() { return static_cast<int>(dnnl::get_effective_cpu_isa()); }
