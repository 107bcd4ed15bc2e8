/*
 * fusionkit observer core (C99): the Euler-angle AHRS model, the discrete EKF and the BPLPO
 * hybrid-function observer (Keighobadi et al., ISA Transactions 2021), and the sensor calibrations
 * the FMU applies before the estimator.
 *
 * Reference: docs/bplpo-math.md (sections 2 to 6). The order of operations follows
 * the Python estimators (fusionkit/estimators/ekf.py, bplpo.py, fusionkit/math/lq.py) so that both
 * give the same estimate to 1e-9 rad; tests/fmu/test_c_core.py holds them together.
 *
 * Memory: nothing here allocates. The caller owns, per filter, one fk_params, one fk_state (the whole
 * evolving state: copy it to checkpoint) and one fk_workspace (scratch of the dense KKT gain,
 * fk_observer_gain_kkt, sized by the compile-time maxima FK_MAX_N, FK_MAX_M: about 0.8 MB; the
 * estimators' structured gain solver works on the stack and does not touch it); there is no global
 * state, so any number of filters run side by side.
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
    FK_ERR_SINGULAR = 3, /* a linear system could not be solved */
    FK_NOT_IN_ORDER = 4  /* fk_drive_window: a stream is not in time order; nothing was done */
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

/* n pre-resolved steps in a row (the loop of fk_step): dt (n,), omega_measured (n,3), bias (n,3),
 * y (n,4), rows (n,) bit masks. Outputs x (n,3), nu (n,4), gain (n,12) padded, flags (n,); any may
 * be NULL. Stops at the first failing step (index in *failed_at). */
int fk_steps(const fk_params *p, fk_state *s, fk_workspace *w, long n, const double *dt,
             const double *omega_measured, const double *bias, const double *y, const int *rows,
             double *x_out, double *nu_out, double *gain_out, int *flags_out, long *failed_at);

/* The estimators' whole driver (_euler_common.EulerEstimator.process) over the record streams of the
 * five input ports: every heading-aid rule of paper Eq. 9 with both heading ports, initial = "rest"
 * (roll and pitch from the mean specific force over init_duration, heading from the first aid) or
 * "given", NaN skipping and counting, gaps, and the three outputs in the plugin's record layout. The
 * state (fk_state + fk_drive_state) carries over between calls, so a run split into windows equals an
 * unbroken one. */
enum fk_port { FK_PORT_ACCEL = 0, FK_PORT_GPS = 1, FK_PORT_MAG = 2, FK_PORT_BIAS = 3, FK_PORT_GYRO = 4,
               FK_N_PORTS = 5 };   /* _euler_common.PRIORITY: the order of events at equal times */
/* counters (the plugin's ctx.count names in the comments) */
enum fk_count { FK_C_ACCEL_NAN = 0 /* accel.nan */, FK_C_GPS_NAN /* gps_heading.nan */,
                FK_C_GPS_INVALID /* gps_heading.invalid */, FK_C_MAG_NAN /* mag_heading.nan */,
                FK_C_MAG_INVALID /* mag_heading.invalid */, FK_C_BIAS_NAN /* gyro_bias.nan */,
                FK_C_GYRO_NAN /* gyro.nan */, FK_C_GYRO_NON_INCREASING /* gyro.non_increasing */,
                FK_C_GYRO_GAP /* gyro.gap */, FK_C_PITCH_GUARD /* pitch_guard */,
                FK_C_CEILING /* covariance_ceiling */, FK_C_REFRESHES /* gain_refreshes */, FK_N_COUNTS };
/* row flags, besides FK_FLAG_* of the step */
#define FK_ROW_GAP 8              /* the interval exceeded max_dt (the step used max_dt) */
#define FK_ROW_INIT 16            /* the row completing the initialisation */
#define FK_ROW_INIT_NO_HEADING 32 /* ... without a heading aid: the heading started at 0 */

/* One input stream: n samples at times t (non-decreasing, unless the caller passes the event order),
 * row k's values at v + k * stride; col: first value column (x of a vector, the heading of a heading
 * record), col_valid: the valid column of a heading record. n = 0 for an absent port. */
