"""ae-kf: the broadcast decoder, training on frames of a moving dot, EM, filter, checkpoints."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from conftest import dot_split, with_gaps
from latentbench import kalman
from latentbench import metrics as M
from latentbench.datatypes import SplitData
from latentbench.errors import UsageError
from latentbench.methods.ae_kf.autoencoder import (
    W_KF,
    W_NORM,
    AutoencoderTrainer,
    _nested_mask,
    _recon_loss,
    whitening_basis,
)
from latentbench.methods.ae_kf.config import AEKFConfig
from latentbench.methods.ae_kf.estimator import AEKFEstimator
from latentbench.methods.ae_kf.model import AEKF, encode_split
from latentbench.methods.ae_kf.ssm import (
    KFTerms,
    code_nll,
    fit_code_ssm,
    init_code_ssm,
    window_prior,
)
from latentbench.methods.ae_kf.train import AEKFTrainer
from latentbench.models.broadcast import SpatialBroadcastDecoder
from latentbench.runner import checkpoint_params
from latentbench.training import load_with, train_with

# q_floor 0: the dot's tests check the model as EM fits it (the default floor, 1e-4, is sized
# for CartPole's codes: docs/ae_kf.md; test_the_q_floor_changes_the_final_model_only tests it)
DOT_CFG = AEKFConfig(
    enc_width=8,
    dec_channels=16,
    dec_layers=2,
    batch=32,
    epochs=15,
    lr=3e-3,
    em_iters=40,
    q_floor=0.0,
)


@pytest.fixture(scope="module")
def dots() -> tuple[SplitData, SplitData, SplitData]:
    return dot_split(20, 60, 0), dot_split(3, 60, 1), dot_split(6, 60, 2)


@pytest.fixture(scope="module")
def trained(dots, tmp_path_factory):
    torch.set_num_threads(1)
    path = tmp_path_factory.mktemp("aekf") / "ae-kf.pt"
    trainer = train_with(
        AEKFTrainer,
        dots[0].without_states(),
        dots[1].without_states(),
        DOT_CFG,
        out=path,
        dataset_checksum="abc",
    )
    return trainer, path


def _estimator(trainer) -> AEKFEstimator:
    est = AEKFEstimator()
    est.model = trainer.model
    return est


def test_broadcast_decoder_shapes_and_coordinates() -> None:
    torch.manual_seed(0)
    dec = SpatialBroadcastDecoder(3, (2, 8, 12), channels=4, layers=2)
    assert dec(torch.zeros(5, 7, 3)).shape == (5, 7, 2, 8, 12)
    img = dec(torch.zeros(1, 3))[0, 0]
    assert img.std() > 0  # the coordinate channels make a constant code draw a non-flat image
    with pytest.raises(UsageError, match="codes must be"):
        dec(torch.zeros(4, 2))
    with pytest.raises(UsageError):
        SpatialBroadcastDecoder(0, (1, 8, 8))


def test_codes_recover_the_position(trained, dots) -> None:
    trainer, _ = trained
    train, _, test = dots
    codes = np.concatenate(encode_split(trainer.model, train))
    np.testing.assert_allclose(codes.mean(0), 0, atol=1e-5)  # standardized after training
    np.testing.assert_allclose(codes.std(0), 1, atol=1e-3)
    probe = M.fit_probe(codes, train.states.numpy())
    r2 = M.r2_per_dim(probe.apply(np.concatenate(encode_split(trainer.model, test))), test.states)
    assert r2[0] >= 0.99 and r2[2] >= 0.99, r2
    assert r2[1] < 0.2 and r2[3] < 0.2, r2  # one frame shows no velocity


def test_kalman_latent_recovers_the_velocity(trained, dots) -> None:
    # The dot moves 0.4 px per step (one std) and the filter knows the controls that drive the
    # velocity, so the filtered latent should hold it almost exactly (0.99 in trials); the codes
    # alone hold none of it (previous test), and their raw differences are noisy. 0.9 leaves
    # room for another seed's autoencoder while failing a filter that ignores dynamics or B.
    trainer, _ = trained
    train, _, test = dots
    est = _estimator(trainer)
    seg_a, seg_b = train.segments(60), test.segments(60)
    out_a = est.filter(seg_a.without_states(), seed=0)
    out_b = est.filter(seg_b.without_states(), seed=0)
    mask = M.burn_in_mask(seg_a.n_traj, 60, 5)
    probe = M.fit_probe(out_a.means.numpy()[mask], seg_a.states.numpy()[mask])
    mask_b = M.burn_in_mask(seg_b.n_traj, 60, 5)
    pred = probe.apply(out_b.means.numpy())[mask_b]
    true = seg_b.states.numpy()[mask_b]
    r2 = M.r2_per_dim(pred, true)
    assert r2.min() >= 0.9, r2
    cov = probe.push_covariance(out_b.covariances.numpy()[mask_b])
    assert 0.6 <= M.coverage_gaussian(pred, cov, true) <= 0.99


def test_em_never_lowers_the_code_log_likelihood(trained, dots) -> None:
    trainer, _ = trained
    hist = np.array(trainer.em_history)
    assert len(hist) == DOT_CFG.em_iters + 1
    assert np.all(np.diff(hist) >= -1e-7 * np.abs(hist[1:])), np.diff(hist)
    assert hist[-1] > hist[0]
    # the same from a fresh start on the same codes, step by step
    train = dots[0]
    codes = encode_split(trainer.model, train)
    controls = [train.episode(i).controls[0].double().numpy() for i in range(train.n_episodes)]
    _, again = fit_code_ssm(codes, controls, em_iters=5, r_floor=DOT_CFG.r_floor)
    assert np.all(np.diff(again) >= -1e-7 * np.abs(np.array(again[1:])))
    assert trainer.model.ssm_R_diag.min() >= DOT_CFG.r_floor


def test_second_order_start_puts_the_control_on_the_velocity() -> None:
    # codes from a known second-order system: v' = 0.9 v + b u + noise, a' = a + v'
    rng = np.random.default_rng(0)
    b = np.array([0.05, -0.03])
    codes, controls = [], []
    for _ in range(10):
        a, v, rows, us = rng.normal(size=2), np.zeros(2), [], []
        for _ in range(80):
            u = rng.choice([-1.0, 1.0])
            rows.append(a.copy())
            us.append([u])
            v = 0.9 * v + b * u + 0.002 * rng.normal(size=2)
            a = a + v
        codes.append(np.array(rows))
        controls.append(np.array(us))
    params = init_code_ssm(codes, controls, r_floor=1e-6)
    eye = np.eye(2)
    np.testing.assert_allclose(
        params.A, np.block([[eye, 0.9 * eye], [0 * eye, 0.9 * eye]]), atol=0.02
    )
    np.testing.assert_allclose(params.B[:, 0], np.concatenate([b, b]), atol=2e-3)
    np.testing.assert_allclose(params.C, np.hstack([eye, 0 * eye]), atol=1e-9)
    with pytest.raises(UsageError, match="steps of code velocity"):
        init_code_ssm([c[:2] for c in codes], [u[:2] for u in controls], r_floor=1e-6)


def test_code_nll_is_the_exact_kalman_likelihood(trained, dots) -> None:
    trainer, _ = trained
    params = trainer.model.lgssm()
    obs = dots[2].segments(20)
    codes = _estimator(trainer).encode(obs.without_states())
    u = obs.controls.double().numpy()
    exact = kalman.kalman_filter(params, codes, u).log_lik.sum() / codes.size
    kf = KFTerms(params, params.mu0, params.P0)
    got = code_nll(kf, torch.from_numpy(codes).requires_grad_(), torch.from_numpy(u), skip=0)
    assert float(got.detach()) == pytest.approx(-exact, rel=1e-9)
    got.backward()  # differentiable with respect to the codes


def test_joint_finetuning_raises_the_code_likelihood(dots) -> None:
    cfg = replace(DOT_CFG, epochs=18, finetune_epochs=3, window=8)
    trainer = train_with(AEKFTrainer, dots[0].without_states(), dots[1].without_states(), cfg)
    joint = [h for h in trainer.history if "kf_nll" in h]
    assert [h["epoch"] for h in joint] == [16, 17, 18]
    assert joint[-1]["kf_nll"] < joint[0]["kf_nll"]
    test_kalman_latent_recovers_the_velocity((trainer, None), dots)


@pytest.mark.parametrize("relative", [False, True])
def test_relative_recon_divides_the_joint_reconstruction_by_its_val_error_at_their_start(
    dots, relative, tmp_path
) -> None:
    """relative_recon: the joint epochs' loss is recon / s + W_KF nll + W_NORM norm, s the val
    reconstruction error when they begin (the last plain epoch's val_mse), kept in the
    checkpoint; off, s is 1."""
    cfg = replace(DOT_CFG, epochs=4, finetune_epochs=2, window=8, em_iters=5)
    cfg = replace(cfg, relative_recon=relative)
    out = tmp_path / "rel.pt"
    trainer = train_with(
        AEKFTrainer, dots[0].without_states(), dots[1].without_states(), cfg, out=out
    )
    scale = trainer.history[1]["val_mse"] if relative else 1.0
    for h in trainer.history[2:]:  # per-step losses averaged: the combination is linear
        want = h["recon"] / scale + W_KF * h["kf_nll"] + W_NORM * h["norm"]
        assert h["loss"] == pytest.approx(want, rel=1e-5)
    stored = torch.load(out, weights_only=True)["state"].get("recon_scale")
    assert stored == (pytest.approx(scale, rel=1e-6) if relative else None)


def test_the_filter_starts_from_the_latents_spread_over_the_train_frames(trained, dots) -> None:
    """EM's (mu0, P0) are the episode starts'; the filter's start is `window_prior` of the
    train codes under the final model, and a state dict without it loads unset (EM's start)."""
    trainer, _ = trained
    model = trainer.model
    train = dots[0]
    codes = encode_split(model, train)
    controls = [train.episode(i).controls[0].double().numpy() for i in range(train.n_episodes)]
    mean, cov = window_prior(model.lgssm(), codes, controls)
    start = model.filter_lgssm()
    np.testing.assert_allclose(start.mu0, mean, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(start.P0, 0.5 * (cov + cov.T), rtol=1e-12, atol=1e-12)
    em = model.lgssm()
    assert not np.allclose(start.P0, em.P0, rtol=0.1)  # the train frames' spread, not EM's
    for name in ("A", "B", "Q", "C", "c", "R_diag", "drift"):
        np.testing.assert_array_equal(getattr(start, name), getattr(em, name))
    old = {k: v for k, v in model.state_dict().items() if not k.startswith("start_")}
    fresh = AEKF(model.cfg, model.image_shape)
    fresh.load_state_dict(old)
    assert not fresh.start_cov.any()
    np.testing.assert_array_equal(fresh.filter_lgssm().P0, em.P0)


def test_filter_output_and_predict(trained, dots) -> None:
    trainer, _ = trained
    est = _estimator(trainer)
    obs = dots[2].segments(30).without_states()
    out = est.filter(obs, seed=0)
    n, d = obs.n_traj, 4
    out.validate(n, 30)
    assert out.means.shape == (n, 30, d) and out.covariances.shape == (n, 30, d, d)
    assert out.log_evidence is None and out.particles is None
    cov = out.covariances.numpy()
    np.testing.assert_allclose(cov, np.swapaxes(cov, -1, -2), atol=1e-12)
    assert np.linalg.eigvalsh(cov).min() > 0
    # the means are the exact Kalman filter of the model on the codes, from the filter's start
    params = trainer.model.filter_lgssm()
    ref = kalman.kalman_filter(params, est.encode(obs), obs.controls.double().numpy())
    np.testing.assert_allclose(out.means.numpy(), ref.means, rtol=1e-12, atol=1e-12)
    assert out.predict is not None
    torch.testing.assert_close(out.predict(0), out.means)
    assert out.predict(7).shape == (n, 23, d)
    a, b = est.dynamics_matrices()
    assert a.shape == (d, d) and b.shape == (d, 1)
    u = obs.controls.double()[:, :-1]
    one = out.means[:, :-1] @ torch.from_numpy(a).T + u @ torch.from_numpy(b).T
    torch.testing.assert_close(out.predict(1), one + torch.from_numpy(params.drift_or_zero()))


def test_checkpoint_round_trip(trained, dots) -> None:
    trainer, path = trained
    est = AEKFEstimator()
    est.load_checkpoint(path, device="cpu")
    obs = dots[2].segments(30).without_states()
    mine = _estimator(trainer).filter(obs, seed=0)
    theirs = est.filter(obs, seed=0)
    torch.testing.assert_close(theirs.means, mine.means, rtol=0, atol=0)
    torch.testing.assert_close(theirs.covariances, mine.covariances, rtol=0, atol=0)
    model, ckpt = load_with(AEKFTrainer, path)
    assert model.cfg == DOT_CFG and ckpt.dataset_checksum == "abc"
    assert ckpt.state["em_log_lik"] == trainer.em_history
    assert "A =" in trainer.summary() and "EM: 40 iterations" in trainer.summary()
    np.testing.assert_array_equal(est.dynamics_matrices()[0], trainer.model.lgssm().A)


def test_a_compare_row_reports_the_checkpoints_settings(trained, tmp_path) -> None:
    _, path = trained
    params = checkpoint_params("ae-kf", path)
    assert params["enc_width"] == DOT_CFG.enc_width and params["q_floor"] == 0.0
    assert params["epochs"] == 15 and "seed" not in params
    assert params.keys() == AEKFEstimator.params.keys()
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    assert checkpoint_params("ae-kf", junk) == {}  # the run's own load reports it


def test_bad_input_is_a_usage_error(dots) -> None:
    with pytest.raises(UsageError, match="code-dim"):
        AEKFConfig(code_dim=0).validate()
    with pytest.raises(UsageError, match="r-floor"):
        AEKFConfig(r_floor=0.0).validate()
    with pytest.raises(UsageError, match="frames"):
        AEKFEstimator(frames=3)
    with pytest.raises(UsageError, match="finetune-epochs"):
        AEKFConfig(epochs=2, finetune_epochs=2).validate()
    with pytest.raises(UsageError, match="fewer than --batch"):
        train_with(AEKFTrainer, dots[1], dots[1], replace(DOT_CFG, batch=1000))
    assert AEKFEstimator().skip({"image_size": 4}) is not None
    assert AEKFEstimator().skip({"image_size": 32}) is None


def test_the_whitening_basis_weighs_each_principal_component_by_its_inverse_std(
    trained, dots
) -> None:
    """whiten=k: the residual's loss term is along the top-k principal directions of the
    standardized train frames, component i scaled by 1 / sqrt(s_i) (s_i the frames' std along
    it), so its square weighs 1 / s_i."""
    trainer, _ = trained
    model, train = trainer.model, dots[0]
    basis = whitening_basis(model, train, 6).double()
    x = model.standardize(train.images.float().div(255.0)).reshape(len(train.images), -1)
    flat = x.double() - x.double().mean(0)
    top = torch.linalg.eigvalsh(flat.T @ flat / len(flat))[-6:].flip(0)  # s_i^2, largest first
    assert torch.allclose(basis.pow(2).sum(0), top.rsqrt(), rtol=1e-3)  # |v_i|^2 / s_i
    proj = flat @ basis
    assert torch.allclose(proj.var(0, unbiased=False), top.sqrt(), rtol=1e-3)  # s_i^2 / s_i
    cov = proj.T @ proj / len(proj)
    assert torch.allclose(cov, torch.diag(torch.diagonal(cov)), atol=1e-4)  # uncorrelated
    with pytest.raises(UsageError, match="--whiten must be"):
        AEKFConfig(whiten=-1).validate()
    with pytest.raises(UsageError, match="exceeds"):
        AutoencoderTrainer(train, dots[1], replace(DOT_CFG, whiten=100_000), "cpu")


def test_nested_dropout_shows_the_decoder_a_prefix_of_each_code(trained, dots) -> None:
    """nested_dropout: each frame keeps its first k code numbers, k uniform in 1..code_dim, and
    the reconstruction loss is the decoder's on the code with the rest zeroed."""
    mask = _nested_mask(4000, 3, torch.Generator().manual_seed(0))
    kept = mask.sum(1)
    assert torch.equal(mask, (torch.arange(3)[None] < kept[:, None]).float())  # prefixes
    counts = torch.bincount(kept.long(), minlength=4)[1:] / 4000
    assert torch.allclose(counts, torch.full((3,), 1 / 3), atol=0.03)
    trainer, _ = trained
    model = trainer.model
    images = dots[0].images[:8, None].float().div(255.0)
    dim = model.code_shift.numel()
    keep = _nested_mask(8, dim, torch.Generator().manual_seed(1))
    keep[0] = torch.tensor([1.0] + [0.0] * (dim - 1))  # at least one truncated
    with torch.no_grad():
        loss, code = _recon_loss(model, images, keep=keep)
        by_hand = model.decode(code[:, None] * keep[:, None]) - model.standardize(images)
        assert torch.allclose(loss, by_hand.pow(2).mean())
        assert not torch.allclose(loss, _recon_loss(model, images)[0])


def test_online_filter_equals_filter(trained, dots) -> None:
    from latentbench.online import step_through

    est = _estimator(trained[0])
    obs = dots[2].segments(30).without_states()
    online = est.online(5)
    for i in range(2):
        one = type(obs)(obs.images[i : i + 1], obs.controls[i : i + 1])
        want = est.filter(one, seed=5).means[0]
        # a conv encoder rounds a prefix batch differently from the whole trajectory (~1e-6)
        got = step_through(online, one).to(want.dtype)
        torch.testing.assert_close(got, want, rtol=0, atol=1e-5)


def test_code_nll_skips_missing_codes_as_the_kalman_filter_does(trained, dots) -> None:
    trainer, _ = trained
    params = trainer.model.lgssm()
    obs = dots[2].segments(20)
    codes = _estimator(trainer).encode(obs.without_states())
    u = obs.controls.double().numpy()
    seen = np.random.default_rng(0).random(codes.shape[:2]) > 0.3
    exact = kalman.kalman_filter(params, codes, u, observed=seen).log_lik.sum()
    kf = KFTerms(params, params.mu0, params.P0)
    got = code_nll(
        kf, torch.from_numpy(codes), torch.from_numpy(u), skip=0, seen=torch.from_numpy(seen)
    )
    assert float(got) == pytest.approx(-exact / (seen.sum() * codes.shape[2]), rel=1e-9)


@pytest.mark.parametrize("finetune", [0, 1])
def test_training_never_reads_a_missing_frame(dots, finetune) -> None:
    """The same mask with zeros or noise in the missing frames trains the same model, to the
    bit (batches, pixel statistics, code standardization, EM and the joint windows)."""
    cfg = replace(DOT_CFG, epochs=3, finetune_epochs=finetune, window=8, em_iters=5)
    val = dots[1].without_states()
    models = [
        train_with(AEKFTrainer, with_gaps(dots[0], fill).without_states(), val, cfg).model
        for fill in ("zeros", "noise")
    ]
    a, b = (m.state_dict() for m in models)
    assert all(torch.equal(a[k], b[k]) for k in a)
    clean = train_with(AEKFTrainer, dots[0].without_states(), val, cfg).model.state_dict()
    assert not torch.equal(a["ssm_A"], clean["ssm_A"])  # the mask changed what was fitted


def test_the_q_floor_changes_the_final_model_only(dots) -> None:
    """`q_floor` floors the trained model's process noise after training: the joint epochs
    train under the model EM fits (floored there, they lose the angle: docs/ae_kf.md), so the
    weights, codes and every other parameter are those of the run without the floor (and the
    filter's start, which follows from Q)."""
    from latentbench import kalman

    cfg = replace(DOT_CFG, epochs=4, finetune_epochs=2, window=8, em_iters=5)
    train, val = dots[0].without_states(), dots[1].without_states()
    plain = train_with(AEKFTrainer, train, val, cfg).model
    floored = train_with(AEKFTrainer, train, val, replace(cfg, q_floor=1e-2)).model
    a, b = plain.state_dict(), floored.state_dict()
    assert [k for k in a if not torch.equal(a[k], b[k])] == ["ssm_Q", "start_mean", "start_cov"]
    want = kalman.with_q_floor(plain.lgssm(), 1e-2).Q
    np.testing.assert_allclose(floored.lgssm().Q, want, rtol=0, atol=1e-15)
    assert np.linalg.eigvalsh(floored.lgssm().Q).min() >= 1e-2 - 1e-12


def test_a_floored_row_shares_the_unfloored_model_and_is_training_alone(dots, tmp_path) -> None:
    """In a compare the ae-kf row trains (or loads) the unfloored model, the one NFPF's staged
    start shares, and floors its Q itself: its model is bit for bit the one it trains alone
    with the floor, and the shared folder holds the unfloored one."""
    cfg = {"enc_width": 8, "dec_channels": 16, "dec_layers": 2, "batch": 32, "epochs": 3,
           "finetune_epochs": 1, "window": 8, "em_iters": 5, "q_floor": 1e-2}  # fmt: skip
    train, val = dots[0], dots[1]
    alone, shared = AEKFEstimator(**cfg), AEKFEstimator(**cfg)
    alone.fit(train, val, seed=3, device="cpu")
    shared.cache_dir = tmp_path
    shared.fit(train, val, seed=3, device="cpu")
    a, b = alone.model.state_dict(), shared.model.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    (ckpt,) = tmp_path.glob("ae-kf-*.pt")
    cached, _ = load_with(AEKFTrainer, ckpt, "cpu")
    c = cached.state_dict()  # the filter's start follows from Q
    assert [k for k in a if not torch.equal(a[k], c[k])] == ["ssm_Q", "start_mean", "start_cov"]
    want = kalman.with_q_floor(cached.lgssm(), 1e-2).Q
    np.testing.assert_array_equal(shared.model.lgssm().Q, want)
    assert AEKFEstimator().config(0).q_floor == 1e-4  # the default, since docs/ae_kf.md's rerun
    from latentbench.methods.nfpf.config import NFPFConfig
    from latentbench.methods.nfpf.pretrain import ae_config_of

    assert ae_config_of(NFPFConfig()).q_floor == 0.0  # NFPF starts from the unfloored model
    assert ae_config_of(NFPFConfig(ae_whiten=64)).whiten == 64  # and with ae-kf's whitened loss
    with pytest.raises(UsageError, match="ae_whiten must be"):
        NFPFConfig(ae_whiten=-1).validate()


@pytest.mark.parametrize("frames", [1, 2])
def test_mirror_codes_change_sign_on_the_odd_coordinates_only(dots, frames) -> None:
    """With `mirror`, encoding the left-right mirror image of a sequence negates the first two
    codes (before their standardization's shift) and keeps the third, after training too (the
    pixel statistics are then the frames' and their mirror images')."""
    from latentbench.methods.ae_kf.model import AEKF

    cfg = replace(DOT_CFG, code_dim=3, frames=frames, mirror=True, epochs=1, em_iters=2)
    trained = train_with(AEKFTrainer, dots[0].without_states(), dots[1].without_states(), cfg)
    fresh = AEKF(cfg, (1, 16, 16))
    x = dots[2].images[:40].float().div(255.0)[None]  # (1, 40, C, H, W)
    for model in (fresh, trained.model):
        assert torch.equal(model.pix_mean, model.pix_mean.flip(-1))
        raw = model.encode(x) * model.code_scale + model.code_shift
        mirrored = model.encode(x.flip(-1)) * model.code_scale + model.code_shift
        torch.testing.assert_close(mirrored[..., :2], -raw[..., :2], rtol=0, atol=1e-5)
        torch.testing.assert_close(mirrored[..., 2], raw[..., 2], rtol=0, atol=1e-5)
        assert raw[..., :2].abs().max() > 1e-4  # not zero (which would be odd too)
    plain = AEKF(replace(cfg, mirror=False), (1, 16, 16))
    raw = plain.encode(x)
    assert not torch.allclose(plain.encode(x.flip(-1))[..., :2], -raw[..., :2], atol=1e-3)


def test_the_renderer_is_mirror_symmetric() -> None:
    """What `mirror` assumes of CartPole's frames: the left-right mirror image of the frame of
    (x, x_dot, theta, theta_dot) is the frame of their negation, in every view, up to one grey
    level of rounding."""
    from latentbench.render import VIEWS, render

    rng = np.random.default_rng(0)
    states = rng.normal(size=(64, 4)) * [0.5, 1.0, 1.0, 1.0]
    states[:, 2] = rng.uniform(-np.pi, np.pi, 64)
    for view in VIEWS:
        a = render(states, view=view, image_size=32, channels=3).astype(int)
        b = render(-states, view=view, image_size=32, channels=3).astype(int)
        diff = np.abs(a[:, :, ::-1] - b)  # (N, H, W, C): mirror W
        assert diff.max() <= 1 and (diff > 0).mean() < 1e-4, view
