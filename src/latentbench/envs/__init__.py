"""Environments: CartPole-v1 construction and its physics as array functions."""
