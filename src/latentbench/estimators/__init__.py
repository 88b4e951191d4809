"""Estimators: the interface (`base`) and one module per built-in method."""
