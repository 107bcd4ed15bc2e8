/*
 * The neutral model of the fusionkit FMUs: state machine, variable access, calibrations, heading-aid
 * selection and the co-simulation step. See model.h. The variable tables come from the generated
 * fk_variables.h (rendered from fusionkit/fmu/variables.py).
 */
#include "model.h"

#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <string.h>

#include "fk_variables.h"

/* The serialized state's marker: change it whenever fkq_state, fk_state or this file's snapshot struct changes layout,
 * so that a state serialized by an FMU of an older build is refused ("not a state of this FMU") instead of
 * read with its fields shifted ("FKS3": fkq_state moved its covariance to a 16-byte boundary; "FKS4": fkq_state
 * gained innovation_cos and fkq_params gps_velocity_correlation_time, 2026-12-25; "FKS5": fkq_state's
 * centripetal_lp became a vector, with along_lp, speed and speed_sigma after it, the outage's dead-reckoned speed,
 * 2026-12-25) */
#define FK_SNAPSHOT_MAGIC 0x464b5335u /* "FKS5" */

const char *fk_state_name(int state)
{
    switch (state) {
    case FK_ST_INSTANTIATED: return "Instantiated";
    case FK_ST_INITIALIZATION: return "InitializationMode";
    case FK_ST_STEP: return "StepMode";
    case FK_ST_TERMINATED: return "Terminated";
    case FK_ST_ERROR: return "Error";
    case FK_ST_FATAL: return "Fatal";
    default: return "unknown";
    }
}

void fk_log(fk_instance *m, fk_fmi_status status, const char *category, const char *fmt, ...)
{
    char buf[512];
    va_list ap;
    if (!m || !m->logger) return;
    /* errors and warnings are always reported; call traces only when asked for */
    if (status == FK_S_OK && !(m->logging_on && m->log_calls)) return;
    va_start(ap, fmt);
    vsnprintf(buf, sizeof buf, fmt, ap);
    va_end(ap);
    m->logger(m->logger_env, m->name, status, category, buf);
}

#define LOG_ERROR(m, ...) fk_log((m), FK_S_ERROR, "logStatusError", __VA_ARGS__)

fk_fmi_status fk_allowed(fk_instance *m, const char *function, int states)
{
    if (!m) return FK_S_ERROR;
    if (m->state & states) {
        fk_log(m, FK_S_OK, "logCalls", "%s", function);
        return FK_S_OK;
    }
    LOG_ERROR(m, "%s is not allowed in state %s", function, fk_state_name(m->state));
    return FK_S_ERROR;
}

/* ------------------------------------------------------------------------------------------ */
/* start values and checks                                                                     */
/* ------------------------------------------------------------------------------------------ */

static int check_max_dt(const fk_model_data *d, char *msg, size_t size)
{
    if (isfinite(d->max_dt) && d->max_dt > 0.0) return 1;
    snprintf(msg, size, "max_dt must be > 0 s, got %g", d->max_dt);
    return 0;
}

#if FK_QUATERNION

#define SET_START(vr, kind, lv, start, name) lv = start;

static void set_start_values(fk_model_data *d)
{
    memset(d, 0, sizeof *d);
    fkq_default_params(&d->qp);
    FK_REAL_VARIABLES(SET_START)
    FK_INTEGER_VARIABLES(SET_START)
    FK_BOOLEAN_VARIABLES(SET_START)
    fkq_init_state(&d->qs);
}

static int check_model_data(const fk_model_data *d, char *msg, size_t size)
{
    return fkq_check_params(&d->qp, msg, size) == FKQ_OK && check_max_dt(d, msg, size);
}

static int all_finite(const double *v, int n)
{
    for (int i = 0; i < n; i++)
        if (!isfinite(v[i])) return 0;
    return 1;
}

