"""The SINDy library Theta(z, u) in torch, the sparse coefficient matrix Xi, and the pysindy refit.

The library is control-affine: polynomials of the latent z up to `poly_order` (constant
included), optionally sin(z_i) and cos(z_i), and the control u times every polynomial of z up
to order `poly_order - 1`. Each column carries the name pysindy gives it: the same columns, in
the same order, as `SindyLibrary.pysindy_library()` (a pysindy GeneralizedLibrary) produces on
the inputs [z0 .. z{d-1}, u0]. Powers of u are left out on purpose: u is +-1, so u^2 == 1
would duplicate the constant.

The model is discrete-time with a residual, in continuous-time units (see docs/sindy_ae.md):
z_{t+1} = z_t + dt * Theta(z_t, u_t) (Xi * mask). Xi has shape (L, d): column j is the right
side of (z_j)'. pysindy's `coefficients()` is Xi^T.
"""

from __future__ import annotations

from itertools import combinations_with_replacement

import numpy as np
import torch
from torch import Tensor, nn

from latentbench.errors import UsageError, WorkError

__all__ = ["SindyLibrary", "SindyModel", "format_equations", "refit_pysindy"]


def _poly_powers(n: int, degree: int) -> list[tuple[int, ...]]:
    """Exponent tuples (length n) of every monomial up to `degree`, in sklearn/pysindy order."""
    out = []
    for deg in range(degree + 1):
        for combo in combinations_with_replacement(range(n), deg):
            out.append(tuple(int(np.sum(np.asarray(combo) == i)) for i in range(n)))
    return out


def _poly_name(powers: tuple[int, ...], names: list[str]) -> str:
    """pysindy's PolynomialLibrary name of one monomial ('1', 'z0', 'z0^2 z1')."""
    parts = [n if p == 1 else f"{n}^{p}" for n, p in zip(names, powers, strict=True) if p]
    return " ".join(parts) if parts else "1"


class SindyLibrary:
    """Theta(z, u): the candidate functions, evaluated in torch.

    Arguments:
        latent_dim: d, the dimension of z.
        poly_order: highest total degree of the polynomials of z (>= 1).
        include_sine: add sin(1 z_i) and cos(1 z_i) for every i.
    """

    def __init__(self, latent_dim: int, poly_order: int = 2, include_sine: bool = True) -> None:
        if latent_dim < 1:
            raise UsageError(f"latent_dim must be positive, got {latent_dim}")
        if poly_order < 1:
            raise UsageError(f"poly_order must be at least 1, got {poly_order}")
        self.latent_dim = latent_dim
        self.poly_order = poly_order
        self.include_sine = include_sine
        self.input_names = [f"z{i}" for i in range(latent_dim)] + ["u0"]
        self._poly = _poly_powers(latent_dim, poly_order)
        self._ctrl = _poly_powers(latent_dim, poly_order - 1)
        zn = self.input_names[:-1]
        names = [_poly_name(p, zn) for p in self._poly]
        if include_sine:
            names += [f"{f}(1 {n})" for n in zn for f in ("sin", "cos")]
        names += [f"{_poly_name(p, zn)} u0" for p in self._ctrl]
        self.names: list[str] = names

    @property
    def n_terms(self) -> int:
        """L, the number of columns."""
        return len(self.names)

    def __call__(self, z: Tensor, u: Tensor) -> Tensor:
        """Evaluate the library.

        Arguments:
            z: (..., d) latents.
            u: (..., 1) controls.

        Returns:
            (..., L) columns in the order of `names`.
        """
        poly = torch.stack([self._monomial(z, p) for p in self._poly], -1)
        cols = [poly]
        if self.include_sine:
            cols.append(torch.stack([torch.sin(z), torch.cos(z)], -1).flatten(-2))
        ctrl = poly[..., : len(self._ctrl)]  # _poly starts with exactly the monomials of _ctrl
        cols.append(ctrl * u)
        return torch.cat(cols, -1)

    @staticmethod
    def _monomial(z: Tensor, powers: tuple[int, ...]) -> Tensor:
        """prod_i z_i^powers_i: (..., d) -> (...)."""
        out = torch.ones_like(z[..., 0])
        for i, p in enumerate(powers):
            if p:
                out = out * z[..., i] ** p
        return out

    def control_columns(self) -> list[int]:
        """Indices of the columns that contain u."""
        return list(range(self.n_terms - len(self._ctrl), self.n_terms))

    def pysindy_library(self) -> object:
        """An unfitted pysindy GeneralizedLibrary with the same columns on inputs [z, u]."""
        import pysindy as ps

        d = self.latent_dim
        zin = list(range(d))
        libs = [ps.PolynomialLibrary(degree=self.poly_order)]
        inputs = [zin]
        if self.include_sine:
            libs.append(ps.FourierLibrary(n_frequencies=1))
            inputs.append(zin)
        libs += [
            ps.PolynomialLibrary(degree=self.poly_order - 1),
            ps.PolynomialLibrary(degree=1, include_bias=False),
        ]
        inputs += [zin, [d]]
        n = len(libs)
        tensor = [[0] * (n - 2) + [1, 1]]
        return ps.GeneralizedLibrary(
            libs, tensor_array=tensor, inputs_per_library=inputs, exclude_libraries=[n - 2, n - 1]
        )


