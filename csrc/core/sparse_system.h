// The step's linear system A = M - dt^2 J_ext - dt (dt + d) J_int: symmetric, 3x3-blocked, with
// a pattern fixed by the mesh. `BlockPattern` maps vertex pairs to 3x3 blocks (upper triangle,
// i <= j) and blocks to the compressed-column arrays that CHOLMOD reads.
#pragma once

#include <cstdint>
#include <vector>

namespace diffcloth {

class BlockPattern {
 public:
  // `pairs` lists vertex pairs that interact (any order, duplicates allowed); the diagonal
  // blocks are always present.
  BlockPattern(int64_t num_vertices, const std::vector<std::pair<int64_t, int64_t>>& pairs);

  int64_t num_vertices() const { return n_; }
  int64_t num_blocks() const { return static_cast<int64_t>(block_row_.size()); }
  // Block index of the pair (i, j), either order; -1 if absent.
  int64_t block(int64_t i, int64_t j) const;
  int64_t block_row(int64_t b) const { return block_row_[b]; }
  int64_t block_col(int64_t b) const { return block_col_[b]; }

  // Upper-triangular compressed-column structure of the 3n x 3n scalar matrix.
  const std::vector<int>& col_ptr() const { return col_ptr_; }
  const std::vector<int>& row_index() const { return row_index_; }
  // For each stored scalar entry, its position in the dense block storage (9 per block,
  // row-major within a block).
  const std::vector<int64_t>& entry_source() const { return entry_source_; }

  // Gather block storage (num_blocks * 9 doubles) into the compressed-column values.
  void to_csc(const double* blocks, double* values) const;
  // y = A x with A given by its (upper) block storage.
  void multiply(const double* blocks, const double* x, double* y) const;

 private:
  int64_t n_;
  std::vector<int64_t> block_row_, block_col_;
  std::vector<int64_t> col_start_;  // per block column j: first block index, blocks sorted by i
  std::vector<int> col_ptr_, row_index_;
  std::vector<int64_t> entry_source_;
};

}  // namespace diffcloth
