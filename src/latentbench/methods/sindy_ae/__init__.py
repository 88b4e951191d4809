"""The SINDy autoencoder (Champion, Lusch, Kutz & Brunton 2019), second order, adapted to frames.

`config.SindyAEConfig`, `model.SindyAE`, `ssm` (the sparse second-order model of the codes and
its EM with STLSQ), `train.SindyAETrainer`, `estimator.SindyAEEstimator`; the autoencoder and
its training stage are ae-kf's (`latentbench.methods.ae_kf.autoencoder`).
"""
