/* fesmpc: the control step of the acados peer, compiled into the solver library (generated; do not edit).

   xdes is the (N+1, 3) row-major state reference of the horizon, udes the (N+1,) input reference; stage i
   gets the parameters [xd_i, ud_i, xd_{i+1}, ud_{i+1}] (the terminal stage its own reference twice). */
#define _POSIX_C_SOURCE 199309L  /* clock_gettime under -std=c99 */
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include "fesmpc_step.h"

#define FS_N ${N}
#define FS_NX 3
#define FS_NP ${NP}

typedef struct {
    double p[(FS_N + 1) * FS_NP];   /* parameters last sent to each stage */
    int valid;
} fesmpc_memory;

int custom_update_init_function(${name}_solver_capsule* capsule)
{
    fesmpc_memory* mem = calloc(1, sizeof(fesmpc_memory));
    capsule->custom_update_memory = mem;
    return mem == NULL;
}

int custom_update_function(${name}_solver_capsule* capsule, double* data, int data_len)
{
    (void)capsule; (void)data; (void)data_len;
    return 0;
}

int custom_update_terminate_function(${name}_solver_capsule* capsule)
{
    free(capsule->custom_update_memory);
    capsule->custom_update_memory = NULL;
    return 0;
}

int ${name}_fesmpc_set_references(${name}_solver_capsule* capsule, const double* xdes, const double* udes)
{
    fesmpc_memory* mem = capsule->custom_update_memory;
    int changed = 0;
    for (int i = 0; i <= FS_N; i++)
    {
        int j = i < FS_N ? i + 1 : FS_N;
        double p[FS_NP] = {xdes[3 * i], xdes[3 * i + 1], xdes[3 * i + 2], udes[i],
                           xdes[3 * j], xdes[3 * j + 1], xdes[3 * j + 2], udes[j]};
        double* last = mem->p + FS_NP * i;
        if (!mem->valid || memcmp(last, p, sizeof(p)) != 0)
        {
            memcpy(last, p, sizeof(p));
            ${name}_acados_update_params(capsule, i, p, FS_NP);
            changed++;
        }
    }
    mem->valid = 1;
    return changed;
}

int ${name}_fesmpc_step(${name}_solver_capsule* capsule, const double* x0, const double* xdes,
                       const double* udes, int shift, double* out)
{
    ocp_nlp_config* config = capsule->nlp_config;
    ocp_nlp_dims* dims = capsule->nlp_dims;
    ocp_nlp_out* nlp_out = capsule->nlp_out;
    double buf[FS_NX];
    struct timespec t0, t1;
    clock_gettime(CLOCK_MONOTONIC, &t0);
    ocp_nlp_constraints_model_set(config, dims, capsule->nlp_in, 0, "lbx", (void*)x0);
    ocp_nlp_constraints_model_set(config, dims, capsule->nlp_in, 0, "ubx", (void*)x0);
    ${name}_fesmpc_set_references(capsule, xdes, udes);
    if (shift)
    {
        /* the previous iterate one stage on; the last input and the last state are held */
        for (int i = 0; i < FS_N - 1; i++)
        {
            ocp_nlp_out_get(config, dims, nlp_out, i + 1, "u", buf);
            ocp_nlp_out_set(config, dims, nlp_out, i, "u", buf);
        }
        for (int i = 0; i < FS_N; i++)
        {
            ocp_nlp_out_get(config, dims, nlp_out, i + 1, "x", buf);
            ocp_nlp_out_set(config, dims, nlp_out, i, "x", buf);
        }
    }
    int status = ${name}_acados_solve(capsule);
    ocp_nlp_out_get(config, dims, nlp_out, 0, "u", out);
    double t = 0.0;
    ocp_nlp_get(config, capsule->nlp_solver, "time_tot", &t);
    out[1] = t;
    int iterations = 1;
    ${get_iterations}
    out[2] = (double)iterations;
    clock_gettime(CLOCK_MONOTONIC, &t1);
    out[3] = (double)(t1.tv_sec - t0.tv_sec) + 1e-9 * (double)(t1.tv_nsec - t0.tv_nsec);
    return status;
}
