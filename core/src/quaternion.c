/*
 * fusionkit quaternion core (C99). See quaternion.h for the interface and the conventions; every
 * function names the numpy reference it mirrors.
 */
#include "quaternion.h"

#include <math.h>
#include <stdio.h>
#include <string.h>

#define FKQ_PI 3.14159265358979323846
#define FKQ_DEG (FKQ_PI / 180.0)

#if defined(__GNUC__)
#define FKQ_INLINE static inline __attribute__((always_inline))
#else
#define FKQ_INLINE static inline
#endif
/* the small fixed-size loops of the hot path fully unrolled (a hint; the portable -O2 build does not unroll
 * them by itself): about a third fewer instructions per sample */
#if defined(__GNUC__) && !defined(__clang__)
#define FKQ_UNROLL _Pragma("GCC unroll 12")
#elif defined(__clang__)
#define FKQ_UNROLL _Pragma("clang loop unroll(full)")
#else
#define FKQ_UNROLL
#endif

/* The observer gain's block solve (value_matrix_structured and the functions it calls, lu_solve and block_columns_*)
 * compiled twice where the package build asks for it (CMakeLists.txt defines FKQ_DISPATCH_AVX2 for GCC and Clang on
 * x86-64 Linux): an AVX2 clone and the baseline one, chosen once at load time by the CPU (an ifunc), so the library
 * stays portable. Without FMA contraction (-ffp-contract=off) and with the same operations in the same order, the
 * two clones give the same bits (the AVX2 clone does two or four lanes per instruction where the baseline does
 * one or two; tests/estimators/test_quaternion_dispatch.py compares the two builds on a BROAD trial); with the gain
 * refreshed every sample on BROAD 02 the solve takes 3,207 instead of 5,549 instructions per refresh
 * (benchmarks/callgrind_quaternion.py, with and without --no-dispatch: lu_solve 1,910 / 3,578,
 * value_matrix_structured 947 / 1,228, block_columns_scalar_bias 350 / 743; 3,756 and 5,807 before session 7's
 * block_columns_scalar_bias and pairs in pade2_closed_form, 4,081 and 6,315 before pade2_closed_form). */
#if defined(FKQ_DISPATCH_AVX2) && defined(__GNUC__) && defined(__x86_64__)
#define FKQ_GAIN_CLONES __attribute__((target_clones("avx2", "default")))
#else
#define FKQ_GAIN_CLONES
#endif
/* fkq_drive compiled the same way: its loop with the gyro, accelerometer and magnetometer handlers inlined
 * (their own calls, mekf_correct and the rest, stay calls of the baseline code; flattening all of them into
 * the driver made mekf 8.7 % slower), the same bits. On BROAD 02 (benchmarks/callgrind_quaternion.py) mekf
 * takes 3,450 instead of 3,604 instructions per sample, bplpo quaternion (default refresh) 3,489 instead of
 * 3,590 (before session 7's changes to the gain solve; 3,421 after them). */
#define FKQ_DRIVE_CLONES FKQ_GAIN_CLONES

/* Pairs of doubles for the covariance's rows (6 = 3 pairs): GCC's and Clang's vector extension, which each
 * target compiles to its 2-lane instructions (SSE2 on x86-64, NEON on aarch64); plain C elsewhere (or with
 * -DFKQ_SCALAR). Each lane is the same IEEE operation as the scalar code (no contraction,
 * -ffp-contract=off), so both give the same bits (tests/estimators/test_quaternion_c.py builds the core with
 * FKQ_SCALAR and compares). The portable flags know only the baseline instructions: without these the
 * compiler leaves the small matrix products scalar. */
#if (defined(__GNUC__) || defined(__clang__)) && !defined(FKQ_SCALAR)
typedef double fkv2 __attribute__((vector_size(16)));
FKQ_INLINE fkv2 v2_ld(const double *p) { fkv2 v; memcpy(&v, p, sizeof v); return v; }
FKQ_INLINE void v2_st(double *p, fkv2 v) { memcpy(p, &v, sizeof v); }
FKQ_INLINE fkv2 v2_1(double a) { const fkv2 v = {a, a}; return v; }
FKQ_INLINE fkv2 v2_add(fkv2 a, fkv2 b) { return a + b; }
FKQ_INLINE fkv2 v2_sub(fkv2 a, fkv2 b) { return a - b; }
FKQ_INLINE fkv2 v2_mul(fkv2 a, fkv2 b) { return a * b; }
FKQ_INLINE fkv2 v2_neg(fkv2 a) { return -a; }
FKQ_INLINE double v2_lo(fkv2 v) { return v[0]; }
FKQ_INLINE double v2_hi(fkv2 v) { return v[1]; }
FKQ_INLINE fkv2 v2_make(double lo, double hi) { const fkv2 v = {lo, hi}; return v; }
#else
typedef struct fkv2 { double lo, hi; } fkv2;
FKQ_INLINE fkv2 v2_ld(const double *p) { fkv2 v; v.lo = p[0]; v.hi = p[1]; return v; }
FKQ_INLINE void v2_st(double *p, fkv2 v) { p[0] = v.lo; p[1] = v.hi; }
FKQ_INLINE fkv2 v2_1(double a) { fkv2 v; v.lo = v.hi = a; return v; }
FKQ_INLINE fkv2 v2_add(fkv2 a, fkv2 b) { a.lo = a.lo + b.lo; a.hi = a.hi + b.hi; return a; }
FKQ_INLINE fkv2 v2_sub(fkv2 a, fkv2 b) { a.lo = a.lo - b.lo; a.hi = a.hi - b.hi; return a; }
FKQ_INLINE fkv2 v2_mul(fkv2 a, fkv2 b) { a.lo = a.lo * b.lo; a.hi = a.hi * b.hi; return a; }
FKQ_INLINE fkv2 v2_neg(fkv2 a) { a.lo = -a.lo; a.hi = -a.hi; return a; }
FKQ_INLINE double v2_lo(fkv2 v) { return v.lo; }
FKQ_INLINE double v2_hi(fkv2 v) { return v.hi; }
FKQ_INLINE fkv2 v2_make(double lo, double hi) { fkv2 v; v.lo = lo; v.hi = hi; return v; }
#endif
FKQ_INLINE double v2_lane(fkv2 v, const int l) { return l ? v2_hi(v) : v2_lo(v); }

/* fmin and fmax that the compiler inlines (at -O2 the libm ones are calls, each costing as much as the
 * comparison around it): the same value for every pair of arguments, NaN taken as libm does (the other
 * argument wins) */
FKQ_INLINE double fk_fmin(double a, double b) { return a < b || b != b ? a : b; }
FKQ_INLINE double fk_fmax(double a, double b) { return a > b || b != b ? a : b; }

/* Inline replacements of the libm functions of the per-sample path (dip and heading of the field, the
 * output row's Euler angles, the innovation angle, the cosine of the dip): a libm atan2 is a call of about
 * 140 instructions, and these calls were 17% of the instructions per sample (callgrind, mekf on BROAD 02).
 * Each agrees with the true value to 2.5 units in the last place at most (tests/estimators/
 * test_quaternion_libm.py holds them to it), far inside the parity tolerances. Only finite arguments take
 * the fast path; the rest goes to libm. */

/* atan(u) = u + u^3 P(u^2) on |u| <= tan(pi/8): P fitted at the Chebyshev nodes for the relative error
 * of atan, computed with mpmath at 50 digits; the fit's error is 1.4e-18 relative, below an ulp */
FKQ_INLINE double atan_core(double u)
{
    const double s = u * u;
    /* P by Estrin's scheme (pairs, then powers s^2, s^4, s^8): a chain of 6 operations instead of Horner's 22,
     * on the path from one sample to the next; u s P is below 0.08 u, so P's rounding, like Horner's, stays
     * below a tenth of an ulp of the result */
    const double s2 = s * s, s4 = s2 * s2, s8 = s4 * s4;
    const double q0 = -3.33333333333331899248e-1 + 1.99999999999518141405e-1 * s;
    const double q1 = -1.42857142800440266609e-1 + 1.11111107767594476053e-1 * s;
    const double q2 = -9.09089758541469540179e-2 + 7.69205743998845676677e-2 * s;
    const double q3 = -6.66307522958664922485e-2 + 5.84769632316560699509e-2 * s;
    const double q4 = -5.03849989453699450307e-2 + 3.80455489285658373572e-2 * s;
    const double q5 = -1.78877799256644657637e-2;
    const double p = (q0 + q1 * s2) + (q2 + q3 * s2) * s4 + (q4 + q5 * s2) * s8;
    return u + u * s * p;
}

/* atan2(y, x) */
FKQ_INLINE double fk_atan2(double y, double x)
{
    const double ax = fabs(x), ay = fabs(y);
    const int swap = ay > ax;
    const double num = swap ? ax : ay, den = swap ? ay : ax;
    if (!(den > 0.0 && den <= 1.7976931348623157e308)) return atan2(y, x);   /* zeros, infinities, NaN */
    double r;
    if (num > 0.41421356237309503 * den) {
        /* atan(z) = pi/4 + atan((z - 1) / (z + 1)), z = num / den in (tan(pi/8), 1] */
        r = FKQ_PI / 4 + (atan_core((num - den) / (num + den)) + 3.061616997868383e-17);   /* pi/4's rounding */
    } else {
        r = atan_core(num / den);
    }
    /* pi/2 and pi as their double plus the rest (6.1e-17, 1.2e-16): a rounding less on small results */
    if (swap) r = FKQ_PI / 2 - (r - 6.123233995736766e-17);
    if (x < 0.0) r = FKQ_PI - (r - 1.2246467991473532e-16);
    return signbit(y) ? -r : r;
}

/* asin(x) and acos(x) on [-1, 1] through atan2: 1 - |x| is exact near |x| = 1, where they are steep */
FKQ_INLINE double fk_asin(double x) { return fk_atan2(x, sqrt((1.0 - x) * (1.0 + x))); }
FKQ_INLINE double fk_acos(double x) { return fk_atan2(sqrt((1.0 - x) * (1.0 + x)), x); }

/* cos(x) for |x| <= pi/2 (a dip angle) by its Taylor series to x^22 (the rest is below 1e-19), libm beyond */
FKQ_INLINE double fk_cos_dip(double x)
{
    if (!(fabs(x) <= FKQ_PI / 2)) return cos(x);
    const double s = x * x;
    /* the series in s = x^2 by Estrin's scheme below its two leading terms (as atan_core): the terms from
     * s^2 on are below 0.26 at |x| <= pi/2, their rounding below 0.07 ulp of the result... */
    const double s2 = s * s, s4 = s2 * s2, s8 = s4 * s4;
    const double q0 = 4.16666666666666666667e-2 - 1.38888888888888888889e-3 * s;
    const double q1 = 2.48015873015873015873e-5 - 2.75573192239858906526e-7 * s;
    const double q2 = 2.08767569878680989792e-9 - 1.14707455977297247139e-11 * s;
    const double q3 = 4.77947733238738529744e-14 - 1.56192069685862264622e-16 * s;
    const double q4 = 4.11031762331216485848e-19 - 8.89679139245057328675e-22 * s;
    const double c = (q0 + q1 * s2) + (q2 + q3 * s2) * s4 + q4 * s8;
    return (c * s2 - 0.5 * s) + 1.0;
}

/* sin and cos of a half step angle, |h| <= 0.05 rad (|omega| dt <= 0.1 rad, 29 rad/s at 286 Hz), by their
 * Taylor series (what is left out is below 3e-21 relative): libm's sincos costs as much as the rest of
 * the rotation step */
#define FKQ_SINCOS_SMALL 0.05
FKQ_INLINE void sincos_small(double h, double *sh, double *ch)
{
    const double h2 = h * h;
    *sh = h + h * h2 * (-1.0 / 6 + h2 * (1.0 / 120 + h2 * (-1.0 / 5040 + h2 * (1.0 / 362880))));
    *ch = 1.0 + h2 * (-0.5 + h2 * (1.0 / 24 + h2 * (-1.0 / 720 + h2 * (1.0 / 40320 - h2 * (1.0 / 3628800)))));
}

/* remainder(a, 2 pi), bit for bit: for |a| < 2 pi the quotient is -1, 0 or 1 and a -+ 2 pi is exact
 * (Sterbenz) and not zero (remainder's zero would have a's sign), the tie |a| = pi to the even quotient 0,
 * as remainder rounds */
FKQ_INLINE double fk_remainder_2pi(double a)
{
    const double two_pi = 2.0 * FKQ_PI;
    if (!(fabs(a) < two_pi)) return remainder(a, two_pi);
    if (a > FKQ_PI) return a - two_pi;
    if (a < -FKQ_PI) return a + two_pi;
    return a;
}

/* ------------------------------------------------------------------------------------------ */
/* fusionkit/models/quaternion.py                                                              */
/* ------------------------------------------------------------------------------------------ */

/* _exp_floats */
FKQ_INLINE void quat_exp(double x, double y, double z, double e[4])
{
    const double a2 = x * x + y * y + z * z;
    if (a2 < 1e-8) {
        /* the corrections are this small (a < 1e-4): cos(h) by its series, exact to below a rounding error
         * (h^6/720 < 3e-29), where a libm call would cost as much as the rest of the update; from a^2, no
         * square root */
        const double h2 = 0.25 * a2;
        const double k = 0.5 - a2 * (1.0 / 48.0);
        e[0] = 1.0 - h2 * (0.5 - h2 * (1.0 / 24.0));
        e[1] = k * x;
        e[2] = k * y;
        e[3] = k * z;
        return;
    }
    const double a = sqrt(a2);
    const double h = 0.5 * a;
    const double k = sin(h) / a;
    e[0] = cos(h);
    e[1] = k * x;
    e[2] = k * y;
    e[3] = k * z;
}

/* _mul_floats */
FKQ_INLINE void quat_mul(const double p[4], const double q[4], double out[4])
{
    const double pw = p[0], px = p[1], py = p[2], pz = p[3];
    const double qw = q[0], qx = q[1], qy = q[2], qz = q[3];
    out[0] = pw * qw - px * qx - py * qy - pz * qz;
    out[1] = pw * qx + px * qw + py * qz - pz * qy;
    out[2] = pw * qy - px * qz + py * qw + pz * qx;
    out[3] = pw * qz + px * qy - py * qx + pz * qw;
}

/* _unit, in place (one division: four cost more than the rest of the function) */
/* 1 / sqrt(n) for the squared norm n of a quaternion: near 1 (every product of unit quaternions, the
 * normalisations of the per-sample path) by 1 - e/2 + 3 e^2/8, e = n - 1 exact, whose error 5 |e|^3 / 16 is
 * below 3.2e-19 for |e| < 1e-6: a square root and a division less on the path from one sample to the next */
FKQ_INLINE double inv_norm(double n)
{
    const double e = n - 1.0;
    if (fabs(e) < 1e-6) return 1.0 - e * (0.5 - 0.375 * e);
    return 1.0 / sqrt(n);
}

