"""Planners (MPPI, CEM), the CasADi MPC baseline and the closed-loop runner."""
