"""The SINDy library, coefficient model and pysindy refit (latentbench.models.sindy)."""

from __future__ import annotations

import numpy as np
import pysindy as ps
import pytest
import torch

from latentbench.errors import UsageError
from latentbench.models.sindy import SindyLibrary, SindyModel, format_equations, refit_pysindy


def _inputs(n: int, d: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.normal(size=(n, d)), rng.choice([-1.0, 1.0], size=(n, 1))


@pytest.mark.parametrize("d,order", [(1, 1), (2, 3), (4, 2)])
def test_polynomial_and_fourier_names_match_pysindy(d, order):
    lib = SindyLibrary(d, order, include_sine=True)
    z, _ = _inputs(20, d)
    zn = lib.input_names[:-1]
    poly = ps.PolynomialLibrary(degree=order).fit(z).get_feature_names(zn)
    fourier = ps.FourierLibrary(n_frequencies=1).fit(z).get_feature_names(zn)
    assert lib.names[: len(poly)] == poly
    assert lib.names[len(poly) : len(poly) + len(fourier)] == fourier
    ctrl = ps.PolynomialLibrary(degree=order - 1).fit(z).get_feature_names(zn)
    assert lib.names[len(poly) + len(fourier) :] == [f"{n} u0" for n in ctrl]


@pytest.mark.parametrize("d,order,sine", [(1, 2, False), (2, 3, True), (4, 2, True), (3, 1, False)])
def test_library_equals_pysindy_generalized_library(d, order, sine):
    lib = SindyLibrary(d, order, include_sine=sine)
    z, u = _inputs(40, d, seed=d)
    twin = lib.pysindy_library().fit(np.hstack([z, u]))
    assert twin.get_feature_names(lib.input_names) == lib.names
    ref = np.asarray(twin.transform(np.hstack([z, u])))
    mine = lib(torch.from_numpy(z), torch.from_numpy(u)).numpy()
    assert mine.shape == (40, lib.n_terms)
    np.testing.assert_allclose(mine, ref, rtol=0, atol=1e-12)
    assert all("u0" in lib.names[i] for i in lib.control_columns())
    assert not any("u0^" in n for n in lib.names)


def test_library_rejects_bad_settings():
    with pytest.raises(UsageError):
        SindyLibrary(0)
    with pytest.raises(UsageError):
        SindyLibrary(2, poly_order=0)


def test_step_rollout_and_threshold():
    lib = SindyLibrary(2, 1, include_sine=False)  # 1, z0, z1, 1 u0
    model = SindyModel(lib, dt=0.1)
    xi = torch.tensor([[0.0, 0.05], [-1.0, 0.0], [2.0, -0.5], [0.0, 3.0]])
    model.set_coefficients(xi)
    assert model.n_active == 5
    z0, u = torch.tensor([[1.0, 2.0]]), torch.tensor([[[1.0], [-1.0]]])
    z1 = z0 + 0.1 * torch.tensor([[-1.0 + 4.0, 0.05 - 1.0 + 3.0]])
    z2 = z1 + 0.1 * torch.stack([-z1[:, 0] + 2 * z1[:, 1], 0.05 - 0.5 * z1[:, 1] - 3.0], -1)
    torch.testing.assert_close(model.rollout(z0, u), torch.stack([z1, z2], 1))
    assert model.threshold_(0.1) == 1  # the 0.05 constant
    assert model.mask[0, 1] == 0 and model.xi[0, 1] == 0 and model.n_active == 4
    assert model.threshold_(0.6) == 1  # -0.5 z1 in (z1)'
    assert model.equations() == ["(z0)' = -1.000 z0 +  2.000 z1", "(z1)' =  3.000 1 u0"]


def _simulate(a: np.ndarray, b: np.ndarray, dt: float, n_ep: int, steps: int):
    rng = np.random.default_rng(1)
    zs, us = [], []
    for _ in range(n_ep):
        z = rng.normal(size=a.shape[0])
        u = rng.choice([-1.0, 1.0], size=(steps, 1))
        traj = [z]
        for t in range(steps - 1):
            z = z + dt * (a @ z + b[:, 0] * u[t, 0])
            traj.append(z)
        zs.append(np.array(traj))
        us.append(u)
    return zs, us


def test_refit_recovers_exact_linear_system_and_formats_like_pysindy():
    a = np.array([[0.0, 1.0], [-4.0, -0.5]])
    b = np.array([[0.0], [2.0]])
    zs, us = _simulate(a, b, 0.02, 5, 80)
    lib = SindyLibrary(2, 2, include_sine=False)
    xi, eqs = refit_pysindy(zs, us, lib, 0.02, threshold=0.1)
    expect = np.zeros((lib.n_terms, 2))
    expect[lib.names.index("z1"), 0] = 1.0
    expect[lib.names.index("z0"), 1] = -4.0
    expect[lib.names.index("z1"), 1] = -0.5
    expect[lib.names.index("1 u0"), 1] = 2.0
    np.testing.assert_allclose(xi, expect, atol=1e-8)
    assert eqs == format_equations(xi, lib.names)
    assert eqs[1] == "(z1)' = -4.000 z0 + -0.500 z1 +  2.000 1 u0"
