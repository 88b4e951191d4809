"""NFPF: a flow gives log p(image | latent) through a state-conditioned Gaussian base, latent
dynamics are linear, and a particle filter weights with the flow likelihood.

`config.NFPFConfig` (settings), `model.NFPFModel`, `train.NFPFTrainer` / `train.train_nfpf` /
`train.load_nfpf`, `estimator.NFPFEstimator`.
"""
