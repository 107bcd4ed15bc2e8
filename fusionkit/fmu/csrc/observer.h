/*
 * fusionkit observer core (C99): the Euler-angle AHRS model, the discrete EKF and the BPLPO
 * hybrid-function observer (Keighobadi et al., ISA Transactions 2021), and the sensor calibrations
 * the FMU applies before the estimator.
 *
 * Reference: /work/shared/design/bplpo-math.md (sections 2 to 6). The order of operations follows
 * the Python estimators (fusionkit/estimators/ekf.py, bplpo.py, fusionkit/math/lq.py) so that both
 * give the same estimate to 1e-9 rad; tests/fmu/test_c_core.py holds them together.
 *
 * Memory: nothing here allocates. The caller owns, per filter, one fk_params, one fk_state (the whole
 * evolving state: copy it to checkpoint) and one fk_workspace (scratch of the gain computation, sized by
 * the compile-time maxima FK_MAX_N, FK_MAX_M: about 0.8 MB); there is no global state, so any number of
 * filters run side by side.
 *
 * Conventions: state x = [roll, pitch, heading] (rad, ZYX, NED/FRD), gyro in rad/s (body FRD),
 * specific force in m/s^2 (about [0, 0, -g] at rest, level), magnetic field in uT, time in s.
 * Matrices are row-major.
 */
#ifndef FUSIONKIT_OBSERVER_H
#define FUSIONKIT_OBSERVER_H

#include <stddef.h>

