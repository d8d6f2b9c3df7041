#include "core/sparse_system.h"

#include <algorithm>
#include <stdexcept>

namespace diffcloth {

BlockPattern::BlockPattern(int64_t num_vertices,
                           const std::vector<std::pair<int64_t, int64_t>>& pairs)
    : n_(num_vertices) {
  std::vector<std::pair<int64_t, int64_t>> p;  // (col j, row i) with i <= j
  p.reserve(pairs.size() + n_);
  for (auto [a, b] : pairs) {
    if (a < 0 || b < 0 || a >= n_ || b >= n_) throw std::out_of_range("vertex index out of range");
    p.emplace_back(std::max(a, b), std::min(a, b));
  }
  for (int64_t i = 0; i < n_; ++i) p.emplace_back(i, i);
  std::sort(p.begin(), p.end());
  p.erase(std::unique(p.begin(), p.end()), p.end());

  col_start_.assign(n_ + 1, 0);
  block_row_.resize(p.size());
  block_col_.resize(p.size());
  for (size_t b = 0; b < p.size(); ++b) {
    block_col_[b] = p[b].first;
    block_row_[b] = p[b].second;
    col_start_[p[b].first + 1]++;
  }
  for (int64_t j = 0; j < n_; ++j) col_start_[j + 1] += col_start_[j];

  // Scalar columns 3j + c hold, for each block (i, j) in order of i, rows 3i..3i+2 (only rows
  // up to 3j + c in the diagonal block).
  col_ptr_.assign(3 * n_ + 1, 0);
  row_index_.clear();
  entry_source_.clear();
  for (int64_t j = 0; j < n_; ++j) {
    for (int c = 0; c < 3; ++c) {
      for (int64_t b = col_start_[j]; b < col_start_[j + 1]; ++b) {
        const int64_t i = block_row_[b];
        const int rmax = (i == j) ? c : 2;
        for (int r = 0; r <= rmax; ++r) {
          row_index_.push_back(static_cast<int>(3 * i + r));
          entry_source_.push_back(9 * b + 3 * r + c);
        }
      }
      col_ptr_[3 * j + c + 1] = static_cast<int>(row_index_.size());
    }
  }
}

int64_t BlockPattern::block(int64_t i, int64_t j) const {
  if (i > j) std::swap(i, j);
  auto first = block_row_.begin() + col_start_[j];
  auto last = block_row_.begin() + col_start_[j + 1];
  auto it = std::lower_bound(first, last, i);
  if (it == last || *it != i) return -1;
  return static_cast<int64_t>(it - block_row_.begin());
}

void BlockPattern::to_csc(const double* blocks, double* values) const {
  const size_t nnz = entry_source_.size();
  for (size_t k = 0; k < nnz; ++k) values[k] = blocks[entry_source_[k]];
}

void BlockPattern::multiply(const double* blocks, const double* x, double* y) const {
  std::fill(y, y + 3 * n_, 0.0);
  for (int64_t b = 0; b < num_blocks(); ++b) {
    const int64_t i = block_row_[b], j = block_col_[b];
    const double* B = blocks + 9 * b;
    for (int r = 0; r < 3; ++r)
      for (int c = 0; c < 3; ++c) {
        y[3 * i + r] += B[3 * r + c] * x[3 * j + c];
        if (i != j) y[3 * j + c] += B[3 * r + c] * x[3 * i + r];
      }
  }
}

}  // namespace diffcloth
