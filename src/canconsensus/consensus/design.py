"""Lyapunov design of the zoom schedule (paper section 4). Pure math.

Solve ``Lc eta + eta Lc^T = -theta`` with ``Lc = [[0, I], [-Lbar, -Lbar]]``
and ``theta = 3 I``, then (brief, eqs. 40-49)::

    phi_max = ||eta E|| * omega * sqrt(M) / lambda_min(theta)        (per unit k)
    a       = lambda_min(theta) / lambda_max(eta) * eps / (1 + eps)
    psi     = (1/a) ln(lambda_min(eta) M^2 / (lambda_max(eta) (1+eps)^2 phi_max^2))
    pi      = sqrt(lambda_max(eta)) (1+eps) phi_max / (sqrt(lambda_min(eta)) M)

with ``E = [[0], [T]]``, ``T = [-1 | I]``. ``phi_max`` scales with k, and so
does the range ``k M``: psi and pi are ratios in which k cancels, so they are
computed at k = 1. The paper prints psi = 2.46 and pi = 0.757 from rounded
eigenvalues; we compute them exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from canconsensus.errors import ParameterError

__all__ = ["ZoomDesign", "design_zoom"]


@dataclass(frozen=True)
class ZoomDesign:
    eta: npt.NDArray[np.float64]
    theta: npt.NDArray[np.float64]
    lambda_max_eta: float
    lambda_min_eta: float
    lambda_min_theta: float
    norm_eta_E: float  # noqa: N815 - the JSON key the CLI prints
    phi_max: float
    a: float
    psi: float
    pi: float

    def as_dict(self) -> dict[str, Any]:
        return {
            "eta": self.eta.tolist(),
            "theta": self.theta.tolist(),
            "lambda_max_eta": self.lambda_max_eta,
            "lambda_min_eta": self.lambda_min_eta,
            "lambda_min_theta": self.lambda_min_theta,
            "norm_eta_E": self.norm_eta_E,
            "phi_max": self.phi_max,
            "a": self.a,
            "psi": self.psi,
            "pi": self.pi,
        }


def design_zoom(
    lbar: npt.NDArray[np.float64],
    omega: float,
    M: float,
    eps: float,
    theta_scale: float = 3.0,
) -> ZoomDesign:
    """The paper's design for follower block ``lbar`` (N x N)."""
    lbar = np.asarray(lbar, dtype=float)
    n = lbar.shape[0]
    if lbar.shape != (n, n) or n < 1:
        raise ParameterError(f"lbar: must be a square matrix, got shape {lbar.shape}")
    if not eps > 0:
        raise ParameterError(f"eps: must be > 0, got {eps!r}")
    if not theta_scale > 0:
        raise ParameterError(f"theta: scale must be > 0, got {theta_scale!r}")
    lc = np.block([[np.zeros((n, n)), np.eye(n)], [-lbar, -lbar]])
    if np.max(np.linalg.eigvals(lc).real) >= 0:
        raise ParameterError("lbar: Lc = [[0, I], [-Lbar, -Lbar]] is not Hurwitz")
    # Imported here, not at the top: scipy.linalg takes about 0.4 s to import, which
    # every CLI command (``--help`` included) would pay whether it designs or not.
    import scipy.linalg

    theta = theta_scale * np.eye(2 * n)
    # scipy solves A X + X A^H = Q; we need Lc eta + eta Lc^T = -theta.
    eta = scipy.linalg.solve_continuous_lyapunov(lc, -theta)
    eta = (eta + eta.T) / 2.0  # symmetric by theory; remove round-off asymmetry
    eig = scipy.linalg.eigh(eta, eigvals_only=True)
    lam_min, lam_max = float(eig[0]), float(eig[-1])
    if lam_min <= 0:
        raise ParameterError("lbar: the Lyapunov solution eta is not positive definite")
    lam_min_theta = float(scipy.linalg.eigh(theta, eigvals_only=True)[0])
    t = np.hstack([-np.ones((n, 1)), np.eye(n)])
    e = np.vstack([np.zeros((n, n + 1)), t])
    norm_eta_e = float(np.linalg.norm(eta @ e, 2))
    phi_max = norm_eta_e * omega * math.sqrt(M) / lam_min_theta
    a = lam_min_theta / lam_max * eps / (1.0 + eps)
    ratio = lam_min * M**2 / (lam_max * (1.0 + eps) ** 2 * phi_max**2)
    if ratio <= 1.0:
        raise ParameterError(
            "M: range too small for this graph and omega (R2 is not inside R1: "
            f"lambda_min(eta) M^2 / (lambda_max(eta) (1+eps)^2 phi_max^2) = {ratio:.4g} <= 1)"
        )
    psi = math.log(ratio) / a
    pi = math.sqrt(lam_max) * (1.0 + eps) * phi_max / (math.sqrt(lam_min) * M)
    return ZoomDesign(
        eta=eta,
        theta=theta,
        lambda_max_eta=lam_max,
        lambda_min_eta=lam_min,
        lambda_min_theta=lam_min_theta,
        norm_eta_E=norm_eta_e,
        phi_max=phi_max,
        a=a,
        psi=psi,
        pi=pi,
    )
