/*
 * fusionkit observer core (C99). See observer.h for the interface and the conventions.
 */
#include "observer.h"

#include <math.h>
#include <stdio.h>
#include <string.h>

#define FK_PI 3.14159265358979323846
#define FK_TWO_PI 6.28318530717958647692

/* the static versions of exported helpers (defined below; the exported fk_* wrappers are at the end) */
static double wrap_pi(double a);
static void normalize_euler(const double x[3], double out[3]);
static void euler_to_quat(const double x[3], double q[4]);
static void accel_roll_pitch(const double f[3], double *roll, double *pitch);
static void padded_gain(const fk_params *p, const fk_state *s, double out[12]);
static void measurement_vector(const fk_params *p, const double f[3], double heading, double y[4]);
static int measurement_size(const fk_params *p);
static int heading_row(const fk_params *p);
static int accel_rows(const fk_params *p);

/* small fixed-size helpers are inlined into the step's hot path */
#if defined(__GNUC__)
#define FK_INLINE static inline __attribute__((always_inline))
#else
#define FK_INLINE static inline
#endif

/* ------------------------------------------------------------------------------------------ */
/* small helpers                                                                               */
/* ------------------------------------------------------------------------------------------ */

/* ahrs.wrap_angle: the IEEE remainder (exact), then -pi mapped to pi */
FK_INLINE double wrap_pi(double a)
{
    /* remainder() returns an argument already in (-pi, pi] unchanged (exactly), so that common case
     * skips the library call (a large share of a step's time otherwise) */
    if (a > -FK_PI && a <= FK_PI) return a;
    double w = remainder(a, FK_TWO_PI);
    return (w <= -FK_PI) ? FK_PI : w;
}

/* x - x is +0 for every finite x and NaN for an infinity or NaN: one branch for the whole vector */
FK_INLINE int all_finite(const double *v, int n)
{
    double z = 0.0;
    for (int i = 0; i < n; i++) z += v[i] - v[i];
    return z == 0.0;
}

/* ahrs.normalize_euler: pitch back into [-pi/2, pi/2] through (phi + pi, pi - theta, psi + pi) */
FK_INLINE void normalize_euler(const double x[3], double out[3])
{
    double phi = x[0], theta = wrap_pi(x[1]), psi = x[2];
    if (theta > 0.5 * FK_PI) {
        theta = FK_PI - theta;
        phi += FK_PI;
        psi += FK_PI;
    } else if (theta < -0.5 * FK_PI) {
        theta = -FK_PI - theta;
        phi += FK_PI;
        psi += FK_PI;
    }
    out[0] = wrap_pi(phi);
    out[1] = theta;
    out[2] = wrap_pi(psi);
}

/* rotations.euler_to_quat */
FK_INLINE void euler_to_quat(const double x[3], double q[4])
{
    double cr = cos(0.5 * x[0]), sr = sin(0.5 * x[0]);
    double cp = cos(0.5 * x[1]), sp = sin(0.5 * x[1]);
    double cy = cos(0.5 * x[2]), sy = sin(0.5 * x[2]);
    q[0] = cr * cp * cy + sr * sp * sy;
    q[1] = sr * cp * cy - cr * sp * sy;
    q[2] = cr * sp * cy + sr * cp * sy;
    q[3] = cr * cp * sy - sr * sp * cy;
}

double fk_guarded_cos(double theta, double cos_min, int *engaged)
{
    double c = cos(theta);
    if (fabs(c) >= cos_min) {
        if (engaged) *engaged = 0;
        return c;
    }
    if (engaged) *engaged = 1;
    return (c >= 0.0) ? cos_min : -cos_min;
}

/* The sines and cosines of roll and pitch every model function needs: computed once per attitude
 * (three calls of sin/cos per function would be a large share of a step's time). ct is the guarded
 * cos pitch, ct_raw the plain one (the measurement model has no guard). */
typedef struct trig {
    double sp, cp, st, ct, ct_raw;
    int guard;
} trig;

FK_INLINE void set_guard(trig *t, double cos_min);

FK_INLINE void trig_of(const double x[3], double cos_min, trig *t)
{
    /* the angles in locals first: stores into *t could alias x, which would keep the compiler from
     * pairing each sin with its cos (one sincos call) */
    const double phi = x[0], theta = x[1];
    t->sp = sin(phi);
    t->cp = cos(phi);
    t->st = sin(theta);
    t->ct_raw = cos(theta);
    set_guard(t, cos_min);
}

/* the guarded cos pitch of a trig whose ct_raw is set */
FK_INLINE void set_guard(trig *t, double cos_min)
{
    if (fabs(t->ct_raw) >= cos_min) {
        t->ct = t->ct_raw;
        t->guard = 0;
    } else {
        t->ct = (t->ct_raw >= 0.0) ? cos_min : -cos_min;
        t->guard = 1;
    }
}

/* paper Eq. 4, with the guarded cos (ahrs.kinematics) */
FK_INLINE void kinematics_t(const trig *g, const double w[3], double f[3])
{
    double b = w[1] * g->sp + w[2] * g->cp;
    f[0] = w[0] + b * g->st / g->ct;
    f[1] = w[1] * g->cp - w[2] * g->sp;
    f[2] = b / g->ct;
}

FK_INLINE void kinematics_jacobian_t(const trig *g, const double w[3], double F[9])
{
    double a = w[1] * g->cp - w[2] * g->sp;
    double b = w[1] * g->sp + w[2] * g->cp;
    double ct = g->ct, st = g->st, ct2 = ct * ct;
    F[0] = a * st / ct; F[1] = b / ct2;      F[2] = 0.0;
    F[3] = -b;          F[4] = 0.0;          F[5] = 0.0;
    F[6] = a / ct;      F[7] = b * st / ct2; F[8] = 0.0;
}

/* B(x) with f = B(x) omega: the gyro noise enters through it (Gw = B) */
FK_INLINE void input_matrix_t(const trig *g, double B[9])
{
    double sp = g->sp, cp = g->cp, st = g->st, ct = g->ct;
    B[0] = 1.0; B[1] = sp * st / ct; B[2] = cp * st / ct;
    B[3] = 0.0; B[4] = cp;           B[5] = -sp;
    B[6] = 0.0; B[7] = sp / ct;      B[8] = cp / ct;
}

void fk_kinematics(const double x[3], const double w[3], double cos_min, double f[3])
{
    trig g;
    trig_of(x, cos_min, &g);
    kinematics_t(&g, w, f);
}

void fk_kinematics_jacobian(const double x[3], const double w[3], double cos_min, double F[9])
{
    trig g;
    trig_of(x, cos_min, &g);
    kinematics_jacobian_t(&g, w, F);
}

void fk_input_matrix(const double x[3], double cos_min, double B[9])
{
    trig g;
    trig_of(x, cos_min, &g);
    input_matrix_t(&g, B);
}

/* ahrs.accel_roll_pitch and tilt_heading.roll_pitch_from_specific_force: f = -g_body at rest =
 * [g s_theta, -g c_theta s_phi, -g c_theta c_phi]. hypot, not sqrt(f_y^2 + f_z^2): against a 200-bit
 * value hypot is correctly rounded on 99.7 % of BROAD's samples (sqrt of the sum 85 %), and it neither
 * underflows nor overflows (sqrt's pitch is 1e-2 rad off at |f| ~ 1e-160 and 1.6 rad at 1e160) */
FK_INLINE void accel_roll_pitch(const double f[3], double *roll, double *pitch)
{
    *roll = atan2(-f[1], -f[2]);
    *pitch = atan2(f[0], hypot(f[1], f[2]));
}

/* ------------------------------------------------------------------------------------------ */
/* dense LU with partial pivoting                                                              */
/* ------------------------------------------------------------------------------------------ */

int fk_lu_solve(int n, double *A, int nrhs, double *B, int *piv)
{
    for (int k = 0; k < n; k++) {
        int p = k;
        double best = fabs(A[k * n + k]);
        for (int i = k + 1; i < n; i++) {
            double v = fabs(A[i * n + k]);
            if (v > best) { best = v; p = i; }
        }
        if (!(best > 0.0) || !isfinite(best)) return FK_ERR_SINGULAR;
        piv[k] = p;
        if (p != k) {
            for (int j = 0; j < n; j++) { double t = A[k * n + j]; A[k * n + j] = A[p * n + j]; A[p * n + j] = t; }
            for (int j = 0; j < nrhs; j++) { double t = B[k * nrhs + j]; B[k * nrhs + j] = B[p * nrhs + j]; B[p * nrhs + j] = t; }
        }
        double inv = 1.0 / A[k * n + k];
        for (int i = k + 1; i < n; i++) {
            double m = A[i * n + k] * inv;
            if (m == 0.0) continue;   /* the KKT matrices are sparse: skip empty rows */
            A[i * n + k] = m;
            double *ai = A + i * n, *ak = A + k * n;
            for (int j = k + 1; j < n; j++) ai[j] -= m * ak[j];
            for (int j = 0; j < nrhs; j++) B[i * nrhs + j] -= m * B[k * nrhs + j];
        }
    }
    for (int i = n - 1; i >= 0; i--) {
        for (int j = 0; j < nrhs; j++) {
            double s = B[i * nrhs + j];
            for (int k = i + 1; k < n; k++) s -= A[i * n + k] * B[k * nrhs + j];
            B[i * nrhs + j] = s / A[i * n + i];
        }
    }
    return all_finite(B, n * nrhs) ? FK_OK : FK_ERR_SINGULAR;
}

/* ------------------------------------------------------------------------------------------ */
/* hybrid functions (fusionkit.math.hybrid)                                                    */
/* ------------------------------------------------------------------------------------------ */

/* P (n x n, n = N M): E = h/2 [[1,1,0..],[-1/3,0,1/3,..],...] on the diagonal blocks, h e1 e1^T above.
 * (PAPER ERROR 1: the paper prints E with h instead of h/2.) */
void fk_integration_matrix(int N, int M, double tf, double *P)
{
    int n = N * M;
    double h = tf / N;
    memset(P, 0, sizeof(double) * (size_t)n * (size_t)n);
    for (int b = 0; b < N; b++) {
        double *E = P + (size_t)(b * M) * n + b * M;
        E[0] = 0.5 * h;
        if (M > 1) E[1] = 0.5 * h;
        for (int m = 1; m < M; m++) {
            E[m * n + (m - 1)] = -0.5 * h / (2 * m + 1);
            if (m + 1 < M) E[m * n + (m + 1)] = 0.5 * h / (2 * m + 1);
        }
        for (int c = b + 1; c < N; c++) P[(size_t)(b * M) * n + c * M] = h;
    }
}