FKQ_INLINE void quat_unit(double q[4])
{
    const double k = inv_norm(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
    q[0] *= k;
    q[1] *= k;
    q[2] *= k;
    q[3] *= k;
}

/* quat_matrix: R(q), body -> NED */
FKQ_INLINE void quat_matrix(const double q[4], double R[9])
{
    const double w = q[0], x = q[1], y = q[2], z = q[3];
    R[0] = 1 - 2 * (y * y + z * z);
    R[1] = 2 * (x * y - w * z);
    R[2] = 2 * (x * z + w * y);
    R[3] = 2 * (x * y + w * z);
    R[4] = 1 - 2 * (x * x + z * z);
    R[5] = 2 * (y * z - w * x);
    R[6] = 2 * (x * z - w * y);
    R[7] = 2 * (y * z + w * x);
    R[8] = 1 - 2 * (x * x + y * y);
}

/* NED down in body axes, R^T e_3: the attitude part of mag_heading_jacobian */
FKQ_INLINE void down_in_body(const double q[4], double d[3])
{
    const double w = q[0], x = q[1], y = q[2], z = q[3];
    d[0] = 2 * (x * z - w * y);
    d[1] = 2 * (y * z + w * x);
    d[2] = 1 - 2 * (x * x + y * y);
}

/* The rotation of one gyro step, r = omega_hat dt, with what propagate, transition and
 * rotate_into_new_body take from it: the quaternion exp(r) and the coefficients of the Rodrigues series
 * of exp(-[r x]) and of its integral, from one sine and cosine of the half angle per step (three pairs
 * before, one per function). */
typedef struct rot_step {
    double r[3];      /* omega_hat dt, rad */
    double e[4];      /* exp(r) as a quaternion (quat_exp) */
    double s1, c1, c2;   /* sin(a)/a, (1 - cos a)/a^2, (a - sin a)/a^3, a = |r| */
} rot_step;

static void rot_step_init(const double w[3], double dt, rot_step *st)
{
    const double x = w[0] * dt, y = w[1] * dt, z = w[2] * dt;
    const double a2 = x * x + y * y + z * z;
    const double a = sqrt(a2);
    const double h = 0.5 * a;
    double k;
    st->r[0] = x;
    st->r[1] = y;
    st->r[2] = z;
    if (a < 1e-4) {
        /* series, exact to below a rounding error at this size (the next terms are < 1e-27) */
        const double h2 = h * h;
        k = 0.5 - a2 * (1.0 / 48.0);
        st->e[0] = 1.0 - h2 * (0.5 - h2 * (1.0 / 24.0));
        st->s1 = 1.0 - a2 * (1.0 / 6.0 - a2 * (1.0 / 120.0));
        st->c1 = 0.5 - a2 * (1.0 / 24.0 - a2 * (1.0 / 720.0));
        st->c2 = 1.0 / 6.0 - a2 * (1.0 / 120.0 - a2 * (1.0 / 5040.0));
    } else {
        double sh, ch;
        if (h <= FKQ_SINCOS_SMALL) {
            sincos_small(h, &sh, &ch);
        } else {
            sh = sin(h);
            ch = cos(h);
        }
        const double sa = 2.0 * sh * ch;          /* sin a */
        const double ia = 1.0 / a, ia2 = ia * ia; /* one division for the four */
        k = sh * ia;
        st->e[0] = ch;
        st->s1 = sa * ia;
        st->c1 = 2.0 * sh * sh * ia2;             /* 1 - cos a = 2 sin^2 h, without the cancellation */
        st->c2 = (a - sa) * (ia2 * ia);
    }
    st->e[1] = k * x;
    st->e[2] = k * y;
    st->e[3] = k * z;
}

/* propagate: q * exp(omega_hat dt), normalised */
static void propagate(double q[4], const rot_step *st)
{
    double out[4];
    quat_mul(q, st->e, out);
    quat_unit(out);
    memcpy(q, out, sizeof out);
}

/* transition: the blocks Phi_tt (3x3) and Phi_tb (3x3) of Phi = expm(F dt) = [[Phi_tt, Phi_tb], [0, I]] */
FKQ_INLINE void transition(const rot_step *st, double dt, double Ptt[9], double Ptb[9])
{
    const double x = st->r[0], y = st->r[1], z = st->r[2];
    const double a2 = x * x + y * y + z * z;
    const double s1 = st->s1, c1 = st->c1, c2 = st->c2;
    /* I - s1 K + c1 K^2 and -dt (I - c1 K + c2 K^2) with K = [r x], K^2 = r r^T - a^2 I, entry by entry: the
     * same sums as the matrix expressions without their products with K's zeros (which the compiler must
     * keep: 0 * s1 is -0 for a negative s1) */
    const double xx = x * x - a2, yy = y * y - a2, zz = z * z - a2, xy = x * y, xz = x * z, yz = y * z;
    Ptt[0] = 1.0 + c1 * xx;
    Ptt[1] = s1 * z + c1 * xy;
    Ptt[2] = c1 * xz - s1 * y;
    Ptt[3] = c1 * xy - s1 * z;
    Ptt[4] = 1.0 + c1 * yy;
    Ptt[5] = s1 * x + c1 * yz;
    Ptt[6] = s1 * y + c1 * xz;
    Ptt[7] = c1 * yz - s1 * x;
    Ptt[8] = 1.0 + c1 * zz;
    Ptb[0] = -dt * (1.0 + c2 * xx);
    Ptb[1] = -dt * (c1 * z + c2 * xy);
    Ptb[2] = -dt * (c2 * xz - c1 * y);
    Ptb[3] = -dt * (c2 * xy - c1 * z);
    Ptb[4] = -dt * (1.0 + c2 * yy);
    Ptb[5] = -dt * (c1 * x + c2 * yz);
    Ptb[6] = -dt * (c1 * y + c2 * xz);
    Ptb[7] = -dt * (c2 * yz - c1 * x);
    Ptb[8] = -dt * (1.0 + c2 * zz);
}

/* rotate_into_new_body: exp(-[omega x] dt) v = v - s1 (r x v) + c1 r x (r x v), in place */
static void rotate_into_new_body(double v[3], const rot_step *st)
{
    const double x = st->r[0], y = st->r[1], z = st->r[2];
    const double vx = v[0], vy = v[1], vz = v[2];
    const double s1 = st->s1, c1 = st->c1;
    const double cx = y * vz - z * vy, cy = z * vx - x * vz, cz = x * vy - y * vx;
    const double dx = y * cz - z * cy, dy = z * cx - x * cz, dz = x * cy - y * cx;
    v[0] = vx - s1 * cx + c1 * dx;
    v[1] = vy - s1 * cy + c1 * dy;
    v[2] = vz - s1 * cz + c1 * dz;
}

/* accel_prediction: -R^T e_3 */
FKQ_INLINE void accel_prediction(const double q[4], double h[3])
{
    const double w = q[0], x = q[1], y = q[2], z = q[3];
    h[0] = -2 * (x * z - w * y);
    h[1] = -2 * (y * z + w * x);
    h[2] = 2 * (x * x + y * y) - 1;
}

/* the attitude block [h x] of accel_jacobian (the bias block is zero) */
FKQ_INLINE void accel_jacobian(const double q[4], double H[9])
{
    double h[3];
    accel_prediction(q, h);
    H[0] = 0.0;   H[1] = -h[2]; H[2] = h[1];
    H[3] = h[2];  H[4] = 0.0;   H[5] = -h[0];
    H[6] = -h[1]; H[7] = h[0];  H[8] = 0.0;
}

/* tilt_from_accel */
static void tilt_from_accel(const double f[3], double q[4])
{
    const double roll = atan2(-f[1], -f[2]);
    const double pitch = atan2(f[0], hypot(f[1], f[2]));
    const double cr = cos(roll / 2), sr = sin(roll / 2), cp = cos(pitch / 2), sp = sin(pitch / 2);
    q[0] = cr * cp;
    q[1] = sr * cp;
    q[2] = cr * sp;
    q[3] = -sr * sp;
}

/* rotate_about_down: exp(angle e_3) * q */
static void rotate_about_down(double q[4], double angle)
{
    const double h = 0.5 * angle;
    const double r[4] = {cos(h), 0.0, 0.0, sin(h)};
    double out[4];
    quat_mul(r, q, out);
    quat_unit(out);
    memcpy(q, out, sizeof out);
}

/* apply_correction: q * exp(dtheta), b + db */
static void apply_correction(fkq_state *s, const double dx[6])
{
    double e[4], out[4];
    quat_exp(dx[0], dx[1], dx[2], e);
    quat_mul(s->q, e, out);
    quat_unit(out);
    memcpy(s->q, out, sizeof out);
    for (int i = 0; i < 3; i++) s->b[i] = s->b[i] + dx[3 + i];
}

/* ------------------------------------------------------------------------------------------ */
/* _quaternion_common.py: small pure functions                                                 */
/* ------------------------------------------------------------------------------------------ */

/* accel_noise_density */
FKQ_INLINE double accel_noise_density(double f_norm, const fkq_params *p)
{
    const double e = (f_norm - p->gravity) / p->gravity;
    const double a = p->accel_noise / p->gravity;
    return a * a + e * e * p->accel_dynamic_time;
}

/* accel_noise_density with the workspace's 1 / gravity and (accel_noise / gravity)^2 */
FKQ_INLINE double accel_noise_density_w(double f_norm, const fkq_params *p, const fkq_workspace *w)
{
    const double e = (f_norm - p->gravity) * w->inv_gravity;
    return w->accel_a2 + e * e * p->accel_dynamic_time;
}

enum { KEEP_NONE = 0, KEEP_DOWN = 1, KEEP_TILT = 2 };

/* project_correction on the attitude rows (3, k) of a row-major (., k) matrix, in place, with d = NED down
 * in body axes (down_in_body) */
FKQ_INLINE void project_along(double *rows, const int k, const double d[3], const int keep)
{
    FKQ_UNROLL
    for (int j = 0; j < k; j++) {
        const double c = d[0] * rows[j] + d[1] * rows[k + j] + d[2] * rows[2 * k + j];
        FKQ_UNROLL
        for (int i = 0; i < 3; i++) {
            const double along = d[i] * c;
            rows[i * k + j] = keep == KEEP_DOWN ? along : rows[i * k + j] - along;
        }
    }
}

/* project_correction */
static void project_correction(double *rows, int k, const double q[4], int keep)
{
    double d[3];
    down_in_body(q, d);
    project_along(rows, k, d, keep);
}

/* heading_sigma's variance, clamped at 0 (NaN too): sqrt of it is heading_sigma */
FKQ_INLINE double heading_variance(const double P[36], const double q[4])
{
    double d[3];
    down_in_body(q, d);
    /* d^T P d over the upper triangle of the symmetric attitude block */
    const double v = d[0] * d[0] * P[0] + d[1] * d[1] * P[7] + d[2] * d[2] * P[14]
                     + 2.0 * (d[0] * d[1] * P[1] + d[0] * d[2] * P[2] + d[1] * d[2] * P[8]);
    return v > 0.0 ? v : 0.0;
}

/* heading_sigma */
static double heading_sigma(const double P[36], const double q[4]) { return sqrt(heading_variance(P, q)); }

/* P = T P T^T + diag(add, 0) with T = diag(A, I): the attitude block's projections (reset_down_variance,
 * reset_tilt_variance) */
static void reproject_attitude(double P[36], const double A[9], const double add[9])
{
    double T[36], TP[36];
    for (int i = 0; i < 36; i++) T[i] = 0.0;
    for (int i = 3; i < 6; i++) T[7 * i] = 1.0;
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) T[6 * i + j] = A[3 * i + j];
    for (int i = 0; i < 6; i++)
        for (int j = 0; j < 6; j++) {
            double c = 0.0;
            for (int k = 0; k < 6; k++) c += T[6 * i + k] * P[6 * k + j];
            TP[6 * i + j] = c;
        }
    for (int i = 0; i < 6; i++)
        for (int j = 0; j < 6; j++) {
            double c = 0.0;
            for (int k = 0; k < 6; k++) c += TP[6 * i + k] * T[6 * j + k];
            P[6 * i + j] = c;
        }
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) P[6 * i + j] += add[3 * i + j];
    /* T P T^T is symmetric up to round-off; made exactly so here (the mean the reference's next correction
     * takes), so that the corrections may read one triangle of P (mekf_correct_m) */
    for (int i = 0; i < 6; i++)
        for (int j = i + 1; j < 6; j++) P[6 * i + j] = P[6 * j + i] = 0.5 * (P[6 * i + j] + P[6 * j + i]);
}

/* reset_down_variance: P with the variance about NED down set to var and its correlations removed
 * (A = I - d d^T, plus var d d^T) */
static void reset_down_variance(double P[36], const double q[4], double var)
{
    double d[3], A[9], add[9];
    down_in_body(q, d);
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) {
            A[3 * i + j] = (i == j ? 1.0 : 0.0) - d[i] * d[j];
            add[3 * i + j] = var * (d[i] * d[j]);
        }
    reproject_attitude(P, A, add);
}

/* ------------------------------------------------------------------------------------------ */
/* RestDetector, MagFieldReference                                                             */
/* ------------------------------------------------------------------------------------------ */

/* RestDetector._step: low-pass step in place; |x - lp|^2 after the step */
FKQ_INLINE double rest_lp_step(double lp[3], const double x[3], double a)
{
    double d2 = 0.0;
    FKQ_UNROLL
    for (int i = 0; i < 3; i++) {
        lp[i] += a * (x[i] - lp[i]);
        const double d = x[i] - lp[i];
        d2 += d * d;
    }
    return d2;
}

/* RestDetector.update_gyro: b the bias estimate, limit = rest_max_rate + 3 sigma of the bias (rest_rate_limit) */
static void rest_update_gyro(fkq_rest *r, double t, const double w[3], double dt, const fkq_params *p,
                             const fkq_workspace *ws, const double b[3], double limit)
{
    if (!r->have_gyro_lp) {
        memcpy(r->gyro_lp, w, sizeof r->gyro_lp);
        r->have_gyro_lp = 1;
        r->last_gyro_violation = t;
        return;
    }
    const double a = fk_fmin(dt * ws->inv_rest_filter_time, 1.0);
    const double d2 = rest_lp_step(r->gyro_lp, w, a);
    const double *lp = r->gyro_lp;
    const double e0 = lp[0] - b[0], e1 = lp[1] - b[1], e2 = lp[2] - b[2];
    if (d2 > p->rest_gyro_threshold * p->rest_gyro_threshold || e0 * e0 + e1 * e1 + e2 * e2 > limit * limit)
        r->last_gyro_violation = t;
}

/* rest_rate_limit: rest_max_rate plus 3 sigma of the least known bias axis */
static double rest_rate_limit(const fkq_params *p, const double P[36])
{
    const double v = fk_fmax(fk_fmax(P[21], P[28]), P[35]);
    return p->rest_max_rate + 3.0 * sqrt(fk_fmax(v, 0.0));
}

static void rest_update_accel(fkq_rest *r, double t, const double f[3], double dt, const fkq_params *p,
                              const fkq_workspace *w)
{
    if (!r->have_accel_lp) {
        memcpy(r->accel_lp, f, sizeof r->accel_lp);
        r->have_accel_lp = 1;
        r->last_accel_violation = t;
        return;
    }
    if (rest_lp_step(r->accel_lp, f, fk_fmin(dt * w->inv_rest_filter_time, 1.0))
        > p->rest_accel_threshold * p->rest_accel_threshold)
        r->last_accel_violation = t;
}

static int rest_at_rest(const fkq_rest *r, double t, const fkq_params *p)
{
    if (!r->have_gyro_lp || !r->have_accel_lp) return 0;
    return t - fk_fmax(r->last_gyro_violation, r->last_accel_violation) >= p->rest_min_time;
}

/* MagFieldReference.update: the heading noise density (rad^2 s) of this sample. The reference's
 * mag_mismatch2 ((norm - ref) / (mag_norm_threshold ref))^2 + ((dip - ref_dip) / mag_dip_threshold)^2 and
 * mag_heading_noise_density mag_noise^2 + ((norm - ref) / ref)^2 + (dip - ref_dip)^2) / max(cos^2 ref_dip, 1e-2)
 * mag_disturbance_time written out: the parameters' reciprocals from the workspace, one reciprocal of each
 * reference's norm, the recent field's differences to the two references computed once for both measures,
 * and the smaller of the two noise densities chosen before its one division (min(X1 / D1, X2 / D2) by
 * X1 D2 <= X2 D1, D > 0): six divisions instead of seventeen, the same values to rounding */
static double mag_update(fkq_mag_reference *m, double norm, double dip, double dt, double rate, const fkq_params *p,
                         const fkq_workspace *w)
{
    const double r0 = w->r_mag;
    if (isnan(m->ref_norm)) {
        m->ref_norm = m->cur_norm = m->earth_norm = norm;
        m->ref_dip = m->cur_dip = m->earth_dip = dip;
        m->trust = 1.0;
        return r0;
    }
    const double in = w->inv_mag_norm_threshold, id = w->inv_mag_dip_threshold;
    const double ic = 1.0 / m->cur_norm;
    const double en0 = (norm - m->cur_norm) * ic * in, ed0 = (dip - m->cur_dip) * id;
    const double consistent = fk_fmax(0.0, 1.0 - (en0 * en0 + ed0 * ed0));
    const double dtc = dt * w->inv_mag_current_time;
    const double a_cur = fk_fmin(dtc, 1.0);
    m->cur_norm += a_cur * (norm - m->cur_norm);
    m->cur_dip += a_cur * (dip - m->cur_dip);
    /* the recent field, not the sample, is compared: sensor noise is no disturbance */
    /* the field may be explained by the (adapted) reference or by the earth field: the better one counts */
    const double nr = (m->cur_norm - m->ref_norm) / m->ref_norm, dr = m->cur_dip - m->ref_dip;
    const double ne = (m->cur_norm - m->earth_norm) / m->earth_norm, de = m->cur_dip - m->earth_dip;
    const double cr = fk_cos_dip(m->ref_dip), ce = fk_cos_dip(m->earth_dip);
    const double x1 = nr * nr + dr * dr, d1 = fk_fmax(cr * cr, 1e-2);
    const double x2 = ne * ne + de * de, d2 = fk_fmax(ce * ce, 1e-2);
    const double r = r0 + (x1 * d2 <= x2 * d1 ? x1 / d1 : x2 / d2) * p->mag_disturbance_time;
    const double enr = nr * in, edr = dr * id;
    const double clean = fk_fmax(0.0, 1.0 - (enr * enr + edr * edr));
    const double turning = p->mag_new_field_min_rate > 0 ? fk_fmin(1.0, rate * w->inv_mag_new_field_min_rate) : 1.0;
    m->age += dt;
    m->new_time = consistent <= 0.0 ? 0.0 : m->new_time + dt * consistent * turning * (1.0 - clean);
    const double evidence = fk_fmin(1.0, m->new_time * w->inv_mag_new_field_time);
    const double a_ref = dt / fk_fmin(p->mag_ref_time, m->age);
    const double a = fk_fmin(a_ref * clean + dt * w->inv_mag_new_field_time * evidence, 1.0);
    m->ref_norm += a * (norm - m->ref_norm);
    m->ref_dip += a * (dip - m->ref_dip);
    /* a recent field closer to the earth field than to the adapted reference: back to the earth field */
    const double ene = ne * in, ede = de * id;
    const double clean_earth = fk_fmax(0.0, 1.0 - (ene * ene + ede * ede));
    const double a_back = fk_fmin(dtc * fk_fmax(0.0, clean_earth - clean), 1.0);
    m->ref_norm += a_back * (m->earth_norm - m->ref_norm);
    m->ref_dip += a_back * (m->earth_dip - m->ref_dip);
    const double a_earth = fk_fmin(a_ref * clean_earth, 1.0);
    m->earth_norm += a_earth * (norm - m->earth_norm);
    m->earth_dip += a_earth * (dip - m->earth_dip);
    m->trust = r > 0 ? r0 / r : 1.0;
    return r;
}

/* ------------------------------------------------------------------------------------------ */
/* GPS: course_variance, body_x_heading, gps_tilt_noise_density, GpsAid                       */
/* ------------------------------------------------------------------------------------------ */

/* course_variance: the velocity part inflated by (1 + a) / (1 - a), a = exp(-dt / tau), for a velocity error
   correlated over tau = gps_velocity_correlation_time (0: white) */
FKQ_INLINE double course_variance(double speed, double dt, const fkq_params *p)
{
    const double a = p->gps_velocity_noise / speed;
    double v2 = a * a;
    const double tau = p->gps_velocity_correlation_time;
    if (tau > 0.0) {
        const double c = exp(-dt / tau);
        v2 *= (1.0 + c) / (1.0 - c);
    }
    return v2 + p->gps_course_noise * p->gps_course_noise;
}

FKQ_INLINE double body_x_heading(const double q[4])
{
    const double w = q[0], x = q[1], y = q[2], z = q[3];
    return atan2(2 * (x * y + w * z), 1 - 2 * (y * y + z * z));
}

FKQ_INLINE double gps_tilt_noise_density(double T, const fkq_params *p)
{
    const double var = (2.0 * (p->gps_velocity_noise * p->gps_velocity_noise) / (T * T)
                        + p->accel_noise * p->accel_noise / T) / (p->gravity * p->gravity);
    return var * T;
}

/* GpsAid.fresh */
FKQ_INLINE int gps_fresh(const fkq_gps_aid *g, double t, const fkq_params *p)
{
    return !isnan(g->t_fix) && t - g->t_fix <= p->gps_timeout;
}

/* course_prediction: heading of body x plus the sideslip of the point gps_lever_arm ahead of the
   non-skidding point, turning at r (the rate about NED down) */
static double course_prediction(const double q[4], const double w_hat[3], double speed, const fkq_params *p)
{
    const double w = q[0], x = q[1], y = q[2], z = q[3];
    const double r = (2 * (x * z - w * y)) * w_hat[0] + (2 * (y * z + w * x)) * w_hat[1]
                     + (1 - 2 * (x * x + y * y)) * w_hat[2];
    return body_x_heading(q) + asin(fmax(-1.0, fmin(1.0, r * p->gps_lever_arm / speed)));
}

/* along_track_variance (with along_track_row): the variance of the along-track acceleration's error
   a_x = f_x - ba_x - g h_x under the error covariance; row (0, g h_z, -g h_y, 0, 0, 0, -1, 0, 0) over
   [dtheta, db, dba]; the accelerometer-bias blocks while mekf estimates the bias (ba_active) */
static double along_track_variance(const fkq_params *p, const fkq_state *s, const double h[3])
{
    const double r1 = p->gravity * h[2], r2 = -p->gravity * h[1];
    const double *P = s->P;
    double v = r1 * (P[7] * r1 + P[8] * r2) + r2 * (P[13] * r1 + P[14] * r2);
    if (s->ba_active) {
        /* 2 r6 Pba ra + ra Pbb ra with ra = (-1, 0, 0): -2 (r1 Pba[1][0] + r2 Pba[2][0]) + Pbb[0][0] */
        v += 2.0 * (-(r1 * s->Pba[3] + r2 * s->Pba[6])) + s->Pbb[0];
    }
    return v;
}

/* rest_speed and GpsAid.standing: a fresh fix within 3 sigma of a zero velocity's speed */
FKQ_INLINE int gps_standing(const fkq_gps_aid *g, double t, const fkq_params *p)
{
    return gps_fresh(g, t, p) && g->speed <= 3.0 * p->gps_velocity_noise;
}

/* ------------------------------------------------------------------------------------------ */
/* mekf.py                                                                                     */
/* ------------------------------------------------------------------------------------------ */

/* gyro_noise_density: gyro_noise^2 + gyro_scale_noise^2 |omega|^2, the rate part of Qw at the body rate */
FKQ_INLINE double gyro_noise_density(const fkq_workspace *w, const double omega[3])
{
    if (!(w->qk > 0.0)) return w->qg;
    return w->qg + w->qk * (omega[0] * omega[0] + omega[1] * omega[1] + omega[2] * omega[2]);
}

/* the bias block of the rest measurement, H = [0, I] */
static const double I3[9] = {1, 0, 0, 0, 1, 0, 0, 0, 1};

/* Mekf.predict: P <- Phi P Phi^T + Qw dt, by 3x3 blocks (Phi = [[Ptt, Ptb], [0, I]]). P is symmetric, so
 * with P = [[A, B], [B^T, D]]: Phi P = [[X, Y], [B^T, D]] with X = Ptt A + Ptb B^T, Y = Ptt B + Ptb D, and
 * Phi P Phi^T = [[X Ptt^T + Y Ptb^T, Y], [Y^T, D]], of whose top-left block one triangle is computed. */
static void mekf_predict(const fkq_workspace *w, fkq_state *s, const rot_step *st, double dt)
{
    double Ptt[9], Ptb[9];
    transition(st, dt, Ptt, Ptb);
    double *P = s->P;
    /* [X, Y] = [Ptt, Ptb] P[:, :], row by row along the rows of P, in pairs: XY[i] = (X_i0, X_i1),
     * (X_i2, Y_i0), (Y_i1, Y_i2) */
    fkv2 XY[3][3];
    FKQ_UNROLL
    for (int i = 0; i < 3; i++) {
        FKQ_UNROLL
        for (int q = 0; q < 3; q++) XY[i][q] = v2_1(0.0);
        FKQ_UNROLL
        for (int k = 0; k < 3; k++) {
            const fkv2 a = v2_1(Ptt[3 * i + k]), b = v2_1(Ptb[3 * i + k]);
            FKQ_UNROLL
            for (int q = 0; q < 3; q++)
                XY[i][q] = v2_add(XY[i][q], v2_add(v2_mul(a, v2_ld(P + 6 * k + 2 * q)),
                                                   v2_mul(b, v2_ld(P + 6 * (k + 3) + 2 * q))));
        }
    }
    double X[3][3], Y[3][3];
    FKQ_UNROLL
    for (int i = 0; i < 3; i++) {
        X[i][0] = v2_lo(XY[i][0]);
        X[i][1] = v2_hi(XY[i][0]);
        X[i][2] = v2_lo(XY[i][1]);
        Y[i][0] = v2_hi(XY[i][1]);
        Y[i][1] = v2_lo(XY[i][2]);
        Y[i][2] = v2_hi(XY[i][2]);
    }
    /* the top-left block's upper triangle, X Ptt^T + Y Ptb^T, plus Qw's rate part */
    const double qg = gyro_noise_density(w, s->omega_hat) * dt, qb = w->qb * dt;
    double A[3][3];
    FKQ_UNROLL
    for (int i = 0; i < 3; i++)
        FKQ_UNROLL
        for (int j = i; j < 3; j++) {
            double a = 0.0;
            FKQ_UNROLL
            for (int k = 0; k < 3; k++) a += X[i][k] * Ptt[3 * j + k] + Y[i][k] * Ptb[3 * j + k];
            A[i][j] = i == j ? a + qg : a;
        }
    /* P written in whole pairs (see sym_update): rows 0..2 [A, Y], rows 3..5 [Y^T, D + qb I] */
    FKQ_UNROLL
    for (int i = 0; i < 3; i++) {
        const double a0 = i == 0 ? A[0][0] : A[0][i], a1 = i <= 1 ? A[i][1] : A[1][2];
        v2_st(P + 6 * i, v2_make(a0, a1));
        v2_st(P + 6 * i + 2, v2_make(A[i < 2 ? i : 2][2], Y[i][0]));
        v2_st(P + 6 * i + 4, XY[i][2]);
    }
    v2_st(P + 18, v2_make(Y[0][0], Y[1][0]));
    v2_st(P + 20, v2_make(Y[2][0], P[21] + qb));
    v2_st(P + 24, v2_make(Y[0][1], Y[1][1]));
    v2_st(P + 26, v2_make(Y[2][1], P[27]));
    v2_st(P + 28, v2_make(P[28] + qb, P[29]));
    v2_st(P + 30, v2_make(Y[0][2], Y[1][2]));
    v2_st(P + 32, v2_make(Y[2][2], P[33]));
    v2_st(P + 34, v2_make(P[34], P[35] + qb));
}

