"""Tests for canconsensus.consensus.design: the Lyapunov zoom design (paper sections 4-5)."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from canconsensus.consensus.design import ZoomDesign, design_zoom
from canconsensus.errors import ParameterError

LBAR = np.array([[2.0, -1.0, 0.0], [-1.0, 2.0, -1.0], [0.0, -1.0, 2.0]])
PAPER_ETA = np.array(
    [
        [3.9375, 2.25, 1.3125, -1.5, 0, 0],
        [2.25, 5.25, 2.25, 0, -1.5, 0],
        [1.3125, 2.25, 3.9375, 0, 0, -1.5],
        [-1.5, 0, 0, 2.625, 0.75, 0.375],
        [0, -1.5, 0, 0.75, 3, 0.75],
        [0, 0, -1.5, 0.375, 0.75, 2.625],
    ]
)
KEYS = {
    "eta",
    "theta",
    "lambda_max_eta",
    "lambda_min_eta",
    "lambda_min_theta",
    "norm_eta_E",
    "phi_max",
    "a",
    "psi",
    "pi",
}


@pytest.fixture(scope="module")
def design() -> ZoomDesign:
    return design_zoom(LBAR, 0.84, 1600.0, 2.0)


def lc_of(lbar: np.ndarray) -> np.ndarray:
    n = lbar.shape[0]
    return np.block([[np.zeros((n, n)), np.eye(n)], [-lbar, -lbar]])


def test_eta_equals_paper_matrix(design: ZoomDesign) -> None:
    np.testing.assert_allclose(design.eta, PAPER_ETA, rtol=0, atol=1e-9)


def test_eta_solves_lyapunov_equation(design: ZoomDesign) -> None:
    lc = lc_of(LBAR)
    residual = lc @ design.eta + design.eta @ lc.T + 3.0 * np.eye(6)
    np.testing.assert_allclose(residual, 0.0, atol=1e-9)
    np.testing.assert_array_equal(design.theta, 3.0 * np.eye(6))


def test_eta_symmetric_positive_definite(design: ZoomDesign) -> None:
    np.testing.assert_array_equal(design.eta, design.eta.T)
    eig = np.linalg.eigvalsh(design.eta)
    assert eig[0] > 0
    assert design.lambda_min_eta == pytest.approx(eig[0], rel=1e-12)
    assert design.lambda_max_eta == pytest.approx(eig[-1], rel=1e-12)
    # The paper's rounded values: 8.8 and 0.5.
    assert design.lambda_max_eta == pytest.approx(8.8, abs=0.1)
    assert design.lambda_min_eta == pytest.approx(0.5, abs=0.01)
    assert design.lambda_min_theta == 3.0


def test_norm_eta_e(design: ZoomDesign) -> None:
    assert design.norm_eta_E == pytest.approx(8.58, abs=0.01)
    t = np.hstack([-np.ones((3, 1)), np.eye(3)])
    e = np.vstack([np.zeros((3, 4)), t])
    assert design.norm_eta_E == pytest.approx(np.linalg.norm(design.eta @ e, 2), rel=1e-12)


def test_phi_max(design: ZoomDesign) -> None:
    assert design.phi_max == pytest.approx(96.0, abs=0.5)  # paper: "phi_max = 96k"
    assert design.phi_max == pytest.approx(design.norm_eta_E * 0.84 * math.sqrt(1600.0) / 3.0)


def test_psi_and_pi_near_paper(design: ZoomDesign) -> None:
    assert design.psi == pytest.approx(2.46, abs=0.02)
    assert design.pi == pytest.approx(0.757, abs=0.005)
    assert 0 < design.pi < 1
    assert design.psi > 0


def test_formulas_consistent(design: ZoomDesign) -> None:
    eps, m_range = 2.0, 1600.0
    lmax, lmin, phi = design.lambda_max_eta, design.lambda_min_eta, design.phi_max
    assert design.a == pytest.approx(3.0 / lmax * eps / (1 + eps), rel=1e-12)
    assert design.psi == pytest.approx(
        math.log(lmin * m_range**2 / (lmax * (1 + eps) ** 2 * phi**2)) / design.a, rel=1e-12
    )
    assert design.pi == pytest.approx(
        math.sqrt(lmax) * (1 + eps) * phi / (math.sqrt(lmin) * m_range), rel=1e-12
    )


def test_theta_scale() -> None:
    d6 = design_zoom(LBAR, 0.84, 1600.0, 2.0, theta_scale=6.0)
    np.testing.assert_allclose(d6.eta, 2 * PAPER_ETA, atol=1e-9)  # eta is linear in theta
    assert d6.lambda_min_theta == 6.0


def test_as_dict(design: ZoomDesign) -> None:
    data = design.as_dict()
    assert set(data) == KEYS
    json.dumps(data)  # plain JSON types
    assert data["psi"] == design.psi
    assert np.array_equal(np.array(data["eta"]), design.eta)


def test_single_follower_design() -> None:
    d = design_zoom(np.array([[1.0]]), 0.84, 1600.0, 2.0)
    lc = lc_of(np.array([[1.0]]))
    np.testing.assert_allclose(lc @ d.eta + d.eta @ lc.T, -3.0 * np.eye(2), atol=1e-12)
    assert 0 < d.pi < 1
    assert d.psi > 0


def test_bad_parameters() -> None:
    with pytest.raises(ParameterError, match=r"^eps"):
        design_zoom(LBAR, 0.84, 1600.0, 0.0)
    with pytest.raises(ParameterError, match=r"^lbar"):
        design_zoom(np.zeros((2, 3)), 0.84, 1600.0, 2.0)
    with pytest.raises(ParameterError, match=r"^lbar"):
        design_zoom(-LBAR, 0.84, 1600.0, 2.0)  # Lc not Hurwitz
    with pytest.raises(ParameterError, match=r"^M"):
        design_zoom(LBAR, 0.84, 10.0, 2.0)  # range too small: pi would exceed 1
    with pytest.raises(ParameterError, match=r"^theta"):
        design_zoom(LBAR, 0.84, 1600.0, 2.0, theta_scale=0.0)


@pytest.mark.slow
def test_cli_design_json(tmp_path) -> None:  # type: ignore[no-untyped-def]
    proc = subprocess.run(
        [sys.executable, "-m", "canconsensus", "design", "paper", "--json"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    lines = [line for line in proc.stdout.splitlines() if line.strip()]
    assert len(lines) == 1, proc.stdout
    data = json.loads(lines[0])
    assert isinstance(data, dict)
    assert set(data) == KEYS
    assert data["psi"] == pytest.approx(2.46, abs=0.02)
    assert data["pi"] == pytest.approx(0.757, abs=0.005)
    np.testing.assert_allclose(np.array(data["eta"]), PAPER_ETA, atol=1e-9)