/* An input whose valid flag is set must be finite (NaN is accepted only while the flag is false). */
static int check_aids(const fk_model_data *d, char *msg, size_t size)
{
    const double *g = d->u.gps;
    if (d->u.mag_valid && !all_finite(d->u.mag, 3)) {
        snprintf(msg, size, "mag_valid is true but mag = [%g, %g, %g] (give a finite field, or set mag_valid false)",
                 d->u.mag[0], d->u.mag[1], d->u.mag[2]);
        return 0;
    }
    /* as the node (GPS_REQUIRED): speed and the horizontal velocity; the course may be NaN (a standing
     * receiver has none) and so may gps_vd (NMEA gives no vertical velocity) */
    if (d->u.gps_valid && !all_finite(g + 1, 3)) {
        snprintf(msg, size, "gps_valid is true but gps_speed = %g, gps_vn = %g, gps_ve = %g (give a finite "
                 "speed and horizontal velocity, or set gps_valid false; gps_course and gps_vd may be NaN: "
                 "no course, no vertical velocity)", g[1], g[2], g[3]);
        return 0;
    }
    if (d->u.mag_heading_valid && !isfinite(d->u.mag_heading)) {
        snprintf(msg, size, "mag_heading_valid is true but mag_heading = %g (give a finite heading, or set "
                 "mag_heading_valid false)", d->u.mag_heading);
        return 0;
    }
    return 1;
}

typedef struct { double t, att[FKQ_ATTITUDE], bias[FKQ_BIAS], status[FKQ_STATUS]; } drive_row;

/* The inputs as the node's port samples stamped t: the gyro (less the calibration's bias), the
 * accelerometer (a NaN one is skipped, as the node skips it), the calibrated magnetometer when mag_valid, the
 * gps record (course, speed, velocity, valid 1) when gps_valid (the node ignores an invalid fix, so no record
 * is the same), the heading record (mag_heading, mag_heading_valid, source 2) when mag_heading is finite (an
 * invalid record still times the heading samples, as in the node); the family's driver (fkq_drive) takes them
 * in the node's order at equal times (gyro, accel, mag, gps, mag_heading) and writes the gyro sample's row
 * after the others of its time, as the node does. */
static int consume_inputs(fk_instance *m, double t, drive_row *row, int *emitted, double *failed_t)
{
    fk_model_data *d = &m->d;
    double gyro[3], mag[3], dm[3], gps[FKQ_GPS_WIDTH], heading[FKQ_HEADING_WIDTH];
    const double times[1] = {t};
    fk_calibrate_gyro(&d->cal, d->u.gyro, gyro);
    for (int i = 0; i < 3; i++) dm[i] = d->u.mag[i] - d->cal.hard_iron[i];
    for (int i = 0; i < 3; i++)
        mag[i] = d->cal.soft_iron[3 * i] * dm[0] + d->cal.soft_iron[3 * i + 1] * dm[1] + d->cal.soft_iron[3 * i + 2] * dm[2];
    memcpy(gps, d->u.gps, sizeof d->u.gps);
    gps[FKQ_GPS_WIDTH - 1] = 1.0;
    heading[0] = d->u.mag_heading;
    heading[1] = d->u.mag_heading_valid ? 1.0 : 0.0;
    heading[2] = 2.0;   /* records.HEADING source: magnetometer (the driver does not read it) */
    fkq_stream st[FKQ_N_PORTS];
    memset(st, 0, sizeof st);
    st[FKQ_PORT_GYRO] = (fkq_stream){1, times, gyro, 3};
    st[FKQ_PORT_ACCEL] = (fkq_stream){1, times, d->u.accel, 3};
    if (d->use_magnetometer && d->u.mag_valid) st[FKQ_PORT_MAG] = (fkq_stream){1, times, mag, 3};
    if (d->u.gps_valid) st[FKQ_PORT_GPS] = (fkq_stream){1, times, gps, FKQ_GPS_WIDTH};
    if (d->use_mag_heading && isfinite(d->u.mag_heading))
        st[FKQ_PORT_HEADING] = (fkq_stream){1, times, heading, FKQ_HEADING_WIDTH};
    fkq_out o = {&row->t, row->att, row->bias, row->status};
    long n_rows = 0, counts[FKQ_N_COUNTS] = {0};
    (void)failed_t;
    int status = fkq_drive(&d->qp, m->w, &d->qs, st, d->use_magnetometer || d->use_mag_heading, 0, NULL, NULL, &o,
                           &n_rows, counts);
    *emitted = n_rows > 0;
    return status;
}

static void update_outputs(fk_model_data *d, const drive_row *row)
{
    memcpy(d->y.att, row->att, sizeof d->y.att);
    memcpy(d->y.bias, row->bias, sizeof d->y.bias);
    memcpy(d->y.status, row->status, sizeof d->y.status);
    d->y.estimate_time = row->t;
}

