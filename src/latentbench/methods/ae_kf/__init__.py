"""The autoencoder + Kalman filter baseline (a staged Kalman VAE, Fraccaro et al. 2017).

`config.AEKFConfig`, `model.AEKF` (and `encode_split`), `ssm` (the linear-Gaussian model of the
codes), `autoencoder.AutoencoderTrainer` (the stage SINDy-AE and NFPF start from too),
`train.AEKFTrainer`, `estimator.AEKFEstimator`; the decoder is
`latentbench.models.broadcast.SpatialBroadcastDecoder`, the filter and EM are
`latentbench.kalman`. See docs/ae_kf.md.
"""
