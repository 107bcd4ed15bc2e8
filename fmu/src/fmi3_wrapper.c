/*
 * FMI 3.0 co-simulation entry points of the fusionkit FMUs: type and callback translation around the
 * neutral model (model.h). Compiled only when FK_FMI_VERSION == 3 (set in the generated fk_variables.h).
 * Every function of the FMI 3.0 API is exported; those outside co-simulation without event mode, and
 * the variable types this FMU does not have, return fmi3Error with a logged reason.
 */
#include "fk_variables.h"

#if FK_FMI_VERSION == 3

#include <stdlib.h>
#include <string.h>

#include "fmi3Functions.h"
#include "model.h"

#define M ((fk_instance *)instance)
#define NEED_INSTANCE() do { if (!instance) return fmi3Error; } while (0)
#define ALLOWED(f, states) do { NEED_INSTANCE(); if (fk_allowed(M, f, states) != FK_S_OK) return fmi3Error; } while (0)
#define ANY_BUT_FATAL (FK_ST_INSTANTIATED | FK_ST_INITIALIZATION | FK_ST_STEP | FK_ST_TERMINATED | FK_ST_ERROR)
#define STATE_STATES ANY_BUT_FATAL

/* the logger environment: the importer's callback and its environment */
typedef struct {
    fmi3LogMessageCallback log;
    fmi3InstanceEnvironment env;
} fmi3_env;

static void logger3(void *env, const char *instance_name, fk_fmi_status status, const char *category, const char *msg)
{
    (void)instance_name;
    const fmi3_env *e = (const fmi3_env *)env;
    if (e && e->log) e->log(e->env, (fmi3Status)status, category, msg);
}

static fmi3Status unsupported(fmi3Instance instance, const char *f)
{
    NEED_INSTANCE();
    fk_log(M, FK_S_ERROR, "logStatusError", "%s is not supported by this FMU (co-simulation without event mode)", f);
    return fmi3Error;
}

static fmi3Status no_variables(fmi3Instance instance, const char *f, const char *type, size_t n,
                               const fmi3ValueReference vr[])
{
    NEED_INSTANCE();
    if (n == 0) return fmi3OK;
    fk_log(M, FK_S_ERROR, "logStatusError", "%s: %u is not the value reference of a %s variable (this FMU has none)",
           f, vr ? vr[0] : 0u, type);
    return fmi3Error;
}

static int counts_match(fmi3Instance instance, const char *f, size_t nvr, size_t nvalues)
{
    if (nvr == nvalues) return 1;
    fk_log(M, FK_S_ERROR, "logStatusError", "%s: %lu values for %lu value references (all variables are scalars)",
           f, (unsigned long)nvalues, (unsigned long)nvr);
    return 0;
}

const char *fmi3GetVersion(void) { return fmi3Version; }

fmi3Status fmi3SetDebugLogging(fmi3Instance instance, fmi3Boolean loggingOn, size_t nCategories, const fmi3String categories[])
{
    NEED_INSTANCE();
    return (fmi3Status)fk_set_debug_logging(M, loggingOn ? 1 : 0, nCategories, categories);
}

fmi3Instance fmi3InstantiateModelExchange(fmi3String instanceName, fmi3String instantiationToken,
                                          fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                          fmi3InstanceEnvironment instanceEnvironment, fmi3LogMessageCallback logMessage)
{
    (void)instanceName; (void)instantiationToken; (void)resourcePath; (void)visible; (void)loggingOn;
    if (logMessage) logMessage(instanceEnvironment, fmi3Error, "logStatusError",
                               "fmi3InstantiateModelExchange: this FMU supports co-simulation only");
    return NULL;
}

