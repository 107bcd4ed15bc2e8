/*
 * The neutral model interface between the observer core (core/include/observer.h) and the FMI 2.0 / 3.0 entry points
 * (fmi2_wrapper.c, fmi3_wrapper.c), in the manner of modelica/Reference-FMUs: the wrappers translate
 * types and callbacks; every state check, value check and the co-simulation step live here once.
 *
 * Instance life cycle (FMI 2 and FMI 3 co-simulation alike):
 *   Instantiated -> (enter) InitializationMode -> (exit) StepMode -> (terminate) Terminated
 *   any non-fatal state -> (reset) Instantiated; a failed step -> Error (reset or restore a checkpoint).
 */
#ifndef FUSIONKIT_MODEL_H
#define FUSIONKIT_MODEL_H

#include <stddef.h>

#include "observer.h"

/* status codes: the same numbers as fmi2Status and fmi3Status */
typedef enum { FK_S_OK = 0, FK_S_WARNING = 1, FK_S_DISCARD = 2, FK_S_ERROR = 3, FK_S_FATAL = 4 } fk_fmi_status;

/* instance states, as bits so that a call can list where it is allowed */
typedef enum {
    FK_ST_INSTANTIATED = 1 << 0,
    FK_ST_INITIALIZATION = 1 << 1,
    FK_ST_STEP = 1 << 2,
    FK_ST_TERMINATED = 1 << 3,
    FK_ST_ERROR = 1 << 4,
    FK_ST_FATAL = 1 << 5
} fk_fmi_state;

/* variable access kinds (the tables of fk_variables.h) */
enum { FK_FIXED = 0, FK_TUNABLE = 1, FK_INPUT = 2, FK_OUTPUT = 3, FK_INDEPENDENT = 4,
       FK_AID_INPUT = 5 /* an input that may be NaN: an aid value while its valid flag is false, or no magnetometer */ };

/* The estimator family of this FMU: FK_QUATERNION, set in the generated fk_variables.h (0: the Euler pair
 * ekf / bplpo of observer.h; 1: mekf / bplpo quaternion of quaternion.h). */
#include "fk_variables.h"
#ifndef FK_QUATERNION
#define FK_QUATERNION 0
#endif
#if FK_QUATERNION
#include "quaternion.h"
typedef fkq_workspace fk_family_workspace;
#else
typedef fk_workspace fk_family_workspace;
#endif

/* Everything a checkpoint (get/set FMU state) saves. */
typedef struct fk_model_data {
#if FK_QUATERNION
    fkq_params qp;
    fkq_state qs;
    fk_calibration cal;      /* gyro_bias, hard_iron, soft_iron used */
    int use_magnetometer;    /* the node's mag port is connected */
    int use_mag_heading;     /* the node's mag_heading port is connected */
    struct {
        double gyro[3], accel[3], mag[3];
        int mag_valid;
        double gps[FKQ_GPS_WIDTH - 1];   /* course, speed, vn, ve, vd: a gps record without its valid field */
        int gps_valid;
        double mag_heading;              /* rad; NaN: no heading record at this communication point */
        int mag_heading_valid;           /* the heading record's valid field */
    } u;                     /* inputs */
    struct {
        double att[FKQ_ATTITUDE], bias[FKQ_BIAS], status[FKQ_STATUS];
        double estimate_time;   /* s, the stamp of the samples the outputs belong to */
    } y;                     /* outputs */
#else
    fk_params p;
    fk_calibration cal;
    fk_state s;
    double x0[3];            /* rad, initial roll, pitch, heading */
    double aid_timeout;      /* s */
    int use_magnetometer;
    struct {
        double gyro[3], accel[3], mag[3];
        double heading_aid, gps_course, gps_speed;
        int heading_aid_valid, gps_valid;
    } u;                     /* inputs */
    struct {
        double roll, pitch, heading, q[4], innovation_norm;
        double estimate_time;   /* s, the stamp of the samples the outputs belong to */
        int aid;
    } y;                     /* outputs */
    fk_drive_state drive;    /* the core's driver (fk_drive): input handling and Eq. 9 between steps */
#endif
    double max_dt;           /* s: a longer communication step returns a warning (fk_do_step) */
    double time;             /* s */
    int consumed;            /* the inputs of communication point `time` went into the estimate */
    long steps;
} fk_model_data;

typedef void (*fk_logger)(void *env, const char *instance_name, fk_fmi_status status, const char *category,
                          const char *message);
typedef void *(*fk_alloc)(size_t n, size_t size);
typedef void (*fk_free_fn)(void *p);

typedef struct fk_instance {
    int state;                   /* fk_fmi_state */
    char name[128];
    int logging_on;
    int log_calls;
    fk_logger logger;
    void *logger_env;
    fk_alloc alloc;
    fk_free_fn free_memory;
    fk_model_data d;
    fk_family_workspace *w;      /* allocated once at instantiation; derived and scratch, never checkpointed */
} fk_instance;

/* a checkpoint */
typedef struct fk_snapshot {
    unsigned magic;
    int state;
    fk_model_data d;
} fk_snapshot;

const char *fk_state_name(int state);
/* NULL if memory is short or the token does not match (the reason is logged) */
fk_instance *fk_instantiate(const char *name, const char *token, fk_logger logger, void *env, int logging_on,
                            fk_alloc alloc, fk_free_fn free_memory);
void fk_free_instance(fk_instance *m);
void fk_log(fk_instance *m, fk_fmi_status status, const char *category, const char *fmt, ...);
/* FK_S_OK when `function` is allowed in the instance's state (a mask of fk_fmi_state), else logs why */
fk_fmi_status fk_allowed(fk_instance *m, const char *function, int states);
fk_fmi_status fk_set_debug_logging(fk_instance *m, int on, size_t n, const char *const categories[]);

fk_fmi_status fk_enter_initialization(fk_instance *m, double start_time);
fk_fmi_status fk_exit_initialization(fk_instance *m);
fk_fmi_status fk_do_step(fk_instance *m, double t, double h);
fk_fmi_status fk_terminate(fk_instance *m);
fk_fmi_status fk_reset(fk_instance *m);

fk_fmi_status fk_get_real(fk_instance *m, const char *f, const unsigned *vr, size_t n, double *v);
fk_fmi_status fk_get_integer(fk_instance *m, const char *f, const unsigned *vr, size_t n, int *v);
fk_fmi_status fk_get_boolean(fk_instance *m, const char *f, const unsigned *vr, size_t n, int *v);
fk_fmi_status fk_set_real(fk_instance *m, const char *f, const unsigned *vr, size_t n, const double *v);
fk_fmi_status fk_set_integer(fk_instance *m, const char *f, const unsigned *vr, size_t n, const int *v);
fk_fmi_status fk_set_boolean(fk_instance *m, const char *f, const unsigned *vr, size_t n, const int *v);

fk_fmi_status fk_get_fmu_state(fk_instance *m, void **snapshot);
fk_fmi_status fk_set_fmu_state(fk_instance *m, const void *snapshot);
fk_fmi_status fk_free_fmu_state(fk_instance *m, void **snapshot);
size_t fk_serialized_size(void);
fk_fmi_status fk_serialize(fk_instance *m, const void *snapshot, char *buffer, size_t size);
fk_fmi_status fk_deserialize(fk_instance *m, const char *buffer, size_t size, void **snapshot);

#endif