/* inv_small: 1x1 or symmetric 3x3 (upper triangle used), written out as the reference does */
static void inv_small(int m, const double *S, double *out)
{
    if (m == 1) {
        out[0] = 1.0 / S[0];
        return;
    }
    const double a = S[0], b = S[1], c = S[2], d = S[4], e = S[5], f = S[8];
    const double A = d * f - e * e, B = c * e - b * f, C = b * e - c * d;
    const double det = a * A + b * B + c * C;
    const double D = a * f - c * c, E = b * c - a * e, F = a * d - b * b;
    const double k = 1.0 / det;
    out[0] = A * k; out[1] = B * k; out[2] = C * k;
    out[3] = B * k; out[4] = D * k; out[5] = E * k;
    out[6] = C * k; out[7] = E * k; out[8] = F * k;
}

/* Mekf.correct for H = [Hb, 0] (off = 0: attitude block) or [0, Hb] (off = 3: bias block); Hb (m, 3).
 * Updates P (Joseph's form, symmetrised) and writes the correction dx = K nu.
 *
 * The gain is K = D W, W = U S^-1, U = P H^T, S = H U + R, D = diag(Pr, I) the projection of
 * project_correction (Pr = I - d d^T keeping the tilt, d d^T keeping the heading, I for none). With
 * A = W U^T = U S^-1 U^T, Joseph's form (I - K H) P (I - K H)^T + K R K^T = P - D A - A D^T + D A D^T
 * (as K S = D U), which is P - A outside the attitude block and, in it, P - A + (d^T A d) d d^T keeping
 * the tilt, P - d g^T - g d^T + (d^T g) d d^T with g = A d keeping the heading: one symmetric 6x6
 * product of rank m instead of the four of the dense form. */
FKQ_INLINE void mekf_correct_m(fkq_state *s, const int m, const double *Hb, const int off, const int skew,
                               const double *nu, double r, double dt_meas, const int keep, double dx[6])
{
    double *P = s->P;
    /* U and W stored transposed (m rows of 6), so that the products run along the rows of P.
     * U^T = Hb P[off:off+3, :] (P symmetric: the rows of P are its columns) */
    double Ut[3][6], Wt[3][6], S[9], Si[9], A[36], d[3] = {0.0, 0.0, 0.0};
    const double R = r / dt_meas;
    /* skew: Hb = [h x] (accel_jacobian), zero on its diagonal; those products (0 * x added to a sum,
     * which leaves it as it is) are skipped */
    FKQ_UNROLL
    for (int j = 0; j < m; j++) {
        const int k0 = skew && j == 0 ? 1 : 0;
        FKQ_UNROLL
        for (int i = 0; i < 6; i++) Ut[j][i] = Hb[3 * j + k0] * P[6 * (off + k0) + i];
        FKQ_UNROLL
        for (int k = k0 + 1; k < 3; k++) {
            if (skew && k == j) continue;
            FKQ_UNROLL
            for (int i = 0; i < 6; i++) Ut[j][i] += Hb[3 * j + k] * P[6 * (off + k) + i];
        }
    }
    FKQ_UNROLL
    for (int i = 0; i < m; i++)
        FKQ_UNROLL
        for (int j = i; j < m; j++) {
            const int k0 = skew && i == 0 ? 1 : 0;
            double c = Hb[3 * i + k0] * Ut[j][off + k0];
            FKQ_UNROLL
            for (int k = k0 + 1; k < 3; k++)
                if (!(skew && k == i)) c += Hb[3 * i + k] * Ut[j][off + k];
            S[m * i + j] = c;
        }
    FKQ_UNROLL
    for (int i = 0; i < m; i++) S[(m + 1) * i] += R;
    inv_small(m, S, Si);
    /* W^T = Si U^T (Si symmetric) */
    FKQ_UNROLL
    for (int j = 0; j < m; j++) {
        FKQ_UNROLL
        for (int i = 0; i < 6; i++) Wt[j][i] = Si[j] * Ut[0][i];
        FKQ_UNROLL
        for (int k = 1; k < m; k++)
            FKQ_UNROLL
            for (int i = 0; i < 6; i++) Wt[j][i] += Si[m * k + j] * Ut[k][i];
    }
    /* A = W U^T, the upper triangle */
    FKQ_UNROLL
    for (int i = 0; i < 6; i++) {
        FKQ_UNROLL
        for (int j = i; j < 6; j++) A[6 * i + j] = Wt[0][i] * Ut[0][j];
        FKQ_UNROLL
        for (int k = 1; k < m; k++)
            FKQ_UNROLL
            for (int j = i; j < 6; j++) A[6 * i + j] += Wt[k][i] * Ut[k][j];
    }
    /* dx = D W nu */
    FKQ_UNROLL
    for (int i = 0; i < 6; i++) dx[i] = Wt[0][i] * nu[0];
    FKQ_UNROLL
    for (int k = 1; k < m; k++)
        FKQ_UNROLL
        for (int i = 0; i < 6; i++) dx[i] += Wt[k][i] * nu[k];
    if (keep != KEEP_NONE) {
        down_in_body(s->q, d);
        project_along(dx, 1, d, keep);
    }
    /* the bias rows and columns: P - A. The reference symmetrises P here (the mean of P and P^T); P is kept
     * exactly symmetric (every writer of P writes both triangles alike), so the upper triangle is that mean */
    FKQ_UNROLL
    for (int i = 0; i < 6; i++)
        FKQ_UNROLL
        for (int j = i < 3 ? 3 : i; j < 6; j++) {
            const double v = P[6 * i + j] - A[6 * i + j];
            P[6 * i + j] = v;
            P[6 * j + i] = v;
        }
    /* the attitude block */
#define FKQ_A(i, j) ((i) <= (j) ? A[6 * (i) + (j)] : A[6 * (j) + (i)])
    double g[3] = {0.0, 0.0, 0.0}, c = 0.0;
    if (keep != KEEP_NONE) {
        FKQ_UNROLL
        for (int i = 0; i < 3; i++) g[i] = FKQ_A(i, 0) * d[0] + FKQ_A(i, 1) * d[1] + FKQ_A(i, 2) * d[2];
        c = d[0] * g[0] + d[1] * g[1] + d[2] * g[2];
    }
    FKQ_UNROLL
    for (int i = 0; i < 3; i++)
        FKQ_UNROLL
        for (int j = i; j < 3; j++) {
            const double p_ij = P[6 * i + j];
            double v;
            if (keep == KEEP_DOWN) v = p_ij - (d[i] * g[j] + g[i] * d[j]) + c * (d[i] * d[j]);
            else if (keep == KEEP_TILT) v = p_ij - A[6 * i + j] + c * (d[i] * d[j]);
            else v = p_ij - A[6 * i + j];
            P[6 * i + j] = v;
            P[6 * j + i] = v;
        }
#undef FKQ_A
}

/* u = P[:, off:off+3] g, along the rows off..off+2 of P (P symmetric), in pairs */
FKQ_INLINE void rows_times(const double P[36], const int off, const double g[3], double u[6])
{
    const fkv2 g0 = v2_1(g[0]), g1 = v2_1(g[1]), g2 = v2_1(g[2]);
    FKQ_UNROLL
    for (int j = 0; j < 6; j += 2)
        v2_st(u + j, v2_add(v2_add(v2_mul(v2_ld(P + 6 * off + j), g0), v2_mul(v2_ld(P + 6 * (off + 1) + j), g1)),
                            v2_mul(v2_ld(P + 6 * (off + 2) + j), g2)));
}

/* P <- P - sum_t x_t y_t^T for n terms (1..3, a constant where it is called) whose sum is symmetric (att: the
 * last term is zero outside the attitude block, x_t and y_t zero beyond their first three, and skipped there): the upper
 * triangle computed in pairs along the rows, and P written whole, row by row in pairs, the pairs left of
 * the diagonal from the upper triangle's (P stays exactly symmetric). Written in whole pairs: a pair read
 * back soon after two separate halves were written waits for them to reach the cache (no store
 * forwarding), which cost more than the arithmetic. */
FKQ_INLINE void sym_update(double P[36], const int n, const int att, const double x[][6], const double y[][6])
{
    fkv2 U[6][3];
    FKQ_UNROLL
    for (int i = 0; i < 6; i++) {
        fkv2 xi[3];
        FKQ_UNROLL
        for (int t = 0; t < n; t++) xi[t] = v2_1(x[t][i]);
        /* from the pair holding the diagonal (a lane left of it is computed and not used) */
        FKQ_UNROLL
        for (int q = i / 2; q < 3; q++) {
            fkv2 acc = v2_mul(xi[0], v2_ld(y[0] + 2 * q));
            FKQ_UNROLL
            for (int t = 1; t < n; t++)
                if (!(att && t == n - 1 && (i >= 3 || q == 2))) acc = v2_add(acc, v2_mul(xi[t], v2_ld(y[t] + 2 * q)));
            U[i][q] = v2_sub(v2_ld(P + 6 * i + 2 * q), acc);
        }
    }
    FKQ_UNROLL
    for (int i = 0; i < 6; i++)
        FKQ_UNROLL
        for (int q = 0; q < 3; q++) {
            fkv2 v;
            if (q < i / 2) v = v2_make(v2_lane(U[2 * q][i / 2], i & 1), v2_lane(U[2 * q + 1][i / 2], i & 1));
            else if (q == i / 2 && (i & 1)) v = v2_make(v2_hi(U[i - 1][q]), v2_hi(U[i][q]));
            else v = U[i][q];
            v2_st(P + 6 * i + 2 * q, v);
        }
}

/* Mekf.correct for the tilt update of the accelerometer (and of gps_tilt): H = [[h x], 0], h = -d the predicted
 * direction of the specific force (a unit vector), R = r / dt_meas times I3, the correction projected to keep
 * the tilt (Pr = I - d d^T = I - h h^T).
 *
 * Written as the update by two rows; the reference's 3-row block update (mekf.py, Mekf.correct) is the same
 * update: the measurement's component along h carries no information (h^T [h x] = 0) and the noise R I3 is
 * isotropic, so in an orthonormal basis (b1, b2, h) of body axes the third row is noise alone, independent
 * of the other two (S is block-diagonal in that basis, and the gain's third column P [h x]^T h is 0). The
 * other two rows are b_i^T [h x] = (b_i x h)^T, that is -b2^T and b1^T for a right-handed basis (b1 x b2 = h),
 * with the innovations b_i . nu; their noise is R I2. The projection (Joseph's form, as mekf_correct_m) acts
 * on the reduction A = U S^-1 U^T and the correction W nu only, so the 2-row ones take the 3-row ones' place:
 * P - A + (h^T A h) h h^T in the attitude block, P - A elsewhere, dx = D W nu.
 * tests/estimators/test_quaternion_c.py holds it to the reference on random P and attitudes
 * (test_tilt_update_matches_block_update) and checks the algebra in numpy (test_tilt_update_two_rows). A 2x2
 * S instead of a 3x3: about 200 floating-point operations instead of 600, one division instead of four. */
static int mekf_correct_tilt(fkq_state *s, const double h[3], const double nu[3], double r, double dt, double dx[6])
{
    double *P = s->P;
    /* b1, b2: a right-handed orthonormal basis of the plane normal to the unit h (Duff et al., "Building an
     * orthonormal basis, revisited", JCGT 2017): no square root, one division by |sg + h_z| >= 1 */
    const double sg = h[2] < 0.0 ? -1.0 : 1.0;
    const double a = -1.0 / (sg + h[2]);
    const double bb = h[0] * h[1] * a;
    const double b1[3] = {1.0 + sg * h[0] * h[0] * a, sg * bb, -sg * h[0]};
    const double b2[3] = {bb, sg + h[1] * h[1] * a, -h[1]};
    /* the rows -b2, b1 with the innovations b1 . nu, b2 . nu: as rows b2, b1 with -b1 . nu, b2 . nu */
    const double n1 = -(b1[0] * nu[0] + b1[1] * nu[1] + b1[2] * nu[2]);
    const double n2 = b2[0] * nu[0] + b2[1] * nu[1] + b2[2] * nu[2];
    /* U = P H^T = [u1, u2], S = H U + (r / dt) I2 = S' / dt with S' = dt H U + r I2: S^-1 = dt S'^-1, one
     * division */
    double u1[6], u2[6];
    rows_times(P, 0, b2, u1);
    rows_times(P, 0, b1, u2);
    const double s11 = (b2[0] * u1[0] + b2[1] * u1[1] + b2[2] * u1[2]) * dt + r;
    const double s12 = (b1[0] * u1[0] + b1[1] * u1[1] + b1[2] * u1[2]) * dt;
    const double s22 = (b1[0] * u2[0] + b1[1] * u2[1] + b1[2] * u2[2]) * dt + r;
    const double det = s11 * s22 - s12 * s12;
    /* a covariance so large that S's determinant overflows (a gap the filter cannot integrate): the 3x3 block
     * form, whose inverse turns it into NaN as the reference's does (the caller sees a non-finite estimate) */
    if (!(det > 0.0 && det <= 1.7976931348623157e308)) return 0;
    const double id = dt / det;
    const double i11 = s22 * id, i12 = -s12 * id, i22 = s11 * id;
    /* W = U S^-1 = [w1, w2]; dx = D W nu; A = W U^T */
    double x[3][6], y[3][6];
    memcpy(y[0], u1, sizeof u1);
    memcpy(y[1], u2, sizeof u2);
    {
        const fkv2 I11 = v2_1(i11), I12 = v2_1(i12), I22 = v2_1(i22), N1 = v2_1(n1), N2 = v2_1(n2);
        FKQ_UNROLL
        for (int j = 0; j < 6; j += 2) {
            const fkv2 p1 = v2_ld(u1 + j), p2 = v2_ld(u2 + j);
            const fkv2 w1 = v2_add(v2_mul(p1, I11), v2_mul(p2, I12)), w2 = v2_add(v2_mul(p1, I12), v2_mul(p2, I22));
            v2_st(x[0] + j, w1);
            v2_st(x[1] + j, w2);
            v2_st(dx + j, v2_add(v2_mul(w1, N1), v2_mul(w2, N2)));
        }
    }
    const double along = h[0] * dx[0] + h[1] * dx[1] + h[2] * dx[2];
    FKQ_UNROLL
    for (int i = 0; i < 3; i++) dx[i] -= h[i] * along;
    /* P - A + (h^T A h) h h^T (the last term in the attitude block only) */
    const double c = (h[0] * x[0][0] + h[1] * x[0][1] + h[2] * x[0][2]) * (h[0] * u1[0] + h[1] * u1[1] + h[2] * u1[2])
                     + (h[0] * x[1][0] + h[1] * x[1][1] + h[2] * x[1][2]) * (h[0] * u2[0] + h[1] * u2[1] + h[2] * u2[2]);
    FKQ_UNROLL
    for (int i = 0; i < 6; i++) {
        x[2][i] = i < 3 ? -c * h[i] : 0.0;
        y[2][i] = i < 3 ? h[i] : 0.0;
    }
    sym_update(P, 3, 1, x, y);
    return 1;
}

/* Mekf.correct for a heading update (magnetometer, course, computed heading): H = [d^T, 0], d = NED down in
 * body axes, one row, the correction projected to keep the heading (Pr = d d^T). mekf_correct_m's algebra
 * for m = 1 written out: with u = P H^T, a = d . u[:3], k = 1 / (a + R), A = k u u^T, g = A d = a k u[:3] and
 * d^T g = a^2 k, the attitude block P - d g^T - g d^T + (d^T g) d d^T is P - a k (d w^T + w d^T) with
 * w = u[:3] - (a / 2) d; P - A elsewhere; the correction d (a k nu) on the attitude, k nu u[3:] on the bias. */
static void mekf_correct_heading(fkq_state *s, const double d[3], double nu, double r, double dt, double dx[6])
{
    double *P = s->P, u[6];
    rows_times(P, 0, d, u);
    const double a = d[0] * u[0] + d[1] * u[1] + d[2] * u[2];
    const double k = dt / (a * dt + r);   /* 1 / (a + r / dt) */
    const double e = nu * k, ak = a * k;
    FKQ_UNROLL
    for (int i = 0; i < 3; i++) {
        dx[i] = d[i] * (ak * nu);
        dx[3 + i] = u[3 + i] * e;
    }
    /* P - k u u^T + k z z^T, z = (I - D) u = (u[:3] - a d, 0): Joseph's P - D A - A D^T + D A D^T is
     * P - A + (I - D) A (I - D) */
    double x[2][6], y[2][6];
    FKQ_UNROLL
    for (int i = 0; i < 6; i++) {
        const double z = i < 3 ? u[i] - a * d[i] : 0.0;
        x[0][i] = u[i] * k;
        y[0][i] = u[i];
        x[1][i] = -(z * k);
        y[1][i] = z;
    }
    sym_update(P, 2, 1, x, y);
}

/* Mekf.correct for the bias measurement at rest: H = [0, I], R = r / dt_meas times I3, no projection. With a
 * diagonal R the block update is the sequential update by its three rows (the Kalman update's reduction
 * A = U S^-1 U^T and correction are the sums of the rows' sequential ones: the same reason as
 * mekf_correct_tilt's second), and each row's P H^T is a column of P: no product, no 3x3 inverse. */
static void mekf_correct_rest(fkq_state *s, const double nu[3], double r, double dt, double dx[6])
{
    double *P = s->P, u[3][6], x[3][6], k[3];
    for (int i = 0; i < 6; i++) dx[i] = 0.0;
    FKQ_UNROLL
    for (int t = 0; t < 3; t++) {
        /* u_t = P_{t-1} e_{3+t}: P's row 3 + t less the earlier rows' reductions */
        FKQ_UNROLL
        for (int i = 0; i < 6; i++) u[t][i] = P[6 * (3 + t) + i];
        FKQ_UNROLL
        for (int r = 0; r < t; r++) {
            const double f = x[r][3 + t];
            FKQ_UNROLL
            for (int i = 0; i < 6; i++) u[t][i] -= u[r][i] * f;
        }
        k[t] = dt / (u[t][3 + t] * dt + r);   /* 1 / (u + r / dt) */
        const double e = (nu[t] - dx[3 + t]) * k[t];
        FKQ_UNROLL
        for (int i = 0; i < 6; i++) {
            dx[i] += u[t][i] * e;
            x[t][i] = u[t][i] * k[t];
        }
    }
    sym_update(P, 3, 0, x, u);
}

/* Mekf.correct, specialised at compile time for each channel's (m, off) and its callers' projection (the
 * accelerometer keeps the tilt, the heading aids the heading, the rest measurement all) so the small loops
 * unroll and the projection's branches go; the tilt and the heading updates in their own forms above */
static void mekf_correct(fkq_state *s, int channel, const double *Hb, const double *nu, double r, double dt_meas,
                         int keep, double dx[6])
{
    if (channel == FKQ_ACCEL && keep == KEEP_TILT) {
        const double h[3] = {Hb[7], Hb[2], Hb[3]};   /* Hb = [h x] */
        if (!mekf_correct_tilt(s, h, nu, r, dt_meas, dx)) mekf_correct_m(s, 3, Hb, 0, 1, nu, r, dt_meas, KEEP_TILT, dx);
    } else if (channel == FKQ_ACCEL) mekf_correct_m(s, 3, Hb, 0, 1, nu, r, dt_meas, keep, dx);
    else if ((channel == FKQ_MAG || channel == FKQ_COURSE) && keep == KEEP_DOWN)
        mekf_correct_heading(s, Hb, nu[0], r, dt_meas, dx);
    else if (channel == FKQ_MAG || channel == FKQ_COURSE) mekf_correct_m(s, 1, Hb, 0, 0, nu, r, dt_meas, keep, dx);
    else if (channel == FKQ_REST && keep == KEEP_NONE && Hb == I3) mekf_correct_rest(s, nu, r, dt_meas, dx);
    else mekf_correct_m(s, 3, Hb, 3, 0, nu, r, dt_meas, keep, dx);
}