/* diagonal of L_M = blockdiag(T), T = (tf/N) diag(1, 1/3, ..., 1/(2M-1)) */
void fk_gram_diagonal(int N, int M, double tf, double *d)
{
    for (int b = 0; b < N; b++)
        for (int m = 0; m < M; m++) d[b * M + m] = (tf / N) / (2.0 * m + 1.0);
}

/* ------------------------------------------------------------------------------------------ */
/* observer gain: dual LQ problem by hybrid functions (fusionkit.math.lq.observer_gain)        */
/* ------------------------------------------------------------------------------------------ */

/*
 * Dual problem z' = Fd z + G u on [0, T] with Fd = F^T, G = H^T (constant, so the time reversal
 * leaves them unchanged), Wx = W, Wu = Rv, S = Sigma0. Unknowns, component-major: a (l n),
 * U (e n), multipliers (l n). KKT (lq module docstring):
 *   [[Wx kron PLPT + S kron w w^T, 0, A^T], [0, Wu kron L, B^T], [A, B, 0]] z = rhs
 *   A = Fd kron P^T - I, B = G kron I_n,
 *   rhs = [-(Wx kron PLd1 + S kron w) X0; 0; -(Fd kron d1) X0],  X0 = I_l (l right-hand sides)
 * with w = L_M d1 (exact endpoint, PAPER ERROR 2). The value matrix (PAPER ERROR 3)
 *   V = X^T (Wx kron L) X + U^T (Wu kron L) U + xT^T S xT,  X = (I kron P^T) a + I kron d1,
 *   xT = I + (I kron w^T) a,
 * is Sigma(T); the gain is L = Sigma H^T Rv^-1.
 */
int fk_observer_gain_kkt(fk_workspace *w, const double *F, const double *H, int e, const double *W,
                         const double *Rv, const double *Sigma0, double T, int N, int M, double *L,
                         double *Sigma)
{
    const int l = FK_L;
    const int n = N * M;
    const int ln = l * n, en = e * n, size = 2 * l * n + e * n;
    double Ld[FK_MAX_NM], d1[FK_MAX_NM], wv[FK_MAX_NM], PLd1[FK_MAX_NM];
    double Wx[9], S[9], Wu[FK_MAX_E * FK_MAX_E];
    double *K = w->K, *Z = w->Z, *P = w->P, *PLPT = w->PLPT, *X = w->X;

    if (N < 1 || N > FK_MAX_N || M < 1 || M > FK_MAX_M || e < 1 || e > FK_MAX_E || !(T > 0.0) || !isfinite(T))
        return FK_ERR_PARAM;

    /* the weights enter through their symmetric parts (as in lq._problem) */
    for (int i = 0; i < l; i++)
        for (int j = 0; j < l; j++) {
            Wx[i * l + j] = 0.5 * (W[i * l + j] + W[j * l + i]);
            S[i * l + j] = 0.5 * (Sigma0[i * l + j] + Sigma0[j * l + i]);
        }
    for (int i = 0; i < e; i++)
        for (int j = 0; j < e; j++) Wu[i * e + j] = 0.5 * (Rv[i * e + j] + Rv[j * e + i]);

    fk_integration_matrix(N, M, T, P);
    fk_gram_diagonal(N, M, T, Ld);
    for (int k = 0; k < n; k++) {
        d1[k] = (k % M == 0) ? 1.0 : 0.0;
        wv[k] = Ld[k] * d1[k];
    }
    for (int k = 0; k < n; k++) {
        double s = 0.0;
        for (int m = 0; m < n; m++) s += P[k * n + m] * wv[m];
        PLd1[k] = s;
        for (int m = 0; m < n; m++) {
            double t = 0.0;
            for (int j = 0; j < n; j++) t += P[k * n + j] * Ld[j] * P[m * n + j];
            PLPT[k * n + m] = t;
        }
    }

    /* With Rv diagonal (always so in the estimators) the U block is eliminated first:
     * U = -Rb^-1 B^T lam, Rb = Wu kron L_M diagonal, leaving
     *   [[Wx kron PLPT + S kron w w^T, A^T], [A, -(G Wu^-1 G^T) kron L_M^-1]] [a; lam] = [r_a; r_lam]
     * of size 2 l n instead of (2 l + e) n: the same solution, (2l/(2l+e))^3 of the LU's work. */
    int reduced = 1;
    for (int p = 0; p < e; p++)
        for (int r = 0; r < e; r++)
            if ((p != r && Wu[p * e + r] != 0.0) || (p == r && !(Wu[p * e + p] > 0.0))) reduced = 0;
    const int sz = reduced ? 2 * ln : size;
    const int r_u = ln, r_lam = reduced ? ln : ln + en;
    memset(K, 0, sizeof(double) * (size_t)sz * (size_t)sz);
    memset(Z, 0, sizeof(double) * (size_t)sz * (size_t)l);
    for (int i = 0; i < l; i++)
        for (int j = 0; j < l; j++) {
            double wx = Wx[i * l + j], s = S[i * l + j], fd = F[j * l + i]; /* Fd = F^T */
            for (int k = 0; k < n; k++) {
                double *row = K + (size_t)(i * n + k) * sz;
                for (int m = 0; m < n; m++) row[j * n + m] = wx * PLPT[k * n + m] + s * wv[k] * wv[m];
                for (int m = 0; m < n; m++) {
                    /* A[i n + k, j n + m] = Fd_ij P^T_km - delta; placed at (lam, a) and (a, lam) */
                    double a = fd * P[m * n + k] - ((i == j && k == m) ? 1.0 : 0.0);
                    K[(size_t)(r_lam + i * n + k) * sz + j * n + m] = a;
                    K[(size_t)(j * n + m) * sz + r_lam + i * n + k] = a;
                }
                Z[(i * n + k) * l + j] = -(wx * PLd1[k] + s * wv[k]);
                Z[(r_lam + i * n + k) * l + j] = -fd * d1[k];
            }
        }
    if (reduced) {
        for (int i = 0; i < l; i++)
            for (int j = 0; j < l; j++) {
                double c = 0.0;   /* (G Wu^-1 G^T)_ij, G = H^T */
                for (int p = 0; p < e; p++) c += H[p * l + i] * H[p * l + j] / Wu[p * e + p];
                for (int k = 0; k < n; k++) K[(size_t)(r_lam + i * n + k) * sz + r_lam + j * n + k] = -c / Ld[k];
            }
    } else {
        for (int p = 0; p < e; p++) {
            for (int r = 0; r < e; r++)
                for (int k = 0; k < n; k++) K[(size_t)(r_u + p * n + k) * sz + r_u + r * n + k] = Wu[p * e + r] * Ld[k];
            for (int i = 0; i < l; i++) {
                double g = H[p * l + i];  /* G = H^T: G_ip = H_pi */
                for (int k = 0; k < n; k++) {
                    K[(size_t)(r_lam + i * n + k) * sz + r_u + p * n + k] = g;
                    K[(size_t)(r_u + p * n + k) * sz + r_lam + i * n + k] = g;
                }
            }
        }
    }

    int st = fk_lu_solve(sz, K, l, Z, w->piv);
    if (st != FK_OK) return st;
    double *U = w->U;
    for (int p = 0; p < e; p++)
        for (int k = 0; k < n; k++)
            for (int r = 0; r < l; r++) {
                if (reduced) {
                    double g = 0.0;
                    for (int i = 0; i < l; i++) g += H[p * l + i] * Z[(r_lam + i * n + k) * l + r];
                    U[(p * n + k) * l + r] = -g / (Wu[p * e + p] * Ld[k]);
                } else {
                    U[(p * n + k) * l + r] = Z[(r_u + p * n + k) * l + r];
                }
            }

    /* X = (I kron P^T) a + I kron d1; xT = I + (I kron w^T) a */
    double xT[9];
    for (int i = 0; i < l; i++)
        for (int r = 0; r < l; r++) {
            double s = (i == r) ? 1.0 : 0.0;
            for (int k = 0; k < n; k++) {
                double x = (i == r) ? d1[k] : 0.0;
                for (int m = 0; m < n; m++) x += P[m * n + k] * Z[(i * n + m) * l + r];
                X[(i * n + k) * l + r] = x;
                s += wv[k] * Z[(i * n + k) * l + r];
            }
            xT[i * l + r] = s;
        }
    double V[9];
    for (int r = 0; r < l; r++)
        for (int c = 0; c < l; c++) {
            double v = 0.0;
            for (int i = 0; i < l; i++)
                for (int j = 0; j < l; j++) {
                    double wx = Wx[i * l + j], t = 0.0;
                    if (wx != 0.0) {
                        for (int k = 0; k < n; k++) t += X[(i * n + k) * l + r] * Ld[k] * X[(j * n + k) * l + c];
                        v += wx * t;
                    }
                    v += xT[i * l + r] * S[i * l + j] * xT[j * l + c];
                }
            for (int p = 0; p < e; p++)
                for (int q = 0; q < e; q++) {
                    double wu = Wu[p * e + q], t = 0.0;
                    if (wu == 0.0) continue;
                    for (int k = 0; k < n; k++)
                        t += U[(p * n + k) * l + r] * Ld[k] * U[(q * n + k) * l + c];
                    v += wu * t;
                }
            V[r * l + c] = v;
        }
    for (int r = 0; r < l; r++)
        for (int c = 0; c < l; c++) Sigma[r * l + c] = 0.5 * (V[r * l + c] + V[c * l + r]);

    /* L = Sigma H^T Rv^-1 = (Rv^-1 H Sigma)^T */
    double A[FK_MAX_E * FK_MAX_E], B[FK_MAX_E * FK_L];
    int piv[FK_MAX_E];
    memcpy(A, Wu, sizeof(double) * (size_t)(e * e));
    for (int p = 0; p < e; p++)
        for (int c = 0; c < l; c++) {
            double s = 0.0;
            for (int i = 0; i < l; i++) s += H[p * l + i] * Sigma[i * l + c];
            B[p * l + c] = s;
        }
    st = fk_lu_solve(e, A, l, B, piv);
    if (st != FK_OK) return st;
    for (int i = 0; i < l; i++)
        for (int p = 0; p < e; p++) L[i * e + p] = B[p * l + i];
    return FK_OK;
}

/* ------------------------------------------------------------------------------------------ */
/* observer gain: the structured solver (fusionkit.math.lq._value_matrix_structured)            */
/* ------------------------------------------------------------------------------------------ */

