/* FMI 2.0 glue (Model Exchange and Co-Simulation), model-agnostic: converts
 * FMI 2 types and calls at the boundary and reaches the model through
 * model.h and cosimulation.h only. */
#include <stdlib.h>
#include <string.h>

#include "config.h"
#include "model.h"
#include "cosimulation.h"

#include "fmi2Functions.h"

#define MESSAGE_BUFFER_SIZE 512 /* as in cosimulation.c */

/* ---------------------------------------------------------------------- */
/* logging through the importer's callback                                 */

static void fmi2LogMessage(void *logEnvironment, const char *instanceName, Status status,
                           const char *category, const char *message) {
    const fmi2CallbackFunctions *functions = (const fmi2CallbackFunctions *)logEnvironment;
    if (functions == NULL || functions->logger == NULL) return;
    /* The logger is printf-like. The finished message goes in as the format with
     * '%' doubled, not as a "%s" argument: importers that cannot read variadic
     * arguments (ctypes callbacks) then still receive the text. */
    char escaped[2 * MESSAGE_BUFFER_SIZE + 1];
    size_t j = 0;
    for (size_t i = 0; message[i] != '\0' && j + 2 < sizeof(escaped); i++) {
        if (message[i] == '%') escaped[j++] = '%';
        escaped[j++] = message[i];
    }
    escaped[j] = '\0';
    functions->logger(functions->componentEnvironment, instanceName, (fmi2Status)status,
                      category, escaped);
}

#define COMP ((ModelInstance *)c)

#define ASSERT_NOT_NULL(p) \
    if ((p) == NULL) { logError(COMP, "%s: argument " #p " must not be NULL", __func__); return fmi2Error; }

#define ASSERT_STATE(mask) \
    if (c == NULL) return fmi2Error; \
    if (!(COMP->state & (mask))) { \
        logError(COMP, "%s must not be called in the current state", __func__); \
        return fmi2Error; \
    }

/* ---------------------------------------------------------------------- */
/* common functions                                                        */

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }

const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories,
                               const fmi2String categories[]) {
    (void)nCategories;
    (void)categories;
    if (c == NULL) return fmi2Error;
    COMP->logEvents = loggingOn ? true : false;
    return fmi2OK;
}

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation,
                              const fmi2CallbackFunctions *functions, fmi2Boolean visible,
                              fmi2Boolean loggingOn) {
    (void)fmuResourceLocation;
    (void)visible;
    if (functions == NULL || instanceName == NULL) return NULL;

    if (fmuGUID == NULL || strcmp(fmuGUID, INSTANTIATION_TOKEN) != 0) {
        if (functions->logger) {
            functions->logger(functions->componentEnvironment, instanceName, fmi2Error,
                              "logStatusError",
                              "fmuGUID does not match this binary's " INSTANTIATION_TOKEN);
        }
        return NULL;
    }

    /* keep our own copy: the importer's struct need not outlive this call */
    fmi2CallbackFunctions *copy = (fmi2CallbackFunctions *)calloc(1, sizeof(*copy));
    if (copy == NULL) return NULL;
    *copy = *functions;

    InterfaceType type = fmuType == fmi2CoSimulation ? CoSimulation : ModelExchange;
    ModelInstance *comp = createModelInstance(instanceName, type, fmi2LogMessage, copy,
                                              loggingOn ? true : false);
    if (comp == NULL) {
        free(copy);
        return NULL;
    }
    return comp;
}

void fmi2FreeInstance(fmi2Component c) {
    if (c == NULL) return;
    void *environment = COMP->logEnvironment;
    freeModelInstance(COMP);
    free(environment);
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined,
                               fmi2Real tolerance, fmi2Real startTime,
                               fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
    (void)toleranceDefined;
    (void)tolerance;
    (void)stopTimeDefined;
    (void)stopTime;
    ASSERT_STATE(Instantiated)
    COMP->time = startTime;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    ASSERT_STATE(Instantiated)
    COMP->state = InitializationMode;
    return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    ASSERT_STATE(InitializationMode)
    Status status = validateParameters(COMP);
    if (status > Warning) return (fmi2Status)status;
    calculateValues(COMP); /* states take their start values */
    COMP->state = COMP->type == CoSimulation ? StepMode : EventMode;
    calculateValues(COMP);
    return fmi2OK;
}

