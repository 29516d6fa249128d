"""Solver-independent checks: KKT residuals and constraint values (verify.kkt), and the
tolerances of the reference comparisons (verify.tolerances_reference)."""