fmi3Instance fmi3InstantiateCoSimulation(fmi3String instanceName, fmi3String instantiationToken,
                                         fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                         fmi3Boolean eventModeUsed, fmi3Boolean earlyReturnAllowed,
                                         const fmi3ValueReference requiredIntermediateVariables[],
                                         size_t nRequiredIntermediateVariables,
                                         fmi3InstanceEnvironment instanceEnvironment,
                                         fmi3LogMessageCallback logMessage,
                                         fmi3IntermediateUpdateCallback intermediateUpdate)
{
    (void)resourcePath; (void)visible; (void)earlyReturnAllowed; (void)requiredIntermediateVariables;
    (void)intermediateUpdate;
    (void)eventModeUsed; /* no event mode (hasEventMode = false): the flag changes nothing */
    if (nRequiredIntermediateVariables > 0 && logMessage)
        logMessage(instanceEnvironment, fmi3Warning, "logStatusWarning",
                   "fmi3InstantiateCoSimulation: this FMU provides no intermediate updates");
    fmi3_env *env = (fmi3_env *)calloc(1, sizeof *env);
    if (!env) return NULL;
    env->log = logMessage;
    env->env = instanceEnvironment;
    fk_instance *m = fk_instantiate(instanceName, instantiationToken, logger3, env, loggingOn ? 1 : 0, calloc, free);
    if (!m) free(env);
    return m;
}

fmi3Instance fmi3InstantiateScheduledExecution(fmi3String instanceName, fmi3String instantiationToken,
                                               fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                               fmi3InstanceEnvironment instanceEnvironment,
                                               fmi3LogMessageCallback logMessage, fmi3ClockUpdateCallback clockUpdate,
                                               fmi3LockPreemptionCallback lockPreemption,
                                               fmi3UnlockPreemptionCallback unlockPreemption)
{
    (void)instanceName; (void)instantiationToken; (void)resourcePath; (void)visible; (void)loggingOn;
    (void)clockUpdate; (void)lockPreemption; (void)unlockPreemption;
    if (logMessage) logMessage(instanceEnvironment, fmi3Error, "logStatusError",
                               "fmi3InstantiateScheduledExecution: this FMU supports co-simulation only");
    return NULL;
}

void fmi3FreeInstance(fmi3Instance instance)
{
    if (!instance) return;
    void *env = M->logger_env;
    fk_free_instance(M);
    free(env);
}

fmi3Status fmi3EnterInitializationMode(fmi3Instance instance, fmi3Boolean toleranceDefined, fmi3Float64 tolerance,
                                       fmi3Float64 startTime, fmi3Boolean stopTimeDefined, fmi3Float64 stopTime)
{
    (void)toleranceDefined; (void)tolerance; (void)stopTimeDefined; (void)stopTime;
    ALLOWED("fmi3EnterInitializationMode", FK_ST_INSTANTIATED);
    return (fmi3Status)fk_enter_initialization(M, startTime);
}

fmi3Status fmi3ExitInitializationMode(fmi3Instance instance)
{
    ALLOWED("fmi3ExitInitializationMode", FK_ST_INITIALIZATION);
    return (fmi3Status)fk_exit_initialization(M);
}

fmi3Status fmi3EnterEventMode(fmi3Instance instance) { return unsupported(instance, "fmi3EnterEventMode"); }

fmi3Status fmi3Terminate(fmi3Instance instance)
{
    ALLOWED("fmi3Terminate", FK_ST_STEP | FK_ST_ERROR);
    return (fmi3Status)fk_terminate(M);
}

fmi3Status fmi3Reset(fmi3Instance instance)
{
    ALLOWED("fmi3Reset", ANY_BUT_FATAL);
    return (fmi3Status)fk_reset(M);
}

/* ---- getters and setters of the types this FMU has ---- */

fmi3Status fmi3GetFloat64(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                          fmi3Float64 values[], size_t nValues)
{
    NEED_INSTANCE();
    if (!counts_match(instance, "fmi3GetFloat64", nValueReferences, nValues)) return fmi3Error;
    return (fmi3Status)fk_get_real(M, "fmi3GetFloat64", valueReferences, nValueReferences, values);
}

fmi3Status fmi3SetFloat64(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                          const fmi3Float64 values[], size_t nValues)
{
    NEED_INSTANCE();
    if (!counts_match(instance, "fmi3SetFloat64", nValueReferences, nValues)) return fmi3Error;
    return (fmi3Status)fk_set_real(M, "fmi3SetFloat64", valueReferences, nValueReferences, values);
}

fmi3Status fmi3GetInt32(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                        fmi3Int32 values[], size_t nValues)
{
    NEED_INSTANCE();
    if (!counts_match(instance, "fmi3GetInt32", nValueReferences, nValues)) return fmi3Error;
    return (fmi3Status)fk_get_integer(M, "fmi3GetInt32", valueReferences, nValueReferences, (int *)values);
}

