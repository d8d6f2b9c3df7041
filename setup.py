"""Build of the diffcloth._C extension (C++17, Eigen, CHOLMOD, SPQR).

DIFFCLOTH_NATIVE=1 compiles for this machine's processor (-march=native); by default the
build targets the generic x86-64 of the compiler, so a wheel runs on any machine.
"""

import glob
import json
import os

from setuptools import setup
from torch.utils.cpp_extension import BuildExtension, CppExtension

here = os.path.dirname(os.path.abspath(__file__))
sources = sorted(
    glob.glob(os.path.join("csrc", "core", "**", "*.cpp"), recursive=True)
    + glob.glob(os.path.join("csrc", "ops", "**", "*.cpp"), recursive=True)
)
include_dirs = [
    os.path.join(here, "csrc"),
    "/usr/include/eigen3",
    "/usr/include/suitesparse",
]
# -fno-wrapv undoes the -fwrapv of Python's own build flags, which the extension does not need
# (it has no signed overflow) and which blocks loop optimizations: 1.6x on the QR backward's
# envelope Cholesky.
# -g0 undoes Python's -g (debug information would make the module 90 MB); torch's headers use
# a C++20 extension that g++ warns about under C++17.
# -fopenmp: at::parallel_for (the batched continuous-collision ops, csrc/ops/collision_ops_ccd.cpp)
# runs on torch's OpenMP threads only when the extension is compiled with OpenMP; it then links
# the libgomp that torch has loaded (same soname), so torch.set_num_threads applies. The core's
# own loops run on torch's inter-op pool instead (csrc/ops/torch_parallel.h).
# EIGEN_DONT_PARALLELIZE: Eigen's own OpenMP products would compete with those loops' threads.
extra_compile_args = ["-O3", "-fno-wrapv", "-g0", "-std=c++17", "-DEIGEN_NO_DEBUG",
                      "-DEIGEN_DONT_PARALLELIZE", "-Wno-unused-parameter",
                      "-Wno-c++20-extensions", "-fopenmp"]
native = os.environ.get("DIFFCLOTH_NATIVE", "0") == "1"
if native:
    extra_compile_args.append("-march=native")

extension = CppExtension(
    "diffcloth._C",
    sources,
    include_dirs=include_dirs,
    libraries=["cholmod", "spqr", "suitesparseconfig", "openblas"],
    extra_compile_args=extra_compile_args,
    extra_link_args=["-fopenmp"],
)
# DIFFCLOTH_SKIP_EXT=1: the package without compiling, for an editable install over an
# extension built in place (`python setup.py build_ext --inplace`, as scripts/setup.sh does).
skip = os.environ.get("DIFFCLOTH_SKIP_EXT", "0") == "1"


class BuildWithInfo(BuildExtension.with_options(use_ninja=True)):
    """The build, and beside the extension ``_build_info.json`` with its compiler flags
    (read by ``diffcloth info``)."""

    def run(self):
        super().run()
        if not self.extensions:
            return
        path = os.path.join(os.path.dirname(self.get_ext_fullpath(extension.name)),
                            "_build_info.json")
        with open(path, "w", encoding="utf-8") as f:
            json.dump({"native": native, "extra_compile_args": extra_compile_args}, f, indent=2)


setup(
    ext_modules=[] if skip else [extension],
    cmdclass={"build_ext": BuildWithInfo},
)
