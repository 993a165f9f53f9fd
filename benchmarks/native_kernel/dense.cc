// A hand-fused native kernel for the dense part of a pull's kinetics step:
// one pass over the slots computing the WLC force (Eq. 1, float32), the
// three Bell factors (A1.1-A1.3, float32), the two trapezoid integrals (A1.7-A1.8,
// float64), the event flag, the integration error, the force sum and the regularised
// count -- what `kinetics.trial_step` does in about 13 XLA passes. A measurement, not
// part of the package: `benchmarks/bench_native_kernel.py` builds it with g++ and
// times it against the XLA passes in one process.
//
// Dense: one thread. Dense2: the slots split in two halves, one on XLA's intra-op
// thread pool. Build: g++ -O3 -march=native -fopenmp-simd -fno-math-errno
// -fno-trapping-math (without the last, GCC keeps the float selects as branches and
// the loop stays scalar) -shared -fPIC -I$(python -c "import jax.ffi; print(jax.ffi.include_dir())")
#include <cmath>
#include <cstdint>
#include <cstring>
#include <immintrin.h>
#include <atomic>
#include "xla/ffi/api/ffi.h"
namespace ffi = xla::ffi;

static inline float mn(float v) { return v < 80.0f ? v : 80.0f; }
// exp in float32: 2^n e^r with |r| <= ln2/2 and a degree-6 polynomial (Cephes expf);
// written out so that the loop vectorises (no libm call)
static inline float exp_f32(float x) {
  x = x < -87.0f ? -87.0f : x; x = x > 88.0f ? 88.0f : x;
  const float t = x * 1.44269504088896341f;
  float n = (t + 12582912.0f) - 12582912.0f;  // round to nearest, |t| < 2^22
  float r = fmaf(n, -0.693359375f, x);
  r = fmaf(n, 2.12194440e-4f, r);
  float p = 1.9875691500e-4f;
  p = fmaf(p, r, 1.3981999507e-3f);
  p = fmaf(p, r, 8.3334519073e-3f);
  p = fmaf(p, r, 4.1665795894e-2f);
  p = fmaf(p, r, 1.6666665459e-1f);
  p = fmaf(p, r, 5.0000001201e-1f);
  p = fmaf(p * r, r, r) + 1.0f;
  int32_t e = ((int32_t)n + 127) << 23;
  float s; std::memcpy(&s, &e, 4);
  return p * s;
}


static void dense_loop(int64_t m, float xf, double hdt, int ld, float scale, float zr, float a0, float b0, float ae,
    float bb, float bf, float be, float inv_b, float fr, float kr,
    const double* __restrict LA, const int32_t* __restrict NB, const uint8_t* __restrict ATu,
    const double* __restrict IS, const double* __restrict IE, const float* __restrict RS, const float* __restrict RE,
    const double* __restrict TH, const double* __restrict THE, const double* __restrict LC,
    double* __restrict IS1, double* __restrict IE1, float* __restrict RS1, float* __restrict RE1, uint8_t* __restrict EVu,
    double* out) {
  double err = 0.0, fsum = 0.0, nreg = 0.0;
#pragma omp simd reduction(max:err) reduction(+:fsum) reduction(+:nreg)
  for (int64_t j = 0; j < m; ++j) {
    const int a = ATu[j];
    const float laf = (float)LA[j];
    float z = xf / laf; const float sg = z >= 0.0f ? 1.0f : -1.0f; z = z * sg;
    const int beyond = z > zr; const float zs = beyond ? zr : z;
    const float om = 1.0f - zs;
    const float fred = beyond ? fr + kr * (z - zr) : 0.25f / (om * om) - 0.25f + zs;
    const float ff = a ? scale * sg * fred : 0.0f;
    const int32_t n = NB[j]; const float nf = (float)n;
    float gs = a0 * exp_f32(mn(ff * bb)) * nf - b0 * exp_f32(mn(-ff * bf)) * ((float)LC[j] * inv_b - 2.0f * nf);
    gs = ((n > 0) & a) ? gs : 0.0f;
    const float ge = a ? ae * exp_f32(mn(ff * be)) : 0.0f;
    const double g1s = gs, g1e = ge;
    const int act = a & ld;
    const double rs = RS[j], re = RE[j], is0 = IS[j], ie0 = IE[j];
    const double is = act ? is0 + hdt * (rs + g1s) : is0;
    const double ie = act ? ie0 + hdt * (re + g1e) : ie0;
    const int ev = act & (((n > 0) & (is >= TH[j])) | (ie >= THE[j]));
    const double d1 = fabs(g1s - rs), d2 = fabs(g1e - re);
    double corr = (d1 > d2 ? d1 : d2) * hdt;
    corr = (act & !ev) ? corr : 0.0;
    const int fin = ((is - is) == 0.0) & ((ie - ie) == 0.0);
    corr = fin ? corr : INFINITY;
    err = err > corr ? err : corr; fsum += (double)ff; nreg += ((a != 0) & (z > zr)) ? 1.0 : 0.0;
    IS1[j] = is; IE1[j] = ie; RS1[j] = gs; RE1[j] = ge; EVu[j] = (uint8_t)ev;
  }
  out[0] = err; out[1] = fsum; out[2] = nreg;
}

