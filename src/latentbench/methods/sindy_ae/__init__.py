"""The SINDy autoencoder (Champion, Lusch, Kutz & Brunton 2019), adapted to frames.

`config.SindyAEConfig`, `model.SindyAE`, `train.SindyAETrainer` / `train.train_sindy_ae` /
`train.load_sindy_ae`, `estimator.SindyAEEstimator`; the library and the sparse model are in
`latentbench.models.sindy`, the autoencoder in `latentbench.models.autoencoder`.
"""
