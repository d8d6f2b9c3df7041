"""Build of the diffcloth._C extension (C++17, Eigen, CHOLMOD, SPQR)."""

import glob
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
extra_compile_args = ["-O3", "-fno-wrapv", "-std=c++17", "-DEIGEN_NO_DEBUG",
                      "-Wno-unused-parameter"]
if os.environ.get("DIFFCLOTH_NATIVE", "1") == "1":
    extra_compile_args.append("-march=native")

setup(
    ext_modules=[
        CppExtension(
            "diffcloth._C",
            sources,
            include_dirs=include_dirs,
            libraries=["cholmod", "spqr", "suitesparseconfig", "openblas"],
            extra_compile_args=extra_compile_args,
        )
    ],
    cmdclass={"build_ext": BuildExtension.with_options(use_ninja=True)},
)
