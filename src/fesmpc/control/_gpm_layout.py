"""Indices into the small vectors of the gradient-projection kernels (the ``control/_gpm_*`` family).

:func:`fesmpc.control._gpm_kernels.gpm_solve` takes its settings, the step-size state that persists across
control steps and the diagnostics it writes packed in one vector (few arguments keep the call cheap); these
are the positions within each part. Plain integers, the same for the 3- and 4-state problems (numba reads
them as compile-time constants), so this module is never bound to a model; the layout of the packed vector
itself, which starts with the initial state, is :mod:`fesmpc.control._gpm_kernels`'s (``S_X0``, ``S_OPT``,
``S_LSS``, ``S_DIAG``, ``N_S``).
"""

__all__ = [
    "O_DT",
    "O_UMIN",
    "O_UMAX",
    "O_R",
    "O_MAXIT",
    "O_TOL",
    "O_METHOD",
    "O_LS_MIN",
    "O_LS_MAX",
    "O_LS_ADAPT",
    "O_LS_TOL",
    "O_BB_MIN",
    "O_BB_MAX",
    "O_LS_INIT",
    "O_LS_IVL",
    "O_WFAT",
    "O_NT_SIGMA",
    "O_NT_TRIALS",
    "O_BB_CAUCHY",
    "O_NT_DUTOL",
    "N_OPT",
    "S_LO",
    "S_MID",
    "S_HI",
    "S_FIT",
    "S_BB",
    "N_LSS",
    "D_J",
    "D_ITER",
    "D_GNORM",
    "D_STEP",
    "D_J0",
    "D_NFWD",
    "D_CONV",
    "D_STOP",
    "N_DIAG",
    "NT_SMALL",
    "NT_NO_DECREASE",
]

# indices into the float options vector `opt` (step lengths and their limits [-], dt [s], bounds [-])
O_DT, O_UMIN, O_UMAX, O_R, O_MAXIT, O_TOL, O_METHOD = 0, 1, 2, 3, 4, 5, 6
O_LS_MIN, O_LS_MAX, O_LS_ADAPT, O_LS_TOL, O_BB_MIN, O_BB_MAX = 7, 8, 9, 10, 11, 12
O_LS_INIT, O_LS_IVL = 13, 14  # the initial interval: middle, relative half-width
O_WFAT = 15  # weight on the predicted loss of fitness (4-state problem only)
O_NT_SIGMA, O_NT_TRIALS = 16, 17  # Newton rule: Armijo constant, most trial steps of its backtracking
O_BB_CAUCHY = 18  # BB rule: the first iteration of a solve takes the Gauss-Newton Cauchy step (1) or the pair (0)
O_NT_DUTOL = 19  # Newton rule, real-time mode: converged once its step changes no input by more than this
N_OPT = 20
# indices into the persistent line-search state `lss`
S_LO, S_MID, S_HI, S_FIT, S_BB = 0, 1, 2, 3, 4
N_LSS = 5
# indices into the diagnostics output `diag`
D_J, D_ITER, D_GNORM, D_STEP, D_J0, D_NFWD, D_CONV, D_STOP = 0, 1, 2, 3, 4, 5, 6, 7
N_DIAG = 8
# D_STOP, why a real-time Newton solve stopped before max_iter (0: it did not): its step below the inputs'
# tolerance or predicting no decrease (converged), or no decrease found along its step or the gradient
NT_SMALL, NT_NO_DECREASE = 1, 2
