"""Independent reference solvers for the diffproj problems (float64, CPU).

qp      behavioural QP in cvxpy, OSQP or Clarabel          solve_qp_reference
socp    obstacle-free projection as an SOCP, Clarabel      solve_projection_socp
ipopt   non-convex projection NLP, CasADi + Ipopt (MUMPS)  solve_projection_ipopt

Modules are imported on demand (``from reference.ipopt import ...``) so that importing
one solver does not load the others.
"""
