"""Benchmark suites: one declaration per suite, read by every command.

A :class:`Suite` says, once, what the rest of the package needs of a benchmark: its task
names and their canonical spelling, its env factory and the env's keyword arguments, the
PPO and env defaults of ``vep train env=<suite>:<task>``, its collector (``vep collect
--benchmark <suite>``, the ``collect`` step of ``vep experiment``) and that collector's
defaults. The built-in suites (``atari``, ``nav``, ``ant``, ``antgoto``, ``toy``) live in
``vep_torchrl.suites``, one module each; a user's own benchmark is one file of theirs that
calls :func:`register_suite` (see docs/design.md, Extension points).

This module sits at the bottom of the package (it imports none of it): the commands look
suites up by name, and the built-in ones register when first looked up.
"""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

__all__ = ["Suite", "get_suite", "register_suite", "suite_names"]


def _no_check(task: str, encoder: str) -> None:
    """Every task and encoder is fine."""


@dataclass(frozen=True)
class Suite:
    """A benchmark suite.

    Args:
        name: the suite's name, the ``<suite>`` of ``env=<suite>:<task>``.
        description: one line for help texts.
        tasks: the task names help texts list (``task_name`` may accept others), or a
            callable giving them (read when listed, so that a suite whose names live
            beside a heavy simulator imports it only then).
        task_name: the canonical name of a task; raises ``ValueError`` (listing the
            tasks) for an unknown one.
        make_env: ``make_env(task, env_kwargs, encoder)`` -> a callable ``num_envs ->``
            TorchRL env (``encoder`` is the frozen encoder, or ``None``); it may add the
            arguments it resolves to ``env_kwargs`` (a run's ``config.json`` records them).
        env_classes: the classes whose ``__init__`` keyword arguments are the suite's
            ``env_kwargs`` (minus ``env_skip``).
        env_skip: arguments the suite sets itself.
        env_defaults: ``env_kwargs`` every run starts from.
        ppo_defaults: :class:`~vep_torchrl.rl.PPOConfig` settings every run starts from.
        check_train: ``check_train(task, encoder)`` raises for a run the suite cannot do.
        collect: ``collect(path, tasks, frames_per_task, *, seed, resume, chunk_frames,
            workers, policy, ...)``, writing a dataset of whole episodes; ``None`` for a
            suite without demonstrations.
        collect_defaults: the collector's settings of ``vep experiment`` and ``vep
            collect`` (``frames_per_task``, ``policy``, ...).
        held_out_keys: collect settings the held-out diagnostics data shares.
        default_tasks: the tasks ``vep collect --benchmark <suite>`` collects by default.
        reference_score: a task's reference score, which reports divide final returns by
            (``None``: the task has none).

    A suite is known to the commands once registered (:func:`register_suite`); the
    built-in ones are in ``vep_torchrl.suites``.

    Examples:
        >>> import functools
        >>> from vep_torchrl import Suite, ToyClimbEnv
        >>> from vep_torchrl.rl import serial_envs
        >>> def climb_task(name):
        ...     if name not in ("short", "tall"):
        ...         raise ValueError(f"climb tasks are short and tall, got {name!r}.")
        ...     return name
        >>> def make_climb(task, env_kwargs, encoder):
        ...     track = 4 if task == "short" else 12
        ...     one = functools.partial(ToyClimbEnv, 0, track=track, **env_kwargs)
        ...     return functools.partial(serial_envs, one)
        >>> climb = Suite(name="climb", description="the toy climb, two track lengths",
        ...               tasks=("short", "tall"), task_name=climb_task, make_env=make_climb, env_classes=lambda: [ToyClimbEnv],
        ...               env_skip=frozenset({"task", "track"}), env_defaults={"max_steps": 16},
        ...               ppo_defaults={"num_envs": 2, "lr": 1e-3})
        >>> climb.task_names(), sorted(climb.env_arguments())
        (['short', 'tall'], ['max_steps', 'size'])
        >>> env = climb.make_env("short", {**climb.env_defaults, "size": 36}, None)(2)
        >>> env.batch_size, env.observation_spec["pixels"].shape
        (torch.Size([2]), torch.Size([2, 1, 36, 36]))
        >>> climb.collect is None, climb.collect_arguments()  # no demonstrations: train only
        (True, [])
        >>> climb.task_name("medium")
        Traceback (most recent call last):
        ...
        ValueError: climb tasks are short and tall, got 'medium'.
    """

    name: str
    description: str
    tasks: Sequence[str] | Callable[[], Sequence[str]]
    task_name: Callable[[str], str]
    make_env: Callable[[str, dict[str, Any], Any], Callable[[int], Any]]
    env_classes: Callable[[], Sequence[type]]
    env_skip: frozenset[str] = frozenset()
    env_defaults: Mapping[str, Any] = field(default_factory=dict)
    ppo_defaults: Mapping[str, Any] = field(default_factory=dict)
    check_train: Callable[[str, str], None] = _no_check
    collect: Callable[..., Any] | None = None
    collect_defaults: Mapping[str, Any] = field(default_factory=dict)
    held_out_keys: Sequence[str] = ("policy",)
    default_tasks: Sequence[str] = ()
    reference_score: Callable[[str], float | None] = lambda task: None

    def task_names(self) -> list[str]:
        """The task names help texts list."""
        return list(self.tasks() if callable(self.tasks) else self.tasks)

    def env_arguments(self) -> set[str]:
        """The ``env_kwargs`` a run may set."""
        skip = {"self", "kwargs", "device"} | set(self.env_skip)
        return {p for cls in self.env_classes() for p in inspect.signature(cls.__init__).parameters if p not in skip}

    def collect_arguments(self) -> list[str]:
        """The settings its collector takes (``frames_per_task`` and its keyword arguments)."""
        if self.collect is None:
            return []
        params = inspect.signature(self.collect).parameters
        return ["frames_per_task"] + [n for n, p in params.items() if p.kind is p.KEYWORD_ONLY]

    def check_collect(self, settings: Mapping[str, Any], section: str = "collect") -> None:
        """Raise unless the suite collects and every key of ``settings`` is a setting of its collector."""
        if self.collect is None:
            raise ValueError(f"the {self.name} suite has no collector: it has no demonstrations to pretrain on.")
        unknown = sorted(set(settings) - set(self.collect_arguments()))
        if unknown:
            raise ValueError(f"{section}: unknown setting(s) {unknown} of the {self.name} collector; it takes {self.collect_arguments()}.")


