"""The autoencoder + Kalman filter baseline (a staged Kalman VAE, Fraccaro et al. 2017).

`config.AEKFConfig`, `model.AEKF`, `train.AEKFTrainer` / `train.train_ae_kf` /
`train.load_ae_kf`, `estimator.AEKFEstimator`; the decoder is
`latentbench.models.broadcast.SpatialBroadcastDecoder`, the filter and EM are
`latentbench.kalman`. See docs/ae_kf.md.
"""
