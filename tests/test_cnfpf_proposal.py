"""Tests of latentbench.methods.cnfpf.proposal: the conditional vector flows, the flow proposal
and the flow transition, against exact references (autograd Jacobians, quadrature, the Kalman
filter)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from filterpy.kalman import KalmanFilter
from torch import nn

from latentbench.filtering import GaussianInitial, LinearGaussianTransition, particle_filter
from latentbench.methods.cnfpf.proposal import ConditionalVectorFlow, FlowDynamics, FlowProposal
from latentbench.models.dynamics import LinearDynamics

torch.set_num_threads(1)


def _randomize(module: nn.Module, seed: int, scale: float = 0.3) -> None:
    """Overwrite every parameter with N(0, scale^2) noise (a non-identity flow)."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(scale * torch.randn(p.shape, generator=gen, dtype=p.dtype))


@pytest.mark.parametrize("layers", [0, 3])
@pytest.mark.parametrize("centred", [False, True])
def test_flow_inverts_and_log_det_matches_the_jacobian(layers: int, centred: bool) -> None:
    flow = ConditionalVectorFlow(4, 3, layers=layers, hidden=16).double()
    _randomize(flow, 0, 0.5)
    gen = torch.Generator().manual_seed(1)
    z = torch.randn(6, 4, generator=gen, dtype=torch.float64)
    ctx = torch.randn(6, 3, generator=gen, dtype=torch.float64)
    cen = torch.randn(6, 4, generator=gen, dtype=torch.float64) if centred else None
    x, log_det = flow(z, ctx, cen)
    assert not torch.allclose(x, z, atol=1e-3)  # a real transformation
    back, inv_log_det = flow.inverse(x, ctx, cen)
    torch.testing.assert_close(back, z, atol=1e-9, rtol=1e-9)
    torch.testing.assert_close(inv_log_det, -log_det, atol=1e-10, rtol=0)
    for i in range(6):
        c = None if cen is None else cen[i : i + 1]
        jac = torch.autograd.functional.jacobian(
            lambda v, i=i, c=c: flow(v[None], ctx[i : i + 1], c)[0][0], z[i]
        )
        torch.testing.assert_close(log_det[i], torch.linalg.slogdet(jac)[1], atol=1e-8, rtol=0)


def test_flow_starts_and_resets_to_the_exact_identity() -> None:
    flow = ConditionalVectorFlow(4, 5, layers=4)
    z, ctx = torch.randn(7, 3, 4), torch.randn(7, 3, 5)
    x, log_det = flow(z, ctx)
    assert torch.equal(x, z) and torch.equal(log_det, torch.zeros(7, 3))
    _randomize(flow, 2)
    assert not torch.equal(flow(z, ctx)[0], z)
    flow.reset_to_identity()
    assert torch.equal(flow(z, ctx)[0], z)


def test_flow_transition_density_is_normalized_and_consistent() -> None:
    torch.manual_seed(3)
    lin = LinearDynamics(1, 1, q_init=0.3).double()
    dyn = FlowDynamics(1, 1, layers=2, hidden=8).double()
    _randomize(dyn, 4, 0.8)
    gen = torch.Generator().manual_seed(5)
    trans = dyn.transition(lin, gen)
    x_prev, u = torch.tensor([[[0.4]]], dtype=torch.float64), torch.tensor([[1.0]])
    x, log_p = trans.sample_and_log_prob(x_prev.expand(1, 50, 1), u, 1)
    torch.testing.assert_close(log_p, trans.log_prob(x, x_prev.expand(1, 50, 1), u, 1))
    grid = torch.linspace(-40, 40, 160001, dtype=torch.float64)[None, :, None]
    dens = trans.log_prob(grid, x_prev.expand(1, grid.shape[1], 1), u, 1).exp()
    mass = torch.trapezoid(dens[0], grid[0, :, 0]).item()
    assert abs(mass - 1.0) < 1e-6, mass
    # the flow is not the identity: its density differs from the linear-Gaussian one
    lin_dens = lin.transition().log_prob(grid, x_prev.expand(1, grid.shape[1], 1), u, 1).exp()
    assert (dens - lin_dens).abs().max() > 0.05


# ------------------------------------------------- optimal proposal vs the exact Kalman filter

A = np.array([[0.9, 0.2], [-0.1, 0.8]])
B = np.array([[0.3], [0.1]])
Q, R = np.array([0.4, 0.2]), np.array([0.1, 0.05])  # diagonals; H = I
MU0, S0 = np.array([0.5, -0.2]), np.array([1.0, 0.5])


