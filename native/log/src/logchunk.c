/* fusionkit stage log: MCAP Message records and Message Index entries in bulk (see logchunk.h). */
#include "logchunk.h"

#include <math.h>
#include <string.h>

static void put_u32(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
    p[2] = (uint8_t)(v >> 16);
    p[3] = (uint8_t)(v >> 24);
}

static void put_u64(uint8_t *p, uint64_t v)
{
    put_u32(p, (uint32_t)v);
    put_u32(p + 4, (uint32_t)(v >> 32));
}

static void put_f64(uint8_t *p, double v)
{
    uint64_t bits;
    memcpy(&bits, &v, 8); /* the bits as they are: NaN payloads, -0.0, subnormals */
    put_u64(p, bits);
}

static int little_endian(void)
{
    const uint16_t one = 1;
    uint8_t first;
    memcpy(&first, &one, 1);
    return first == 1;
}

int fk_fill_blocks(const fk_log_block *blocks, int32_t nblocks)
{
    const int le = little_endian();
    int32_t b;
    for (b = 0; b < nblocks; ++b) {
        const fk_log_block *k = &blocks[b];
        int64_t i;
        if (k->raw == 1) {
            memcpy(k->out, k->tmpl, (size_t)k->itemsize);
            continue;
        }
        if (k->raw == 2) { /* values only, into records an earlier block wrote */
            if (k->values_at < 35 || k->values_at + 8 * (int64_t)k->ncols > k->itemsize)
                return 1;
            int32_t vrun = le && k->ncols > 0;
            for (i = 1; vrun && i < k->ncols; ++i)
                vrun = k->cols[i] == k->cols[0] + i;
            for (i = 0; i < k->n; ++i) {
                uint8_t *at = k->out + i * k->itemsize + k->values_at;
                const double *v = k->vals + (k->rows ? k->rows[i] : i) * k->vals_stride;
                int32_t j;
                if (vrun)
                    memcpy(at, v + k->cols[0], 8 * (size_t)k->ncols);
                else
                    for (j = 0; j < k->ncols; ++j)
                        put_f64(at + 8 * j, v[k->cols[j]]);
            }
            continue;
        }
        if (k->raw)
            return 1;
        /* past the record head (31 bytes) and the CDR encapsulation (4) */
        if (k->values_at < 35 || k->values_at + 8 * (int64_t)k->ncols > k->itemsize)
            return 1;
        if (k->stamp_at && (k->stamp_at < 35 || k->stamp_at + 8 > k->itemsize))
            return 1;
        if (k->t_at && (!k->t || k->t_at < 35 || k->t_at + 8 > k->itemsize))
            return 1;
        if (k->make_stamps) {
            if (k->rows)
                return 1;
            for (i = 0; i < k->n; ++i) {
                double t = k->t ? k->t[i] : k->vals[i * k->vals_stride];
                int64_t ns;
                if (!k->split) {
                    ns = (int64_t)nearbyint(t * 1e9);
                } else {
                    double whole = floor(t);
                    ns = (int64_t)whole * 1000000000 + (int64_t)nearbyint((t - whole) * 1e9);
                }
                k->stamps[i] = ns + k->origin_ns;
            }
        }
        /* on a little-endian host, values of consecutive columns are the record's bytes as they are: one
         * memcpy a record (the stage writer's record blocks: every column, in order, no rows) */
        int32_t run = le && k->ncols > 0 && !k->rows;
        for (i = 1; run && i < k->ncols; ++i)
            run = k->cols[i] == k->cols[0] + i;
        /* the template's bytes past the record head and the CDR encapsulation (35) are copied only where the
         * fields do not cover them all (a record block's t and values do; a Foxglove transform's frames not) */
        int64_t first = k->t_at ? k->t_at : k->values_at;
        int64_t covered = k->rest_filled ||
                          ((k->t_at ? k->t_at + 8 == k->values_at : 1) && first == 35 &&
                           k->values_at + 8 * (int64_t)k->ncols == k->itemsize);
        for (i = 0; i < k->n; ++i) {
            uint8_t *rec = k->out + i * k->itemsize;
            int64_t r = k->rows ? k->rows[i] : i;
            uint64_t ns = (uint64_t)k->stamps[r];
            const double *v = k->vals + r * k->vals_stride;
            int32_t j;
            memcpy(rec, k->tmpl, 35);
            if (!covered)
                memcpy(rec + 35, k->tmpl + 35, (size_t)(k->itemsize - 35));
            put_u32(rec + 11, (uint32_t)((uint64_t)(k->seq0 + i) & 0xFFFFFFFFu));
            put_u64(rec + 15, ns);
            put_u64(rec + 23, ns);
            if (k->stamp_at) {
                put_u32(rec + k->stamp_at, (uint32_t)(ns / 1000000000u));
                put_u32(rec + k->stamp_at + 4, (uint32_t)(ns % 1000000000u));
            }
            if (k->t_at)
                put_f64(rec + k->t_at, k->t[r]);
            if (run)
                memcpy(rec + k->values_at, v + k->cols[0], 8 * (size_t)k->ncols);
            else
                for (j = 0; j < k->ncols; ++j)
                    put_f64(rec + k->values_at + 8 * j, v[k->cols[j]]);
            if (k->index_out) {
                put_u64(k->index_out + 16 * i, ns);
                put_u64(k->index_out + 16 * i + 8, (uint64_t)(k->chunk_offset + i * k->itemsize));
            }
        }
    }
    return 0;
}

int fk_fill_chunk(const fk_log_block *blocks, int32_t nblocks, const uint8_t *data, int64_t size, uint32_t *crc)
{
    int status = fk_fill_blocks(blocks, nblocks);
    if (status == 0 && crc)
        *crc = fk_log_crc32(0, data, size);
    return status;
}

#ifndef FK_LOG_SOURCE_HASH
#define FK_LOG_SOURCE_HASH ""
#endif
const char *fk_log_source_hash(void) { return FK_LOG_SOURCE_HASH; }
