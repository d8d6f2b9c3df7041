// Owning handles for CHOLMOD and SPQR objects, so that no code frees them by hand.
//
// CHOLMOD has two interfaces that must not be mixed: the int-index one (cholmod_*, used by the
// step's sparse Cholesky) and the long-index one (cholmod_l_*, used by SPQR in the collision
// code). Every handle is tagged with the interface that allocated its object:
//  * Common<I>: a started cholmod_common (finished on destruction) that never prints and has
//    no error handler; errors are reported through return values and `status`.
//  * Ptr<T, I>: std::unique_ptr to a cholmod_sparse / cholmod_dense / cholmod_factor, freed
//    through the Common it came from.
//  * Array<T, I>: std::unique_ptr to an array CHOLMOD allocated (SPQR's column permutation),
//    freed with its length.
//  * out(handle): adapter for the T** out-parameters of CHOLMOD and SPQR calls; the handle
//    takes ownership of what the call stored when the full expression ends.
#pragma once

#include <cholmod.h>

#include <cstddef>
#include <memory>

namespace diffcloth::cholmod {

enum class Index { Int, Long };

// The calls of each interface (the int-index cholmod_* or the long-index cholmod_l_*).
template <Index I>
struct Api {
  static constexpr bool kLong = I == Index::Long;
  static void start(cholmod_common* c) {
    if constexpr (kLong)
      cholmod_l_start(c);
    else
      cholmod_start(c);
  }
  static void finish(cholmod_common* c) {
    if constexpr (kLong)
      cholmod_l_finish(c);
    else
      cholmod_finish(c);
  }
  static void free(cholmod_sparse* p, cholmod_common* c) {
    if constexpr (kLong)
      cholmod_l_free_sparse(&p, c);
    else
      cholmod_free_sparse(&p, c);
  }
  static void free(cholmod_dense* p, cholmod_common* c) {
    if constexpr (kLong)
      cholmod_l_free_dense(&p, c);
    else
      cholmod_free_dense(&p, c);
  }
  static void free(cholmod_factor* p, cholmod_common* c) {
    if constexpr (kLong)
      cholmod_l_free_factor(&p, c);
    else
      cholmod_free_factor(&p, c);
  }
  static void free_array(void* p, size_t n, size_t size, cholmod_common* c) {
    if constexpr (kLong)
      cholmod_l_free(n, size, p, c);
    else
      cholmod_free(n, size, p, c);
  }
};

// Frees one CHOLMOD object through the common it was allocated with.
template <Index I>
struct Deleter {
  cholmod_common* common = nullptr;
  template <class T>
  void operator()(T* p) const {
    if (p) Api<I>::free(p, common);
  }
};

// Frees an array of `count` elements allocated by CHOLMOD.
template <class T, Index I>
struct ArrayDeleter {
  cholmod_common* common = nullptr;
  size_t count = 0;
  void operator()(T* p) const {
    if (p) Api<I>::free_array(p, count, sizeof(T), common);
  }
};

template <class T, Index I>
using Ptr = std::unique_ptr<T, Deleter<I>>;
template <class T, Index I>
using Array = std::unique_ptr<T[], ArrayDeleter<T, I>>;

template <Index I>
class Common {
 public:
  Common() {
    Api<I>::start(&c_);
    c_.print = 0;  // never print: callers report failures themselves
    c_.error_handler = nullptr;
  }
  ~Common() { Api<I>::finish(&c_); }
  Common(const Common&) = delete;
  Common& operator=(const Common&) = delete;

  cholmod_common* get() { return &c_; }
  cholmod_common* operator->() { return &c_; }

  // An empty (or adopting) handle whose object is freed through this common.
  template <class T>
  Ptr<T, I> own(T* p = nullptr) {
    return Ptr<T, I>(p, Deleter<I>{&c_});
  }
  // An empty (or adopting) handle for an array of `count` elements.
  template <class T>
  Array<T, I> own_array(size_t count, T* p = nullptr) {
    return Array<T, I>(p, ArrayDeleter<T, I>{&c_, count});
  }

 private:
  cholmod_common c_;
};

using LongCommon = Common<Index::Long>;
using LongSparse = Ptr<cholmod_sparse, Index::Long>;
using LongDense = Ptr<cholmod_dense, Index::Long>;
using LongPermutation = Array<SuiteSparse_long, Index::Long>;

// A long-index real sparse matrix (sorted, packed, unsymmetric) or dense matrix; empty when
// CHOLMOD cannot allocate it.
inline LongSparse allocate_sparse(LongCommon& c, size_t nrow, size_t ncol, size_t nzmax) {
  return c.own(cholmod_l_allocate_sparse(nrow, ncol, nzmax, 1, 1, 0, CHOLMOD_REAL, c.get()));
}
inline LongDense allocate_dense(LongCommon& c, size_t nrow, size_t ncol) {
  return c.own(cholmod_l_allocate_dense(nrow, ncol, nrow, CHOLMOD_REAL, c.get()));
}

// out(handle) passes a T** to a C call; the handle adopts the result afterwards.
template <class Handle>
class OutPtr {
 public:
  explicit OutPtr(Handle& h) : handle_(h) {}
  ~OutPtr() { handle_.reset(raw_); }
  OutPtr(const OutPtr&) = delete;
  OutPtr& operator=(const OutPtr&) = delete;
  operator typename Handle::pointer *() { return &raw_; }

 private:
  Handle& handle_;
  typename Handle::pointer raw_ = nullptr;
};

template <class Handle>
OutPtr<Handle> out(Handle& h) {
  return OutPtr<Handle>(h);
}

}  // namespace diffcloth::cholmod