/* A row the outputs may show: finite attitude and bias. The core integrates whatever interval separates two
 * samples (the node has no gap rule); an absurd one (a communication step of 1e79 s) overflows it. */
static int row_ok(const drive_row *row)
{
    return all_finite(row->att, FKQ_ATTITUDE) && all_finite(row->bias, FKQ_BIAS);
}

/* the node's first row is its gyro sample after the first accelerometer sample: NaN outputs until then */
static void start_family(fk_instance *m)
{
    fkq_init_workspace(&m->d.qp, m->w);
    fkq_init_state(&m->d.qs);
    for (int i = 0; i < FKQ_ATTITUDE; i++) m->d.y.att[i] = NAN;
    for (int i = 0; i < FKQ_BIAS; i++) m->d.y.bias[i] = NAN;
    for (int i = 0; i < FKQ_STATUS; i++) m->d.y.status[i] = NAN;
    m->d.y.estimate_time = NAN;
}
#define ROW_REQUIRED 0
/* what a communication step longer than max_dt does to the next samples (fk_do_step's warning): the node
 * has no gap rule, so neither has the FMU */
#define GAP_CONSEQUENCE "the filter integrates the samples of t + h = %g s over the whole step, as the node does " \
                        "(the gyro's rate at t + h held over it; the attitude and its covariance drift over a gap)"

#else

#define SET_START(vr, kind, lv, start, name) lv = start;

static void set_start_values(fk_model_data *d)
{
    memset(d, 0, sizeof *d);
    fk_default_params(&d->p);   /* cos_min and sigma_max are not variables */
    FK_REAL_VARIABLES(SET_START)
    FK_INTEGER_VARIABLES(SET_START)
    FK_BOOLEAN_VARIABLES(SET_START)
    fk_drive_init(&d->drive);
    fk_init_state(&d->p, d->x0, &d->s);
}

static int check_model_data(const fk_model_data *d, char *msg, size_t size)
{
    if (fk_check_params(&d->p, msg, size) != FK_OK) return 0;
    if (!check_max_dt(d, msg, size)) return 0;
    if (!(isfinite(d->aid_timeout) && d->aid_timeout >= 0.0)) { snprintf(msg, size, "aid_timeout must be >= 0 s, got %g", d->aid_timeout); return 0; }
    if (!(isfinite(d->cal.min_gps_speed) && d->cal.min_gps_speed >= 0.0)) {
        snprintf(msg, size, "min_gps_speed must be >= 0 m/s, got %g", d->cal.min_gps_speed);
        return 0;
    }
    return 1;
}

/* ------------------------------------------------------------------------------------------ */
/* the step: the core's driver (fk_drive), the one the Python estimators run                   */
/* ------------------------------------------------------------------------------------------ */

/* One row of fk_drive's outputs. */
typedef struct {
    double t, attitude[7], innovation[6], gain[12], dt;
    int flags;
} drive_row;

/* Run the core's driver over the samples of one instant t: each of the five ports (accel, GPS heading,
 * magnetometer heading, gyro bias, gyro) gets at most one sample, which the driver takes in its port
 * order, as the Python node takes samples of equal time stamps. Returns the driver's status and the row
 * it emitted (*emitted = 0 if none). */
static int drive_instant(fk_instance *m, double t, const double *accel, const double gps[2], const double *mag2,
                         const double *bias, const double *gyro, drive_row *row, int *emitted, double *failed_t)
{
    fk_model_data *d = &m->d;
    const double times[1] = {t};
    fk_stream st[FK_N_PORTS];
    memset(st, 0, sizeof st);
#define FK_ONE(port, values, k, valid_col)                                                           \
    if (values) { st[port].n = 1; st[port].t = times; st[port].v = (values); st[port].stride = (k);   \
                  st[port].col = 0; st[port].col_valid = (valid_col); }
    FK_ONE(FK_PORT_ACCEL, accel, 3, 0)
    FK_ONE(FK_PORT_GPS, gps, 2, 1)
    FK_ONE(FK_PORT_MAG, mag2, 2, 1)
    FK_ONE(FK_PORT_BIAS, bias, 3, 0)
    FK_ONE(FK_PORT_GYRO, gyro, 3, 0)
#undef FK_ONE
    fk_drive_config c;
    memset(&c, 0, sizeof c);
    c.max_dt = d->max_dt;
    c.aid_timeout = d->aid_timeout;
    c.initial_rest = 0;   /* an FMU starts from initial_attitude; the host aligns */
    memcpy(c.x0, d->x0, sizeof c.x0);
    fk_drive_out o = {&row->t, row->attitude, row->innovation, row->gain, &row->flags, &row->dt};
    long n_rows = 0, counts[FK_N_COUNTS] = {0};
    int status = fk_drive(&d->p, &d->s, m->w, &d->drive, &c, st, 0, NULL, NULL, &o, &n_rows, counts, failed_t);
    *emitted = n_rows > 0;
    return status;
}