fmi2Status fmi2Terminate(fmi2Component c) {
    ASSERT_STATE(EventMode | ContinuousTimeMode | StepMode)
    COMP->state = Terminated;
    return fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component c) {
    if (c == NULL) return fmi2Error;
    COMP->state = Instantiated;
    COMP->time = 0.0;
    setStartValues(COMP);
    return fmi2OK;
}

/* ---------------------------------------------------------------------- */
/* getting and setting values                                              */

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                       fmi2Real value[]) {
    if (c == NULL) return fmi2Error;
    if (nvr > 0) { ASSERT_NOT_NULL(vr) ASSERT_NOT_NULL(value) }
    if (COMP->isDirtyValues) calculateValues(COMP);
    for (size_t i = 0; i < nvr; i++) {
        if (vr[i] == vr_time) { /* FMI 2 declares no time variable: not a Real of this model */
            logError(COMP, "fmi2GetReal: unknown value reference %u", (unsigned)vr[i]);
            return fmi2Error;
        }
        Status status = getFloat64(COMP, (ValueReference)vr[i], &value[i]);
        if (status > Warning) return (fmi2Status)status;
    }
    return fmi2OK;
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          fmi2Integer value[]) {
    (void)value;
    if (c == NULL) return fmi2Error;
    if (nvr > 0) {
        logError(COMP, "fmi2GetInteger: this model has no Integer variables");
        return fmi2Error;
    }
    (void)vr;
    return fmi2OK;
}

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          fmi2Boolean value[]) {
    if (c == NULL) return fmi2Error;
    if (nvr > 0) { ASSERT_NOT_NULL(vr) ASSERT_NOT_NULL(value) }
    for (size_t i = 0; i < nvr; i++) {
        bool b;
        Status status = getBoolean(COMP, (ValueReference)vr[i], &b);
        if (status > Warning) return (fmi2Status)status;
        value[i] = b ? fmi2True : fmi2False;
    }
    return fmi2OK;
}

fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                         fmi2String value[]) {
    (void)vr;
    (void)value;
    if (c == NULL) return fmi2Error;
    if (nvr > 0) {
        logError(COMP, "fmi2GetString: this model has no String variables");
        return fmi2Error;
    }
    return fmi2OK;
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                       const fmi2Real value[]) {
    if (c == NULL) return fmi2Error;
    if (nvr > 0) { ASSERT_NOT_NULL(vr) ASSERT_NOT_NULL(value) }
    for (size_t i = 0; i < nvr; i++) {
        Status status = setFloat64(COMP, (ValueReference)vr[i], value[i]);
        if (status > Warning) return (fmi2Status)status;
    }
    return fmi2OK;
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          const fmi2Integer value[]) {
    (void)vr;
    (void)value;
    if (c == NULL) return fmi2Error;
    if (nvr > 0) {
        logError(COMP, "fmi2SetInteger: this model has no Integer variables");
        return fmi2Error;
    }
    return fmi2OK;
}

fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          const fmi2Boolean value[]) {
    if (c == NULL) return fmi2Error;
    if (nvr > 0) { ASSERT_NOT_NULL(vr) ASSERT_NOT_NULL(value) }
    for (size_t i = 0; i < nvr; i++) {
        Status status = setBoolean(COMP, (ValueReference)vr[i], value[i] != fmi2False);
        if (status > Warning) return (fmi2Status)status;
    }
    return fmi2OK;
}

fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                         const fmi2String value[]) {
    (void)vr;
    (void)value;
    if (c == NULL) return fmi2Error;
    if (nvr > 0) {
        logError(COMP, "fmi2SetString: this model has no String variables");
        return fmi2Error;
    }
    return fmi2OK;
}

