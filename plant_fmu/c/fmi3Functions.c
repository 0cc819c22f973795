/* FMI 3.0 glue (Model Exchange and Co-Simulation), model-agnostic: converts
 * FMI 3 types and calls at the boundary and reaches the model through
 * model.h and cosimulation.h only. Every FMI 3 function is defined (importers
 * such as fmpy resolve them all when loading the binary); the ones this model
 * has no use for return fmi3Error with a message. */
#include <stdlib.h>
#include <string.h>

#include "config.h"
#include "model.h"
#include "cosimulation.h"

#include "fmi3Functions.h"

typedef struct {
    fmi3InstanceEnvironment instanceEnvironment;
    fmi3LogMessageCallback logMessage;
} Fmi3LogEnvironment;

static void fmi3LogMessage(void *logEnvironment, const char *instanceName, Status status,
                           const char *category, const char *message) {
    (void)instanceName;
    const Fmi3LogEnvironment *env = (const Fmi3LogEnvironment *)logEnvironment;
    if (env == NULL || env->logMessage == NULL) return;
    env->logMessage(env->instanceEnvironment, (fmi3Status)status, category, message);
}

#define COMP ((ModelInstance *)instance)

#define ASSERT_INSTANCE if (instance == NULL) return fmi3Error;

#define ASSERT_NOT_NULL(p) \
    if ((p) == NULL) { logError(COMP, "%s: argument " #p " must not be NULL", __func__); return fmi3Error; }

#define ASSERT_STATE(mask) \
    ASSERT_INSTANCE \
    if (!(COMP->state & (mask))) { \
        logError(COMP, "%s must not be called in the current state", __func__); \
        return fmi3Error; \
    }

#define NOT_SUPPORTED \
    ASSERT_INSTANCE \
    logError(COMP, "%s is not supported by this model", __func__); \
    return fmi3Error;

/* ---------------------------------------------------------------------- */
/* common functions                                                        */

const char *fmi3GetVersion(void) { return fmi3Version; }

fmi3Status fmi3SetDebugLogging(fmi3Instance instance, fmi3Boolean loggingOn, size_t nCategories,
                               const fmi3String categories[]) {
    (void)nCategories;
    (void)categories;
    ASSERT_INSTANCE
    COMP->logEvents = loggingOn;
    return fmi3OK;
}

static fmi3Instance instantiate(fmi3String instanceName, InterfaceType type,
                                fmi3String instantiationToken, fmi3Boolean loggingOn,
                                fmi3InstanceEnvironment instanceEnvironment,
                                fmi3LogMessageCallback logMessage) {
    if (instanceName == NULL) return NULL;
    if (instantiationToken == NULL || strcmp(instantiationToken, INSTANTIATION_TOKEN) != 0) {
        if (logMessage) {
            logMessage(instanceEnvironment, fmi3Error, "logStatusError",
                       "instantiationToken does not match this binary's " INSTANTIATION_TOKEN);
        }
        return NULL;
    }
    Fmi3LogEnvironment *env = (Fmi3LogEnvironment *)calloc(1, sizeof(*env));
    if (env == NULL) return NULL;
    env->instanceEnvironment = instanceEnvironment;
    env->logMessage = logMessage;
    ModelInstance *comp = createModelInstance(instanceName, type, fmi3LogMessage, env, loggingOn);
    if (comp == NULL) free(env);
    return comp;
}

fmi3Instance fmi3InstantiateModelExchange(fmi3String instanceName, fmi3String instantiationToken,
                                          fmi3String resourcePath, fmi3Boolean visible,
                                          fmi3Boolean loggingOn,
                                          fmi3InstanceEnvironment instanceEnvironment,
                                          fmi3LogMessageCallback logMessage) {
    (void)resourcePath;
    (void)visible;
    return instantiate(instanceName, ModelExchange, instantiationToken, loggingOn,
                       instanceEnvironment, logMessage);
}

fmi3Instance fmi3InstantiateCoSimulation(fmi3String instanceName, fmi3String instantiationToken,
                                         fmi3String resourcePath, fmi3Boolean visible,
                                         fmi3Boolean loggingOn, fmi3Boolean eventModeUsed,
                                         fmi3Boolean earlyReturnAllowed,
                                         const fmi3ValueReference requiredIntermediateVariables[],
                                         size_t nRequiredIntermediateVariables,
                                         fmi3InstanceEnvironment instanceEnvironment,
                                         fmi3LogMessageCallback logMessage,
                                         fmi3IntermediateUpdateCallback intermediateUpdate) {
    (void)resourcePath; (void)visible; (void)earlyReturnAllowed;
    (void)requiredIntermediateVariables; (void)nRequiredIntermediateVariables;
    (void)intermediateUpdate;
    if (eventModeUsed) {
        /* the model description declares no hasEventMode: the standard says refuse */
        if (logMessage) {
            logMessage(instanceEnvironment, fmi3Error, "logStatusError",
                       "eventModeUsed = true refused: this FMU has no event mode "
                       "(Co-Simulation hasEventMode is false)");
        }
        return NULL;
    }
    return instantiate(instanceName, CoSimulation, instantiationToken, loggingOn,
                       instanceEnvironment, logMessage);
}

fmi3Instance fmi3InstantiateScheduledExecution(fmi3String instanceName, fmi3String instantiationToken,
                                               fmi3String resourcePath, fmi3Boolean visible,
                                               fmi3Boolean loggingOn,
                                               fmi3InstanceEnvironment instanceEnvironment,
                                               fmi3LogMessageCallback logMessage,
                                               fmi3ClockUpdateCallback clockUpdate,
                                               fmi3LockPreemptionCallback lockPreemption,
                                               fmi3UnlockPreemptionCallback unlockPreemption) {
    (void)instanceName; (void)instantiationToken; (void)resourcePath; (void)visible;
    (void)loggingOn; (void)clockUpdate; (void)lockPreemption; (void)unlockPreemption;
    if (logMessage) {
        logMessage(instanceEnvironment, fmi3Error, "logStatusError",
                   "Scheduled Execution is not supported by this model");
    }
    return NULL;
}

void fmi3FreeInstance(fmi3Instance instance) {
    if (instance == NULL) return;
    void *env = COMP->logEnvironment;
    freeModelInstance(COMP);
    free(env);
}

fmi3Status fmi3EnterInitializationMode(fmi3Instance instance, fmi3Boolean toleranceDefined,
                                       fmi3Float64 tolerance, fmi3Float64 startTime,
                                       fmi3Boolean stopTimeDefined, fmi3Float64 stopTime) {
    (void)toleranceDefined; (void)tolerance; (void)stopTimeDefined; (void)stopTime;
    ASSERT_STATE(Instantiated)
    COMP->time = startTime;
    COMP->state = InitializationMode;
    return fmi3OK;
}

fmi3Status fmi3ExitInitializationMode(fmi3Instance instance) {
    ASSERT_STATE(InitializationMode)
    Status status = validateParameters(COMP);
    if (status > Warning) return (fmi3Status)status;
    calculateValues(COMP); /* states take their start values */
    COMP->state = COMP->type == CoSimulation ? StepMode : EventMode;
    calculateValues(COMP);
    return fmi3OK;
}

fmi3Status fmi3EnterEventMode(fmi3Instance instance) {
    ASSERT_STATE(ContinuousTimeMode | EventMode | StepMode)
    COMP->state = EventMode;
    return fmi3OK;
}

fmi3Status fmi3Terminate(fmi3Instance instance) {
    ASSERT_STATE(EventMode | ContinuousTimeMode | StepMode)
    COMP->state = Terminated;
    return fmi3OK;
}

fmi3Status fmi3Reset(fmi3Instance instance) {
    ASSERT_INSTANCE
    COMP->state = Instantiated;
    COMP->time = 0.0;
    setStartValues(COMP);
    return fmi3OK;
}

/* ---------------------------------------------------------------------- */
/* getting and setting values                                              */

fmi3Status fmi3GetFloat64(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                          size_t nValueReferences, fmi3Float64 values[], size_t nValues) {
    ASSERT_INSTANCE
    if (nValueReferences == 0) return fmi3OK;
    ASSERT_NOT_NULL(valueReferences)
    ASSERT_NOT_NULL(values)
    if (nValues != nValueReferences) {
        logError(COMP, "fmi3GetFloat64: nValues = %zu but %zu scalar variables", nValues, nValueReferences);
        return fmi3Error;
    }
    if (COMP->isDirtyValues) calculateValues(COMP);
    for (size_t i = 0; i < nValueReferences; i++) {
        Status status = getFloat64(COMP, (ValueReference)valueReferences[i], &values[i]);
        if (status > Warning) return (fmi3Status)status;
    }
    return fmi3OK;
}

fmi3Status fmi3SetFloat64(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                          size_t nValueReferences, const fmi3Float64 values[], size_t nValues) {
    ASSERT_INSTANCE
    if (nValueReferences == 0) return fmi3OK;
    ASSERT_NOT_NULL(valueReferences)
    ASSERT_NOT_NULL(values)
    if (nValues != nValueReferences) {
        logError(COMP, "fmi3SetFloat64: nValues = %zu but %zu scalar variables", nValues, nValueReferences);
        return fmi3Error;
    }
    for (size_t i = 0; i < nValueReferences; i++) {
        Status status = setFloat64(COMP, (ValueReference)valueReferences[i], values[i]);
        if (status > Warning) return (fmi3Status)status;
    }
    return fmi3OK;
}

fmi3Status fmi3GetBoolean(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                          size_t nValueReferences, fmi3Boolean values[], size_t nValues) {
    ASSERT_INSTANCE
    if (nValueReferences == 0) return fmi3OK;
    ASSERT_NOT_NULL(valueReferences)
    ASSERT_NOT_NULL(values)
    if (nValues != nValueReferences) {
        logError(COMP, "fmi3GetBoolean: nValues = %zu but %zu scalar variables", nValues, nValueReferences);
        return fmi3Error;
    }
    for (size_t i = 0; i < nValueReferences; i++) {
        bool b;
        Status status = getBoolean(COMP, (ValueReference)valueReferences[i], &b);
        if (status > Warning) return (fmi3Status)status;
        values[i] = b;
    }
    return fmi3OK;
}

fmi3Status fmi3SetBoolean(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                          size_t nValueReferences, const fmi3Boolean values[], size_t nValues) {
    ASSERT_INSTANCE
    if (nValueReferences == 0) return fmi3OK;
    ASSERT_NOT_NULL(valueReferences)
    ASSERT_NOT_NULL(values)
    if (nValues != nValueReferences) {
        logError(COMP, "fmi3SetBoolean: nValues = %zu but %zu scalar variables", nValues, nValueReferences);
        return fmi3Error;
    }
    for (size_t i = 0; i < nValueReferences; i++) {
        Status status = setBoolean(COMP, (ValueReference)valueReferences[i], values[i]);
        if (status > Warning) return (fmi3Status)status;
    }
    return fmi3OK;
}

/* The model has no variables of these types: any value reference is unknown. */
#define NO_VARIABLES_OF_TYPE(fname, unused, ...) \
    fmi3Status fname(fmi3Instance instance, const fmi3ValueReference valueReferences[], \
                     size_t nValueReferences, __VA_ARGS__) { \
        (void)valueReferences; \
        unused \
        ASSERT_INSTANCE \
        if (nValueReferences == 0) return fmi3OK; \
        logError(COMP, "%s: this model has no variables of this type", __func__); \
        return fmi3Error; \
    }

NO_VARIABLES_OF_TYPE(fmi3GetFloat32, (void)values; (void)nValues;,
                     fmi3Float32 values[], size_t nValues)
NO_VARIABLES_OF_TYPE(fmi3GetInt8, (void)values; (void)nValues;,
                     fmi3Int8 values[], size_t nValues)
NO_VARIABLES_OF_TYPE(fmi3GetUInt8, (void)values; (void)nValues;,
                     fmi3UInt8 values[], size_t nValues)
NO_VARIABLES_OF_TYPE(fmi3GetInt16, (void)values; (void)nValues;,
                     fmi3Int16 values[], size_t nValues)
NO_VARIABLES_OF_TYPE(fmi3GetUInt16, (void)values; (void)nValues;,
                     fmi3UInt16 values[], size_t nValues)
NO_VARIABLES_OF_TYPE(fmi3GetInt32, (void)values; (void)nValues;,
                     fmi3Int32 values[], size_t nValues)
NO_VARIABLES_OF_TYPE(fmi3GetUInt32, (void)values; (void)nValues;,
                     fmi3UInt32 values[], size_t nValues)
NO_VARIABLES_OF_TYPE(fmi3GetInt64, (void)values; (void)nValues;,
                     fmi3Int64 values[], size_t nValues)
NO_VARIABLES_OF_TYPE(fmi3GetUInt64, (void)values; (void)nValues;,
                     fmi3UInt64 values[], size_t nValues)
NO_VARIABLES_OF_TYPE(fmi3GetString, (void)values; (void)nValues;,
                     fmi3String values[], size_t nValues)
NO_VARIABLES_OF_TYPE(fmi3GetBinary, (void)valueSizes; (void)values; (void)nValues;,
                     size_t valueSizes[], fmi3Binary values[], size_t nValues)
NO_VARIABLES_OF_TYPE(fmi3GetClock, (void)values;,
                     fmi3Clock values[])
NO_VARIABLES_OF_TYPE(fmi3SetFloat32, (void)values; (void)nValues;,
                     const fmi3Float32 values[], size_t nValues)
NO_VARIABLES_OF_TYPE(fmi3SetInt8, (void)values; (void)nValues;,
                     const fmi3Int8 values[], size_t nValues)
NO_VARIABLES_OF_TYPE(fmi3SetUInt8, (void)values; (void)nValues;,
                     const fmi3UInt8 values[], size_t nValues)
NO_VARIABLES_OF_TYPE(fmi3SetInt16, (void)values; (void)nValues;,
                     const fmi3Int16 values[], size_t nValues)
NO_VARIABLES_OF_TYPE(fmi3SetUInt16, (void)values; (void)nValues;,
                     const fmi3UInt16 values[], size_t nValues)
NO_VARIABLES_OF_TYPE(fmi3SetInt32, (void)values; (void)nValues;,
                     const fmi3Int32 values[], size_t nValues)
NO_VARIABLES_OF_TYPE(fmi3SetUInt32, (void)values; (void)nValues;,
                     const fmi3UInt32 values[], size_t nValues)
NO_VARIABLES_OF_TYPE(fmi3SetInt64, (void)values; (void)nValues;,
                     const fmi3Int64 values[], size_t nValues)
NO_VARIABLES_OF_TYPE(fmi3SetUInt64, (void)values; (void)nValues;,
                     const fmi3UInt64 values[], size_t nValues)
NO_VARIABLES_OF_TYPE(fmi3SetString, (void)values; (void)nValues;,
                     const fmi3String values[], size_t nValues)
NO_VARIABLES_OF_TYPE(fmi3SetBinary, (void)valueSizes; (void)values; (void)nValues;,
                     const size_t valueSizes[], const fmi3Binary values[], size_t nValues)
NO_VARIABLES_OF_TYPE(fmi3SetClock, (void)values;,
                     const fmi3Clock values[])

/* ---------------------------------------------------------------------- */
/* dependencies, FMU state, derivatives                                    */

fmi3Status fmi3GetNumberOfVariableDependencies(fmi3Instance instance, fmi3ValueReference valueReference,
                                               size_t *nDependencies) {
    (void)valueReference; (void)nDependencies;
    NOT_SUPPORTED
}

fmi3Status fmi3GetVariableDependencies(fmi3Instance instance, fmi3ValueReference dependent,
                                       size_t elementIndicesOfDependent[],
                                       fmi3ValueReference independents[],
                                       size_t elementIndicesOfIndependents[],
                                       fmi3DependencyKind dependencyKinds[], size_t nDependencies) {
    (void)dependent; (void)elementIndicesOfDependent; (void)independents;
    (void)elementIndicesOfIndependents; (void)dependencyKinds; (void)nDependencies;
    NOT_SUPPORTED
}

fmi3Status fmi3GetFMUState(fmi3Instance instance, fmi3FMUState *FMUState) {
    ASSERT_INSTANCE
    ASSERT_NOT_NULL(FMUState)
    ModelSnapshot *snapshot = (ModelSnapshot *)*FMUState;
    if (snapshot == NULL) {
        snapshot = (ModelSnapshot *)calloc(1, sizeof(ModelSnapshot));
        if (snapshot == NULL) {
            logError(COMP, "fmi3GetFMUState: out of memory");
            return fmi3Error;
        }
    }
    saveSnapshot(COMP, snapshot);
    *FMUState = snapshot;
    return fmi3OK;
}

fmi3Status fmi3SetFMUState(fmi3Instance instance, fmi3FMUState FMUState) {
    ASSERT_INSTANCE
    return (fmi3Status)restoreSnapshot(COMP, (const ModelSnapshot *)FMUState);
}

fmi3Status fmi3FreeFMUState(fmi3Instance instance, fmi3FMUState *FMUState) {
    ASSERT_INSTANCE
    if (FMUState == NULL) return fmi3OK;
    free(*FMUState);
    *FMUState = NULL;
    return fmi3OK;
}

fmi3Status fmi3SerializedFMUStateSize(fmi3Instance instance, fmi3FMUState FMUState, size_t *size) {
    (void)FMUState;
    ASSERT_INSTANCE
    ASSERT_NOT_NULL(size)
    *size = sizeof(ModelSnapshot);
    return fmi3OK;
}

fmi3Status fmi3SerializeFMUState(fmi3Instance instance, fmi3FMUState FMUState,
                                 fmi3Byte serializedState[], size_t size) {
    ASSERT_INSTANCE
    ASSERT_NOT_NULL(FMUState)
    ASSERT_NOT_NULL(serializedState)
    if (size < sizeof(ModelSnapshot)) {
        logError(COMP, "fmi3SerializeFMUState: buffer of %zu bytes is too small (%zu needed)",
                 size, sizeof(ModelSnapshot));
        return fmi3Error;
    }
    memcpy(serializedState, FMUState, sizeof(ModelSnapshot));
    return fmi3OK;
}

fmi3Status fmi3DeserializeFMUState(fmi3Instance instance, const fmi3Byte serializedState[],
                                   size_t size, fmi3FMUState *FMUState) {
    ASSERT_INSTANCE
    ASSERT_NOT_NULL(serializedState)
    ASSERT_NOT_NULL(FMUState)
    if (size != sizeof(ModelSnapshot) ||
        ((const ModelSnapshot *)(const void *)serializedState)->magic != MODEL_SNAPSHOT_MAGIC) {
        logError(COMP, "fmi3DeserializeFMUState: not a serialized state of this model");
        return fmi3Error;
    }
    ModelSnapshot *snapshot = (ModelSnapshot *)*FMUState;
    if (snapshot == NULL) snapshot = (ModelSnapshot *)calloc(1, sizeof(ModelSnapshot));
    if (snapshot == NULL) return fmi3Error;
    memcpy(snapshot, serializedState, sizeof(ModelSnapshot));
    *FMUState = snapshot;
    return fmi3OK;
}

fmi3Status fmi3GetDirectionalDerivative(fmi3Instance instance, const fmi3ValueReference unknowns[],
                                        size_t nUnknowns, const fmi3ValueReference knowns[],
                                        size_t nKnowns, const fmi3Float64 seed[], size_t nSeed,
                                        fmi3Float64 sensitivity[], size_t nSensitivity) {
    (void)unknowns; (void)nUnknowns; (void)knowns; (void)nKnowns; (void)seed; (void)nSeed;
    (void)sensitivity; (void)nSensitivity;
    NOT_SUPPORTED
}

fmi3Status fmi3GetAdjointDerivative(fmi3Instance instance, const fmi3ValueReference unknowns[],
                                    size_t nUnknowns, const fmi3ValueReference knowns[],
                                    size_t nKnowns, const fmi3Float64 seed[], size_t nSeed,
                                    fmi3Float64 sensitivity[], size_t nSensitivity) {
    (void)unknowns; (void)nUnknowns; (void)knowns; (void)nKnowns; (void)seed; (void)nSeed;
    (void)sensitivity; (void)nSensitivity;
    NOT_SUPPORTED
}

/* ---------------------------------------------------------------------- */
/* configuration, clocks, discrete states                                  */

fmi3Status fmi3EnterConfigurationMode(fmi3Instance instance) { NOT_SUPPORTED }

fmi3Status fmi3ExitConfigurationMode(fmi3Instance instance) { NOT_SUPPORTED }

fmi3Status fmi3GetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                  size_t nValueReferences, fmi3Float64 intervals[],
                                  fmi3IntervalQualifier qualifiers[]) {
    (void)valueReferences; (void)nValueReferences; (void)intervals; (void)qualifiers;
    NOT_SUPPORTED
}

fmi3Status fmi3GetIntervalFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                   size_t nValueReferences, fmi3UInt64 counters[],
                                   fmi3UInt64 resolutions[], fmi3IntervalQualifier qualifiers[]) {
    (void)valueReferences; (void)nValueReferences; (void)counters; (void)resolutions;
    (void)qualifiers;
    NOT_SUPPORTED
}

