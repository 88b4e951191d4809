"""The oracle: an extended Kalman filter on noisy measurements of the true CartPole state.

It never looks at the images. It sees the true state through Gaussian measurement noise (the
positions (x, theta), or the full state) and filters with the exact CartPole-v1 physics: the
predicted mean is the nonlinear Euler step (`cartpole.step`, the very equations gymnasium runs),
the covariance is propagated with the analytic Jacobian (`cartpole.jacobian`). It is the ceiling
a learned image filter is measured against, and the only estimator with `needs_states = True`.

filterpy's `ExtendedKalmanFilter.predict()` propagates the mean with the linear model F x + B u;
`CartPoleEKF` overrides `predict_x` so the mean is the nonlinear step, and sets F to the Jacobian
at the pre-step state before the covariance update F P F^T + Q.

Process noise. The dynamics are exact (same equations, same float64 arithmetic as gymnasium)
and the control is known exactly (u = -1 or +1, force u * force_mag), so the true process noise
is float rounding (about 1e-16 relative). The default `process_noise` (a per-step std of 1e-5 on
every state dimension) is orders of magnitude below the measurement noise and only keeps P
positive definite and the gain from vanishing over long trajectories, which leaves the filter
some room for the linearization error of the covariance propagation.

Initialization. At t = 0 the measured dims take the first measurement with its noise variance
(the posterior under a flat prior on them), the unmeasured dims 0 with std `init_std`; from
t = 1 on each step is predict(u_{t-1}) then update(z_t). Covariance updates are filterpy's
Joseph form.

`dynamics_matrices()` is the upright linearization in the harness's control u = -1 / +1:
B = d step / d u = force_mag * d step / d force.

Wrapped angles. On a task whose pole rotates (`Task.circular`, read from the dataset's
attributes in `skip`), the oracle measures the wrapped angle (in [-pi, pi), plus noise), wraps
the angle innovation z - H x and its own angle after each update (the physics is 2 pi periodic,
so the prediction is unchanged), and returns its posterior as the exact moments of the task's
probe targets (x, x_dot, cos theta, sin theta, theta_dot) under the Gaussian state
(`circular.gaussian_circular_moments`): means (N, T, 5) and full-rank covariances (N, T, 5, 5).
Its k-step prediction maps the rolled mean to cos and sin; it has no single (A, B) there.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
import torch
from filterpy.kalman import ExtendedKalmanFilter  # type: ignore[import-untyped]
from torch import Tensor

from latentbench.circular import circular_targets, gaussian_circular_moments, wrap_angle
from latentbench.envs import cartpole
from latentbench.errors import UsageError
from latentbench.estimators.base import (
    Estimator,
    FilterOutput,
    Observations,
    ParamSpec,
    ParamValue,
)
from latentbench.filtering import roll_each_start

if TYPE_CHECKING:
    from latentbench.data import SplitData

__all__ = ["EKFEstimator", "CartPoleEKF", "measurement_matrix", "rollout"]

_MEASURED = {"positions": (0, 2), "full": (0, 1, 2, 3)}


def measurement_matrix(measure: str) -> np.ndarray:
    """H (m, 4) selecting the measured state dimensions: m = 2 for positions, 4 for full."""
    rows = _MEASURED[measure]
    return np.eye(4)[list(rows)]


def rollout(states: np.ndarray, controls: np.ndarray, k: int) -> np.ndarray:
    """Roll the exact physics k steps from every start with the recorded controls.

    Arguments:
        states: (N, T, 4) start states (one per step t).
        controls: (N, T) controls u_t in {-1, 0, +1}.
        k: steps to roll, 0 <= k <= T.

    Returns:
        (N, T - k, 4): entry t is the state after stepping states[:, t] with u_t .. u_{t+k-1}.
    """
    force = cartpole.PARAMS.force_mag
    s = roll_each_start(states, controls, k, lambda s, u: cartpole.step(s, u * force))
    return np.asarray(s, dtype=np.float64)


class CartPoleEKF(ExtendedKalmanFilter):
    """filterpy's EKF with the nonlinear CartPole step as the mean prediction.

    The state x is a (4, 1) column; `predict(u)` takes the control u in {-1, 0, +1}; `update_z`
    takes a measurement z as an (m, 1) column and refuses anything else (filterpy would silently
    broadcast a 1-D z against the (m, 1) prediction and turn x into an (4, m) matrix).
    """

    x: np.ndarray  # (4, 1) state mean
    P: np.ndarray  # (4, 4) state covariance
    F: np.ndarray  # (4, 4) Jacobian of the last predict

    def __init__(
        self, h: np.ndarray, r: np.ndarray, q: np.ndarray, *, angle_row: int | None = None
    ) -> None:
        """Arguments: h (m, 4) measurement matrix, r (m, m) and q (4, 4) noise covariances;
        angle_row: the measurement row of the wrapped angle (its innovation and the state's
        angle are then wrapped to [-pi, pi)), or None (no wrapping)."""
        super().__init__(dim_x=4, dim_z=h.shape[0])
        self.H = np.asarray(h, dtype=np.float64)
        self.R = np.asarray(r, dtype=np.float64)
        self.Q = np.asarray(q, dtype=np.float64)
        self.angle_row = angle_row

    def _residual(self, z: np.ndarray, hx: np.ndarray) -> np.ndarray:
        y = np.subtract(z, hx)
        if self.angle_row is not None:
            y[self.angle_row] = wrap_angle(y[self.angle_row])
        return y

    def predict_x(self, u: float = 0.0) -> None:
        """Mean prediction: x <- step(x, u * force_mag), the exact nonlinear physics."""
        nxt = cartpole.step(self.x[:, 0], float(u) * cartpole.PARAMS.force_mag)
        self.x = nxt.reshape(4, 1)

    def predict(self, u: float = 0.0) -> None:
        """Predict with F = d step / d state at the current (pre-step) mean, then filterpy's
        P <- F P F^T + Q."""
        self.F = cartpole.jacobian(self.x[:, 0], float(u) * cartpole.PARAMS.force_mag)
        super().predict(u)

    def update_z(self, z: np.ndarray) -> None:
        """Linear measurement update with an (m, 1) column z."""
        if z.shape != (self.dim_z, 1):
            raise ValueError(f"measurement must be a ({self.dim_z}, 1) column, got {z.shape}")
        h = self.H
        self.update(z, HJacobian=lambda _x: h, Hx=lambda x: h @ x, residual=self._residual)
        if self.angle_row is not None:
            self.x[2, 0] = wrap_angle(self.x[2, 0])
        if self.x.shape != (4, 1):
            raise ValueError(f"EKF state lost its (4, 1) shape: {self.x.shape}")


class EKFEstimator(Estimator):
    """Oracle EKF on noisy true states with the exact CartPole-v1 physics (no learning)."""

    standard_cost_s: ClassVar[float | None] = 0.0  # published standard fit_s

    name: ClassVar[str] = "ekf"
    description: ClassVar[str] = "EKF on noisy true states, exact CartPole physics"
    needs_states: ClassVar[bool] = True
    params: ClassVar[dict[str, ParamSpec]] = {
        "measure": ParamSpec(
            "positions",
            "measured dims: positions = (x, theta), full = all four",
            choices=("positions", "full"),
        ),
        "noise_x": ParamSpec(0.01, "measurement noise std on x (m)"),
        "noise_theta": ParamSpec(0.005, "measurement noise std on theta (rad)"),
        "noise_vel": ParamSpec(0.05, "measurement noise std on both velocities (measure=full)"),
        "process_noise": ParamSpec(1e-5, "process noise std per step on every state dim"),
        "init_std": ParamSpec(1.0, "initial std of the unmeasured dims (which start at 0)"),
    }

    def __init__(self, **params: ParamValue) -> None:
        super().__init__(**params)
        for key in ("noise_x", "noise_theta", "noise_vel", "init_std"):
            if not float(self.hparams[key]) > 0:
                raise UsageError(f"parameter {key} of method 'ekf' must be positive")
        if not float(self.hparams["process_noise"]) >= 0:
            raise UsageError("parameter process_noise of method 'ekf' must be >= 0")
        #: the pole rotates: wrapped angles, circular outputs (set from the dataset in `skip`)
        self.circular = False

    def skip(self, data_attrs: dict[str, Any]) -> str | None:
        """Never declines; reads whether the dataset's task is circular (`Task.circular`)."""
        from latentbench.tasks import task_of

        self.circular = task_of(data_attrs).circular
        return None

    def fit(self, train: SplitData, val: SplitData, *, seed: int, device: str) -> None:
        """Nothing to learn: the oracle knows the physics."""

    def measurement_std(self) -> np.ndarray:
        """(m,) measurement noise std of the measured dims, in state order."""
        vel = float(self.hparams["noise_vel"])
        std = np.array(
            [float(self.hparams["noise_x"]), vel, float(self.hparams["noise_theta"]), vel]
        )
        return std[list(_MEASURED[str(self.hparams["measure"])])]

    def make_filter(self) -> CartPoleEKF:
        """A fresh CartPoleEKF with this estimator's H, R and Q (x and P still unset)."""
        measured = _MEASURED[str(self.hparams["measure"])]
        h = measurement_matrix(str(self.hparams["measure"]))
        r = np.diag(self.measurement_std() ** 2)
        q = np.eye(4) * float(self.hparams["process_noise"]) ** 2
        return CartPoleEKF(h, r, q, angle_row=measured.index(2) if self.circular else None)

    def start_filter(self, z0: np.ndarray) -> CartPoleEKF:
        """A CartPoleEKF holding the posterior at t = 0 given the first measurement z0 (m,).

        Under a flat prior on the measured dims: x0 = z0 there (variance = measurement noise),
        0 elsewhere (variance init_std^2).
        """
        rows = list(_MEASURED[str(self.hparams["measure"])])
        p0 = np.full(4, float(self.hparams["init_std"]) ** 2)
        p0[rows] = self.measurement_std() ** 2
        ekf = self.make_filter()
        ekf.x = np.zeros((4, 1))
        ekf.x[rows, 0] = z0
        ekf.P = np.diag(p0)
        return ekf

    def online(self, seed: int) -> _EKFOnline:
        """The EKF one step at a time on the true state it is given (`state=`), measured
        with the noise `filter(seed)` draws: the same means, to the last digit."""
        return _EKFOnline(self, seed)

    def filter(self, obs: Observations, *, seed: int) -> FilterOutput:
        """Measure the true states with noise (numpy Generator seeded by `seed`) and filter.

        Arguments:
            obs: Observations with states (N, T, 4); images are ignored.

        Returns:
            FilterOutput with means (N, T, 4) and covariances (N, T, 4, 4), float64, in state
            coordinates; log_evidence None (no image density); predict(k) (N, T - k, 4).
            Where `circular` (module docstring): means (N, T, 5), covariances (N, T, 5, 5) and
            predict(k) (N, T - k, 5) of (x, x_dot, cos theta, sin theta, theta_dot).
        """
        if obs.states is None:
            raise UsageError("method 'ekf' needs the true states (it is the oracle)")
        states = obs.states.detach().cpu().numpy().astype(np.float64)
        if self.circular:
            states[..., 2] = wrap_angle(states[..., 2])
        controls = obs.controls.detach().cpu().numpy().astype(np.float64)[..., 0]
        h = measurement_matrix(str(self.hparams["measure"]))
        rng = np.random.default_rng(seed)
        z = states @ h.T + rng.standard_normal(states.shape[:2] + (h.shape[0],)) * (
            self.measurement_std()
        )
        means, covs = self._filter_numpy(z, controls)
        predict = self._predict_hook(means, controls, circular=self.circular)
        if self.circular:
            means, covs = gaussian_circular_moments(means, covs)
        return FilterOutput(
            means=torch.from_numpy(means),
            covariances=torch.from_numpy(covs),
            predict=predict,
        )

    def _filter_numpy(self, z: np.ndarray, controls: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Run the EKF on measurements z (N, T, m) with controls (N, T).

        Returns:
            means (N, T, 4) and covariances (N, T, 4, 4).
        """
        n, t_total, _ = z.shape
        means = np.zeros((n, t_total, 4))
        covs = np.zeros((n, t_total, 4, 4))
        for i in range(n):
            ekf = self.start_filter(z[i, 0])
            means[i, 0], covs[i, 0] = ekf.x[:, 0], ekf.P
            for t in range(1, t_total):
                ekf.predict(controls[i, t - 1])
                ekf.update_z(z[i, t].reshape(-1, 1))
                means[i, t], covs[i, t] = ekf.x[:, 0], ekf.P
        return means, covs

    @staticmethod
    def _predict_hook(
        means: np.ndarray, controls: np.ndarray, *, circular: bool = False
    ) -> Callable[[int], Tensor]:
        def predict(k: int) -> Tensor:
            """(N, T - k, 4): the exact physics rolled k steps from each filtered mean
            ((N, T - k, 5) circular targets of the rolled means where `circular`)."""
            rolled = rollout(means, controls, k)
            return torch.from_numpy(circular_targets(rolled) if circular else rolled)

        return predict

    def dynamics_matrices(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The upright linearization in the ±1 control: A (4, 4) = d step / d state and
        B (4, 1) = d step / d u = force_mag * d step / d force, at state 0 and u = 0. None
        where `circular`: the oracle's latent is then the 5-d targets, with no (A, B)."""
        if self.circular:
            return None
        a, b_force = cartpole.linearize_upright()
        return a, b_force * cartpole.PARAMS.force_mag


class _EKFOnline:
    """`EKFEstimator.online`: measure the given true state with noise, predict, update."""

    def __init__(self, est: EKFEstimator, seed: int) -> None:
        self.est, self.seed = est, seed
        self.h = measurement_matrix(str(est.hparams["measure"]))
        self.std = est.measurement_std()
        self.reset()

    def reset(self) -> None:
        self.rng = np.random.default_rng(self.seed)  # the stream `filter(seed)` draws from
        self.ekf: CartPoleEKF | None = None

    def step(
        self, image: Tensor, u_prev: float | None, *, state: np.ndarray | None = None
    ) -> Tensor:
        if state is None:
            raise UsageError("method 'ekf' needs the true state (it is the oracle)")
        s = np.asarray(state, dtype=np.float64).reshape(4)
        if self.est.circular:
            s = np.array([s[0], s[1], wrap_angle(s[2]), s[3]])
        z = s @ self.h.T + self.rng.standard_normal(self.h.shape[0]) * self.std
        if self.ekf is None:
            self.ekf = self.est.start_filter(z)
        else:
            if u_prev is None:
                raise UsageError("the EKF needs the previous control after the first step")
            self.ekf.predict(float(u_prev))
            self.ekf.update_z(z.reshape(-1, 1))
        if self.est.circular:
            mean, _ = gaussian_circular_moments(self.ekf.x[:, 0], self.ekf.P)
            return torch.from_numpy(mean)
        return torch.from_numpy(self.ekf.x[:, 0].copy())