static void update_outputs(fk_model_data *d, const drive_row *row)
{
    d->y.roll = row->attitude[0];
    d->y.pitch = row->attitude[1];
    d->y.heading = row->attitude[2];
    memcpy(d->y.q, row->attitude + 3, sizeof d->y.q);
    d->y.aid = (int)row->innovation[5];
    /* the driver's norm is NaN on a row without innovations (the initial row); an FMU output stays finite */
    d->y.innovation_norm = isfinite(row->innovation[4]) ? row->innovation[4] : 0.0;
    d->y.estimate_time = row->t;
}

/* An aid whose valid flag is set must have finite values (NaN is accepted only while the flag is false). */
static int check_aids(const fk_model_data *d, char *msg, size_t size)
{
    if (d->u.gps_valid && !(isfinite(d->u.gps_course) && isfinite(d->u.gps_speed))) {
        snprintf(msg, size, "gps_valid is true but gps_course = %g, gps_speed = %g (give finite values, or "
                 "set gps_valid false)", d->u.gps_course, d->u.gps_speed);
        return 0;
    }
    if (d->u.heading_aid_valid && !isfinite(d->u.heading_aid)) {
        snprintf(msg, size, "heading_aid_valid is true but heading_aid = %g (give a finite heading, or set "
                 "heading_aid_valid false)", d->u.heading_aid);
        return 0;
    }
    return 1;
}

/* The inputs as the node's port samples stamped t (the convention of fusionkit/fmu/variables.py). What the
 * FMU adds lies before the ports, as the calibrators do in a pipeline: a GPS course counts as valid when
 * gps_valid and gps_speed >= min_gps_speed (gps_course calibrator); the magnetometer port carries the
 * external heading_aid when heading_aid_valid, else the calibrated, tilt-compensated magnetometer heading
 * (tilt_heading), when use_magnetometer and the field is finite and has a horizontal part; the gyro bias
 * port carries the calibration's. */
static int consume_inputs(fk_instance *m, double t, drive_row *row, int *emitted, double *failed_t)
{
    fk_model_data *d = &m->d;
    const double gps[2] = {d->u.gps_course, (d->u.gps_valid && d->u.gps_speed >= d->cal.min_gps_speed) ? 1.0 : 0.0};
    double mag2[2] = {NAN, 1.0}, mh;
    const double *mag = NULL;
    if (d->u.heading_aid_valid) {
        mag2[0] = d->u.heading_aid;
        mag = mag2;
    } else if (d->use_magnetometer && fk_mag_heading(&d->cal, d->u.mag, d->u.accel, &mh)) {
        mag2[0] = mh;
        mag = mag2;
    }
    return drive_instant(m, t, d->u.accel, gps, mag, d->cal.gyro_bias, d->u.gyro, row, emitted, failed_t);
}

static void start_family(fk_instance *m) { fk_drive_init(&m->d.drive); }
static int row_ok(const drive_row *row) { (void)row; return 1; }   /* the driver clips a gap to max_dt */
#define ROW_REQUIRED 1
#define GAP_CONSEQUENCE "the filter integrates the samples of t + h = %g s over max_dt only (a gap)"

#endif

/* ------------------------------------------------------------------------------------------ */
/* life cycle                                                                                  */
/* ------------------------------------------------------------------------------------------ */

