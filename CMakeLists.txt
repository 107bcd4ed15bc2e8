# The native part of fusionkit: the C99 estimator core (core/) as a plain shared library that the
# Python fast path loads with ctypes (no CPython ABI, hence the py3-none-<platform> wheel tag, see
# pyproject.toml), plus the C sources export-fmu compiles FMUs from (core/ and fmu/), installed as
# package data; and, a room of its own, the stage log's chunk filler (native/log/) as a second library
# that fusionkit/log/_native.py loads. Driven by scikit-build-core; `cmake -S . -B build && cmake --build build` works too.
cmake_minimum_required(VERSION 3.21)
# LANGUAGES C: without a C compiler, configuring stops here with CMake's own error, so no wheel is
# ever built without its library.
project(fusionkit_native LANGUAGES C)

option(FUSIONKIT_NATIVE "-O3 -march=native: a local-only build, not for copying to another machine" OFF)

# The library records a hash of the core's files (the sha256 of their sha256 hex digests, sorted by file
# name, as fusionkit/native/__init__.py's source_hash computes it), and the binding refuses a library
# built from other sources (an editable checkout whose C files changed since `pip install -e .`).
function(fk_source_hash out root)
  file(GLOB sources CONFIGURE_DEPENDS "${root}/src/*.c")
  file(GLOB headers CONFIGURE_DEPENDS "${root}/include/*.h")
  set(hashed ${headers} ${sources})
  list(SORT hashed COMPARE FILE_BASENAME)
  set(concat "")
  foreach(f IN LISTS hashed)
    file(SHA256 "${f}" file_hash)
    string(APPEND concat "${file_hash}")
  endforeach()
  string(SHA256 digest "${concat}")
  string(SUBSTRING "${digest}" 0 16 digest)
  set(${out} "${digest}" PARENT_SCOPE)
endfunction()

file(GLOB FK_CORE_SOURCES CONFIGURE_DEPENDS "${CMAKE_CURRENT_SOURCE_DIR}/core/src/*.c")
fk_source_hash(FK_SOURCE_HASH "${CMAKE_CURRENT_SOURCE_DIR}/core")

add_library(fusionkit_core SHARED ${FK_CORE_SOURCES})
target_include_directories(fusionkit_core PRIVATE core/include)
target_compile_definitions(fusionkit_core PRIVATE FK_SOURCE_HASH="${FK_SOURCE_HASH}")
# strict C99, no GNU extensions: the same dialect the FMUs are compiled in (fusionkit/fmu/export.py)
set_target_properties(fusionkit_core PROPERTIES C_STANDARD 99 C_STANDARD_REQUIRED ON C_EXTENSIONS OFF)
if(CMAKE_C_COMPILER_ID MATCHES "GNU|Clang")
  # the FMUs' flags (fusionkit/fmu/export.py: CFLAGS), portable: the wheel may be copied to any machine of
  # its platform, so -march=native only on request. None changes a result: -fno-math-errno lets sqrt be
  # the instruction (no errno to set for a negative argument, which the core never takes);
  # -ffp-contract=off keeps a * b + c two roundings where the target has FMA (clang contracts by default),
  # as numpy computes it, for the parity tests
  set(CMAKE_C_FLAGS_RELEASE "-O3")
  target_compile_options(fusionkit_core PRIVATE -fno-math-errno -ffp-contract=off)
  # the quaternion observer gain's block solve in an AVX2 and a baseline clone, chosen at load time by the
  # CPU (an ifunc: GNU/Linux on x86-64 only); the same bits either way (core/src/quaternion.c: FKQ_GAIN_CLONES)
  if(CMAKE_SYSTEM_NAME STREQUAL "Linux" AND CMAKE_SYSTEM_PROCESSOR MATCHES "^(x86_64|AMD64|amd64)$")
    target_compile_definitions(fusionkit_core PRIVATE FKQ_DISPATCH_AVX2=1)
  endif()
  if(FUSIONKIT_NATIVE)
    target_compile_options(fusionkit_core PRIVATE -O3 -march=native)
  endif()
  find_library(FK_LIBM m)
  if(FK_LIBM)
    target_link_libraries(fusionkit_core PRIVATE ${FK_LIBM})
  endif()
endif()

# the stage log's chunk filler: no estimator code, and the estimator core none of its code; the same
# hash check as the core's (fusionkit/log/_native.py: source_hash)
file(GLOB FK_LOG_SOURCES CONFIGURE_DEPENDS "${CMAKE_CURRENT_SOURCE_DIR}/native/log/src/*.c")
fk_source_hash(FK_LOG_SOURCE_HASH "${CMAKE_CURRENT_SOURCE_DIR}/native/log")
add_library(fusionkit_log SHARED ${FK_LOG_SOURCES})
target_include_directories(fusionkit_log PRIVATE native/log/include)
target_compile_definitions(fusionkit_log PRIVATE FK_LOG_SOURCE_HASH="${FK_LOG_SOURCE_HASH}")
set_target_properties(fusionkit_log PROPERTIES C_STANDARD 99 C_STANDARD_REQUIRED ON C_EXTENSIONS OFF)
if(CMAKE_C_COMPILER_ID MATCHES "GNU|Clang")
  if(FUSIONKIT_NATIVE)
    target_compile_options(fusionkit_log PRIVATE -O3 -march=native)
  endif()
  if(FK_LIBM)
    target_link_libraries(fusionkit_log PRIVATE ${FK_LIBM})
  endif()
endif()

set(FK_PKG fusionkit/native)
install(TARGETS fusionkit_core LIBRARY DESTINATION ${FK_PKG} RUNTIME DESTINATION ${FK_PKG})
install(TARGETS fusionkit_log LIBRARY DESTINATION fusionkit/log RUNTIME DESTINATION fusionkit/log)
# the sources export-fmu compiles and zips into each FMU; an editable install reads them from the
# checkout instead (fusionkit/native/__init__.py: c_sources)
install(DIRECTORY core/ DESTINATION ${FK_PKG}/csrc/core FILES_MATCHING PATTERN "*.c" PATTERN "*.h")
install(DIRECTORY fmu/ DESTINATION ${FK_PKG}/csrc/fmu FILES_MATCHING PATTERN "*.c" PATTERN "*.h" PATTERN "*.txt")

# Editable install (`pip install -e .`): scikit-build-core's default "redirect" mode imports the Python
# modules from the checkout and puts CMake's install tree into site-packages. From scikit-build-core 1.x
# on, importlib.resources.files("fusionkit.native") spans both, so the binding finds the installed
# library; older versions see the checkout's folder only. So an editable build also copies the library
# next to the checkout's fusionkit/native/__init__.py (git-ignored), which every version finds. (The
# "inplace" mode would do that too, but runs CMake in the source root and leaves its cache files there.)
if(SKBUILD_STATE STREQUAL "editable")
  add_custom_command(TARGET fusionkit_core POST_BUILD
    COMMAND ${CMAKE_COMMAND} -E copy "$<TARGET_FILE:fusionkit_core>" "${CMAKE_CURRENT_SOURCE_DIR}/${FK_PKG}/"
    VERBATIM)
  add_custom_command(TARGET fusionkit_log POST_BUILD
    COMMAND ${CMAKE_COMMAND} -E copy "$<TARGET_FILE:fusionkit_log>" "${CMAKE_CURRENT_SOURCE_DIR}/fusionkit/log/"
    VERBATIM)
endif()
