/* DDMR plant: the physics of a differential-drive mobile robot.
 *
 * Equations as in /shared/design/model-notes.md "Plant" (paper section 2):
 *   kinematics of the point a0 ahead of the axle, Eq. (2.1)/(2.3)
 *     dx/dt   = v cos(psi) - a0 w sin(psi)
 *     dy/dt   = v sin(psi) + a0 w cos(psi)
 *     dpsi/dt = w
 *   dynamics, Eq. (2.4)/(2.5): d(v, w)/dt = K_A (v, w) + K_B (tau_L, tau_R) + Delta
 *     d = L/2, m_eff = m + 2 I_w / r^2, J_eff = J_z + 2 I_w d^2 / r^2
 *     K_A = -diag(c_r / m_eff, c_w / J_eff)
 *     K_B = [[1/(r m_eff), 1/(r m_eff)], [-d/(r J_eff), d/(r J_eff)]]
 * plus the project's options (model-notes.md): torque saturation at tau_max,
 * a first-order motor torque lag, smoothed Coulomb friction, a torque
 * disturbance xi per wheel and tunable mass/inertia/friction scale factors.
 *
 * This file sees no FMI type (see model.h).
 */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>

#include "config.h"
#include "model.h"

/* ---------------------------------------------------------------------- */
/* start values                                                            */

void setStartValues(ModelInstance *comp) {
    ModelData *M = &comp->M;

    /* paper Table 2 */
    M->r = 0.095;     /* m */
    M->L = 0.330;     /* m, track width (d = L/2) */
    M->m = 9.0;       /* kg */
    M->J_z = 0.35;    /* kg m^2 */
    M->I_w = 0.001;   /* kg m^2 */
    M->a0 = 0.10;     /* m */

    /* project defaults (not in the paper, model-notes.md) */
    M->c_r = 1.0;     /* N s/m */
    M->c_w = 0.1;     /* N m s/rad */
    M->tau_max = 5.0; /* N m per wheel */
    M->coulomb = false;
    M->F_c = 1.0;     /* N, against v */
    M->T_c = 0.05;    /* N m, against w */
    M->v_eps = 0.01;  /* smoothing speed of tanh(speed / v_eps) */
    M->motor_lag = false;
    M->T_m = 0.02;    /* s */
    M->h_max = 1e-3;  /* s */

    M->x0 = 0.0;
    M->y0 = 0.0;
    M->psi0 = 0.0;
    M->v0 = 0.0;
    M->w0 = 0.0;

    M->scale_mass = 1.0;
    M->scale_inertia = 1.0;
    M->scale_friction = 1.0;

    M->tau_L = M->tau_R = 0.0;
    M->xi_L = M->xi_R = 0.0;
    M->delta_v = M->delta_w = 0.0;

    M->x = M->x0;
    M->y = M->y0;
    M->psi = M->psi0;
    M->v = M->v0;
    M->w = M->w0;
    M->tau_L_lag = 0.0;
    M->tau_R_lag = 0.0;

    comp->isDirtyValues = true;
}

/* ---------------------------------------------------------------------- */
/* physics                                                                 */

static double saturate(double u, double limit) {
    return u > limit ? limit : (u < -limit ? -limit : u);
}

/* Torque the actuators apply to each wheel (before the disturbance xi). */
static void appliedTorques(const ModelData *M, double *tau_L, double *tau_R) {
    if (M->motor_lag) {
        *tau_L = M->tau_L_lag;
        *tau_R = M->tau_R_lag;
    } else {
        *tau_L = saturate(M->tau_L, M->tau_max);
        *tau_R = saturate(M->tau_R, M->tau_max);
    }
}