typedef struct fk_stream {
    long n;
    const double *t;
    const double *v;
    long stride;
    int col;
    int col_valid;
} fk_stream;

typedef struct fk_drive_config {
    double max_dt;          /* s */
    double aid_timeout;     /* s */
    double init_duration;   /* s */
    int initial_rest;       /* 1: "rest", 0: "given" */
    double x0[3];           /* rad, initial_attitude for "given" */
} fk_drive_config;

/* the driver's view of the input streams between steps (_euler_common._Inputs) */
typedef struct fk_drive_state {
    int initialised;
    double t_prev;
    int have_accel;
    double accel[3];
    double accel_t;
    double bias[3];
    int pending[2];             /* GPS, magnetometer: a sample waits for its gyro step */
    double pending_heading[2];  /* rad */
    double last_valid_t[2];     /* s, -inf: none */
    int have_first_accel;
    double first_accel_t;
    double accel_sum[3];
    long accel_n;
    int have_first_heading;
    double first_heading;
    int have_trig;              /* 1 when trig holds sin, cos of roll and of pitch at the current x */
    double trig[4];
} fk_drive_state;

/* outputs, one row per emitted gyro sample (at most the gyro count); any pointer may be NULL */
typedef struct fk_drive_out {
    double *t;           /* (n,) s */
    double *attitude;    /* (n, 7) roll, pitch, heading, quaternion w x y z */
    double *innovation;  /* (n, 6) nu0..nu3, norm, aid */
    double *gain;        /* (n, 12) */
    int *flags;          /* (n,) FK_FLAG_* | FK_ROW_* */
    double *dt;          /* (n,) the raw gyro interval, s (NaN on rows without a step) */
} fk_drive_out;

void fk_drive_init(fk_drive_state *d);
/* ev_port, ev_row: the event order (port, row) of n_events events, or NULL to merge the time-sorted
 * streams here (same order). counts (FK_N_COUNTS) are incremented. *n_rows: rows written;
 * *failed_t: the gyro time of a failing step (the return value is then its status). */
int fk_drive(const fk_params *p, fk_state *s, fk_workspace *w, fk_drive_state *d, const fk_drive_config *c,
             const fk_stream streams[FK_N_PORTS], long n_events, const int *ev_port, const long *ev_row,
             fk_drive_out *o, long *n_rows, long counts[FK_N_COUNTS], double *failed_t);
/* fk_drive over time-sorted streams, with what a binding would otherwise check per window in its own
 * language: returns FK_NOT_IN_ORDER, having done nothing, when a stream's times are not non-decreasing
 * (the caller then passes the event order to fk_drive); counts are zeroed first; *flags_or gets the OR
 * of the written rows' flags, so that a caller looks at the rows only when one is flagged. */
int fk_drive_window(const fk_params *p, fk_state *s, fk_workspace *w, fk_drive_state *d, const fk_drive_config *c,
                    const fk_stream streams[FK_N_PORTS], fk_drive_out *o, long *n_rows, long counts[FK_N_COUNTS],
                    double *failed_t, int *flags_or);
/* fk_drive_window with its arguments in one struct: a binding whose per-argument conversion costs
 * microseconds (ctypes) passes one pointer per window */
typedef struct fk_window_call {
    const fk_params *p;
    fk_state *s;
    fk_workspace *w;
    fk_drive_state *d;
    const fk_drive_config *c;
    const fk_stream *streams;
    fk_drive_out *o;
    long *n_rows;
    long *counts;
    double *failed_t;
    int *flags_or;
} fk_window_call;
int fk_drive_window_call(const fk_window_call *a);

/* sizeof of the structs, for bindings that mirror them: 0 fk_params, 1 fk_state, 2 fk_workspace,
 * (3 unused), 4 fk_calibration, 5 fk_drive_state, 6 fk_drive_config, 7 fk_stream, 8 fk_drive_out,
 * 9 fk_tilt_config, 10 fk_tilt_call */
