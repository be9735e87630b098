"""Levenberg-Marquardt for the knee's small axis fits (4-5 parameters, thousands of residuals).

Madsen, Nielsen, Tingleff 2004, "Methods for non-linear least squares problems" (2nd ed., IMM,
DTU), Algorithm 3.16 with Nielsen's damping update (eq. 3.14-3.15). The problem is given as its
normal equations: ``normal(x) -> (F, A, g)`` with F = 1/2 |f(x)|^2, A = J^T J and g = J^T f, which
segment.py's compiled kernels sum in one pass over the samples.

Written by hand, not scipy.optimize.least_squares (MINPACK's lmder/lmdif, which these fits used):
importing scipy.optimize costs 0.08-0.15 s of every replay and process, each call ~2 ms of Python
around MINPACK, and without a Jacobian it evaluates 3000 x 3 residuals 6 times a step; summed in a
compiled pass, a fit costs a fifth (a 10 min replay's 24 knee refits: 0.23 s -> 0.05 s).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class LMSettings:
    """Stopping and damping of ``levenberg_marquardt`` (Madsen et al. 2004's names)."""

    tau: float = 1e-3
    """the first damping mu_0 = tau * max(diag(A)) (unitless); default 1e-3 (their advice for a
    start that may be far from the solution; ours start at the dominant rotation axis)."""
    eps1: float = 1e-10
    """stop when |g|_inf <= eps1 (the gradient, in the residual's units squared); default 1e-10."""
    eps2: float = 1e-8
    """stop when the step |h| <= eps2 (|x| + eps2) (relative; the parameters are angles in rad);
    default 1e-8, MINPACK's xtol as scipy sets it, on which the fits stopped before."""
    max_iter: int = 200
    """at most this many steps (each one evaluation of ``normal``); default 200."""


def levenberg_marquardt(normal, x0: np.ndarray, s: LMSettings = LMSettings()) -> tuple[np.ndarray, int]:
    """Minimise F(x) = 1/2 |f(x)|^2 from x0. Returns (x, steps taken)."""
    x = np.array(x0, dtype=np.float64)
    F, A, g = normal(x)
    mu, nu = s.tau * float(np.max(np.diag(A))), 2.0
    eye = np.eye(len(x))
    k = 0
    while k < s.max_iter and np.max(np.abs(g)) > s.eps1:
        k += 1
        try:
            h = np.linalg.solve(A + mu * eye, -g)  # eq. 3.13: (A + mu I) h_lm = -g
        except np.linalg.LinAlgError:
            break
        if np.linalg.norm(h) <= s.eps2 * (np.linalg.norm(x) + s.eps2):
            break
        x_new = x + h
        F_new, A_new, g_new = normal(x_new)
        gain = 0.5 * float(h @ (mu * h - g))  # L(0) - L(h_lm), eq. 3.14's denominator
        rho = (F - F_new) / gain if gain > 0 else -1.0
        if rho > 0:  # a step that lowers F: taken, the damping lowered (eq. 3.15)
            x, F, A, g = x_new, F_new, A_new, g_new
            mu *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
            nu = 2.0
        else:
            mu *= nu
            nu *= 2.0
    return x, k