/*
 * The same hybrid-function problem as fk_observer_gain_kkt, without the KKT system (derivation in
 * fusionkit/math/lq.py above _value_matrix_structured): with constant data the KKT system is an
 * N-stage discrete LQ problem whose block step is the M-stage Gauss collocation step, i.e. the (M, M)
 * Pade approximant of exp(h Ham) on the Hamiltonian Ham = [[Fd, -G Wu^-1 G^T], [-Wx, -Fd^T]]
 * (Fd = F^T, G = H^T of the dual problem). The value matrix then follows from N solves of size 2 l = 6
 * with l right-hand sides, whatever e, N M: for the recursive observer (N = 1, M = 2) one 6 x 6 product
 * and one 6 x 6 solve instead of the 18 x 18 or 20 x 20 KKT system, for the paper's sliding horizon
 * (N = 3, M = 2) three 6 x 6 solves instead of 54 x 54 or 60 x 60.
 */

#define FK_L2 (2 * FK_L)

/* LU with partial pivoting of a 6 x 6 system with 3 right-hand sides (the structured block solve);
 * A and B are overwritten (B with the solution). Sizes are compile-time constants and the row
 * exchanges are done by swapping whole rows, so that the compiler can unroll every loop: this solve is
 * most of the recursive observer's step. */
FK_INLINE int solve6x3(double A[FK_L2 * FK_L2], double B[FK_L2 * FK_L])
{
    double *r[FK_L2], *b[FK_L2];
    for (int i = 0; i < FK_L2; i++) { r[i] = A + i * FK_L2; b[i] = B + i * FK_L; }
    for (int k = 0; k < FK_L2; k++) {
        int p = k;
        double best = fabs(r[k][k]);
        for (int i = k + 1; i < FK_L2; i++) {
            double v = fabs(r[i][k]);
            if (v > best) { best = v; p = i; }
        }
        if (!(best > 0.0)) return FK_ERR_SINGULAR;
        { double *t = r[k]; r[k] = r[p]; r[p] = t; t = b[k]; b[k] = b[p]; b[p] = t; }
        const double *rk = r[k], *bk = b[k];
        const double inv = 1.0 / rk[k];
        for (int i = k + 1; i < FK_L2; i++) {
            double *ri = r[i], *bi = b[i];
            const double m = ri[k] * inv;
            for (int j = k + 1; j < FK_L2; j++) ri[j] -= m * rk[j];
            bi[0] -= m * bk[0];
            bi[1] -= m * bk[1];
            bi[2] -= m * bk[2];
        }
    }
    double x[FK_L2 * FK_L];
    for (int i = FK_L2 - 1; i >= 0; i--) {
        const double *ri = r[i];
        double s0 = b[i][0], s1 = b[i][1], s2 = b[i][2];
        for (int k = i + 1; k < FK_L2; k++) {
            s0 -= ri[k] * x[k * 3];
            s1 -= ri[k] * x[k * 3 + 1];
            s2 -= ri[k] * x[k * 3 + 2];
        }
        x[i * 3] = s0 / ri[i];
        x[i * 3 + 1] = s1 / ri[i];
        x[i * 3 + 2] = s2 / ri[i];
    }
    memcpy(B, x, sizeof x);
    return all_finite(B, FK_L2 * FK_L) ? FK_OK : FK_ERR_SINGULAR;
}

/* c_k 2^k, k = 0..M: the (M, M) Pade coefficients of exp in powers of Y = Z / 2
 * (lq._pade_half_coefficients; integers up to (2M)! are exact in a double for M <= 8) */
static void pade_half_coefficients(int M, double *g)
{
    double f[2 * FK_MAX_M + 1];
    f[0] = 1.0;
    for (int i = 1; i <= 2 * M; i++) f[i] = f[i - 1] * i;
    for (int k = 0; k <= M; k++) g[k] = f[2 * M - k] * f[M] * ldexp(1.0, k) / (f[2 * M] * f[k] * f[M - k]);
}

/* P_hf of the constant problem with GRG = G Wu^-1 G^T (lq._value_matrix_structured). Fd (l, l) the
 * dual system matrix (the model's F^T), Wx, S symmetric, h = T / N. */
static int value_matrix_structured(const double Fd[9], const double GRG[9], const double Wx[9],
                                   const double S[9], int N, int M, double T, double V[9])
{
    const int l = FK_L, n2 = FK_L2;
    double Y[FK_L2 * FK_L2], Ev[FK_L2 * FK_L2], Od[FK_L2 * FK_L2], Yk[FK_L2 * FK_L2], tmp[FK_L2 * FK_L2];
    double g[FK_MAX_M + 1];
    double h2 = 0.5 * T / N;
    pade_half_coefficients(M, g);
    for (int i = 0; i < l; i++)
        for (int j = 0; j < l; j++) {
            Y[i * n2 + j] = Fd[i * l + j] * h2;                 /* signs of Ham: [[+, -], [-, -]] */
            Y[i * n2 + l + j] = GRG[i * l + j] * -h2;
            Y[(l + i) * n2 + j] = Wx[i * l + j] * -h2;
            Y[(l + i) * n2 + l + j] = Fd[j * l + i] * -h2;
        }
    memcpy(Od, Y, sizeof Od);
    memcpy(Yk, Y, sizeof Yk);
    for (int i = 0; i < n2 * n2; i++) Ev[i] = (i % (n2 + 1) == 0) ? 1.0 : 0.0;
    for (int k = 2; k <= M; k++) {
        for (int i = 0; i < n2; i++)
            for (int j = 0; j < n2; j++) {
                double s = 0.0;
                for (int m = 0; m < n2; m++) s += Yk[i * n2 + m] * Y[m * n2 + j];
                tmp[i * n2 + j] = s;
            }
        memcpy(Yk, tmp, sizeof Yk);
        double *dst = (k % 2 == 0) ? Ev : Od;
        for (int i = 0; i < n2 * n2; i++) dst[i] += g[k] * Yk[i];
    }
    /* [Np_lam, mNm_x + mNm_lam V] [-V_{n-1}; -T_n] = Np_x, Np = Ev + Od, mNm = Od - Ev */
    double A[FK_L2 * FK_L2], Z[FK_L2 * FK_L], Vc[9];
    memcpy(Vc, S, sizeof Vc);
    for (int b = 0; b < N; b++) {
        for (int i = 0; i < n2; i++) {
            for (int j = 0; j < l; j++) {
                A[i * n2 + j] = Ev[i * n2 + l + j] + Od[i * n2 + l + j];
                Z[i * l + j] = Ev[i * n2 + j] + Od[i * n2 + j];
                double s = 0.0;
                for (int m = 0; m < l; m++) s += (Od[i * n2 + l + m] - Ev[i * n2 + l + m]) * Vc[m * l + j];
                A[i * n2 + l + j] = s + (Od[i * n2 + j] - Ev[i * n2 + j]);
            }
        }
        int st = solve6x3(A, Z);
        if (st != FK_OK) return st;
        for (int i = 0; i < l; i++)
            for (int j = 0; j < l; j++) Vc[i * l + j] = (Z[i * l + j] + Z[j * l + i]) * -0.5;
    }
    memcpy(V, Vc, sizeof Vc);
    return FK_OK;
}

/* 3 x 3 products, written out (row-major): C = A B */
FK_INLINE void mul3(const double A[9], const double B[9], double C[9])
{
    for (int i = 0; i < 3; i++) {
        const double a0 = A[i * 3], a1 = A[i * 3 + 1], a2 = A[i * 3 + 2];
        C[i * 3] = a0 * B[0] + a1 * B[3] + a2 * B[6];
        C[i * 3 + 1] = a0 * B[1] + a1 * B[4] + a2 * B[7];
        C[i * 3 + 2] = a0 * B[2] + a1 * B[5] + a2 * B[8];
    }
}

/* value_matrix_structured for N = 1, M = 2 (the recursive observer: one Riccati step over the unit
 * horizon), with the Hamiltonian's block structure: Y = (1/2) Ham, Ham = [[Fd, -G], [-W, -Fd^T]] with
 * G, W symmetric, so Ham^2 = [[Q + R, X^T - X], [Z^T - Z, (Q + R)^T]] with Q = Fd Fd, R = G W,
 * X = Fd G, Z = W Fd: four 3 x 3 products instead of one 6 x 6 one. Then Ev = I + Y^2 / 3, Od = Y and
 * the single block solve as in value_matrix_structured. */
static int value_matrix_n1m2(const double Fd[9], const double G[9], const double W[9], const double S[9],
                             double V[9])
{
    double Q[9], R[9], X[9], Z[9];
    mul3(Fd, Fd, Q);
    mul3(G, W, R);
    mul3(Fd, G, X);
    mul3(W, Fd, Z);
    /* Ev = I + (1/3) (1/4) Ham^2 and Od = (1/2) Ham, by blocks: [0] top-left ... [3] bottom-right */
    const double c = 0.25 / 3.0;
    double E11[9], E12[9], E21[9], E22[9], O11[9], O12[9], O21[9], O22[9];
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) {
            const int ij = i * 3 + j, ji = j * 3 + i;
            const double d = (i == j) ? 1.0 : 0.0;
            E11[ij] = d + c * (Q[ij] + R[ij]);
            E22[ij] = d + c * (Q[ji] + R[ji]);
            E12[ij] = c * (X[ji] - X[ij]);
            E21[ij] = c * (Z[ji] - Z[ij]);
            O11[ij] = 0.5 * Fd[ij];
            O12[ij] = -0.5 * G[ij];
            O21[ij] = -0.5 * W[ij];
            O22[ij] = -0.5 * Fd[ji];
        }
    /* [Np_lam, mNm_x + mNm_lam S] [-V; -T] = Np_x, Np = Ev + Od, mNm = Od - Ev */
    double A[36], B[18], MS[9], ML[9];
    for (int i = 0; i < 9; i++) ML[i] = O12[i] - E12[i];
    mul3(ML, S, MS);
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) {
            const int ij = i * 3 + j;
            A[i * 6 + j] = E12[ij] + O12[ij];
            A[i * 6 + 3 + j] = MS[ij] + (O11[ij] - E11[ij]);
            B[i * 3 + j] = E11[ij] + O11[ij];
        }
    for (int i = 0; i < 9; i++) ML[i] = O22[i] - E22[i];
    mul3(ML, S, MS);
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) {
            const int ij = i * 3 + j;
            A[(3 + i) * 6 + j] = E22[ij] + O22[ij];
            A[(3 + i) * 6 + 3 + j] = MS[ij] + (O21[ij] - E21[ij]);
            B[(3 + i) * 3 + j] = E21[ij] + O21[ij];
        }
    int st = solve6x3(A, B);
    if (st != FK_OK) return st;
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) V[i * 3 + j] = (B[i * 3 + j] + B[j * 3 + i]) * -0.5;
    return FK_OK;
}

/* Rs^-1 of a symmetric positive definite Rs (e, e): the reciprocal diagonal when Rs is diagonal (the
 * estimators' case), else by LU after a Cholesky test (lq._spd_inverse refuses what is not SPD). */