/* ------------------------------------------------------------------------------------------ */
/* lq.observer_gain, method "structured" (lq._value_matrix_structured), for the quaternion model */
/* ------------------------------------------------------------------------------------------ */

/* The block system of _value_matrix_structured, [A | B] with A (12, 12) and B (12, 6) side by side in
 * rows of 18: the last 6 rows of A^-1 B (the new W) by LU with partial pivoting, into X (6x6). One row
 * operation covers A and B together, and the back substitution stops after W (T is not needed).
 *
 * Structure, checked (session 7) for a cheaper solve: in 3x3 blocks (rows r0..r3 of Nm and Np; unknowns T_att,
 * T_bias, W_att, W_bias), with pade2_closed_form's blocks, A = [C | D], C = -Nm_x + Nm_lam W (12x6, dense: W = -Sigma0
 * is dense), D = Np_lam = [[e02 + y02, -Ga c^2 g], [Ga c^2 g, -gb c I], [e22 + y22, K c^2 g + c I], [0, e33 I]]
 * (bplpo_refresh's bias block Gb = gb I). A is not symmetric (D's row block 3 is [0, e33 I], A's column block 2 below
 * row block 0 is not the transpose of its row), so LDL^T / Cholesky do not apply; no part of A is constant between
 * refreshes (omega, Ga from the attitude, c from the horizon and W from the last Sigma all change), so there is
 * nothing to factor once; the only exact zeros are D's block (3, 2) and the zeros of its scalar blocks, which the
 * elimination fills in from the first column on, and a fixed pivot order on them (e.g. W_bias from row block 3
 * through e33, a Schur complement of the rest) is not safe, as -gb c grows with the rest channel's weight 1 / r
 * while e33 stays near 1: partial pivoting stays. What the structure does save is in the products that form C
 * (block_columns, scalar_bias). */
enum { LU_N = 12, LU_W = 18 };
FKQ_INLINE int lu_solve_w(double (*restrict M)[LU_W], double X[36])
{
    FKQ_UNROLL
    for (int k = 0; k < LU_N; k++) {
        int piv = k;
        double best = fabs(M[k][k]);
        FKQ_UNROLL
        for (int i = k + 1; i < LU_N; i++)
            if (fabs(M[i][k]) > best) { best = fabs(M[i][k]); piv = i; }
        if (best == 0.0) return FKQ_ERR_SINGULAR;
        if (piv != k)
            for (int j = k; j < LU_W; j++) { const double tmp = M[k][j]; M[k][j] = M[piv][j]; M[piv][j] = tmp; }
        const double inv = 1.0 / M[k][k];
        const double *restrict rk = M[k];
        /* from an even column, in pairs: column k itself, when included, is not read again */
        FKQ_UNROLL
        for (int i = k + 1; i < LU_N; i++) {
            double *restrict ri = M[i];
            const double f = ri[k] * inv;
            FKQ_UNROLL
            for (int j = (k + 1) & ~1; j < LU_W; j++) ri[j] -= f * rk[j];
        }
    }
    FKQ_UNROLL
    for (int k = LU_N - 1; k >= LU_N - 6; k--) {
        const double inv = 1.0 / M[k][k];
        double *xk = X + 6 * (k - (LU_N - 6));
        FKQ_UNROLL
        for (int j = 0; j < 6; j++) {
            double c = M[k][LU_N + j];
            FKQ_UNROLL
            for (int i = k + 1; i < LU_N; i++) c -= M[k][i] * X[6 * (i - (LU_N - 6)) + j];
            xk[j] = c * inv;
        }
    }
    return FKQ_OK;
}

/* Which block measurement row h (6) touches: 0 the attitude block only, 3 the bias block only, -1 both */
static int row_block(const double *h)
{
    if (h[3] == 0.0 && h[4] == 0.0 && h[5] == 0.0) return 0;
    if (h[0] == 0.0 && h[1] == 0.0 && h[2] == 0.0) return 3;
    return -1;
}

/* GRG's block at (o, o) += row j's part of it (o a constant where it is called, so the loops unroll) */
FKQ_INLINE void add_row_block(double GRG[36], const double *HR, int e, int j, const double *h, const int o)
{
    FKQ_UNROLL
    for (int i = 0; i < 3; i++) {
        const double hr = HR[e * (o + i) + j];
        FKQ_UNROLL
        for (int k = 0; k < 3; k++) GRG[6 * (o + i) + o + k] += hr * h[o + k];
    }
}

/* L's column j = Sigma[:, o:o+3] HR[o:o+3, j], for a row touching one block */
FKQ_INLINE void gain_column(double *L, const double Sigma[36], const double *HR, int e, int j, const int o)
{
    const double h0 = HR[e * o + j], h1 = HR[e * (o + 1) + j], h2 = HR[e * (o + 2) + j];
    FKQ_UNROLL
    for (int i = 0; i < 6; i++) L[e * i + j] = Sigma[6 * i + o] * h0 + Sigma[6 * i + o + 1] * h1 + Sigma[6 * i + o + 2] * h2;
}

/* GRG = H^T diag(rv)^-1 H (6x6) and HR = H^T diag(rv)^-1 (6, e) of e measurement rows H (e, 6); blk: each
 * row's row_block. A row within one block adds to that block only (the products with its zeros are
 * skipped; the sums run in the same order). */
static void measurement_weights(int e, const double *H, const double *rv, const int *blk, double GRG[36],
                                double *HR)
{
    for (int i = 0; i < 36; i++) GRG[i] = 0.0;
    for (int j = 0; j < e; j++) {
        const double inv = 1.0 / rv[j];
        const double *h = H + 6 * j;
        for (int i = 0; i < 6; i++) HR[e * i + j] = h[i] * inv;
        if (blk[j] == 0) {
            add_row_block(GRG, HR, e, j, h, 0);
        } else if (blk[j] == 3) {
            add_row_block(GRG, HR, e, j, h, 3);
        } else {
            for (int i = 0; i < 6; i++) {
                const double hr = HR[e * i + j];
                if (hr == 0.0) continue;
                for (int k = 0; k < 6; k++) GRG[6 * i + k] += hr * h[k];
            }
        }
    }
}

/* Block sparsity of the 12x12 Hamiltonian and its powers: a bit per non-zero 3x3 block (4x4 grid) */

/* C = A B (12x12) over the non-zero 3x3 blocks only; returns C's block mask */
static unsigned block_matmul(const double *restrict A, unsigned ma, const double *restrict B, unsigned mb,
                             double *restrict C)
{
    unsigned mc = 0;
    FKQ_UNROLL
    for (int i = 0; i < 144; i++) C[i] = 0.0;
    for (int bi = 0; bi < 4; bi++)
        for (int bk = 0; bk < 4; bk++) {
            if (!(ma & (1u << (4 * bi + bk)))) continue;
            for (int bj = 0; bj < 4; bj++) {
                if (!(mb & (1u << (4 * bk + bj)))) continue;
                mc |= 1u << (4 * bi + bj);
                FKQ_UNROLL
                for (int i = 0; i < 3; i++) {
                    const double *a = A + 12 * (3 * bi + i) + 3 * bk;
                    double *c = C + 12 * (3 * bi + i) + 3 * bj;
                    FKQ_UNROLL
                    for (int k = 0; k < 3; k++) {
                        const double *b = B + 12 * (3 * bk + k) + 3 * bj;
                        c[0] += a[k] * b[0];
                        c[1] += a[k] * b[1];
                        c[2] += a[k] * b[2];
                    }
                }
            }
        }
    return mc;
}

/* The block system's matrices for M = 2 in closed form, for a block-diagonal GRG = diag(Ga, Gb) (each measurement
 * row touches the attitude or the bias block). In 3x3 blocks (x_att, x_bias, lam_att, lam_bias), with K = [w x],
 *   Y / c = [[K, 0, -Ga, 0], [-I, 0, 0, -Gb], [-qg I, 0, K, I], [0, -qb I, 0, 0]],
 *   Y^2 / c^2 = [[K^2 + qg Ga, 0, -(K Ga + Ga K), -Ga], [-K, qb Gb, Ga, 0],
 *                [-2 qg K, -qb I, K^2 + qg Ga, K], [qb I, 0, 0, qb Gb]]
 * (a few 3x3 products instead of a 12x12 one; block_matmul gives the same to round-off, tests), so the even part
 * of the Pade polynomial is Ev = I + g Y^2 and the odd part Od = Y. Written straight into what the block solve
 * reads, without Y and Ev as 12x12 arrays: Np = Ev + Od into the block system's columns 6 to 17 (Np[:, 6:], then
 * Np[:, :6]), -Nm[:, :6] = Od - Ev and Nm[:, 6:] = Ev - Od, each entry the same sum of the same rounded Ev and Od entries as the generic path
 * (a structural zero of Y or Ev is written as 0.0, which changes at most the sign of a zero). */
/* a pair's two lanes to p[0], p[1], or its low lane alone to p[0] (one: a constant where it is called) */
FKQ_INLINE void pade2_store(double *p, fkv2 v, const int one)
{
    if (one) p[0] = v2_lo(v);
    else v2_st(p, v);
}

FKQ_INLINE void pade2_closed_form(const double omega[3], const double GRG[36], double qg, double qb, double c,
                                  double g, double (*restrict TM)[LU_W], double (*restrict NMX)[6],
                                  double (*restrict NML)[6])
{
    const double wx = omega[0], wy = omega[1], wz = omega[2];
    const double K[9] = {0.0, -wz, wy, wz, 0.0, -wx, -wy, wx, 0.0};
    double Ga[9], Gb[9], K2[9], KG[9];
    FKQ_UNROLL
    for (int i = 0; i < 3; i++)
        FKQ_UNROLL
        for (int j = 0; j < 3; j++) {
            Ga[3 * i + j] = GRG[6 * i + j];
            Gb[3 * i + j] = GRG[6 * (i + 3) + j + 3];
        }
    /* K^2 = w w^T - |w|^2 I */
    const double n2 = wx * wx + wy * wy + wz * wz;
    FKQ_UNROLL
    for (int i = 0; i < 3; i++)
        FKQ_UNROLL
        for (int j = 0; j < 3; j++) {
            K2[3 * i + j] = omega[i] * omega[j] - (i == j ? n2 : 0.0);
            double s = 0.0;
            FKQ_UNROLL
            for (int k = 0; k < 3; k++) s += K[3 * i + k] * Ga[3 * k + j];
            KG[3 * i + j] = s;
        }
    const double c2 = c * c * g;
    /* the entries (i, j) of the nine blocks, columns j = 0 and 1 as the two lanes of a pair and column 2 in a pair's
     * low lane (two or four lanes an instruction; each lane the same operations, in the same order, as the scalar
     * expressions written beside them, so the same bits) */
    const fkv2 vc2 = v2_1(c2), vc = v2_1(c), vmc = v2_1(-c), vqg = v2_1(qg), vqb = v2_1(qb), vmqb = v2_1(-qb);
    const fkv2 vm2qg = v2_1(-2.0 * qg);
    FKQ_UNROLL
    for (int i = 0; i < 3; i++)
        FKQ_UNROLL
        for (int j = 0; j < 3; j += 2) {
            const int one = j == 2;   /* column 2 alone: the pair's high lane repeats it and is not stored */
            const int jh = one ? j : j + 1;
            const fkv2 eye = v2_make(i == j ? 1.0 : 0.0, i == jh ? 1.0 : 0.0);
            const fkv2 ga = v2_make(Ga[3 * i + j], Ga[3 * i + jh]), gb = v2_make(Gb[3 * i + j], Gb[3 * i + jh]);
            /* K's row 1, columns 0 and 1, is (wz, 0): formed as wz (1, 0), not as {wz, 0.0}, which GCC builds with
             * an AVX instruction that valgrind 3.19 cannot run (callgrind_quaternion.py); the same value up to the
             * sign of the zero */
            const fkv2 k = i == 1 && j == 0 ? v2_mul(v2_1(wz), v2_make(1.0, 0.0)) : v2_make(K[3 * i + j], K[3 * i + jh]);
            const fkv2 k2 = v2_make(K2[3 * i + j], K2[3 * i + jh]);
            const fkv2 kg = v2_make(KG[3 * i + j], KG[3 * i + jh]), kgt = v2_make(KG[3 * j + i], KG[3 * jh + i]);
            const fkv2 mk = v2_neg(k), meye = v2_neg(eye);
            /* a = (K2 + qg Ga) c2 */
            const fkv2 a = v2_mul(v2_add(k2, v2_mul(vqg, ga)), vc2);
            /* Ev's blocks (row block r, column block b) as e_rb, Od = Y's as y_rb; Y's entries as the generic
             * path forms them: F_model^T c, GRG (-c), W (-c), -(F_model^T)^T (-c) */
            const fkv2 e00 = v2_add(eye, a);                                   /* eye + a */
            const fkv2 e02 = v2_mul(v2_neg(v2_sub(kg, kgt)), vc2);             /* -(KG[ij] - KG[ji]) * c2 */
            const fkv2 e03 = v2_mul(v2_neg(ga), vc2);                          /* -Ga * c2 */
            const fkv2 e10 = v2_mul(mk, vc2);                                  /* -k * c2 */
            const fkv2 qgb = v2_mul(v2_mul(vqb, gb), vc2);                     /* qb * Gb * c2 */
            const fkv2 e11 = v2_add(eye, qgb);                                 /* eye + qb * Gb * c2 */
            const fkv2 e12 = v2_mul(ga, vc2);                                  /* Ga * c2 */
            const fkv2 e20 = v2_mul(v2_mul(vm2qg, k), vc2);                    /* -2.0 * qg * k * c2 */
            const fkv2 e21 = v2_mul(v2_mul(vmqb, eye), vc2);                   /* -qb * eye * c2 */
            const fkv2 e22 = e00;                                              /* eye + a */
            const fkv2 e23 = v2_mul(k, vc2);                                   /* k * c2 */
            const fkv2 e30 = v2_mul(v2_mul(vqb, eye), vc2);                    /* qb * eye * c2 */
            const fkv2 e33 = e11;                                              /* eye + qb * Gb * c2 */
            const fkv2 y00 = v2_mul(k, vc);                                    /* k * c */
            const fkv2 y02 = v2_mul(ga, vmc);                                  /* GRG * -c */
            const fkv2 y10 = v2_mul(meye, vc);                                 /* -eye * c */
            const fkv2 y13 = v2_mul(gb, vmc);                                  /* GRG * -c */
            const fkv2 y20 = v2_mul(v2_mul(eye, vqg), vmc);                    /* (eye * qg) * -c */
            const fkv2 y22 = v2_mul(mk, vmc);                                  /* -k * -c */
            const fkv2 y23 = v2_mul(meye, vmc);                                /* -eye * -c */
            const fkv2 y31 = v2_mul(v2_mul(eye, vqb), vmc);                    /* (eye * qb) * -c */
            const fkv2 zero = v2_1(0.0);
            const int r0 = i, r1 = i + 3, r2 = i + 6, r3 = i + 9;
            /* Np = Ev + Od */
            pade2_store(&TM[r0][j + 12], v2_add(e00, y00), one); pade2_store(&TM[r0][j + 15], zero, one);
            pade2_store(&TM[r0][j + 6], v2_add(e02, y02), one);  pade2_store(&TM[r0][j + 9], e03, one);
            pade2_store(&TM[r1][j + 12], v2_add(e10, y10), one); pade2_store(&TM[r1][j + 15], e11, one);
            pade2_store(&TM[r1][j + 6], e12, one);               pade2_store(&TM[r1][j + 9], y13, one);
            pade2_store(&TM[r2][j + 12], v2_add(e20, y20), one); pade2_store(&TM[r2][j + 15], e21, one);
            pade2_store(&TM[r2][j + 6], v2_add(e22, y22), one);  pade2_store(&TM[r2][j + 9], v2_add(e23, y23), one);
            pade2_store(&TM[r3][j + 12], e30, one);              pade2_store(&TM[r3][j + 15], y31, one);
            pade2_store(&TM[r3][j + 6], zero, one);              pade2_store(&TM[r3][j + 9], e33, one);
            /* -Nm[:, :6] = Od - Ev */
            pade2_store(&NMX[r0][j], v2_sub(y00, e00), one);     pade2_store(&NMX[r0][j + 3], zero, one);
            pade2_store(&NMX[r1][j], v2_sub(y10, e10), one);     pade2_store(&NMX[r1][j + 3], v2_neg(e11), one);
            pade2_store(&NMX[r2][j], v2_sub(y20, e20), one);     pade2_store(&NMX[r2][j + 3], v2_neg(e21), one);
            pade2_store(&NMX[r3][j], v2_neg(e30), one);          pade2_store(&NMX[r3][j + 3], y31, one);
            /* Nm[:, 6:] = Ev - Od */
            pade2_store(&NML[r0][j], v2_sub(e02, y02), one);     pade2_store(&NML[r0][j + 3], e03, one);
            pade2_store(&NML[r1][j], e12, one);                  pade2_store(&NML[r1][j + 3], v2_neg(y13), one);
            pade2_store(&NML[r2][j], v2_sub(e22, y22), one);     pade2_store(&NML[r2][j + 3], v2_sub(e23, y23), one);
            pade2_store(&NML[r3][j], zero, one);                 pade2_store(&NML[r3][j + 3], e33, one);
        }
}

/* The block system's matrices for any M and GRG (the general case of pade2_closed_form): Y = c [[F, -GRG], [-W,
 * -F^T]] with F = F_model^T = [[[w x], 0], [-I, 0]], its even and odd Pade parts by block_matmul over Y's
 * non-zero 3x3 blocks, and from them TM's columns 6 to 17, NMX = -Nm[:, :6] and NML = Nm[:, 6:] */
static void pade_generic(const fkq_workspace *w, const double omega[3], const double GRG[36], double qg, double c,
                         int M, double (*restrict TM)[LU_W], double (*restrict NMX)[6], double (*restrict NML)[6])
{
    enum { L = 6, L2 = 12 };
    double Y[L2 * L2], Ev[L2 * L2], OdBuf[L2 * L2], Ybuf0[L2 * L2], Ybuf1[L2 * L2];
    const double wx = omega[0], wy = omega[1], wz = omega[2];
    const double Fm[36] = {0.0, wz, -wy, -1.0, 0.0, 0.0,
                           -wz, 0.0, wx, 0.0, -1.0, 0.0,
                           wy, -wx, 0.0, 0.0, 0.0, -1.0,
                           0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                           0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                           0.0, 0.0, 0.0, 0.0, 0.0, 0.0};   /* F_model = -[[[w x], I], [0, 0]] */
    for (int i = 0; i < L; i++)
        for (int j = 0; j < L; j++) {
            Y[L2 * i + j] = Fm[L * j + i] * c;                    /* F_model^T */
            Y[L2 * i + j + L] = GRG[L * i + j] * -c;
            Y[L2 * (i + L) + j] = (i == j ? (i < 3 ? qg : w->qb) : 0.0) * -c;
            Y[L2 * (i + L) + j + L] = Fm[L * i + j] * -c;        /* -(F_model^T)^T */
        }
    /* even and odd parts of the Pade polynomial in Y (g_0 = g_1 = 1): Ev = I + g_2 Y^2 + ..., Od = Y + ...;
     * Od is Y itself unless an odd power beyond the first enters (M >= 3) */
    double *Od = M >= 3 ? memcpy(OdBuf, Y, sizeof Y) : Y;
    for (int i = 0; i < L2 * L2; i++) Ev[i] = 0.0;
    for (int i = 0; i < L2; i++) Ev[(L2 + 1) * i] = 1.0;
    /* the non-zero 3x3 blocks of Y: F's and W's always (block (bi, bj) is bit 4 bi + bj), GRG's as they are */
    unsigned my = (1u << 0) | (1u << 4) | (1u << 8) | (1u << 10) | (1u << 11) | (1u << 13);
    for (int bi = 0; bi < 2; bi++)
        for (int bj = 0; bj < 2; bj++)
            for (int i = 0; i < 3; i++)
                for (int j = 0; j < 3; j++)
                    if (GRG[L * (3 * bi + i) + 3 * bj + j] != 0.0) my |= 1u << (4 * bi + bj + 2);
    unsigned mk = my;
    const double *Yk = Y;
    for (int k = 2; k <= M; k++) {
        double *next = k % 2 == 0 ? Ybuf0 : Ybuf1;
        mk = block_matmul(Yk, mk, Y, my, next);
        Yk = next;
        double *acc = k % 2 == 0 ? Ev : Od;
        for (int i = 0; i < L2 * L2; i++) acc[i] = acc[i] + w->pade[k] * Yk[i];
    }
    for (int i = 0; i < L2; i++) {
        const double *ev = Ev + L2 * i, *od = Od + L2 * i;
        for (int j = 0; j < L; j++) {
            NML[i][j] = ev[j + L] - od[j + L];   /* Nm[:, l:] */
            NMX[i][j] = od[j] - ev[j];           /* -Nm[:, :l] */
            TM[i][j + L] = ev[j + L] + od[j + L];  /* Np[:, l:] */
            TM[i][j + L2] = ev[j] + od[j];         /* Np[:, :l] */
        }
    }
}

