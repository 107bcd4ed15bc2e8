/*
 * FMI 2.0 co-simulation entry points of the fusionkit FMUs: type and callback translation around the
 * neutral model (model.h). Compiled only when FK_FMI_VERSION == 2 (set in the generated fk_variables.h).
 */
#include "fk_variables.h"

#if FK_FMI_VERSION == 2

#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"
#include "model.h"

#define M ((fk_instance *)c)

/* the instance must exist; everything else is checked by the model */
#define NEED_INSTANCE(f) do { if (!c) return fmi2Error; } while (0)
#define ALLOWED(f, states) do { NEED_INSTANCE(f); if (fk_allowed(M, f, states) != FK_S_OK) return fmi2Error; } while (0)

#define ANY_BUT_FATAL (FK_ST_INSTANTIATED | FK_ST_INITIALIZATION | FK_ST_STEP | FK_ST_TERMINATED | FK_ST_ERROR)
#define STATE_STATES (FK_ST_INSTANTIATED | FK_ST_INITIALIZATION | FK_ST_STEP | FK_ST_TERMINATED | FK_ST_ERROR)

static void logger2(void *env, const char *instance_name, fk_fmi_status status, const char *category, const char *msg)
{
    const fmi2CallbackFunctions *cb = (const fmi2CallbackFunctions *)env;
    if (cb && cb->logger) cb->logger(cb->componentEnvironment, instance_name, (fmi2Status)status, category, "%s", msg);
}

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories, const fmi2String categories[])
{
    NEED_INSTANCE("fmi2SetDebugLogging");
    return (fmi2Status)fk_set_debug_logging(M, loggingOn ? 1 : 0, nCategories, categories);
}

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation, const fmi2CallbackFunctions *functions,
                              fmi2Boolean visible, fmi2Boolean loggingOn)
{
    (void)fmuResourceLocation;
    (void)visible;
    if (!functions || !functions->logger) return NULL;
    /* the importer's memory functions when it gives both, else the C library's */
    int own = functions->allocateMemory && functions->freeMemory;
    fk_alloc alloc = own ? (fk_alloc)functions->allocateMemory : calloc;
    fk_free_fn fr = own ? (fk_free_fn)functions->freeMemory : free;
    if (fmuType != fmi2CoSimulation) {
        functions->logger(functions->componentEnvironment, instanceName, fmi2Error, "logStatusError",
                          "fmi2Instantiate: this FMU supports co-simulation only");
        return NULL;
    }
    /* a copy of the callbacks lives as long as the instance: its address is the logger environment */
    fmi2CallbackFunctions *cb = (fmi2CallbackFunctions *)alloc(1, sizeof *cb);
    if (!cb) return NULL;
    *cb = *functions;
    fk_instance *m = fk_instantiate(instanceName, fmuGUID, logger2, cb, loggingOn ? 1 : 0, alloc, fr);
    if (!m) fr(cb);
    return m;
}

void fmi2FreeInstance(fmi2Component c)
{
    if (!c) return;
    fk_free_fn fr = M->free_memory;
    void *cb = M->logger_env;
    fk_free_instance(M);
    fr(cb);
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                               fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime)
{
    (void)toleranceDefined; (void)tolerance; (void)stopTimeDefined; (void)stopTime;
    ALLOWED("fmi2SetupExperiment", FK_ST_INSTANTIATED);
    M->d.time = startTime;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c)
{
    ALLOWED("fmi2EnterInitializationMode", FK_ST_INSTANTIATED);
    return (fmi2Status)fk_enter_initialization(M, M->d.time);
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c)
{
    ALLOWED("fmi2ExitInitializationMode", FK_ST_INITIALIZATION);
    return (fmi2Status)fk_exit_initialization(M);
}

fmi2Status fmi2Terminate(fmi2Component c)
{
    ALLOWED("fmi2Terminate", FK_ST_STEP | FK_ST_ERROR);
    return (fmi2Status)fk_terminate(M);
}

fmi2Status fmi2Reset(fmi2Component c)
{
    ALLOWED("fmi2Reset", ANY_BUT_FATAL);
    return (fmi2Status)fk_reset(M);
}

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[])
{
    NEED_INSTANCE("fmi2GetReal");
    return (fmi2Status)fk_get_real(M, "fmi2GetReal", vr, nvr, value);
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Integer value[])
{
    NEED_INSTANCE("fmi2GetInteger");
    return (fmi2Status)fk_get_integer(M, "fmi2GetInteger", vr, nvr, value);
}

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Boolean value[])
{
    NEED_INSTANCE("fmi2GetBoolean");
    return (fmi2Status)fk_get_boolean(M, "fmi2GetBoolean", vr, nvr, value);
}

fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2String value[])
{
    (void)value;
    NEED_INSTANCE("fmi2GetString");
    if (nvr == 0) return fmi2OK;
    fk_log(M, FK_S_ERROR, "logStatusError", "fmi2GetString: %u is not the value reference of a String variable "
           "(this FMU has none)", vr ? vr[0] : 0u);
    return fmi2Error;
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Real value[])
{
    NEED_INSTANCE("fmi2SetReal");
    return (fmi2Status)fk_set_real(M, "fmi2SetReal", vr, nvr, value);
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer value[])
{
    NEED_INSTANCE("fmi2SetInteger");
    return (fmi2Status)fk_set_integer(M, "fmi2SetInteger", vr, nvr, value);
}

fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Boolean value[])
{
    NEED_INSTANCE("fmi2SetBoolean");
    /* fmi2Boolean is an int; any non-zero value is true */
    int tmp[64];
    for (size_t i0 = 0; i0 < nvr; i0 += 64) {
        size_t k = nvr - i0 < 64 ? nvr - i0 : 64;
        for (size_t i = 0; i < k; i++) tmp[i] = value[i0 + i] ? 1 : 0;
        fmi2Status s = (fmi2Status)fk_set_boolean(M, "fmi2SetBoolean", vr + i0, k, tmp);
        if (s != fmi2OK) return s;
    }
    return fmi2OK;
}

fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2String value[])
{
    (void)value;
    NEED_INSTANCE("fmi2SetString");
    if (nvr == 0) return fmi2OK;
    fk_log(M, FK_S_ERROR, "logStatusError", "fmi2SetString: %u is not the value reference of a String variable "
           "(this FMU has none)", vr ? vr[0] : 0u);
    return fmi2Error;
}

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate)
{
    ALLOWED("fmi2GetFMUstate", STATE_STATES);
    return (fmi2Status)fk_get_fmu_state(M, FMUstate);
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate)
{
    ALLOWED("fmi2SetFMUstate", STATE_STATES);
    return (fmi2Status)fk_set_fmu_state(M, FMUstate);
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *FMUstate)
{
    ALLOWED("fmi2FreeFMUstate", STATE_STATES);
    return (fmi2Status)fk_free_fmu_state(M, FMUstate);
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t *size)
{
    (void)FMUstate;
    ALLOWED("fmi2SerializedFMUstateSize", STATE_STATES);
    if (!size) return fmi2Error;
    *size = fk_serialized_size();
    return fmi2OK;
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate, fmi2Byte serializedState[], size_t size)
{
    ALLOWED("fmi2SerializeFMUstate", STATE_STATES);
    return (fmi2Status)fk_serialize(M, FMUstate, serializedState, size);
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[], size_t size, fmi2FMUstate *FMUstate)
{
    ALLOWED("fmi2DeSerializeFMUstate", STATE_STATES);
    return (fmi2Status)fk_deserialize(M, serializedState, size, FMUstate);
}

static fmi2Status unsupported(fmi2Component c, const char *f)
{
    NEED_INSTANCE(f);
    fk_log(M, FK_S_ERROR, "logStatusError", "%s is not supported by this FMU", f);
    return fmi2Error;
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[], size_t nUnknown,
                                        const fmi2ValueReference vKnown_ref[], size_t nKnown,
                                        const fmi2Real dvKnown[], fmi2Real dvUnknown[])
{
    (void)vUnknown_ref; (void)nUnknown; (void)vKnown_ref; (void)nKnown; (void)dvKnown; (void)dvUnknown;
    return unsupported(c, "fmi2GetDirectionalDerivative");
}

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[])
{
    (void)vr; (void)nvr; (void)order; (void)value;
    return unsupported(c, "fmi2SetRealInputDerivatives");
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                        const fmi2Integer order[], fmi2Real value[])
{
    (void)vr; (void)nvr; (void)order; (void)value;
    return unsupported(c, "fmi2GetRealOutputDerivatives");
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint, fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentPoint)
{
    (void)noSetFMUStatePriorToCurrentPoint;
    ALLOWED("fmi2DoStep", FK_ST_STEP);
    return (fmi2Status)fk_do_step(M, currentCommunicationPoint, communicationStepSize);
}

fmi2Status fmi2CancelStep(fmi2Component c)
{
    /* doStep never returns fmi2Pending, so there is nothing to cancel */
    return unsupported(c, "fmi2CancelStep");
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value)
{
    (void)s; (void)value;
    return unsupported(c, "fmi2GetStatus");
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value)
{
    NEED_INSTANCE("fmi2GetRealStatus");
    if (s == fmi2LastSuccessfulTime && value) {
        *value = M->d.time;
        return fmi2OK;
    }
    return unsupported(c, "fmi2GetRealStatus");
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value)
{
    (void)s; (void)value;
    return unsupported(c, "fmi2GetIntegerStatus");
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value)
{
    (void)s; (void)value;
    return unsupported(c, "fmi2GetBooleanStatus");
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value)
{
    (void)s; (void)value;
    return unsupported(c, "fmi2GetStringStatus");
}

#endif /* FK_FMI_VERSION == 2 */