fk_instance *fk_instantiate(const char *name, const char *token, fk_logger logger, void *env, int logging_on,
                            fk_alloc alloc, fk_free_fn free_memory)
{
    fk_instance tmp;
    memset(&tmp, 0, sizeof tmp);
    tmp.logger = logger;
    tmp.logger_env = env;
    snprintf(tmp.name, sizeof tmp.name, "%s", name ? name : "");
    if (!name || !name[0]) {
        LOG_ERROR(&tmp, "instantiate: the instance name must not be empty");
        return NULL;
    }
    if (!token || strcmp(token, FK_INSTANTIATION_TOKEN) != 0) {
        LOG_ERROR(&tmp, "instantiate: token %s does not match this FMU's %s (wrong modelDescription.xml?)",
                  token ? token : "(null)", FK_INSTANTIATION_TOKEN);
        return NULL;
    }
    if (!alloc || !free_memory) {
        LOG_ERROR(&tmp, "instantiate: memory functions are missing");
        return NULL;
    }
    fk_instance *m = (fk_instance *)alloc(1, sizeof *m);
    fk_family_workspace *w = m ? (fk_family_workspace *)alloc(1, sizeof *w) : NULL;
    if (!m || !w) {
        if (m) free_memory(m);
        LOG_ERROR(&tmp, "instantiate: out of memory (%lu bytes)", (unsigned long)(sizeof *m + sizeof *w));
        return NULL;
    }
    *m = tmp;
    m->w = w;
    m->logging_on = logging_on;
    m->alloc = alloc;
    m->free_memory = free_memory;
    set_start_values(&m->d);
    m->state = FK_ST_INSTANTIATED;
    return m;
}

void fk_free_instance(fk_instance *m)
{
    if (!m) return;
    fk_free_fn f = m->free_memory;
    f(m->w);
    f(m);
}

fk_fmi_status fk_set_debug_logging(fk_instance *m, int on, size_t n, const char *const categories[])
{
    static const char *known[] = {"logStatusError", "logStatusWarning", "logCalls"};
    m->logging_on = on;
    m->log_calls = (n == 0) ? on : 0;
    for (size_t i = 0; i < n; i++) {
        int ok = 0;
        for (size_t k = 0; k < sizeof known / sizeof known[0]; k++)
            if (categories[i] && strcmp(categories[i], known[k]) == 0) ok = 1;
        if (!ok) {
            LOG_ERROR(m, "setDebugLogging: unknown log category %s", categories[i] ? categories[i] : "(null)");
            return FK_S_ERROR;
        }
        if (strcmp(categories[i], "logCalls") == 0) m->log_calls = on;
    }
    return FK_S_OK;
}

fk_fmi_status fk_enter_initialization(fk_instance *m, double start_time)
{
    if (!isfinite(start_time)) {
        LOG_ERROR(m, "enterInitializationMode: start time must be finite");
        return FK_S_ERROR;
    }
    m->d.time = start_time;
    m->state = FK_ST_INITIALIZATION;
    return FK_S_OK;
}

fk_fmi_status fk_exit_initialization(fk_instance *m)
{
    char msg[256];
    if (!check_model_data(&m->d, msg, sizeof msg) || !check_aids(&m->d, msg, sizeof msg)) {
        LOG_ERROR(m, "exitInitializationMode: %s", msg);
        return FK_S_ERROR;
    }
    /* the inputs set before this call are the samples of the start time; the driver initialises at their
     * gyro sample (initial = "given") after taking the others, as the node does at its first time stamp */
    drive_row row;
    int emitted = 0;
    double failed_t = NAN;
    start_family(m);
    m->d.steps = 0;
    int st = consume_inputs(m, m->d.time, &row, &emitted, &failed_t);
    if (st != FK_OK || (ROW_REQUIRED && !emitted) || (emitted && !row_ok(&row))) {
        LOG_ERROR(m, "exitInitializationMode: the estimator did not start (%s)",
                  st != FK_OK ? fk_status_text(st) : !emitted ? "no output" : "a non-finite estimate");
        return FK_S_ERROR;
    }
    if (emitted) update_outputs(&m->d, &row);
    m->d.consumed = 1;
    m->state = FK_ST_STEP;
    return FK_S_OK;
}

fk_fmi_status fk_terminate(fk_instance *m)
{
    m->state = FK_ST_TERMINATED;
    return FK_S_OK;
}

fk_fmi_status fk_reset(fk_instance *m)
{
    set_start_values(&m->d);
    m->state = FK_ST_INSTANTIATED;
    return FK_S_OK;
}

