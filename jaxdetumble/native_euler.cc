// The second derivatives of the Euler-angle dynamics (paper eq. 8-9) that the SQP's exact
// Hessian needs (jaxdetumble.transcription.trapezoidal.Trapezoidal.curvature), as one XLA FFI
// call on the CPU (sqp_curvature="native"; built and registered by jaxdetumble/native.py with
// native_banded.cc).
//
// Per node, with q = [psi, psidot, tau] (9) and the multipliers mu (3) of the psiddot rows,
//
//   phi(q) = mu . psiddot(psi, psidot, tau),   psiddot = N^-1 (omegadot - Ndot psidot),
//   omegadot = R I^-1 (R^T tau - w_b x I w_b),  w_b = R^T N psidot = E psidot,
//
// the call returns the gradient g (9) and Hessian H (9 x 9) of phi. With nu = N^-T mu and
// kappa = I^-T R^T nu, phi is linear in tau and quadratic in psidot:
//
//   phi = c(psi) + psidot^T M(psi) psidot,   c = kappa . R^T tau,
//   M = E^T [kappa]^x I E - [dN/dalpha^T nu, dN/dbeta^T nu, 0]^T,   d phi / d tau = R kappa,
//
// so only psi needs derivatives: c, M and R kappa are second-order forward mode in psi (Jet:
// value, gradient and packed Hessian in its 3 variables), and the psidot and tau rows follow
// from them exactly (d2 phi / dtau2 = d2 phi / dtau dpsidot = 0).
//
//   q: (..., K, 9), mu: (..., K, 3), I: (..., 3, 3) (one inertia for the K nodes),
//   H: (..., K, 9, 9), g: (..., K, 9).

#include <algorithm>
#include <cmath>
#include <cstdint>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr int kV = 3;                  // the Jet's variables: psi
constexpr int kP = kV * (kV + 1) / 2;  // its packed Hessian's entries (i <= j, row by row)

// The nodes go through the arithmetic kLanes at a time, one in each lane of a 32-byte vector
// (GCC / Clang vector extensions; 4 float64 or 8 float32 a vector).
template <typename T>
struct Lanes {
  static constexpr int kLanes = 32 / sizeof(T);
  typedef T V __attribute__((vector_size(32)));
};

// A value with its gradient and Hessian in the kV variables, for kLanes nodes.
template <typename V>
struct Jet {
  V v, g[kV], h[kP];
};

template <typename V>
inline Jet<V> Constant(V c) {
  Jet<V> r;
  r.v = c;
  for (int i = 0; i < kV; ++i) r.g[i] = V{};
  for (int k = 0; k < kP; ++k) r.h[k] = V{};
  return r;
}

template <typename V>
inline Jet<V> operator+(const Jet<V>& a, const Jet<V>& b) {
  Jet<V> r;
  r.v = a.v + b.v;
  for (int i = 0; i < kV; ++i) r.g[i] = a.g[i] + b.g[i];
  for (int k = 0; k < kP; ++k) r.h[k] = a.h[k] + b.h[k];
  return r;
}

template <typename V>
inline Jet<V> operator-(const Jet<V>& a, const Jet<V>& b) {
  Jet<V> r;
  r.v = a.v - b.v;
  for (int i = 0; i < kV; ++i) r.g[i] = a.g[i] - b.g[i];
  for (int k = 0; k < kP; ++k) r.h[k] = a.h[k] - b.h[k];
  return r;
}

// c a for c constant (per lane).
template <typename V>
inline Jet<V> operator*(V c, const Jet<V>& a) {
  Jet<V> r;
  r.v = c * a.v;
  for (int i = 0; i < kV; ++i) r.g[i] = c * a.g[i];
  for (int k = 0; k < kP; ++k) r.h[k] = c * a.h[k];
  return r;
}

template <typename V>
inline Jet<V> operator-(const Jet<V>& a) {
  return (V{} - 1) * a;
}

