/* Generic parts shared by the FMI 2 and FMI 3 glue: logging helpers and the
 * fixed-step RK4 integrator of the Co-Simulation interface. Model-agnostic:
 * it reaches the model only through model.h. */
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "cosimulation.h"
#include "model.h"

#define MESSAGE_SIZE 512

static void logFormatted(ModelInstance *comp, Status status, const char *category,
                         const char *format, va_list args) {
    if (comp->logMessage == NULL) return;
    char message[MESSAGE_SIZE];
    vsnprintf(message, sizeof(message), format, args);
    comp->logMessage(comp->logEnvironment, comp->instanceName, status, category, message);
}

void logError(ModelInstance *comp, const char *format, ...) {
    /* errors are always reported, whatever the debug logging switch says */
    va_list args;
    va_start(args, format);
    logFormatted(comp, Error, "logStatusError", format, args);
    va_end(args);
}

void logEvent(ModelInstance *comp, const char *format, ...) {
    if (!comp->logEvents) return;
    va_list args;
    va_start(args, format);
    logFormatted(comp, OK, "logEvents", format, args);
    va_end(args);
}

ModelInstance *createModelInstance(const char *instanceName, InterfaceType type,
                                   LogMessageFunction logMessage, void *logEnvironment,
                                   bool loggingOn) {
    ModelInstance *comp = (ModelInstance *)calloc(1, sizeof(ModelInstance));
    if (comp == NULL) return NULL;
    size_t length = strlen(instanceName) + 1;
    comp->instanceName = (char *)malloc(length);
    if (comp->instanceName == NULL) {
        free(comp);
        return NULL;
    }
    memcpy(comp->instanceName, instanceName, length);
    comp->type = type;
    comp->state = Instantiated;
    comp->time = 0.0;
    comp->logEvents = loggingOn;
    comp->logMessage = logMessage;
    comp->logEnvironment = logEnvironment;
    setStartValues(comp);
    return comp;
}

void freeModelInstance(ModelInstance *comp) {
    if (comp == NULL) return;
    free(comp->instanceName);
    free(comp);
}

void saveSnapshot(const ModelInstance *comp, ModelSnapshot *snapshot) {
    snapshot->magic = MODEL_SNAPSHOT_MAGIC;
    snapshot->time = comp->time;
    snapshot->state = comp->state;
    snapshot->M = comp->M;
}

Status restoreSnapshot(ModelInstance *comp, const ModelSnapshot *snapshot) {
    if (snapshot == NULL || snapshot->magic != MODEL_SNAPSHOT_MAGIC) {
        logError(comp, "FMU state was not made by this model");
        return Error;
    }
    comp->time = snapshot->time;
    comp->state = snapshot->state;
    comp->M = snapshot->M;
    comp->isDirtyValues = true;
    return OK;
}

size_t numberOfSubSteps(double h, double hMax) {
    /* the tolerance keeps h = 10 * hMax (in floating point) at 10 sub-steps */
    double n = ceil(h / hMax - 1e-9);
    if (!(n <= (double)MAX_SUB_STEPS)) return MAX_SUB_STEPS + 1; /* also inf and NaN: no cast out of range */
    return n < 1 ? 1 : (size_t)n;
}

Status doFixedStep(ModelInstance *comp, double currentTime, double h) {
    double x[NX], x0[NX], k1[NX], k2[NX], k3[NX], k4[NX];
    const size_t n = numberOfSubSteps(h, maxStepSize(comp));
    if (n > MAX_SUB_STEPS) {
        /* refused rather than computed for minutes in one call, deaf to the caller's signals */
        logError(comp, "doStep: h = %g s with h_max = %g s needs more than %d internal steps; raise h_max "
                 "(at least %g s)", h, maxStepSize(comp), MAX_SUB_STEPS, h / MAX_SUB_STEPS);
        return Error;
    }
    const double hs = h / (double)n;

    getContinuousStates(comp, x0, NX);

    for (size_t step = 0; step < n; step++) {
        /* classic RK4, inputs held constant over the communication step */
        setContinuousStates(comp, x0, NX);
        getDerivatives(comp, k1, NX);

        for (size_t i = 0; i < NX; i++) x[i] = x0[i] + 0.5 * hs * k1[i];
        setContinuousStates(comp, x, NX);
        getDerivatives(comp, k2, NX);

        for (size_t i = 0; i < NX; i++) x[i] = x0[i] + 0.5 * hs * k2[i];
        setContinuousStates(comp, x, NX);
        getDerivatives(comp, k3, NX);

        for (size_t i = 0; i < NX; i++) x[i] = x0[i] + hs * k3[i];
        setContinuousStates(comp, x, NX);
        getDerivatives(comp, k4, NX);

        for (size_t i = 0; i < NX; i++) {
            x0[i] += hs / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
        }
    }

    setContinuousStates(comp, x0, NX);
    comp->time = currentTime + h;
    comp->isDirtyValues = true;
    return OK;
}
