// The list of the step's energies and the scatter helpers they share.
#include "core/energies/energy.h"

#include <stdexcept>

namespace diffcloth {

const Energy* const* step_energies(int* count) {
#define DC_ENERGY_ENTRY(name) &name##_energy,
  static const Energy* const list[] = {DC_STEP_ENERGIES(DC_ENERGY_ENTRY)};
#undef DC_ENERGY_ENTRY
  *count = static_cast<int>(sizeof(list) / sizeof(list[0]));
  return list;
}

void scatter_elements(int nv, int64_t count, const int64_t* verts, const int64_t* blk,
                      const double* K, const double* r, double* blocks, double* rhs) {
  const int nd = 3 * nv;
  for (int64_t e = 0; e < count; ++e) {
    const int64_t* vi = verts + nv * e;
    const int64_t* be = blk + nv * nv * e;
    const double* Ke = K + nd * nd * e;
    const double* re = r + nd * e;
    for (int a = 0; a < nv; ++a) {
      for (int q = 0; q < 3; ++q) rhs[3 * vi[a] + q] += re[3 * a + q];
      for (int c = 0; c < nv; ++c) {
        const int64_t bi = be[a * nv + c];
        if (bi < 0) continue;
        double* dst = blocks + 9 * bi;
        for (int rr = 0; rr < 3; ++rr)
          for (int q = 0; q < 3; ++q) dst[3 * rr + q] += Ke[(3 * a + rr) * nd + 3 * c + q];
      }
    }
  }
}

void add_block(const SystemPattern& sp, double* blocks, int64_t i, int64_t j, const double M[9],
               double s) {
  const int64_t b = sp.pattern->block(i, j);
  if (b < 0) throw std::logic_error("proximity pair missing from the system pattern");
  double* dst = blocks + 9 * b;
  for (int k = 0; k < 9; ++k) dst[k] += s * M[k];
}

}  // namespace diffcloth