fmi3Status fmi3SetInt32(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                        const fmi3Int32 values[], size_t nValues)
{
    NEED_INSTANCE();
    if (!counts_match(instance, "fmi3SetInt32", nValueReferences, nValues)) return fmi3Error;
    return (fmi3Status)fk_set_integer(M, "fmi3SetInt32", valueReferences, nValueReferences, (const int *)values);
}

fmi3Status fmi3GetBoolean(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                          fmi3Boolean values[], size_t nValues)
{
    NEED_INSTANCE();
    if (!counts_match(instance, "fmi3GetBoolean", nValueReferences, nValues)) return fmi3Error;
    for (size_t i = 0; i < nValueReferences; i++) {
        int v;
        fmi3Status s = (fmi3Status)fk_get_boolean(M, "fmi3GetBoolean", valueReferences + i, 1, &v);
        if (s != fmi3OK) return s;
        values[i] = v ? fmi3True : fmi3False;
    }
    return fmi3OK;
}

fmi3Status fmi3SetBoolean(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                          const fmi3Boolean values[], size_t nValues)
{
    int tmp[64];
    NEED_INSTANCE();
    if (!counts_match(instance, "fmi3SetBoolean", nValueReferences, nValues)) return fmi3Error;
    for (size_t i0 = 0; i0 < nValueReferences; i0 += 64) {
        size_t k = nValueReferences - i0 < 64 ? nValueReferences - i0 : 64;
        for (size_t i = 0; i < k; i++) tmp[i] = values[i0 + i] ? 1 : 0;
        fmi3Status s = (fmi3Status)fk_set_boolean(M, "fmi3SetBoolean", valueReferences + i0, k, tmp);
        if (s != fmi3OK) return s;
    }
    return fmi3OK;
}

/* ---- types this FMU does not have ---- */

