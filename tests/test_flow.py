"""Tests of the NFPF image flow: invertibility, exact log-determinant, a normalized density."""

from __future__ import annotations

import math

import pytest
import torch

from latentbench.dequant import dequantize
from latentbench.models.flow import ImageFlow


def _flow(prescale: str, shape: tuple[int, int, int] = (1, 4, 4), levels: int = 2) -> ImageFlow:
    torch.manual_seed(0)
    flow = ImageFlow(
        shape, 2, levels=levels, blocks=2, hidden_channels=8, prescale=prescale, decoder_hidden=(8,)
    ).double()
    y = torch.rand(16, *shape, dtype=torch.float64) * 0.9 + 0.05
    flow.initialize(y)
    with torch.no_grad():  # move every block away from the identity it starts at
        for p in flow.blocks.parameters():
            p.add_(0.2 * torch.randn_like(p))
    return flow


@pytest.mark.parametrize("prescale", ["affine", "logit"])
def test_invertible_and_log_det_matches_brute_force_jacobian(prescale: str) -> None:
    flow = _flow(prescale)
    y = torch.rand(4, 1, 4, 4, dtype=torch.float64) * 0.9 + 0.05
    z, log_det = flow.encode(y)
    assert z.shape == (4, 16)
    torch.testing.assert_close(flow.decode(z), y, atol=1e-10, rtol=0)
    for i in range(4):
        jac = torch.autograd.functional.jacobian(
            lambda v: flow.encode(v.reshape(1, 1, 4, 4))[0].reshape(-1), y[i].reshape(-1)
        )
        sign, expected = torch.linalg.slogdet(jac)
        assert sign != 0
        torch.testing.assert_close(log_det[i], expected, atol=1e-9, rtol=0)


def test_identity_flow_is_the_analytic_gaussian_on_prescaled_pixels() -> None:
    torch.manual_seed(1)
    flow = ImageFlow(
        (1, 8, 8), 3, levels=2, blocks=1, hidden_channels=8, decoder_hidden=(16,)
    ).double()
    y = torch.rand(5, 1, 8, 8, dtype=torch.float64)
    flow.initialize(y)
    flow.reset_to_identity()
    x = torch.randn(5, 7, 3, dtype=torch.float64)
    got = flow.log_prob(y, x)
    # the identity blocks equal the inactive flow: a permutation of the standardized pixels
    flow.active = False
    z_inactive, _ = flow.encode(y)
    flow.active = True
    z, log_det = flow.encode(y)
    torch.testing.assert_close(z, z_inactive, atol=1e-12, rtol=0)
    assert sorted(
        (y.flatten(1)[0] - flow.prescale.centre.flatten()) / flow.prescale.scale.flatten()
    ) == pytest.approx(sorted(z[0].tolist()), abs=1e-12)
    mu, sigma = flow.base.decoder(x), flow.base.sigma()
    gauss = torch.distributions.Normal(mu, sigma).log_prob(z[:, None, :]).sum(-1)
    expected = gauss - 64 * torch.log(flow.prescale.scale).sum()
    torch.testing.assert_close(got, expected, atol=1e-9, rtol=0)
    torch.testing.assert_close(
        log_det, torch.full((5,), -64 * math.log(flow.prescale.scale.item()), dtype=torch.float64)
    )


def test_observation_density_integrates_to_one() -> None:
    """Importance-sampling estimate of the integral of p(y | x) over R^4 (a 1x2x2 image)."""
    flow = _flow("affine", shape=(1, 2, 2), levels=1)
    x = torch.randn(1, 1, 2, dtype=torch.float64)
    gen = torch.Generator().manual_seed(3)
    with torch.no_grad():
        draws = flow.sample(x.expand(4000, 1, 2)[:, 0], gen).flatten(1)
        q = torch.distributions.MultivariateNormal(draws.mean(0), 4.0 * torch.cov(draws.T))
        ys = q.sample((200_000,))
        log_p = flow.log_prob(ys.reshape(-1, 1, 2, 2), x.expand(len(ys), 1, 2))[:, 0]
        ratio = torch.exp(log_p - q.log_prob(ys))
    integral, err = ratio.mean().item(), (ratio.std() / math.sqrt(len(ratio))).item()
    assert err < 0.01
    assert integral == pytest.approx(1.0, abs=4 * err)


def test_dequantize_maps_pixels_into_their_bins() -> None:
    images = torch.tensor([0, 17, 255], dtype=torch.uint8)
    y = dequantize(images.repeat(100), torch.Generator().manual_seed(0))
    assert torch.all(torch.floor(y * 256).to(torch.uint8) == images.repeat(100))