fmi3Status fmi3GetShiftDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                               size_t nValueReferences, fmi3Float64 shifts[]) {
    (void)valueReferences; (void)nValueReferences; (void)shifts;
    NOT_SUPPORTED
}

fmi3Status fmi3GetShiftFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                size_t nValueReferences, fmi3UInt64 counters[],
                                fmi3UInt64 resolutions[]) {
    (void)valueReferences; (void)nValueReferences; (void)counters; (void)resolutions;
    NOT_SUPPORTED
}

fmi3Status fmi3SetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                  size_t nValueReferences, const fmi3Float64 intervals[]) {
    (void)valueReferences; (void)nValueReferences; (void)intervals;
    NOT_SUPPORTED
}

fmi3Status fmi3SetIntervalFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                   size_t nValueReferences, const fmi3UInt64 counters[],
                                   const fmi3UInt64 resolutions[]) {
    (void)valueReferences; (void)nValueReferences; (void)counters; (void)resolutions;
    NOT_SUPPORTED
}

fmi3Status fmi3SetShiftDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                               size_t nValueReferences, const fmi3Float64 shifts[]) {
    (void)valueReferences; (void)nValueReferences; (void)shifts;
    NOT_SUPPORTED
}

fmi3Status fmi3SetShiftFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                size_t nValueReferences, const fmi3UInt64 counters[],
                                const fmi3UInt64 resolutions[]) {
    (void)valueReferences; (void)nValueReferences; (void)counters; (void)resolutions;
    NOT_SUPPORTED
}