def _simulate(t_len: int, seed: int) -> tuple[np.ndarray, np.ndarray, float]:
    """One trajectory: ys (T, 2), controls (T, 1), and the exact log evidence (filterpy)."""
    rng = np.random.default_rng(seed)
    u = rng.choice([-1.0, 1.0], size=(t_len, 1))
    x = MU0 + np.sqrt(S0) * rng.standard_normal(2)
    ys = []
    for t in range(t_len):
        if t > 0:
            x = A @ x + B @ u[t - 1] + np.sqrt(Q) * rng.standard_normal(2)
        ys.append(x + np.sqrt(R) * rng.standard_normal(2))
    kf = KalmanFilter(dim_x=2, dim_z=2, dim_u=1)
    kf.x, kf.P, kf.F, kf.B = MU0.copy(), np.diag(S0), A, B
    kf.Q, kf.H, kf.R = np.diag(Q), np.eye(2), np.diag(R)
    log_z = 0.0
    for t in range(t_len):
        if t > 0:
            kf.predict(u=u[t - 1])
        kf.update(ys[t])
        log_z += kf.log_likelihood
    return np.array(ys), u, log_z


class _AffineNet(nn.Module):
    """A conditioner whose (s, t) are affine in its input: it undoes the layer's tanh bounds."""

    def __init__(self, lin: nn.Linear, bound: float) -> None:
        super().__init__()
        self.lin, self.bound = lin, bound

    def forward(self, v: torch.Tensor) -> torch.Tensor:
        s, t = self.lin(v).chunk(2, -1)
        assert t.abs().max() < 0.99 * self.bound
        return self.bound * torch.atanh(torch.cat([s, t], -1) / self.bound)


def _set_affine(
    flow: ConditionalVectorFlow, scale: np.ndarray, w: np.ndarray, b: np.ndarray
) -> None:
    """Make a layers=0 flow the map x = c + scale (x~ - c) + w @ ctx + b (c: the centre)."""
    layer = flow.layers[0]
    d, k = len(scale), w.shape[1]
    lin = nn.Linear(d + k, 2 * d).double()
    with torch.no_grad():
        lin.weight.zero_()
        lin.weight[d:, d:] = torch.from_numpy(w)
        lin.bias.copy_(torch.from_numpy(np.r_[np.log(scale), b]))
    layer.net = _AffineNet(lin, layer.bound)


def _optimal_proposal(inflate: float = 1.0, defensive: float = 0.0) -> FlowProposal:
    """The FlowProposal whose flows are the exact optimal proposal p(x_t | x_{t-1}, u, y_t).

    The step flow's context is [y_t, x_{t-1}, u_{t-1}, mu] (the embedding replaced by y itself;
    mu = A x_{t-1} + B u_{t-1}, also the centre): x = mu + k (x~ - mu) + (m - mu) with the
    posterior mean m = s (mu / Q + y / R), s = (1/Q + 1/R)^-1 and k = sqrt(s / Q).
    ``inflate`` multiplies k (a valid but suboptimal proposal); ``defensive`` mixes in the prior.
    """
    prop = FlowProposal((1, 8, 8), 2, 1, embed_dim=2, layers=0, defensive=defensive).double()
    s = 1.0 / (1.0 / Q + 1.0 / R)
    zero = np.zeros((2, 3))
    w = np.c_[np.diag(s / R), zero, np.diag(s / Q - 1.0)]
    _set_affine(prop.step_flow, np.sqrt(s / Q) * inflate, w, np.zeros(2))
    s0 = 1.0 / (1.0 / S0 + 1.0 / R)
    _set_affine(prop.init_flow, np.sqrt(s0 / S0) * inflate, np.diag(s0 / R), (s0 / S0 - 1) * MU0)
    return prop


def _log_evidence(prop: FlowProposal | None, ys: np.ndarray, u: np.ndarray, reps: int, m: int,
                  seed: int) -> torch.Tensor:  # fmt: skip
    """log Z of `reps` independent filters of the same trajectory: (reps,)."""
    gen = torch.Generator().manual_seed(seed)
    t64 = lambda a: torch.as_tensor(a, dtype=torch.float64)  # noqa: E731
    trans = LinearGaussianTransition(t64(A), t64(B), t64(np.diag(Q)), generator=gen)
    init = GaussianInitial(t64(MU0), t64(np.diag(S0)), generator=gen)
    y = t64(ys)[None].expand(reps, -1, -1)
    chol = t64(np.sqrt(R))

    def log_lik(x: torch.Tensor, t: int) -> torch.Tensor:
        r = (y[:, t, None] - x) / chol
        return -0.5 * (r.square() + 2 * chol.log() + math.log(2 * math.pi)).sum(-1)

    step = first = None
    if prop is not None:
        step, first = prop.filtering(
            y, trans, init, centre=trans.mean, initial_centre=init.mean, generator=gen
        )
    res = particle_filter(log_likelihood=log_lik, transition=trans, initial=init,
                          controls=t64(u)[None].expand(reps, -1, -1), n_steps=len(ys),
                          n_particles=m, proposal=step, initial_proposal=first,
                          generator=gen)  # fmt: skip
    return res.log_evidence


def _ratio_z(log_z: torch.Tensor, exact: float) -> float:
    """(mean of Z_pf / Z_exact - 1) / its standard error."""
    ratio = torch.exp(log_z - exact).numpy()
    return float((ratio.mean() - 1.0) / (ratio.std() / math.sqrt(len(ratio))))