#define NO_GET(fname, T) \
    fmi3Status fname(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, \
                     T values[], size_t nValues) \
    { (void)values; (void)nValues; return no_variables(instance, #fname, #T, nValueReferences, valueReferences); }
#define NO_SET(fname, T) \
    fmi3Status fname(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, \
                     const T values[], size_t nValues) \
    { (void)values; (void)nValues; return no_variables(instance, #fname, #T, nValueReferences, valueReferences); }

NO_GET(fmi3GetFloat32, fmi3Float32)
NO_GET(fmi3GetInt8, fmi3Int8)
NO_GET(fmi3GetUInt8, fmi3UInt8)
NO_GET(fmi3GetInt16, fmi3Int16)
NO_GET(fmi3GetUInt16, fmi3UInt16)
NO_GET(fmi3GetUInt32, fmi3UInt32)
NO_GET(fmi3GetInt64, fmi3Int64)
NO_GET(fmi3GetUInt64, fmi3UInt64)
NO_GET(fmi3GetString, fmi3String)
NO_SET(fmi3SetFloat32, fmi3Float32)
NO_SET(fmi3SetInt8, fmi3Int8)
NO_SET(fmi3SetUInt8, fmi3UInt8)
NO_SET(fmi3SetInt16, fmi3Int16)
NO_SET(fmi3SetUInt16, fmi3UInt16)
NO_SET(fmi3SetUInt32, fmi3UInt32)
NO_SET(fmi3SetInt64, fmi3Int64)
NO_SET(fmi3SetUInt64, fmi3UInt64)
NO_SET(fmi3SetString, fmi3String)

fmi3Status fmi3GetBinary(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                         size_t valueSizes[], fmi3Binary values[], size_t nValues)
{
    (void)valueSizes; (void)values; (void)nValues;
    return no_variables(instance, "fmi3GetBinary", "Binary", nValueReferences, valueReferences);
}

fmi3Status fmi3SetBinary(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                         const size_t valueSizes[], const fmi3Binary values[], size_t nValues)
{
    (void)valueSizes; (void)values; (void)nValues;
    return no_variables(instance, "fmi3SetBinary", "Binary", nValueReferences, valueReferences);
}

fmi3Status fmi3GetClock(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                        fmi3Clock values[])
{
    (void)values;
    return no_variables(instance, "fmi3GetClock", "Clock", nValueReferences, valueReferences);
}

fmi3Status fmi3SetClock(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                        const fmi3Clock values[])
{
    (void)values;
    return no_variables(instance, "fmi3SetClock", "Clock", nValueReferences, valueReferences);
}

/* ---- dependencies ---- */

fmi3Status fmi3GetNumberOfVariableDependencies(fmi3Instance instance, fmi3ValueReference valueReference,
                                               size_t *nDependencies)
{
    (void)valueReference; (void)nDependencies;
    return unsupported(instance, "fmi3GetNumberOfVariableDependencies");
}

fmi3Status fmi3GetVariableDependencies(fmi3Instance instance, fmi3ValueReference dependent,
                                       size_t elementIndicesOfDependent[], fmi3ValueReference independents[],
                                       size_t elementIndicesOfIndependents[], fmi3DependencyKind dependencyKinds[],
                                       size_t nDependencies)
{
    (void)dependent; (void)elementIndicesOfDependent; (void)independents; (void)elementIndicesOfIndependents;
    (void)dependencyKinds; (void)nDependencies;
    return unsupported(instance, "fmi3GetVariableDependencies");
}

/* ---- FMU state ---- */

fmi3Status fmi3GetFMUState(fmi3Instance instance, fmi3FMUState *FMUState)
{
    ALLOWED("fmi3GetFMUState", STATE_STATES);
    return (fmi3Status)fk_get_fmu_state(M, FMUState);
}

fmi3Status fmi3SetFMUState(fmi3Instance instance, fmi3FMUState FMUState)
{
    ALLOWED("fmi3SetFMUState", STATE_STATES);
    return (fmi3Status)fk_set_fmu_state(M, FMUState);
}

fmi3Status fmi3FreeFMUState(fmi3Instance instance, fmi3FMUState *FMUState)
{
    ALLOWED("fmi3FreeFMUState", STATE_STATES);
    return (fmi3Status)fk_free_fmu_state(M, FMUState);
}

fmi3Status fmi3SerializedFMUStateSize(fmi3Instance instance, fmi3FMUState FMUState, size_t *size)
{
    (void)FMUState;
    ALLOWED("fmi3SerializedFMUStateSize", STATE_STATES);
    if (!size) return fmi3Error;
    *size = fk_serialized_size();
    return fmi3OK;
}

fmi3Status fmi3SerializeFMUState(fmi3Instance instance, fmi3FMUState FMUState, fmi3Byte serializedState[], size_t size)
{
    ALLOWED("fmi3SerializeFMUState", STATE_STATES);
    return (fmi3Status)fk_serialize(M, FMUState, (char *)serializedState, size);
}

fmi3Status fmi3DeserializeFMUState(fmi3Instance instance, const fmi3Byte serializedState[], size_t size,
                                   fmi3FMUState *FMUState)
{
    ALLOWED("fmi3DeserializeFMUState", STATE_STATES);
    return (fmi3Status)fk_deserialize(M, (const char *)serializedState, size, FMUState);
}

/* ---- derivatives, configuration, clocks, model exchange: not supported ---- */

fmi3Status fmi3GetDirectionalDerivative(fmi3Instance instance, const fmi3ValueReference unknowns[], size_t nUnknowns,
                                        const fmi3ValueReference knowns[], size_t nKnowns, const fmi3Float64 seed[],
                                        size_t nSeed, fmi3Float64 sensitivity[], size_t nSensitivity)
{
    (void)unknowns; (void)nUnknowns; (void)knowns; (void)nKnowns; (void)seed; (void)nSeed; (void)sensitivity;
    (void)nSensitivity;
    return unsupported(instance, "fmi3GetDirectionalDerivative");
}

fmi3Status fmi3GetAdjointDerivative(fmi3Instance instance, const fmi3ValueReference unknowns[], size_t nUnknowns,
                                    const fmi3ValueReference knowns[], size_t nKnowns, const fmi3Float64 seed[],
                                    size_t nSeed, fmi3Float64 sensitivity[], size_t nSensitivity)
{
    (void)unknowns; (void)nUnknowns; (void)knowns; (void)nKnowns; (void)seed; (void)nSeed; (void)sensitivity;
    (void)nSensitivity;
    return unsupported(instance, "fmi3GetAdjointDerivative");
}

fmi3Status fmi3EnterConfigurationMode(fmi3Instance instance) { return unsupported(instance, "fmi3EnterConfigurationMode"); }
fmi3Status fmi3ExitConfigurationMode(fmi3Instance instance) { return unsupported(instance, "fmi3ExitConfigurationMode"); }

fmi3Status fmi3GetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                  size_t nValueReferences, fmi3Float64 intervals[], fmi3IntervalQualifier qualifiers[])
{
    (void)intervals; (void)qualifiers;
    return no_variables(instance, "fmi3GetIntervalDecimal", "Clock", nValueReferences, valueReferences);
}

fmi3Status fmi3GetIntervalFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                   size_t nValueReferences, fmi3UInt64 counters[], fmi3UInt64 resolutions[],
                                   fmi3IntervalQualifier qualifiers[])
{
    (void)counters; (void)resolutions; (void)qualifiers;
    return no_variables(instance, "fmi3GetIntervalFraction", "Clock", nValueReferences, valueReferences);
}

fmi3Status fmi3GetShiftDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                               size_t nValueReferences, fmi3Float64 shifts[])
{
    (void)shifts;
    return no_variables(instance, "fmi3GetShiftDecimal", "Clock", nValueReferences, valueReferences);
}

fmi3Status fmi3GetShiftFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                size_t nValueReferences, fmi3UInt64 counters[], fmi3UInt64 resolutions[])
{
    (void)counters; (void)resolutions;
    return no_variables(instance, "fmi3GetShiftFraction", "Clock", nValueReferences, valueReferences);
}

