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

# The independent judge (verify/judge.py), per dtype of the answer judged. An answer is
# "feasible" (compare's "converged") when every inequality row violates by at most
# JUDGE_VIOLATION in its own unit and the boundary equalities A xi = b hold to
# JUDGE_EQUALITY (max |A xi - b| / max(1, max |b|)).
# float64: the violation bound is PROJECTION_VIOLATION (1 mm on a lane or 1e-3 in the
#   dimensionless ellipse value, about 2 mm of penetration); the equality bound covers
#   Ipopt's constr_viol_tol 1e-8 (absolute) with a factor 10; the JAX answers meet the
#   equalities to rounding (xi up to ~500, eps 1.1e-16, row 1-norms <= 1.6: ~1e-13).
# float32: the violation bound is float32's projection_residual (1e-2, diffproj.tolerances);
#   the equality bound is 10x the rounding of the boundary rows at float32: |xi| <= 500,
#   eps 6e-8, row 1-norms <= 1.6 give 5e-5 absolute, and 1e-3 relative to max(1, |b|)
#   leaves room for the QP's own float32 error (qp_solution 1e-5 relative).
JUDGE_VIOLATION = {"float64": PROJECTION_VIOLATION, "float32": 1e-2}
JUDGE_EQUALITY = {"float64": 1e-7, "float32": 1e-3}

# Two independent references on the same convex problem (Ipopt on an obstacle-free scene
# vs the Clarabel SOCP): relative max-norm distance of xi. Measured <= 3e-7 (Ipopt's tol
# 1e-8 is on a scaled KKT error, so its xi is good to ~1e-7 relative).
REFERENCE_CROSS_AGREEMENT = 1e-5

# An Ipopt "Solve_Succeeded" point judged by verify.kkt: scaled stationarity and
# complementarity (measured <= 2e-9 and <= 2.3e-6: Ipopt stops on its own scaled error,
# and warm starts from the JAX answer end with slightly larger complementarity), and
# violation (Ipopt's constr_viol_tol 1e-8).
IPOPT_KKT_STATIONARITY = 1e-6
# An exact solver's answer is accepted as a reference (reference/multistart.py) only when
# the judge (verify/judge.py) finds it feasible to these bounds: 100x Ipopt's
# constr_viol_tol (1e-8, on the NLP's own rows) and the float64 equality bound.
REFERENCE_VIOLATION = 1e-6
REFERENCE_EQUALITY = 1e-7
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

# The 100-iteration gradient check (tests/test_gradients.py, verification run, 11 cases per
# loss: the two test scenes and the built-in scenes), measured on the 2-core AMD EPYC VM:
# - reconstruction loss: the 5 resolved cases within 1.6e-7, so it is held to the float64
#   gradient tolerance itself (diffproj.tolerances: 1e-5);
# - residual-sum loss: 5 of the 6 resolved cases within 3.1e-8 (3 of them exactly zero
#   gradients, where the differences must vanish too), four-lane-sparse off by 4.6e-4 (p)
#   and 7.1e-4 (lam0) while its directional check agrees to 2.2e-8: at most
#   FD_LONG_ABOVE_TOLERANCE case above 1e-5 and none above its level 1e-3 (1.4x the worst).
# - skipped (unresolved: h and h/2, or eps and eps/20, disagree by > FD_SPREAD_LIMIT): 6 of 11
#   (reconstruction) and 5 of 11 (residual sum). The caps add one case each: two cases sit
#   within 1.6x of the spread limit (spreads 1.5e-2 and 1.6e-2), so rounding on another CPU
#   may move one of them across it.
FD_LONG_LEVEL = {"reconstruction": 1e-5, "residual_sum": 1e-3}
FD_LONG_ABOVE_TOLERANCE = {"reconstruction": 0, "residual_sum": 1}
FD_LONG_SKIP_CAP = {"reconstruction": 7, "residual_sum": 6}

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

# Share of the obstacle samples that must have an independent reference
# (reference/multistart.py) for a compare run to count: below it the criteria would rest on
# too few samples. The samples without one are named and left out of the criteria.
REFERENCE_COVERAGE = 0.95

# The production projection (reference.compare's production tables): Planner.project as the
# planners run it, float32, planner mode (ExecutionConfig(history=False)), batch restarts, at
# a preset's planning step (diffproj/sim/config.py, batch x iterations): each scene's judged
# samples, clipped to their ranges as every sampler clips its inputs, in the batch of a grid
# planning step (the road grid, and the safety candidates in the rows before the last). The
# cpu preset made every stored driving table; the paper preset is the published setting.
# tests/test_verification_quick.py checks these against diffproj.sim.config.PRESETS.
PRODUCTION_PRESETS = {"paper": (1000, 100), "cpu": (250, 50)}
# ... and the (field, value) pairs each preset's planning step sets in ProjectionConfig
# (Preset.projection_changes): the paper preset's penalties.
PRODUCTION_CHANGES = {"paper": (("rho_obstacle", 500.0), ("rho_acceleration", 500.0)), "cpu": ()}
# Goals of the production tables. A planner needs feasible samples among which to choose;
# it selects by its own cost, so how close a feasible sample is to the nearest feasible
# point of its anchor (the objective ratio, "within 5 %") is reported with no goal (None).
# PRODUCTION_FEASIBLE: share of the obstacle samples with a reference judged feasible with
# float32 bounds, per preset. Measured on the built-in suite (2-core AMD EPYC host with AVX2,
# the 188 obstacle samples with a reference):
# - paper (1000 x 100, penalties 500 / 500): 167 feasible (88.8 %), 110 restarted; of the 21
#   infeasible, 2 miss the 1e-2 bound by less than 1.8x. The goal is 147 of 188 (78 %), 20
#   samples under the level reached: the suite is not the traffic a planner meets, and on the
#   three sets of scenes from driving (benchmarks/production_penalty.py) the level is 93.3 %,
#   89.8 % and 81.5 % (97 of 104, 97 of 108, 88 of 108); a goal 10 samples under the suite's
#   level (83.5 %) would fail on the third;
# - cpu (250 x 50): 116 feasible (61.7 %); 11 of the 72 infeasible within 1.8x of the bound:
#   the goal is 106 of 188 (56 %), 10 samples under the level reached. It holds on the two
#   compared sets from driving (70 of 104, 70 of 108) and not on the third (40 of 108, 37 %):
#   at 50 iterations a sample's feasibility depends on the traffic far more than at 100.
PRODUCTION_FEASIBLE = {"paper": 0.78, "cpu": 0.56}
PRODUCTION_WITHIN = None
PRODUCTION_RATIO_MEDIAN = None
