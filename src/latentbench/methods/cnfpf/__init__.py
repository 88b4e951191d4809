"""CNFPF: NFPF's model (flow likelihood, linear dynamics) filtered with a learned
conditional-normalizing-flow proposal q(x_t | x_{t-1}, u_{t-1}, y_t) (Chen, Wen & Li 2021).

`config.CNFPFConfig` (holding the `NFPFConfig` it pre-trains), `model.CNFPFModel`,
`train.CNFPFTrainer`, `estimator.CNFPFEstimator`; the flows themselves are in
`latentbench.methods.cnfpf.proposal`.
"""