/* ------------------------------------------------------------------------------------------ */
/* the co-simulation step                                                                      */
/* ------------------------------------------------------------------------------------------ */

/* doStep(t, h): the inputs set at communication point t are the sensor samples stamped t. Unless they went
 * in already (the start time's, in exitInitializationMode), the core's driver takes them as the node's port
 * samples at t (paper Eq. 9 and everything else as in the Python node): the driver's step from the previous
 * samples to t, with the rate sampled at t. The outputs after the call are the estimate at t
 * (estimate_time = t), read at communication point t + h. */
fk_fmi_status fk_do_step(fk_instance *m, double t, double h)
{
    fk_model_data *d = &m->d;
    char msg[256];
    if (!(isfinite(h) && h > 0.0)) {
        LOG_ERROR(m, "doStep: communicationStepSize must be finite and > 0, got %g", h);
        return FK_S_ERROR;
    }
    if (!isfinite(t) || fabs(t - d->time) > 1e-9 * (fabs(t) > 1.0 ? fabs(t) : 1.0)) {
        LOG_ERROR(m, "doStep: currentCommunicationPoint %.17g differs from the FMU's time %.17g", t, d->time);
        return FK_S_ERROR;
    }
    if (!check_model_data(d, msg, sizeof msg) || (!d->consumed && !check_aids(d, msg, sizeof msg))) {
        LOG_ERROR(m, "doStep at t = %g s: %s", t, msg);
        return FK_S_ERROR;
    }
    if (!d->consumed) {
        fk_model_data saved = *d;   /* restored if the step fails */
        drive_row row;
        int emitted = 0;
        double failed_t = NAN;
        int st = consume_inputs(m, t, &row, &emitted, &failed_t);
        if (st != FK_OK || (ROW_REQUIRED && !emitted) || (emitted && !row_ok(&row))) {
            *d = saved;
            LOG_ERROR(m, "doStep at t = %g s: the estimator step failed (%s); reset the FMU or restore a state", t,
                      st != FK_OK ? fk_status_text(st) : !emitted ? "no output"
                      : "the estimate is not finite: a gap since the previous samples longer than the filter can "
                        "integrate, or inputs beyond the sensors' range");
            m->state = FK_ST_ERROR;
            return FK_S_ERROR;
        }
        if (emitted) update_outputs(d, &row);
        d->steps++;
    }
    d->time = t + h;
    d->consumed = 0;
    if (h > d->max_dt) {
        /* the step is done; the warning says what the next samples' interval becomes (GAP_CONSEQUENCE: the
         * Euler driver's gap rule clips it to max_dt, the node's gyro.gap; the quaternion family integrates it) */
        fk_log(m, FK_S_WARNING, "logStatusWarning",
               "doStep at t = %g s: communicationStepSize %g s is longer than max_dt = %g s; " GAP_CONSEQUENCE, t, h,
               d->max_dt, t + h);
        return FK_S_WARNING;
    }
    return FK_S_OK;
}

/* ------------------------------------------------------------------------------------------ */
/* variable access                                                                             */
/* ------------------------------------------------------------------------------------------ */

#define REF_CASE(vr, kind_, lv, start, name_) case vr: *ptr = &(lv); *kind = kind_; *name = name_; return 1;

static int real_ref(fk_model_data *d, unsigned vr, double **ptr, int *kind, const char **name)
{
    switch (vr) { FK_REAL_VARIABLES(REF_CASE) default: return 0; }
}

static int integer_ref(fk_model_data *d, unsigned vr, int **ptr, int *kind, const char **name)
{
    switch (vr) { FK_INTEGER_VARIABLES(REF_CASE) default: return 0; }
}

static int boolean_ref(fk_model_data *d, unsigned vr, int **ptr, int *kind, const char **name)
{
    switch (vr) { FK_BOOLEAN_VARIABLES(REF_CASE) default: return 0; }
}

#define GET_STATES (FK_ST_INITIALIZATION | FK_ST_STEP | FK_ST_TERMINATED | FK_ST_ERROR)