fmi3Status fmi3EvaluateDiscreteStates(fmi3Instance instance) {
    ASSERT_INSTANCE
    return fmi3OK; /* no discrete states */
}

fmi3Status fmi3UpdateDiscreteStates(fmi3Instance instance, fmi3Boolean *discreteStatesNeedUpdate,
                                    fmi3Boolean *terminateSimulation,
                                    fmi3Boolean *nominalsOfContinuousStatesChanged,
                                    fmi3Boolean *valuesOfContinuousStatesChanged,
                                    fmi3Boolean *nextEventTimeDefined, fmi3Float64 *nextEventTime) {
    ASSERT_STATE(EventMode)
    if (discreteStatesNeedUpdate) *discreteStatesNeedUpdate = false;
    if (terminateSimulation) *terminateSimulation = false;
    if (nominalsOfContinuousStatesChanged) *nominalsOfContinuousStatesChanged = false;
    if (valuesOfContinuousStatesChanged) *valuesOfContinuousStatesChanged = false;
    if (nextEventTimeDefined) *nextEventTimeDefined = false;
    if (nextEventTime) *nextEventTime = 0.0;
    return fmi3OK;
}

/* ---------------------------------------------------------------------- */
/* Model Exchange                                                          */

fmi3Status fmi3EnterContinuousTimeMode(fmi3Instance instance) {
    ASSERT_STATE(EventMode)
    COMP->state = ContinuousTimeMode;
    return fmi3OK;
}

