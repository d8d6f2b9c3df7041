// Forward-mode dual numbers with a fixed number of derivative directions.
//
// The exact backward of the implicit step needs the derivative of the force Jacobian (third
// derivatives of the energy). Per element the functions involved are small, so they are written
// once as templates over the scalar type and evaluated with Dual<N>: one pass gives the value
// and N directional derivatives (all partials over an element's coordinates, or, seeded with
// given directions, products with a Jacobian, as the bending angle's Hessian times y and w).
#pragma once

#include <cmath>

namespace diffcloth {

template <int N>
struct Dual {
  double v = 0.0;
  double d[N] = {};

  Dual() = default;
  Dual(double value) : v(value) {}  // NOLINT: constants convert implicitly
  static Dual variable(double value, int index) {
    Dual r(value);
    r.d[index] = 1.0;
    return r;
  }
};

inline double value(double x) { return x; }
template <int N>
inline double value(const Dual<N>& x) {
  return x.v;
}

#define DC_DUAL_LOOP(expr)      \
  for (int i = 0; i < N; ++i) { \
    expr;                       \
  }

template <int N>
inline Dual<N> operator+(const Dual<N>& a, const Dual<N>& b) {
  Dual<N> r(a.v + b.v);
  DC_DUAL_LOOP(r.d[i] = a.d[i] + b.d[i]);
  return r;
}
template <int N>
inline Dual<N> operator-(const Dual<N>& a, const Dual<N>& b) {
  Dual<N> r(a.v - b.v);
  DC_DUAL_LOOP(r.d[i] = a.d[i] - b.d[i]);
  return r;
}
template <int N>
inline Dual<N> operator-(const Dual<N>& a) {
  Dual<N> r(-a.v);
  DC_DUAL_LOOP(r.d[i] = -a.d[i]);
  return r;
}
template <int N>
inline Dual<N> operator*(const Dual<N>& a, const Dual<N>& b) {
  Dual<N> r(a.v * b.v);
  DC_DUAL_LOOP(r.d[i] = a.d[i] * b.v + a.v * b.d[i]);
  return r;
}
template <int N>
inline Dual<N> operator*(const Dual<N>& a, double b) {
  Dual<N> r(a.v * b);
  DC_DUAL_LOOP(r.d[i] = a.d[i] * b);
  return r;
}
template <int N>
inline Dual<N> operator*(double a, const Dual<N>& b) {
  return b * a;
}
template <int N>
inline Dual<N> operator/(const Dual<N>& a, const Dual<N>& b) {
  const double inv = 1.0 / b.v;
  const double q = a.v * inv;
  Dual<N> r(q);
  DC_DUAL_LOOP(r.d[i] = (a.d[i] - q * b.d[i]) * inv);
  return r;
}
template <int N>
inline Dual<N> operator/(const Dual<N>& a, double b) {
  return a * (1.0 / b);
}
template <int N>
inline Dual<N> operator/(double a, const Dual<N>& b) {
  return Dual<N>(a) / b;
}
template <int N>
inline Dual<N> operator+(const Dual<N>& a, double b) {
  Dual<N> r = a;
  r.v += b;
  return r;
}
template <int N>
inline Dual<N> operator+(double a, const Dual<N>& b) {
  return b + a;
}
template <int N>
inline Dual<N> operator-(const Dual<N>& a, double b) {
  Dual<N> r = a;
  r.v -= b;
  return r;
}
template <int N>
inline Dual<N> operator-(double a, const Dual<N>& b) {
  return (-b) + a;
}
template <int N>
inline Dual<N>& operator+=(Dual<N>& a, const Dual<N>& b) {
  a = a + b;
  return a;
}
template <int N>
inline Dual<N>& operator-=(Dual<N>& a, const Dual<N>& b) {
  a = a - b;
  return a;
}

// sqrt with a zero derivative at 0, where the true one is infinite: the callers only reach 0 at
// isotropic or degenerate states, where a subgradient of 0 is the meaningful choice.
inline double safe_sqrt(double x) { return std::sqrt(x > 0.0 ? x : 0.0); }
template <int N>
inline Dual<N> safe_sqrt(const Dual<N>& a) {
  if (!(a.v > 0.0)) return Dual<N>(0.0);
  const double s = std::sqrt(a.v);
  Dual<N> r(s);
  const double k = 0.5 / s;
  DC_DUAL_LOOP(r.d[i] = a.d[i] * k);
  return r;
}

inline double abs_value(double x) { return std::fabs(x); }
template <int N>
inline Dual<N> abs_value(const Dual<N>& a) {
  return a.v < 0.0 ? -a : a;
}

// (1 - e^-z) / z, the mean over [0, 1] of e^(-z s), for z >= 0 (1 at z = 0).
inline double decay_mean_value(double z) {
  return z < 1e-5 ? 1.0 - z * (0.5 - z / 6.0) : -std::expm1(-z) / z;
}
inline double decay_mean_slope(double z) {
  return z < 1e-4 ? -0.5 + z / 3.0 : (std::exp(-z) * (1.0 + z) - 1.0) / (z * z);
}
inline double decay_mean(double z) { return decay_mean_value(z); }
template <int N>
inline Dual<N> decay_mean(const Dual<N>& z) {
  Dual<N> r(decay_mean_value(z.v));
  const double k = decay_mean_slope(z.v);
  DC_DUAL_LOOP(r.d[i] = z.d[i] * k);
  return r;
}

// atan2 with a zero derivative at the origin (where it is undefined).
inline double atan2_value(double y, double x) { return std::atan2(y, x); }
template <int N>
inline Dual<N> atan2_value(const Dual<N>& y, const Dual<N>& x) {
  Dual<N> r(std::atan2(y.v, x.v));
  const double den = x.v * x.v + y.v * y.v;
  if (den > 0.0) {
    const double a = x.v / den, b = -y.v / den;
    DC_DUAL_LOOP(r.d[i] = a * y.d[i] + b * x.d[i]);
  }
  return r;
}

#undef DC_DUAL_LOOP

}  // namespace diffcloth
