"""Environments: one module per benchmark suite."""

from .toy import ToyClimbEnv

__all__ = ["ToyClimbEnv"]
