// One CHOLMOD workspace (long-index interface) per thread for the small SPQR factorizations
// of the collision code, started once (start/finish cost more than a small QR). Errors are
// reported through the return values, never printed.
#pragma once

#include "core/cholmod_handles.h"

namespace diffcloth::collision {

inline cholmod::LongCommon& cholmod_workspace() {
  thread_local cholmod::LongCommon ws;
  return ws;
}

}  // namespace diffcloth::collision