#define DEFINE_GET(fname, T, ref, type_name)                                                         \
    fk_fmi_status fname(fk_instance *m, const char *f, const unsigned *vr, size_t n, T *v)          \
    {                                                                                              \
        if (fk_allowed(m, f, GET_STATES) != FK_S_OK) return FK_S_ERROR;                            \
        if (n > 0 && (!vr || !v)) { LOG_ERROR(m, "%s: null array", f); return FK_S_ERROR; }      \
        for (size_t i = 0; i < n; i++) {                                                           \
            T *p; int kind; const char *name;                                                      \
            if (!ref(&m->d, vr[i], &p, &kind, &name)) {                                            \
                LOG_ERROR(m, "%s: %u is not the value reference of a " type_name " variable", f, vr[i]); \
                return FK_S_ERROR;                                                                 \
            }                                                                                      \
            v[i] = *p;                                                                             \
        }                                                                                          \
        return FK_S_OK;                                                                            \
    }

DEFINE_GET(fk_get_real, double, real_ref, "Real/Float64")
DEFINE_GET(fk_get_integer, int, integer_ref, "Integer/Int32")
DEFINE_GET(fk_get_boolean, int, boolean_ref, "Boolean")

/* whether a variable of `kind` may be set in `state` */
static int settable(fk_instance *m, const char *f, const char *name, int kind)
{
    if (kind == FK_AID_INPUT) kind = FK_INPUT;
    if (kind == FK_OUTPUT || kind == FK_INDEPENDENT) {
        LOG_ERROR(m, "%s: %s is %s and cannot be set", f, name, kind == FK_OUTPUT ? "an output" : "the independent variable");
        return 0;
    }
    int allowed = (kind == FK_FIXED) ? (FK_ST_INSTANTIATED | FK_ST_INITIALIZATION)
                                     : (FK_ST_INSTANTIATED | FK_ST_INITIALIZATION | FK_ST_STEP);
    if (!(m->state & allowed)) {
        LOG_ERROR(m, "%s: %s (%s) cannot be set in state %s", f, name,
                  kind == FK_FIXED ? "a fixed parameter" : kind == FK_TUNABLE ? "a tunable parameter" : "an input",
                  fk_state_name(m->state));
        return 0;
    }
    return 1;
}

/* All values are checked before any is stored, and the parameters' ranges after: a refused call
 * leaves the instance as it was. */
#define DEFINE_SET(fname, T, ref, type_name, VALUE_OK, VALUE_FMT, VALUE_ARG)                         \
    fk_fmi_status fname(fk_instance *m, const char *f, const unsigned *vr, size_t n, const T *v)    \
    {                                                                                              \
        char msg[256];                                                                             \
        if (fk_allowed(m, f, FK_ST_INSTANTIATED | FK_ST_INITIALIZATION | FK_ST_STEP) != FK_S_OK)   \
            return FK_S_ERROR;                                                                     \
        if (n > 0 && (!vr || !v)) { LOG_ERROR(m, "%s: null array", f); return FK_S_ERROR; }      \
        for (size_t i = 0; i < n; i++) {                                                           \
            T *p; int kind; const char *name;                                                      \
            if (!ref(&m->d, vr[i], &p, &kind, &name)) {                                            \
                LOG_ERROR(m, "%s: %u is not the value reference of a " type_name " variable", f, vr[i]); \
                return FK_S_ERROR;                                                                 \
            }                                                                                      \
            if (!settable(m, f, name, kind)) return FK_S_ERROR;                                    \
            if (!(VALUE_OK)) {                                                                     \
                LOG_ERROR(m, "%s: the value " VALUE_FMT " of %s is refused", f, VALUE_ARG, name);    \
                return FK_S_ERROR;                                                                 \
            }                                                                                      \
        }                                                                                          \
        fk_model_data saved = m->d;                                                                \
        for (size_t i = 0; i < n; i++) {                                                           \
            T *p; int kind; const char *name;                                                      \
            if (ref(&m->d, vr[i], &p, &kind, &name)) *p = v[i];                                    \
        }                                                                                          \
        if (!check_model_data(&m->d, msg, sizeof msg)) {                                           \
            m->d = saved;                                                                          \
            LOG_ERROR(m, "%s: %s", f, msg);                                                        \
            return FK_S_ERROR;                                                                     \
        }                                                                                          \
        return FK_S_OK;                                                                            \
    }

DEFINE_SET(fk_set_real, double, real_ref, "Real/Float64", isfinite(v[i]) || (kind == FK_AID_INPUT && isnan(v[i])),
           "%g (not finite)", v[i])