static void computeDerivatives(const ModelData *M, double der[NX]) {
    const double d = M->L / 2;  /* the paper's undefined d: half track (erratum 2) */
    const double r = M->r;
    const double m = M->scale_mass * M->m;
    const double J_z = M->scale_inertia * M->J_z;
    const double m_eff = m + 2 * M->I_w / (r * r);
    const double J_eff = J_z + 2 * M->I_w * d * d / (r * r);  /* erratum 2: d = L/2 throughout */
    const double c_r = M->scale_friction * M->c_r;
    const double c_w = M->scale_friction * M->c_w;

    double tau_L, tau_R;
    appliedTorques(M, &tau_L, &tau_R);
    tau_L += M->xi_L;
    tau_R += M->xi_R;

    /* Eq. (2.5) with K_A negative (erratum 1: friction decelerates) */
    double dv = -c_r / m_eff * M->v + (tau_L + tau_R) / (r * m_eff) + M->delta_v;
    double dw = -c_w / J_eff * M->w + d * (tau_R - tau_L) / (r * J_eff) + M->delta_w;

    if (M->coulomb) {
        /* smoothed Coulomb friction against the motion (model-notes.md option) */
        dv -= M->scale_friction * M->F_c * tanh(M->v / M->v_eps) / m_eff;
        dw -= M->scale_friction * M->T_c * tanh(M->w / M->v_eps) / J_eff;
    }

    /* Eq. (2.1): kinematics of the point a0 ahead of the axle */
    const double c = cos(M->psi), s = sin(M->psi);
    der[0] = M->v * c - M->a0 * M->w * s;
    der[1] = M->v * s + M->a0 * M->w * c;
    der[2] = M->w;
    der[3] = dv;
    der[4] = dw;

    if (M->motor_lag) {
        /* first-order lag of the saturated command: T_m dtau/dt = sat(cmd) - tau */
        der[5] = (saturate(M->tau_L, M->tau_max) - M->tau_L_lag) / M->T_m;
        der[6] = (saturate(M->tau_R, M->tau_max) - M->tau_R_lag) / M->T_m;
    } else {
        der[5] = 0.0;
        der[6] = 0.0;
    }
}

Status calculateValues(ModelInstance *comp) {
    ModelData *M = &comp->M;

    if (comp->state & (Instantiated | InitializationMode)) {
        /* before initialisation ends the states are their start parameters */
        M->x = M->x0;
        M->y = M->y0;
        M->psi = M->psi0;
        M->v = M->v0;
        M->w = M->w0;
        M->tau_L_lag = 0.0;
        M->tau_R_lag = 0.0;
    }

    const double d = M->L / 2;
    M->omega_R = (M->v + d * M->w) / M->r;
    M->omega_L = (M->v - d * M->w) / M->r;
    appliedTorques(M, &M->tau_L_applied, &M->tau_R_applied);
    computeDerivatives(M, M->der);

    comp->isDirtyValues = false;
    return OK;
}

/* ---------------------------------------------------------------------- */
/* parameter checks                                                        */

static const char *variableName(ValueReference vr) {
    switch (vr) {
        case vr_time: return "time";
        case vr_x: return "x";
        case vr_y: return "y";
        case vr_psi: return "psi";
        case vr_v: return "v";
        case vr_w: return "w";
        case vr_tau_L_lag: return "tau_L_lag";
        case vr_tau_R_lag: return "tau_R_lag";
        case vr_der_x: return "der(x)";
        case vr_der_y: return "der(y)";
        case vr_der_psi: return "der(psi)";
        case vr_der_v: return "der(v)";
        case vr_der_w: return "der(w)";
        case vr_der_tau_L_lag: return "der(tau_L_lag)";
        case vr_der_tau_R_lag: return "der(tau_R_lag)";
        case vr_omega_L: return "omega_L";
        case vr_omega_R: return "omega_R";
        case vr_tau_L_applied: return "tau_L_applied";
        case vr_tau_R_applied: return "tau_R_applied";
        case vr_tau_L: return "tau_L";
        case vr_tau_R: return "tau_R";
        case vr_xi_L: return "xi_L";
        case vr_xi_R: return "xi_R";
        case vr_delta_v: return "delta_v";
        case vr_delta_w: return "delta_w";
        case vr_m: return "m";
        case vr_J_z: return "J_z";
        case vr_I_w: return "I_w";
        case vr_r: return "r";
        case vr_L: return "L";
        case vr_a0: return "a0";
        case vr_c_r: return "c_r";
        case vr_c_w: return "c_w";
        case vr_tau_max: return "tau_max";
        case vr_coulomb: return "coulomb";
        case vr_F_c: return "F_c";
        case vr_T_c: return "T_c";
        case vr_v_eps: return "v_eps";
        case vr_motor_lag: return "motor_lag";
        case vr_T_m: return "T_m";
        case vr_h_max: return "h_max";
        case vr_x0: return "x0";
        case vr_y0: return "y0";
        case vr_psi0: return "psi0";
        case vr_v0: return "v0";
        case vr_w0: return "w0";
        case vr_scale_mass: return "scale_mass";
        case vr_scale_inertia: return "scale_inertia";
        case vr_scale_friction: return "scale_friction";
        default: return NULL;
    }
}

