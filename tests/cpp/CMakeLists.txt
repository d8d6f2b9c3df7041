# GoogleTest suite of the torch-free collision core (csrc/core/collision), the element kernels
# of csrc/core/cloth_model.h (header only), the CHOLMOD solver (csrc/core/cholmod_solver.cpp)
# and its reuse (csrc/core/factor_reuse.cpp). Built by scripts/build_cpp_tests.sh into
# build/cpp_tests/diffcloth_cpp_tests; run by tests/test_cpp_units.py.
cmake_minimum_required(VERSION 3.16)
project(diffcloth_cpp_tests CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

get_filename_component(ROOT "${CMAKE_CURRENT_SOURCE_DIR}/../.." ABSOLUTE)
file(GLOB CORE_SOURCES CONFIGURE_DEPENDS "${ROOT}/csrc/core/collision/*.cpp")
list(APPEND CORE_SOURCES "${ROOT}/csrc/core/cholmod_solver.cpp" "${ROOT}/csrc/core/cholmod_openmp.cpp"
  "${ROOT}/csrc/core/sparse_system.cpp" "${ROOT}/csrc/core/factor_reuse.cpp")
file(GLOB TEST_SOURCES CONFIGURE_DEPENDS "${CMAKE_CURRENT_SOURCE_DIR}/*.cpp")

find_package(GTest REQUIRED)
find_package(Threads REQUIRED)
# OpenMP as the extension is built with it (core/cholmod_openmp.cpp's redirect needs it).
find_package(OpenMP REQUIRED)

add_executable(diffcloth_cpp_tests ${TEST_SOURCES} ${CORE_SOURCES})
target_include_directories(diffcloth_cpp_tests PRIVATE
  "${ROOT}/csrc" "${CMAKE_CURRENT_SOURCE_DIR}" /usr/include/eigen3 /usr/include/suitesparse)
target_compile_options(diffcloth_cpp_tests PRIVATE -DEIGEN_NO_DEBUG -Wall -Wno-unused-parameter)
target_link_libraries(diffcloth_cpp_tests PRIVATE
  GTest::gtest GTest::gtest_main spqr cholmod suitesparseconfig openblas Threads::Threads
  OpenMP::OpenMP_CXX)