/* Columns 0 to 5 of a block's system: -Nm[:, :l] + Nm[:, l:] W. With scalar_bias (a constant where it is
 * inlined), for pade2_closed_form's Nm with a bias block Gb = gb I (bplpo_refresh's GRG: the rest channel's I / r, or
 * 0): Nm[:, l:]'s row blocks 1 and 3 are [Ga c^2 g, gb c I] and [0, (1 + qb gb c^2 g) I], so the products with their
 * structural zeros are left out; the other terms are added in the same order, which gives the same sums (a zero
 * term changes at most the sign of a zero sum; tests/estimators/test_quaternion_gain_solve.py). */
FKQ_INLINE void block_columns(double (*restrict Mx)[LU_W], double (*restrict NMX)[6], double (*restrict NML)[6],
                              const double *restrict Wn, const int scalar_bias)
{
    FKQ_UNROLL
    for (int i = 0; i < LU_N; i++) {
        double *restrict a = Mx[i];
        double acc[6];
        FKQ_UNROLL
        for (int j = 0; j < 6; j++) acc[j] = NMX[i][j];
        FKQ_UNROLL
        for (int n = 0; n < 6; n++) {
            if (scalar_bias && i >= 3 && i < 6 && n >= 3 && n != i) continue;
            if (scalar_bias && i >= 9 && n != i - 6) continue;
            const double cn = NML[i][n];
            FKQ_UNROLL
            for (int j = 0; j < 6; j++) acc[j] += cn * Wn[6 * n + j];
        }
        FKQ_UNROLL
        for (int j = 0; j < 6; j++) a[j] = acc[j];
    }
}

/* The two forms of block_columns and the LU, each compiled once (and each cloned for AVX2) and called: inlined into
 * value_matrix_structured, at its two call sites (one interval, several), they made that function 58 KB in its AVX2
 * clone, more than the first-level instruction cache (32 KB); a call costs a few instructions per refresh. */
FKQ_GAIN_CLONES __attribute__((noinline))
static void block_columns_full(double (*restrict Mx)[LU_W], double (*restrict NMX)[6], double (*restrict NML)[6],
                               const double *restrict Wn)
{
    block_columns(Mx, NMX, NML, Wn, 0);
}

FKQ_GAIN_CLONES __attribute__((noinline))
static void block_columns_scalar_bias(double (*restrict Mx)[LU_W], double (*restrict NMX)[6],
                                      double (*restrict NML)[6], const double *restrict Wn)
{
    block_columns(Mx, NMX, NML, Wn, 1);
}

FKQ_GAIN_CLONES __attribute__((noinline))
static int lu_solve(double (*restrict Mx)[LU_W], double *restrict Wn)
{
    return lu_solve_w(Mx, Wn);
}

/* which structure of GRG value_matrix_structured may use (bplpo_refresh knows it, fkq_observer_gain tests it) */
enum { GRG_BLOCK_DIAGONAL = 1, GRG_SCALAR_BIAS = 2 };

static int grg_structure(const double GRG[36])
{
    int st = GRG_BLOCK_DIAGONAL | GRG_SCALAR_BIAS;
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) {
            if (GRG[6 * i + j + 3] != 0.0 || GRG[6 * (i + 3) + j] != 0.0) st &= ~GRG_BLOCK_DIAGONAL;
            if (i != j ? GRG[6 * (i + 3) + j + 3] != 0.0 : GRG[6 * (i + 3) + j + 3] != GRG[21]) st &= ~GRG_SCALAR_BIAS;
        }
    return st;
}

/* _value_matrix_structured(F_model^T, GRG, W, Sigma0, N, M, T) with W = diag(qg I, qb I) and
 * F_model = [[-[w x], -I], [0, 0]]: Sigma (6x6, symmetrised). */
FKQ_GAIN_CLONES
static int value_matrix_structured(const fkq_params *p, const fkq_workspace *w, const double omega[3],
                                   const double GRG[36], int structure, const double S0[36], double T,
                                   double Sigma[36])
{
    enum { L = 6, L2 = 12 };
    const int N = p->hybrid_intervals, M = p->hybrid_order;
    const double c = 0.5 * T / N;
    const double qg = gyro_noise_density(w, omega);   /* the rate part at the refresh's rate, like F */
    /* TM: the block system's constant columns (Np[:, l:] and Np[:, :l], columns 6 to 17 of Mx below);
     * NMX = -Nm[:, :l] and NML = Nm[:, l:], from which each block forms columns 0 to 5 */
    double TM[LU_N][LU_W], NMX[LU_N][L], NML[LU_N][L];
    /* GRG block-diagonal (each row touches the attitude or the bias block): M = 2 in closed form */
    const int closed = M == 2 && (structure & GRG_BLOCK_DIAGONAL);
    if (closed) pade2_closed_form(omega, GRG, qg, w->qb, c, w->pade[2], TM, NMX, NML);
    else pade_generic(w, omega, GRG, qg, c, M, TM, NMX, NML);
    const int scalar_bias = closed && (structure & GRG_SCALAR_BIAS);
    /* [Np_lam, -Nm_x + Nm_lam W] [W_{n-1}; -T_n] = Np_x with W = -V, V_N = S0. The unknowns in the order
     * [-T_n; W_{n-1}] (the columns of A swapped): for the short horizons of the estimators the matrix is
     * then close to [[-I, 0], [-S, I]], so the pivoting seldom swaps rows. With one interval (the default)
     * TM is the block system itself; with more, each block starts from a copy of it. */
    double Wn[36];
    FKQ_UNROLL
    for (int i = 0; i < 36; i++) Wn[i] = -S0[i];
    double Mx[LU_N][LU_W];
    for (int blk = 0; blk < N; blk++) {
        double (*A)[LU_W] = TM;
        if (N > 1) {
            memcpy(Mx, TM, sizeof Mx);
            A = Mx;
        }
        if (scalar_bias) block_columns_scalar_bias(A, NMX, NML, Wn);
        else block_columns_full(A, NMX, NML, Wn);
        if (lu_solve(A, Wn) != FKQ_OK) return FKQ_ERR_SINGULAR;
    }
    FKQ_UNROLL
    for (int i = 0; i < L; i++)
        FKQ_UNROLL
        for (int j = i; j < L; j++) Sigma[L * i + j] = Sigma[L * j + i] = (Wn[L * i + j] + Wn[L * j + i]) * -0.5;
    return FKQ_OK;
}

int fkq_observer_gain(const fkq_params *p, const fkq_workspace *w, const double omega_hat[3], int e,
                      const double *H, const double *rv, const double Sigma0[36], double T, double Sigma[36],
                      double *L)
{
    double GRG[36], HR[6 * FKQ_MAX_ROWS], S0[36];
    int blk[FKQ_MAX_ROWS];
    if (e < 1 || e > FKQ_MAX_ROWS) return FKQ_ERR_PARAM;
    for (int j = 0; j < e; j++) blk[j] = row_block(H + 6 * j);
    measurement_weights(e, H, rv, blk, GRG, HR);
    FKQ_UNROLL
    for (int i = 0; i < 6; i++)
        FKQ_UNROLL
        for (int j = i; j < 6; j++) S0[6 * i + j] = S0[6 * j + i] = 0.5 * (Sigma0[6 * i + j] + Sigma0[6 * j + i]);
    int st = value_matrix_structured(p, w, omega_hat, GRG, grg_structure(GRG), S0, T, Sigma);
    if (st != FKQ_OK) return st;
    /* L = Sigma HR, column by column over the block each row touches */
    for (int j = 0; j < e; j++) {
        if (blk[j] == 0) {
            gain_column(L, Sigma, HR, e, j, 0);
        } else if (blk[j] == 3) {
            gain_column(L, Sigma, HR, e, j, 3);
        } else {
            for (int i = 0; i < 6; i++) {
                double c = 0.0;
                for (int k = 0; k < 6; k++) c += Sigma[6 * i + k] * HR[e * k + j];
                L[e * i + j] = c;
            }
        }
    }
    return FKQ_OK;
}

/* ------------------------------------------------------------------------------------------ */
/* bplpo_quaternion.py                                                                         */
/* ------------------------------------------------------------------------------------------ */

static const int CHANNEL_ROWS[FKQ_N_CHANNELS] = {3, 1, 1, 3};

/* QuaternionBplpo._channel_rows' noise density of a channel at a refresh */
static double channel_rc(const fkq_workspace *w, const fkq_state *s, int channel)
{
    if (channel == FKQ_ACCEL) return w->r_accel_ref;
    /* the noise density of the last sample: a disturbed field's larger noise enters Sigma too */
    if (channel == FKQ_MAG) return s->mag_r > 0 ? s->mag_r : w->r_mag;
    if (channel == FKQ_COURSE) return s->gps.course_r > 0 ? s->gps.course_r : w->r_course;
    return w->r_rest;
}

/* QuaternionBplpo._refresh. The rows of the channels (_channel_rows) are not stacked into an H as
 * lq.observer_gain takes them (fkq_observer_gain does that, for the tests); each channel adds its part of
 * GRG = H^T Rv^-1 H and forms its gain columns L = Sigma H^T Rv^-1 from its block in closed form: the
 * accelerometer's rows [[h x], 0] give (|h|^2 I - h h^T) / r on the attitude block and the columns
 * (h x Sigma[i, 0:3]) / r; a heading row [d^T, 0] (d = NED down in body axes) d d^T / r and Sigma[:, 0:3] d / r;
 * the rest rows [0, I] I / r on the bias block and Sigma[:, 3:6] / r. The same sums as the stacked H's to
 * round-off (tests/estimators/test_quaternion_c.py against numpy). No channel: GRG = 0 (the reference's
 * zero-weight dummy row). */
static int bplpo_refresh(const fkq_params *p, const fkq_workspace *w, fkq_state *s, int active)
{
    double T = s->horizon > 0 ? s->horizon : (s->dt_gyro > 0 ? s->dt_gyro : 1e-3);
    double GRG[36], Sigma[36], rc[FKQ_N_CHANNELS], h[3] = {0.0, 0.0, 0.0}, d[3] = {0.0, 0.0, 0.0};
    for (int i = 0; i < 36; i++) GRG[i] = 0.0;
    for (int c = 0; c < FKQ_N_CHANNELS; c++) rc[c] = active & (1 << c) ? channel_rc(w, s, c) : 1.0;
    if (active & (1 << FKQ_ACCEL)) {
        accel_prediction(s->q, h);
        const double inv = 1.0 / rc[FKQ_ACCEL], n2 = h[0] * h[0] + h[1] * h[1] + h[2] * h[2];
        for (int i = 0; i < 3; i++)
            for (int j = 0; j < 3; j++) GRG[6 * i + j] += ((i == j ? n2 : 0.0) - h[i] * h[j]) * inv;
    }
    if (active & ((1 << FKQ_MAG) | (1 << FKQ_COURSE))) down_in_body(s->q, d);
    for (int c = FKQ_MAG; c <= FKQ_COURSE; c++) {
        if (!(active & (1 << c))) continue;
        const double inv = 1.0 / rc[c];
        for (int i = 0; i < 3; i++)
            for (int j = 0; j < 3; j++) GRG[6 * i + j] += d[i] * inv * d[j];
    }
    if (active & (1 << FKQ_REST)) {
        const double inv = 1.0 / rc[FKQ_REST];
        for (int i = 3; i < 6; i++) GRG[7 * i] += inv;
    }
    /* s->P is symmetric (every refresh stores a symmetric Sigma; _initialize and reset_down_variance write
     * symmetric ones), so it goes in as it is, without fkq_observer_gain's symmetrisation */
    /* GRG as built here: block-diagonal, its bias block the rest channel's I / r or 0 */
    int st = value_matrix_structured(p, w, s->omega_hat, GRG, GRG_BLOCK_DIAGONAL | GRG_SCALAR_BIAS, s->P, T, Sigma);
    if (st == FKQ_OK) {
        /* a non-finite Sigma (an overflow from an extreme input) is refused like a singular system */
        /* x * 0 is 0 for a finite x and NaN for inf or NaN: four independent sums of them (a cheap test) */
        double z[4] = {0.0, 0.0, 0.0, 0.0};
        for (int i = 0; i < 36; i += 4)
            for (int k = 0; k < 4; k++) z[k] += Sigma[i + k] * 0.0;
        if ((z[0] + z[1]) + (z[2] + z[3]) != 0.0) st = FKQ_ERR_SINGULAR;
    }
    if (st != FKQ_OK) {
        /* _refresh: nothing changes (gains, Sigma, the channels in use, the horizon), so the next sample tries
         * again over the longer horizon; counted (the plugin's gain.singular and its warning) */
        s->gain_singular++;
        return st;
    }
    s->active = active;
    s->steps = 0;
    s->horizon = 0.0;
    memcpy(s->P, Sigma, sizeof Sigma);   /* symmetric as value_matrix_structured returns it */
    s->refreshes++;
    s->gains = active;
    double R_ref[9];
    quat_matrix(s->q, R_ref);
    for (int c = 0; c < FKQ_N_CHANNELS; c++) {
        if (!(active & (1 << c))) continue;
        fkq_gain *g = &s->gain[c];
        const double inv = 1.0 / rc[c];
        for (int i = 0; i < 6; i++) {
            const double *si = Sigma + 6 * i;
            double *l = g->L + CHANNEL_ROWS[c] * i;
            if (c == FKQ_ACCEL) {
                l[0] = (h[1] * si[2] - h[2] * si[1]) * inv;
                l[1] = (h[2] * si[0] - h[0] * si[2]) * inv;
                l[2] = (h[0] * si[1] - h[1] * si[0]) * inv;
            } else if (c == FKQ_REST) {
                l[0] = si[3] * inv;
                l[1] = si[4] * inv;
                l[2] = si[5] * inv;
            } else {
                l[0] = (si[0] * d[0] + si[1] * d[1] + si[2] * d[2]) * inv;
            }
        }
        g->Rc = rc[c];
        memcpy(g->R_ref, R_ref, sizeof R_ref);
    }
    return FKQ_OK;
}

/* dx = scale diag(M, M) L_ref (M^T nu), M = R_now^T R_ref, for a gain of e = 1 or 3 columns (a compile-time
 * constant where it is called, so the small loops unroll); a heading residual (e = 1) is a scalar, not turned */
FKQ_INLINE void bplpo_gain_step(const fkq_gain *g, const int e, const double q[4], const double *nu, double scale,
                                double dx[6])
{
    double R[9], Mx[9], u[3], v[6];
    quat_matrix(q, R);
    /* M = R_now^T R_ref: reference body axes -> current body axes */
    FKQ_UNROLL
    for (int i = 0; i < 3; i++)
        FKQ_UNROLL
        for (int j = 0; j < 3; j++)
            Mx[3 * i + j] = R[i] * g->R_ref[j] + R[3 + i] * g->R_ref[3 + j] + R[6 + i] * g->R_ref[6 + j];
    if (e == 1) {
        u[0] = nu[0];
    } else {
        FKQ_UNROLL
        for (int j = 0; j < 3; j++) u[j] = Mx[j] * nu[0] + Mx[3 + j] * nu[1] + Mx[6 + j] * nu[2];
    }
    FKQ_UNROLL
    for (int i = 0; i < 6; i++) {
        double c = 0.0;
        FKQ_UNROLL
        for (int k = 0; k < e; k++) c += g->L[e * i + k] * u[k];
        v[i] = c;
    }
    FKQ_UNROLL
    for (int h = 0; h < 2; h++)
        FKQ_UNROLL
        for (int i = 0; i < 3; i++)
            dx[3 * h + i] = scale * (Mx[3 * i] * v[3 * h] + Mx[3 * i + 1] * v[3 * h + 1] + Mx[3 * i + 2] * v[3 * h + 2]);
}

/* QuaternionBplpo.correct: the gain of the last refresh carried along with the body rotation */
static int bplpo_correct(const fkq_params *p, const fkq_workspace *w, fkq_state *s, int channel,
                         const double *nu, double r, double dt_meas, int keep, double dx[6])
{
    if (!(s->gains & (1 << channel))) {
        int st = bplpo_refresh(p, w, s, s->active | (1 << channel));
        if (st != FKQ_OK) {
            /* no gain for this channel (the refresh was refused and counted): no correction */
            for (int i = 0; i < 6; i++) dx[i] = 0.0;
            return st;
        }
    }
    const double scale = dt_meas * s->gain[channel].Rc / r;
    if (channel == FKQ_MAG || channel == FKQ_COURSE) bplpo_gain_step(&s->gain[channel], 1, s->q, nu, scale, dx);
    else bplpo_gain_step(&s->gain[channel], 3, s->q, nu, scale, dx);
    if ((channel == FKQ_MAG || channel == FKQ_COURSE) && nu[0] != 0.0) {
        /* held_measurement_factor: the continuous correction integrated over the fix interval */
        double d[3];
        down_in_body(s->q, d);
        const double a = (d[0] * dx[0] + d[1] * dx[1] + d[2] * dx[2]) / nu[0];
        const double f = a <= 1e-9 ? 1.0 : -expm1(-a) / a;
        for (int i = 0; i < 6; i++) dx[i] *= f;
    }
    if (keep != KEEP_NONE) project_correction(dx, 1, s->q, keep);
    return FKQ_OK;
}

/* ------------------------------------------------------------------------------------------ */
/* QuaternionEstimator: the two estimators' hooks, and the handlers                            */
/* ------------------------------------------------------------------------------------------ */

static void ba_predict(const fkq_params *p, fkq_state *s, const rot_step *st, double dt);

static void predict(const fkq_params *p, const fkq_workspace *w, fkq_state *s, const rot_step *st, double dt)
{
    if (p->estimator == FKQ_MEKF) {
        mekf_predict(w, s, st, dt);
        if (s->ba_active) ba_predict(p, s, st, dt);
    } else {
        s->steps++;
        s->horizon += dt;
    }
}

/* Mekf.start_accel_bias */
static void ba_start(const fkq_params *p, fkq_state *s)
{
    s->ba_active = 1;
    for (int i = 0; i < 18; i++) s->Pba[i] = 0.0;
    for (int i = 0; i < 9; i++) s->Pbb[i] = i % 4 == 0 ? p->accel_bias_sigma0 * p->accel_bias_sigma0 : 0.0;
}

/* Mekf.predict's accelerometer-bias blocks: Pba <- Phi Pba (the bias does not enter the attitude's
 * dynamics), Pbb + qa dt */
static void ba_predict(const fkq_params *p, fkq_state *s, const rot_step *st, double dt)
{
    double Ptt[9], Ptb[9], top[9];
    transition(st, dt, Ptt, Ptb);
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) {
            double c = 0.0;
            for (int k = 0; k < 3; k++) c += Ptt[3 * i + k] * s->Pba[3 * k + j] + Ptb[3 * i + k] * s->Pba[3 * (3 + k) + j];
            top[3 * i + j] = c;
        }
    memcpy(s->Pba, top, sizeof top);
    const double qa = p->accel_bias_noise * p->accel_bias_noise * dt;
    for (int i = 0; i < 3; i++) s->Pbb[4 * i] += qa;
}

/* Mekf.reset_heading_variance's accelerometer-bias part: the cross covariance loses the down direction */
static void ba_reset_down(fkq_state *s)
{
    double d[3];
    down_in_body(s->q, d);
    for (int j = 0; j < 3; j++) {
        const double c = d[0] * s->Pba[j] + d[1] * s->Pba[3 + j] + d[2] * s->Pba[6 + j];
        for (int i = 0; i < 3; i++) s->Pba[3 * i + j] -= d[i] * c;
    }
}

/* Mekf._correct_augmented: the update on the 9-state covariance [[P, Pba], [Pba^T, Pbb]] for
 * H = [H6, Ha] (Ha NULL: 0), dense (only while the accelerometer bias is estimated); dx (9,) */