// the buffers of one call, in the order of the binding below
#define DENSE_PARAMS                                                                              \
  ffi::Buffer<ffi::F64> sc, ffi::Buffer<ffi::F64> la, ffi::Buffer<ffi::S32> nb,                  \
      ffi::Buffer<ffi::PRED> att, ffi::Buffer<ffi::F64> is0, ffi::Buffer<ffi::F64> ie0,          \
      ffi::Buffer<ffi::F32> rs0, ffi::Buffer<ffi::F32> re0, ffi::Buffer<ffi::F64> th,            \
      ffi::Buffer<ffi::F64> the, ffi::Buffer<ffi::F64> lc, ffi::ResultBuffer<ffi::F64> is1,      \
      ffi::ResultBuffer<ffi::F64> ie1, ffi::ResultBuffer<ffi::F32> rs1,                          \
      ffi::ResultBuffer<ffi::F32> re1, ffi::ResultBuffer<ffi::PRED> evb,                         \
      ffi::ResultBuffer<ffi::F64> red
#define DENSE_ARGS sc, la, nb, att, is0, ie0, rs0, re0, th, the, lc, is1, ie1, rs1, re1, evb, red

// one call: on this thread alone (pool == nullptr), or half the slots on XLA's pool
static ffi::Error Run(ffi::ThreadPool* pool, DENSE_PARAMS) {
  const double* s = sc.typed_data();
  const double x = s[0], dt = s[1]; const bool loading = s[2] != 0.0;
  const float scale = (float)s[3], zr = (float)s[4], a0 = (float)s[5], b0 = (float)s[6], ae = (float)s[7];
  const float bb = (float)s[8], bf = (float)s[9], be = (float)s[10], inv_b = (float)s[11];
  const float fr = 0.25f / ((1.0f - zr) * (1.0f - zr)) - 0.25f + zr, kr = 0.5f / ((1.0f - zr) * (1.0f - zr) * (1.0f - zr)) + 1.0f;
  const int64_t m = la.element_count();
  const float xf = (float)x;
  const double* LA = la.typed_data(); const int32_t* NB = nb.typed_data();
  const uint8_t* AT = reinterpret_cast<const uint8_t*>(att.typed_data());
  const double *IS = is0.typed_data(), *IE = ie0.typed_data();
  const float *RS = rs0.typed_data(), *RE = re0.typed_data();
  const double *TH = th.typed_data(), *THE = the.typed_data(), *LC = lc.typed_data();
  double *IS1 = is1->typed_data(), *IE1 = ie1->typed_data();
  float *RS1 = rs1->typed_data(), *RE1 = re1->typed_data();
  uint8_t* EV = reinterpret_cast<uint8_t*>(evb->typed_data());
  const double hdt = 0.5 * dt;
  auto part = [&](int64_t lo, int64_t hi, double* r) {
    const unsigned csr = _mm_getcsr(); _mm_setcsr(csr | 0x8040);  // FTZ | DAZ, as XLA runs
    dense_loop(hi - lo, xf, hdt, loading ? 1 : 0, scale, zr, a0, b0, ae, bb, bf, be, inv_b, fr, kr, LA + lo, NB + lo,
        AT + lo, IS + lo, IE + lo, RS + lo, RE + lo, TH + lo, THE + lo, LC + lo,
        IS1 + lo, IE1 + lo, RS1 + lo, RE1 + lo, EV + lo, r);
    _mm_setcsr(csr);
  };
  double* R = red->typed_data();
  if (pool == nullptr) {
    part(0, m, R);
    return ffi::Error::Success();
  }
  const int64_t half = (m / 2 / 64) * 64;
  double r0[3], r1[3];
  std::atomic<int> done{0};
  pool->Schedule([&]() { part(half, m, r1); done.store(1, std::memory_order_release); });
  part(0, half, r0);
  while (!done.load(std::memory_order_acquire)) _mm_pause();
  R[0] = r0[0] > r1[0] ? r0[0] : r1[0]; R[1] = r0[1] + r1[1]; R[2] = r0[2] + r1[2];
  return ffi::Error::Success();
}

static ffi::Error DenseImpl(DENSE_PARAMS) { return Run(nullptr, DENSE_ARGS); }
static ffi::Error Dense2Impl(ffi::ThreadPool pool, DENSE_PARAMS) { return Run(&pool, DENSE_ARGS); }

#define DENSE_BINDING                                                                             \
  Arg<ffi::Buffer<ffi::F64>>().Arg<ffi::Buffer<ffi::F64>>().Arg<ffi::Buffer<ffi::S32>>()          \
      .Arg<ffi::Buffer<ffi::PRED>>().Arg<ffi::Buffer<ffi::F64>>().Arg<ffi::Buffer<ffi::F64>>()   \
      .Arg<ffi::Buffer<ffi::F32>>().Arg<ffi::Buffer<ffi::F32>>().Arg<ffi::Buffer<ffi::F64>>()    \
      .Arg<ffi::Buffer<ffi::F64>>().Arg<ffi::Buffer<ffi::F64>>()                                 \
      .Ret<ffi::Buffer<ffi::F64>>().Ret<ffi::Buffer<ffi::F64>>().Ret<ffi::Buffer<ffi::F32>>()    \
      .Ret<ffi::Buffer<ffi::F32>>().Ret<ffi::Buffer<ffi::PRED>>().Ret<ffi::Buffer<ffi::F64>>()

XLA_FFI_DEFINE_HANDLER_SYMBOL(Dense, DenseImpl, ffi::Ffi::Bind().DENSE_BINDING);
XLA_FFI_DEFINE_HANDLER_SYMBOL(Dense2, Dense2Impl, ffi::Ffi::Bind().Ctx<ffi::ThreadPool>().DENSE_BINDING);
