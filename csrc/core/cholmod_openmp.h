// CHOLMOD's OpenMP regions on the calling thread alone, without libgomp's cost per region.
//
// CHOLMOD's supernodal factorization opens an OpenMP parallel region per supernode and per
// update from a descendant (596 regions in one factorization of the 16x16 wind scene's
// matrix). The factorization runs on one thread (cholmod_solver.cpp says why), so each region
// has a team of one; libgomp still builds the team and ends it with a barrier whose last
// arrival makes a futex system call. That was a quarter of a 16x16 or 32x32 step
// (docs/factor_reuse.md, "CHOLMOD's OpenMP regions").
//
// SerialRegions, while alive on a thread, runs the regions that CHOLMOD opens from that thread
// as a plain call of the region's body. It does so by pointing libcholmod's imported
// GOMP_parallel (its one OpenMP entry besides omp_get_num_threads and omp_get_thread_num) at a
// function of this file, which forwards every other call to libgomp: other threads, nested
// regions, other users of the same libcholmod. A region's body run by a plain call sees one
// thread, number 0, as in a team of one, so it takes every iteration of its loop in order and
// computes the same bits. Where the import cannot be redirected (not Linux x86-64, a static
// libcholmod, an unreadable dynamic section), the regions are made inactive instead (OpenMP's
// max-active-levels 0 for the call), and regions() says so.
#pragma once

#include <string>

namespace diffcloth {
namespace cholmod_openmp {

class SerialRegions {
 public:
  SerialRegions();
  ~SerialRegions();
  SerialRegions(const SerialRegions&) = delete;
  SerialRegions& operator=(const SerialRegions&) = delete;

 private:
  bool previous_ = false;
  int saved_levels_ = -1;
};

// "inline": the regions of a SerialRegions scope are plain calls; "inactive": they go through
// libgomp with max-active-levels 0 (the redirect is unavailable or switched off).
std::string regions();
// Switch the plain calls on or off (off: libgomp for every region, as where the redirect is
// unavailable). Returns whether they are on; on is refused (false) where unavailable.
bool set_inline(bool on);

}  // namespace cholmod_openmp
}  // namespace diffcloth
