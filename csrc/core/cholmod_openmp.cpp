#include "core/cholmod_openmp.h"

#include <cholmod.h>

#include <atomic>
#include <cstdint>
#include <cstring>

#ifdef _OPENMP
#include <omp.h>
#endif

#if defined(__linux__) && defined(__x86_64__) && defined(_OPENMP)
#define DIFFCLOTH_REDIRECT_REGIONS 1
#include <dlfcn.h>
#include <elf.h>
#include <link.h>
#include <sys/mman.h>
#include <unistd.h>
#endif

namespace diffcloth {
namespace cholmod_openmp {

namespace {

thread_local bool serial_here = false;  // an inline SerialRegions is alive on this thread
std::atomic<bool> inline_on{false};     // new SerialRegions make plain calls

#ifdef DIFFCLOTH_REDIRECT_REGIONS
using ParallelFn = void (*)(void (*)(void*), void*, unsigned, unsigned);
ParallelFn libgomp_parallel = nullptr;  // what libcholmod's import pointed at

// libcholmod's GOMP_parallel: the region's body called here when a SerialRegions is alive on
// this thread and no region encloses the call (inside one, omp_get_num_threads would report
// the enclosing team and the body would take only its share); else libgomp's.
void parallel(void (*fn)(void*), void* data, unsigned num_threads, unsigned flags) {
  if (serial_here && omp_get_level() == 0) {
    fn(data);
    return;
  }
  libgomp_parallel(fn, data, num_threads, flags);
}

// Whether the object's segment `ph`, as loaded, holds address `a`.
bool in_segment(const dl_phdr_info& info, const ElfW(Phdr) & ph, uintptr_t a) {
  const uintptr_t start = info.dlpi_addr + ph.p_vaddr;
  return a >= start && a < start + ph.p_memsz;
}

// Whether one of the object's loaded segments holds `address`.
bool holds(const dl_phdr_info& info, const void* address) {
  for (int k = 0; k < info.dlpi_phnum; ++k)
    if (info.dlpi_phdr[k].p_type == PT_LOAD &&
        in_segment(info, info.dlpi_phdr[k], reinterpret_cast<uintptr_t>(address)))
      return true;
  return false;
}

// The loaded object that holds `address` (found: info is set).
struct Object {
  const void* address;
  bool found = false;
  dl_phdr_info info;
};

int find_object(dl_phdr_info* info, size_t, void* data) {
  auto* object = static_cast<Object*>(data);
  if (!holds(*info, object->address)) return 0;
  object->info = *info;
  object->found = true;
  return 1;
}

// The address of the slot through which the object calls `name`, or nullptr.
void** import_slot(const dl_phdr_info& info, const char* name, bool* in_relro) {
  const ElfW(Dyn)* dynamic = nullptr;
  const ElfW(Phdr)* relro = nullptr;
  for (int k = 0; k < info.dlpi_phnum; ++k) {
    if (info.dlpi_phdr[k].p_type == PT_DYNAMIC)
      dynamic = reinterpret_cast<const ElfW(Dyn)*>(info.dlpi_addr + info.dlpi_phdr[k].p_vaddr);
    if (info.dlpi_phdr[k].p_type == PT_GNU_RELRO) relro = &info.dlpi_phdr[k];
  }
  if (!dynamic) return nullptr;
  // glibc relocates these entries to addresses when it loads the object; others leave them
  // offsets from the load address.
  const auto absolute = [&](ElfW(Addr) a) { return a < info.dlpi_addr ? a + info.dlpi_addr : a; };
  const ElfW(Sym)* symbols = nullptr;
  const char* strings = nullptr;
  const ElfW(Rela) * tables[2] = {nullptr, nullptr};
  size_t sizes[2] = {0, 0};
  bool rela_plt = true;
  for (const ElfW(Dyn)* d = dynamic; d->d_tag != DT_NULL; ++d) {
    switch (d->d_tag) {
      case DT_SYMTAB:
        symbols = reinterpret_cast<const ElfW(Sym)*>(absolute(d->d_un.d_ptr));
        break;
      case DT_STRTAB:
        strings = reinterpret_cast<const char*>(absolute(d->d_un.d_ptr));
        break;
      case DT_JMPREL:
        tables[0] = reinterpret_cast<const ElfW(Rela)*>(absolute(d->d_un.d_ptr));
        break;
      case DT_PLTRELSZ:
        sizes[0] = d->d_un.d_val;
        break;
      case DT_PLTREL:
        rela_plt = d->d_un.d_val == DT_RELA;
        break;
      case DT_RELA:
        tables[1] = reinterpret_cast<const ElfW(Rela)*>(absolute(d->d_un.d_ptr));
        break;
      case DT_RELASZ:
        sizes[1] = d->d_un.d_val;
        break;
      default:
        break;
    }
  }
  if (!symbols || !strings || !rela_plt) return nullptr;
  for (int t = 0; t < 2; ++t) {
    if (!tables[t]) continue;
    for (size_t r = 0; r < sizes[t] / sizeof(ElfW(Rela)); ++r) {
      const ElfW(Rela)& rel = tables[t][r];
      const auto type = ELF64_R_TYPE(rel.r_info);
      if (type != R_X86_64_JUMP_SLOT && type != R_X86_64_GLOB_DAT) continue;
      if (std::strcmp(strings + symbols[ELF64_R_SYM(rel.r_info)].st_name, name) != 0) continue;
      const uintptr_t slot = info.dlpi_addr + rel.r_offset;
      *in_relro = relro && in_segment(info, *relro, slot);
      return reinterpret_cast<void**>(slot);
    }
  }
  return nullptr;
}

// Point libcholmod's GOMP_parallel at parallel(); false where that cannot be done.
bool redirect() {
  Object cholmod{reinterpret_cast<const void*>(&cholmod_super_numeric)};
  dl_iterate_phdr(find_object, &cholmod);
  if (!cholmod.found) return false;
  bool in_relro = false;
  void** slot = import_slot(cholmod.info, "GOMP_parallel", &in_relro);
  if (!slot) return false;
  // The slot holds libgomp's function once bound; bound lazily, it still points into
  // libcholmod's own procedure linkage table, and the function is looked up instead.
  void* target = __atomic_load_n(slot, __ATOMIC_ACQUIRE);
  if (!target || holds(cholmod.info, target)) target = dlsym(RTLD_DEFAULT, "GOMP_parallel");
  if (!target) return false;
  libgomp_parallel = reinterpret_cast<ParallelFn>(target);
  const long page = sysconf(_SC_PAGESIZE);
  if (page <= 0) return false;
  void* start = reinterpret_cast<void*>(reinterpret_cast<uintptr_t>(slot) & ~uintptr_t(page - 1));
  if (mprotect(start, page, PROT_READ | PROT_WRITE) != 0) return false;
  __atomic_store_n(slot, reinterpret_cast<void*>(&parallel), __ATOMIC_RELEASE);
  if (in_relro) mprotect(start, page, PROT_READ);
  return true;
}
#endif

bool available() {
#ifdef DIFFCLOTH_REDIRECT_REGIONS
  static const bool done = [] {
    const bool ok = redirect();
    inline_on = ok;
    return ok;
  }();
  return done;
#else
  return false;
#endif
}

}  // namespace

SerialRegions::SerialRegions() : previous_(serial_here) {
#ifdef _OPENMP
  // Inside an enclosing region (a caller's OpenMP team), libgomp decides, with the levels off.
  if (available() && inline_on.load(std::memory_order_relaxed) && omp_get_level() == 0) {
    serial_here = true;
    return;
  }
  saved_levels_ = omp_get_max_active_levels();
  omp_set_max_active_levels(0);
#endif
}

SerialRegions::~SerialRegions() {
  serial_here = previous_;
#ifdef _OPENMP
  if (saved_levels_ >= 0) omp_set_max_active_levels(saved_levels_);
#endif
}

std::string regions() { return available() && inline_on ? "inline" : "inactive"; }

bool set_inline(bool on) {
  if (on && !available()) return false;
  inline_on = on;
  return on;
}

}  // namespace cholmod_openmp
}  // namespace diffcloth
