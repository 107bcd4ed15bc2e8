/*
 * fusionkit quaternion core (C99): the quaternion estimator family, `mekf` (multiplicative EKF) and
 * `bplpo` with `model: quaternion` (the dual hybrid-function observer gain), on the multiplicative
 * error-state model of fusionkit/models/quaternion.py.
 *
 * It mirrors the numpy reference function by function, under the same names where sensible:
 * fusionkit/estimators/_quaternion_common.py (the event loop, RestDetector, MagFieldReference, GpsAid,
 * _on_gyro, _on_accel, _on_mag, _on_gps, _gps_tilt, _on_heading, _initialize, _emit), mekf.py (Mekf.predict, Mekf.correct, inv_small),
 * bplpo_quaternion.py (QuaternionBplpo.on_availability, _refresh, correct) and the structured solver of
 * fusionkit/math/lq.py (_value_matrix_structured). A change to the reference is ported here function by
 * function; tests/estimators/test_quaternion_c.py holds the two together (attitude 1e-9 rad, bias
 * 1e-12 rad/s, status flags identical).
 *
 * Memory: nothing here allocates. The caller owns one fkq_params (the settings), one fkq_state (the
 * whole evolving state: copy it to checkpoint, restore it to resume) and one fkq_workspace (what is
 * derived from the params once, by fkq_init_workspace, plus scratch; never checkpointed). No global
 * state: any number of filters run side by side.
 *
 * Two ways in, for a Python window or an FMU's doStep alike:
 *   - fkq_drive: the merged gyro / accel / mag / gps / mag_heading streams of a window in time order (ties
 *     in that order, as records.merge_order), one output row per gyro sample;
 *   - fkq_gyro / fkq_accel / fkq_mag / fkq_gps / fkq_heading per sample, and fkq_row to write the row of the last gyro sample
 *     (what fkq_drive does between events; the caller emits a row before the first event whose time is
 *     after the pending gyro sample's, and at the end).
 *
 * Frames and units: NED navigation, FRD body, rad, rad/s, m/s^2, uT, s. q = [w, x, y, z] rotates body
 * vectors into NED. Matrices are row-major.
 */
#ifndef FUSIONKIT_QUATERNION_H
#define FUSIONKIT_QUATERNION_H

#include <stddef.h>