static int spd_inverse(int e, const double *Rs, double *Rinv)
{
    int diagonal = 1;
    for (int i = 0; i < e; i++)
        for (int j = 0; j < e; j++)
            if (i != j && Rs[i * e + j] != 0.0) diagonal = 0;
    if (diagonal) {
        for (int i = 0; i < e; i++) {
            if (!(Rs[i * e + i] > 0.0)) return FK_ERR_SINGULAR;
            for (int j = 0; j < e; j++) Rinv[i * e + j] = (i == j) ? 1.0 / Rs[i * e + i] : 0.0;
        }
        return FK_OK;
    }
    double C[FK_MAX_E * FK_MAX_E], A[FK_MAX_E * FK_MAX_E];
    int piv[FK_MAX_E];
    for (int j = 0; j < e; j++)
        for (int i = j; i < e; i++) {
            double s = Rs[i * e + j];
            for (int k = 0; k < j; k++) s -= C[i * e + k] * C[j * e + k];
            if (i == j) {
                if (!(s > 0.0)) return FK_ERR_SINGULAR;
                C[j * e + j] = sqrt(s);
            } else {
                C[i * e + j] = s / C[j * e + j];
            }
        }
    memcpy(A, Rs, sizeof(double) * (size_t)(e * e));
    for (int i = 0; i < e * e; i++) Rinv[i] = (i % (e + 1) == 0) ? 1.0 : 0.0;
    return fk_lu_solve(e, A, e, Rinv, piv);
}

int fk_observer_gain(fk_workspace *w, const double *F, const double *H, int e, const double *W,
                     const double *Rv, const double *Sigma0, double T, int N, int M, double *L,
                     double *Sigma)
{
    const int l = FK_L;
    double Wx[9], S[9], Rs[FK_MAX_E * FK_MAX_E], Rinv[FK_MAX_E * FK_MAX_E], HR[FK_L * FK_MAX_E];
    double GRG[9], Fd[9];
    (void)w;   /* the structured solver needs no workspace; kept for the interface */
    if (N < 1 || N > FK_MAX_N || M < 1 || M > FK_MAX_M || e < 1 || e > FK_MAX_E || !(T > 0.0) || !isfinite(T))
        return FK_ERR_PARAM;
    for (int i = 0; i < l; i++)
        for (int j = 0; j < l; j++) {
            Wx[i * l + j] = 0.5 * (W[i * l + j] + W[j * l + i]);
            S[i * l + j] = 0.5 * (Sigma0[i * l + j] + Sigma0[j * l + i]);
            Fd[i * l + j] = F[j * l + i];
        }
    for (int i = 0; i < e; i++)
        for (int j = 0; j < e; j++) Rs[i * e + j] = 0.5 * (Rv[i * e + j] + Rv[j * e + i]);
    int st = spd_inverse(e, Rs, Rinv);
    if (st != FK_OK) return st;
    /* HR = H^T Rv^-1 (l, e), the dual problem's G Wu^-1 G^T = HR H, and L = Sigma HR */
    for (int i = 0; i < l; i++)
        for (int p = 0; p < e; p++) {
            double s = 0.0;
            for (int q = 0; q < e; q++) s += H[q * l + i] * Rinv[q * e + p];
            HR[i * e + p] = s;
        }
    for (int i = 0; i < l; i++)
        for (int j = 0; j < l; j++) {
            double s = 0.0;
            for (int p = 0; p < e; p++) s += HR[i * e + p] * H[p * l + j];
            GRG[i * l + j] = s;
        }
    if (N == 1 && M == 2 && T == 1.0)
        st = value_matrix_n1m2(Fd, GRG, Wx, S, Sigma);   /* the recursive observer's case */
    else
        st = value_matrix_structured(Fd, GRG, Wx, S, N, M, T, Sigma);
    if (st != FK_OK) return st;
    for (int i = 0; i < l; i++)
        for (int p = 0; p < e; p++) {
            double s = 0.0;
            for (int j = 0; j < l; j++) s += Sigma[i * l + j] * HR[j * e + p];
            L[i * e + p] = s;
        }
    return FK_OK;
}

/* ------------------------------------------------------------------------------------------ */
/* parameters and state                                                                        */
/* ------------------------------------------------------------------------------------------ */

void fk_default_params(fk_params *p)
{
    /* the defaults of _euler_common.COMMON_PARAMS and bplpo.BPLPOEstimator.params */
    memset(p, 0, sizeof *p);
    p->estimator = FK_BPLPO;
    p->model = FK_ANGLES;
    p->q[0] = 1.1e-3; p->q[1] = 1.1e-3; p->q[2] = 1.6e-1;
    p->r[0] = 0.9; p->r[1] = 0.9; p->r[2] = 0.5; p->r[3] = 0.5;
    p->gravity = 9.80665;
    p->sigma0[0] = 1e-2; p->sigma0[1] = 1e-2; p->sigma0[2] = 2.5e-1;
    p->cos_min = 1e-2;
    p->sigma_max = 10.0;
    p->mode = FK_RECURSIVE;
    p->n_blocks = 3;
    p->m_orders = 2;
    p->horizon = 1.0;
    p->gain_refresh = FK_REFRESH_STEP;
    p->refresh_k = 10;
    p->refresh_threshold = 1.0 * FK_PI / 180.0;
}

#define CHECK(cond, ...) do { if (!(cond)) { if (message && size) snprintf(message, size, __VA_ARGS__); return FK_ERR_PARAM; } } while (0)

int fk_check_params(const fk_params *p, char *message, size_t size)
{
    CHECK(p->estimator == FK_EKF || p->estimator == FK_BPLPO, "estimator must be 0 (ekf) or 1 (bplpo), got %d", p->estimator);
    CHECK(p->model == FK_ANGLES || p->model == FK_VECTOR, "model must be 0 (angles) or 1 (vector), got %d", p->model);
    for (int i = 0; i < 3; i++) {
        CHECK(isfinite(p->q[i]) && p->q[i] >= 0.0, "q[%d] must be finite and >= 0 rad^2/s^2, got %g", i + 1, p->q[i]);
        CHECK(isfinite(p->sigma0[i]) && p->sigma0[i] >= 0.0, "sigma0[%d] must be finite and >= 0 rad^2, got %g", i + 1, p->sigma0[i]);
    }
    for (int i = 0; i < measurement_size(p); i++)
        CHECK(isfinite(p->r[i]) && p->r[i] >= 1e-12, "r[%d] must be finite and >= 1e-12, got %g", i + 1, p->r[i]);
    CHECK(isfinite(p->gravity) && p->gravity >= 1.0 && p->gravity <= 20.0, "gravity must be in [1, 20] m/s^2, got %g", p->gravity);
    CHECK(isfinite(p->cos_min) && p->cos_min > 0.0 && p->cos_min < 1.0, "cos_min must be in (0, 1), got %g", p->cos_min);
    CHECK(isfinite(p->sigma_max) && p->sigma_max > 0.0, "sigma_max must be > 0 rad^2, got %g", p->sigma_max);
    if (p->estimator == FK_BPLPO) {
        CHECK(p->mode == FK_RECURSIVE || p->mode == FK_SLIDING, "mode must be 0 (recursive) or 1 (sliding), got %d", p->mode);
        CHECK(p->n_blocks >= 1 && p->n_blocks <= FK_MAX_N, "n_blocks must be in [1, %d] (the C core's FK_MAX_N), got %d", FK_MAX_N, p->n_blocks);
        CHECK(p->m_orders >= 1 && p->m_orders <= FK_MAX_M, "m_orders must be in [1, %d] (the C core's FK_MAX_M), got %d", FK_MAX_M, p->m_orders);
        CHECK(isfinite(p->horizon) && p->horizon >= 1e-3 && p->horizon <= 600.0, "horizon must be in [0.001, 600] s, got %g", p->horizon);
        CHECK(p->gain_refresh >= FK_REFRESH_STEP && p->gain_refresh <= FK_REFRESH_ATTITUDE,
              "gain_refresh must be 0 (step), 1 (every_k) or 2 (attitude_change), got %d", p->gain_refresh);
        CHECK(p->refresh_k >= 1, "refresh_k must be >= 1, got %d", p->refresh_k);
        CHECK(isfinite(p->refresh_threshold) && p->refresh_threshold >= 0.0, "refresh_threshold must be >= 0 rad, got %g", p->refresh_threshold);
    }
    return FK_OK;
}
#undef CHECK

static int measurement_size(const fk_params *p) { return p->model == FK_VECTOR ? 4 : 3; }
static int heading_row(const fk_params *p) { return measurement_size(p) - 1; }
static int accel_rows(const fk_params *p) { return p->model == FK_VECTOR ? 0x7 : 0x3; }

void fk_init_state(const fk_params *p, const double x0[3], fk_state *s)
{
    memset(s, 0, sizeof *s);
    normalize_euler(x0, s->x);
    for (int i = 0; i < 3; i++) {
        s->sigma[i * 3 + i] = p->sigma0[i];
        s->gain_x[i] = x0[i];
    }
    s->gain_rows = -1;
}

static void measurement_vector(const fk_params *p, const double f[3], double heading, double y[4])
{
    if (p->model == FK_ANGLES) {
        accel_roll_pitch(f, &y[0], &y[1]);
        y[2] = heading;
        y[3] = NAN;
    } else {
        y[0] = f[0]; y[1] = f[1]; y[2] = f[2]; y[3] = heading;
    }
}

/* h(x) and H = dh/dx, all rows (ahrs.measurement_model, measurement_jacobian: no pitch guard) */
FK_INLINE void measurement_model(const fk_params *p, const double x[3], double h[4], double H[12])
{
    memset(H, 0, sizeof(double) * 12);
    if (p->model == FK_ANGLES) {
        h[0] = x[0]; h[1] = x[1]; h[2] = x[2]; h[3] = NAN;
        H[0] = 1.0; H[4] = 1.0; H[8] = 1.0;
        return;
    }
    double g = p->gravity;
    double sp = sin(x[0]), cp = cos(x[0]), st = sin(x[1]), ct = cos(x[1]);
    /* specific force at rest = -gravity_body(x); the negation is applied as in the Python (-(g ...)) */
    h[0] = -(-g * st); h[1] = -(g * ct * sp); h[2] = -(g * ct * cp); h[3] = x[2];
    H[1] = g * ct;
    H[3] = -g * ct * cp; H[4] = g * st * sp;
    H[6] = g * ct * sp;  H[7] = g * st * cp;
    H[11] = 1.0;
}

FK_INLINE int is_angle_row(const fk_params *p, int i)
{
    return p->model == FK_ANGLES ? (i == 0 || i == 2) : (i == 3);
}