DEFINE_SET(fk_set_integer, int, integer_ref, "Integer/Int32", 1, "%d", v[i])
DEFINE_SET(fk_set_boolean, int, boolean_ref, "Boolean", (v[i] == 0 || v[i] == 1), "%d (not 0 or 1)", v[i])

/* ------------------------------------------------------------------------------------------ */
/* checkpoints                                                                                 */
/* ------------------------------------------------------------------------------------------ */

#define STATE_STATES (FK_ST_INSTANTIATED | FK_ST_INITIALIZATION | FK_ST_STEP | FK_ST_TERMINATED | FK_ST_ERROR)

fk_fmi_status fk_get_fmu_state(fk_instance *m, void **snapshot)
{
    if (!snapshot) { LOG_ERROR(m, "getFMUState: null pointer"); return FK_S_ERROR; }
    fk_snapshot *s = (fk_snapshot *)*snapshot;
    if (s && s->magic != FK_SNAPSHOT_MAGIC) { LOG_ERROR(m, "getFMUState: not a state of this FMU"); return FK_S_ERROR; }
    if (!s) {
        /* a checkpoint is the one allocation after instantiation; the importer asks for it */
        s = (fk_snapshot *)m->alloc(1, sizeof *s);
        if (!s) { LOG_ERROR(m, "getFMUState: out of memory"); return FK_S_ERROR; }
    }
    s->magic = FK_SNAPSHOT_MAGIC;
    s->state = m->state;
    s->d = m->d;
    *snapshot = s;
    return FK_S_OK;
}

fk_fmi_status fk_set_fmu_state(fk_instance *m, const void *snapshot)
{
    const fk_snapshot *s = (const fk_snapshot *)snapshot;
    if (!s || s->magic != FK_SNAPSHOT_MAGIC) { LOG_ERROR(m, "setFMUState: not a state of this FMU"); return FK_S_ERROR; }
    m->d = s->d;
    m->state = s->state;
    return FK_S_OK;
}

fk_fmi_status fk_free_fmu_state(fk_instance *m, void **snapshot)
{
    if (!snapshot || !*snapshot) return FK_S_OK;
    fk_snapshot *s = (fk_snapshot *)*snapshot;
    if (s->magic != FK_SNAPSHOT_MAGIC) { LOG_ERROR(m, "freeFMUState: not a state of this FMU"); return FK_S_ERROR; }
    s->magic = 0;
    m->free_memory(s);
    *snapshot = NULL;
    return FK_S_OK;
}

size_t fk_serialized_size(void) { return sizeof(fk_snapshot); }

fk_fmi_status fk_serialize(fk_instance *m, const void *snapshot, char *buffer, size_t size)
{
    const fk_snapshot *s = (const fk_snapshot *)snapshot;
    if (!s || s->magic != FK_SNAPSHOT_MAGIC) { LOG_ERROR(m, "serializeFMUState: not a state of this FMU"); return FK_S_ERROR; }
    if (!buffer || size < sizeof *s) {
        LOG_ERROR(m, "serializeFMUState: buffer of %lu bytes, %lu needed", (unsigned long)size, (unsigned long)sizeof *s);
        return FK_S_ERROR;
    }
    memcpy(buffer, s, sizeof *s);
    return FK_S_OK;
}

fk_fmi_status fk_deserialize(fk_instance *m, const char *buffer, size_t size, void **snapshot)
{
    fk_snapshot tmp;
    if (!buffer || !snapshot || size != sizeof tmp) {
        LOG_ERROR(m, "deSerializeFMUState: %lu bytes given, a state of this FMU has %lu", (unsigned long)size,
                  (unsigned long)sizeof tmp);
        return FK_S_ERROR;
    }
    memcpy(&tmp, buffer, sizeof tmp);
    if (tmp.magic != FK_SNAPSHOT_MAGIC) { LOG_ERROR(m, "deSerializeFMUState: not a state of this FMU"); return FK_S_ERROR; }
    fk_snapshot *s = (fk_snapshot *)*snapshot;
    if (!s) {
        s = (fk_snapshot *)m->alloc(1, sizeof *s);
        if (!s) { LOG_ERROR(m, "deSerializeFMUState: out of memory"); return FK_S_ERROR; }
    }
    *s = tmp;
    *snapshot = s;
    return FK_S_OK;
}
