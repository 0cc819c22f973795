/* DDMR plant FMU: model configuration (Reference-FMUs layout).
 *
 * The model identifier, the instantiation token, the value references and the
 * model's variables. plant_fmu/variables.py describes the same variables for
 * the modelDescription.xml; plant_fmu/build.py checks that both agree before
 * it builds, so a value reference changed here and not there fails the build.
 */
#ifndef config_h
#define config_h

#include <stdbool.h>

#define MODEL_IDENTIFIER ddmr_plant
#define MODEL_IDENTIFIER_STRING "ddmr_plant"
/* FMI 2 guid and FMI 3 instantiationToken: plant_fmu/build.py derives it from
 * the model description it writes (a SHA-256 of the XML) and generates this
 * header next to the sources of each FMU. */
#include "instantiationToken.h"

/* continuous states: x, y, psi, v, w and the two lagged wheel torques (always
 * present so that the number of states does not depend on a parameter; their
 * derivatives are zero while motor_lag is off) */
#define NX 7
#define NZ 0

typedef enum {
    vr_time = 0, /* FMI 3 independent variable; FMI 2 has none */

    /* continuous states */
    vr_x = 1,
    vr_y = 2,
    vr_psi = 3,
    vr_v = 4,
    vr_w = 5,
    vr_tau_L_lag = 6,
    vr_tau_R_lag = 7,

    /* their derivatives */
    vr_der_x = 8,
    vr_der_y = 9,
    vr_der_psi = 10,
    vr_der_v = 11,
    vr_der_w = 12,
    vr_der_tau_L_lag = 13,
    vr_der_tau_R_lag = 14,

    /* outputs computed from states and inputs */
    vr_omega_L = 15,
    vr_omega_R = 16,
    vr_tau_L_applied = 17,
    vr_tau_R_applied = 18,

    /* inputs */
    vr_tau_L = 19,
    vr_tau_R = 20,
    vr_xi_L = 21,
    vr_xi_R = 22,
    vr_delta_v = 23,
    vr_delta_w = 24,

    /* fixed parameters */
    vr_m = 25,
    vr_J_z = 26,
    vr_I_w = 27,
    vr_r = 28,
    vr_L = 29,
    vr_a0 = 30,
    vr_c_r = 31,
    vr_c_w = 32,
    vr_tau_max = 33,
    vr_coulomb = 34,   /* Boolean */
    vr_F_c = 35,
    vr_T_c = 36,
    vr_v_eps = 37,
    vr_motor_lag = 38, /* Boolean */
    vr_T_m = 39,
    vr_h_max = 40,
    vr_x0 = 41,
    vr_y0 = 42,
    vr_psi0 = 43,
    vr_v0 = 44,
    vr_w0 = 45,

    /* tunable parameters (may change between steps) */
    vr_scale_mass = 46,
    vr_scale_inertia = 47,
    vr_scale_friction = 48,

    N_VALUE_REFERENCES = 49
} ValueReference;

typedef struct {
    /* continuous states */
    double x, y, psi, v, w;
    double tau_L_lag, tau_R_lag;

    /* state derivatives, kept up to date by calculateValues */
    double der[NX];

    /* outputs */
    double omega_L, omega_R;
    double tau_L_applied, tau_R_applied;

    /* inputs */
    double tau_L, tau_R;
    double xi_L, xi_R;
    double delta_v, delta_w;

    /* parameters */
    double m, J_z, I_w, r, L, a0;
    double c_r, c_w;
    double tau_max;
    bool coulomb;
    double F_c, T_c, v_eps;
    bool motor_lag;
    double T_m;
    double h_max;
    double x0, y0, psi0, v0, w0;
    double scale_mass, scale_inertia, scale_friction;
} ModelData;

#endif /* config_h */
