#include "core/cholmod_solver.h"

#include <algorithm>
#include <atomic>
#include <cstring>

#include "core/cholmod_openmp.h"

extern "C" {
// OpenBLAS thread control (weak: absent if another BLAS provides the symbols).
void openblas_set_num_threads(int) __attribute__((weak));
}

namespace diffcloth {

namespace {
// The factorization runs on the calling thread alone. CHOLMOD's supernodal factorization runs
// some of its loops (copies and scatters, whose results do not depend on the team) in OpenMP
// teams of its compile-time size (CHOLMOD_OMP_NUM_THREADS, 4), whatever the caller asked for;
// factorize runs them on the calling thread (core/cholmod_openmp.h), and the BLAS serial.
// Measured on 2 cores (benchmarks/bench_step.py, the wind scene, forward ms per step, 1 / 2
// torch threads): with the teams and the BLAS on torch's threads 21.1 / 19.4 at 32x32, 87 /
// 103 at 64x64; with the teams off 10.7 / 18.3 and 46 / 80 (the BLAS's second thread costs
// more than it gives); all serial 9.4 / 9.6, 53 / 54 and 336 / 329 at 128x128. A batched
// step's scenes run on the threads themselves.

// A factor that a rollout's backward has used is released when the graph is freed, and the
// next rollout's factorizations need as many of the same pattern. Factoring into a released
// numeric factor (CHOLMOD refactors a numeric L in place, clearing each supernode first; the
// same bits as into a copy of the symbolic one) saves allocating and paging in its memory:
// on the wind scene the forward on the tape took 0.83x (32x32, 2.9 MB a factor) and 0.90x
// (64x64) of the time without it, the medians of benchmarks/bench_builds.py's 5 rounds
// (docs/bench_builds_spares.json). The spares of all solvers hold at most this many bytes; a
// solver's are freed with it.
constexpr int64_t kSpareFactorBytes = int64_t{256} << 20;
std::atomic<int64_t> spare_factor_bytes{0};

int64_t numeric_bytes(const cholmod_factor* L) {
  if (L->is_super) return static_cast<int64_t>(L->xsize) * 8 + static_cast<int64_t>(L->ssize) * 4;
  return static_cast<int64_t>(L->nzmax) * 12 + static_cast<int64_t>(L->n) * 16;
}

cholmod_sparse make_shell(int n, std::vector<int>& col_ptr, std::vector<int>& row_index,
                          std::vector<double>& values, int stype) {
  cholmod_sparse A;
  std::memset(&A, 0, sizeof(A));
  A.nrow = A.ncol = n;
  A.nzmax = row_index.size();
  A.p = col_ptr.data();
  A.i = row_index.data();
  A.x = values.data();
  A.stype = stype;  // symmetric: 1 the upper triangle stored, -1 the lower
  A.itype = CHOLMOD_INT;
  A.xtype = CHOLMOD_REAL;
  A.dtype = CHOLMOD_DOUBLE;
  A.sorted = 1;
  A.packed = 1;
  return A;
}
}  // namespace

CholmodSolver::CholmodSolver(int n, const std::vector<int>& col_ptr,
                             const std::vector<int>& row_index, bool quick)
    : n_(n),
      col_ptr_(col_ptr),
      row_index_(row_index),
      values_(row_index.size(), 0.0),
      symbolic_(common_.own<cholmod_factor>()) {
  // CHOLMOD's choice by the factor's flops per entry: at the 16x16 wind scene (289 vertices)
  // it takes the supernodal factorization, measured there faster than the simplicial
  // (factorization 3.5 against 6.5 ms, best of 15 on a loaded machine; docs/factor_reuse.md).
  common_->supernodal = CHOLMOD_AUTO;
  common_->final_ll = 0;
  // Grids and other meshes order better by nested dissection than by minimum degree: try
  // AMD, METIS and CHOLMOD's nested dissection once, keep the one with the least fill.
  common_->nmethods = quick ? 1 : 3;
  common_->method[0].ordering = CHOLMOD_AMD;
  common_->method[1].ordering = CHOLMOD_METIS;
  common_->method[2].ordering = CHOLMOD_NESDIS;
  // Analysis (fill-reducing ordering, symbolic factor) depends on the pattern only.
  cholmod_sparse A = make_shell(n_, col_ptr_, row_index_, values_, 1);
  symbolic_.reset(cholmod_analyze(&A, common_.get()));
  if (!symbolic_ || common_->status < CHOLMOD_OK)
    throw std::runtime_error("CHOLMOD analysis failed (status " + std::to_string(common_->status) +
                             ")");
  permute_pattern();
}

// cholmod_factorize permutes the matrix (and, for the simplicial factorization of an upper
// triangle, transposes it twice) into new arrays on every call: 4.5% of a 16x16 wind step, 3%
// of the throw's. The permuted pattern is fixed by the analysis, so it is built here once,
// with each entry's place in it, and factorize scatters the values into it and calls the
// numeric factorization that cholmod_factorize would (cholmod_rowfac on triu(P A P'),
// cholmod_super_numeric on tril(P A P')): the same matrix, sorted as CHOLMOD's transposes
// sort it, so the same factor bit for bit.
void CholmodSolver::permute_pattern() {
  const int* perm = static_cast<const int*>(symbolic_->Perm);
  std::vector<int> inverse(n_);
  for (int k = 0; k < n_; ++k) inverse[perm ? perm[k] : k] = k;
  const bool lower = symbolic_->is_super != 0;
  const auto nnz = row_index_.size();
  std::vector<int> column(nnz), row(nnz);
  std::vector<int> count(n_ + 1, 0);
  for (int j = 0; j < n_; ++j)
    for (int p = col_ptr_[j]; p < col_ptr_[j + 1]; ++p) {
      const int a = inverse[row_index_[p]], b = inverse[j];
      row[p] = lower ? std::max(a, b) : std::min(a, b);
      column[p] = lower ? std::min(a, b) : std::max(a, b);
      ++count[column[p] + 1];
    }
  Permuted& out = permuted_;
  out.stype = lower ? -1 : 1;
  out.col_ptr.assign(n_ + 1, 0);
  for (int j = 0; j < n_; ++j) out.col_ptr[j + 1] = out.col_ptr[j] + count[j + 1];
  std::vector<int> order(nnz);  // the entries by column, then row
  for (std::size_t p = 0; p < nnz; ++p) order[p] = static_cast<int>(p);
  std::sort(order.begin(), order.end(), [&](int x, int y) {
    return column[x] != column[y] ? column[x] < column[y] : row[x] < row[y];
  });
  out.row_index.resize(nnz);
  out.position.resize(nnz);
  for (std::size_t q = 0; q < nnz; ++q) {
    out.row_index[q] = row[order[q]];
    out.position[order[q]] = static_cast<int>(q);
  }
}

CholmodSolver::CholmodSolver(ReplicaOf of)
    : n_(of.source->n_),
      col_ptr_(of.source->col_ptr_),
      row_index_(of.source->row_index_),
      values_(of.source->values_.size(), 0.0),
      symbolic_(common_.own<cholmod_factor>()) {
  common_->supernodal = CHOLMOD_AUTO;
  common_->final_ll = 0;
  std::lock_guard<std::mutex> lock(of.source->mutex_);
  permuted_ = of.source->permuted_;
  symbolic_.reset(cholmod_copy_factor(of.source->symbolic_.get(), common_.get()));
  if (!symbolic_ || common_->status < CHOLMOD_OK)
    throw std::runtime_error("CHOLMOD: could not copy the symbolic factor (status " +
                             std::to_string(common_->status) + ")");
}

std::shared_ptr<CholmodSolver> CholmodSolver::replica() {
  return std::shared_ptr<CholmodSolver>(new CholmodSolver(ReplicaOf{this}));
}

CholmodSolver::~CholmodSolver() {
  for (const auto& L : spare_) spare_factor_bytes -= numeric_bytes(L.get());
}

void CholmodSolver::release(cholmod::Ptr<cholmod_factor, cholmod::Index::Int> L) {
  if (!L || L->xtype == CHOLMOD_PATTERN) return;
  const int64_t bytes = numeric_bytes(L.get());
  if (spare_factor_bytes.fetch_add(bytes) + bytes > kSpareFactorBytes) {
    spare_factor_bytes -= bytes;
    return;  // freed here
  }
  spare_.push_back(std::move(L));
}

std::shared_ptr<CholeskyFactor> CholmodSolver::factorize(const double* values) {
  std::lock_guard<std::mutex> lock(mutex_);
  if (openblas_set_num_threads) openblas_set_num_threads(1);
  const cholmod_openmp::SerialRegions serial;
  const int* position = permuted_.position.data();
  for (std::size_t k = 0; k < values_.size(); ++k) values_[position[k]] = values[k];
  cholmod_sparse A =
      make_shell(n_, permuted_.col_ptr, permuted_.row_index, values_, permuted_.stype);
  auto L = common_.own<cholmod_factor>();
  if (!spare_.empty()) {
    L = std::move(spare_.back());
    spare_.pop_back();
    spare_factor_bytes -= numeric_bytes(L.get());
  } else {
    L.reset(cholmod_copy_factor(symbolic_.get(), common_.get()));
    if (!L) throw std::runtime_error("CHOLMOD: out of memory copying the symbolic factor");
  }
  cholmod_common* c = common_.get();
  c->status = CHOLMOD_OK;
  // cholmod_factorize's workspace (its numeric factorizations allocate what else they need)
  cholmod_allocate_work(n_, 2 * static_cast<std::size_t>(n_) + 2 * (L->is_super ? L->nsuper : 0), 0,
                        c);
  double beta[2] = {0.0, 0.0};
  int ok;
  if (L->is_super) {
    ok = cholmod_super_numeric(&A, nullptr, beta, L.get(), c);
  } else {
    // As cholmod_factorize: LDL' (final_ll is 0), and a symbolic factor allocated with the
    // exact space of its columns.
    L->is_ll = 0;
    const std::size_t grow2 = c->grow2;
    if (L->xtype == CHOLMOD_PATTERN && c->final_pack) c->grow2 = 0;
    ok = cholmod_rowfac(&A, nullptr, beta, 0, n_, L.get(), c);
    c->grow2 = grow2;
  }
  if (!ok || common_->status != CHOLMOD_OK || L->minor < static_cast<size_t>(n_)) {
    const bool not_pd = common_->status == CHOLMOD_NOT_POSDEF || L->minor < static_cast<size_t>(n_);
    if (not_pd) {
      int64_t column = -1;
      if (L->minor < static_cast<size_t>(n_))
        column =
            L->Perm ? static_cast<const int*>(L->Perm)[L->minor] : static_cast<int64_t>(L->minor);
      throw NotPositiveDefinite(
          "the step matrix is not positive definite (CHOLMOD stopped at column " +
              std::to_string(column) + ")",
          column);
    }
    throw std::runtime_error("CHOLMOD factorization failed (status " +
                             std::to_string(common_->status) + ")");
  }
  return std::make_shared<CholeskyFactor>(shared_from_this(), L.release());
}

CholeskyFactor::CholeskyFactor(std::shared_ptr<CholmodSolver> solver, cholmod_factor* L)
    : solver_(std::move(solver)), L_(solver_->common_.own(L)) {}

CholeskyFactor::~CholeskyFactor() {
  std::lock_guard<std::mutex> lock(solver_->mutex_);
  solver_->release(std::move(L_));
}

void CholeskyFactor::solve(const double* b, double* x, int nrhs) const {
  std::lock_guard<std::mutex> lock(solver_->mutex_);
  cholmod_common* c = solver_->common_.get();
  cholmod_dense B;
  std::memset(&B, 0, sizeof(B));
  B.nrow = solver_->n_;
  B.ncol = nrhs;
  B.nzmax = B.nrow * B.ncol;
  B.d = B.nrow;
  B.x = const_cast<double*>(b);
  B.xtype = CHOLMOD_REAL;
  B.dtype = CHOLMOD_DOUBLE;
  const auto X = solver_->common_.own(cholmod_solve(CHOLMOD_A, L_.get(), &B, c));
  if (!X)
    throw std::runtime_error("CHOLMOD solve failed (status " + std::to_string(c->status) + ")");
  std::memcpy(x, X->x, sizeof(double) * B.nzmax);
}

int64_t CholeskyFactor::bytes() const { return numeric_bytes(L_.get()); }

bool CholeskyFactor::supernodal() const { return L_->is_super != 0; }

}  // namespace diffcloth
