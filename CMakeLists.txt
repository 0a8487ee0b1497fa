cmake_minimum_required(VERSION 3.18)
project(rote LANGUAGES CXX)

# The C++ core (cpp/), the pybind11 module rote._core (bindings/) and the
# GoogleTest unit tests (cpp/tests/). Sources are globbed so that a new
# component is one new file in each folder.
option(ROTE_BUILD_PYTHON "Build the pybind11 module rote._core" ON)
option(ROTE_BUILD_TESTS "Build the C++ unit tests (GoogleTest)" OFF)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "Build type" FORCE)
endif()

find_package(OpenMP REQUIRED COMPONENTS CXX)

file(GLOB ROTE_CORE_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/cpp/src/*.cpp)
# The AVX2 build of the radius-count loop (cpp/include/rote/band_count.hpp):
# x86-64 only, chosen at run time by the CPU's features.
set(ROTE_AVX2_SOURCE ${CMAKE_CURRENT_SOURCE_DIR}/cpp/src/band_count_avx2.cpp)
list(REMOVE_ITEM ROTE_CORE_SOURCES ${ROTE_AVX2_SOURCE})
include(CheckCXXCompilerFlag)
check_cxx_compiler_flag("-mavx2 -mfma" ROTE_COMPILER_HAS_AVX2)
if(ROTE_COMPILER_HAS_AVX2 AND CMAKE_SYSTEM_PROCESSOR MATCHES "^(x86_64|AMD64|amd64)$")
  list(APPEND ROTE_CORE_SOURCES ${ROTE_AVX2_SOURCE})
  set_source_files_properties(${ROTE_AVX2_SOURCE} PROPERTIES COMPILE_OPTIONS "-mavx2;-mfma")
  set(ROTE_AVX2_KERNEL ON)
endif()
add_library(rote_core STATIC ${ROTE_CORE_SOURCES})
target_include_directories(rote_core PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/cpp/include)
target_link_libraries(rote_core PUBLIC OpenMP::OpenMP_CXX)
if(ROTE_AVX2_KERNEL)
  target_compile_definitions(rote_core PUBLIC ROTE_AVX2_KERNEL)
endif()
set_target_properties(rote_core PROPERTIES POSITION_INDEPENDENT_CODE ON)
# No fused multiply-add contraction: distance tests must round exactly like
# the brute-force references they are tested against (ties at the radius).
target_compile_options(rote_core PRIVATE -Wall -Wextra -ffp-contract=off)

if(ROTE_BUILD_PYTHON)
  find_package(Python COMPONENTS Interpreter Development.Module REQUIRED)
  find_package(pybind11 CONFIG REQUIRED)
  file(GLOB ROTE_BINDING_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/bindings/*.cpp)
  pybind11_add_module(_core ${ROTE_BINDING_SOURCES})
  target_link_libraries(_core PRIVATE rote_core)
  install(TARGETS _core DESTINATION rote)
endif()

if(ROTE_BUILD_TESTS)
  enable_testing()
  find_package(GTest REQUIRED)
  file(GLOB ROTE_TEST_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/cpp/tests/*.cpp)
  add_executable(rote_cpp_tests ${ROTE_TEST_SOURCES})
  target_link_libraries(rote_cpp_tests PRIVATE rote_core GTest::gtest_main)
  include(GoogleTest)
  gtest_discover_tests(rote_cpp_tests DISCOVERY_TIMEOUT 60)
endif()