def format_equations(xi: np.ndarray, names: list[str], precision: int = 3) -> list[str]:
    """pysindy-style equations, one per latent: "(z0)' = 1.000 z1 + -0.500 1 u0".

    Arguments:
        xi: (L, d) coefficients (zeros are left out).
        names: the L column names.
    """
    out = []
    for j in range(xi.shape[1]):
        terms = [
            f"{c: .{precision}f} {n}"
            for c, n in zip(xi[:, j], names, strict=True)
            if np.round(c, precision) != 0
        ]
        out.append(f"(z{j})' = " + (" + ".join(terms) if terms else f"{0: .{precision}f}"))
    return out


class SindyModel(nn.Module):
    """Sparse latent dynamics z_{t+1} = z_t + dt * Theta(z_t, u_t) (Xi * mask).

    Arguments:
        library: the SindyLibrary.
        dt: seconds between frames.
    """

    mask: Tensor

    def __init__(self, library: SindyLibrary, dt: float) -> None:
        super().__init__()
        self.library = library
        self.dt = float(dt)
        shape = (library.n_terms, library.latent_dim)
        self.xi = nn.Parameter(torch.zeros(shape))
        self.register_buffer("mask", torch.ones(shape))

    @property
    def coefficients(self) -> Tensor:
        """(L, d) Xi with the mask applied."""
        return self.xi * self.mask

    def rate(self, z: Tensor, u: Tensor) -> Tensor:
        """Theta(z, u) Xi: (..., d), (..., 1) -> (..., d), in latent units per second."""
        return self.library(z, u) @ self.coefficients

    def step(self, z: Tensor, u: Tensor) -> Tensor:
        """One frame ahead: (..., d), (..., 1) -> (..., d)."""
        return z + self.dt * self.rate(z, u)

    def rollout(self, z0: Tensor, u: Tensor) -> Tensor:
        """Open loop from z0 with controls u_0 .. u_{K-1}.

        Arguments:
            z0: (B, d) start latents.
            u: (B, K, 1) controls.

        Returns:
            (B, K, d): z_1 .. z_K.
        """
        out, z = [], z0
        for k in range(u.shape[1]):
            z = self.step(z, u[:, k])
            out.append(z)
        return torch.stack(out, 1)

    def l1(self) -> Tensor:
        """Mean |Xi| over the unmasked coefficients (scalar)."""
        return (self.xi.abs() * self.mask).sum() / self.mask.sum().clamp(min=1.0)

    @torch.no_grad()
    def threshold_(self, threshold: float) -> int:
        """Mask (and zero) every coefficient with |Xi| < threshold; return how many were removed."""
        drop = (self.xi.abs() < threshold) & (self.mask > 0)
        self.mask[drop] = 0.0
        self.xi[drop] = 0.0
        return int(drop.sum())

    @torch.no_grad()
    def set_coefficients(self, xi: Tensor) -> None:
        """Replace Xi (L, d); the mask becomes its nonzero pattern."""
        self.xi.copy_(xi)
        self.mask.copy_((xi != 0).float())

    @property
    def n_active(self) -> int:
        """Number of active (unmasked, nonzero) coefficients."""
        return int(((self.coefficients != 0) & (self.mask > 0)).sum())

    def equations(self, precision: int = 3) -> list[str]:
        """The current model as pysindy-style equations, one per latent."""
        xi = self.coefficients.detach().cpu().double().numpy()
        return format_equations(xi, self.library.names, precision)


def refit_pysindy(
    z: list[np.ndarray],
    u: list[np.ndarray],
    library: SindyLibrary,
    dt: float,
    *,
    threshold: float,
    alpha: float = 0.05,
) -> tuple[np.ndarray, list[str]]:
    """Sparse regression (pysindy SINDy + STLSQ) of the latent increments on the library.

    The targets are forward differences (z_{t+1} - z_t) / dt, matching the discrete model.

    Arguments:
        z: per-episode latents, each (T_e, d), T_e >= 2.
        u: per-episode controls, each (T_e, 1) (the last row is not used).
        library: gives the columns (via its pysindy twin) and names.
        threshold: STLSQ threshold on |coefficient| (latent units per second).
        alpha: STLSQ ridge strength.

    Returns:
        Xi (L, d) float64 and the equations as pysindy prints them.
    """
    import pysindy as ps

    xs = [np.asarray(e[:-1], float) for e in z if len(e) >= 2]
    if not xs:
        raise WorkError("SINDy refit needs at least one episode of two or more frames")
    xdot = [np.diff(np.asarray(e, float), axis=0) / dt for e in z if len(e) >= 2]
    us = [np.asarray(c[:-1], float) for c, e in zip(u, z, strict=True) if len(e) >= 2]
    model = ps.SINDy(
        optimizer=ps.STLSQ(threshold=threshold, alpha=alpha),
        feature_library=library.pysindy_library(),
    )
    model.fit(xs, t=dt, x_dot=xdot, u=us, feature_names=library.input_names)
    names = model.get_feature_names()
    if names != library.names:
        raise WorkError("pysindy library columns differ from the torch library's")
    xi = np.asarray(model.coefficients(), float).T.copy()
    lhs = [f"({n})'" for n in library.input_names[:-1]]
    eqs = [f"{a} = {e}" for a, e in zip(lhs, model.equations(precision=3), strict=True)]
    return xi, eqs
