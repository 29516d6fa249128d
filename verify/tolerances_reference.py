"""Tolerances of the reference-solver comparisons that diffproj/tolerances.py does not cover.

The QP comparisons use diffproj.tolerances (qp_solution, qp_kkt). "relative" means
divided by max(1, size of the reference quantity), as there. Objectives are
1/2 ||xi - xi*||^2 in m^2; violations are max(g, 0) in each constraint's own unit
(ellipse: dimensionless, speed m/s, acceleration m/s^2, lane m).
"""

# Obstacle-free projection, JAX (float64, converged) against the Clarabel SOCP optimum:
# (f_jax - f_socp) / max(1, f_socp). An optimal first-order method would get to ~1e-4 and
# below; 1e-3 leaves room for the residual constraint violation allowed below.
SOCP_OBJECTIVE_GAP = 1e-3

# Largest constraint violation accepted for a projection output regarded as converged.
PROJECTION_VIOLATION = 1e-3

# Two independent references on the same convex problem (Ipopt on an obstacle-free scene
# vs the Clarabel SOCP): relative max-norm distance of xi. Measured <= 3e-7 (Ipopt's tol
# 1e-8 is on a scaled KKT error, so its xi is good to ~1e-7 relative).
REFERENCE_CROSS_AGREEMENT = 1e-5

# An Ipopt "Solve_Succeeded" point judged by verify.kkt: scaled stationarity and
# complementarity (measured <= 2e-9 and <= 2.3e-6: Ipopt stops on its own scaled error,
# and warm starts from the JAX answer end with slightly larger complementarity), and
# violation (Ipopt's constr_viol_tol 1e-8).
IPOPT_KKT_STATIONARITY = 1e-6
IPOPT_KKT_COMPLEMENTARITY = 1e-5
IPOPT_VIOLATION = 1e-7

# Ipopt warm-started at a *converged* JAX answer may move it by at most this relative
# max-norm distance (the JAX answer should already be a local optimum) ...
IPOPT_WARM_START_MOVE = 1e-2
# ... on at least this fraction of the converged answers Ipopt's warm start solved.
IPOPT_WARM_START_FRACTION = 0.95
# Headline criterion of reference.compare, over the obstacle samples where Ipopt solved
# (cold at xi*, or warm at the JAX answer): JAX converged (c_res <= the dtype's
# projection_residual), and JAX objective <= IPOPT_OBJECTIVE_RATIO x the multi-start
# reference objective (the lower of the successful cold and warm solves). Local optima
# differ, so only a fraction has to pass: IPOPT_PASS_FRACTION.
IPOPT_OBJECTIVE_RATIO = 1.05
IPOPT_PASS_FRACTION = 0.9

# Ipopt limits per solve: an iteration cap (machine-independent) and a wall clock (a
# guard against a hung solve). Both are reported; hitting either is a failed solve.
IPOPT_MAX_ITER = 3000
IPOPT_MAX_WALL_TIME_S = 10.0

# Central finite differences whose estimates at steps h and h/2 disagree by more than this
# (relative to the gradient) do not resolve a derivative (kinks or chaos in the stencil);
# tests/test_gradients.py and docs/convergence_experiments.py skip or flag them.
FD_SPREAD_LIMIT = 1e-2

# Central-difference steps of the gradient checks of z = [p, lam0]: relative (times
# max(1, |z_i|)) for the behavioural inputs p (speeds ~10 m/s, offsets ~1 m); absolute for
# the multipliers lam0, on which the losses depend weakly and almost linearly, so that a
# small step mostly measures rounding (tests/test_gradients.py). Figure e of
# docs/convergence.md was made with the smaller lam0 step FD_STEP_MULTIPLIERS_FIGURE.
FD_STEP_INPUTS = 1e-6
FD_STEP_MULTIPLIERS = 1e-3
FD_STEP_MULTIPLIERS_FIGURE = 1e-4

# Reference objectives 1/2 ||xi - xi*||^2 (m^2) at or below this count as zero (xi* nearly
# feasible already): objective ratios and relative gaps against them are not formed.
OBJECTIVE_FLOOR = 1e-6

# Independent behavioural QP (reference.qp_independent) against the JAX QP: relative
# max-norm distance of xi, float64 (the QP is well conditioned once built in float64;
# the float32 bound is diffproj.tolerances' qp_solution).
QP_INDEPENDENT_AGREEMENT = 1e-7