/* _euler_common.reduced_measurement: nu (e), H (e, 3), r (e) of the present rows; nu_full (4) */
FK_INLINE int reduced_measurement(const fk_params *p, const double x[3], const double y[4], int rows,
                               double *nu, double *H, double *r, double nu_full[4], int idx[4])
{
    double h[4], Hall[12];
    int e_full = measurement_size(p), e = 0;
    for (int i = 0; i < 4; i++) nu_full[i] = NAN;
    if (!rows) return 0;
    measurement_model(p, x, h, Hall);
    for (int i = 0; i < e_full; i++) {
        if (!(rows & (1 << i))) continue;
        double v = y[i] - h[i];
        if (is_angle_row(p, i) && isfinite(v)) v = wrap_pi(v);
        nu[e] = v;
        nu_full[i] = v;
        for (int j = 0; j < 3; j++) H[e * 3 + j] = Hall[i * 3 + j];
        r[e] = p->r[i];
        idx[e] = i;
        e++;
    }
    return e;
}

/* covariance_ceiling: P' = D P D, D = diag(min(1, sqrt(sigma_max / max(P_ii, sigma_max)))) */
FK_INLINE int covariance_ceiling(double P[9], double sigma_max)
{
    int any = 0;
    double s[3];
    for (int i = 0; i < 3; i++)
        if (P[i * 4] > sigma_max) any = 1;
    if (!any) return 0;
    for (int i = 0; i < 3; i++) {
        double d = P[i * 4] > sigma_max ? P[i * 4] : sigma_max;
        double v = sqrt(sigma_max / d);
        s[i] = v < 1.0 ? v : 1.0;
    }
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) P[i * 3 + j] = P[i * 3 + j] * s[i] * s[j];
    return 1;
}

FK_INLINE void symmetrize3(double P[9])
{
    for (int i = 0; i < 3; i++)
        for (int j = i + 1; j < 3; j++) {
            double m = 0.5 * (P[i * 3 + j] + P[j * 3 + i]);
            P[i * 3 + j] = m;
            P[j * 3 + i] = m;
        }
}

/* W = B diag(q) B^T, written out: a step's hot path (the generic matmul's loops cost more than its
 * 27 products) */
FK_INLINE void process_weight(const double B[9], const double q[3], double W[9])
{
    double b0[3] = {B[0] * q[0], B[1] * q[1], B[2] * q[2]};
    double b1[3] = {B[3] * q[0], B[4] * q[1], B[5] * q[2]};
    double b2[3] = {B[6] * q[0], B[7] * q[1], B[8] * q[2]};
    W[0] = b0[0] * B[0] + b0[1] * B[1] + b0[2] * B[2];
    W[1] = b0[0] * B[3] + b0[1] * B[4] + b0[2] * B[5];
    W[2] = b0[0] * B[6] + b0[1] * B[7] + b0[2] * B[8];
    W[3] = b1[0] * B[0] + b1[1] * B[1] + b1[2] * B[2];
    W[4] = b1[0] * B[3] + b1[1] * B[4] + b1[2] * B[5];
    W[5] = b1[0] * B[6] + b1[1] * B[7] + b1[2] * B[8];
    W[6] = b2[0] * B[0] + b2[1] * B[1] + b2[2] * B[2];
    W[7] = b2[0] * B[3] + b2[1] * B[4] + b2[2] * B[5];
    W[8] = b2[0] * B[6] + b2[1] * B[7] + b2[2] * B[8];
}


/* EKF step 6 for e present rows (e a compile-time constant at each call site below, so that every
 * loop is unrolled: with e a run-time value the loop overhead exceeded the arithmetic). H (e, 3), r (e),
 * nu (e); P (3, 3) the prior, overwritten with the posterior; xp the predicted attitude; outputs
 * x_new and gain = K / dt (3, e). The e x e solve S K^T = H P is LU with partial pivoting (as numpy's
 * solve). */
FK_INLINE int ekf_update(const int e, const double *H, const int *sel, const double *r, const double *nu,
                         double dt, const double xp[3], double P[9], double x_new[3], double *gain)
{
    /* sel: when not NULL, H's rows are the unit rows e_sel[i] (the angles model), and the products
     * with H are row and column selections: the same numbers as the dense products (times 1 and plus
     * 0 are exact), without the multiplications */
    double HP[12], S[16], K[12], A[9], AP[9], Rd[4], tmp[3];
    for (int i = 0; i < e; i++) Rd[i] = r[i] / dt;
    if (sel) {
        for (int i = 0; i < e; i++)
            for (int j = 0; j < 3; j++) HP[i * 3 + j] = P[sel[i] * 3 + j];
        for (int i = 0; i < e; i++)
            for (int j = 0; j < e; j++) S[i * e + j] = HP[i * 3 + sel[j]];
    } else {
        for (int i = 0; i < e; i++)
            for (int j = 0; j < 3; j++)
                HP[i * 3 + j] = H[i * 3] * P[j] + H[i * 3 + 1] * P[3 + j] + H[i * 3 + 2] * P[6 + j];
        for (int i = 0; i < e; i++)
            for (int j = 0; j < e; j++)
                S[i * e + j] = HP[i * 3] * H[j * 3] + HP[i * 3 + 1] * H[j * 3 + 1] + HP[i * 3 + 2] * H[j * 3 + 2];
    }
    for (int i = 0; i < e; i++) S[i * e + i] += Rd[i];
    /* K^T = S^-1 H P, in place in HP */
    for (int k = 0; k < e; k++) {
        int piv = k;
        double best = fabs(S[k * e + k]);
        for (int i = k + 1; i < e; i++)
            if (fabs(S[i * e + k]) > best) { best = fabs(S[i * e + k]); piv = i; }
        if (!(best > 0.0) || !isfinite(best)) return FK_ERR_SINGULAR;
        if (piv != k) {
            for (int j = 0; j < e; j++) { double t = S[k * e + j]; S[k * e + j] = S[piv * e + j]; S[piv * e + j] = t; }
            for (int j = 0; j < 3; j++) { double t = HP[k * 3 + j]; HP[k * 3 + j] = HP[piv * 3 + j]; HP[piv * 3 + j] = t; }
        }
        double inv = 1.0 / S[k * e + k];
        for (int i = k + 1; i < e; i++) {
            double m = S[i * e + k] * inv;
            for (int j = k + 1; j < e; j++) S[i * e + j] -= m * S[k * e + j];
            for (int j = 0; j < 3; j++) HP[i * 3 + j] -= m * HP[k * 3 + j];
        }
    }
    for (int i = e - 1; i >= 0; i--)
        for (int j = 0; j < 3; j++) {
            double v = HP[i * 3 + j];
            for (int k = i + 1; k < e; k++) v -= S[i * e + k] * HP[k * 3 + j];
            HP[i * 3 + j] = v / S[i * e + i];
        }
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < e; j++) K[i * e + j] = HP[j * 3 + i];
    for (int i = 0; i < 3; i++) {
        double c = 0.0;
        for (int j = 0; j < e; j++) c += K[i * e + j] * nu[j];
        tmp[i] = xp[i] + c;
    }
    normalize_euler(tmp, x_new);
    /* Joseph form: P = A P A^T + K Rd K^T, A = I - K H */
    if (sel) {
        for (int i = 0; i < 9; i++) A[i] = (i % 4 == 0) ? 1.0 : 0.0;
        for (int m = 0; m < e; m++)
            for (int i = 0; i < 3; i++) A[i * 3 + sel[m]] -= K[i * e + m];
    } else {
        for (int i = 0; i < 3; i++)
            for (int j = 0; j < 3; j++) {
                double c = 0.0;
                for (int m = 0; m < e; m++) c += K[i * e + m] * H[m * 3 + j];
                A[i * 3 + j] = (i == j ? 1.0 : 0.0) - c;
            }
    }
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++)
            AP[i * 3 + j] = A[i * 3] * P[j] + A[i * 3 + 1] * P[3 + j] + A[i * 3 + 2] * P[6 + j];
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) {
            double c = AP[i * 3] * A[j * 3] + AP[i * 3 + 1] * A[j * 3 + 1] + AP[i * 3 + 2] * A[j * 3 + 2];
            double k = 0.0;
            for (int m = 0; m < e; m++) k += K[i * e + m] * Rd[m] * K[j * e + m];
            P[i * 3 + j] = c + k;
        }
    for (int i = 0; i < 3 * e; i++) gain[i] = K[i] / dt;
    return FK_OK;
}

/* ------------------------------------------------------------------------------------------ */
/* EKF step (ekf.ekf_step, steps 1 to 7)                                                       */
/* ------------------------------------------------------------------------------------------ */

static int ekf_step(const fk_params *p, fk_state *s, double dt, const double omega[3], const double y[4],
                    int rows, double nu_full[4], int *flags, const trig *g_prior)
{
    double F[9], B[9], f[3], xp[3], tmp[3], P[9], W[9];
    trig g;
    if (g_prior) g = *g_prior;
    else trig_of(s->x, p->cos_min, &g);
    kinematics_jacobian_t(&g, omega, F);                                               /* 2 */
    input_matrix_t(&g, B);
    kinematics_t(&g, omega, f);                                                        /* 3 */
    for (int i = 0; i < 3; i++) tmp[i] = s->x[i] + dt * f[i];
    normalize_euler(tmp, xp);
    {                                                                                  /* 4 */
        double Fd[9], FP[9];
        const double *S = s->sigma;
        for (int i = 0; i < 9; i++) Fd[i] = dt * F[i];
        Fd[0] += 1.0;
        Fd[4] += 1.0;
        Fd[8] += 1.0;
        for (int i = 0; i < 3; i++)
            for (int j = 0; j < 3; j++)
                FP[i * 3 + j] = Fd[i * 3] * S[j] + Fd[i * 3 + 1] * S[3 + j] + Fd[i * 3 + 2] * S[6 + j];
        for (int i = 0; i < 3; i++)
            for (int j = 0; j < 3; j++)
                P[i * 3 + j] = FP[i * 3] * Fd[j * 3] + FP[i * 3 + 1] * Fd[j * 3 + 1] + FP[i * 3 + 2] * Fd[j * 3 + 2];
        process_weight(B, p->q, W);
        for (int i = 0; i < 9; i++) P[i] += dt * W[i];
    }

    double nu[4], H[12], r[4];
    int idx[4];
    int e = reduced_measurement(p, xp, y, rows, nu, H, r, nu_full, idx);              /* 5 */
    double x_new[3], gain[12];
    int st = FK_OK;
    const int *sel = p->model == FK_ANGLES ? idx : NULL;   /* angles: h(x) = x, H selects rows */
    switch (e) {                                                                       /* 6 */
    case 1: st = ekf_update(1, H, sel, r, nu, dt, xp, P, x_new, gain); break;
    case 2: st = ekf_update(2, H, sel, r, nu, dt, xp, P, x_new, gain); break;
    case 3: st = ekf_update(3, H, sel, r, nu, dt, xp, P, x_new, gain); break;
    case 4: st = ekf_update(4, H, NULL, r, nu, dt, xp, P, x_new, gain); break;   /* vector model only */
    default: memcpy(x_new, xp, sizeof x_new);
    }
    if (st != FK_OK) return st;
    symmetrize3(P);                                                                    /* 7 */
    int ceiling = covariance_ceiling(P, p->sigma_max);
    if (!all_finite(P, 9) || !all_finite(x_new, 3)) return FK_ERR_SINGULAR;
    memcpy(s->x, x_new, sizeof x_new);
    memcpy(s->sigma, P, sizeof P);
    memcpy(s->gain, gain, sizeof(double) * (size_t)(3 * e));
    s->gain_rows = rows;
    memcpy(s->gain_x, x_new, sizeof x_new);
    s->since_refresh_t = 0.0;
    s->since_refresh_steps = 0;
    if (flags) *flags = (g.guard ? FK_FLAG_PITCH_GUARD : 0) | (ceiling ? FK_FLAG_CEILING : 0) | FK_FLAG_REFRESHED;
    return FK_OK;
}