typedef enum { MustBePositive, MustBeNonNegative, AnyFinite } Range;

static Range rangeOf(ValueReference vr) {
    switch (vr) {
        case vr_m: case vr_J_z: case vr_r: case vr_L:
        case vr_v_eps: case vr_T_m: case vr_h_max:
        case vr_scale_mass: case vr_scale_inertia: case vr_scale_friction:
            return MustBePositive;
        case vr_I_w: case vr_tau_max: case vr_c_r: case vr_c_w:
        case vr_F_c: case vr_T_c:
            return MustBeNonNegative;
        default:
            return AnyFinite;
    }
}

/* Shortest decimal form that reads back as the same double (as Python's repr). */
static void formatValue(char *buffer, size_t size, double value) {
    for (int precision = 1; precision <= 17; precision++) {
        snprintf(buffer, size, "%.*g", precision, value);
        if (!isfinite(value) || strtod(buffer, NULL) == value) return;
    }
}

/* Refuses NaN/inf anywhere and out-of-range parameters, naming the variable.
 * The valid path only compares; the value is formatted only for the message. */
static Status refuse(ModelInstance *comp, ValueReference vr, double value, const char *rule) {
    char text[32];
    formatValue(text, sizeof(text), value);
    logError(comp, "%s = %s refused: must be %s", variableName(vr), text, rule);
    return Error;
}

static Status checkValue(ModelInstance *comp, ValueReference vr, double value) {
    if (!isfinite(value)) return refuse(comp, vr, value, "finite");
    switch (rangeOf(vr)) {
        case MustBePositive:
            if (!(value > 0)) return refuse(comp, vr, value, "> 0");
            break;
        case MustBeNonNegative:
            if (!(value >= 0)) return refuse(comp, vr, value, ">= 0");
            break;
        default:
            break;
    }
    return OK;
}

Status validateParameters(ModelInstance *comp) {
    static const ValueReference parameters[] = {
        vr_m, vr_J_z, vr_I_w, vr_r, vr_L, vr_a0, vr_c_r, vr_c_w, vr_tau_max,
        vr_F_c, vr_T_c, vr_v_eps, vr_T_m, vr_h_max,
        vr_x0, vr_y0, vr_psi0, vr_v0, vr_w0,
        vr_scale_mass, vr_scale_inertia, vr_scale_friction,
        vr_tau_L, vr_tau_R, vr_xi_L, vr_xi_R, vr_delta_v, vr_delta_w
    };
    for (size_t i = 0; i < sizeof(parameters) / sizeof(parameters[0]); i++) {
        double value;
        getFloat64(comp, parameters[i], &value);
        Status status = checkValue(comp, parameters[i], value);
        if (status != OK) return status;
    }
    return OK;
}

/* ---------------------------------------------------------------------- */
/* get and set by value reference                                          */

