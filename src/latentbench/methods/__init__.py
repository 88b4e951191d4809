"""The learned methods, one package each: `config` (a dataclass, no torch), `model`, `train`
(its `Trainer` for `latentbench.training.fit`) and `estimator` (the plug-in the harness runs).

- `ae_kf`: an autoencoder and a linear-Gaussian model of its codes (the learned baseline); its
  autoencoder stage (`autoencoder`) and code model (`ssm`) are what the others build on;
- `sindy_ae`: the SINDy autoencoder (a sparse second-order model of the codes);
- `nfpf`: normalizing-flow particle filter (the report's method);
- `cnfpf`: NFPF's model filtered with a learned conditional-flow proposal.

Building blocks they share (flows, dynamics, the frame encoder) are in `latentbench.models`, the
estimator bases in `latentbench.estimators.code_kalman` and `.flow_pf`; the particle filter is
`latentbench.filtering`.
"""