/* ------------------------------------------------------------------------------------------ */
/* BPLPO step (bplpo.bplpo_step, steps 1 to 4)                                                 */
/* ------------------------------------------------------------------------------------------ */

static int refresh_due(const fk_params *p, const fk_state *s, int rows)
{
    if (s->gain_rows < 0 || s->gain_rows != rows) return 1;
    if (p->gain_refresh == FK_REFRESH_STEP) return 1;
    if (p->gain_refresh == FK_REFRESH_EVERY_K) return s->since_refresh_steps + 1 >= p->refresh_k;
    double moved = 0.0;
    for (int i = 0; i < 3; i++) {
        double d = fabs(wrap_pi(s->x[i] - s->gain_x[i]));
        if (d > moved) moved = d;
    }
    return moved > p->refresh_threshold;
}

/* (H, Rv) of the present rows at x (bplpo._measurement_rows); with no row, a zero row of unit noise
 * (no information). Returns e; Rv is (e, e). */
static int measurement_rows(const fk_params *p, const double x[3], int rows, double H[12], double Rv[16])
{
    double hall[4], Hall[12];
    int e = 0;
    memset(Rv, 0, sizeof(double) * 16);
    if (!rows) {
        H[0] = H[1] = H[2] = 0.0;
        Rv[0] = 1.0;
        return 1;
    }
    measurement_model(p, x, hall, Hall);
    for (int i = 0; i < measurement_size(p); i++)
        if (rows & (1 << i)) {
            for (int j = 0; j < 3; j++) H[e * 3 + j] = Hall[i * 3 + j];
            e++;
        }
    for (int i = 0, k = 0; i < measurement_size(p); i++)
        if (rows & (1 << i)) { Rv[k * e + k] = p->r[i]; k++; }
    return e;
}

/* bplpo.riccati_step: one N = 1, M = 2 step of the filter Riccati equation over T seconds, by the
 * time scaling s = t / T: the problem on [0, T] with (F, Qw, Rv) is the one on [0, 1] with
 * (T F, T Qw, Rv / T), whose gain is T L. Outputs L (3, e) = g.L / T and the symmetrized Sigma. */
static int riccati_step(const fk_params *p, fk_workspace *w, const double F[9], const double B[9],
                        const double H[12], const double Rv[16], int e, const double sigma[9], double T,
                        double L[12], double sigma_out[9])
{
    double TF[9], Tq[3], W[9], Rs[16];
    for (int i = 0; i < 9; i++) TF[i] = T * F[i];
    for (int i = 0; i < 3; i++) Tq[i] = T * p->q[i];
    process_weight(B, Tq, W);
    for (int i = 0; i < e * e; i++) Rs[i] = Rv[i] / T;
    int st = fk_observer_gain(w, TF, H, e, W, Rs, sigma, 1.0, 1, 2, L, sigma_out);
    if (st != FK_OK) return st;
    for (int i = 0; i < 3 * e; i++) L[i] /= T;
    symmetrize3(sigma_out);
    return FK_OK;
}

static int bplpo_step(const fk_params *p, fk_state *s, fk_workspace *w, double dt, const double omega[3],
                      const double y[4], int rows, double nu_full[4], int *flags, const trig *g_prior)
{
    const double *x = s->x;
    int ceiling = 0;
    trig g;
    if (g_prior) g = *g_prior;
    else trig_of(x, p->cos_min, &g);
    const int guard = g.guard;
    double t_acc = s->since_refresh_t + dt;                                            /* 2 */
    int refreshed = refresh_due(p, s, rows);
    double sigma[9], L[12];
    int e_gain = 0;
    if (refreshed) {
        double F[9], B[9], H[12], Rv[16];
        kinematics_jacobian_t(&g, omega, F);
        input_matrix_t(&g, B);
        int e = measurement_rows(p, x, rows, H, Rv);
        int st;
        if (p->mode == FK_RECURSIVE) {
            memcpy(sigma, s->sigma, sizeof sigma);
            if (s->since_refresh_t > 0.0) {
                /* catch up over the steps since the last refresh, with the rows in effect then */
                double H0[12], R0[16], L0[12], caught[9];
                int e0 = measurement_rows(p, x, s->gain_rows, H0, R0);
                st = riccati_step(p, w, F, B, H0, R0, e0, sigma, s->since_refresh_t, L0, caught);
                if (st != FK_OK) return st;
                ceiling = covariance_ceiling(caught, p->sigma_max);
                memcpy(sigma, caught, sizeof sigma);
            }
            double next[9];
            st = riccati_step(p, w, F, B, H, Rv, e, sigma, dt, L, next);
            if (st != FK_OK) return st;
            if (covariance_ceiling(next, p->sigma_max)) ceiling = 1;
            memcpy(sigma, next, sizeof sigma);
        } else {
            double W[9], S0[9] = {0};
            process_weight(B, p->q, W);
            for (int i = 0; i < 3; i++) S0[i * 4] = p->sigma0[i];
            st = fk_observer_gain(w, F, H, e, W, Rv, S0, p->horizon, p->n_blocks, p->m_orders, L, sigma);
            if (st != FK_OK) return st;
            symmetrize3(sigma);
        }
        e_gain = rows ? e : 0;
    }
    double nu[4], Hr[12], r[4];
    int idx[4];
    int e = reduced_measurement(p, x, y, rows, nu, Hr, r, nu_full, idx);               /* 3 */
    const double *gain = refreshed ? L : s->gain;
    double f[3], tmp[3], x_new[3];
    kinematics_t(&g, omega, f);                                                        /* 4 */
    for (int i = 0; i < 3; i++) {
        double c = 0.0;
        for (int j = 0; j < e; j++) c += gain[i * e + j] * nu[j];
        tmp[i] = x[i] + dt * (e ? f[i] + c : f[i]);
    }
    normalize_euler(tmp, x_new);
    if (!all_finite(x_new, 3)) return FK_ERR_SINGULAR;
    if (refreshed) {
        memcpy(s->sigma, sigma, sizeof sigma);
        memcpy(s->gain, L, sizeof(double) * (size_t)(3 * e_gain));
        s->gain_rows = rows;
        memcpy(s->gain_x, s->x, sizeof s->gain_x);
        s->since_refresh_t = 0.0;
        s->since_refresh_steps = 0;
    } else {
        s->since_refresh_t = t_acc;
        s->since_refresh_steps += 1;
    }
    memcpy(s->x, x_new, sizeof x_new);
    if (flags) *flags = (guard ? FK_FLAG_PITCH_GUARD : 0) | (ceiling ? FK_FLAG_CEILING : 0) | (refreshed ? FK_FLAG_REFRESHED : 0);
    return FK_OK;
}

/* fk_step with, optionally, the trig of s->x already known (g_prior, else NULL) */
static int step(const fk_params *p, fk_state *s, fk_workspace *w, double dt, const double omega_measured[3],
                const double bias[3], const double y[4], int rows, double nu_full[4], int *flags, const trig *g_prior)
{
    double omega[3], nu_tmp[4];
    if (!(dt > 0.0) || !isfinite(dt) || !all_finite(omega_measured, 3) || !all_finite(bias, 3)) return FK_ERR_INPUT;
    rows &= (1 << measurement_size(p)) - 1;
    for (int i = 0; i < measurement_size(p); i++)
        if ((rows & (1 << i)) && !isfinite(y[i])) return FK_ERR_INPUT;
    for (int i = 0; i < 3; i++) omega[i] = omega_measured[i] - bias[i];                 /* 1 */
    if (!nu_full) nu_full = nu_tmp;
    if (p->estimator == FK_EKF) return ekf_step(p, s, dt, omega, y, rows, nu_full, flags, g_prior);
    return bplpo_step(p, s, w, dt, omega, y, rows, nu_full, flags, g_prior);
}

int fk_step(const fk_params *p, fk_state *s, fk_workspace *w, double dt, const double omega_measured[3],
            const double bias[3], const double y[4], int rows, double nu_full[4], int *flags)
{
    return step(p, s, w, dt, omega_measured, bias, y, rows, nu_full, flags, NULL);
}

static void padded_gain(const fk_params *p, const fk_state *s, double out[12])
{
    for (int i = 0; i < 12; i++) out[i] = NAN;
    if (s->gain_rows < 0) return;
    int e = 0, cols[4];
    for (int i = 0; i < measurement_size(p); i++)
        if (s->gain_rows & (1 << i)) cols[e++] = i;
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < e; j++) out[i * 4 + cols[j]] = s->gain[i * e + j];
}

/* ------------------------------------------------------------------------------------------ */
/* the driver over arrays (_euler_common.EulerEstimator, one heading port, initial = "given")  */
/* ------------------------------------------------------------------------------------------ */

/* ------------------------------------------------------------------------------------------ */
/* the whole driver over record streams (_euler_common.EulerEstimator.process)                */
/* ------------------------------------------------------------------------------------------ */

void fk_drive_init(fk_drive_state *d)
{
    memset(d, 0, sizeof *d);
    d->accel_t = -INFINITY;
    d->last_valid_t[0] = d->last_valid_t[1] = -INFINITY;
}

static double stream_t(const fk_stream *st, long k) { return st->t[k]; }
static const double *stream_row(const fk_stream *st, long k) { return st->v + k * st->stride; }