fmi3Status fmi3CompletedIntegratorStep(fmi3Instance instance, fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi3Boolean *enterEventMode, fmi3Boolean *terminateSimulation) {
    (void)noSetFMUStatePriorToCurrentPoint;
    ASSERT_STATE(ContinuousTimeMode)
    ASSERT_NOT_NULL(enterEventMode)
    ASSERT_NOT_NULL(terminateSimulation)
    *enterEventMode = false;
    *terminateSimulation = false;
    return fmi3OK;
}

fmi3Status fmi3SetTime(fmi3Instance instance, fmi3Float64 time) {
    ASSERT_STATE(EventMode | ContinuousTimeMode)
    COMP->time = time;
    return fmi3OK;
}

fmi3Status fmi3SetContinuousStates(fmi3Instance instance, const fmi3Float64 continuousStates[],
                                   size_t nContinuousStates) {
    ASSERT_STATE(ContinuousTimeMode | EventMode)
    if (nContinuousStates != NX) {
        logError(COMP, "fmi3SetContinuousStates: nContinuousStates = %zu, this model has %d",
                 nContinuousStates, NX);
        return fmi3Error;
    }
    ASSERT_NOT_NULL(continuousStates)
    setContinuousStates(COMP, continuousStates, nContinuousStates);
    return fmi3OK;
}