size_t fk_struct_size(int which);
/* hash of the sources this library was built from ("" when not recorded) */
const char *fk_source_hash(void);
/* the one text of each enum fk_status (the FMU's log messages and the Python binding's errors) */
const char *fk_status_text(int status);

/* ---- calibrations and the heading aid (FMU) ---- */
void fk_calibrate_gyro(const fk_calibration *c, const double raw[3], double out[3]);
/* Tilt-compensated, swing-corrected magnetometer heading (rad, wrapped to (-pi, pi]) with roll and
 * pitch levelled from the specific force. Returns 0 when the calibrated field's horizontal part is
 * zero or anything is not finite (no heading), 1 otherwise. */
int fk_mag_heading(const fk_calibration *c, const double mag[3], const double accel[3], double *heading);

/* ---- the tilt_heading node's C backend (fusionkit/native/tilt.py) ---- */
/* The node's params; width: values per tilt row (3 accel, 7 attitude); roll_col, pitch_col: the attitude
 * record's roll and pitch columns (from_attitude only). */
typedef struct fk_tilt_config {
    int from_attitude;       /* 0: roll and pitch levelled from the accelerometer (and the |f| test) */
    int width;
    int roll_col, pitch_col;
    double declination;      /* rad, added to the heading */
    double gravity;          /* m/s^2 */
    double accel_tolerance;  /* m/s^2: valid only when | |f| - gravity | <= this */
    double max_age;          /* s: the tilt record may be at most this old */
} fk_tilt_config;
/* the node's counters (tilt_heading.py's names), in order */
enum fk_tilt_count { FK_TILT_NO_TILT, FK_TILT_NOT_GRAVITY, FK_TILT_INVALID, FK_TILT_N_COUNTS };
#define FK_HEADING_SOURCE_MAG 2.0
/* One window: n magnetometer rows (t, mag with row stride mag_stride, in doubles) and the window's n_tilt
 * tilt rows (tilt_t, tilt_v with row stride tilt_stride); *hold_t, hold_v[width]: the latest tilt record of
 * the windows before (t = -inf, values NaN before any), replaced by this window's last. out (n, 3): heading,
 * valid, source per magnetometer row; counts[FK_TILT_N_COUNTS] are added to. */
typedef struct fk_tilt_call {
    const fk_tilt_config *c;
    long n;
    const double *t;
    const double *mag;
    long mag_stride;
    long n_tilt;
    const double *tilt_t;
    const double *tilt_v;
    long tilt_stride;
    double *hold_t;
    double *hold_v;
    double *out;
    long *counts;
} fk_tilt_call;
/* tilt_heading.TiltHeading.process over a window: the zero-order hold of the tilt stream at the magnetometer
 * times (LatestHold.lookup), the heading of fk_mag_heading's per-sample function, the declination and the
 * wrap as numpy computes them, the validity masks and the counters. FK_ERR_INPUT (nothing written, the hold
 * unchanged) when the tilt times are not non-decreasing from *hold_t on (the caller's numpy path decides). */
int fk_tilt_heading(const fk_tilt_call *a);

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
 * constant F, H): F (l, l), H (e, l), W (l, l) = Gw Qw Gw^T, Rv (e, e) symmetric positive definite,
 * Sigma0 (l, l), horizon T. Outputs L (l, e) and Sigma (l, l). By the structured solver
 * (lq method="structured", the estimators' default): N solves of size 2 l; w is not used (may be NULL). */
int fk_observer_gain(fk_workspace *w, const double *F, const double *H, int e, const double *W,
                     const double *Rv, const double *Sigma0, double T, int N, int M, double *L,
                     double *Sigma);
/* The same gain by the dense KKT system ((2 l + e) N M unknowns; lq method="dense"), kept as the
 * independent cross-check of the structured solver and for the gain-cost comparison. */
int fk_observer_gain_kkt(fk_workspace *w, const double *F, const double *H, int e, const double *W,
                         const double *Rv, const double *Sigma0, double T, int N, int M, double *L,
                         double *Sigma);

#ifdef __cplusplus
}
#endif
#endif
