/* fusionkit/frames.py's convert_attitude and attitude_values in one pass per row, operation for operation as
 * numpy and scipy compute them (the same bits: tests/core/test_frames_c.py), for the 1 M rows of an hour's
 * optical reference. */
#include "frames.h"

#include <math.h>

#define FK_PI 3.14159265358979323846
#define FK_TWO_PI 6.28318530717958647692

/* rotations.quat_mul: the same products and sums in the same order */
static void qmul(const double p[4], const double q[4], double o[4])
{
    o[0] = p[0] * q[0] - p[1] * q[1] - p[2] * q[2] - p[3] * q[3];
    o[1] = p[0] * q[1] + p[1] * q[0] + p[2] * q[3] - p[3] * q[2];
    o[2] = p[0] * q[2] - p[1] * q[3] + p[2] * q[0] + p[3] * q[1];
    o[3] = p[0] * q[3] + p[1] * q[2] - p[2] * q[1] + p[3] * q[0];
}

/* rotations.quat_canonical: np.where(q[0] < 0, -q, q) */
static void canonical(double q[4])
{
    if (q[0] < 0.0)
        for (int i = 0; i < 4; i++) q[i] = -q[i];
}

void fk_convert_attitude(long n, const double *q, const double q_c[4], const double q_m_conj[4], double *out)
{
    for (long k = 0; k < n; k++) {
        double a[4], b[4], r[4];
        for (int i = 0; i < 4; i++) a[i] = q[4 * k + i];
        qmul(q_c, a, b);
        qmul(b, q_m_conj, r);
        canonical(r);
        for (int i = 0; i < 4; i++) out[4 * k + i] = r[i];
    }
}

/* rotations.wrap_pi as numpy computes it: pi - np.mod(pi - a, 2 pi); np.mod's fmod is a itself for |a| < 2 pi */
static double np_wrap_pi(double a)
{
    double x = FK_PI - a;
    double mod = (x > -FK_TWO_PI && x < FK_TWO_PI) ? x : fmod(x, FK_TWO_PI);
    if (mod != 0.0) {
        if (mod < 0.0) mod += FK_TWO_PI;
    } else {
        mod = 0.0;
    }
    return FK_PI - mod;
}

/* scipy's Rotation.from_quat(x, y, z, w).as_euler("ZYX") (Bernardes and Viollet 2022, scipy's compiled
 * backend: from_quat normalises, the angles wrapped into [-pi, pi] by one 2 pi), as roll, pitch, heading */
static void zyx_euler(double w, double x, double y, double z, double e[3])
{
    double nrm = sqrt(x * x + y * y + z * z + w * w);
    x /= nrm; y /= nrm; z /= nrm; w /= nrm;
    double a = w - y, b = x + z, c = y + w, d = z - x;
    double half_sum = atan2(b, a), half_diff = atan2(d, c);
    double mid = 2 * atan2(hypot(c, d), hypot(a, b));
    int case1 = fabs(mid) <= 1e-7, case2 = fabs(mid - FK_PI) <= 1e-7;
    double first, third;   /* about z, about x */
    if (!case1 && !case2) {
        first = half_sum + half_diff;
        third = half_sum - half_diff;
    } else {
        first = case1 ? 2 * half_sum : 2 * half_diff;
        third = 0.0;
    }
    mid -= FK_PI / 2;
    double ang[3] = {first, mid, third};
    for (int i = 0; i < 3; i++) {
        if (ang[i] < -FK_PI) ang[i] += FK_TWO_PI;
        else if (ang[i] > FK_PI) ang[i] -= FK_TWO_PI;
    }
    e[0] = ang[2];
    e[1] = ang[1];
    e[2] = np_wrap_pi(ang[0]);   /* quat_to_euler wraps the heading once more */
}

void fk_attitude_values(long n, const double *q, double *out)
{
    for (long k = 0; k < n; k++) {
        const double *r = q + 4 * k;
        double *o = out + 7 * k;
        int finite = 1;
        for (int i = 0; i < 4; i++) finite &= isfinite(r[i]) != 0;
        if (!finite) {
            for (int i = 0; i < 7; i++) o[i] = NAN;
            continue;
        }
        /* np.linalg.norm(q, axis=1): the squares summed in order, then sqrt */
        double s = -0.0;
        for (int i = 0; i < 4; i++) s += r[i] * r[i];
        double nrm = sqrt(s), qn[4];
        for (int i = 0; i < 4; i++) qn[i] = r[i] / nrm;
        canonical(qn);
        double ss = 0.0;
        int ok = 1;
        for (int i = 0; i < 4; i++) { ok &= isfinite(qn[i]) != 0; ss += qn[i] * qn[i]; }
        if (ok && ss > 0.0) {
            zyx_euler(qn[0], qn[1], qn[2], qn[3], o);
        } else {
            o[0] = o[1] = o[2] = NAN;
        }
        for (int i = 0; i < 4; i++) o[3 + i] = qn[i];
    }
}