#ifdef __cplusplus
extern "C" {
#endif

#define FK_L 3            /* state size: roll, pitch, heading */
#define FK_MAX_E 4        /* largest measurement size ("vector" model) */
#define FK_MAX_N 8        /* largest number of hybrid-function blocks */
#define FK_MAX_M 4        /* largest number of Legendre orders */
#define FK_MAX_NM (FK_MAX_N * FK_MAX_M)
#define FK_MAX_KKT ((2 * FK_L + FK_MAX_E) * FK_MAX_NM)

enum fk_estimator { FK_EKF = 0, FK_BPLPO = 1 };
enum fk_mode { FK_RECURSIVE = 0, FK_SLIDING = 1 };
enum fk_measurement { FK_ANGLES = 0, FK_VECTOR = 1 };
enum fk_refresh { FK_REFRESH_STEP = 0, FK_REFRESH_EVERY_K = 1, FK_REFRESH_ATTITUDE = 2 };
enum fk_aid { FK_AID_NONE = 0, FK_AID_GPS = 1, FK_AID_MAG = 2 };

enum fk_status {
    FK_OK = 0,
    FK_ERR_PARAM = 1,    /* a parameter is out of range */
    FK_ERR_INPUT = 2,    /* an input is not finite, or dt <= 0 */
    FK_ERR_SINGULAR = 3  /* a linear system could not be solved */
};

/* step flags (fk_step's *flags) */
#define FK_FLAG_PITCH_GUARD 1   /* |cos pitch| was clamped to cos_min */
#define FK_FLAG_CEILING 2       /* the covariance ceiling acted */
#define FK_FLAG_REFRESHED 4     /* the gain was recomputed */

/* Estimator settings (the Python estimators' params, canonical units). */
typedef struct fk_params {
    int estimator;          /* FK_EKF or FK_BPLPO */
    int model;              /* FK_ANGLES (rows roll, pitch, heading) or FK_VECTOR (f_x, f_y, f_z, heading) */
    double q[3];            /* rad^2/s^2, gyro noise intensity per body axis (Qw), through B(x) */
    double r[FK_MAX_E];     /* measurement intensity of each row (angles: 3 used) */
    double gravity;         /* m/s^2 */
    double sigma0[3];       /* rad^2, initial covariance diagonal; sliding: Sigma0 of every horizon */
    double cos_min;         /* floor of |cos pitch| (ahrs.COS_PITCH_MIN) */
    double sigma_max;       /* rad^2, covariance ceiling (SIGMA_MAX) */
    /* BPLPO only */
    int mode;               /* FK_RECURSIVE or FK_SLIDING */
    int n_blocks;           /* sliding N, 1..FK_MAX_N */
    int m_orders;           /* sliding M, 1..FK_MAX_M */
    double horizon;         /* s, sliding T_h */
    int gain_refresh;       /* enum fk_refresh */
    int refresh_k;          /* steps, for FK_REFRESH_EVERY_K */
    double refresh_threshold; /* rad, for FK_REFRESH_ATTITUDE */
} fk_params;

/* Everything that evolves (FilterState of the Python estimators). */
typedef struct fk_state {
    double x[3];                /* rad, roll, pitch, heading (normalised) */
    double sigma[9];            /* rad^2, row-major 3x3 */
    double gain[3 * FK_MAX_E];  /* row-major (3, e) for the rows in gain_rows, 1/s */
    int gain_rows;              /* bit mask of the rows of `gain`; -1: none yet */
    double gain_x[3];           /* rad, attitude at the last refresh */
    double since_refresh_t;     /* s */
    long since_refresh_steps;
} fk_state;

/* Scratch memory of the gain computation; not part of the state, never checkpointed. */
typedef struct fk_workspace {
    double K[FK_MAX_KKT * FK_MAX_KKT];
    double Z[FK_MAX_KKT * FK_L];
    int piv[FK_MAX_KKT];
    double P[FK_MAX_NM * FK_MAX_NM];     /* integration matrix */
    double PLPT[FK_MAX_NM * FK_MAX_NM];  /* P L_M P^T */
    double X[FK_L * FK_MAX_NM * FK_L];   /* state coefficients for the l unit initial states */
    double U[FK_MAX_E * FK_MAX_NM * FK_L]; /* control coefficients for the l unit initial states */
} fk_workspace;

/* Calibrations the FMU applies before the estimator. */
typedef struct fk_calibration {
    double gyro_bias[3];     /* rad/s, true rate = measured - bias */
    double hard_iron[3];     /* uT */
    double soft_iron[9];     /* row-major 3x3: calibrated m = soft_iron (m - hard_iron) */
    double swing[5];         /* rad: a, b, c, d, e */
    double min_gps_speed;    /* m/s */
} fk_calibration;

/* ---- life cycle ---- */
void fk_default_params(fk_params *p);
/* 0 when p is usable, else FK_ERR_PARAM with the reason in message. */
int fk_check_params(const fk_params *p, char *message, size_t size);
/* The state at initialisation with attitude x0: x = normalize_euler(x0), sigma = diag(sigma0),
 * no gain yet, gain_x = x0. */
void fk_init_state(const fk_params *p, const double x0[3], fk_state *s);
int fk_measurement_size(const fk_params *p);
int fk_heading_row(const fk_params *p);
int fk_accel_rows(const fk_params *p);   /* bit mask */

/* One estimator step (ekf_step or bplpo_step). y: the full measurement (ahrs.measurement_vector),
 * rows: bit mask of the present rows; nu_full (4): the NaN-padded innovation (may be NULL);
 * flags: FK_FLAG_* (may be NULL). On error the state is left unchanged. */
int fk_step(const fk_params *p, fk_state *s, fk_workspace *w, double dt, const double omega_measured[3],
            const double bias[3], const double y[4], int rows, double nu_full[4], int *flags);
/* The (3, 4) gain NaN-padded at the absent rows (the estimators' "gain" output). */
void fk_padded_gain(const fk_params *p, const fk_state *s, double out[12]);
/* The full measurement y of the model from specific force f and heading (ahrs.measurement_vector). */
void fk_measurement_vector(const fk_params *p, const double f[3], double heading, double y[4]);

/* The estimators' driver (_euler_common.EulerEstimator) for one heading port and initial = "given",
 * over n samples. t (n,), gyro (n,3) measured rate, accel (n,3), bias (n,3) or NULL (zero),
 * heading (n,) and heading_valid (n,) or NULL (no heading aid), aid_code: the code a used heading
 * reports (1 GPS, 2 magnetometer). Outputs per sample: x (n,3), nu (n,4), norm (n,), aid (n,),
 * gain (n,12), emitted (n,) = 1 where the driver outputs a row (0 while not initialised); any may be
 * NULL. The state at return is the state after the last sample. Returns FK_OK or the first error.
 * A NaN gyro sample repeats the previous output without stepping, as the Python driver does. */
typedef struct fk_driver {
    int initialised;
    double t_prev;
    double accel[3];
    double accel_t;          /* -inf: none */
    double heading_t;        /* time of the last valid heading sample, -inf: none */
    int pending;             /* 1 while a heading sample waits for its gyro step */
    double pending_heading;  /* rad */
} fk_driver;
void fk_driver_init(fk_driver *d);
int fk_run(const fk_params *p, fk_state *s, fk_workspace *w, fk_driver *d, const double x0[3],
           double max_dt, double aid_timeout, int aid_code, long n, const double *t, const double *gyro,
           const double *accel, const double *bias, const double *heading, const double *heading_valid,
           double *x_out, double *nu_out, double *norm_out, double *aid_out, double *gain_out,
           double *emitted, long *failed_at);

/* n pre-resolved steps in a row (the loop of fk_step): dt (n,), omega_measured (n,3), bias (n,3),
 * y (n,4), rows (n,) bit masks. Outputs x (n,3), nu (n,4), gain (n,12) padded, flags (n,); any may
 * be NULL. Stops at the first failing step (index in *failed_at). */
int fk_steps(const fk_params *p, fk_state *s, fk_workspace *w, long n, const double *dt,
             const double *omega_measured, const double *bias, const double *y, const int *rows,
             double *x_out, double *nu_out, double *gain_out, int *flags_out, long *failed_at);

/* sizeof of the structs, for bindings that mirror them: 0 fk_params, 1 fk_state, 2 fk_workspace,
 * 3 fk_driver, 4 fk_calibration */
size_t fk_struct_size(int which);

/* ---- calibrations and the heading aid (FMU) ---- */
void fk_calibrate_gyro(const fk_calibration *c, const double raw[3], double out[3]);
/* Tilt-compensated, swing-corrected magnetometer heading (rad, wrapped to (-pi, pi]) with roll and
 * pitch levelled from the specific force. Returns 0 when the calibrated field's horizontal part is
 * zero or anything is not finite (no heading), 1 otherwise. */
int fk_mag_heading(const fk_calibration *c, const double mag[3], const double accel[3], double *heading);

/* ---- the model and the hybrid-function machinery (exposed for tests) ---- */
double fk_wrap_pi(double a);
void fk_normalize_euler(const double x[3], double out[3]);
void fk_euler_to_quat(const double x[3], double q[4]);
/* cos pitch with |.| >= cos_min (sign kept); *engaged = 1 when clamped */
double fk_guarded_cos(double theta, double cos_min, int *engaged);
void fk_kinematics(const double x[3], const double w[3], double cos_min, double f[3]);
void fk_kinematics_jacobian(const double x[3], const double w[3], double cos_min, double F[9]);
void fk_input_matrix(const double x[3], double cos_min, double B[9]);
void fk_accel_roll_pitch(const double f[3], double *roll, double *pitch);
void fk_integration_matrix(int N, int M, double tf, double *P);
void fk_gram_diagonal(int N, int M, double tf, double *d);
/* LU with partial pivoting, in place; A (n, n), B (n, nrhs) overwritten with the solution. */
int fk_lu_solve(int n, double *A, int nrhs, double *B, int *piv);
/* Observer gain by the dual hybrid-function LQ problem with time reversal (lq.observer_gain with
 * constant F, H): F (l, l), H (e, l), W (l, l) = Gw Qw Gw^T, Rv (e, e), Sigma0 (l, l), horizon T.
 * Outputs L (l, e) and Sigma (l, l). */
int fk_observer_gain(fk_workspace *w, const double *F, const double *H, int e, const double *W,
                     const double *Rv, const double *Sigma0, double T, int N, int M, double *L,
                     double *Sigma);

#ifdef __cplusplus
}
#endif
#endif