static void mekf_correct_aug(fkq_state *s, int m, const double *Hb, int off, const double *Ha, int consider,
                             const double *nu, double r, double dt_meas, int keep, double dx[9])
{
    double P9[81], H9[27], PHt[27], S[9], Si[9], K[27], KS[27];
    for (int i = 0; i < 6; i++)
        for (int j = 0; j < 6; j++) P9[9 * i + j] = s->P[6 * i + j];
    for (int i = 0; i < 6; i++)
        for (int j = 0; j < 3; j++) P9[9 * i + 6 + j] = P9[9 * (6 + j) + i] = s->Pba[3 * i + j];
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) P9[9 * (6 + i) + 6 + j] = s->Pbb[3 * i + j];
    for (int i = 0; i < 27; i++) H9[i] = 0.0;
    for (int j = 0; j < m; j++)
        for (int k = 0; k < 3; k++) {
            H9[9 * j + off + k] = Hb[3 * j + k];
            if (Ha) H9[9 * j + 6 + k] = Ha[3 * j + k];
        }
    for (int i = 0; i < 9; i++)   /* PHt (9, m) */
        for (int j = 0; j < m; j++) {
            double c = 0.0;
            for (int k = 0; k < 9; k++) c += P9[9 * i + k] * H9[9 * j + k];
            PHt[m * i + j] = c;
        }
    for (int i = 0; i < m; i++)
        for (int j = 0; j < m; j++) {
            double c = 0.0;
            for (int k = 0; k < 9; k++) c += H9[9 * i + k] * PHt[m * k + j];
            S[m * i + j] = c;
        }
    for (int i = 0; i < m; i++) S[(m + 1) * i] += r / dt_meas;
    inv_small(m, S, Si);
    for (int i = 0; i < 9; i++)   /* K = PHt Si (9, m) */
        for (int j = 0; j < m; j++) {
            double c = 0.0;
            for (int k = 0; k < m; k++) c += PHt[m * i + k] * Si[m * k + j];
            K[m * i + j] = c;
        }
    if (keep != KEEP_NONE) project_correction(K, m, s->q, keep);
    if (consider)   /* the bias's uncertainty enters, the bias is not corrected (a Schmidt update) */
        for (int i = 6 * m; i < 9 * m; i++) K[i] = 0.0;
    for (int i = 0; i < 9; i++)   /* K S (9, m) */
        for (int j = 0; j < m; j++) {
            double c = 0.0;
            for (int k = 0; k < m; k++) c += K[m * i + k] * S[m * k + j];
            KS[m * i + j] = c;
        }
    /* P - K PHt^T - PHt K^T + K S K^T, symmetrised */
    double out[81];
    for (int i = 0; i < 9; i++)
        for (int j = 0; j < 9; j++) {
            double kph = 0.0, kph_t = 0.0, ksk = 0.0;
            for (int k = 0; k < m; k++) {
                kph += K[m * i + k] * PHt[m * j + k];
                kph_t += K[m * j + k] * PHt[m * i + k];
                ksk += KS[m * i + k] * K[m * j + k];
            }
            out[9 * i + j] = P9[9 * i + j] - kph - kph_t + ksk;
        }
    for (int i = 0; i < 9; i++)
        for (int j = 0; j < 9; j++) P9[9 * i + j] = 0.5 * (out[9 * i + j] + out[9 * j + i]);
    for (int i = 0; i < 6; i++)
        for (int j = 0; j < 6; j++) s->P[6 * i + j] = P9[9 * i + j];
    for (int i = 0; i < 6; i++)
        for (int j = 0; j < 3; j++) s->Pba[3 * i + j] = P9[9 * i + 6 + j];
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) s->Pbb[3 * i + j] = P9[9 * (6 + i) + 6 + j];
    for (int i = 0; i < 9; i++) {
        double c = 0.0;
        for (int k = 0; k < m; k++) c += K[m * i + k] * nu[k];
        dx[i] = c;
    }
}

/* the rows of a channel (m, Hb at off) */
FKQ_INLINE int channel_m(int channel)
{
    return channel == FKQ_MAG || channel == FKQ_COURSE ? 1 : 3;
}

/* correct with the accelerometer-bias rows Ha (m, 3; NULL: 0): while the bias is estimated (mekf) the update
 * runs on the 9 states, and the bias's part of the correction is applied here (the caller applies dx (6,),
 * as apply_correction does with the first six of Mekf's dx (9,)) */
static int correct_ba(const fkq_params *p, const fkq_workspace *w, fkq_state *s, int channel, const double *Hb,
                      int off, const double *Ha, int consider, const double *nu, double r, double dt_meas, int keep,
                      double dx[6]);

/* correct(channel, H, nu, r, dt_meas, keep), H given as its non-zero 3-column block Hb at off */
static int correct(const fkq_params *p, const fkq_workspace *w, fkq_state *s, int channel, const double *Hb,
                   int off, const double *nu, double r, double dt_meas, int keep, double dx[6])
{
    if (s->ba_active) return correct_ba(p, w, s, channel, Hb, off, NULL, 0, nu, r, dt_meas, keep, dx);
    if (p->estimator == FKQ_MEKF) {
        (void)off;
        mekf_correct(s, channel, Hb, nu, r, dt_meas, keep, dx);
        return FKQ_OK;
    }
    return bplpo_correct(p, w, s, channel, nu, r, dt_meas, keep, dx);
}

static int correct_ba(const fkq_params *p, const fkq_workspace *w, fkq_state *s, int channel, const double *Hb,
                      int off, const double *Ha, int consider, const double *nu, double r, double dt_meas, int keep,
                      double dx[6])
{
    if (!s->ba_active) return correct(p, w, s, channel, Hb, off, nu, r, dt_meas, keep, dx);
    double dx9[9];
    mekf_correct_aug(s, channel_m(channel), Hb, off, Ha, consider, nu, r, dt_meas, keep, dx9);
    memcpy(dx, dx9, 6 * sizeof(double));
    for (int i = 0; i < 3; i++) s->ba[i] += dx9[6 + i];
    return FKQ_OK;
}

/* accel_bias_jacobian: (I - y y^T) / norm */
static void accel_bias_jacobian(const double y[3], double norm, double Ha[9])
{
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) Ha[3 * i + j] = ((i == j ? 1.0 : 0.0) - y[i] * y[j]) / norm;
}

static int mag_available(const fkq_params *p, const fkq_state *s, double t)
{
    return s->heading_initialized && (t - s->t_mag_used) <= p->mag_timeout;
}

/* _course_available */
static int course_available(const fkq_params *p, const fkq_state *s, double t)
{
    return s->heading_initialized && (t - s->gps.t_course_used) <= p->gps_timeout;
}

/* _at_rest: the rest detector; with a GPS, only while a fresh fix says the vehicle stands (a car driving
   straight at a constant speed passes the inertial test) */
static int at_rest(const fkq_params *p, const fkq_state *s, double t)
{
    if (s->gps.seen && !gps_standing(&s->gps, t, p)) return 0;
    return rest_at_rest(&s->rest, t, p);
}

/* on_availability (bplpo only): refresh when the channels in use change or after gain_refresh_steps */
static void on_availability(const fkq_params *p, const fkq_workspace *w, fkq_state *s, int active)
{
    if (p->estimator != FKQ_BPLPO) return;
    /* a refused refresh is counted in s->gain_singular (reported by the plugin as gain.singular, warned once),
     * the same as one refused inside bplpo_correct */
    if (active != s->active || s->steps >= p->gain_refresh_steps) (void)bplpo_refresh(p, w, s, active);
}

/* _interval */
static double interval(const fkq_state *s, double t, double t_prev)
{
    double dt = !isnan(t_prev) ? t - t_prev : NAN;
    if (!(dt > 0)) dt = s->dt_gyro > 0 ? s->dt_gyro : 0.01;
    return fk_fmin(dt, 1.0);
}

/* fkq_gyro's body, inlined into fkq_drive (FKQ_DRIVE_CLONES) */
FKQ_INLINE int gyro_handler(const fkq_params *p, const fkq_workspace *w, fkq_state *s, double t,
                            const double g[3], long counts[FKQ_N_COUNTS])
{
    const double dt = isnan(s->t_gyro) ? 0.0 : t - s->t_gyro;
    if (dt < 0) {
        counts[FKQ_C_GYRO_OUT_OF_ORDER]++;
        return 0;
    }
    s->t_gyro = t;
    const double prev_dt = s->dt_gyro;   /* NaN before the second sample: no gap */
    if (dt > 0) s->dt_gyro = dt;
    rest_update_gyro(&s->rest, t, g, dt, p, w, s->b, rest_rate_limit(p, s->P));
    if (!s->have_q) return 0;
    double w_prev[3];
    memcpy(w_prev, s->omega_hat, sizeof w_prev);
    for (int i = 0; i < 3; i++) s->omega_hat[i] = g[i] - s->b[i];
    if (dt > 0) {
        /* an unmeasured stretch (gyro_gap_noise): the mean of the rates at its ends; the variance of what the
         * rate did in between added after the prediction */
        const int gap = p->gyro_gap_noise > 0 && dt > FKQ_GAP_FACTOR * prev_dt;
        double w_step[3];
        for (int i = 0; i < 3; i++) w_step[i] = gap ? 0.5 * (w_prev[i] + s->omega_hat[i]) : s->omega_hat[i];
        rot_step st;
        rot_step_init(w_step, dt, &st);
        propagate(s->q, &st);
        /* the low-passed specific force is fixed in the navigation frame: turn it with the body */
        if (s->have_accel_lp) {
            rotate_into_new_body(s->accel_lp, &st);
            if (!isnan(s->gps.t_fix)) rotate_into_new_body(s->centripetal_lp, &st);
        }
        if (s->f_time > 0) rotate_into_new_body(s->f_sum, &st);
        predict(p, w, s, &st, dt);
        if (gap) {
            counts[FKQ_C_GYRO_GAP]++;
            const double add = p->gyro_gap_noise * p->gyro_gap_noise * dt * dt * dt / 12.0;
            for (int i = 0; i < 3; i++) s->P[7 * i] += add;
        }
    }
    const int rest = at_rest(p, s, t);
    const int active = (!s->accel_gated ? 1 << FKQ_ACCEL : 0)
                       | (mag_available(p, s, t) ? 1 << FKQ_MAG : 0)
                       | (course_available(p, s, t) ? 1 << FKQ_COURSE : 0)
                       | (rest ? 1 << FKQ_REST : 0);
    on_availability(p, w, s, active);
    if (rest && dt > 0) {
        /* at rest the gyro measures its bias: omega_m = b + n */
        double nu[3], dx[6];
        for (int i = 0; i < 3; i++) nu[i] = g[i] - s->b[i];
        correct(p, w, s, FKQ_REST, I3, 3, nu, p->rest_gyro_noise * p->rest_gyro_noise, dt, KEEP_NONE, dx);
        apply_correction(s, dx);
    }
    return 1;
}

int fkq_gyro(const fkq_params *p, const fkq_workspace *w, fkq_state *s, double t, const double g[3],
             long counts[FKQ_N_COUNTS])
{
    return gyro_handler(p, w, s, t, g, counts);
}

/* _initialize */
static void initialize(const fkq_params *p, fkq_state *s, const double f[3])
{
    double d[3];
    tilt_from_accel(f, s->q);
    s->have_q = 1;
    down_in_body(s->q, d);
    const double tilt = (5 * FKQ_DEG) * (5 * FKQ_DEG);
    const double head = FKQ_PI * FKQ_PI - tilt;
    for (int i = 0; i < 36; i++) s->P[i] = 0.0;
    /* tilt known to a few degrees from one sample; heading unknown until the first magnetometer sample */
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) s->P[6 * i + j] = (i == j ? tilt : 0.0) + d[i] * d[j] * head;
    for (int i = 3; i < 6; i++) s->P[7 * i] = p->gyro_bias_sigma0 * p->gyro_bias_sigma0;
}

/* fkq_accel's body, inlined into fkq_drive (FKQ_DRIVE_CLONES) */
FKQ_INLINE void accel_handler(const fkq_params *p, const fkq_workspace *w, fkq_state *s, double t,
                              const double f[3], long counts[FKQ_N_COUNTS])
{
    const double dt = interval(s, t, s->t_accel);
    s->t_accel = t;
    rest_update_accel(&s->rest, t, f, dt, p, w);
    /* |f| < 1e-9, compared squared (no square root) */
    if (f[0] * f[0] + f[1] * f[1] + f[2] * f[2] < 1e-18) {
        counts[FKQ_C_ACCEL_ZERO]++;
        return;
    }
    if (!s->have_q) {
        initialize(p, s, f);
        return;
    }
    double fb[3];
    if (s->ba_active) {   /* the bias estimate removed at the source, as the gyro's (omega_hat) */
        for (int i = 0; i < 3; i++) fb[i] = f[i] - s->ba[i];
        f = fb;
    }
    /* every sample enters the low-pass: dropping the large ones would bias its mean; it runs while GPS
     * fixes arrive too, so that it is current when an outage begins */
    const double a_lp = p->accel_filter_time <= 0 ? 1.0 : fk_fmin(dt * w->inv_accel_filter_time, 1.0);
    if (!s->have_accel_lp || p->accel_filter_time <= 0) {
        memcpy(s->accel_lp, f, sizeof s->accel_lp);
        s->have_accel_lp = 1;
    } else {
        for (int i = 0; i < 3; i++) s->accel_lp[i] = s->accel_lp[i] + a_lp * (f[i] - s->accel_lp[i]);
    }
    /* after a valid fix: the speed along body x dead-reckoned from a_x = f_x - ba_x - g h_x, its sigma grown by
     * the along-track acceleration's sigma from the covariance (added linearly: correlated over an outage),
     * and the centripetal (omega x v) and along-track accelerations through the same low-pass */
    const int fixed = !isnan(s->gps.t_fix);
    if (fixed) {
        double h[3];
        accel_prediction(s->q, h);
        const double ax = f[0] - p->gravity * h[0];
        s->speed += ax * dt;
        s->speed_sigma += sqrt(fk_fmax(along_track_variance(p, s, h), 0.0)) * dt;
        s->along_lp += a_lp * (ax - s->along_lp);
        const double c[3] = {0.0, s->omega_hat[2] * s->speed, -s->omega_hat[1] * s->speed};
        for (int i = 0; i < 3; i++) s->centripetal_lp[i] = s->centripetal_lp[i] + a_lp * (c[i] - s->centripetal_lp[i]);
    }
    if (s->heading_initialized && gps_fresh(&s->gps, t, p)) {
        /* with GPS the tilt is updated at each fix from the interval means (gps_tilt), whose dynamic
         * acceleration the velocity difference gives exactly, not per sample */
        for (int i = 0; i < 3; i++) s->f_sum[i] = s->f_sum[i] + f[i] * dt;
        s->f_time += dt;
        s->accel_gated = 0;
        return;
    }
    /* in an outage the turn's centripetal acceleration (gyro rate times the dead-reckoned speed) is removed;
     * what its speed's error and the along-track acceleration leave is its noise (outage_noise_density) */
    double lpc[3];
    const double *lp = s->accel_lp;
    if (fixed) {
        for (int i = 0; i < 3; i++) lpc[i] = s->accel_lp[i] - s->centripetal_lp[i];
        lp = lpc;
    }
    const double ln = sqrt(lp[0] * lp[0] + lp[1] * lp[1] + lp[2] * lp[2]);
    if (fabs(ln - p->gravity) > p->accel_gate || ln < 1e-9) {
        /* a sustained acceleration that the low-pass does not remove: no tilt update */
        s->accel_gated = 1;
        counts[FKQ_C_ACCEL_GATED]++;
        return;
    }
    s->accel_gated = 0;
    double y[3], h[3], nu[3], Hb[9], dx[6];
    const double iln = 1.0 / ln;
    for (int i = 0; i < 3; i++) y[i] = lp[i] * iln;
    accel_prediction(s->q, h);
    const double c = h[0] * y[0] + h[1] * y[1] + h[2] * y[2];
    /* the angle acos(c) is only an output: computed where a row is written (innovation_norm NaN until then) */
    s->innovation_cos = fk_fmax(-1.0, fk_fmin(1.0, c));
    s->innovation_norm = NAN;
    for (int i = 0; i < 3; i++) nu[i] = y[i] - h[i];
    accel_jacobian(s->q, Hb);
    double r = accel_noise_density_w(ln, p, w);
    if (fixed) {   /* outage_noise_density */
        const double rate = hypot(s->omega_hat[1], s->omega_hat[2]), e = rate * s->speed_sigma;
        r += (e * e + s->along_lp * s->along_lp) / (p->gravity * p->gravity) * p->accel_filter_time;
    }
    double Ha[9];
    if (s->ba_active) accel_bias_jacobian(y, ln, Ha);
    /* in an outage the dynamic acceleration is unknown, and a long turn's centripetal acceleration is fixed in
     * the body like a bias: the bias is only considered here, learnt from the per-fix gravity (gps_tilt) */
    correct_ba(p, w, s, FKQ_ACCEL, Hb, 0, s->ba_active ? Ha : NULL, s->ba_active, nu,
               r, dt, KEEP_TILT, dx);
    apply_correction(s, dx);
}

void fkq_accel(const fkq_params *p, const fkq_workspace *w, fkq_state *s, double t, const double f[3],
               long counts[FKQ_N_COUNTS])
{
    accel_handler(p, w, s, t, f, counts);
}

/* fkq_mag's body, inlined into fkq_drive (FKQ_DRIVE_CLONES) */
FKQ_INLINE void mag_handler(const fkq_params *p, const fkq_workspace *w, fkq_state *s, double t,
                            const double m[3], long counts[FKQ_N_COUNTS])
{
    const double dt = interval(s, t, s->t_mag);
    s->t_mag = t;
    if (!s->have_q) return;
    double R[9], v[3];
    quat_matrix(s->q, R);
    for (int i = 0; i < 3; i++) v[i] = R[3 * i] * m[0] + R[3 * i + 1] * m[1] + R[3 * i + 2] * m[2];
    /* a field in uT: the squares neither overflow nor underflow (the reference's hypot guards against that) */
    const double h2 = v[0] * v[0] + v[1] * v[1];
    const double hor = sqrt(h2);
    const double norm = sqrt(h2 + v[2] * v[2]);
    if (norm < 1e-9 || hor < 1e-3 * norm) {
        counts[FKQ_C_MAG_DEGENERATE]++;
        return;
    }
    const double *wh = s->omega_hat;
    const double rate = sqrt(wh[0] * wh[0] + wh[1] * wh[1] + wh[2] * wh[2]);
    const double r = mag_update(&s->mag, norm, fk_atan2(v[2], hor), dt, rate, p, w);
    s->mag_r = r;
    const double nu = fk_remainder_2pi(p->declination - fk_atan2(v[1], v[0]));
    s->mag_innovation = nu;
    s->t_mag_used = t;
    if (!s->heading_initialized) {
        /* the innovation is exactly the rotation about NED down that aligns the field: apply it */
        rotate_about_down(s->q, nu);
        s->heading_initialized = 1;
        reset_down_variance(s->P, s->q, r / dt);
        return;
    }
    double d[3], dx[6];
    down_in_body(s->q, d);
    correct(p, w, s, FKQ_MAG, d, 0, &nu, r, dt, KEEP_DOWN, dx);
    apply_correction(s, dx);
}

void fkq_mag(const fkq_params *p, const fkq_workspace *w, fkq_state *s, double t, const double m[3],
             long counts[FKQ_N_COUNTS])
{
    mag_handler(p, w, s, t, m, counts);
}

/* heading aid (course or computed heading) of body x: the first fix sets the heading, later ones correct it */
static void heading_fix(const fkq_params *p, const fkq_workspace *w, fkq_state *s, int channel, double nu,
                        double r, double dt, double first_var)
{
    if (!s->heading_initialized) {
        rotate_about_down(s->q, nu);
        s->heading_initialized = 1;
        reset_down_variance(s->P, s->q, first_var);
        if (s->ba_active) ba_reset_down(s);
        return;
    }
    double d[3], dx[6];
    down_in_body(s->q, d);
    correct(p, w, s, channel, d, 0, &nu, r, dt, KEEP_DOWN, dx);
    apply_correction(s, dx);
}

/* _on_heading */
void fkq_heading(const fkq_params *p, const fkq_workspace *w, fkq_state *s, double t,
                 const double h[FKQ_HEADING_WIDTH], long counts[FKQ_N_COUNTS])
{
    (void)counts;
    for (int i = 0; i < FKQ_HEADING_WIDTH; i++)
        if (!isfinite(h[i])) return;   /* as fkq_drive: an outage, not counted */
    const double heading = h[0], valid = h[1];
    const double dt = interval(s, t, s->t_heading);
    s->t_heading = t;
    if (valid < 0.5 || !s->have_q) return;
    const double nu = remainder(heading - body_x_heading(s->q), 2.0 * FKQ_PI);
    s->t_mag_used = t;
    const double r = p->mag_noise * p->mag_noise;
    heading_fix(p, w, s, FKQ_MAG, nu, r, dt, r / dt);
}

/* level_to_gravity: q rotated so that its predicted gravity direction is y = f_mean - R(q)^T a_nav, normalised,
 * by fixed-point steps q <- q exp(angle(h, y) (y x h) / |y x h|), each followed by the rotation about NED down
 * that restores the heading of body x; returns |y| */
static double level_to_gravity(double q[4], const double f_mean[3], const double a_nav[3])
{
    double ln = 0.0;
    const double psi = body_x_heading(q);
    for (int it = 0; it < FKQ_LEVEL_MAX_ITERATIONS; it++) {
        double R[9], y[3], h[3], e[4], out[4];
        quat_matrix(q, R);
        for (int i = 0; i < 3; i++) y[i] = f_mean[i] - (R[i] * a_nav[0] + R[3 + i] * a_nav[1] + R[6 + i] * a_nav[2]);
        ln = sqrt(y[0] * y[0] + y[1] * y[1] + y[2] * y[2]);
        if (ln < 1e-9) break;
        for (int i = 0; i < 3; i++) y[i] = y[i] / ln;
        accel_prediction(q, h);
        const double cx = y[1] * h[2] - y[2] * h[1], cy = y[2] * h[0] - y[0] * h[2], cz = y[0] * h[1] - y[1] * h[0];
        const double sn = sqrt(cx * cx + cy * cy + cz * cz);
        const double angle = atan2(sn, h[0] * y[0] + h[1] * y[1] + h[2] * y[2]);
        if (sn < 1e-300 || angle < 1e-12) break;
        const double k = angle / sn;
        quat_exp(k * cx, k * cy, k * cz, e);
        quat_mul(q, e, out);
        quat_unit(out);
        memcpy(q, out, sizeof out);
        /* the heading of body x stays (the course set it) */
        rotate_about_down(q, remainder(psi - body_x_heading(q), 2.0 * FKQ_PI));
    }
    return ln;
}