def test_position_input_and_fourier_features() -> None:
    """With position_dim, mu_phi depends on x only through W x + b (W starts at [I 0]);
    Fourier features are [p, sin(w p), cos(w p)] with w = 2^j pi / 4."""
    from latentbench.models.flow import FourierFeatures, StateGaussianBase

    base = StateGaussianBase(4, 16, hidden=(8,), position_dim=2, fourier=3)
    x = torch.randn(5, 4)
    moved = x.clone()
    moved[:, 2:] += 10.0  # the velocities
    torch.testing.assert_close(base.decoder(x), base.decoder(moved))
    assert not torch.allclose(base.decoder(x), base.decoder(x + torch.tensor([1.0, 0, 0, 0])))
    p = torch.tensor([[0.5, -1.0]])
    f = FourierFeatures(3)(p)
    w = torch.tensor([1.0, 2.0, 4.0]) * math.pi / 4
    want = torch.cat([p, torch.sin(p[0, 0] * w)[None], torch.sin(p[0, 1] * w)[None]], 1)
    torch.testing.assert_close(f[:, :8], want)
    torch.testing.assert_close(f[:, 8:11], torch.cos(p[0, 0] * w)[None])


@pytest.mark.parametrize("fourier", [0, 3])
def test_position_noise_base_is_the_full_gaussian_with_j_s_jt_added(fourier: int) -> None:
    """log_prob with position_noise equals the dense N(mu(p), diag sigma^2 + J S J^T), J the
    exact (autograd) Jacobian of mu_phi at each particle's p; S = 0 is the plain base; samples
    have that covariance."""
    from latentbench.models.flow import StateGaussianBase

    torch.manual_seed(1)
    kw = dict(hidden=(8,), position_dim=2, fourier=fourier)
    base = StateGaussianBase(4, 6, position_noise=True, **kw).double()
    plain = StateGaussianBase(4, 6, **kw).double()
    plain.load_state_dict({k: v for k, v in base.state_dict().items() if k != "position_chol"})
    with torch.no_grad():
        base.sigma_raw.copy_(torch.randn(6, dtype=torch.float64))
        plain.sigma_raw.copy_(base.sigma_raw)
    z, x = torch.randn(3, 6, dtype=torch.float64), torch.randn(3, 5, 4, dtype=torch.float64)
    torch.testing.assert_close(base.log_prob(z, x), plain.log_prob(z, x), rtol=0, atol=1e-12)
    with torch.no_grad():
        base.position_chol.copy_(torch.tensor([[0.4, 0.0], [-0.3, 0.2]], dtype=torch.float64))
    s = base.position_cov()
    mlp = base.decoder[1:]
    want = torch.empty(3, 5, dtype=torch.float64)
    for i in range(3):
        for m in range(5):
            p = base.decoder[0](x[i, m])
            jac = torch.autograd.functional.jacobian(mlp, p)  # (D, k)
            cov = torch.diag(base.sigma().square()) + jac @ s @ jac.T
            dist = torch.distributions.MultivariateNormal(mlp(p), covariance_matrix=cov)
            want[i, m] = dist.log_prob(z[i])
    got = base.log_prob(z, x)
    torch.testing.assert_close(got, want, rtol=0, atol=1e-9)  # exact Jacobian (forward mode)
    assert (got - plain.log_prob(z, x)).abs().min() > 1e-3  # S changes it
    # samples at one state: empirical covariance = diag sigma^2 + J S J^T
    gen = torch.Generator().manual_seed(0)
    draws = base(x[0, :1].expand(40000, 4), gen)
    p = base.decoder[0](x[0, 0])
    jac = torch.autograd.functional.jacobian(mlp, p)
    cov = (torch.diag(base.sigma().square()) + jac @ s @ jac.T).detach()
    emp = torch.cov(draws.detach().T)
    torch.testing.assert_close(emp, cov, rtol=0, atol=0.05 * float(cov.abs().max()))


def test_position_noise_metric_cache_follows_the_parameters() -> None:
    """Without autograd the hidden-space metric is reused across calls; an in-place change of
    mu_phi's last layer or of sigma (an optimizer step, a checkpoint load) invalidates it."""
    from latentbench.models.flow import StateGaussianBase

    torch.manual_seed(2)
    base = StateGaussianBase(4, 6, hidden=(8,), position_dim=2, position_noise=True).double()
    with torch.no_grad():
        base.position_chol.copy_(torch.tensor([[0.3, 0.0], [0.1, 0.2]], dtype=torch.float64))
    z, x = torch.randn(2, 6, dtype=torch.float64), torch.randn(2, 3, 4, dtype=torch.float64)
    with torch.no_grad():
        first = base.log_prob(z, x)
        torch.testing.assert_close(base.log_prob(z, x), first, rtol=0, atol=0)
        for param in (base.decoder[-1].weight, base.sigma_raw):
            param.add_(0.3)
            cached = base.log_prob(z, x)
            with torch.enable_grad():
                fresh = base.log_prob(z, x).detach()  # computed without the cache
            torch.testing.assert_close(cached, fresh, rtol=0, atol=1e-12)
            assert (cached - first).abs().max() > 1e-3
