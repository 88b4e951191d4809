"""NFPF: a flow gives log p(image | latent) through a state-conditioned Gaussian base, latent
dynamics are linear, and a particle filter weights with the flow likelihood.

`config.NFPFConfig` (settings), `model.NFPFModel`, `pretrain` (the staged start),
`train.NFPFTrainer`, `estimator.NFPFEstimator`; trained and loaded by
`latentbench.training.train_with` / `load_with`.
"""