template <typename V>
inline Jet<V> operator*(const Jet<V>& a, const Jet<V>& b) {
  Jet<V> r;
  r.v = a.v * b.v;
  for (int i = 0; i < kV; ++i) r.g[i] = a.v * b.g[i] + b.v * a.g[i];
  for (int i = 0, k = 0; i < kV; ++i)
    for (int j = i; j < kV; ++j, ++k)
      r.h[k] = a.v * b.h[k] + b.v * a.h[k] + a.g[i] * b.g[j] + a.g[j] * b.g[i];
  return r;
}

// f(a) from f(a.v), f'(a.v), f''(a.v) (the chain rule to second order).
template <typename V>
inline Jet<V> Chain(const Jet<V>& a, V f, V f1, V f2) {
  Jet<V> r;
  r.v = f;
  for (int i = 0; i < kV; ++i) r.g[i] = f1 * a.g[i];
  for (int i = 0, k = 0; i < kV; ++i)
    for (int j = i; j < kV; ++j, ++k) r.h[k] = f1 * a.h[k] + f2 * a.g[i] * a.g[j];
  return r;
}

template <typename V>
inline Jet<V> Reciprocal(const Jet<V>& a) {
  const V inv = 1 / a.v;
  return Chain(a, inv, -inv * inv, 2 * inv * inv * inv);
}

// The variable i at x.
template <typename V>
inline Jet<V> Variable(V x, int i) {
  Jet<V> r = Constant(x);
  r.g[i] = V{} + 1;
  return r;
}

// sin and cos of the variable i at x (the sines and cosines lane by lane).
template <typename T, typename V>
inline void SinCos(V x, int i, Jet<V>& s, Jet<V>& c) {
  V sx, cx;
  for (int l = 0; l < Lanes<T>::kLanes; ++l) sx[l] = std::sin(x[l]), cx[l] = std::cos(x[l]);
  s = Constant(sx), c = Constant(cx);
  s.g[i] = cx, c.g[i] = -sx;
  const int k = i * kV - i * (i - 1) / 2;  // (i, i) in the packed rows
  s.h[k] = -sx, c.h[k] = -cx;
}

template <typename V>
inline Jet<V> Dot3(const Jet<V>* a, const Jet<V>* b) {
  return a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
}

// M x for a constant 3 x 3 M (row-major).
template <typename V>
inline void ConstMv(const V* M, const Jet<V>* x, Jet<V>* y) {
  for (int i = 0; i < 3; ++i) y[i] = M[3 * i] * x[0] + M[3 * i + 1] * x[1] + M[3 * i + 2] * x[2];
}

// R^T x for a Jet 3 x 3 R (row-major) and Jet x, or a constant x.
template <typename V>
inline void JetMtv(const Jet<V>* R, const Jet<V>* x, Jet<V>* y) {
  for (int j = 0; j < 3; ++j) y[j] = R[j] * x[0] + R[3 + j] * x[1] + R[6 + j] * x[2];
}

template <typename V>
inline void JetMtv(const Jet<V>* R, const V* x, Jet<V>* y) {
  for (int j = 0; j < 3; ++j) y[j] = x[0] * R[j] + x[1] * R[3 + j] + x[2] * R[6 + j];
}

// The inverse of a 3 x 3 matrix by the adjugate (jaxdetumble.dynamics.inv3).
template <typename T>
void Inverse3(const T* A, T* X) {
  const T c[9] = {A[4] * A[8] - A[5] * A[7], A[5] * A[6] - A[3] * A[8], A[3] * A[7] - A[4] * A[6],
                  A[7] * A[2] - A[8] * A[1], A[8] * A[0] - A[6] * A[2], A[6] * A[1] - A[7] * A[0],
                  A[1] * A[5] - A[2] * A[4], A[2] * A[3] - A[0] * A[5], A[0] * A[4] - A[1] * A[3]};
  const T det = A[0] * c[0] + A[1] * c[1] + A[2] * c[2];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) X[3 * i + j] = c[3 * j + i] / det;  // the cofactors' transpose
}

// sum_i c_i a_i for constants c (per lane).
template <typename V>
inline Jet<V> Combine(const V* c, const Jet<V>* a, int n) {
  Jet<V> r = c[0] * a[0];
  for (int i = 1; i < n; ++i) r = r + c[i] * a[i];
  return r;
}