fmi3Status fmi3SetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                  size_t nValueReferences, const fmi3Float64 intervals[])
{
    (void)intervals;
    return no_variables(instance, "fmi3SetIntervalDecimal", "Clock", nValueReferences, valueReferences);
}

fmi3Status fmi3SetIntervalFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                   size_t nValueReferences, const fmi3UInt64 counters[], const fmi3UInt64 resolutions[])
{
    (void)counters; (void)resolutions;
    return no_variables(instance, "fmi3SetIntervalFraction", "Clock", nValueReferences, valueReferences);
}

fmi3Status fmi3SetShiftDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                               size_t nValueReferences, const fmi3Float64 shifts[])
{
    (void)shifts;
    return no_variables(instance, "fmi3SetShiftDecimal", "Clock", nValueReferences, valueReferences);
}

fmi3Status fmi3SetShiftFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                size_t nValueReferences, const fmi3UInt64 counters[], const fmi3UInt64 resolutions[])
{
    (void)counters; (void)resolutions;
    return no_variables(instance, "fmi3SetShiftFraction", "Clock", nValueReferences, valueReferences);
}

fmi3Status fmi3EvaluateDiscreteStates(fmi3Instance instance) { return unsupported(instance, "fmi3EvaluateDiscreteStates"); }

fmi3Status fmi3UpdateDiscreteStates(fmi3Instance instance, fmi3Boolean *discreteStatesNeedUpdate,
                                    fmi3Boolean *terminateSimulation, fmi3Boolean *nominalsOfContinuousStatesChanged,
                                    fmi3Boolean *valuesOfContinuousStatesChanged, fmi3Boolean *nextEventTimeDefined,
                                    fmi3Float64 *nextEventTime)
{
    (void)discreteStatesNeedUpdate; (void)terminateSimulation; (void)nominalsOfContinuousStatesChanged;
    (void)valuesOfContinuousStatesChanged; (void)nextEventTimeDefined; (void)nextEventTime;
    return unsupported(instance, "fmi3UpdateDiscreteStates");
}

fmi3Status fmi3EnterContinuousTimeMode(fmi3Instance instance) { return unsupported(instance, "fmi3EnterContinuousTimeMode"); }

fmi3Status fmi3CompletedIntegratorStep(fmi3Instance instance, fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi3Boolean *enterEventMode, fmi3Boolean *terminateSimulation)
{
    (void)noSetFMUStatePriorToCurrentPoint; (void)enterEventMode; (void)terminateSimulation;
    return unsupported(instance, "fmi3CompletedIntegratorStep");
}

