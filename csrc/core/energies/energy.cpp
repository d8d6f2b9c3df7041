// The list of the step's energies and a helper they share.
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

void add_block(const SystemPattern& sp, double* blocks, int64_t i, int64_t j, const double M[9],
               double s) {
  const int64_t b = sp.pattern->block(i, j);
  if (b < 0) throw std::logic_error("proximity pair missing from the system pattern");
  double* dst = blocks + 9 * b;
  for (int k = 0; k < 9; ++k) dst[k] += s * M[k];
}

}  // namespace diffcloth
