"""Linear latent dynamics x_t = A x_{t-1} + B u_{t-1} + q, q ~ N(0, Q), and a learned x_0 prior.

`LinearDynamics` is the dynamics network f_psi of the NFPF report: (A, B) are either global
matrices (``mode="global"``) or functions of x_{t-1} (``mode="state"``: a small MLP adds a
state-dependent correction to the global matrices; its last layer starts at zero, so training
starts from the global model). Q and Sigma_0 are learned diagonals; mu_0 is learned.

A is not constrained: CartPole is open-loop unstable at upright, so no stability bound holds
(the report's Frobenius normalization A / ||A||_F, which bounds the spectral radius by 1, was an
option no run used; docs/nfpf.md). `diagnostics` reports the spectral radius and the rank of
the controllability matrix [B, AB, ..., A^{d-1}B].

`transition()` and `initial()` return objects implementing the `latentbench.filtering`
Transition and Initial protocols (reparameterized sampling, exact log densities).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor, nn

__all__ = ["LinearDynamics", "LatentTransition", "LatentInitial", "MODES"]

MODES = ("global", "state")
_LOG2PI = math.log(2.0 * math.pi)


def _diag_gauss_log_prob(x: Tensor, mean: Tensor, var: Tensor) -> Tensor:
    """log N(x; mean, diag(var)) summed over the last axis: (..., d) -> (...)."""
    return -0.5 * (((x - mean) ** 2 / var) + var.log() + _LOG2PI).sum(-1)


class LinearDynamics(nn.Module):
    """The dynamics network f_psi with Q, mu_0 and Sigma_0.

    Arguments:
        latent_dim: d. control_dim: c.
        mode: "global" matrices or "state"-dependent ones (see module docstring).
        hidden: hidden width of the state-dependent correction network.
        q_init: initial diagonal of Q. q_floor: lower bound added to every variance.
        drift: add a learned constant b to the mean, x_t = A x + B u + b + q (starts at 0).
    """

    def __init__(
        self,
        latent_dim: int = 4,
        control_dim: int = 1,
        *,
        mode: str = "global",
        hidden: int = 32,
        q_init: float = 0.01,
        q_floor: float = 1e-6,
        drift: bool = False,
    ) -> None:
        super().__init__()
        if mode not in MODES:
            raise ValueError(f"mode must be in {MODES}, got {mode!r}")
        d, c = latent_dim, control_dim
        self.d, self.c, self.mode, self.q_floor = d, c, mode, float(q_floor)
        self.A_raw = nn.Parameter(torch.eye(d))
        self.B_raw = nn.Parameter(0.01 * torch.randn(d, c))
        self.q_raw = nn.Parameter(torch.full((d,), math.log(math.expm1(q_init))))
        self.mu0 = nn.Parameter(torch.zeros(d))
        self.s0_raw = nn.Parameter(torch.full((d,), math.log(math.expm1(1.0))))
        self.drift = nn.Parameter(torch.zeros(d)) if drift else None
        self.net: nn.Module | None = None
        if mode == "state":
            last = nn.Linear(hidden, d * d + d * c)
            nn.init.zeros_(last.weight)
            nn.init.zeros_(last.bias)
            self.net = nn.Sequential(nn.Linear(d, hidden), nn.Tanh(), last)

    def matrices(self, x_prev: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """(A, B): (d, d), (d, c) for global mode or x_prev None, else (..., d, d), (..., d, c)."""
        A, B = self.A_raw, self.B_raw
        if self.net is not None and x_prev is not None:
            delta = self.net(x_prev)
            dd = self.d * self.d
            A = A + delta[..., :dd].reshape(*x_prev.shape[:-1], self.d, self.d)
            B = B + delta[..., dd:].reshape(*x_prev.shape[:-1], self.d, self.c)
        return A, B

    def numpy_matrices(self) -> tuple[np.ndarray, np.ndarray]:
        """(A (d, d), B (d, c)) as float64 numpy; state-dependent ones evaluated at mu_0."""
        with torch.no_grad():
            A, B = self.matrices(self.mu0 if self.net is not None else None)
        return A.detach().double().cpu().numpy(), B.detach().double().cpu().numpy()

    def mean(self, x_prev: Tensor, u_prev: Tensor) -> Tensor:
        """A x_{t-1} + B u_{t-1} (+ b): x_prev (N, M, d), u_prev (N, c) -> (N, M, d)."""
        u = u_prev.to(x_prev.dtype)
        if self.net is None:
            A, B = self.matrices()
            out = x_prev @ A.T + (u @ B.T)[:, None, :]
        else:
            A, B = self.matrices(x_prev)
            ub = u[:, None, :, None].expand(*x_prev.shape[:-1], self.c, 1)
            out = (A @ x_prev[..., None] + B @ ub)[..., 0]
        return out if self.drift is None else out + self.drift

    def q_var(self) -> Tensor:
        """Diagonal of Q: (d,)."""
        return nn.functional.softplus(self.q_raw) + self.q_floor

    def s0_var(self) -> Tensor:
        """Diagonal of Sigma_0: (d,)."""
        return nn.functional.softplus(self.s0_raw) ** 2 + self.q_floor

    def transition(self, generator: torch.Generator | None = None) -> LatentTransition:
        """This dynamics as a filtering `Transition`."""
        return LatentTransition(self, generator)

    def initial(self, generator: torch.Generator | None = None) -> LatentInitial:
        """The x_0 prior N(mu_0, Sigma_0) as a filtering `Initial`."""
        return LatentInitial(self, generator)

    def rollout(self, x: Tensor, controls: Tensor) -> Tensor:
        """Noise-free open-loop rollout.

        Arguments:
            x: start states (N, M, d). controls: (N, k, c), controls[:, j] drives step j + 1.

        Returns:
            (N, M, d) states after k steps.
        """
        for j in range(controls.shape[1]):
            x = self.mean(x, controls[:, j])
        return x

    def controllability_matrix(self) -> Tensor:
        """[B, AB, ..., A^{d-1} B] at x = mu_0: (d, d * c)."""
        A, B = self.matrices(self.mu0 if self.net is not None else None)
        blocks, block = [], B
        for _ in range(self.d):
            blocks.append(block)
            block = A @ block
        return torch.cat(blocks, 1)

    @torch.no_grad()
    def diagnostics(self) -> dict[str, float]:
        """Spectral radius of A and controllability rank of (A, B), at mu_0 in state mode."""
        A, _ = self.matrices(self.mu0 if self.net is not None else None)
        a = A.double().cpu().numpy()
        C = self.controllability_matrix().double().cpu().numpy()
        return {
            "spectral_radius": float(np.max(np.abs(np.linalg.eigvals(a)))),
            "ctrb_rank": int(np.linalg.matrix_rank(C)),
        }


class LatentTransition:
    """p(x_t | x_{t-1}, u_{t-1}) = N(A x + B u, Q) of a `LinearDynamics` (filtering protocol)."""

    def __init__(self, dyn: LinearDynamics, generator: torch.Generator | None) -> None:
        self.dyn, self.generator = dyn, generator

    def sample(self, x_prev: Tensor, u_prev: Tensor, t: int) -> Tensor:
        """x_prev (N, M, d), u_prev (N, c) -> x_t (N, M, d), reparameterized."""
        mean = self.dyn.mean(x_prev, u_prev)
        eps = torch.randn(
            mean.shape, generator=self.generator, dtype=mean.dtype, device=mean.device
        )
        return mean + eps * self.dyn.q_var().sqrt()

    def log_prob(self, x: Tensor, x_prev: Tensor, u_prev: Tensor, t: int) -> Tensor:
        """x, x_prev (N, M, d), u_prev (N, c) -> (N, M)."""
        return _diag_gauss_log_prob(x, self.dyn.mean(x_prev, u_prev), self.dyn.q_var())


class LatentInitial:
    """p(x_0) = N(mu_0, Sigma_0) of a `LinearDynamics` (filtering protocol)."""

    def __init__(self, dyn: LinearDynamics, generator: torch.Generator | None) -> None:
        self.dyn, self.generator = dyn, generator

    def sample(self, n: int, m: int) -> Tensor:
        """Draw x_0: (n, m, d), reparameterized."""
        mu = self.dyn.mu0
        eps = torch.randn(
            (n, m, self.dyn.d), generator=self.generator, dtype=mu.dtype, device=mu.device
        )
        return mu + eps * self.dyn.s0_var().sqrt()

    def log_prob(self, x: Tensor) -> Tensor:
        """x (N, M, d) -> (N, M)."""
        return _diag_gauss_log_prob(x, self.dyn.mu0, self.dyn.s0_var())
