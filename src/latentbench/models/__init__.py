"""Shared model building blocks: image flows, state-mean decoders, linear dynamics."""
