"""Studies: experiments built on the harness and the methods that the harness itself never
imports (`particles`: CNFPF's learned proposal against the bootstrap and NFPF's own at 10 to
1000 particles, `latentbench particles`; `suite`: every task, or the standard task with one
appearance setting changed at a time, `latentbench suite` and `latentbench robustness`)."""
