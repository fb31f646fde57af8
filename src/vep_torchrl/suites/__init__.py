"""The built-in benchmark suites, one module each; importing this package registers them
(:func:`vep_torchrl.suite.get_suite` does so on first use)."""

from . import ant, atari, nav, toy

__all__ = ["ant", "atari", "nav", "toy"]