// kLanes nodes: H (9 x 9, row-major) and g (9) of phi at q for the inertia I, I^-1 (row-major,
// the same in every lane).
template <typename T, typename V>
void Nodes(const V* q, const V* mu, const V* I, const V* Iinv, V* H, V* g) {
  Jet<V> sa, ca, sb, cb, sg, cg;
  SinCos<T>(q[0], 0, sa, ca), SinCos<T>(q[1], 1, sb, cb), SinCos<T>(q[2], 2, sg, cg);
  const V* pd = q + 3;
  const V zero{};
  const Jet<V> ss = sb * sg, sc = sb * cg, cbsg = cb * sg, cbcg = cb * cg;
  // R = Rz(alpha) Ry(beta) Rx(gamma) (jaxdetumble.rotations.rotation_entries)
  const Jet<V> R[9] = {ca * cb, ca * ss - sa * cg, ca * sc + sa * sg,
                       sa * cb, sa * ss + ca * cg, sa * sc - ca * sg,
                       -sb,     cbsg,              cbcg};
  // nu = N^-T mu, N^-1 = [[ca sb / cb, sa sb / cb, 1], [-sa, ca, 0], [ca / cb, sa / cb, 0]]
  const Jet<V> icb = Reciprocal(cb), ci = ca * icb, si = sa * icb;
  const Jet<V> m = mu[0] * sb + Constant(mu[2]);
  const Jet<V> nu[3] = {m * ci - mu[1] * sa, m * si + mu[1] * ca, Constant(mu[0])};
  Jet<V> Rnu[3], kap[3], Rt_tau[3];
  JetMtv(R, nu, Rnu);
  V IinvT[9];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) IinvT[3 * i + j] = Iinv[3 * j + i];
  ConstMv(IinvT, Rnu, kap);
  JetMtv(R, q + 6, Rt_tau);
  const Jet<V> c = Dot3(kap, Rt_tau);
  // K = [kappa]^x I, P = K E, E = [[-sb, 0, 1], [cb sg, cg, 0], [cb cg, -sg, 0]]
  Jet<V> K[9], P[9], M[9];
  for (int j = 0; j < 3; ++j) {
    const V Ic[3] = {I[j], I[3 + j], I[6 + j]};
    K[j] = Ic[2] * kap[1] - Ic[1] * kap[2];
    K[3 + j] = Ic[0] * kap[2] - Ic[2] * kap[0];
    K[6 + j] = Ic[1] * kap[0] - Ic[0] * kap[1];
  }
  for (int i = 0; i < 3; ++i) {
    const Jet<V>* Ki = K + 3 * i;
    P[3 * i] = Ki[1] * cbsg + Ki[2] * cbcg - Ki[0] * sb;
    P[3 * i + 1] = Ki[1] * cg - Ki[2] * sg;
    P[3 * i + 2] = Ki[0];
  }
  // M = E^T P - [dN/dalpha^T nu, dN/dbeta^T nu, 0]^T (jaxdetumble.rotations.rate_partials_entries)
  const Jet<V> cacb = ca * cb, sacb = sa * cb;
  const Jet<V> da[3] = {Constant(zero), -(ca * nu[0] + sa * nu[1]), cacb * nu[1] - sacb * nu[0]};
  const Jet<V> db2 = -(sb * (ca * nu[0] + sa * nu[1]) + cb * nu[2]);
  for (int j = 0; j < 3; ++j) {
    M[j] = cbsg * P[3 + j] + cbcg * P[6 + j] - sb * P[j] - da[j];
    M[3 + j] = cg * P[3 + j] - sg * P[6 + j];
    M[6 + j] = P[j];
  }
  M[5] = M[5] - db2;
  // phi's psi derivatives: c + psidot^T M psidot
  V pp[9];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) pp[3 * i + j] = pd[i] * pd[j];
  const Jet<V> phi = c + Combine(pp, M, 9);
  for (int i = 0; i < 81; ++i) H[i] = zero;
  for (int i = 0, k = 0; i < 3; ++i)
    for (int j = i; j < 3; ++j, ++k) H[9 * i + j] = H[9 * j + i] = phi.h[k];
  for (int i = 0; i < 3; ++i) g[i] = phi.g[i];
  // d phi / d psidot = (M + M^T) psidot, and its psi derivatives; d2 phi / dpsidot2 = M + M^T
  for (int j = 0; j < 3; ++j) {
    const Jet<V> Sj[3] = {M[3 * j] + M[j], M[3 * j + 1] + M[3 + j], M[3 * j + 2] + M[6 + j]};
    const Jet<V> gj = Combine(pd, Sj, 3);
    g[3 + j] = gj.v;
    for (int k = 0; k < 3; ++k) H[9 * k + 3 + j] = H[9 * (3 + j) + k] = gj.g[k];
    for (int i = 0; i < 3; ++i) H[9 * (3 + j) + 3 + i] = Sj[i].v;
  }
  // d phi / d tau = R kappa and its psi derivatives
  for (int r = 0; r < 3; ++r) {
    const Jet<V> a = Dot3(R + 3 * r, kap);
    g[6 + r] = a.v;
    for (int i = 0; i < 3; ++i) H[9 * (6 + r) + i] = H[9 * i + 6 + r] = a.g[i];
  }
}