Status getFloat64(ModelInstance *comp, ValueReference vr, double *value) {
    ModelData *M = &comp->M;

    if (vr >= vr_x && vr <= vr_tau_R_applied && comp->isDirtyValues) {
        calculateValues(comp);
    }

    switch (vr) {
        case vr_time: *value = comp->time; return OK;
        case vr_x: *value = M->x; return OK;
        case vr_y: *value = M->y; return OK;
        case vr_psi: *value = M->psi; return OK;
        case vr_v: *value = M->v; return OK;
        case vr_w: *value = M->w; return OK;
        case vr_tau_L_lag: *value = M->tau_L_lag; return OK;
        case vr_tau_R_lag: *value = M->tau_R_lag; return OK;
        case vr_der_x: case vr_der_y: case vr_der_psi: case vr_der_v: case vr_der_w:
        case vr_der_tau_L_lag: case vr_der_tau_R_lag:
            *value = M->der[vr - vr_der_x];
            return OK;
        case vr_omega_L: *value = M->omega_L; return OK;
        case vr_omega_R: *value = M->omega_R; return OK;
        case vr_tau_L_applied: *value = M->tau_L_applied; return OK;
        case vr_tau_R_applied: *value = M->tau_R_applied; return OK;
        case vr_tau_L: *value = M->tau_L; return OK;
        case vr_tau_R: *value = M->tau_R; return OK;
        case vr_xi_L: *value = M->xi_L; return OK;
        case vr_xi_R: *value = M->xi_R; return OK;
        case vr_delta_v: *value = M->delta_v; return OK;
        case vr_delta_w: *value = M->delta_w; return OK;
        case vr_m: *value = M->m; return OK;
        case vr_J_z: *value = M->J_z; return OK;
        case vr_I_w: *value = M->I_w; return OK;
        case vr_r: *value = M->r; return OK;
        case vr_L: *value = M->L; return OK;
        case vr_a0: *value = M->a0; return OK;
        case vr_c_r: *value = M->c_r; return OK;
        case vr_c_w: *value = M->c_w; return OK;
        case vr_tau_max: *value = M->tau_max; return OK;
        case vr_F_c: *value = M->F_c; return OK;
        case vr_T_c: *value = M->T_c; return OK;
        case vr_v_eps: *value = M->v_eps; return OK;
        case vr_T_m: *value = M->T_m; return OK;
        case vr_h_max: *value = M->h_max; return OK;
        case vr_x0: *value = M->x0; return OK;
        case vr_y0: *value = M->y0; return OK;
        case vr_psi0: *value = M->psi0; return OK;
        case vr_v0: *value = M->v0; return OK;
        case vr_w0: *value = M->w0; return OK;
        case vr_scale_mass: *value = M->scale_mass; return OK;
        case vr_scale_inertia: *value = M->scale_inertia; return OK;
        case vr_scale_friction: *value = M->scale_friction; return OK;
        default:
            logError(comp, "getFloat64: unknown value reference %u", (unsigned)vr);
            return Error;
    }
}

