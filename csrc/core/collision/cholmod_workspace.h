// One CHOLMOD workspace per thread for the small SPQR factorizations of the collision code,
// started once (start/finish cost more than a small QR). Errors are reported through the
// return values, never printed.
#pragma once

#include <cholmod.h>

namespace diffcloth::collision {

struct CholmodWorkspace {
  cholmod_common cc;
  CholmodWorkspace() {
    cholmod_l_start(&cc);
    cc.print = 0;
    cc.error_handler = nullptr;
  }
  ~CholmodWorkspace() { cholmod_l_finish(&cc); }
  CholmodWorkspace(const CholmodWorkspace&) = delete;
  CholmodWorkspace& operator=(const CholmodWorkspace&) = delete;
};

inline cholmod_common* cholmod_workspace() {
  thread_local CholmodWorkspace ws;
  return &ws.cc;
}

}  // namespace diffcloth::collision
