// Vectorisable float32 math shared by the native kernels (group_norm.cc, local_attention.cc):
// no libm calls inside `omp simd` loops.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>

namespace jgrasp {

// exp(v) for v in float32 range, vectorisable (no libm call): v = k ln2 + r, |r| <= ln2 / 2,
// e^r by its degree-6 Taylor polynomial (relative error < 3e-7 on that interval), 2^k through
// the exponent bits. v is clamped to [-87, 88] first (e^-87, e^88: finite, normal floats).
inline float Exp(float v) {
  v = std::min(88.0f, std::max(-87.0f, v));
  const float k = std::nearbyint(v * 1.44269504f);
  const float r = v - k * 0.693145752f - k * 1.42860677e-6f;
  float p = 1.0f / 720.0f;
  p = p * r + 1.0f / 120.0f;
  p = p * r + 1.0f / 24.0f;
  p = p * r + 1.0f / 6.0f;
  p = p * r + 0.5f;
  p = p * r + 1.0f;
  p = p * r + 1.0f;
  int32_t bits = (static_cast<int32_t>(k) + 127) << 23;
  float scale;
  std::memcpy(&scale, &bits, sizeof(scale));
  return p * scale;
}

inline float Sigmoid(float z) { return 1.0f / (1.0f + Exp(-z)); }

}  // namespace jgrasp
