"""SINDy autoencoder: training on a pixel embedding of a known system, checkpoints, estimator."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from latentbench.data import SplitData
from latentbench.errors import UsageError
from latentbench.methods.sindy_ae.config import SindyAEConfig
from latentbench.methods.sindy_ae.estimator import SindyAEEstimator
from latentbench.methods.sindy_ae.train import encode_split, load_sindy_ae, train_sindy_ae

A_TRUE, B_TRUE, DT = -2.0, 1.5, 0.02


def blob_split(n_ep: int, steps: int, seed: int, size: int = 16) -> SplitData:
    """A blob at horizontal position p, p' = A p + B u (Euler, dt 0.02), drawn on size^2 px."""
    rng = np.random.default_rng(seed)
    cols = np.arange(size)
    rows = np.exp(-0.5 * ((cols - (size - 1) / 2) / 3) ** 2)
    imgs, us, ps = [], [], []
    for _ in range(n_ep):
        p, u = rng.uniform(-0.8, 0.8), rng.choice([-1.0, 1.0])
        for t in range(steps):
            u = -u if rng.random() < 0.08 else u
            ps.append(p)
            us.append(u if t < steps - 1 else 0.0)
            centre = (size - 1) / 2 + p * (size / 2 - 3)
            imgs.append(255 * np.outer(rows, np.exp(-0.5 * ((cols - centre) / 1.5) ** 2)))
            p = p + DT * (A_TRUE * p + B_TRUE * u)
    images = torch.from_numpy(np.stack(imgs).astype(np.uint8))[:, None]
    states = torch.tensor(np.stack([ps, np.zeros(len(ps)), ps, np.zeros(len(ps))], 1))
    return SplitData(
        images,
        torch.tensor(us, dtype=torch.float32)[:, None],
        torch.full((n_ep,), steps),
        states,
        name="blob",
    )


BLOB_CFG = SindyAEConfig(
    latent_dim=1,
    frames=1,
    poly_order=1,
    include_sine=False,
    width=8,
    window=8,
    batch_size=16,
    epochs=30,
    lr=1e-3,
    threshold=0.5,
    threshold_start=15,
    threshold_every=5,
    refine_epochs=5,
    refit_threshold=0.5,
)


@pytest.fixture(scope="module")
def blob() -> tuple[SplitData, SplitData]:
    return blob_split(20, 50, 0), blob_split(3, 50, 1)


@pytest.fixture(scope="module")
def trained(blob):
    torch.set_num_threads(1)
    train, val = blob
    return train_sindy_ae(
        train,
        val,
        BLOB_CFG,
        dataset_checksum="abc",
        out=None,
        resume=False,
        device="cpu",
        progress=False,
    )


def test_recovers_active_terms_and_signs(trained, blob):
    lib_names = trained.model.library.names
    xi = trained.model.refit.coefficients.detach().numpy()[:, 0]
    # z = s p + c: z' = A z + s B u - A c; the constant is there exactly when c != 0.
    z = torch.cat(encode_split(trained.model, blob[0]))[:, 0].numpy()
    s, c = np.polyfit(blob[0].states[:, 0].numpy(), z, 1)
    active = {lib_names[i] for i in np.flatnonzero(xi)} - {"1"}
    assert active == {"z0", "1 u0"}, trained.model.refit.equations()
    assert xi[lib_names.index("z0")] == pytest.approx(A_TRUE, rel=0.15)
    assert xi[lib_names.index("1 u0")] / s == pytest.approx(B_TRUE, rel=0.15)
    assert xi[lib_names.index("1")] == pytest.approx(-A_TRUE * c, abs=0.3)


