"""The NFPF observation model: a multiscale Glow flow with a state-conditioned Gaussian base.

    log p(y | x) = log N(g^-1(y); mu_phi(x), diag sigma^2) + log |det J_{g^-1}(y)|

for a dequantized image y in [0, 1]^D (so the density is in nats on [0, 1]^D). g^-1 is

    pre-scaling (affine standardization or logit, exact Jacobian)
    -> for each level: squeeze (C, H, W) -> (4C, H/2, W/2), `blocks` normflows GlowBlocks
       (affine coupling, invertible 1x1 convolution, actnorm), then (but at the last level)
       split off half the channels as that level's output
    -> all level outputs flattened into one vector of D numbers.

normflows' convention is that a block's ``forward`` is the generative direction (base -> data),
so `ImageFlow.encode` runs every block's ``inverse`` and `ImageFlow.decode` every ``forward``.

The flow does not depend on x: `encode` runs once per frame, and the per-particle work is only
`StateGaussianBase.log_prob`, i.e. the decoder mu_phi (an MLP giving the mean for every level at
once) and a diagonal Gaussian. normflows' own `MultiscaleFlow.log_prob` would rerun the flow for
every particle, which is why `ImageFlow` holds the normflows blocks itself.

With ``active=False`` the Glow blocks are skipped (squeeze and split are permutations with unit
Jacobian), i.e. a Gaussian on pre-scaled pixels; `reset_to_identity` makes every block an exact
identity, so releasing the flow after such a curriculum phase is continuous.
"""

from __future__ import annotations

import math
import warnings
from typing import Any

import normflows as nf  # type: ignore[import-untyped]
import torch
from torch import Tensor, nn

__all__ = ["PreScale", "StateGaussianBase", "ImageFlow", "SIGMA_MODES"]

SIGMA_MODES = ("diag", "scalar", "fixed")
_LOG2PI = math.log(2.0 * math.pi)


class PreScale(nf.flows.Flow):
    """Elementwise pre-scaling between data y in [0, 1] and the flow's input v.

    ``"affine"``: v = (y - c) / s with a per-channel centre c and scale s set from a real batch
    (`initialize`). ``"logit"``: v = logit(a + (1 - 2a) y), a = ``alpha``.
    """

    def __init__(self, channels: int, mode: str = "affine", alpha: float = 0.05) -> None:
        super().__init__()
        if mode not in ("affine", "logit"):
            raise ValueError(f"prescale must be 'affine' or 'logit', got {mode!r}")
        self.mode, self.alpha = mode, float(alpha)
        self.register_buffer("centre", torch.full((1, channels, 1, 1), 0.5))
        self.register_buffer("scale", torch.ones(1, channels, 1, 1))

    @torch.no_grad()
    def initialize(self, y: Tensor) -> None:
        """Set the affine centre and scale from a batch y (B, C, H, W) in [0, 1]."""
        self.centre.copy_(y.mean((0, 2, 3), keepdim=True))
        self.scale.copy_(y.std((0, 2, 3), keepdim=True).clamp_min(1e-3))

    def inverse(self, y: Tensor) -> tuple[Tensor, Tensor]:
        """Data to flow input: y (B, C, H, W) -> v (B, C, H, W), log |dv/dy| (B,)."""
        if self.mode == "affine":
            log_det = -torch.log(self.scale).sum() * y.shape[2] * y.shape[3]
            return (y - self.centre) / self.scale, log_det.expand(y.shape[0])
        a = self.alpha
        s = a + (1 - 2 * a) * y
        v = torch.log(s) - torch.log1p(-s)
        log_det = (math.log(1 - 2 * a) - torch.log(s) - torch.log1p(-s)).flatten(1).sum(1)
        return v, log_det

    def forward(self, v: Tensor) -> tuple[Tensor, Tensor]:
        """Flow input to data: v (B, C, H, W) -> y, log |dy/dv| (B,)."""
        if self.mode == "affine":
            log_det = torch.log(self.scale).sum() * v.shape[2] * v.shape[3]
            return v * self.scale + self.centre, log_det.expand(v.shape[0])
        s = torch.sigmoid(v)
        y = (s - self.alpha) / (1 - 2 * self.alpha)
        log_det = (torch.log(s) + torch.log1p(-s) - math.log(1 - 2 * self.alpha)).flatten(1)
        return y, log_det.sum(1)


