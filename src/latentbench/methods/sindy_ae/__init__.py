"""The SINDy autoencoder (Champion, Lusch, Kutz & Brunton 2019), second order, adapted to frames.

`config.SindyAEConfig`, `model.SindyAE`, `ssm` (the sparse second-order model of the codes and
its EM with STLSQ), `train.SindyAETrainer` / `train.train_sindy_ae` / `train.load_sindy_ae`,
`estimator.SindyAEEstimator`; the autoencoder and its training loop are ae-kf's
(`latentbench.methods.ae_kf`).
"""
