/*
 * A minimal FMI 2.0 co-simulation host: loads an FMU's shared library with dlopen, runs a level turn at
 * 0.1 rad/s about body z for N steps of 0.02 s and reports the mean wall time of fmi2DoStep (with the
 * input setting of each step) and the final roll, pitch, heading.
 *
 * usage: host LIBRARY.so GUID N VR_GYRO1 VR_GYRO2 VR_GYRO3 VR_ACC1 VR_ACC2 VR_ACC3 VR_ROLL VR_PITCH VR_HEADING
 */
#define _POSIX_C_SOURCE 199309L
#include <dlfcn.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

typedef void *fmi2Component;
typedef unsigned int fmi2ValueReference;
typedef int fmi2Status;
typedef struct {
    void (*logger)(void *, const char *, fmi2Status, const char *, const char *, ...);
    void *(*allocateMemory)(size_t, size_t);
    void (*freeMemory)(void *);
    void (*stepFinished)(void *, fmi2Status);
    void *componentEnvironment;
} fmi2CallbackFunctions;

static void logger(void *env, const char *name, fmi2Status status, const char *category, const char *fmt, ...)
{
    va_list ap;
    (void)env;
    fprintf(stderr, "[%s %d %s] ", name, status, category);
    va_start(ap, fmt);
    vfprintf(stderr, fmt, ap);
    va_end(ap);
    fprintf(stderr, "\n");
}

typedef fmi2Component (*instantiate_t)(const char *, int, const char *, const char *, const fmi2CallbackFunctions *,
                                       int, int);
typedef fmi2Status (*setup_t)(fmi2Component, int, double, double, int, double);
typedef fmi2Status (*call_t)(fmi2Component);
typedef fmi2Status (*set_real_t)(fmi2Component, const fmi2ValueReference *, size_t, const double *);
typedef fmi2Status (*get_real_t)(fmi2Component, const fmi2ValueReference *, size_t, double *);
typedef fmi2Status (*do_step_t)(fmi2Component, double, double, int);
typedef void (*free_t)(fmi2Component);

/* dlsym returns an object pointer; the union converts it to a function pointer portably */
static void *load(void *lib, const char *name)
{
    void *p = dlsym(lib, name);
    if (!p) fprintf(stderr, "missing %s\n", name);
    return p;
}

#define LOAD(var, type, name)                                              \
    type var;                                                              \
    { union { void *o; type f; } u_; u_.o = load(lib, name); var = u_.f; } \
    if (!var) return 2;

int main(int argc, char **argv)
{
    if (argc != 13) {
        fprintf(stderr, "usage: %s LIB GUID N VR_GYRO1..3 VR_ACC1..3 VR_ROLL VR_PITCH VR_HEADING\n", argv[0]);
        return 2;
    }
    void *lib = dlopen(argv[1], RTLD_NOW | RTLD_LOCAL);
    if (!lib) { fprintf(stderr, "dlopen: %s\n", dlerror()); return 2; }
    long n = atol(argv[3]);
    fmi2ValueReference in[6], out[3];
    for (int i = 0; i < 6; i++) in[i] = (fmi2ValueReference)atol(argv[4 + i]);
    for (int i = 0; i < 3; i++) out[i] = (fmi2ValueReference)atol(argv[10 + i]);

    LOAD(instantiate, instantiate_t, "fmi2Instantiate");
    LOAD(setup, setup_t, "fmi2SetupExperiment");
    LOAD(enter, call_t, "fmi2EnterInitializationMode");
    LOAD(exit_init, call_t, "fmi2ExitInitializationMode");
    LOAD(set_real, set_real_t, "fmi2SetReal");
    LOAD(get_real, get_real_t, "fmi2GetReal");
    LOAD(do_step, do_step_t, "fmi2DoStep");
    LOAD(terminate, call_t, "fmi2Terminate");
    LOAD(free_instance, free_t, "fmi2FreeInstance");

    fmi2CallbackFunctions cb = {logger, calloc, free, NULL, NULL};
    fmi2Component c = instantiate("host", 1 /* fmi2CoSimulation */, argv[2], "", &cb, 0, 0);
    if (!c) { fprintf(stderr, "instantiate failed\n"); return 1; }
    if (setup(c, 0, 0.0, 0.0, 0, 0.0) || enter(c) || exit_init(c)) { fprintf(stderr, "init failed\n"); return 1; }
    const double dt = 0.02;
    double u[6] = {0.0, 0.0, 0.1, 0.0, 0.0, -9.80665};
    struct timespec t0, t1;
    clock_gettime(CLOCK_MONOTONIC, &t0);
    for (long k = 0; k < n; k++) {
        if (set_real(c, in, 6, u) || do_step(c, k * dt, dt, 1)) { fprintf(stderr, "step %ld failed\n", k); return 1; }
    }
    clock_gettime(CLOCK_MONOTONIC, &t1);
    double y[3];
    get_real(c, out, 3, y);
    double us = ((t1.tv_sec - t0.tv_sec) * 1e6 + (t1.tv_nsec - t0.tv_nsec) * 1e-3) / (double)n;
    printf("steps=%ld us_per_step=%.3f final=%.9g,%.9g,%.9g\n", n, us, y[0], y[1], y[2]);
    terminate(c);
    free_instance(c);
    dlclose(lib);
    return 0;
}