/* one output row: attitude (x, quaternion), innovation (nu0..nu3, norm, aid), padded gain */
static void drive_emit(const fk_params *p, const fk_state *s, double t, const double nu[4], int aid,
                       int with_gain, int flags, double dt_raw, long k, fk_drive_out *o, trig *next)
{
    if (o->t) o->t[k] = t;
    if (o->attitude) {
        double *a = o->attitude + 7 * k;
        a[0] = s->x[0]; a[1] = s->x[1]; a[2] = s->x[2];
        if (next) {
            /* the quaternion's half-angle sines and cosines also give, by the double-angle formulas, the
             * roll and pitch sines and cosines the next step needs at this attitude: two sincos calls
             * fewer per step (the results differ from sin, cos of the full angle by an ulp or two) */
            const double hr = 0.5 * s->x[0], hp = 0.5 * s->x[1], hy = 0.5 * s->x[2];
            const double cr = cos(hr), sr = sin(hr), cp = cos(hp), sp = sin(hp), cy = cos(hy), sy = sin(hy);
            a[3] = cr * cp * cy + sr * sp * sy;
            a[4] = sr * cp * cy - cr * sp * sy;
            a[5] = cr * sp * cy + sr * cp * sy;
            a[6] = cr * cp * sy - sr * sp * cy;
            next->sp = 2.0 * sr * cr;
            next->cp = (cr - sr) * (cr + sr);
            next->st = 2.0 * sp * cp;
            next->ct_raw = (cp - sp) * (cp + sp);
            set_guard(next, p->cos_min);
        } else {
            euler_to_quat(s->x, a + 3);
        }
    }
    if (o->innovation) {
        double *v = o->innovation + 6 * k, sum = 0.0;
        int any = 0;
        for (int i = 0; i < 4; i++) {
            v[i] = nu[i];
            if (isfinite(nu[i])) { sum += nu[i] * nu[i]; any = 1; }
        }
        v[4] = any ? sqrt(sum) : NAN;
        v[5] = aid;
    }
    if (o->gain) {
        if (with_gain) padded_gain(p, s, o->gain + 12 * k);
        else for (int i = 0; i < 12; i++) o->gain[12 * k + i] = NAN;
    }
    if (o->flags) o->flags[k] = flags;
    if (o->dt) o->dt[k] = dt_raw;
}

/* after drive_emit(..., g): keep its trig of the new attitude for the next step (only drive_emit with an
 * attitude output computes it) */
static void keep_trig(fk_drive_state *d, const trig *g, const fk_drive_out *o)
{
    d->have_trig = o->attitude != NULL;
    if (d->have_trig) {
        d->trig[0] = g->sp; d->trig[1] = g->cp; d->trig[2] = g->st; d->trig[3] = g->ct_raw;
    }
}

int fk_drive(const fk_params *p, fk_state *s, fk_workspace *w, fk_drive_state *d, const fk_drive_config *c,
             const fk_stream streams[FK_N_PORTS], long n_events, const int *ev_port, const long *ev_row,
             fk_drive_out *o, long *n_rows, long counts[FK_N_COUNTS], double *failed_t)
{
    const double nan4[4] = {NAN, NAN, NAN, NAN};
    long pos[FK_N_PORTS] = {0, 0, 0, 0, 0};
    trig g_next;   /* the trig of s->x, kept in d->trig between steps (and calls: a window boundary must
                    * not change the arithmetic, so that results do not depend on the window length) */
    long total = 0, rows_out = 0;
    int active[FK_N_PORTS], n_active = 0;   /* the ports with samples, in port order */
    for (int k = 0; k < FK_N_PORTS; k++) {
        total += streams[k].n;
        if (streams[k].n > 0) active[n_active++] = k;
    }
    if (ev_port) total = n_events;
    for (long ev = 0; ev < total; ev++) {
        int port;
        long r;
        if (ev_port) {
            port = ev_port[ev];
            r = ev_row[ev];
        } else {
            /* k-way merge of time-sorted streams: the earliest next sample, ties in PRIORITY order
             * (the port index), as records.merge_order's lexsort orders them */
            port = -1;
            double best = INFINITY;
            for (int a = 0; a < n_active; a++) {
                const int k = active[a];
                if (pos[k] >= streams[k].n) continue;
                double tk = stream_t(&streams[k], pos[k]);
                if (port < 0 || tk < best) { best = tk; port = k; }
            }
            r = pos[port]++;
        }
        const fk_stream *st = &streams[port];
        const double t = stream_t(st, r);
        const double *v = stream_row(st, r) + st->col;
        switch (port) {
        case FK_PORT_ACCEL:
            if (!all_finite(v, 3)) { counts[FK_C_ACCEL_NAN]++; break; }
            memcpy(d->accel, v, sizeof d->accel);
            d->accel_t = t;
            d->have_accel = 1;
            if (!d->initialised && c->initial_rest) {
                if (!d->have_first_accel) { d->have_first_accel = 1; d->first_accel_t = t; }
                if (t <= d->first_accel_t + c->init_duration) {
                    for (int i = 0; i < 3; i++) d->accel_sum[i] = d->accel_sum[i] + v[i];
                    d->accel_n++;
                }
            }
            break;
        case FK_PORT_GPS:
        case FK_PORT_MAG: {
            int a = port == FK_PORT_GPS ? 0 : 1;
            double heading = v[0], valid = stream_row(st, r)[st->col_valid];
            if (isfinite(valid) && valid < 0.5) { counts[a ? FK_C_MAG_INVALID : FK_C_GPS_INVALID]++; break; }
            if (!(isfinite(heading) && isfinite(valid))) { counts[a ? FK_C_MAG_NAN : FK_C_GPS_NAN]++; break; }
            heading = wrap_pi(heading);
            d->pending[a] = 1;   /* a newer sample before the next step supersedes the older one */
            d->pending_heading[a] = heading;
            d->last_valid_t[a] = t;
            if (!d->initialised && !d->have_first_heading) { d->have_first_heading = 1; d->first_heading = heading; }
            break;
        }
        case FK_PORT_BIAS:
            if (!all_finite(v, 3)) { counts[FK_C_BIAS_NAN]++; break; }
            memcpy(d->bias, v, sizeof d->bias);
            break;
        default: {   /* FK_PORT_GYRO */
            int finite = all_finite(v, 3);
            if (!d->initialised) {
                if (!finite) { counts[FK_C_GYRO_NAN]++; break; }
                double x0[3];
                int flags = FK_ROW_INIT;
                if (c->initial_rest) {
                    if (!d->have_first_accel || d->accel_n == 0 || t < d->first_accel_t + c->init_duration) break;
                    double mean[3];
                    for (int i = 0; i < 3; i++) mean[i] = d->accel_sum[i] / (double)d->accel_n;
                    accel_roll_pitch(mean, &x0[0], &x0[1]);
                    if (d->have_first_heading) x0[2] = d->first_heading;
                    else { x0[2] = 0.0; flags |= FK_ROW_INIT_NO_HEADING; }
                } else {
                    memcpy(x0, c->x0, sizeof x0);
                }
                fk_init_state(p, x0, s);
                d->initialised = 1;
                d->t_prev = t;
                d->pending[0] = d->pending[1] = 0;   /* aid samples before initialisation are discarded */
                drive_emit(p, s, t, nan4, FK_AID_NONE, 0, flags, NAN, rows_out++, o, &g_next);
                keep_trig(d, &g_next, o);
                break;
            }
            if (!(t > d->t_prev)) { counts[FK_C_GYRO_NON_INCREASING]++; break; }
            if (!finite) {
                counts[FK_C_GYRO_NAN]++;
                drive_emit(p, s, t, nan4, FK_AID_NONE, 1, 0, NAN, rows_out++, o, NULL);   /* state unchanged */
                break;
            }
            double dt = t - d->t_prev, dt_raw = dt;
            int row_flags = 0;
            d->t_prev = t;
            if (dt > c->max_dt) { counts[FK_C_GYRO_GAP]++; row_flags |= FK_ROW_GAP; dt = c->max_dt; }
            /* paper Eq. 9: GPS when a valid GPS heading is recent, else the magnetometer when its is;
             * each pending sample is used at this step or dropped */
            int aid = FK_AID_NONE;
            double hd = NAN;
            if (t - d->last_valid_t[0] <= c->aid_timeout) {
                if (d->pending[0]) { aid = FK_AID_GPS; hd = d->pending_heading[0]; }
            } else if (t - d->last_valid_t[1] <= c->aid_timeout) {
                if (d->pending[1]) { aid = FK_AID_MAG; hd = d->pending_heading[1]; }
            }
            d->pending[0] = d->pending[1] = 0;
            int accel_ok = d->have_accel && t - d->accel_t <= c->aid_timeout;
            double f[3], y[4], nu[4];
            for (int i = 0; i < 3; i++) f[i] = accel_ok ? d->accel[i] : NAN;
            measurement_vector(p, f, hd, y);
            int rows = (accel_ok ? accel_rows(p) : 0) | (aid != FK_AID_NONE ? (1 << heading_row(p)) : 0);
            int flags = 0;
            if (d->have_trig) {
                g_next.sp = d->trig[0]; g_next.cp = d->trig[1]; g_next.st = d->trig[2]; g_next.ct_raw = d->trig[3];
                set_guard(&g_next, p->cos_min);
            }
            int stt = step(p, s, w, dt, v, d->bias, y, rows, nu, &flags, d->have_trig ? &g_next : NULL);
            if (stt != FK_OK) {
                if (failed_t) *failed_t = t;
                if (n_rows) *n_rows = rows_out;
                return stt;
            }
            if (flags & FK_FLAG_PITCH_GUARD) counts[FK_C_PITCH_GUARD]++;
            if (flags & FK_FLAG_CEILING) counts[FK_C_CEILING]++;
            if (flags & FK_FLAG_REFRESHED) counts[FK_C_REFRESHES]++;
            drive_emit(p, s, t, nu, aid, 1, flags | row_flags, dt_raw, rows_out++, o, &g_next);
            keep_trig(d, &g_next, o);
            break;
        }
        }
    }
    if (n_rows) *n_rows = rows_out;
    return FK_OK;
}

/* ------------------------------------------------------------------------------------------ */
/* calibrations (FMU)                                                                          */
/* ------------------------------------------------------------------------------------------ */

void fk_calibrate_gyro(const fk_calibration *c, const double raw[3], double out[3])
{
    for (int i = 0; i < 3; i++) out[i] = raw[i] - c->gyro_bias[i];
}

/* ------------------------------------------------------------------------------------------ */
/* the tilt-compensated magnetometer heading (paper Eq. 10 to 12; design note section 6)        */
/* ------------------------------------------------------------------------------------------ */