def test_optimal_flow_proposal_is_unbiased_and_beats_bootstrap() -> None:
    ys, u, exact = _simulate(15, seed=0)
    reps, m = 2000, 8
    opt = _log_evidence(_optimal_proposal(), ys, u, reps, m, seed=1)
    boot = _log_evidence(None, ys, u, reps, m, seed=1)
    wide = _log_evidence(_optimal_proposal(inflate=1.5), ys, u, reps, m, seed=1)
    mixed = _log_evidence(_optimal_proposal(defensive=0.3), ys, u, reps, m, seed=1)
    # any valid proposal is unbiased: checks the log-dets and the mixture density
    for log_z in (opt, wide, mixed):
        assert abs(_ratio_z(log_z, exact)) < 4.0
    assert opt.var() < 0.2 * boot.var(), (opt.var(), boot.var())
    assert opt.var() < wide.var() < boot.var()
    assert opt.var() < mixed.var() < boot.var()


def test_ignoring_the_log_det_biases_the_evidence(monkeypatch: pytest.MonkeyPatch) -> None:
    ys, u, exact = _simulate(15, seed=0)
    original = ConditionalVectorFlow.forward

    def no_log_det(self: ConditionalVectorFlow, *args: torch.Tensor) -> tuple:
        x, log_det = original(self, *args)
        return x, torch.zeros_like(log_det)

    monkeypatch.setattr(ConditionalVectorFlow, "forward", no_log_det)
    bad = _log_evidence(_optimal_proposal(), ys, u, 2000, 8, seed=1)
    assert abs(_ratio_z(bad, exact)) > 4.0


@pytest.mark.parametrize("defensive", [0.0, 0.3])
def test_detached_draws_keep_the_same_density_and_give_the_score(defensive: float) -> None:
    """``detach``: the same particles and log q (recomputed through the inverse), no gradient
    through the particles, and the gradient of log q is the score at those fixed particles."""
    t64 = lambda a: torch.as_tensor(a, dtype=torch.float64)  # noqa: E731
    prop = FlowProposal((1, 8, 8), 2, 1, embed_dim=3, layers=2, hidden=8, defensive=defensive)
    prop = prop.double()
    _randomize(prop, 6, 0.3)
    feats = torch.randn(2, 4, 3, generator=torch.Generator().manual_seed(7), dtype=torch.float64)
    out = {}
    for detach in (False, True):
        gen = torch.Generator().manual_seed(8)
        trans = LinearGaussianTransition(t64(A), t64(B), t64(np.diag(Q)), generator=gen)
        init = GaussianInitial(t64(MU0), t64(np.diag(S0)), generator=gen)
        step, first = prop.filtering(
            feats, trans, init, centre=trans.mean, initial_centre=init.mean, generator=gen,
            detach=detach,
        )  # fmt: skip
        x0, lq0 = first.sample(2, 50)
        x1, lq1 = step.sample(x0, torch.ones(2, 1, dtype=torch.float64), 1)
        out[detach] = (x0, lq0, x1, lq1, step, first)
    for a, b in zip(out[False][:4], out[True][:4], strict=False):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9)
    x0, lq0, x1, lq1, step, first = out[True]
    assert not x0.requires_grad and not x1.requires_grad and lq1.requires_grad
    # the score: d log q / d theta at fixed x equals autograd of log_prob with x a constant
    params = list(prop.step_flow.parameters())
    got = torch.autograd.grad(lq1.sum(), params)
    u = torch.ones(2, 1, dtype=torch.float64)
    ref = torch.autograd.grad(step.log_prob(x1.clone(), x0, u, 1).sum(), params)
    for g, r in zip(got, ref, strict=True):
        torch.testing.assert_close(g, r)
    assert any(g.abs().max() > 1e-6 for g in got)


def test_a_frame_after_a_missing_one_is_embedded_without_a_difference() -> None:
    """The encoder sees frame t and y_t - y_{t-1}; a missing frame is a blank, so the next
    frame's difference would be the whole scene: it is zero there, as at t = 0, and the
    embedding of a fully observed sequence is the unmasked one."""
    prop = FlowProposal((1, 8, 8), 2, 1, embed_dim=3, layers=0)
    g = torch.Generator().manual_seed(3)
    v = torch.rand(2, 5, 1, 8, 8, generator=g)
    seen = torch.ones(2, 5, dtype=torch.bool)
    seen[0, 2] = False
    v[0, 2] = 0.0  # what the data layer leaves at a missing frame
    with torch.no_grad():
        plain, masked = prop.embed(v), prop.embed(v, seen)
        alone = prop.embed(v[:, 3:4])[:, 0]  # frame 3 as a first frame: no difference
    torch.testing.assert_close(masked[1], plain[1], rtol=0, atol=0)  # trajectory 1: no gap
    torch.testing.assert_close(masked[0, :2], plain[0, :2], rtol=0, atol=0)
    torch.testing.assert_close(masked[0, 3], alone[0], rtol=0, atol=0)
    assert not torch.allclose(plain[0, 3], alone[0])  # unmasked, the blank leaks in
    torch.testing.assert_close(masked[0, 4], plain[0, 4], rtol=0, atol=0)
    full = prop.embed(v, torch.ones(2, 5, dtype=torch.bool))
    torch.testing.assert_close(full, plain, rtol=0, atol=0)