/* ---------------------------------------------------------------------- */
/* FMU state                                                               */

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    if (c == NULL) return fmi2Error;
    ASSERT_NOT_NULL(FMUstate)
    ModelSnapshot *snapshot = (ModelSnapshot *)*FMUstate;
    if (snapshot == NULL) {
        snapshot = (ModelSnapshot *)calloc(1, sizeof(ModelSnapshot));
        if (snapshot == NULL) {
            logError(COMP, "fmi2GetFMUstate: out of memory");
            return fmi2Error;
        }
    }
    saveSnapshot(COMP, snapshot);
    *FMUstate = snapshot;
    return fmi2OK;
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate) {
    if (c == NULL) return fmi2Error;
    return (fmi2Status)restoreSnapshot(COMP, (const ModelSnapshot *)FMUstate);
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    if (c == NULL) return fmi2Error;
    if (FMUstate == NULL) return fmi2OK;
    free(*FMUstate);
    *FMUstate = NULL;
    return fmi2OK;
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t *size) {
    (void)FMUstate;
    if (c == NULL) return fmi2Error;
    ASSERT_NOT_NULL(size)
    *size = sizeof(ModelSnapshot);
    return fmi2OK;
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate, fmi2Byte serializedState[],
                                 size_t size) {
    if (c == NULL) return fmi2Error;
    ASSERT_NOT_NULL(FMUstate)
    ASSERT_NOT_NULL(serializedState)
    if (size < sizeof(ModelSnapshot)) {
        logError(COMP, "fmi2SerializeFMUstate: buffer of %zu bytes is too small (%zu needed)",
                 size, sizeof(ModelSnapshot));
        return fmi2Error;
    }
    memcpy(serializedState, FMUstate, sizeof(ModelSnapshot));
    return fmi2OK;
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[], size_t size,
                                   fmi2FMUstate *FMUstate) {
    if (c == NULL) return fmi2Error;
    ASSERT_NOT_NULL(serializedState)
    ASSERT_NOT_NULL(FMUstate)
    if (size != sizeof(ModelSnapshot) ||
        ((const ModelSnapshot *)(const void *)serializedState)->magic != MODEL_SNAPSHOT_MAGIC) {
        logError(COMP, "fmi2DeSerializeFMUstate: not a serialized state of this model");
        return fmi2Error;
    }
    ModelSnapshot *snapshot = (ModelSnapshot *)*FMUstate;
    if (snapshot == NULL) snapshot = (ModelSnapshot *)calloc(1, sizeof(ModelSnapshot));
    if (snapshot == NULL) return fmi2Error;
    memcpy(snapshot, serializedState, sizeof(ModelSnapshot));
    *FMUstate = snapshot;
    return fmi2OK;
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[],
                                        size_t nUnknown, const fmi2ValueReference vKnown_ref[],
                                        size_t nKnown, const fmi2Real dvKnown[],
                                        fmi2Real dvUnknown[]) {
    (void)vUnknown_ref; (void)nUnknown; (void)vKnown_ref; (void)nKnown;
    (void)dvKnown; (void)dvUnknown;
    if (c == NULL) return fmi2Error;
    logError(COMP, "fmi2GetDirectionalDerivative is not supported");
    return fmi2Error;
}

/* ---------------------------------------------------------------------- */
/* Model Exchange                                                          */

fmi2Status fmi2EnterEventMode(fmi2Component c) {
    ASSERT_STATE(EventMode | ContinuousTimeMode)
    COMP->state = EventMode;
    return fmi2OK;
}

fmi2Status fmi2NewDiscreteStates(fmi2Component c, fmi2EventInfo *eventInfo) {
    ASSERT_STATE(EventMode)
    ASSERT_NOT_NULL(eventInfo)
    /* no discrete states, no time or state events */
    eventInfo->newDiscreteStatesNeeded = fmi2False;
    eventInfo->terminateSimulation = fmi2False;
    eventInfo->nominalsOfContinuousStatesChanged = fmi2False;
    eventInfo->valuesOfContinuousStatesChanged = fmi2False;
    eventInfo->nextEventTimeDefined = fmi2False;
    eventInfo->nextEventTime = 0.0;
    return fmi2OK;
}

fmi2Status fmi2EnterContinuousTimeMode(fmi2Component c) {
    ASSERT_STATE(EventMode)
    COMP->state = ContinuousTimeMode;
    return fmi2OK;
}

fmi2Status fmi2CompletedIntegratorStep(fmi2Component c, fmi2Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi2Boolean *enterEventMode, fmi2Boolean *terminateSimulation) {
    (void)noSetFMUStatePriorToCurrentPoint;
    ASSERT_STATE(ContinuousTimeMode)
    ASSERT_NOT_NULL(enterEventMode)
    ASSERT_NOT_NULL(terminateSimulation)
    *enterEventMode = fmi2False;
    *terminateSimulation = fmi2False;
    return fmi2OK;
}

fmi2Status fmi2SetTime(fmi2Component c, fmi2Real time) {
    ASSERT_STATE(EventMode | ContinuousTimeMode)
    COMP->time = time;
    return fmi2OK;
}

