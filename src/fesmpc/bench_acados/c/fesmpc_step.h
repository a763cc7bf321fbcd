/* fesmpc: the control step of the acados peer, compiled into the solver library (generated; do not edit). */
#ifndef FESMPC_STEP_${name}_H_
#define FESMPC_STEP_${name}_H_
#include "acados_solver_${name}.h"

int custom_update_init_function(${name}_solver_capsule* capsule);
int custom_update_function(${name}_solver_capsule* capsule, double* data, int data_len);
int custom_update_terminate_function(${name}_solver_capsule* capsule);

int ${name}_fesmpc_set_references(${name}_solver_capsule* capsule, const double* xdes, const double* udes);
int ${name}_fesmpc_step(${name}_solver_capsule* capsule, const double* x0, const double* xdes,
                       const double* udes, int shift, double* out);
#endif