fmi3Status fmi3GetContinuousStateDerivatives(fmi3Instance instance, fmi3Float64 derivatives[],
                                             size_t nContinuousStates) {
    ASSERT_STATE(InitializationMode | EventMode | ContinuousTimeMode | Terminated)
    if (nContinuousStates != NX) {
        logError(COMP, "fmi3GetContinuousStateDerivatives: nContinuousStates = %zu, this model has %d",
                 nContinuousStates, NX);
        return fmi3Error;
    }
    ASSERT_NOT_NULL(derivatives)
    if (COMP->isDirtyValues) calculateValues(COMP);
    getDerivatives(COMP, derivatives, nContinuousStates);
    return fmi3OK;
}

fmi3Status fmi3GetEventIndicators(fmi3Instance instance, fmi3Float64 eventIndicators[],
                                  size_t nEventIndicators) {
    (void)eventIndicators;
    ASSERT_INSTANCE
    if (nEventIndicators != NZ) {
        logError(COMP, "fmi3GetEventIndicators: nEventIndicators = %zu, this model has %d",
                 nEventIndicators, NZ);
        return fmi3Error;
    }
    return fmi3OK;
}

fmi3Status fmi3GetContinuousStates(fmi3Instance instance, fmi3Float64 continuousStates[],
                                   size_t nContinuousStates) {
    ASSERT_STATE(InitializationMode | EventMode | ContinuousTimeMode | Terminated)
    if (nContinuousStates != NX) {
        logError(COMP, "fmi3GetContinuousStates: nContinuousStates = %zu, this model has %d",
                 nContinuousStates, NX);
        return fmi3Error;
    }
    ASSERT_NOT_NULL(continuousStates)
    if (COMP->isDirtyValues) calculateValues(COMP);
    getContinuousStates(COMP, continuousStates, nContinuousStates);
    return fmi3OK;
}