fmi2Status fmi2SetContinuousStates(fmi2Component c, const fmi2Real x[], size_t nx) {
    ASSERT_STATE(ContinuousTimeMode | EventMode)
    if (nx != NX) {
        logError(COMP, "fmi2SetContinuousStates: nx = %zu, this model has %d states", nx, NX);
        return fmi2Error;
    }
    ASSERT_NOT_NULL(x)
    setContinuousStates(COMP, x, nx);
    return fmi2OK;
}

fmi2Status fmi2GetDerivatives(fmi2Component c, fmi2Real derivatives[], size_t nx) {
    ASSERT_STATE(InitializationMode | EventMode | ContinuousTimeMode | Terminated)
    if (nx != NX) {
        logError(COMP, "fmi2GetDerivatives: nx = %zu, this model has %d states", nx, NX);
        return fmi2Error;
    }
    ASSERT_NOT_NULL(derivatives)
    if (COMP->isDirtyValues) calculateValues(COMP);
    getDerivatives(COMP, derivatives, nx);
    return fmi2OK;
}

fmi2Status fmi2GetEventIndicators(fmi2Component c, fmi2Real eventIndicators[], size_t ni) {
    (void)eventIndicators;
    if (c == NULL) return fmi2Error;
    if (ni != NZ) {
        logError(COMP, "fmi2GetEventIndicators: ni = %zu, this model has %d", ni, NZ);
        return fmi2Error;
    }
    return fmi2OK;
}

fmi2Status fmi2GetContinuousStates(fmi2Component c, fmi2Real x[], size_t nx) {
    ASSERT_STATE(InitializationMode | EventMode | ContinuousTimeMode | Terminated)
    if (nx != NX) {
        logError(COMP, "fmi2GetContinuousStates: nx = %zu, this model has %d states", nx, NX);
        return fmi2Error;
    }
    ASSERT_NOT_NULL(x)
    if (COMP->isDirtyValues) calculateValues(COMP);
    getContinuousStates(COMP, x, nx);
    return fmi2OK;
}

fmi2Status fmi2GetNominalsOfContinuousStates(fmi2Component c, fmi2Real x_nominal[], size_t nx) {
    if (c == NULL) return fmi2Error;
    if (nx != NX) {
        logError(COMP, "fmi2GetNominalsOfContinuousStates: nx = %zu, this model has %d states", nx, NX);
        return fmi2Error;
    }
    ASSERT_NOT_NULL(x_nominal)
    getNominalsOfContinuousStates(COMP, x_nominal, nx);
    return fmi2OK;
}

/* ---------------------------------------------------------------------- */
/* Co-Simulation                                                           */

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[]) {
    (void)vr; (void)nvr; (void)order; (void)value;
    if (c == NULL) return fmi2Error;
    logError(COMP, "fmi2SetRealInputDerivatives is not supported (canInterpolateInputs=false)");
    return fmi2Error;
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                        const fmi2Integer order[], fmi2Real value[]) {
    (void)vr; (void)nvr; (void)order; (void)value;
    if (c == NULL) return fmi2Error;
    logError(COMP, "fmi2GetRealOutputDerivatives is not supported (maxOutputDerivativeOrder=0)");
    return fmi2Error;
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint,
                      fmi2Real communicationStepSize, fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    (void)noSetFMUStatePriorToCurrentPoint;
    ASSERT_STATE(StepMode)
    if (!(communicationStepSize >= 0)) {
        logError(COMP, "fmi2DoStep: communicationStepSize = %g refused: must be >= 0",
                 communicationStepSize);
        return fmi2Error;
    }
    return (fmi2Status)doFixedStep(COMP, currentCommunicationPoint, communicationStepSize);
}

fmi2Status fmi2CancelStep(fmi2Component c) {
    if (c == NULL) return fmi2Error;
    logError(COMP, "fmi2CancelStep: doStep never returns pending");
    return fmi2Error;
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value) {
    (void)s; (void)value;
    if (c == NULL) return fmi2Error;
    return fmi2Discard;
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value) {
    if (c == NULL) return fmi2Error;
    if (s == fmi2LastSuccessfulTime && value != NULL) {
        *value = COMP->time;
        return fmi2OK;
    }
    return fmi2Discard;
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value) {
    (void)s; (void)value;
    if (c == NULL) return fmi2Error;
    return fmi2Discard;
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value) {
    if (c == NULL) return fmi2Error;
    if (s == fmi2Terminated && value != NULL) {
        *value = fmi2False;
        return fmi2OK;
    }
    return fmi2Discard;
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value) {
    (void)s; (void)value;
    if (c == NULL) return fmi2Error;
    return fmi2Discard;
}
