"""SINDy autoencoder: training on frames of a known second-order system, equations, checkpoints,
the estimator."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from latentbench import metrics as M
from latentbench.datatypes import SplitData
from latentbench.errors import UsageError
from latentbench.methods.sindy_ae.config import SindyAEConfig
from latentbench.methods.sindy_ae.estimator import SindyAEEstimator
from latentbench.methods.sindy_ae.train import SindyAETrainer
from latentbench.training import load_with, train_with

SPRING, DAMPING, GAIN = -0.06, -0.1, 0.03  # per step^2 (dt = 1 step)


def dot1_split(n_ep: int, steps: int, seed: int, size: int = 16) -> SplitData:
    """A Gaussian dot at horizontal position p (5 px per unit), by explicit Euler:
    p' = p + v, v' = v + SPRING p + DAMPING v + GAIN u. States are (p, v, 0, 0)."""
    rng = np.random.default_rng(seed)
    grid = np.arange(size)
    imgs, us, states = [], [], []
    for _ in range(n_ep):
        p, v, u = rng.uniform(-0.5, 0.5), 0.0, rng.choice([-1.0, 1.0])
        for t in range(steps):
            u = -u if rng.random() < 0.15 else u
            states.append([p, v, 0.0, 0.0])
            us.append(u if t < steps - 1 else 0.0)
            cx, cy = (size - 1) / 2 + p * (size / 2 - 3), (size - 1) / 2
            d2 = (grid[None] - cx) ** 2 + (grid[:, None] - cy) ** 2
            imgs.append(255 * np.exp(-0.5 * d2 / 1.5**2))
            p, v = p + v, v + SPRING * p + DAMPING * v + GAIN * u
    return SplitData(
        torch.from_numpy(np.stack(imgs).astype(np.uint8))[:, None],
        torch.tensor(us, dtype=torch.float32)[:, None],
        torch.full((n_ep,), steps),
        torch.tensor(states),
        name="dot1",
    )


DOT_CFG = SindyAEConfig(
    code_dim=1,
    enc_width=8,
    dec_channels=16,
    dec_layers=2,
    batch=32,
    epochs=15,
    lr=3e-3,
    em_iters=40,
    dt=1.0,
    threshold=0.01,
    threshold_start=20,
    # the blurred dot's codes have errors that are smooth in the state and read as motion under a
    # lower floor (velocity R^2 0.70 at 1e-4); CartPole's codes support 1e-6 (docs/sindy_ae.md)
    r_floor=1e-2,
)


@pytest.fixture(scope="module")
def dots() -> tuple[SplitData, SplitData, SplitData]:
    return dot1_split(20, 60, 0), dot1_split(3, 60, 1), dot1_split(6, 60, 2)


@pytest.fixture(scope="module")
def trained(dots, tmp_path_factory):
    torch.set_num_threads(1)
    path = tmp_path_factory.mktemp("sindy") / "sindy-ae.pt"
    trainer = train_with(
        SindyAETrainer, dots[0].without_states(), dots[1], DOT_CFG, out=path, dataset_checksum="abc"
    )
    return trainer, path


def test_recovers_the_active_terms_and_their_values(trained, dots) -> None:
    trainer, _ = trained
    model = trainer.model
    xi, mask = model.xi.numpy()[:, 0], model.mask.numpy()[:, 0]
    # terms [1, z0, z0', u]: the constant is gone, the rest active. Spring and damping do not
    # depend on the code's scale or sign; the gain does (z = s p + c), so compare its sign
    # with the slope s of the codes on the true position
    assert mask.tolist() == [False, True, True, True], trainer.summary()
    assert xi[1] == pytest.approx(SPRING, rel=0.3) and xi[2] == pytest.approx(DAMPING, rel=0.3)
    est = SindyAEEstimator()
    est.model = model
    train = dots[0]
    codes = est.encode(train.segments(60).without_states())[..., 0].ravel()
    slope = np.polyfit(train.states[:, 0].numpy(), codes, 1)[0]
    assert xi[3] == pytest.approx(GAIN * slope, rel=0.3), (xi, slope)
    assert "(z0)'' =" in trainer.summary() and "3 active terms" in trainer.summary()
    hist = np.array(trainer.em_history)
    before = hist[: DOT_CFG.threshold_start + 1]  # EM with all terms: never lowers it
    assert np.all(np.diff(before) >= -1e-7 * np.abs(before[1:]))


def test_kalman_latent_recovers_position_and_velocity(trained, dots) -> None:
    trainer, _ = trained
    train, _, test = dots
    est = SindyAEEstimator()
    est.model = trainer.model
    seg_a, seg_b = train.segments(60), test.segments(60)
    out_a, out_b = (est.filter(s.without_states(), seed=0) for s in (seg_a, seg_b))
    mask_a, mask_b = (M.burn_in_mask(s.n_traj, 60, 5) for s in (seg_a, seg_b))
    probe = M.fit_probe(out_a.means.numpy()[mask_a], seg_a.states.numpy()[mask_a][:, :2])
    pred = probe.apply(out_b.means.numpy())[mask_b]
    r2 = M.r2_per_dim(pred, seg_b.states.numpy()[mask_b][:, :2])
    assert r2.min() >= 0.9, r2
    n = seg_b.n_traj
    assert out_b.covariances.shape == (n, 60, 2, 2) and out_b.log_evidence is None
    torch.testing.assert_close(out_b.predict(0), out_b.means)
    # predict steps the sparse model: z + dt z', z' + dt Theta Xi
    a, b = est.dynamics_matrices()
    params = trainer.model.lgssm()
    one = out_b.means[:, :-1].numpy() @ a.T + seg_b.controls[:, :-1].numpy() @ b.T
    np.testing.assert_allclose(out_b.predict(1).numpy(), one + params.drift, atol=1e-12)
    xi = trainer.model.xi.numpy()[:, 0]
    np.testing.assert_allclose(a, [[1, 1], [xi[1], 1 + xi[2]]], atol=1e-12)
    cols = est.extra_columns()
    assert cols["sindy_active_terms"] == 3 and cols["sindy_equations"].startswith("(z0)'' =")


def test_checkpoint_round_trip_and_joint_finetuning(trained, dots, tmp_path) -> None:
    trainer, path = trained
    model, ckpt = load_with(SindyAETrainer, path)
    assert ckpt.kind == "sindy-ae" and ckpt.dataset_checksum == "abc"
    assert model.equations() == trainer.model.equations()
    torch.testing.assert_close(model.mask, trainer.model.mask, rtol=0, atol=0)
    obs = dots[2].segments(30).without_states()
    est_a, est_b = SindyAEEstimator(), SindyAEEstimator()
    est_a.model = trainer.model
    est_b.load_checkpoint(path, device="cpu")
    torch.testing.assert_close(est_b.filter(obs, seed=0).means, est_a.filter(obs, seed=0).means)
    # the joint epochs score windows with the sparse model's Kalman likelihood
    cfg = replace(DOT_CFG, epochs=3, finetune_epochs=1, window=8, em_iters=5)
    joint = train_with(SindyAETrainer, dots[0].without_states(), dots[1].without_states(), cfg)
    assert "kf_nll" in joint.history[-1] and joint.model.ssm_fitted


def test_bad_settings_are_usage_errors() -> None:
    for bad in ({"threshold": -1.0}, {"dt": 0.0}, {"threshold_start": -1}, {"code_dim": 0}):
        with pytest.raises(UsageError, match="sindy-ae"):
            SindyAEEstimator(**bad)
    assert SindyAEEstimator().skip({"image_size": 4}) is not None


def test_online_filter_equals_filter(trained, dots) -> None:
    from latentbench.online import step_through

    est = SindyAEEstimator()
    est.model = trained[0].model
    obs = dots[2].segments(30).without_states()
    online = est.online(5)
    one = type(obs)(obs.images[:1], obs.controls[:1])
    want = est.filter(one, seed=5).means[0]
    # a conv encoder rounds a prefix batch differently from the whole trajectory (~1e-6)
    torch.testing.assert_close(step_through(online, one).to(want.dtype), want, rtol=0, atol=1e-5)


def test_in_a_compare_it_trains_through_the_model_folder(dots, tmp_path) -> None:
    """In a compare (`cache_dir` set) SINDy-AE trains through the compare's model folder, which
    checkpoints it after every epoch (so `--resume` after a killed compare continues it), and
    the model is bit for bit the one training outside a compare gives."""
    from dataclasses import asdict

    params = {k: v for k, v in asdict(replace(DOT_CFG, epochs=2)).items() if k != "seed"}
    alone, cached = SindyAEEstimator(**params), SindyAEEstimator(**params)
    cached.cache_dir = tmp_path / "cache"
    for est in (alone, cached):
        est.fit(dots[0], dots[1], seed=3, device="cpu")
    assert len(list((tmp_path / "cache").glob("*.json"))) == 1  # the finished model's record
    a, c = alone.model.state_dict(), cached.model.state_dict()
    assert a.keys() == c.keys() and all(torch.equal(a[k], c[k]) for k in a)