/* reset_tilt_variance: the attitude variance about the two horizontal axes set to var, their correlations
 * removed (T P T^T with T = diag(d d^T, I), plus var (I - d d^T)); with the accelerometer bias, the tilt rows
 * of Pba go too */
static void reset_tilt_variance(fkq_state *s, double var)
{
    double d[3], A[9], add[9];
    down_in_body(s->q, d);
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) {
            A[3 * i + j] = d[i] * d[j];
            add[3 * i + j] = var * ((i == j ? 1.0 : 0.0) - d[i] * d[j]);
        }
    reproject_attitude(s->P, A, add);
    if (s->ba_active)
        for (int j = 0; j < 3; j++) {
            const double c = d[0] * s->Pba[j] + d[1] * s->Pba[3 + j] + d[2] * s->Pba[6 + j];
            for (int i = 0; i < 3; i++) s->Pba[3 * i + j] = d[i] * c;
        }
}

/* _gps_tilt: the mean specific force over a fix interval of T s minus the mean acceleration is gravity */
static void gps_tilt(const fkq_params *p, const fkq_workspace *w, fkq_state *s, const double a_nav[3],
                     const double f_mean[3], double T, long counts[FKQ_N_COUNTS])
{
    double R[9], y[3], h[3], nu[3], Hb[9], dx[6];
    if (!s->tilt_leveled) {
        /* the first gravity measured with the vehicle's acceleration removed sets the tilt (the first
         * accelerometer sample's tilt holds a moving vehicle's acceleration) */
        double q[4], h0[3], h1[3];
        memcpy(q, s->q, sizeof q);
        const double l0 = level_to_gravity(q, f_mean, a_nav);
        if (fabs(l0 - p->gravity) > p->accel_gate || l0 < 1e-9) {
            s->accel_gated = 1;
            counts[FKQ_C_ACCEL_GATED]++;
            return;
        }
        accel_prediction(s->q, h0);
        accel_prediction(q, h1);
        s->innovation_norm = acos(fmax(-1.0, fmin(1.0, h0[0] * h1[0] + h0[1] * h1[1] + h0[2] * h1[2])));
        memcpy(s->q, q, sizeof q);
        s->tilt_leveled = 1;
        reset_tilt_variance(s, gps_tilt_noise_density(T, p) / T);
        return;
    }
    quat_matrix(s->q, R);
    for (int i = 0; i < 3; i++) y[i] = f_mean[i] - (R[i] * a_nav[0] + R[3 + i] * a_nav[1] + R[6 + i] * a_nav[2]);
    const double ln = sqrt(y[0] * y[0] + y[1] * y[1] + y[2] * y[2]);
    if (fabs(ln - p->gravity) > p->accel_gate || ln < 1e-9) {
        s->accel_gated = 1;
        counts[FKQ_C_ACCEL_GATED]++;
        return;
    }
    for (int i = 0; i < 3; i++) y[i] = y[i] / ln;
    accel_prediction(s->q, h);
    const double c = h[0] * y[0] + h[1] * y[1] + h[2] * y[2];
    s->innovation_norm = acos(fmax(-1.0, fmin(1.0, c)));
    for (int i = 0; i < 3; i++) nu[i] = y[i] - h[i];
    accel_jacobian(s->q, Hb);
    double Ha[9];
    if (s->ba_active) accel_bias_jacobian(y, ln, Ha);
    correct_ba(p, w, s, FKQ_ACCEL, Hb, 0, s->ba_active ? Ha : NULL, 0, nu, gps_tilt_noise_density(T, p), T,
               KEEP_TILT, dx);
    apply_correction(s, dx);
}

/* gps_usable: speed, vn, ve and valid finite (GPS_REQUIRED) */
FKQ_INLINE int gps_usable(const double g[FKQ_GPS_WIDTH])
{
    return isfinite(g[1]) && isfinite(g[2]) && isfinite(g[3]) && isfinite(g[5]);
}

/* _on_gps */
void fkq_gps(const fkq_params *p, const fkq_workspace *w, fkq_state *s, double t, const double g[FKQ_GPS_WIDTH],
             long counts[FKQ_N_COUNTS])
{
    if (!gps_usable(g)) return;   /* as fkq_drive: an outage, not counted */
    const double course = g[0], speed = g[1], valid = g[5];
    fkq_gps_aid *a = &s->gps;
    a->seen = 1;
    /* a vehicle: its GPS velocity makes the accelerometer bias observable (accel_bias_sigma0) */
    if (!s->ba_active && p->accel_bias_sigma0 > 0) ba_start(p, s);
    if (valid < 0.5) return;
    const double dt = interval(s, t, a->t_fix);
    double v_prev[3];
    memcpy(v_prev, a->velocity, sizeof v_prev);
    const double t_prev = a->t_fix;
    const int fresh = gps_fresh(a, t, p);
    a->t_fix = t;
    a->speed = speed;
    memcpy(a->velocity, g + 2, sizeof a->velocity);
    /* the speed along body x restarts from the fix: reversing (the velocity behind body x) is negative */
    s->speed = speed;
    s->speed_sigma = p->gps_velocity_noise;
    if (s->have_q && s->heading_initialized) {
        const double psi = body_x_heading(s->q);
        if (g[2] * cos(psi) + g[3] * sin(psi) < 0.0) s->speed = -speed;
    }
    if (fresh && s->have_q && s->f_time > 0.5 * (t - t_prev)) {
        double a_nav[3], f_mean[3];
        for (int i = 0; i < 3; i++) {
            a_nav[i] = (a->velocity[i] - v_prev[i]) / (t - t_prev);
            f_mean[i] = s->f_sum[i] / s->f_time;
        }
        if (!isfinite(a_nav[2])) a_nav[2] = 0.0;   /* gps_acceleration: vd unknown, along gravity */
        gps_tilt(p, w, s, a_nav, f_mean, s->f_time, counts);
    }
    s->f_sum[0] = s->f_sum[1] = s->f_sum[2] = 0.0;
    s->f_time = 0.0;
    if (!s->have_q || speed < p->gps_min_speed || speed <= 0 || !isfinite(course)) return;
    const double nu = remainder(course - course_prediction(s->q, s->omega_hat, speed, p), 2.0 * FKQ_PI);
    const double var = course_variance(speed, dt, p);
    if (s->heading_initialized) {
        /* course_gated: a reversing vehicle reports a course 180 deg off the heading of body x */
        const double hs = heading_sigma(s->P, s->q);
        const double lim = p->gps_course_gate * (hs * hs + var), back = FKQ_PI - fabs(nu);
        if (nu * nu > lim && back * back <= lim) {
            counts[FKQ_C_COURSE_REJECTED]++;
            return;
        }
    }
    a->t_course_used = t;
    a->course_r = var * dt;
    heading_fix(p, w, s, FKQ_COURSE, nu, var * dt, dt, var);
}

/* rotations.wrap_pi: pi - mod(pi - a, 2 pi) with numpy's floor modulo */
static double wrap_pi(double a)
{
    const double two_pi = 2.0 * FKQ_PI;
    const double x = FKQ_PI - a;
    /* fmod is exact, and x itself for 0 <= x < 2 pi (an atan2's angle): the call only outside */
    double r = x >= 0.0 && x < two_pi ? x : fmod(x, two_pi);
    if (r != 0.0) {
        if (r < 0.0) r += two_pi;
    } else {
        r = 0.0;
    }
    return FKQ_PI - r;
}

/* quat_to_euler of an output row's q (a[3..6], w >= 0) into a[0..2]: roll, pitch, heading */
FKQ_INLINE void row_euler(double *a)
{
    const double *q = a + 3;
    /* quat_to_euler normalises first */
    const double k = inv_norm(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
    const double w = q[0] * k, x = q[1] * k, y = q[2] * k, z = q[3] * k;
    a[0] = fk_atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y));
    a[1] = fk_asin(fk_fmax(-1.0, fk_fmin(1.0, 2 * (w * y - x * z))));
    a[2] = wrap_pi(fk_atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)));
}

/* _emit and _chunks: the output row of the last gyro sample, all but its angles and sigmas when late: the
 * Euler angles (attitude[0..2]) and, when innovation_norm is pending (NaN: an accelerometer update), status[5]
 * holds the cosine innovation_cos; the bias sigmas (bias[3..5]) and the heading sigma (status[7]) hold their
 * variances, clamped at 0; rows_finish computes them. Returns 1 when status[5] is such a cosine. */
FKQ_INLINE int emit_row(const fkq_params *p, const fkq_state *s, int has_mag, const fkq_out *o, long k, const int late)
{
    const double t = s->t_gyro;
    int cosine = 0;
    if (o->t) o->t[k] = t;
    if (o->attitude) {
        double *a = o->attitude + FKQ_ATTITUDE * k;
        const double sg = s->q[0] < 0 ? -1.0 : 1.0;
        for (int i = 0; i < 4; i++) a[3 + i] = sg * s->q[i];
        if (!late) row_euler(a);
    }
    if (o->bias) {
        double *b = o->bias + FKQ_BIAS * k;
        memcpy(b, s->b, 3 * sizeof(double));
        for (int i = 0; i < 3; i++) {
            const double v = fk_fmax(s->P[7 * (3 + i)], 0.0);
            b[3 + i] = late ? v : sqrt(v);
        }
    }
    if (o->status) {
        double *r = o->status + FKQ_STATUS * k;
        r[0] = at_rest(p, s, t);
        r[1] = s->accel_gated;
        r[2] = s->mag.trust;
        r[3] = has_mag && mag_available(p, s, t);
        r[4] = course_available(p, s, t);
        if (!isnan(s->innovation_norm)) r[5] = s->innovation_norm;
        else if (late) { r[5] = s->innovation_cos; cosine = 1; }
        else r[5] = fk_acos(s->innovation_cos);
        r[6] = s->mag_innovation;
        const double hv = heading_variance(s->P, s->q);
        r[7] = late ? hv : sqrt(hv);
    }
    return cosine;
}

void fkq_row(const fkq_params *p, const fkq_state *s, int has_mag, const fkq_out *o, long k)
{
    (void)emit_row(p, s, has_mag, o, k, 0);
}

/* The angles of a block of rows, after the rows: each row's three Euler angles and acos of a pending
 * innovation cosine (and the square roots of its bias and heading variances, the sigmas) are output only (nothing in the filter reads them back), and their chains of a division,
 * a square root and a polynomial each, computed row by row inside the filter's loop, cost more than their
 * arithmetic (about a tenth of mekf's time on BROAD 02; benchmarks/callgrind_quaternion.py counts the same
 * instructions either way). Written after the rows of a block, the rows are independent and four go
 * through the same operations side by side, in lanes of the vector extension: each lane is the same IEEE
 * operations as row_euler and fk_acos (the same bits: tests/estimators/test_mekf_c_updates.py compares the
 * block path with fkq_row's per-row one, and the -DFKQ_SCALAR build, which takes row_euler for every row); a
 * lane off the fast path's domain (a quaternion's norm off 1 by 1e-6 or more, a zero or non-finite argument,
 * a heading the wrap would move) takes the scalar functions, which handle it. */
enum { ROWS_BLOCK = 64 };

#if (defined(__GNUC__) || defined(__clang__)) && !defined(FKQ_SCALAR)
/* four lanes (one AVX register in the AVX2 clone, two SSE2 ones in the baseline), passed by address or in
 * macros (GCC notes an ABI change for such vectors passed by value, though these functions are inlined) */
typedef double fkv4 __attribute__((vector_size(32)));
typedef long long fkm4 __attribute__((vector_size(32)));   /* a lane mask: all ones or zero */
#define V4_IS(cmp) ((fkm4)(cmp))
#define v4_1(a) ((fkv4){(a), (a), (a), (a)})
#define V4_SIGN ((fkm4){-0x7fffffffffffffffLL - 1, -0x7fffffffffffffffLL - 1, -0x7fffffffffffffffLL - 1, \
                        -0x7fffffffffffffffLL - 1})   /* the sign bit alone */
#define v4_sel(m, a, b) ((fkv4)(((fkm4)(a) & (m)) | ((fkm4)(b) & ~(m))))
#define v4_abs(a) ((fkv4)((fkm4)(a) & ~V4_SIGN))

/* atan_core, lane by lane */
FKQ_INLINE void v4_atan_core(const fkv4 *up, fkv4 *out)
{
    const fkv4 u = *up;
    const fkv4 s = u * u;
    const fkv4 s2 = s * s, s4 = s2 * s2, s8 = s4 * s4;
    const fkv4 q0 = v4_1(-3.33333333333331899248e-1) + v4_1(1.99999999999518141405e-1) * s;
    const fkv4 q1 = v4_1(-1.42857142800440266609e-1) + v4_1(1.11111107767594476053e-1) * s;
    const fkv4 q2 = v4_1(-9.09089758541469540179e-2) + v4_1(7.69205743998845676677e-2) * s;
    const fkv4 q3 = v4_1(-6.66307522958664922485e-2) + v4_1(5.84769632316560699509e-2) * s;
    const fkv4 q4 = v4_1(-5.03849989453699450307e-2) + v4_1(3.80455489285658373572e-2) * s;
    const fkv4 q5 = v4_1(-1.78877799256644657637e-2);
    const fkv4 p = (q0 + q1 * s2) + (q2 + q3 * s2) * s4 + (q4 + q5 * s2) * s8;
    *out = u + u * s * p;
}

/* fk_atan2, lane by lane: both of its reductions computed and chosen per lane (one division); *off marks the
 * lanes fk_atan2 hands to libm */
FKQ_INLINE void v4_atan2(const fkv4 *yp, const fkv4 *xp, fkm4 *off, fkv4 *out)
{
    const fkv4 y = *yp, x = *xp;
    const fkv4 ax = v4_abs(x), ay = v4_abs(y);
    const fkm4 swap = V4_IS(ay > ax);
    const fkv4 num = v4_sel(swap, ax, ay), den = v4_sel(swap, ay, ax);
    *off |= ~(V4_IS(den > v4_1(0.0)) & V4_IS(den <= v4_1(1.7976931348623157e308)));
    const fkm4 big = V4_IS(num > v4_1(0.41421356237309503) * den);
    const fkv4 u = v4_sel(big, num - den, num) / v4_sel(big, num + den, den);
    fkv4 a;
    v4_atan_core(&u, &a);
    fkv4 r = v4_sel(big, v4_1(FKQ_PI / 4) + (a + v4_1(3.061616997868383e-17)), a);
    r = v4_sel(swap, v4_1(FKQ_PI / 2) - (r - v4_1(6.123233995736766e-17)), r);
    r = v4_sel(V4_IS(x < v4_1(0.0)), v4_1(FKQ_PI) - (r - v4_1(1.2246467991473532e-16)), r);
    *out = (fkv4)((fkm4)r ^ ((fkm4)y & V4_SIGN));   /* signbit(y) ? -r : r */
}

/* sqrt((1 - x) (1 + x)), lane by lane: fk_asin's and fk_acos's cosine of x in [-1, 1] */
FKQ_INLINE void v4_cosine_of(const fkv4 *xp, fkv4 *out)
{
    const fkv4 x = *xp, c = (v4_1(1.0) - x) * (v4_1(1.0) + x);
    FKQ_UNROLL
    for (int l = 0; l < 4; l++) (*out)[l] = sqrt(c[l]);
}

/* row_euler of the four rows at a (rows of FKQ_ATTITUDE), lane by lane */
FKQ_INLINE void v4_row_euler(double *a)
{
    fkv4 w, x, y, z;
    FKQ_UNROLL
    for (int l = 0; l < 4; l++) {
        const double *q = a + FKQ_ATTITUDE * l + 3;
        w[l] = q[0];
        x[l] = q[1];
        y[l] = q[2];
        z[l] = q[3];
    }
    const fkv4 one = v4_1(1.0), two = v4_1(2.0);
    /* inv_norm's series (its domain |n - 1| < 1e-6; a NaN is outside too) */
    const fkv4 e = (w * w + x * x + y * y + z * z) - one;
    fkm4 off = ~V4_IS(v4_abs(e) < v4_1(1e-6));
    const fkv4 k = one - e * (v4_1(0.5) - v4_1(0.375) * e);
    const fkv4 W = w * k, X = x * k, Y = y * k, Z = z * k;
    fkv4 roll, pitch, psi, ry = two * (W * X + Y * Z), rx = one - two * (X * X + Y * Y);
    v4_atan2(&ry, &rx, &off, &roll);
    /* fk_fmax(-1, fk_fmin(1, s)) of a finite s */
    fkv4 sp = two * (W * Y - X * Z);
    sp = v4_sel(V4_IS(one < sp), one, sp);
    sp = v4_sel(V4_IS(-one > sp), -one, sp);
    fkv4 cp;
    v4_cosine_of(&sp, &cp);
    v4_atan2(&sp, &cp, &off, &pitch);   /* fk_asin */
    const fkv4 hy = two * (W * Z + X * Y), hx = one - two * (Y * Y + Z * Z);
    v4_atan2(&hy, &hx, &off, &psi);
    /* wrap_pi: pi - (pi - a) where 0 <= pi - a < 2 pi (fmod's range) */
    const fkv4 wr = v4_1(FKQ_PI) - psi;
    off |= ~(V4_IS(wr >= v4_1(0.0)) & V4_IS(wr < v4_1(2.0 * FKQ_PI)));
    const fkv4 heading = v4_1(FKQ_PI) - wr;
    FKQ_UNROLL
    for (int l = 0; l < 4; l++) {
        double *r = a + FKQ_ATTITUDE * l;
        if (off[l]) {
            row_euler(r);
        } else {
            r[0] = roll[l];
            r[1] = pitch[l];
            r[2] = heading[l];
        }
    }
}
/* the square roots of four rows' bias variances (b[0..2] of each row of FKQ_BIAS at b), three registers */
FKQ_INLINE void v4_bias_sigmas(double *b)
{
    fkv4 v[3];
    FKQ_UNROLL
    for (int j = 0; j < 12; j++) v[j / 4][j % 4] = b[FKQ_BIAS * (j / 3) + j % 3];
    FKQ_UNROLL
    for (int j = 0; j < 12; j++) v[j / 4][j % 4] = sqrt(v[j / 4][j % 4]);
    FKQ_UNROLL
    for (int j = 0; j < 12; j++) b[FKQ_BIAS * (j / 3) + j % 3] = v[j / 4][j % 4];
}

/* the square roots of four rows' heading variances (r[0] of each row of FKQ_STATUS at r) */
FKQ_INLINE void v4_heading_sigmas(double *r)
{
    fkv4 v;
    FKQ_UNROLL
    for (int l = 0; l < 4; l++) v[l] = r[FKQ_STATUS * l];
    FKQ_UNROLL
    for (int l = 0; l < 4; l++) v[l] = sqrt(v[l]);
    FKQ_UNROLL
    for (int l = 0; l < 4; l++) r[FKQ_STATUS * l] = v[l];
}
#define FKQ_ROWS_V4 1
#endif

/* the angles of rows from..to - 1 written late by emit_row, one row at a time; bit i of cosines: row from +
 * i's status[5] is a cosine (to - from <= ROWS_BLOCK) */
static void rows_finish_scalar(const fkq_out *o, long from, long to, unsigned long long cosines)
{
    for (long k = from; k < to; k++) {
        if (o->attitude) row_euler(o->attitude + FKQ_ATTITUDE * k);
        if (o->bias) {
            double *b = o->bias + FKQ_BIAS * k + 3;
            for (int i = 0; i < 3; i++) b[i] = sqrt(b[i]);
        }
        if (o->status) {
            double *r = o->status + FKQ_STATUS * k;
            if (cosines >> (k - from) & 1) r[5] = fk_acos(r[5]);
            r[7] = sqrt(r[7]);
        }
    }
}

#if defined(FKQ_ROWS_V4) && defined(FKQ_DISPATCH_AVX2) && defined(__GNUC__) && defined(__x86_64__)
/* four rows at a time in AVX2's 4-lane registers, the CPU asked at run time (the libgcc check that
 * FKQ_GAIN_CLONES's ifunc uses too). Without AVX2 the 4-lane vectors are split into SSE2 pairs whose lane
 * moves cost more than they save (a baseline build of this function made mekf on BROAD 02 8 % slower than
 * with the angles computed in the rows), so the rows take row_euler there. */