_SUITES: dict[str, Suite] = {}
_BUILT_IN = "vep_torchrl.suites"


def register_suite(suite: Suite, *, replace: bool = False) -> Suite:
    """Make ``suite`` known to every command (``env=<name>:<task>``, ``--benchmark``,
    ``benchmark:``); returns it. A second suite of the same name needs ``replace=True``.

    Args:
        suite: the :class:`Suite`, registered under ``suite.name`` (a word without ``:``).
        replace: replace another suite registered under that name.

    Returns:
        ``suite``.

    Examples:
        >>> import dataclasses
        >>> from vep_torchrl import TrainConfig, register_suite
        >>> from vep_torchrl.suite import get_suite, suite_names
        >>> toy = get_suite("toy")
        >>> wide = dataclasses.replace(toy, name="toywide", env_defaults={"track": 8, "size": 48})
        >>> register_suite(wide, replace=True) is wide  # replace=True: the example can run twice
        True
        >>> "toywide" in suite_names(), get_suite("toywide") is wide
        (True, True)
        >>> TrainConfig(env="toywide:0").env_config()
        {'track': 8, 'size': 48}
        >>> register_suite(dataclasses.replace(wide, description="another"))
        Traceback (most recent call last):
        ...
        ValueError: a suite named 'toywide' is already registered; pass replace=True to replace it.
        >>> import vep_torchrl.suite
        >>> _ = vep_torchrl.suite._SUITES.pop("toywide")  # unregistered again (no public way to remove one)
    """
    if not isinstance(suite, Suite):
        raise TypeError(f"register_suite takes a Suite, got {type(suite).__name__}.")
    if suite.name in _SUITES and not replace and _SUITES[suite.name] is not suite:
        raise ValueError(f"a suite named {suite.name!r} is already registered; pass replace=True to replace it.")
    if not suite.name or ":" in suite.name:
        raise ValueError(f"a suite name is a non-empty word without ':', got {suite.name!r}.")
    _SUITES[suite.name] = suite
    return suite


def _load_built_in() -> None:
    importlib.import_module(_BUILT_IN)  # each of its modules registers its suite


def get_suite(name: str) -> Suite:
    """The registered suite ``name``; raises ``ValueError`` listing the known ones."""
    if name not in _SUITES:
        _load_built_in()
    if name not in _SUITES:
        raise ValueError(f"unknown benchmark suite {name!r}; known: {suite_names()} (register others with register_suite).")
    return _SUITES[name]


def suite_names() -> list[str]:
    """The names of every registered suite, the built-in ones included."""
    _load_built_in()
    return sorted(_SUITES)
