/*
 * fusionkit stage log (C99): the bytes of an MCAP chunk's Message records and Message Index entries,
 * filled for many records of fixed layout in one call. The numpy reference is fk_fill_blocks's twin in
 * fusionkit/log/chunk.py (fill_numpy); tests/core/test_log_chunk.py ties them byte for byte.
 *
 * Its own library (libfusionkit_log, CMake target fusionkit_log), not part of the estimator core: the
 * stage writer's worker thread calls it through ctypes (fusionkit/log/_native.py), which releases the
 * GIL for the whole call, so a chunk is built beside the nodes' thread.
 */
#ifndef FUSIONKIT_LOGCHUNK_H
#define FUSIONKIT_LOGCHUNK_H

#include <stdint.h>

/* One block: n records of one channel, back to back from `out`.
 * Each record is `tmpl` (itemsize bytes: opcode, length, channel id, CDR header and any constant
 * payload already in place), then: sequence (uint32 at byte 11) seq0 + i (mod 2^32), log time and
 * publish time (uint64 at 15 and 23) stamps[r], when stamp_at != 0 a builtin_interfaces/Time of
 * stamps[r] (uint32 sec at stamp_at, uint32 nanosec at stamp_at + 4), and ncols float64 from byte
 * values_at: vals[r * vals_stride + cols[j]], where r = rows ? rows[i] : i. index_out gets n Message
 * Index entries (uint64 log time, uint64 offset of the record in the chunk: chunk_offset + i * itemsize),
 * 16 bytes each; NULL for none.
 * make_stamps != 0 (a block without rows): first stamps[i] = origin_ns + the ns of t = t[i] (when `t` is
 * not NULL: the times staged apart from the values), else vals[i * vals_stride] (column 0), rounded half to even as numpy's round: (int64) nearbyint(t * 1e9) when
 * split == 0 (|t| < 4e6 s: the product is exact to the ns), else floor(t) whole seconds and
 * nearbyint((t - floor(t)) * 1e9) ns apart; later blocks (its Foxglove transform) read them.
 * t_at != 0 (with t): the float64 t[r] at byte t_at too (a fusionkit message's first field, its t).
 * raw == 1: copy tmpl (itemsize bytes) once and nothing else (the chunk's schema and channel records).
 * raw == 2 ("values only"): into the n records of itemsize bytes from `out` that an earlier block of the call
 * wrote, only the ncols float64 from byte values_at (vals as above); no template, time, sequence or index
 * (a further port's fields in a stage log 4 node message, after the block of its first port).
 * rest_filled != 0 (a record block): the template's bytes past its fields are not copied, because the
 * values-only blocks that follow fill them (a node message's further ports).
 * Every multi-byte field little endian, unaligned. */
typedef struct fk_log_block {
    uint8_t *out;
    uint8_t *index_out;
    const uint8_t *tmpl;
    const double *vals;
    int64_t *stamps;
    const int64_t *rows;
    const int32_t *cols;
    int64_t n;
    int64_t itemsize;
    int64_t seq0;
    int64_t chunk_offset;
    int64_t vals_stride;
    int64_t values_at;
    int64_t stamp_at;
    int64_t origin_ns;
    int32_t ncols;
    int32_t raw;
    int32_t make_stamps;
    int32_t split;
    const double *t;
    int64_t t_at;
    int64_t rest_filled;
} fk_log_block;

/* Fill every block; 0, or 1 for a block whose fields do not fit its record (nothing checked further). */
int fk_fill_blocks(const fk_log_block *blocks, int32_t nblocks);

/* fk_fill_blocks, then (crc != NULL) *crc = fk_log_crc32(0, data, size): a chunk's records and their
 * checksum in one call, so the caller's thread hands the GIL over once for both. */
int fk_fill_chunk(const fk_log_block *blocks, int32_t nblocks, const uint8_t *data, int64_t size, uint32_t *crc);

/* CRC-32 as zlib's crc32(data, crc) computes it (MCAP's chunk checksum); carry-less multiplication where the
 * CPU has it (fk_log_crc32_accelerated() != 0), else a byte-wise table (slower than zlib: use zlib then). */
uint32_t fk_log_crc32(uint32_t crc, const uint8_t *data, int64_t size);
int fk_log_crc32_accelerated(void);

/* The hash of the sources this library was built from (CMakeLists.txt: FK_LOG_SOURCE_HASH). */
const char *fk_log_source_hash(void);

#endif