__attribute__((target("avx2"))) static void rows_finish_avx2(const fkq_out *o, long from, long to,
                                                              unsigned long long cosines)
{
    long k = from;
    for (; k + 4 <= to; k += 4) {
        if (o->attitude) v4_row_euler(o->attitude + FKQ_ATTITUDE * k);
        if (o->bias) v4_bias_sigmas(o->bias + FKQ_BIAS * k + 3);
        if (o->status) v4_heading_sigmas(o->status + FKQ_STATUS * k + 7);
        const unsigned cs = (unsigned)(cosines >> (k - from)) & 15u;
        if (cs) {
            double *r = o->status + FKQ_STATUS * k + 5;
            /* the four rows' status[5], the lanes without a cosine set to 1 (whose angle is not used) */
            const fkv4 v = {r[0], r[FKQ_STATUS], r[2 * FKQ_STATUS], r[3 * FKQ_STATUS]};
            const fkm4 is = {-(long long)(cs & 1), -(long long)(cs >> 1 & 1), -(long long)(cs >> 2 & 1),
                             -(long long)(cs >> 3 & 1)};
            const fkv4 c = v4_sel(is, v, v4_1(1.0));
            fkm4 off = V4_IS(c != c);   /* none: c is in [-1, 1] */
            fkv4 sn, angle;
            v4_cosine_of(&c, &sn);
            v4_atan2(&sn, &c, &off, &angle);   /* fk_acos */
            FKQ_UNROLL
            for (int l = 0; l < 4; l++)
                if (cs >> l & 1) r[FKQ_STATUS * l] = off[l] ? fk_acos(c[l]) : angle[l];
        }
    }
    rows_finish_scalar(o, k, to, k - from < 64 ? cosines >> (k - from) : 0);
}

static void rows_finish(const fkq_out *o, long from, long to, unsigned long long cosines)
{
    if (__builtin_cpu_supports("avx2")) rows_finish_avx2(o, from, to, cosines);
    else rows_finish_scalar(o, from, to, cosines);
}
#else
#define rows_finish rows_finish_scalar
#endif

/* ------------------------------------------------------------------------------------------ */
/* the driver: QuaternionEstimator.process                                                     */
/* ------------------------------------------------------------------------------------------ */

FKQ_INLINE int all_finite(const double *v, int n)
{
    for (int i = 0; i < n; i++)
        if (!isfinite(v[i])) return 0;
    return 1;
}

/* an outage's NaN gps or heading record is no fault of the data: not counted (-1) */
static const int nan_count[FKQ_N_PORTS] = {FKQ_C_NAN_GYRO, FKQ_C_NAN_ACCEL, FKQ_C_NAN_MAG, -1, -1};
static const int port_width[FKQ_N_PORTS] = {3, 3, 3, FKQ_GPS_WIDTH, FKQ_HEADING_WIDTH};

/* One event of the driver (the body of QuaternionEstimator.process's loop): the pending gyro sample's row
 * first when this event is later, then the sample's handler. */
/* the rows of fkq_drive written since the last rows_finish: from done to out - 1 */
typedef struct drive_rows {
    long done;
    unsigned long long cosines;   /* bit i: row done + i's status[5] is a cosine (emit_row) */
} drive_rows;

FKQ_INLINE void drive_emit(const fkq_params *p, const fkq_state *s, int has_mag, const fkq_out *o, long *out,
                           drive_rows *rows)
{
    const long k = (*out)++;
    if (emit_row(p, s, has_mag, o, k, 1)) rows->cosines |= 1ull << (k - rows->done);
    if (*out - rows->done == ROWS_BLOCK) {
        rows_finish(o, rows->done, *out, rows->cosines);
        rows->done = *out;
        rows->cosines = 0;
    }
}

FKQ_INLINE void drive_event(const fkq_params *p, const fkq_workspace *w, fkq_state *s, int port, double t,
                            const double *v, int has_mag, const fkq_out *o, long *out, int *pending,
                            drive_rows *rows, long counts[FKQ_N_COUNTS])
{
    if (*pending && t > s->t_gyro) {
        drive_emit(p, s, has_mag, o, out, rows);
        *pending = 0;
    }
    if (port == FKQ_PORT_GPS ? !gps_usable(v) : !all_finite(v, port_width[port])) {
        if (nan_count[port] >= 0) counts[nan_count[port]]++;
        return;
    }
    switch (port) {
    case FKQ_PORT_GYRO: *pending = gyro_handler(p, w, s, t, v, counts) || *pending; break;
    case FKQ_PORT_ACCEL: accel_handler(p, w, s, t, v, counts); break;
    case FKQ_PORT_MAG: mag_handler(p, w, s, t, v, counts); break;
    case FKQ_PORT_GPS: fkq_gps(p, w, s, t, v, counts); break;
    default: fkq_heading(p, w, s, t, v, counts); break;
    }
}

/* Whether every stream's times are sorted (non-decreasing; NaN is not), as the merge needs them */
static int sorted(const fkq_stream streams[FKQ_N_PORTS], const int *live, int n_live)
{
    for (int k = 0; k < n_live; k++) {
        const fkq_stream *a = &streams[live[k]];
        for (long i = 1; i < a->n; i++)
            if (!(a->t[i] >= a->t[i - 1])) return 0;
    }
    return 1;
}

/* Whether the n_live streams share one strictly increasing time base (the same n and the same times, as an
 * IMU's gyro, accelerometer and magnetometer chunks of one source do): then the merge's order is sample by
 * sample, each in PRIORITY order, and needs no search. Equal times within a stream would interleave
 * differently (a tie goes to the earlier port), so they take the general merge. */
static int lock_step(const fkq_stream streams[FKQ_N_PORTS], const int *live, int n_live)
{
    const fkq_stream *a = &streams[live[0]];
    for (int k = 1; k < n_live; k++) {
        const fkq_stream *b = &streams[live[k]];
        if (b->n != a->n || (b->t != a->t && memcmp(b->t, a->t, (size_t)a->n * sizeof *a->t) != 0)) return 0;
    }
    for (long i = 1; i < a->n; i++)
        if (!(a->t[i] > a->t[i - 1])) return 0;
    return 1;
}

FKQ_DRIVE_CLONES
int fkq_drive(const fkq_params *p, const fkq_workspace *w, fkq_state *s, const fkq_stream streams[FKQ_N_PORTS],
              int has_mag, long n_events, const int *ev_port, const long *ev_row, const fkq_out *o, long *n_rows,
              long counts[FKQ_N_COUNTS])
{
    long pos[FKQ_N_PORTS] = {0, 0, 0, 0, 0}, total = 0, out = 0;
    int pending = 0;
    drive_rows rows = {0, 0};
    /* the ports with samples left, in PRIORITY order (a port leaves the list when it runs out) */
    int live[FKQ_N_PORTS], n_live = 0;
    for (int k = 0; k < FKQ_N_PORTS; k++) {
        total += streams[k].n;
        if (streams[k].n > 0) live[n_live++] = k;
    }
    if (!ev_port && !sorted(streams, live, n_live)) {
        *n_rows = 0;
        return FKQ_ERR_UNSORTED;
    }
    if (ev_port) {
        for (long ev = 0; ev < n_events; ev++) {
            const fkq_stream *st = &streams[ev_port[ev]];
            const long r = ev_row[ev];
            drive_event(p, w, s, ev_port[ev], st->t[r], st->v + r * st->stride, has_mag, o, &out, &pending, &rows, counts);
        }
    } else if (n_live > 0 && lock_step(streams, live, n_live)) {
        const long n = streams[live[0]].n;
        const double *t = streams[live[0]].t;
        const fkq_stream *sg = &streams[FKQ_PORT_GYRO], *sa = &streams[FKQ_PORT_ACCEL], *sm = &streams[FKQ_PORT_MAG];
        if (n_live >= 2 && n_live <= 3 && live[0] == FKQ_PORT_GYRO && live[1] == FKQ_PORT_ACCEL
            && (n_live == 2 || live[2] == FKQ_PORT_MAG)) {
            /* an IMU's 9D or 6D streams: the same loop with the ports known, so that each event's handler
             * is called directly */
            for (long i = 0; i < n; i++) {
                drive_event(p, w, s, FKQ_PORT_GYRO, t[i], sg->v + i * sg->stride, has_mag, o, &out, &pending, &rows, counts);
                drive_event(p, w, s, FKQ_PORT_ACCEL, t[i], sa->v + i * sa->stride, has_mag, o, &out, &pending, &rows, counts);
                if (n_live == 3)
                    drive_event(p, w, s, FKQ_PORT_MAG, t[i], sm->v + i * sm->stride, has_mag, o, &out, &pending, &rows, counts);
            }
        } else
        for (long i = 0; i < n; i++)
            for (int a = 0; a < n_live; a++) {
                const fkq_stream *st = &streams[live[a]];
                drive_event(p, w, s, live[a], t[i], st->v + i * st->stride, has_mag, o, &out, &pending, &rows, counts);
            }
    } else {
        for (long ev = 0; ev < total; ev++) {
            /* k-way merge of time-sorted streams: the earliest next sample, ties in PRIORITY order */
            int at = 0, port = live[0];
            double best = streams[port].t[pos[port]];
            for (int a = 1; a < n_live; a++) {
                const int k = live[a];
                const double tk = streams[k].t[pos[k]];
                if (tk < best) { best = tk; port = k; at = a; }
            }
            const long r = pos[port]++;
            if (pos[port] >= streams[port].n) {
                for (int a = at + 1; a < n_live; a++) live[a - 1] = live[a];
                n_live--;
            }
            const fkq_stream *st = &streams[port];
            drive_event(p, w, s, port, st->t[r], st->v + r * st->stride, has_mag, o, &out, &pending, &rows, counts);
        }
    }
    if (pending) drive_emit(p, s, has_mag, o, &out, &rows);
    rows_finish(o, rows.done, out, rows.cosines);
    *n_rows = out;
    return FKQ_OK;
}

/* ------------------------------------------------------------------------------------------ */
/* life cycle                                                                                  */
/* ------------------------------------------------------------------------------------------ */

void fkq_default_params(fkq_params *p)
{
    memset(p, 0, sizeof *p);
    p->estimator = FKQ_MEKF;
    p->gravity = 9.80665; /* fusionkit.units.STANDARD_GRAVITY */
    p->gyro_noise = 0.015;
    p->gyro_scale_noise = 0.002;
    p->gyro_bias_noise = 1e-4;
    p->gyro_bias_sigma0 = 0.5 * FKQ_DEG;
    p->accel_noise = 0.25;
    p->accel_filter_time = 2.0;
    p->accel_dynamic_time = 0.0;
    p->accel_gate = 1.5;
    p->mag_noise = 0.5;
    p->declination = 0.0;
    p->mag_disturbance_time = 3.0;
    p->mag_norm_threshold = 0.1;
    p->mag_dip_threshold = 10.0 * FKQ_DEG;
    p->mag_ref_time = 20.0;
    p->mag_current_time = 1.0;
    p->mag_new_field_time = 20.0;
    p->mag_new_field_min_rate = 20.0 * FKQ_DEG;
    p->mag_timeout = 1.0;
    p->gps_min_speed = 2.0;
    p->gps_velocity_noise = 0.1;
    p->gps_course_noise = 1.0 * FKQ_DEG;
    p->gps_lever_arm = 0.0;
    p->gps_timeout = 2.5;
    p->gps_course_gate = 25.0;
    p->accel_bias_sigma0 = 0.0;
    p->accel_bias_noise = 1e-4;
    p->rest_gyro_threshold = 2.0 * FKQ_DEG;
    p->rest_max_rate = 2.0 * FKQ_DEG;
    p->rest_accel_threshold = 0.5;
    p->rest_filter_time = 0.5;
    p->rest_min_time = 1.5;
    p->rest_gyro_noise = 0.003;
    p->gyro_gap_noise = 0.0;
    p->gps_velocity_correlation_time = 0.0;
    p->gain_refresh_steps = 8;
    p->hybrid_order = 2;
    p->hybrid_intervals = 1;
}

int fkq_check_params(const fkq_params *p, char *message, size_t size)
{
#define FKQ_REFUSE(...) do { if (message && size) snprintf(message, size, __VA_ARGS__); return FKQ_ERR_PARAM; } while (0)
    if (p->estimator != FKQ_MEKF && p->estimator != FKQ_BPLPO) FKQ_REFUSE("estimator must be 0 (mekf) or 1 (bplpo), got %d", p->estimator);
    if (!(p->gravity > 0)) FKQ_REFUSE("gravity must be > 0, got %g", p->gravity);
    if (!(p->gyro_scale_noise >= 0 && p->gyro_scale_noise < INFINITY))
        FKQ_REFUSE("gyro_scale_noise must be finite and >= 0, got %g", p->gyro_scale_noise);
    if (!(p->rest_filter_time > 0)) FKQ_REFUSE("rest_filter_time must be > 0, got %g", p->rest_filter_time);
    if (!(p->mag_noise > 0)) FKQ_REFUSE("mag_noise must be > 0, got %g", p->mag_noise);
    if (!(p->rest_gyro_noise > 0)) FKQ_REFUSE("rest_gyro_noise must be > 0, got %g", p->rest_gyro_noise);
    if (!(p->gyro_gap_noise >= 0 && isfinite(p->gyro_gap_noise)))
        FKQ_REFUSE("gyro_gap_noise must be finite and >= 0, got %g", p->gyro_gap_noise);
    if (!(p->gps_velocity_correlation_time >= 0 && isfinite(p->gps_velocity_correlation_time)))
        FKQ_REFUSE("gps_velocity_correlation_time must be finite and >= 0, got %g", p->gps_velocity_correlation_time);
    if (!(p->accel_noise > 0)) FKQ_REFUSE("accel_noise must be > 0, got %g", p->accel_noise);
    if (!(p->mag_norm_threshold > 0)) FKQ_REFUSE("mag_norm_threshold must be > 0, got %g", p->mag_norm_threshold);
    if (!(p->mag_dip_threshold > 0)) FKQ_REFUSE("mag_dip_threshold must be > 0, got %g", p->mag_dip_threshold);
    if (!(p->mag_ref_time > 0)) FKQ_REFUSE("mag_ref_time must be > 0, got %g", p->mag_ref_time);
    if (!(p->mag_current_time > 0)) FKQ_REFUSE("mag_current_time must be > 0, got %g", p->mag_current_time);
    if (!(p->mag_new_field_time > 0)) FKQ_REFUSE("mag_new_field_time must be > 0, got %g", p->mag_new_field_time);
    if (!(p->gps_course_gate > 0)) FKQ_REFUSE("gps_course_gate must be > 0, got %g", p->gps_course_gate);
    if (!(p->accel_bias_sigma0 >= 0)) FKQ_REFUSE("accel_bias_sigma0 must be >= 0, got %g", p->accel_bias_sigma0);
    if (!(p->accel_bias_noise >= 0)) FKQ_REFUSE("accel_bias_noise must be >= 0, got %g", p->accel_bias_noise);
    if (p->estimator == FKQ_BPLPO && p->accel_bias_sigma0 > 0)
        FKQ_REFUSE("accel_bias_sigma0 = %g: bplpo model quaternion does not estimate the accelerometer bias "
                   "(set it to 0, or use mekf)", p->accel_bias_sigma0);
    if (p->estimator == FKQ_BPLPO) {
        if (p->gain_refresh_steps < 1) FKQ_REFUSE("gain_refresh_steps must be >= 1, got %d", p->gain_refresh_steps);
        if (p->hybrid_order < 1 || p->hybrid_order > FKQ_MAX_M)
            FKQ_REFUSE("hybrid_order must be in 1..%d, got %d", FKQ_MAX_M, p->hybrid_order);
        if (p->hybrid_intervals < 1 || p->hybrid_intervals > FKQ_MAX_N)
            FKQ_REFUSE("hybrid_intervals must be in 1..%d, got %d", FKQ_MAX_N, p->hybrid_intervals);
    }
#undef FKQ_REFUSE
    if (message && size) message[0] = '\0';
    return FKQ_OK;
}

static unsigned long long factorial(int n)
{
    unsigned long long f = 1;
    for (int k = 2; k <= n; k++) f *= (unsigned long long)k;
    return f;
}

void fkq_init_workspace(const fkq_params *p, fkq_workspace *w)
{
    memset(w, 0, sizeof *w);
    const int M = p->hybrid_order < 1 ? 1 : (p->hybrid_order > FKQ_MAX_M ? FKQ_MAX_M : p->hybrid_order);
    /* c_k 2^k = (2M - k)! M! 2^k / ((2M)! k! (M - k)!), exact integers up to M = 8 */
    for (int k = 0; k <= M; k++)
        w->pade[k] = (double)(factorial(2 * M - k) * factorial(M) * (1ULL << k))
                     / (double)(factorial(2 * M) * factorial(k) * factorial(M - k));
    w->qg = p->gyro_noise * p->gyro_noise;
    w->qb = p->gyro_bias_noise * p->gyro_bias_noise;
    w->qk = p->gyro_scale_noise * p->gyro_scale_noise;
    w->r_accel_ref = accel_noise_density(p->gravity, p);
    /* the reciprocals of the per-sample path (a product in place of a division; 0 for a parameter that is
     * not usable, whose path is not taken) */
    w->inv_gravity = 1.0 / p->gravity;
    w->accel_a2 = (p->accel_noise / p->gravity) * (p->accel_noise / p->gravity);
    w->inv_accel_filter_time = p->accel_filter_time > 0 ? 1.0 / p->accel_filter_time : 0.0;
    w->inv_rest_filter_time = p->rest_filter_time > 0 ? 1.0 / p->rest_filter_time : 0.0;
    w->inv_mag_current_time = p->mag_current_time > 0 ? 1.0 / p->mag_current_time : 0.0;
    w->inv_mag_new_field_time = p->mag_new_field_time > 0 ? 1.0 / p->mag_new_field_time : 0.0;
    w->inv_mag_new_field_min_rate = p->mag_new_field_min_rate > 0 ? 1.0 / p->mag_new_field_min_rate : 0.0;
    w->inv_mag_norm_threshold = p->mag_norm_threshold > 0 ? 1.0 / p->mag_norm_threshold : 0.0;
    w->inv_mag_dip_threshold = p->mag_dip_threshold > 0 ? 1.0 / p->mag_dip_threshold : 0.0;
    w->r_mag = p->mag_noise * p->mag_noise;
    w->r_rest = p->rest_gyro_noise * p->rest_gyro_noise;
    w->r_course = p->gps_course_noise * p->gps_course_noise + 1e-6;
}

void fkq_init_state(fkq_state *s)
{
    memset(s, 0, sizeof *s);
    s->t_gyro = s->t_accel = s->t_mag = s->t_heading = NAN;
    s->t_mag_used = -INFINITY;
    s->dt_gyro = NAN;
    s->mag_r = NAN;
    s->rest.last_gyro_violation = s->rest.last_accel_violation = -INFINITY;
    s->mag.ref_norm = s->mag.ref_dip = s->mag.cur_norm = s->mag.cur_dip = NAN;
    s->gps.t_fix = NAN;
    s->gps.t_course_used = -INFINITY;
    s->gps.course_r = NAN;
    s->active = 0;
    s->gains = 0;
}

int fkq_mekf_correct(const double q[4], double P[36], int channel, const double *nu, double r, double dt,
                     double dx[6])
{
    static const fkq_state zero;
    fkq_state s = zero;
    double Hb[9];
    int keep;
    memcpy(s.q, q, sizeof s.q);
    memcpy(s.P, P, sizeof s.P);
    if (channel == FKQ_ACCEL) {
        accel_jacobian(q, Hb);
        keep = KEEP_TILT;
    } else if (channel == FKQ_MAG || channel == FKQ_COURSE) {
        down_in_body(q, Hb);
        keep = KEEP_DOWN;
    } else if (channel == FKQ_REST) {
        keep = KEEP_NONE;
    } else {
        return FKQ_ERR_PARAM;
    }
    mekf_correct(&s, channel, channel == FKQ_REST ? I3 : Hb, nu, r, dt, keep, dx);
    memcpy(P, s.P, sizeof s.P);
    return FKQ_OK;
}

double fkq_libm(int which, double a, double b)
{
    switch (which) {
    case 0: return fk_atan2(a, b);
    case 1: return fk_asin(a);
    case 2: return fk_acos(a);
    case 3: return fk_cos_dip(a);
    case 4: return fk_remainder_2pi(a);
    case 5:
    case 6: {
        double sh, ch;
        if (!(fabs(a) <= FKQ_SINCOS_SMALL)) return NAN;
        sincos_small(a, &sh, &ch);
        return which == 5 ? sh : ch;
    }
    case 7: return inv_norm(a);
    default: return NAN;
    }
}

size_t fkq_struct_size(int which)
{
    switch (which) {
    case 0: return sizeof(fkq_params);
    case 1: return sizeof(fkq_state);
    case 2: return sizeof(fkq_workspace);
    case 3: return sizeof(fkq_stream);
    case 4: return sizeof(fkq_out);
    default: return 0;
    }
}