Status setFloat64(ModelInstance *comp, ValueReference vr, double value) {
    ModelData *M = &comp->M;
    const char *name = variableName(vr);

    if (name == NULL || vr == vr_coulomb || vr == vr_motor_lag) {
        logError(comp, "setFloat64: unknown value reference %u", (unsigned)vr);
        return Error;
    }
    if (vr < vr_tau_L) {
        logError(comp, "%s cannot be set: it is computed by the model", name);
        return Error;
    }
    if (vr >= vr_m && vr < vr_scale_mass && !(comp->state & (Instantiated | InitializationMode))) {
        logError(comp, "parameter %s is fixed: it cannot be changed after initialization "
                       "(only scale_mass, scale_inertia, scale_friction can)", name);
        return Error;
    }
    Status status = checkValue(comp, vr, value);
    if (status != OK) return status;

    switch (vr) {
        case vr_tau_L: M->tau_L = value; break;
        case vr_tau_R: M->tau_R = value; break;
        case vr_xi_L: M->xi_L = value; break;
        case vr_xi_R: M->xi_R = value; break;
        case vr_delta_v: M->delta_v = value; break;
        case vr_delta_w: M->delta_w = value; break;
        case vr_m: M->m = value; break;
        case vr_J_z: M->J_z = value; break;
        case vr_I_w: M->I_w = value; break;
        case vr_r: M->r = value; break;
        case vr_L: M->L = value; break;
        case vr_a0: M->a0 = value; break;
        case vr_c_r: M->c_r = value; break;
        case vr_c_w: M->c_w = value; break;
        case vr_tau_max: M->tau_max = value; break;
        case vr_F_c: M->F_c = value; break;
        case vr_T_c: M->T_c = value; break;
        case vr_v_eps: M->v_eps = value; break;
        case vr_T_m: M->T_m = value; break;
        case vr_h_max: M->h_max = value; break;
        case vr_x0: M->x0 = value; break;
        case vr_y0: M->y0 = value; break;
        case vr_psi0: M->psi0 = value; break;
        case vr_v0: M->v0 = value; break;
        case vr_w0: M->w0 = value; break;
        case vr_scale_mass: M->scale_mass = value; break;
        case vr_scale_inertia: M->scale_inertia = value; break;
        case vr_scale_friction: M->scale_friction = value; break;
        default:
            logError(comp, "setFloat64: unknown value reference %u", (unsigned)vr);
            return Error;
    }
    comp->isDirtyValues = true;
    return OK;
}

Status getBoolean(ModelInstance *comp, ValueReference vr, bool *value) {
    switch (vr) {
        case vr_coulomb: *value = comp->M.coulomb; return OK;
        case vr_motor_lag: *value = comp->M.motor_lag; return OK;
        default:
            logError(comp, "getBoolean: unknown value reference %u", (unsigned)vr);
            return Error;
    }
}

Status setBoolean(ModelInstance *comp, ValueReference vr, bool value) {
    if (vr != vr_coulomb && vr != vr_motor_lag) {
        logError(comp, "setBoolean: unknown value reference %u", (unsigned)vr);
        return Error;
    }
    if (!(comp->state & (Instantiated | InitializationMode))) {
        logError(comp, "parameter %s is fixed: it cannot be changed after initialization",
                 variableName(vr));
        return Error;
    }
    if (vr == vr_coulomb) comp->M.coulomb = value;
    else comp->M.motor_lag = value;
    comp->isDirtyValues = true;
    return OK;
}

/* ---------------------------------------------------------------------- */
/* continuous states                                                       */

void getContinuousStates(ModelInstance *comp, double x[], size_t nx) {
    const ModelData *M = &comp->M;
    (void)nx;
    x[0] = M->x;
    x[1] = M->y;
    x[2] = M->psi;
    x[3] = M->v;
    x[4] = M->w;
    x[5] = M->tau_L_lag;
    x[6] = M->tau_R_lag;
}

void setContinuousStates(ModelInstance *comp, const double x[], size_t nx) {
    ModelData *M = &comp->M;
    (void)nx;
    M->x = x[0];
    M->y = x[1];
    M->psi = x[2];
    M->v = x[3];
    M->w = x[4];
    M->tau_L_lag = x[5];
    M->tau_R_lag = x[6];
    comp->isDirtyValues = true;
}

void getDerivatives(ModelInstance *comp, double dx[], size_t nx) {
    (void)nx;
    computeDerivatives(&comp->M, dx);
}

void getNominalsOfContinuousStates(ModelInstance *comp, double nominals[], size_t nx) {
    (void)comp;
    for (size_t i = 0; i < nx; i++) nominals[i] = 1.0;
}

double maxStepSize(ModelInstance *comp) {
    return comp->M.h_max;
}