// K nodes of one problem, kLanes at a time (the last group's spare lanes repeat its last node).
template <typename T>
void Problem(int64_t K, const T* q, const T* mu, const T* I, T* H, T* g) {
  using V = typename Lanes<T>::V;
  constexpr int L = Lanes<T>::kLanes;
  T Iinv_[9];
  Inverse3(I, Iinv_);
  V Iv[9], Iinv[9], qv[9], muv[3], Hv[81], gv[9];
  for (int i = 0; i < 9; ++i) Iv[i] = V{} + I[i], Iinv[i] = V{} + Iinv_[i];
  for (int64_t k0 = 0; k0 < K; k0 += L) {
    const int n = static_cast<int>(std::min<int64_t>(L, K - k0));
    for (int l = 0; l < L; ++l) {
      const int64_t k = k0 + std::min(l, n - 1);
      for (int i = 0; i < 9; ++i) qv[i][l] = q[9 * k + i];
      for (int i = 0; i < 3; ++i) muv[i][l] = mu[3 * k + i];
    }
    Nodes<T>(qv, muv, Iv, Iinv, Hv, gv);
    for (int l = 0; l < n; ++l) {
      const int64_t k = k0 + l;
      for (int i = 0; i < 81; ++i) H[81 * k + i] = Hv[i][l];
      for (int i = 0; i < 9; ++i) g[9 * k + i] = gv[i][l];
    }
  }
}

template <typename Buffer>
inline int64_t Size(const Buffer& x) {
  return static_cast<int64_t>(x.element_count());
}

template <ffi::DataType dtype>
ffi::Error EulerCurvatureImpl(ffi::Buffer<dtype> q, ffi::Buffer<dtype> mu, ffi::Buffer<dtype> I,
                              ffi::ResultBuffer<dtype> H, ffi::ResultBuffer<dtype> g) {
  using T = ffi::NativeType<dtype>;
  const int64_t batch = Size(I) / 9;
  if (Size(I) != 9 * batch || batch < 1 || Size(q) % (9 * batch) != 0)
    return ffi::Error::InvalidArgument("q (..., K, 9) and I (..., 3, 3) disagree");
  const int64_t K = Size(q) / (9 * batch);
  if (Size(mu) != 3 * K * batch || Size(*H) != 81 * K * batch || Size(*g) != 9 * K * batch)
    return ffi::Error::InvalidArgument("mu (..., K, 3), H (..., K, 9, 9), g (..., K, 9)");
  for (int64_t p = 0; p < batch; ++p)
    Problem(K, q.typed_data() + 9 * K * p, mu.typed_data() + 3 * K * p, I.typed_data() + 9 * p,
            H->typed_data() + 81 * K * p, g->typed_data() + 9 * K * p);
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(jaxdetumble_euler_curvature_f64, EulerCurvatureImpl<ffi::DataType::F64>);
XLA_FFI_DEFINE_HANDLER_SYMBOL(jaxdetumble_euler_curvature_f32, EulerCurvatureImpl<ffi::DataType::F32>);