#ifdef __cplusplus
extern "C" {
#endif

#define FKQ_MAX_M 8        /* hybrid_order limit (the Python param's maximum) */
#define FKQ_MAX_N 64       /* hybrid_intervals limit */
#define FKQ_GAP_FACTOR 3.0   /* a gyro interval over this many times the previous one: a gap (GAP_FACTOR) */
#define FKQ_LEVEL_MAX_ITERATIONS 50   /* level_to_gravity: most fixed-point steps (LEVEL_MAX_ITERATIONS) */

enum fkq_estimator { FKQ_MEKF = 0, FKQ_BPLPO = 1 };
enum fkq_status { FKQ_OK = 0, FKQ_ERR_PARAM = 1, FKQ_ERR_SINGULAR = 3, FKQ_ERR_UNSORTED = 4 };

/* measurement channels (bplpo_quaternion.CHANNELS order); also the bits of fkq_state.active */
enum fkq_channel { FKQ_ACCEL = 0, FKQ_MAG = 1, FKQ_COURSE = 2, FKQ_REST = 3, FKQ_N_CHANNELS = 4 };

/* The common parameters (_quaternion_common.COMMON_PARAMS) and bplpo's three, canonical units. */
typedef struct fkq_params {
    int estimator;                 /* FKQ_MEKF or FKQ_BPLPO */
    double gravity;                /* m/s^2 */
    double gyro_noise;             /* rad/s/sqrt(Hz) */
    double gyro_scale_noise;       /* sqrt(s): rate noise density sqrt(gyro_noise^2 + (this |omega|)^2) */
    double gyro_bias_noise;        /* rad/s/sqrt(s) */
    double gyro_bias_sigma0;       /* rad/s */
    double accel_noise;            /* m/s^2/sqrt(Hz) */
    double accel_filter_time;      /* s */
    double accel_dynamic_time;     /* s */
    double accel_gate;             /* m/s^2 */
    double mag_noise;              /* rad sqrt(s) */
    double declination;            /* rad */
    double mag_disturbance_time;   /* s */
    double mag_norm_threshold;     /* relative: scale of the mismatch measure */
    double mag_dip_threshold;      /* rad: scale of the mismatch measure */
    double mag_ref_time;           /* s */
    double mag_current_time;       /* s */
    double mag_new_field_time;     /* s, a time constant */
    double mag_new_field_min_rate; /* rad/s */
    double mag_timeout;            /* s */
    double gps_min_speed;          /* m/s */
    double gps_velocity_noise;     /* m/s */
    double gps_course_noise;       /* rad */
    double gps_lever_arm;          /* m, body x, ahead of the non-skidding point */
    double gps_timeout;            /* s */
    double gps_course_gate;        /* chi-square (1 dof) of a course innovation over its predicted variance */
    double accel_bias_sigma0;      /* m/s^2; 0: the accelerometer bias is not estimated (mekf only) */
    double accel_bias_noise;       /* m/s^2/sqrt(s) */
    double rest_gyro_threshold;    /* rad/s */
    double rest_max_rate;          /* rad/s */
    double rest_accel_threshold;   /* m/s^2 */
    double rest_filter_time;       /* s */
    double rest_min_time;          /* s */
    double rest_gyro_noise;        /* rad/s/sqrt(Hz) */
    double gyro_gap_noise;         /* rad/s/sqrt(s); 0: no model of an unmeasured gyro stretch */
    double gps_velocity_correlation_time; /* s; 0: white GPS velocity error (course_variance) */
    /* bplpo only */
    int gain_refresh_steps;        /* gyro samples between refreshes, >= 1 */
    int hybrid_order;              /* M, 1..FKQ_MAX_M */
    int hybrid_intervals;          /* N, 1..FKQ_MAX_N */
} fkq_params;

/* RestDetector */
typedef struct fkq_rest {
    int have_gyro_lp, have_accel_lp;
    double gyro_lp[3], accel_lp[3];
    double last_gyro_violation, last_accel_violation;   /* s, -inf: none */
} fkq_rest;

/* MagFieldReference */
typedef struct fkq_mag_reference {
    double ref_norm, ref_dip;      /* uT, rad; NaN until the first sample */
    double earth_norm, earth_dip;  /* uT, rad: learnt from samples clean against it alone, never a new field */
    double cur_norm, cur_dip;      /* the recent field (low-pass, mag_current_time); NaN until the first sample */
    double age;                    /* s of samples seen */
    double new_time;               /* s of evidence for a new field */
    double trust;                  /* mag_noise^2 / noise density of the last sample */
} fkq_mag_reference;

/* GpsAid */
typedef struct fkq_gps_aid {
    double t_fix;                  /* s, NaN: none */
    double speed;                  /* m/s */
    double velocity[3];            /* NED, m/s */
    double t_course_used;          /* s, -inf: none */
    double course_r;               /* rad^2 s, NaN: none */
    int seen;                      /* a GPS record (valid or not) has arrived: rest needs the GPS's word */
} fkq_gps_aid;

/* bplpo_quaternion.ChannelGain */
typedef struct fkq_gain {
    double L[6 * 3];   /* (6, e) row-major, e = 3 (accel, rest) or 1 (mag, course) */
    double Rc;         /* noise density at the refresh */
    double R_ref[9];   /* attitude matrix at the refresh, body -> NED */
} fkq_gain;

/* Everything that evolves: CommonState, the covariance, and the bplpo gain bookkeeping. */
typedef struct fkq_state {
    int have_q;                /* 0 until the first accelerometer sample */
    double q[4];
    double b[3];               /* rad/s */
    double omega_hat[3];       /* rad/s */
    int heading_initialized;
    double t_gyro, t_accel, t_mag, t_heading;   /* s, NaN: none yet */
    double t_mag_used;               /* s, -inf: none */
    double dt_gyro;                  /* s, NaN: none */
    int accel_gated;
    int have_accel_lp;
    double accel_lp[3];              /* m/s^2, current body axes */
    double f_sum[3];                 /* integral of f dt since the last GPS fix, current body axes, m/s */
    double f_time;                   /* its duration, s */
    /* innovation_norm: the angle between measured and predicted gravity at the last tilt update (rad); NaN
     * after an accelerometer update, whose angle is acos(innovation_cos), computed only where a row is
     * written (fkq_row; fkq_drive in blocks of rows, see rows_finish in quaternion.c) */
    double innovation_norm, mag_innovation;
    double mag_r;                    /* heading noise density of the last mag sample, rad^2 s; NaN: none */
    fkq_rest rest;
    fkq_mag_reference mag;
    fkq_gps_aid gps;
    /* bplpo (these two before P: they fill gps's tail padding, and P's offset is then a multiple of 16, so
     * that the core's loads and stores of pairs of P never straddle a cache line where the state is
     * allocated on 16 bytes, as malloc does) */
    int active;                      /* bit mask of the channels in use at the last refresh */
    int gains;                       /* bit mask of the channels with a gain */
    double P[36];                    /* the filter's P or the observer's Sigma */
    fkq_gain gain[FKQ_N_CHANNELS];
    long steps;
    double horizon;                  /* s */
    long refreshes;
    long gain_singular;              /* refreshes refused: the gain's block system singular or its result not
                                      * finite (the gains, Sigma and the horizon kept; plugin count gain.singular) */
    double centripetal_lp[3];        /* low-passed omega x v (dead-reckoned speed along body x), body, m/s^2 */
    double along_lp;                 /* low-passed along-track acceleration f_x - ba_x - g h_x, m/s^2 */
    double speed;                    /* speed along body x (m/s, signed), set at a valid fix, dead-reckoned */
    double speed_sigma;              /* its 1-sigma, m/s */
    /* mekf's accelerometer bias (accel_bias_sigma0 > 0, from the first GPS record on): the error state
     * [dtheta, db, dba]'s covariance is [[P, Pba], [Pba^T, Pbb]] */
    int ba_active;
    double ba[3];                    /* m/s^2, body */
    double Pba[18];                  /* (6, 3) */
    double Pbb[9];                   /* (3, 3) */
    int tilt_leveled;                /* the tilt has been set from a GPS fix interval's gravity (gps_tilt) */
    double innovation_cos;           /* the last accelerometer update's cosine of innovation_norm, in [-1, 1] */
} fkq_state;

/* Derived once from the params (fkq_init_workspace) and scratch; not part of the state. */
typedef struct fkq_workspace {
    double pade[FKQ_MAX_M + 1];   /* lq._pade_half_coefficients(M) */
    double qg, qb;                /* gyro_noise^2, gyro_bias_noise^2 (Qw's diagonal at rest) */
    double qk;                    /* gyro_scale_noise^2: Qw's rate part is qg + qk |omega|^2 */
    double r_accel_ref;           /* accel_noise_density(gravity): the accelerometer's Rc at a refresh */
    double r_mag, r_rest;         /* mag_noise^2, rest_gyro_noise^2 */
    double r_course;              /* gps_course_noise^2 + 1e-6: the course's Rc before its first fix */
    /* the reciprocals of parameters the per-sample path divides by, and (accel_noise / gravity)^2 */
    double inv_gravity, accel_a2, inv_accel_filter_time, inv_rest_filter_time;
    double inv_mag_current_time, inv_mag_new_field_time, inv_mag_new_field_min_rate;
    double inv_mag_norm_threshold, inv_mag_dip_threshold;
} fkq_workspace;

/* counters (the plugin's ctx.count names in the comments) */
enum fkq_count { FKQ_C_NAN_GYRO = 0 /* nan_gyro */, FKQ_C_NAN_ACCEL /* nan_accel */, FKQ_C_NAN_MAG /* nan_mag */,
                 FKQ_C_GYRO_OUT_OF_ORDER /* gyro_out_of_order */, FKQ_C_ACCEL_ZERO /* accel_zero */,
                 FKQ_C_ACCEL_GATED /* accel_gated */, FKQ_C_MAG_DEGENERATE /* mag_degenerate */,
                 FKQ_C_COURSE_REJECTED /* gps.course_rejected */, FKQ_C_GYRO_GAP /* gyro.gap */, FKQ_N_COUNTS };

/* ports, in _quaternion_common.PRIORITY order (the order of events at equal times) */
enum fkq_port { FKQ_PORT_GYRO = 0, FKQ_PORT_ACCEL = 1, FKQ_PORT_MAG = 2, FKQ_PORT_GPS = 3, FKQ_PORT_HEADING = 4,
                FKQ_N_PORTS = 5 };
/* values per input row of each port (the record types): gyro, accel, mag 3; gps 6 (course, speed, vn, ve, vd,
 * valid); heading 3 (heading, valid, source). A row with a non-finite value is skipped (counted for the
 * first three ports, not for gps and mag_heading, whose NaN rows are outages); a gps row needs only speed,
 * vn, ve and valid finite (_quaternion_common.GPS_REQUIRED): an NMEA fix has no vd, a standing one no course. */
#define FKQ_GPS_WIDTH 6
#define FKQ_HEADING_WIDTH 3

/* The output records of the plugin, one row per gyro sample (records ATTITUDE, GYRO_BIAS and the
 * quaternion_status diagnostics; QuaternionEstimator._chunks): t (s); attitude (7): roll, pitch, heading
 * (rad, ZYX, rotations.quat_to_euler) and q (w x y z, sign chosen with w >= 0); bias (6): b (rad/s) and
 * its 1-sigma (rad/s); status (8): rest, accel_gated, mag_trust, mag_available, course_available,
 * innovation_norm, mag_innovation, heading_sigma. Row k of each array is written at index k (a NULL array is skipped). */
#define FKQ_ATTITUDE 7
#define FKQ_BIAS 6
#define FKQ_STATUS 8
typedef struct fkq_out {
    double *t;
    double *attitude;
    double *bias;
    double *status;
} fkq_out;

/* One input stream: n samples at times t, row k's values (the port's width) at v + k * stride. n = 0: absent. */
typedef struct fkq_stream {
    long n;
    const double *t;
    const double *v;
    long stride;
} fkq_stream;

/* ---- life cycle ---- */
void fkq_default_params(fkq_params *p);
/* 0 when p is usable, else FKQ_ERR_PARAM with the reason in message. */
int fkq_check_params(const fkq_params *p, char *message, size_t size);
void fkq_init_workspace(const fkq_params *p, fkq_workspace *w);
void fkq_init_state(fkq_state *s);

/* ---- per sample (the handlers of QuaternionEstimator.process) ---- */
/* Returns 1 when the sample produces an output row (the row is written by fkq_row), 0 otherwise. */
int fkq_gyro(const fkq_params *p, const fkq_workspace *w, fkq_state *s, double t, const double g[3],
             long counts[FKQ_N_COUNTS]);
void fkq_accel(const fkq_params *p, const fkq_workspace *w, fkq_state *s, double t, const double f[3],
               long counts[FKQ_N_COUNTS]);
void fkq_mag(const fkq_params *p, const fkq_workspace *w, fkq_state *s, double t, const double m[3],
             long counts[FKQ_N_COUNTS]);
/* g: one gps record (course, speed, vn, ve, vd, valid); ignored unless speed, vn, ve, valid are finite (course
 * NaN: no heading aid; vd NaN: vertical acceleration taken as 0, _quaternion_common.gps_acceleration) */
void fkq_gps(const fkq_params *p, const fkq_workspace *w, fkq_state *s, double t, const double g[FKQ_GPS_WIDTH],
             long counts[FKQ_N_COUNTS]);
/* h: one heading record (heading, valid, source) of the mag_heading port; a non-finite record is ignored */
void fkq_heading(const fkq_params *p, const fkq_workspace *w, fkq_state *s, double t,
                 const double h[FKQ_HEADING_WIDTH], long counts[FKQ_N_COUNTS]);
/* Row k of the outputs, for the last gyro sample; has_mag: the mag or mag_heading port is connected. */
void fkq_row(const fkq_params *p, const fkq_state *s, int has_mag, const fkq_out *o, long k);

/* ---- the driver over a window ----
 * streams: FKQ_N_PORTS streams (gyro, accel, mag, gps, mag_heading). ev_port, ev_row: the event order of
 * n_events events, or NULL to merge the time-sorted streams here (in records.merge_order's order); then a
 * stream whose times decrease (or are NaN) is refused with FKQ_ERR_UNSORTED before any event, the state
 * untouched (the caller passes merge_order's order instead). has_mag:
 * the mag or mag_heading port is connected (the status record's mag_available is 0 without).
 * o: room for at least streams[FKQ_PORT_GYRO].n rows; *n_rows: rows written. counts are
 * incremented. The state carries over between calls: a run split into windows equals an unbroken one. */
int fkq_drive(const fkq_params *p, const fkq_workspace *w, fkq_state *s, const fkq_stream streams[FKQ_N_PORTS],
              int has_mag, long n_events, const int *ev_port, const long *ev_row, const fkq_out *o, long *n_rows,
              long counts[FKQ_N_COUNTS]);

/* ---- pieces exposed for tests ---- */
/* Sigma (6x6) and L (6 x e) = Sigma H^T Rv^-1 of lq.observer_gain(F, H, G, Qw, diag(rv), Sigma0, T, N, M)
 * for the quaternion model at the rate omega_hat; H (e x 6) row-major, rv (e,), 1 <= e <= FKQ_MAX_ROWS. */
#define FKQ_MAX_ROWS 8
int fkq_observer_gain(const fkq_params *p, const fkq_workspace *w, const double omega_hat[3], int e,
                      const double *H, const double *rv, const double Sigma0[36], double T, double Sigma[36],
                      double *L);

/* Mekf.correct of the C core for one channel's update on the attitude q and the covariance P (6x6, symmetric,
 * updated in place), for tests against the reference: channel FKQ_ACCEL (the tilt update, H = [accel_jacobian(q),
 * 0], nu (3)), FKQ_MAG or FKQ_COURSE (the heading update, H = [d^T, 0], nu (1)), FKQ_REST (the bias at rest,
 * H = [0, I], nu (3)); the measurement noise r / dt; dx (6) the correction. FKQ_ERR_PARAM for another channel. */
int fkq_mekf_correct(const double q[4], double P[36], int channel, const double *nu, double r, double dt,
                     double dx[6]);

/* The inline replacements of libm of the per-sample path, for tests against libm: which = 0 atan2(a, b),
 * 1 asin(a), 2 acos(a), 3 cos(a) (|a| <= pi/2, a dip angle), 4 remainder(a, 2 pi), 5 sin(a) and 6 cos(a) of a
 * half step angle |a| <= 0.05 rad (NaN beyond), 7 1 / sqrt(a) (a quaternion's squared norm, by its series
 * near 1); NaN for another which. */
double fkq_libm(int which, double a, double b);

/* sizeof of the structs, for bindings that mirror them: 0 fkq_params, 1 fkq_state, 2 fkq_workspace,
 * 3 fkq_stream, 4 fkq_out */
size_t fkq_struct_size(int which);

#ifdef __cplusplus
}
#endif
#endif