fmi3Status fmi3GetNominalsOfContinuousStates(fmi3Instance instance, fmi3Float64 nominals[],
                                             size_t nContinuousStates) {
    ASSERT_INSTANCE
    if (nContinuousStates != NX) {
        logError(COMP, "fmi3GetNominalsOfContinuousStates: nContinuousStates = %zu, this model has %d",
                 nContinuousStates, NX);
        return fmi3Error;
    }
    ASSERT_NOT_NULL(nominals)
    getNominalsOfContinuousStates(COMP, nominals, nContinuousStates);
    return fmi3OK;
}

fmi3Status fmi3GetNumberOfEventIndicators(fmi3Instance instance, size_t *nEventIndicators) {
    ASSERT_INSTANCE
    ASSERT_NOT_NULL(nEventIndicators)
    *nEventIndicators = NZ;
    return fmi3OK;
}

fmi3Status fmi3GetNumberOfContinuousStates(fmi3Instance instance, size_t *nContinuousStates) {
    ASSERT_INSTANCE
    ASSERT_NOT_NULL(nContinuousStates)
    *nContinuousStates = NX;
    return fmi3OK;
}

/* ---------------------------------------------------------------------- */
/* Co-Simulation                                                           */

fmi3Status fmi3EnterStepMode(fmi3Instance instance) {
    ASSERT_STATE(EventMode | StepMode)
    COMP->state = StepMode;
    return fmi3OK;
}

