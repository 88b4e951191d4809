"""`python -m latentbench` runs the CLI."""

from latentbench.cli import main

main()