class FourierFeatures(nn.Module):
    """p (..., k) -> [p, sin(w_j p), cos(w_j p)] (..., k (1 + 2 J)), w_j = 2^j pi / 4, j < J.

    The positional encoding of NeRF (Mildenhall et al. 2020; Tancik et al. 2020): an MLP of a
    low-dimensional input is biased towards smooth functions, so on p alone it blurs a thin,
    moving object such as CartPole's pole; sines of growing frequency let it draw sharp edges.
    """

    freqs: Tensor

    def __init__(self, n_freqs: int) -> None:
        super().__init__()
        self.register_buffer(
            "freqs", (2.0 ** torch.arange(n_freqs)) * math.pi / 4, persistent=False
        )

    def forward(self, p: Tensor) -> Tensor:
        arg = (p[..., :, None] * self.freqs).flatten(-2)
        return torch.cat([p, torch.sin(arg), torch.cos(arg)], -1)


class StateGaussianBase(nf.distributions.BaseDistribution):
    """N(mu_phi(x), diag sigma^2) over the flattened flow output (D numbers).

    Arguments:
        latent_dim: d. n_dims: D. hidden: decoder widths (an MLP d -> hidden... -> D).
        sigma: "diag" (learned per dimension), "scalar" (one learned) or "fixed".
        sigma_init: initial (or fixed) sigma. sigma_floor: sigma = floor + softplus(raw).
        position_dim: k, or None. With k, mu_phi sees only a learned linear map of the state,
            p = W x + b (k numbers, the "positions" of a second-order state; W starts at
            [I 0]): decoder = Linear(d, k) then the MLP k -> hidden... -> D.
        fourier: J > 0 puts `FourierFeatures(J)` before the MLP (on p, or on x without
            `position_dim`).
        position_noise: with `position_dim`, an errors-in-variables base: the flow output is
            mu_phi(p + delta) + eps with delta ~ N(0, S) (S = L L^T, k x k, learned; it starts
            at 0, the plain base), linearized at p, so that

                z ~ N(mu(p), diag sigma^2 + J S J^T),   J = d mu / d p (D, k) at p.

            A mu_phi that draws the pole a little off (an error shared by all the pole's pixels)
            then costs what a position error of covariance S costs, not what that many
            independent pixel errors would: the precision the likelihood claims about p is
            bounded by S^-1. It stays a normalized density of z for every state.
    """

    def __init__(
        self,
        latent_dim: int,
        n_dims: int,
        *,
        hidden: tuple[int, ...] = (128, 256),
        sigma: str = "diag",
        sigma_init: float = 0.5,
        sigma_floor: float = 0.01,
        position_dim: int | None = None,
        fourier: int = 0,
        position_noise: bool = False,
    ) -> None:
        super().__init__()
        if position_noise and position_dim is None:
            raise ValueError("position_noise needs position_dim")
        if sigma not in SIGMA_MODES or sigma_init <= sigma_floor:
            raise ValueError(f"sigma must be in {SIGMA_MODES} and sigma_init > sigma_floor")
        layers: list[nn.Module] = []
        width = latent_dim
        if position_dim is not None:
            if not 1 <= position_dim <= latent_dim:
                raise ValueError(f"position_dim must be in [1, {latent_dim}], got {position_dim}")
            position = nn.Linear(latent_dim, position_dim)
            with torch.no_grad():
                position.weight.copy_(torch.eye(position_dim, latent_dim))
                position.bias.zero_()
            layers.append(position)
            width = position_dim
        if fourier > 0:
            layers.append(FourierFeatures(fourier))
            width *= 1 + 2 * fourier
        for h in hidden:
            layers += [nn.Linear(width, h), nn.SiLU()]
            width = h
        self.decoder = nn.Sequential(*layers, nn.Linear(width, n_dims))
        self.n_dims, self.sigma_mode, self.sigma_floor = n_dims, sigma, float(sigma_floor)
        raw = math.log(math.expm1(sigma_init - sigma_floor))
        shape = (n_dims,) if sigma == "diag" else (1,)
        self.sigma_raw = nn.Parameter(torch.full(shape, raw), requires_grad=sigma != "fixed")
        self.position_noise = position_noise
        if position_noise:
            assert position_dim is not None
            self.position_chol = nn.Parameter(torch.zeros(position_dim, position_dim))

    @torch.no_grad()
    def initialize(self, z: Tensor) -> None:
        """Start at the independent-Gaussian fit of z (B, D): mean bias, per-dim (or mean) sigma.

        The decoder's last layer weights are shrunk 100x, so mu_phi(x) = mean of z at first.
        """
        last = self.decoder[-1]
        assert isinstance(last, nn.Linear)
        last.weight.mul_(0.01)
        last.bias.copy_(z.mean(0))
        self.set_sigma(z.std(0))

    @torch.no_grad()
    def set_sigma(self, std: Tensor) -> None:
        """Set sigma (above its floor) to `std` (D,) per dimension, or to its mean for a scalar
        sigma; a fixed sigma stays."""
        if self.sigma_mode == "fixed":
            return
        std = std if self.sigma_mode == "diag" else std.mean().reshape(1)
        excess = (std - self.sigma_floor).clamp_min(1e-3)
        self.sigma_raw.copy_(excess + torch.log(-torch.expm1(-excess)))

    def sigma(self) -> Tensor:
        """Base standard deviations, (D,) or (1,)."""
        return self.sigma_floor + nn.functional.softplus(self.sigma_raw)

    def position_cov(self) -> Tensor:
        """S (k, k), the covariance of the position error (`position_noise`)."""
        chol = torch.tril(self.position_chol)
        return chol @ chol.T

    def hidden_and_jacobian(self, p: Tensor) -> tuple[Tensor, Tensor]:
        """mu_phi's last hidden layer as a function of the position, and its exact Jacobian by
        forward-mode differentiation through the layers (mu = last(hidden), so d mu / d p =
        last.weight @ that Jacobian): one pass for the value and one matrix product per layer
        for the k tangents, about 3/5 of the work of central differences.

        Arguments:
            p: (..., k) positions (the output of the input map `decoder[0]`).

        Returns:
            (hidden (..., H), its Jacobian (..., H, k)).
        """
        k = p.shape[-1]
        v = p
        tan = torch.eye(k, device=p.device, dtype=p.dtype).expand(*p.shape[:-1], k, k)
        for layer in list(self.decoder.children())[1:-1]:  # tan: (..., k directions, width)
            if isinstance(layer, nn.Linear):
                v, tan = layer(v), tan @ layer.weight.T
            elif isinstance(layer, nn.SiLU):
                sig = torch.sigmoid(v)
                tan = tan * (sig * (1 + v * (1 - sig)))[..., None, :]
                v = v * sig
            elif isinstance(layer, FourierFeatures):
                arg = (v[..., :, None] * layer.freqs).flatten(-2)  # (..., k * J)
                d_arg = (tan[..., :, :, None] * layer.freqs).flatten(-2)  # (..., k, k * J)
                tan = torch.cat(
                    [
                        tan,
                        torch.cos(arg)[..., None, :] * d_arg,
                        -torch.sin(arg)[..., None, :] * d_arg,
                    ],
                    -1,
                )
                v = layer(v)
            else:
                raise TypeError(f"hidden_and_jacobian: no tangent rule for {type(layer).__name__}")
        return v, tan.transpose(-1, -2)

    def mean_and_jacobian(self, p: Tensor) -> tuple[Tensor, Tensor]:
        """mu_phi as a function of the position, and its exact Jacobian (forward mode).

        Arguments:
            p: (..., k) positions (the output of the input map `decoder[0]`).

        Returns:
            (mu (..., D), J (..., D, k)).
        """
        hidden, jac = self.hidden_and_jacobian(p)
        last = self.decoder[-1]
        assert isinstance(last, nn.Linear)
        return last(hidden), last.weight @ jac

    def log_prob(self, z: Tensor, x: Tensor) -> Tensor:  # type: ignore[override]
        """log N(z; mu_phi(x), sigma^2 (+ J S J^T with `position_noise`)): z (N, D) once per
        frame, x (N, M, d) -> (N, M).

        With `position_noise` every quadratic form is taken in the space of mu_phi's last
        hidden layer (H numbers; mu = W h + b is linear in it), so no D-sized vector is formed
        per particle: with G = W^T diag(sigma^-2) W + eps I = L L^T (H, H) and
        h* = G^-1 W^T ((z - b) / sigma^2), once per frame in float64,

            |r|^2 = r*^2 + |L^T (h - h*)|^2 - eps |h|^2,   U^T r = -(L^T dh S^1/2)^T L^T (h - h*),

        with r*^2 = |(z - b) / sigma|^2 - h*^T G h* the residual at the frame's best hidden
        state: per particle only H x H products of small differences, in the model's dtype.
        """
        sigma = self.sigma()
        const = self.n_dims * _LOG2PI + 2.0 * torch.log(sigma).expand(self.n_dims).sum()
        if not self.position_noise:
            r = (z[:, None, :] - self.decoder(x)) / sigma
            return -0.5 * (r.square().sum(-1) + const)
        last = self.decoder[-1]
        assert isinstance(last, nn.Linear)
        hidden, dh = self.hidden_and_jacobian(self.decoder[0](x))  # (N, M, H), (N, M, H, k)
        n, m, width = hidden.shape
        k = dh.shape[-1]
        f64, dtype = torch.float64, hidden.dtype
        W, inv_var, L, eps = self._hidden_metric(last.weight, sigma)
        centred = z.to(f64) - last.bias.to(f64)  # (N, D)
        c = (centred * inv_var) @ W  # (N, H)
        best = torch.cholesky_solve(c.T, L).T  # (N, H): h* = G^-1 c
        r_best = (centred.square() * inv_var).sum(-1) - (c * best).sum(-1)  # (N,)
        L32 = L.to(dtype)
        v = ((hidden - best[:, None].to(dtype)).reshape(-1, width) @ L32).reshape(n, m, width)
        dl = dh @ torch.tril(self.position_chol)  # (N, M, H, k)
        a = (dl.transpose(-1, -2).reshape(-1, width) @ L32).reshape(n, m, k, width)
        r2 = (
            r_best[:, None].to(dtype) + v.square().sum(-1) - eps.to(dtype) * hidden.square().sum(-1)
        )
        ur = -(a @ v[..., None])  # (N, M, k, 1)
        g = torch.eye(k, device=a.device, dtype=dtype) + a @ a.transpose(-1, -2)
        # a non-finite particle (a proposal gone astray) gives a NaN log-density, not an error
        chol = torch.linalg.cholesky_ex(g.nan_to_num(nan=math.nan, posinf=math.nan))[0]
        # Woodbury and the determinant lemma on I + U^T U: only k x k systems
        quad = r2 - (ur * torch.cholesky_solve(ur, chol)).sum((-1, -2))
        log_det = 2.0 * torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1)
        return -0.5 * (quad + log_det + const)

    def _hidden_metric(self, weight: Tensor, sigma: Tensor) -> tuple[Tensor, ...]:
        """(W, sigma^-2 (D,), L (H, H), eps) in float64, G = W^T diag(sigma^-2) W + eps I = L L^T.

        It depends on the parameters only, so without autograd (filtering) it is kept until a
        parameter changes instead of recomputed every step (a 256 x 1024 x 256 float64 product
        and a Cholesky, which would dominate a one-trajectory online step).
        """
        key = tuple((t.data_ptr(), t._version) for t in (weight, self.sigma_raw))
        cached = getattr(self, "_metric_cache", None)
        if not torch.is_grad_enabled() and cached is not None and cached[0] == key:
            return cached[1]
        f64 = torch.float64
        W = weight.to(f64)
        inv_var = sigma.to(f64).expand(self.n_dims).square().reciprocal()
        G = W.T @ (inv_var[:, None] * W)  # (H, H)
        eps = 1e-9 * G.diagonal().mean().detach()
        G = G + eps * torch.eye(G.shape[0], dtype=f64, device=G.device)
        out = (W, inv_var, torch.linalg.cholesky(G), eps)
        self._metric_cache = None if torch.is_grad_enabled() else (key, out)
        return out

    def forward(self, x: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """Sample z ~ N(mu_phi(x), sigma^2 (+ J S J^T)): x (..., d) -> (..., D)."""
        if not self.position_noise:
            mu = self.decoder(x)
            eps = torch.randn(mu.shape, generator=generator, dtype=mu.dtype, device=mu.device)
            return mu + eps * self.sigma()
        mu, jac = self.mean_and_jacobian(self.decoder[0](x))
        k = jac.shape[-1]
        eps = torch.randn(mu.shape, generator=generator, dtype=mu.dtype, device=mu.device)
        delta = torch.randn(
            (*mu.shape[:-1], k, 1), generator=generator, dtype=mu.dtype, device=mu.device
        )
        return mu + eps * self.sigma() + (jac @ torch.tril(self.position_chol) @ delta)[..., 0]


class ImageFlow(nn.Module):
    """g_theta^-1 (pre-scaling + multiscale Glow) and the state-conditioned base.

    Arguments:
        image_shape: (C, H, W), H and W divisible by 2^levels.
        latent_dim: d. levels, blocks: multiscale levels and GlowBlocks per level.
        hidden_channels: width of the coupling networks. prescale, alpha: see `PreScale`.
        decoder_hidden, sigma, sigma_init, sigma_floor, position_dim, fourier, position_noise:
            see `StateGaussianBase`.
    """

    def __init__(
        self,
        image_shape: tuple[int, int, int],
        latent_dim: int,
        *,
        levels: int = 2,
        blocks: int = 2,
        hidden_channels: int = 32,
        prescale: str = "affine",
        alpha: float = 0.05,
        decoder_hidden: tuple[int, ...] = (128, 256),
        sigma: str = "diag",
        sigma_init: float = 0.5,
        sigma_floor: float = 0.01,
        position_dim: int | None = None,
        fourier: int = 0,
        position_noise: bool = False,
    ) -> None:
        super().__init__()
        c, h, w = image_shape
        if levels < 1 or h % 2**levels or w % 2**levels:
            raise ValueError(f"image {h}x{w} must be divisible by 2^levels = {2**levels}")
        self.image_shape, self.levels, self.active = (c, h, w), levels, True
        self.prescale = PreScale(c, prescale, alpha)
        self.squeeze = nf.flows.Squeeze()
        self.merge = nf.flows.Merge(mode="channel")
        self.blocks = nn.ModuleList()
        ch = c
        for level in range(levels):
            ch *= 4
            with warnings.catch_warnings():  # normflows' 1x1 conv init calls deprecated torch.lu
                warnings.filterwarnings("ignore", message=".*torch.lu is deprecated.*")
                self.blocks.append(
                    nn.ModuleList(
                        nf.flows.GlowBlock(ch, hidden_channels, scale=True, scale_map="exp")
                        for _ in range(blocks)
                    )
                )
            if level < levels - 1:
                ch //= 2
        self.n_dims = c * h * w
        self.base = StateGaussianBase(
            latent_dim,
            self.n_dims,
            hidden=decoder_hidden,
            sigma=sigma,
            sigma_init=sigma_init,
            sigma_floor=sigma_floor,
            position_dim=position_dim,
            fourier=fourier,
            position_noise=position_noise,
        )

    @torch.no_grad()
    def initialize(self, y: Tensor) -> None:
        """Data-dependent init on a real batch y (B, C, H, W) in [0, 1].

        Sets the pre-scaling, the actnorms (normflows' ActNorm initializes itself on its first
        batch; only when the blocks are active) and the base (`StateGaussianBase.initialize`).
        """
        self.prescale.initialize(y)
        z, _ = self.encode(y)
        self.base.initialize(z)

    @torch.no_grad()
    def reset_to_identity(self) -> None:
        """Make every Glow block an exact identity (and mark the actnorms initialized)."""
        for module in self.blocks.modules():
            if isinstance(module, nf.flows.ActNorm):
                module.s.zero_()
                module.t.zero_()
                module.data_dep_init_done.fill_(1.0)
            elif isinstance(module, nf.flows.Invertible1x1Conv):
                module.P.copy_(torch.eye(module.num_channels))
                module.sign_S.fill_(1.0)
                module.L.zero_()
                module.U.zero_()
                module.log_S.zero_()
            elif isinstance(module, nf.flows.AffineCouplingBlock):
                conv = [m for m in module.modules() if isinstance(m, nn.Conv2d)][-1]
                conv.weight.zero_()
                if conv.bias is not None:
                    conv.bias.zero_()

    def _level(self, level: int) -> list[Any]:
        """The Glow blocks of one level, in encoding order."""
        return list(self.blocks[level])  # type: ignore[call-overload]

    def encode(self, y: Tensor) -> tuple[Tensor, Tensor]:
        """g^-1: y (B, C, H, W) in [0, 1] -> z (B, D), log |det dz/dy| (B,)."""
        v, log_det = self.prescale.inverse(y)
        outs = []
        for level in range(self.levels):
            v, _ = self.squeeze.inverse(v)
            if self.active:
                for block in self._level(level):
                    v, ld = block.inverse(v)
                    log_det = log_det + ld
            if level < self.levels - 1:
                (v, out), _ = self.merge.inverse(v)
                outs.append(out.flatten(1))
        outs.append(v.flatten(1))
        return torch.cat(outs[::-1], 1), log_det

    def decode(self, z: Tensor) -> Tensor:
        """g: z (B, D) -> y (B, C, H, W), the inverse of `encode`."""
        c, h, w = self.image_shape
        shapes = []
        for level in range(self.levels):
            c, h, w = c * 4, h // 2, w // 2
            shapes.append((c if level == self.levels - 1 else c // 2, h, w))
            c = c // 2 if level < self.levels - 1 else c
        sizes = [math.prod(s) for s in shapes[::-1]]
        parts = list(torch.split(z, sizes, 1))
        v = parts[0].reshape(-1, *shapes[-1])
        for level in range(self.levels - 1, -1, -1):
            if level < self.levels - 1:
                out = parts[self.levels - 1 - level].reshape(-1, *shapes[level])
                v, _ = self.merge.forward([v, out])
            if self.active:
                for block in reversed(self._level(level)):
                    v, _ = block.forward(v)
            v, _ = self.squeeze.forward(v)
        y, _ = self.prescale.forward(v)
        return y

    def log_prob(self, y: Tensor, x: Tensor, beta: float = 1.0) -> Tensor:
        """log p(y | x) in nats on [0, 1]^D: y (N, C, H, W), x (N, M, d) -> (N, M).

        ``beta`` tempers the Gaussian term (training only; 1 is the model density).
        """
        z, log_det = self.encode(y)
        return beta * self.base.log_prob(z, x) + log_det[:, None]

    def sample(self, x: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """Draw y ~ p(y | x): x (B, d) -> (B, C, H, W) (not clipped to [0, 1])."""
        return self.decode(self.base(x, generator))
