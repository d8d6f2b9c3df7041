// Sparse Cholesky with CHOLMOD: analyse a pattern once, factor many matrices on it, and keep
// a numeric factor alive for reuse (the forward solve and the backward adjoint solve share it).
// Uses CHOLMOD's int-index interface; every CHOLMOD object is held by a handle of
// core/cholmod_handles.h.
#pragma once

#include <cstdint>
#include <memory>
#include <mutex>
#include <stdexcept>
#include <string>
#include <vector>

#include "core/cholmod_handles.h"

namespace diffcloth {

class CholmodSolver;

// The factorization met a non-positive pivot; `column` is the matrix's own column index (the
// fill-reducing permutation undone), -1 if CHOLMOD did not say.
struct NotPositiveDefinite : std::runtime_error {
  NotPositiveDefinite(const std::string& what, int64_t column)
      : std::runtime_error(what), column(column) {}
  int64_t column;
};

// A numeric factor of one matrix. Holds its solver alive.
class CholeskyFactor {
 public:
  // Takes ownership of L, allocated through solver's CHOLMOD common.
  CholeskyFactor(std::shared_ptr<CholmodSolver> solver, cholmod_factor* L);
  ~CholeskyFactor();
  CholeskyFactor(const CholeskyFactor&) = delete;
  CholeskyFactor& operator=(const CholeskyFactor&) = delete;

  // x = A^-1 b for `nrhs` right-hand sides stored column after column.
  void solve(const double* b, double* x, int nrhs = 1) const;
  // Bytes held by the numeric factor.
  int64_t bytes() const;
  // Whether CHOLMOD took the supernodal factorization (else the simplicial one).
  bool supernodal() const;

 private:
  std::shared_ptr<CholmodSolver> solver_;
  cholmod::Ptr<cholmod_factor, cholmod::Index::Int> L_;
};

class CholmodSolver : public std::enable_shared_from_this<CholmodSolver> {
 public:
  // Upper-triangular compressed-column pattern of a symmetric n x n matrix (arrays are copied).
  // The analysis tries AMD, METIS and nested dissection and keeps the least fill; `quick`
  // runs AMD alone (for patterns that live a few steps).
  CholmodSolver(int n, const std::vector<int>& col_ptr, const std::vector<int>& row_index,
                bool quick = false);
  ~CholmodSolver();
  CholmodSolver(const CholmodSolver&) = delete;
  CholmodSolver& operator=(const CholmodSolver&) = delete;

  // Factor the matrix with these values (in pattern order). Throws NotPositiveDefinite if the
  // matrix is not positive definite, std::runtime_error on other failures. Runs on the
  // calling thread alone (cholmod_solver.cpp says why).
  std::shared_ptr<CholeskyFactor> factorize(const double* values);
  // A solver of the same pattern and analysis (the symbolic factor copied, so its factors
  // equal this one's bit for bit) with its own CHOLMOD workspace and lock: its
  // factorizations and solves run in parallel with this one's.
  std::shared_ptr<CholmodSolver> replica();
  int n() const { return n_; }
  // Released numeric factors kept for the next factorizations (cholmod_solver.cpp).
  int spare_factors() const {
    std::lock_guard<std::mutex> lock(mutex_);
    return static_cast<int>(spare_.size());
  }
  int64_t nnz() const { return static_cast<int64_t>(row_index_.size()); }

 private:
  friend class CholeskyFactor;
  struct ReplicaOf {
    CholmodSolver* source;
  };
  explicit CholmodSolver(ReplicaOf of);
  // The matrix in the form CHOLMOD's numeric factorization reads it (cholmod_solver.cpp):
  // the fill-reducing permutation applied, the triangle that the factor's kind takes.
  struct Permuted {
    std::vector<int> col_ptr, row_index;
    std::vector<int> position;  // entry k of the pattern is entry position[k] of this one
    int stype = 0;
  };
  void permute_pattern();
  int n_;
  std::vector<int> col_ptr_, row_index_;
  Permuted permuted_;
  std::vector<double> values_;                   // in permuted_'s order
  cholmod::Common<cholmod::Index::Int> common_;  // declared before the objects it frees
  cholmod::Ptr<cholmod_factor, cholmod::Index::Int> symbolic_;
  // Numeric factors of released CholeskyFactors, factored into again by factorize (see
  // kSpareFactorBytes in cholmod_solver.cpp).
  std::vector<cholmod::Ptr<cholmod_factor, cholmod::Index::Int>> spare_;
  mutable std::mutex mutex_;  // CHOLMOD's common workspace is not reentrant
  // Under mutex_: keeps L as a spare if the bound allows, else frees it.
  void release(cholmod::Ptr<cholmod_factor, cholmod::Index::Int> L);
};

}  // namespace diffcloth