fmi3Status fmi3SetTime(fmi3Instance instance, fmi3Float64 time)
{
    (void)time;
    return unsupported(instance, "fmi3SetTime");
}

fmi3Status fmi3SetContinuousStates(fmi3Instance instance, const fmi3Float64 continuousStates[], size_t nContinuousStates)
{
    (void)continuousStates; (void)nContinuousStates;
    return unsupported(instance, "fmi3SetContinuousStates");
}

fmi3Status fmi3GetContinuousStateDerivatives(fmi3Instance instance, fmi3Float64 derivatives[], size_t nContinuousStates)
{
    (void)derivatives; (void)nContinuousStates;
    return unsupported(instance, "fmi3GetContinuousStateDerivatives");
}

fmi3Status fmi3GetEventIndicators(fmi3Instance instance, fmi3Float64 eventIndicators[], size_t nEventIndicators)
{
    (void)eventIndicators; (void)nEventIndicators;
    return unsupported(instance, "fmi3GetEventIndicators");
}

fmi3Status fmi3GetContinuousStates(fmi3Instance instance, fmi3Float64 continuousStates[], size_t nContinuousStates)
{
    (void)continuousStates; (void)nContinuousStates;
    return unsupported(instance, "fmi3GetContinuousStates");
}

fmi3Status fmi3GetNominalsOfContinuousStates(fmi3Instance instance, fmi3Float64 nominals[], size_t nContinuousStates)
{
    (void)nominals; (void)nContinuousStates;
    return unsupported(instance, "fmi3GetNominalsOfContinuousStates");
}

fmi3Status fmi3GetNumberOfEventIndicators(fmi3Instance instance, size_t *nEventIndicators)
{
    NEED_INSTANCE();
    if (!nEventIndicators) return fmi3Error;
    *nEventIndicators = 0;
    return fmi3OK;
}

fmi3Status fmi3GetNumberOfContinuousStates(fmi3Instance instance, size_t *nContinuousStates)
{
    NEED_INSTANCE();
    if (!nContinuousStates) return fmi3Error;
    *nContinuousStates = 0;
    return fmi3OK;
}

/* ---- co-simulation ---- */

fmi3Status fmi3EnterStepMode(fmi3Instance instance)
{
    /* step mode is entered from initialization directly: there is no event mode to leave */
    return unsupported(instance, "fmi3EnterStepMode");
}

fmi3Status fmi3GetOutputDerivatives(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                    size_t nValueReferences, const fmi3Int32 orders[], fmi3Float64 values[], size_t nValues)
{
    (void)valueReferences; (void)nValueReferences; (void)orders; (void)values; (void)nValues;
    return unsupported(instance, "fmi3GetOutputDerivatives");
}

fmi3Status fmi3DoStep(fmi3Instance instance, fmi3Float64 currentCommunicationPoint, fmi3Float64 communicationStepSize,
                      fmi3Boolean noSetFMUStatePriorToCurrentPoint, fmi3Boolean *eventHandlingNeeded,
                      fmi3Boolean *terminateSimulation, fmi3Boolean *earlyReturn, fmi3Float64 *lastSuccessfulTime)
{
    (void)noSetFMUStatePriorToCurrentPoint;
    ALLOWED("fmi3DoStep", FK_ST_STEP);
    if (!eventHandlingNeeded || !terminateSimulation || !earlyReturn || !lastSuccessfulTime) {
        fk_log(M, FK_S_ERROR, "logStatusError", "fmi3DoStep: null output argument");
        return fmi3Error;
    }
    fmi3Status s = (fmi3Status)fk_do_step(M, currentCommunicationPoint, communicationStepSize);
    *eventHandlingNeeded = fmi3False;
    *terminateSimulation = fmi3False;
    *earlyReturn = fmi3False;
    *lastSuccessfulTime = M->d.time;
    return s;
}

fmi3Status fmi3ActivateModelPartition(fmi3Instance instance, fmi3ValueReference clockReference, fmi3Float64 activationTime)
{
    (void)clockReference; (void)activationTime;
    return unsupported(instance, "fmi3ActivateModelPartition");
}

#endif /* FK_FMI_VERSION == 3 */