/* The one per-sample heading computation, shared by fk_mag_heading (the FMUs' heading aid) and
 * fk_tilt_heading (the tilt_heading node's C backend); its numpy twin is tilt_heading.py's
 * horizontal_field and tilt_compensated_heading, operation for operation:
 *   M_h_x = M_x cos theta + M_y sin theta sin phi + M_z cos phi sin theta
 *   M_h_y = M_y cos phi - M_z sin phi          (not + M_z sin phi: 82 deg wrong at 20 deg roll)
 * returns atan2(-M_h_y, M_h_x) (rad, [-pi, pi]); *zero = 1 when the horizontal field is zero. */
FK_INLINE double level_heading(const double m[3], double roll, double pitch, int *zero)
{
    double sp = sin(roll), cp = cos(roll), st = sin(pitch), ct = cos(pitch);
    double mhx = m[0] * ct + m[1] * st * sp + m[2] * cp * st;
    double mhy = m[1] * cp - m[2] * sp;
    *zero = (mhx == 0.0 && mhy == 0.0);
    return atan2(-mhy, mhx);
}

/* numpy's np.mod(a, b) for b > 0 (npy_remainder: fmod, then the divisor's sign; +0 for a zero result) */
FK_INLINE double np_mod(double a, double b)
{
    /* fmod(a, b) is a itself for |a| < b (an exact result): the common case skips the library call */
    double mod = (a > -b && a < b) ? a : fmod(a, b);
    if (mod != 0.0) {
        if (mod < 0.0) mod += b;
    } else {
        mod = 0.0;
    }
    return mod;
}

/* rotations.wrap_pi as numpy computes it: pi - np.mod(pi - a, 2 pi), (-pi, pi]. Not wrap_pi above (the
 * filters' exact remainder), so that the node's two backends give the same bits. */
FK_INLINE double np_wrap_pi(double a) { return FK_PI - np_mod(FK_PI - a, FK_TWO_PI); }

int fk_tilt_heading(const fk_tilt_call *a)
{
    const fk_tilt_config *c = a->c;
    const long n = a->n, nt = a->n_tilt, ms = a->mag_stride, ts = a->tilt_stride;
    const int w = c->width;
    const double *tt = a->tilt_t, *tv = a->tilt_v;
    /* the hold's row then the chunk's rows, in time order, as LatestHold.lookup concatenates them */
    double prev = *a->hold_t;
    for (long j = 0; j < nt; j++) {
        if (!(tt[j] >= prev)) return FK_ERR_INPUT;   /* out of order (or NaN): the caller's numpy path */
        prev = tt[j];
    }
    long counts[FK_TILT_N_COUNTS] = {0, 0, 0};
    long j = -1;            /* the latest tilt row at or before the query: -1 the hold's, else the chunk's */
    double t_last = -INFINITY;
    for (long k = 0; k < n; k++) {
        const double tq = a->t[k];
        double *o = a->out + 3 * k;
        if (tq < t_last) {  /* a query earlier than the one before: search again from the hold */
            long lo = 0, hi = nt;   /* the first chunk row after tq */
            while (lo < hi) { long mid = lo + (hi - lo) / 2; if (tt[mid] <= tq) lo = mid + 1; else hi = mid; }
            j = lo - 1;
        } else {
            while (j + 1 < nt && tt[j + 1] <= tq) j++;
        }
        if (tq == tq) t_last = tq;
        const double t_tilt = j < 0 ? *a->hold_t : tt[j];
        const double *v = j < 0 ? a->hold_v : tv + ts * j;
        double roll, pitch;
        int norm_ok = 1;
        if (c->from_attitude) {
            roll = v[c->roll_col];
            pitch = v[c->pitch_col];
        } else {
            accel_roll_pitch(v, &roll, &pitch);
            double f2 = v[0] * v[0];
            f2 += v[1] * v[1];
            f2 += v[2] * v[2];
            norm_ok = fabs(sqrt(f2) - c->gravity) <= c->accel_tolerance;
        }
        int zero;
        double psi = level_heading(a->mag + ms * k, roll, pitch, &zero);
        psi += psi < 0.0 ? FK_TWO_PI : 0.0;   /* [0, 2 pi), as tilt_compensated_heading */
        const double heading = np_wrap_pi(psi + c->declination);
        const int fresh = tq - t_tilt <= c->max_age;
        const int computable = isfinite(heading) && fresh;
        const int valid = computable && norm_ok;
        counts[FK_TILT_NO_TILT] += !fresh;
        counts[FK_TILT_NOT_GRAVITY] += computable && !norm_ok;
        counts[FK_TILT_INVALID] += !valid;
        o[0] = computable ? heading : NAN;
        o[1] = valid ? 1.0 : 0.0;
        o[2] = FK_HEADING_SOURCE_MAG;
    }
    if (nt > 0) {
        *a->hold_t = tt[nt - 1];
        memcpy(a->hold_v, tv + ts * (nt - 1), sizeof(double) * (size_t)w);
    }
    for (int i = 0; i < FK_TILT_N_COUNTS; i++) a->counts[i] += counts[i];
    return FK_OK;
}

int fk_mag_heading(const fk_calibration *c, const double mag[3], const double accel[3], double *heading)
{
    double d[3], m[3], roll, pitch;
    int zero;
    if (!all_finite(mag, 3) || !all_finite(accel, 3)) return 0;
    for (int i = 0; i < 3; i++) d[i] = mag[i] - c->hard_iron[i];
    for (int i = 0; i < 3; i++) m[i] = c->soft_iron[i * 3] * d[0] + c->soft_iron[i * 3 + 1] * d[1] + c->soft_iron[i * 3 + 2] * d[2];
    accel_roll_pitch(accel, &roll, &pitch);
    double raw = level_heading(m, roll, pitch, &zero);
    if (zero) return 0;
    /* PAPER ERROR 5: psi_m = psi_raw + delta_psi(psi_raw), not delta_psi alone */
    const double *k = c->swing;
    double psi = raw + k[0] + k[1] * sin(raw) + k[2] * cos(raw) + k[3] * sin(2.0 * raw) + k[4] * cos(2.0 * raw);
    *heading = wrap_pi(psi);
    return isfinite(*heading);
}

int fk_steps(const fk_params *p, fk_state *s, fk_workspace *w, long n, const double *dt,
             const double *omega_measured, const double *bias, const double *y, const int *rows,
             double *x_out, double *nu_out, double *gain_out, int *flags_out, long *failed_at)
{
    for (long k = 0; k < n; k++) {
        double nu[4];
        int flags = 0;
        int st = fk_step(p, s, w, dt[k], omega_measured + 3 * k, bias + 3 * k, y + 4 * k, rows[k], nu, &flags);
        if (st != FK_OK) {
            if (failed_at) *failed_at = k;
            return st;
        }
        if (x_out) memcpy(x_out + 3 * k, s->x, sizeof(double) * 3);
        if (nu_out) memcpy(nu_out + 4 * k, nu, sizeof nu);
        if (gain_out) padded_gain(p, s, gain_out + 12 * k);
        if (flags_out) flags_out[k] = flags;
    }
    return FK_OK;
}

/* set by the package build (CMakeLists.txt) to a hash of the core's sources (core/include/*.h, core/src/*.c),
 * so that a stale prebuilt library is recognised; empty in an FMU build */
#ifndef FK_SOURCE_HASH
#define FK_SOURCE_HASH ""
#endif
const char *fk_source_hash(void) { return FK_SOURCE_HASH; }

const char *fk_status_text(int status)
{
    switch (status) {
    case FK_OK: return "ok";
    case FK_ERR_PARAM: return "a parameter is out of range";
    case FK_ERR_INPUT: return "an input is not finite or dt <= 0";
    case FK_ERR_SINGULAR: return "a linear system is singular (the model is degenerate here)";
    default: return "unknown status";
    }
}

size_t fk_struct_size(int which)
{
    switch (which) {
    case 0: return sizeof(fk_params);
    case 1: return sizeof(fk_state);
    case 2: return sizeof(fk_workspace);
    case 4: return sizeof(fk_calibration);
    case 5: return sizeof(fk_drive_state);
    case 6: return sizeof(fk_drive_config);
    case 7: return sizeof(fk_stream);
    case 8: return sizeof(fk_drive_out);
    case 9: return sizeof(fk_tilt_config);
    case 10: return sizeof(fk_tilt_call);
    default: return 0;
    }
}

/* ------------------------------------------------------------------------------------------ */
/* the exported entry points of the helpers above (the core calls the static versions, which the     */
/* compiler inlines also in a -fPIC shared library, where an exported function could be interposed)   */
/* ------------------------------------------------------------------------------------------ */

double fk_wrap_pi(double a) { return wrap_pi(a); }
void fk_normalize_euler(const double x[3], double out[3]) { normalize_euler(x, out); }
void fk_euler_to_quat(const double x[3], double q[4]) { euler_to_quat(x, q); }
void fk_accel_roll_pitch(const double f[3], double *roll, double *pitch) { accel_roll_pitch(f, roll, pitch); }
void fk_padded_gain(const fk_params *p, const fk_state *s, double out[12]) { padded_gain(p, s, out); }
void fk_measurement_vector(const fk_params *p, const double f[3], double heading, double y[4])
{
    measurement_vector(p, f, heading, y);
}
int fk_measurement_size(const fk_params *p) { return measurement_size(p); }
int fk_heading_row(const fk_params *p) { return heading_row(p); }
int fk_accel_rows(const fk_params *p) { return accel_rows(p); }

int fk_drive_window(const fk_params *p, fk_state *s, fk_workspace *w, fk_drive_state *d, const fk_drive_config *c,
                    const fk_stream streams[FK_N_PORTS], fk_drive_out *o, long *n_rows, long counts[FK_N_COUNTS],
                    double *failed_t, int *flags_or)
{
    *flags_or = 0;
    *n_rows = 0;
    for (int k = 0; k < FK_N_PORTS; k++) {
        const double *t = streams[k].t;
        for (long i = 1; i < streams[k].n; i++)
            if (!(t[i] >= t[i - 1])) return FK_NOT_IN_ORDER;   /* NaN times too: merge_order sorts them */
    }
    for (int i = 0; i < FK_N_COUNTS; i++) counts[i] = 0;
    int st = fk_drive(p, s, w, d, c, streams, 0, NULL, NULL, o, n_rows, counts, failed_t);
    int f = 0;
    for (long i = 0; i < *n_rows; i++) f |= o->flags[i];
    *flags_or = f;
    return st;
}

int fk_drive_window_call(const fk_window_call *a)
{
    return fk_drive_window(a->p, a->s, a->w, a->d, a->c, a->streams, a->o, a->n_rows, a->counts, a->failed_t,
                           a->flags_or);
}
