"""The NFPF model: the image flow (observation model), linear latent dynamics, and the
amortized proposal used by the training particle filter.

    x_t = A x_{t-1} + B u_{t-1} + q,  q ~ N(0, Q);   x_0 ~ N(mu_0, Sigma_0)
    log p(y_t | x_t) = log N(g^-1(y_t); mu_phi(x_t), diag sigma^2) + log |det J_{g^-1}(y_t)|

`NFPFModel.evidence` runs the harness's particle filter (`latentbench.filtering`) with the flow
likelihood; the flow runs once per frame, only mu_phi runs per particle. Log-evidence is in nats
of the dequantized image density on [0, 1]^D.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from latentbench.checkpoint import config_from_dict
from latentbench.datatypes import Observations
from latentbench.dequant import dequantize
from latentbench.errors import UsageError
from latentbench.filtering import ParticleFilterStep, particle_filter
from latentbench.methods.ae_kf.config import AEKFConfig
from latentbench.methods.ae_kf.model import AEKF
from latentbench.methods.nfpf.config import NFPFConfig
from latentbench.methods.nfpf.rao_blackwell import (
    PositionKalman,
    RBCodeInitialProposal,
    RBCodeProposal,
    RBInitial,
    RBTransition,
)
from latentbench.metrics import bits_per_dim
from latentbench.models.dynamics import LinearDynamics
from latentbench.models.encoders import FrameEncoder
from latentbench.models.flow import ImageFlow

#: the base's initial sigma and its floor (standardized units), and the encoder proposal's
#: initial standard deviation; the staged recipe sets sigma from the residuals
SIGMA_INIT, SIGMA_FLOOR, PROPOSAL_STD = 0.5, 0.02, 0.7

__all__ = [
    "NFPFModel",
    "FlowProposals",
    "FlowOnline",
    "DEQUANT_SEED_OFFSET",
    "build_nfpf",
    "evidence_bpd",
]

DEQUANT_SEED_OFFSET = 1_000_003  #: test-time dequantization stream: seed + this


@dataclass
class FlowProposals:
    """A flow filter's proposal in two parts, so that it can also run one frame at a time.

    Attributes:
        embed: dequantized frames y (N, T, C, H, W) and the observed mask (N, T) bool or None
            -> features (N, T, E), once per frame; frame t's feature may use frames t and t - 1
            only (y_{-1} stands for y_0, and so does a missing y_{t-1} for y_t).
        make: (features (N, T', E), transition, initial) -> (proposal, initial proposal), the
            objects `particle_filter` takes; step t reads features[:, t].
    """

    embed: Callable[[Tensor, Tensor | None], Tensor]
    make: Callable[[Tensor, Any, Any], tuple[Any, Any]]


class _Proposal:
    """q(x_t | y_t, x_{t-1}, u_{t-1}) and q(x_0 | y_0) over precomputed frame features."""

    def __init__(self, model: NFPFModel, feats: Tensor, generator: torch.Generator) -> None:
        self.model, self.feats, self.generator = model, feats, generator

    def _draw(self, out: Tensor, base: Tensor) -> tuple[Tensor, Tensor]:
        d = base.shape[-1]
        mean, std = base + out[..., :d], nn.functional.softplus(out[..., d:]) + 1e-3
        eps = torch.randn(
            mean.shape, generator=self.generator, dtype=mean.dtype, device=mean.device
        )
        log_q = -0.5 * (eps.square() + 2 * std.log() + math.log(2 * math.pi)).sum(-1)
        return mean + std * eps, log_q

    def sample(self, x_prev: Tensor, u_prev: Tensor, t: int) -> tuple[Tensor, Tensor]:
        """x_prev (N, M, d), u_prev (N, c) -> x_t (N, M, d), log q (N, M)."""
        n, m, _ = x_prev.shape
        h = self.feats[:, t, None].expand(n, m, -1)
        u = u_prev[:, None].expand(n, m, -1).to(x_prev.dtype)
        out = self.model.step_net(torch.cat([h, x_prev, u], -1))
        return self._draw(out, self.model.dynamics.mean(x_prev, u_prev))


class _InitialProposal(_Proposal):
    def sample(self, n: int, m: int) -> tuple[Tensor, Tensor]:  # type: ignore[override]
        """-> x_0 (n, m, d), log q (n, m)."""
        out = self.model.init_net(self.feats[:, 0, None].expand(n, m, -1))
        return self._draw(out, torch.zeros(n, m, self.model.cfg.latent_dim, device=out.device))


class _CodeProposal:
    """q(x_t | x_{t-1}, u_{t-1}, a_t) for ``proposal="codes"``: the transition N(m, P), m =
    A x_{t-1} + B u_{t-1} (+ b), P = Q, conditioned on a code of the frame, a_t ~ N(C x_t + c,
    R_t): the exact posterior of that linear-Gaussian step (the locally optimal proposal of the
    auxiliary code model),

        K = P C^T (C P C^T + R_t)^-1,   x_t ~ N(m + K (a_t - C m - c), (I - K C) P).

    The code is the autoencoder's, with the learned diagonal R (`laplace_steps` 0), or the mode
    of the model's own log p(y_t | p) over the position p = C x + c (C, c: mu_phi's input map),
    reached by Gauss-Newton from the autoencoder's code, with R_t the inverse curvature there:
    a Laplace approximation of the pixel likelihood. Either way the weights stay
    p(y|x) p(x|x_prev) / q, so the pixel likelihood decides; the code only places the particles.

    Arguments:
        model: the NFPF model. feats: (N, T, p + p * p) codes and their covariances R_t.
        generator: the noise stream.
    """

    def __init__(self, model: NFPFModel, feats: Tensor, generator: torch.Generator) -> None:
        p = model.cfg.latent_dim // 2
        self.model, self.generator = model, generator
        self.codes, self.cov = feats[..., :p], feats[..., p:].unflatten(-1, (p, p))

    def _condition(self, mean: Tensor, var: Tensor, t: int) -> tuple[Tensor, Tensor]:
        """mean (N, M, d), var (d,) diagonal of the prior -> x (N, M, d), log q (N, M)."""
        C, c = self.model.code_map()
        d = mean.shape[-1]
        P = torch.diag(var)
        S = C @ P @ C.T + self.cov[:, t]  # (N, p, p)
        K = torch.linalg.solve(S, (C @ P).expand(S.shape[0], -1, -1)).transpose(1, 2)
        cov = P - K @ C @ P  # (N, d, d)
        eye = 1e-6 * torch.eye(d, device=cov.device, dtype=cov.dtype)
        L = torch.linalg.cholesky(0.5 * (cov + cov.transpose(1, 2)) + eye)
        innov = self.codes[:, t, None, :].to(mean.dtype) - (mean @ C.T + c)
        mu = mean + innov @ K.transpose(1, 2)
        eps = torch.randn(mu.shape, generator=self.generator, dtype=mu.dtype, device=mu.device)
        log_q = -0.5 * (eps.square().sum(-1) + d * math.log(2 * math.pi))
        log_det = torch.log(torch.diagonal(L, dim1=1, dim2=2)).sum(-1)  # (N,)
        return mu + eps @ L.transpose(1, 2), log_q - log_det[:, None]

    def sample(self, x_prev: Tensor, u_prev: Tensor, t: int) -> tuple[Tensor, Tensor]:
        """x_prev (N, M, d), u_prev (N, c) -> x_t (N, M, d), log q (N, M)."""
        dyn = self.model.dynamics
        return self._condition(dyn.mean(x_prev, u_prev), dyn.q_var(), t)


class _CodeInitialProposal(_CodeProposal):
    def sample(self, n: int, m: int) -> tuple[Tensor, Tensor]:  # type: ignore[override]
        """q(x_0 | a_0): the prior N(mu_0, Sigma_0) conditioned on the first code."""
        dyn = self.model.dynamics
        return self._condition(dyn.mu0.expand(n, m, -1), dyn.s0_var(), 0)


class NFPFModel(nn.Module):
    """The NFPF model: `flow` (observation model), `dynamics`, and the training proposal."""

    def __init__(
        self,
        cfg: NFPFConfig,
        image_shape: tuple[int, int, int],
        ae_config: AEKFConfig | None = None,
    ) -> None:
        """`ae_config`: the architecture of the "codes" proposal's autoencoder (default: ae-kf's
        defaults with code_dim = latent_dim / 2); unused by the other proposals."""
        super().__init__()
        self.cfg, self.image_shape = cfg, image_shape
        self.ae_config = ae_config or AEKFConfig(code_dim=cfg.latent_dim // 2)
        w = cfg.width
        self.flow = ImageFlow(
            image_shape,
            cfg.latent_dim,
            levels=cfg.levels,
            blocks=cfg.blocks,
            hidden_channels=cfg.hidden_channels,
            decoder_hidden=(w // 2, w),
            sigma="diag",
            sigma_init=SIGMA_INIT,
            sigma_floor=SIGMA_FLOOR,
            position_dim=cfg.latent_dim // 2 if cfg.base_input == "position" else None,
            fourier=cfg.fourier,
            position_noise=cfg.position_noise,
        )
        self.dynamics = LinearDynamics(
            cfg.latent_dim,
            1,
            mode=cfg.dynamics,
            drift=cfg.staged,  # the codes' model has a constant term
        )
        d, e, f = cfg.latent_dim, cfg.width, 64
        c, h, w_px = image_shape
        if cfg.proposal == "codes":  # an autoencoder's encoder and the model of its codes
            p = d // 2
            if self.ae_config.code_dim != p:
                raise UsageError(
                    f"nfpf: latent_dim {d} needs an autoencoder with code_dim {p}, got "
                    f"{self.ae_config.code_dim}"
                )
            self.ae = AEKF(self.ae_config, image_shape)
            self.code_C = nn.Parameter(torch.eye(p, d))
            self.code_c = nn.Parameter(torch.zeros(p))
            self.code_r_raw = nn.Parameter(torch.zeros(p))
        else:  # the amortized encoder proposal (bootstrap too: validation reports its bound)
            self.features = FrameEncoder(
                (c, h, w_px), f, hidden=(e,), activation="silu",
                out_activation=True,
            )  # fmt: skip
            self.step_net = nn.Sequential(
                nn.Linear(f + d + 1, e // 2), nn.SiLU(), nn.Linear(e // 2, 2 * d)
            )
            self.init_net = nn.Sequential(nn.Linear(f, e // 2), nn.SiLU(), nn.Linear(e // 2, 2 * d))
            with torch.no_grad():  # start the proposal narrow: its scale learns slowly under Adam
                for net in (self.step_net, self.init_net):
                    last = net[-1]
                    assert isinstance(last, nn.Linear)
                    last.weight[d:].mul_(0.1)
                    last.bias[d:].fill_(math.log(math.expm1(PROPOSAL_STD)))
        if cfg.flow_warmup > 0:
            self.flow.reset_to_identity()
            self.flow.active = False

    def code_r(self) -> Tensor:
        """Code noise variances of the "codes" proposal's observation model: (p,)."""
        return nn.functional.softplus(self.code_r_raw) + 1e-4

    def code_map(self) -> tuple[Tensor, Tensor]:
        """(C (p, d), c (p,)) of the "codes" proposal: learned, or with `laplace_steps` mu_phi's
        own input map p = C x + c."""
        if self.cfg.laplace_steps > 0:
            position = self.flow.base.decoder[0]
            assert isinstance(position, nn.Linear)
            return position.weight, position.bias
        return self.code_C, self.code_c

    def code_features(self, y: Tensor) -> Tensor:
        """Codes and their noise covariances for the "codes" proposal.

        Arguments:
            y: dequantized frames (N, T, C, H, W) in [0, 1].

        Returns:
            (N, T, p + p * p): the code a_t and R_t flattened (detached from the graph).
        """
        with torch.no_grad():
            a = self.ae.encode(y)
            n, t, p = a.shape
            if self.cfg.laplace_steps == 0:
                cov = torch.diag(self.code_r()).expand(n, t, p, p)
            else:
                z, _ = self.flow.encode(y.flatten(0, 1))
                mode, cov = self.laplace(z, a.reshape(n * t, p))
                if self.flow.base.position_noise:  # the likelihood's curvature with S added
                    cov = cov + self.flow.base.position_cov()
                a, cov = mode.reshape(n, t, p), cov.reshape(n, t, p, p)
        return torch.cat([a, cov.flatten(-2)], -1)

    def laplace(self, z: Tensor, p0: Tensor, steps: int | None = None) -> tuple[Tensor, Tensor]:
        """Gauss-Newton on log N(z; mu(p), sigma^2) over p from p0, mu = mu_phi after its input
        map: z (F, D), p0 (F, p) -> mode (F, p), inverse curvature (F, p, p); `steps` Gauss-Newton
        steps (None: the config's `laplace_steps`)."""
        steps = self.cfg.laplace_steps if steps is None else steps
        base = self.flow.base
        sigma = base.sigma()
        eye = torch.eye(p0.shape[1], device=p0.device, dtype=p0.dtype)
        p = p0
        for step in range(steps + 1):
            mu, jac = base.mean_and_jacobian(p)
            jac = jac / sigma[:, None]  # (F, D, p): the whitened residual's Jacobian
            hess = jac.transpose(1, 2) @ jac  # (F, p, p): its J^T J
            if step == steps:
                break
            grad = (jac.transpose(1, 2) @ ((z - mu) / sigma)[..., None])[..., 0]
            damp = 1e-3 * hess.diagonal(dim1=1, dim2=2).mean(-1)[:, None, None] * eye
            p = p + torch.linalg.solve(hess + damp, grad)
        return p, torch.linalg.inv(hess + 1e-9 * eye)

    def rollout(self, x: Tensor, controls: Tensor) -> Tensor:
        """Noise-free open loop of the linear dynamics: x (N, M, d), controls (N, k, c)."""
        return self.dynamics.rollout(x, controls)

    def encode_frames(self, y: Tensor) -> tuple[Tensor, Tensor]:
        """Run g^-1 once per frame: y (N, T, C, H, W) in [0, 1] -> z (N, T, D), log-det (N, T)."""
        n, t = y.shape[:2]
        z, log_det = self.flow.encode(y.flatten(0, 1))
        return z.reshape(n, t, -1), log_det.reshape(n, t)

    def evidence(
        self,
        obs: Observations,
        *,
        particles: int,
        generator: torch.Generator,
        proposal: bool,
        beta: float = 1.0,
        differentiable: bool = False,
        keep: bool = False,
        dequant_generator: torch.Generator | None = None,
        rao_blackwell: bool = False,
    ) -> Any:
        """Particle-filter estimate of log p(y_0:T-1 | u) (nats on [0, 1]^D).

        Arguments:
            obs: images (N, T, C, H, W) uint8 and controls (N, T, 1).
            particles: M. proposal: use the learned proposal (else bootstrap).
            beta: tempering of the Gaussian term. differentiable: keep the autograd graph.
            dequant_generator: the dequantization noise's own stream (None: `generator`).
            rao_blackwell: particles over the position only, a Kalman filter for the rest
                (`rao_blackwell.py`); the particles are then the conditional means m_t.

        Returns:
            the `PFResult` (log_evidence (N,), means (N, T, d), ...).
        """
        transition, initial, parts = self.filter_parts(
            generator, proposal=proposal, rao_blackwell=rao_blackwell
        )
        return self.flow_filter(
            obs,
            particles=particles,
            generator=generator,
            transition=transition,
            initial=initial,
            proposals=parts,
            beta=beta,
            differentiable=differentiable,
            keep=keep,
            dequant_generator=dequant_generator,
        )

    def filter_parts(
        self, generator: torch.Generator, *, proposal: bool, rao_blackwell: bool
    ) -> tuple[Any, Any, FlowProposals | None]:
        """(transition, initial, proposal parts or None for the bootstrap) of one filter run,
        all on one generator: the Rao-Blackwellized ones (`rb_parts`) or the full-state ones."""
        if rao_blackwell:
            transition, initial, parts = self.rb_parts(generator)
        else:
            transition, initial = self.dynamics.transition(generator), None
            parts = self.proposal_parts(generator)
        return transition, initial, parts if proposal else None

    def position_kalman(self) -> PositionKalman:
        """The Kalman half of the Rao-Blackwellized filter, on mu_phi's input map p = W x + b."""
        if self.cfg.base_input != "position":
            raise UsageError("nfpf: rao_blackwell needs recipe=staged (mu_phi of the position)")
        position = self.flow.base.decoder[0]
        assert isinstance(position, nn.Linear)
        return PositionKalman(self.dynamics, position.weight, position.bias)

    def rb_parts(self, generator: torch.Generator) -> tuple[Any, Any, FlowProposals]:
        """The Rao-Blackwellized filter's (transition, initial, proposal parts), sharing one
        `PositionKalman`; the proposal conditions on the Laplace modes (`laplace_steps` > 0),
        which live on the same p as the likelihood."""
        kf = self.position_kalman()
        k = kf.W.shape[0]

        def make(feats: Tensor, _transition: Any, _initial: Any) -> tuple[Any, Any]:
            if self.cfg.proposal != "codes" or self.cfg.laplace_steps == 0:
                raise UsageError(
                    "nfpf: the Rao-Blackwellized codes proposal needs recipe=staged and "
                    "code_noise=laplace or modes (codes on the likelihood's own position)"
                )
            codes, cov = feats[..., :k], feats[..., k:].unflatten(-1, (k, k))
            return (
                RBCodeProposal(kf, codes, cov, generator),
                RBCodeInitialProposal(kf, codes, cov, generator),
            )

        def codes(y: Tensor, _observed: Tensor | None) -> Tensor:
            return self.code_features(y)

        embed = codes if self.cfg.proposal == "codes" else self.proposal_parts(generator).embed
        return RBTransition(kf, generator), RBInitial(kf, generator), FlowProposals(embed, make)

    def proposal_parts(self, generator: torch.Generator) -> FlowProposals:
        """The training proposal: frame features, then its (step, initial) objects."""

        def embed(y: Tensor, _observed: Tensor | None) -> Tensor:
            v = self.flow.prescale.inverse(y.flatten(0, 1))[0].reshape(y.shape)
            return self.features(v.flatten(0, 1)).reshape(*y.shape[:2], -1)

        def make(feats: Tensor, _transition: Any, _initial: Any) -> tuple[Any, Any]:
            return _Proposal(self, feats, generator), _InitialProposal(self, feats, generator)

        if self.cfg.proposal == "codes":

            def codes(y: Tensor, _observed: Tensor | None) -> Tensor:
                return self.code_features(y)

            def make_codes(feats: Tensor, _transition: Any, _initial: Any) -> tuple[Any, Any]:
                return (
                    _CodeProposal(self, feats, generator),
                    _CodeInitialProposal(self, feats, generator),
                )

            return FlowProposals(codes, make_codes)
        return FlowProposals(embed, make)

    def frame_log_lik(self, z: Tensor, log_det: Tensor, x: Tensor, beta: float) -> Tensor:
        """log p(y_t | x_t) from the encoded frame: z (N, D), log_det (N,), x (N, M, d)."""
        return beta * self.flow.base.log_prob(z, x) + log_det[:, None]

    def flow_filter(
        self,
        obs: Observations,
        *,
        particles: int,
        generator: torch.Generator,
        transition: Any,
        initial: Any = None,
        proposals: FlowProposals | None = None,
        beta: float = 1.0,
        differentiable: bool = False,
        keep: bool = False,
        dequant_generator: torch.Generator | None = None,
    ) -> Any:
        """The particle filter with this model's flow likelihood, run once per frame.

        The one place where frames are dequantized and encoded for filtering, shared by NFPF
        and CNFPF (which passes its own transition and proposals).

        Arguments:
            obs: images (N, T, C, H, W) uint8 and controls (N, T, 1). particles: M.
            generator: dequantization and PF noise. transition: the filtering `Transition`.
            initial: the filtering `Initial` (None: the dynamics' x_0 prior).
            proposals: the proposal's parts (`FlowProposals`), or None for the bootstrap filter.
            beta: tempering of the Gaussian term. differentiable: keep the autograd graph.
            keep: keep the particles and weights.
            dequant_generator: where the dequantization noise comes from (None: `generator`,
                drawn for all frames before the filter starts; the test-time filter gives it a
                stream of its own, so that `FlowOnline`, one frame at a time, draws the same).

        Returns:
            the `PFResult` (log_evidence (N,) in nats on [0, 1]^D, means (N, T, d), ...).
        """
        y = dequantize(obs.images, generator if dequant_generator is None else dequant_generator)
        z, log_det = self.encode_frames(y)

        def log_lik(x: Tensor, t: int) -> Tensor:
            return self.frame_log_lik(z[:, t], log_det[:, t], x, beta)

        if initial is None:
            initial = self.dynamics.initial(generator)
        prop = init = None
        if proposals is not None:
            prop, init = proposals.make(proposals.embed(y, obs.observed), transition, initial)
        return particle_filter(
            log_likelihood=log_lik,
            transition=transition,
            initial=initial,
            controls=obs.controls.float(),
            n_steps=obs.n_steps,
            n_particles=particles,
            proposal=prop,
            initial_proposal=init,
            generator=generator,
            differentiable=differentiable,
            keep_particles=keep,
            observed=obs.observed,
        )


