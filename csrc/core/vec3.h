// A minimal 3-vector over any scalar type (double or Dual<N>) for the per-element kernels.
#pragma once

#include "core/dual.h"

namespace diffcloth {

template <class T>
struct V3 {
  T x, y, z;
  V3() : x(0.0), y(0.0), z(0.0) {}
  V3(const T& a, const T& b, const T& c) : x(a), y(b), z(c) {}
  template <class P>
  static V3 load(const P* p) {
    return V3(T(p[0]), T(p[1]), T(p[2]));
  }
  const T& operator[](int i) const { return i == 0 ? x : (i == 1 ? y : z); }
};

template <class T>
inline V3<T> operator+(const V3<T>& a, const V3<T>& b) {
  return {a.x + b.x, a.y + b.y, a.z + b.z};
}
template <class T>
inline V3<T> operator-(const V3<T>& a, const V3<T>& b) {
  return {a.x - b.x, a.y - b.y, a.z - b.z};
}
template <class T, class S>
inline V3<T> operator*(const V3<T>& a, const S& s) {
  return {a.x * s, a.y * s, a.z * s};
}
template <class T, class S>
inline V3<T> operator*(const S& s, const V3<T>& a) {
  return a * s;
}
template <class T>
inline T dot(const V3<T>& a, const V3<T>& b) {
  return a.x * b.x + a.y * b.y + a.z * b.z;
}
// Dot product with a constant (double) vector.
template <class T>
inline T dotc(const V3<T>& a, const V3<double>& b) {
  return a.x * b.x + a.y * b.y + a.z * b.z;
}
template <class T>
inline V3<T> cross(const V3<T>& a, const V3<T>& b) {
  return {a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x};
}
template <class T>
inline V3<double> values(const V3<T>& a) {
  return {value(a.x), value(a.y), value(a.z)};
}

}  // namespace diffcloth