def test_thresholding_removes_terms_and_refinement_keeps_mask(trained):
    hist = trained.history
    active = [h["active"] for h in hist]
    assert active[0] == trained.model.library.n_terms
    assert all(b <= a for a, b in zip(active, active[1:], strict=False))
    scheduled = [h["epoch"] for h in hist if "removed" in h]
    assert scheduled == [15, 20, 25]  # threshold_start 15, every 5, none in refinement
    refine = active[-BLOB_CFG.refine_epochs - 1 :]
    assert len(set(refine)) == 1  # the mask is fixed from the last threshold on
    xi, mask = trained.model.sindy.xi.detach(), trained.model.sindy.mask
    assert torch.all(xi[mask == 0] == 0) and all(h["l1"] == 0 for h in hist[-4:])


def test_checkpoint_round_trip_resume_and_tampering(tmp_path, blob):
    train, val = blob
    cfg = replace(BLOB_CFG, epochs=3, refine_epochs=1, threshold_start=2, threshold_every=2)
    path = tmp_path / "sindy.pt"
    res = train_sindy_ae(
        train,
        val,
        cfg,
        dataset_checksum="abc",
        out=path,
        resume=False,
        device="cpu",
        progress=False,
    )
    model, ckpt = load_sindy_ae(path)
    state = ckpt.state
    assert model.cfg == cfg and state["done"] and ckpt.dataset_checksum == "abc"
    obs = train.episode(0)
    x = obs.float_images()
    torch.testing.assert_close(model.ae.encode(x), res.model.ae.encode(x), rtol=0, atol=0)
    torch.testing.assert_close(model.refit.xi, res.model.refit.xi, rtol=0, atol=0)
    assert state["refit_equations"] == res.model.refit.equations()
    again = train_sindy_ae(
        train, val, cfg, dataset_checksum="abc", out=path, resume=True, device="cpu", progress=False
    )
    assert again.history == res.history  # finished: nothing re-trained
    with pytest.raises(UsageError, match="another dataset"):
        train_sindy_ae(
            train,
            val,
            cfg,
            dataset_checksum="xyz",
            out=path,
            resume=True,
            device="cpu",
            progress=False,
        )
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    path.write_bytes(bytes(raw))
    with pytest.raises(UsageError):
        load_sindy_ae(path)


def test_estimator_fit_filter_shapes(blob):
    train, val = blob
    est = SindyAEEstimator(
        latent_dim=2,
        frames=2,
        epochs=2,
        refine_epochs=1,
        threshold_start=1,
        threshold_every=1,
        width=8,
        window=4,
        smooth=0.5,
    )
    est.fit(train, val, seed=0, device="cpu")
    obs = train.segments(20).without_states()
    out = est.filter(obs, seed=0)
    n = obs.n_traj
    out.validate(n, 20)
    assert out.means.shape == (n, 20, 2)
    assert out.log_evidence is None and out.covariances is None and out.particles is None
    assert out.predict is not None and out.predict(5).shape == (n, 15, 2)
    torch.testing.assert_close(out.predict(0), out.means)
    dyn = est.model.refit
    torch.testing.assert_close(out.predict(1), dyn.step(out.means[:, :-1], obs.controls[:, :-1]))
    raw = est.model.ae.encode(obs.float_images())
    torch.testing.assert_close(out.means[:, 0], raw[:, 0])
    expect1 = 0.5 * raw[:, 1] + 0.5 * dyn.step(raw[:, 0], obs.controls[:, 0])
    torch.testing.assert_close(out.means[:, 1], expect1)
    a, b = est.dynamics_matrices()
    lin = dyn.coefficients.detach().double().numpy()
    names = dyn.library.names
    rows = [names.index(f"z{i}") for i in range(2)]
    np.testing.assert_allclose(a, np.eye(2) + DT * lin[rows].T, atol=1e-12)
    np.testing.assert_allclose(b[:, 0], DT * lin[names.index("1 u0")], atol=1e-12)
    cols = est.extra_columns()
    assert cols["sindy_active_terms"] == dyn.n_active
    assert cols["sindy_equations"].startswith("(z0)' =")


def test_estimator_rejects_bad_params():
    with pytest.raises(UsageError):
        SindyAEEstimator(smooth=1.0)
    with pytest.raises(UsageError):
        SindyAEEstimator(frames=3)
    assert SindyAEEstimator().skip({"image_size": 30}) is not None