class FlowOnline:
    """The test-time flow particle filter one frame at a time (`latentbench.online`).

    Each `step` dequantizes and encodes the new frame once (the flow runs once per frame), adds
    its proposal feature where there is a proposal, and advances a `ParticleFilterStep` over M
    particles: the same model objects and the same code as `flow_filter`. Random streams are
    those of the estimator's `filter(seed)`: the PF generator seeded `seed`, the dequantization
    noise its own generator seeded `seed + DEQUANT_SEED_OFFSET`. On the CPU, stepping through
    one trajectory draws exactly what `filter` draws for it as a batch of one (torch.rand fills
    a tensor element after element, so T draws of one frame equal one draw of T frames).

    Arguments:
        model: the NFPF model (flow and dynamics). particles: M. seed: as `filter`.
        transition: generator -> the filtering `Transition`.
        proposals: generator -> `FlowProposals`, or None for the bootstrap filter.
        initial: generator -> the filtering `Initial` (None: the dynamics' x_0 prior).
    """

    def __init__(
        self,
        model: NFPFModel,
        *,
        particles: int,
        seed: int,
        device: torch.device,
        transition: Callable[[torch.Generator], Any],
        proposals: Callable[[torch.Generator], FlowProposals | None],
        initial: Callable[[torch.Generator], Any] | None = None,
    ) -> None:
        self.model, self.particles, self.seed, self.device = model, particles, seed, device
        self._transition, self._proposals = transition, proposals
        self._initial_of = initial or model.dynamics.initial
        self.reset()

    def reset(self) -> None:
        """Forget the trajectory: afterwards the filter is as just after construction."""
        gen = torch.Generator(device=self.device).manual_seed(self.seed)
        self._dequant = torch.Generator(device=self.device).manual_seed(
            self.seed + DEQUANT_SEED_OFFSET
        )
        self._trans = self._transition(gen)
        self._initial = self._initial_of(gen)
        self._parts = self._proposals(gen)
        self._z: Tensor | None = None
        self._log_det: Tensor | None = None
        self._prev: Tensor | None = None
        self._feats: list[Tensor] = []
        self._pf = ParticleFilterStep(
            log_likelihood=self._log_lik,
            transition=self._trans,
            initial=self._initial,
            n_traj=1,
            n_particles=self.particles,
            device=self.device,
            generator=gen,
        )

    def _log_lik(self, x: Tensor, t: int) -> Tensor:
        assert self._z is not None and self._log_det is not None
        return self.model.frame_log_lik(self._z, self._log_det, x, 1.0)

    @torch.no_grad()
    def step(self, image: Tensor, u_prev: float | None, *, state: Any = None) -> Tensor:
        """One frame (C, H, W) uint8 and the control before it -> posterior mean (d,)."""
        y = dequantize(image[None, None].to(self.device), self._dequant)  # (1, 1, C, H, W)
        z, log_det = self.model.encode_frames(y)
        self._z, self._log_det = z[:, 0], log_det[:, 0]
        if self._parts is not None:
            window = y if self._prev is None else torch.cat([self._prev, y], 1)
            self._feats.append(self._parts.embed(window, None)[:, -1:])
            prop, init = self._parts.make(torch.cat(self._feats, 1), self._trans, self._initial)
            self._pf.proposal, self._pf.initial_proposal = prop, init
        self._prev = y
        u = None
        if self._pf.t > 0:
            if u_prev is None:
                raise UsageError("the flow filter needs the previous control after frame 0")
            u = torch.tensor([[float(u_prev)]], dtype=torch.float32, device=self.device)
        return self._pf.step(u).mean[0].cpu()


def evidence_bpd(log_evidence: Tensor, n_frames: int, n_dims: int) -> float:
    """Bits per dimension of a PF log-evidence (N,) over `n_frames` frames of `n_dims` pixels."""
    le = log_evidence.detach().double().cpu().numpy()
    if not np.isfinite(le).all():  # a diverged step: the loop skips it
        return math.nan
    return bits_per_dim(le, n_steps=n_frames, n_dims=n_dims)


def build_nfpf(config: Any, image_shape: Any, source: Path, ae_config: Any = None) -> NFPFModel:
    """An untrained NFPF model from a stored config dict and image shape (C, H, W), and the
    stored config of its "codes" proposal's autoencoder (or None); `source` names the checkpoint
    in errors."""
    cfg = config_from_dict(NFPFConfig, config, source=source)
    ae = None if ae_config is None else config_from_dict(AEKFConfig, ae_config, source=source)
    return NFPFModel(cfg, tuple(int(s) for s in image_shape), ae)  # type: ignore[arg-type]