fmi3Status fmi3GetOutputDerivatives(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                    size_t nValueReferences, const fmi3Int32 orders[],
                                    fmi3Float64 values[], size_t nValues) {
    (void)valueReferences; (void)nValueReferences; (void)orders; (void)values; (void)nValues;
    NOT_SUPPORTED
}

fmi3Status fmi3DoStep(fmi3Instance instance, fmi3Float64 currentCommunicationPoint,
                      fmi3Float64 communicationStepSize, fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                      fmi3Boolean *eventHandlingNeeded, fmi3Boolean *terminateSimulation,
                      fmi3Boolean *earlyReturn, fmi3Float64 *lastSuccessfulTime) {
    (void)noSetFMUStatePriorToCurrentPoint;
    ASSERT_STATE(StepMode)
    if (!(communicationStepSize >= 0)) {
        logError(COMP, "fmi3DoStep: communicationStepSize = %g refused: must be >= 0",
                 communicationStepSize);
        return fmi3Error;
    }
    Status status = doFixedStep(COMP, currentCommunicationPoint, communicationStepSize);
    if (eventHandlingNeeded) *eventHandlingNeeded = false;
    if (terminateSimulation) *terminateSimulation = false;
    if (earlyReturn) *earlyReturn = false;
    if (lastSuccessfulTime) *lastSuccessfulTime = COMP->time;
    return (fmi3Status)status;
}

/* ---------------------------------------------------------------------- */
/* Scheduled Execution                                                     */

fmi3Status fmi3ActivateModelPartition(fmi3Instance instance, fmi3ValueReference clockReference,
                                      fmi3Float64 activationTime) {
    (void)clockReference; (void)activationTime;
    NOT_SUPPORTED
}
