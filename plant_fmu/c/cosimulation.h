/* Fixed-step Co-Simulation integrator shared by the FMI 2 and FMI 3 glue. */
#ifndef cosimulation_h
#define cosimulation_h

#include "model.h"

/* A copy of everything that makes up the instance's state (FMU state). */
typedef struct {
    unsigned int magic;
    double time;
    ModelState state;
    ModelData M;
} ModelSnapshot;

#define MODEL_SNAPSHOT_MAGIC 0x444d5231u /* "DMR1" */

ModelInstance *createModelInstance(const char *instanceName, InterfaceType type,
                                   LogMessageFunction logMessage, void *logEnvironment,
                                   bool loggingOn);
void freeModelInstance(ModelInstance *comp);
void saveSnapshot(const ModelInstance *comp, ModelSnapshot *snapshot);
Status restoreSnapshot(ModelInstance *comp, const ModelSnapshot *snapshot);

/* The most internal RK4 steps one doStep takes (about 0.1 s of CPU); more is refused. */
#define MAX_SUB_STEPS 1000000

/* Number of equal sub-steps, each no larger than hMax, that make up h
 * (MAX_SUB_STEPS + 1 when more would be needed). */
size_t numberOfSubSteps(double h, double hMax);

/* Advances the instance from currentTime by h with classic RK4 in equal
 * sub-steps no larger than maxStepSize(comp); inputs are held constant. */
Status doFixedStep(ModelInstance *comp, double currentTime, double h);

#endif /* cosimulation_h */
