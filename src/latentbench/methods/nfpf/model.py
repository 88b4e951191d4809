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
from typing import Any

import torch
from torch import Tensor, nn

from latentbench.datatypes import Observations
from latentbench.filtering import particle_filter
from latentbench.methods.nfpf.config import NFPFConfig
from latentbench.models.dynamics import LinearDynamics
from latentbench.models.encoders import FrameEncoder
from latentbench.models.flow import ImageFlow, dequantize

__all__ = ["NFPFModel"]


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


class NFPFModel(nn.Module):
    """The NFPF model: `flow` (observation model), `dynamics`, and the training proposal."""

    def __init__(self, cfg: NFPFConfig, image_shape: tuple[int, int, int]) -> None:
        super().__init__()
        self.cfg, self.image_shape = cfg, image_shape
        w = cfg.decoder_width
        self.flow = ImageFlow(
            image_shape,
            cfg.latent_dim,
            levels=cfg.levels,
            blocks=cfg.blocks,
            hidden_channels=cfg.hidden_channels,
            prescale=cfg.prescale,
            decoder_hidden=(w // 2, w),
            sigma=cfg.sigma,
            sigma_init=cfg.sigma_init,
            sigma_floor=cfg.sigma_floor,
        )
        self.dynamics = LinearDynamics(
            cfg.latent_dim,
            1,
            mode=cfg.dynamics,
            constraint=cfg.constraint,
            spectral_margin=cfg.spectral_margin,
            q_init=cfg.q_init,
            a_init=cfg.a_init,
        )
        d, e, f = cfg.latent_dim, cfg.encoder_width, 64
        c, h, w_px = image_shape
        self.features = FrameEncoder(
            (c * cfg.proposal_frames, h, w_px), f, hidden=(e,), activation="silu",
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
                last.bias[d:].fill_(math.log(math.expm1(cfg.proposal_std)))
        if cfg.flow_warmup > 0:
            self.flow.reset_to_identity()
            self.flow.active = False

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
    ) -> Any:
        """Particle-filter estimate of log p(y_0:T-1 | u) (nats on [0, 1]^D).

        Arguments:
            obs: images (N, T, C, H, W) uint8 and controls (N, T, 1).
            particles: M. proposal: use the learned proposal (else bootstrap).
            beta: tempering of the Gaussian term. differentiable: keep the autograd graph.

        Returns:
            the `PFResult` (log_evidence (N,), means (N, T, d), ...).
        """
        return self.flow_filter(
            obs,
            particles=particles,
            generator=generator,
            transition=self.dynamics.transition(generator),
            proposals=(lambda y, _t, _i: self._proposals(y, generator)) if proposal else None,
            beta=beta,
            differentiable=differentiable,
            keep=keep,
        )

    def _proposals(self, y: Tensor, generator: torch.Generator) -> tuple[Any, Any]:
        """The training proposal's (step, initial) objects on dequantized frames y."""
        v = self.flow.prescale.inverse(y.flatten(0, 1))[0].reshape(y.shape)
        if self.cfg.proposal_frames == 2:  # the frame difference carries the velocities
            diff = torch.cat([torch.zeros_like(v[:, :1]), v[:, 1:] - v[:, :-1]], 1)
            v = torch.cat([v, diff], 2)
        feats = self.features(v.flatten(0, 1)).reshape(*y.shape[:2], -1)
        return _Proposal(self, feats, generator), _InitialProposal(self, feats, generator)

    def flow_filter(
        self,
        obs: Observations,
        *,
        particles: int,
        generator: torch.Generator,
        transition: Any,
        proposals: Callable[[Tensor, Any, Any], tuple[Any, Any]] | None = None,
        beta: float = 1.0,
        differentiable: bool = False,
        keep: bool = False,
    ) -> Any:
        """The particle filter with this model's flow likelihood, run once per frame.

        The one place where frames are dequantized and encoded for filtering, shared by NFPF
        and CNFPF (which passes its own transition and proposals).

        Arguments:
            obs: images (N, T, C, H, W) uint8 and controls (N, T, 1). particles: M.
            generator: dequantization and PF noise. transition: the filtering `Transition`.
            proposals: `(y (N, T, C, H, W) dequantized, transition, initial) -> (proposal,
                initial proposal)`, or None for the bootstrap filter.
            beta: tempering of the Gaussian term. differentiable: keep the autograd graph.
            keep: keep the particles and weights.

        Returns:
            the `PFResult` (log_evidence (N,) in nats on [0, 1]^D, means (N, T, d), ...).
        """
        y = dequantize(obs.images, generator)
        z, log_det = self.encode_frames(y)
        base = self.flow.base

        def log_lik(x: Tensor, t: int) -> Tensor:
            return beta * base.log_prob(z[:, t], x) + log_det[:, t, None]

        initial = self.dynamics.initial(generator)
        prop = init = None
        if proposals is not None:
            prop, init = proposals(y, transition, initial)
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
        )
