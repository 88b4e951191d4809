"""The learned methods, one package each: `config` (a dataclass, no torch), `model`, `train`
(its `Trainer` for `latentbench.training.fit`) and `estimator` (the plug-in the harness runs).

- `nfpf`: normalizing-flow particle filter (the report's method);
- `cnfpf`: NFPF's model filtered with a learned conditional-flow proposal;
- `sindy_ae`: the SINDy autoencoder.

Building blocks they share (flows, dynamics, the frame encoder) are in `latentbench.models`;
the particle filter is `latentbench.filtering`.
"""
