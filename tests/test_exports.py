"""The public surface: every top-level name resolves (lazily), ``__all__`` is complete and
sorted; and the config help text that ``vep <command> --help`` prints."""

import ast
import dataclasses
import importlib
import inspect
import subprocess
import sys
from dataclasses import dataclass, field
from typing import Any

import pytest

import vep_torchrl
from vep_torchrl import envs
from vep_torchrl.config import YamlConfig, config_help, config_help_text


def _isort_key(name: str) -> tuple[int, str]:
    """ruff's RUF022 order: SCREAMING_CASE, then CamelCase, then the rest."""
    return (0 if name.isupper() and len(name) > 1 else 1 if name[:1].isupper() else 2, name)


@pytest.mark.parametrize("module", [vep_torchrl, envs], ids=lambda m: m.__name__)
def test_every_name_in_all_resolves(module):
    assert module.__all__ == sorted(module.__all__, key=_isort_key) and len(set(module.__all__)) == len(module.__all__)
    for name in module.__all__:
        value = getattr(module, name)
        assert value is not None, name
    exports = module._EXPORTS
    assert set(module.__all__) - set(exports) <= {"__version__", "register_envs"}
    assert set(exports) <= set(module.__all__)
    for name, where in exports.items():  # the lazy name is the object of the module it names
        assert getattr(importlib.import_module(f"{module.__name__}.{where}"), name) is getattr(module, name)


def test_the_type_checking_imports_match_the_lazy_names():
    for module in (vep_torchrl, envs):
        tree = ast.parse(inspect.getsource(module))
        block = next(n for n in tree.body if isinstance(n, ast.If) and getattr(n.test, "id", "") == "TYPE_CHECKING")
        names = {alias.asname or alias.name for node in block.body for alias in node.names}
        assert names == set(module._EXPORTS), module.__name__


def test_extension_classes_are_at_the_top_level():
    for name in ("EmbeddingLoss", "PPO", "PPOConfig", "FrameStackSampler", "SubsetSampler", "SamplerWrapper", "GrayFrames",
                 "ResizeFrames", "TrainConfig", "PretrainConfig", "ExperimentConfig", "CollapseMonitor", "OnlineProbe",
                 "ImageEncoder", "IndexedSampler", "YamlConfig", "FrozenEncoder"):
        assert name in vep_torchrl.__all__ and inspect.isclass(getattr(vep_torchrl, name)), name


def test_star_import_subpackages_and_unknown_names():
    namespace: dict[str, Any] = {}
    exec("from vep_torchrl import *", namespace)
    assert set(vep_torchrl.__all__) <= set(namespace)
    assert vep_torchrl.data.OfflineDataset is vep_torchrl.OfflineDataset  # subpackages as attributes
    assert set(vep_torchrl.__all__) <= set(dir(vep_torchrl))
    with pytest.raises(AttributeError, match="no attribute 'NoSuchThing'"):
        _ = vep_torchrl.NoSuchThing
    with pytest.raises(AttributeError):
        _ = envs.no_such_module


def test_import_loads_no_subpackage_until_asked():
    code = ("import sys, vep_torchrl\n"
            "print(sorted(m for m in sys.modules if m.startswith('vep_torchrl')), 'torch' in sys.modules)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["['vep_torchrl',", "'vep_torchrl.envs',", "'vep_torchrl.envs.registration',",
                                   "'vep_torchrl.lazy']", "False"]


# -- config help ------------------------------------------------------------------------------


@dataclass
class Inner:
    lr: float = 1e-3
    """The learning rate."""
    epochs: int = 10  # passes over each batch
    run_dir: str = "runs/inner"


@dataclass
class Demo(YamlConfig):
    """A config of every documentation style."""

    steps: int = 100
    """Optimiser steps.

    A second paragraph stays out of the one-line help."""
    #: where the run writes
    #: its outputs
    run_dir: str = "runs/demo"
    threads: int | None = None  # torch's default when null
    name: str = field(default="x", metadata={"help": "from the metadata"})
    undocumented: bool = False
    optimizer: dict[str, Any] = field(default_factory=lambda: {"name": "adam", "lr": 1e-4, "betas": (0.5, 0.999)})
    """The optimiser.

    Keys:
        name: ``adam`` or ``adamw``.
        lr: the learning
            rate.
    """
    inner: dict[str, Any] = field(default_factory=lambda: {"lr": 0.5},
                                  metadata={"schema": Inner, "omit": ("run_dir",), "help": "an Inner"})
    empty: dict[str, Any] = field(default_factory=dict)
    """Settings passed on as they are."""


def test_config_help_lists_every_key_with_default_and_meaning():
    assert config_help(Demo) == [
        ("steps", 100, "Optimiser steps."),
        ("run_dir", "runs/demo", "where the run writes its outputs"),
        ("threads", None, "torch's default when null"),
        ("name", "x", "from the metadata"),
        ("undocumented", False, ""),
        ("optimizer", config_help(Demo)[5][1], "The optimiser."),
        ("optimizer.name", "adam", "``adam`` or ``adamw``."),
        ("optimizer.lr", 1e-4, "the learning rate."),
        ("optimizer.betas", (0.5, 0.999), ""),
        ("inner", config_help(Demo)[9][1], "an Inner"),
        ("inner.lr", 0.5, "The learning rate."),  # the section's default over the schema's
        ("inner.epochs", 10, "passes over each batch"),
        ("empty", {}, "Settings passed on as they are."),
    ]
    text = Demo.help_text()
    lines = text.splitlines()
    assert lines[0].startswith("config keys") and len(lines) == 1 + 13
    assert lines[1].split() == ["steps", "100", "Optimiser", "steps."]
    assert lines[3].split()[:2] == ["threads", "null"] and lines[5].split() == ["undocumented", "false"]
    assert lines[6].split()[:2] == ["optimizer", "{...}"] and lines[9].split()[:3] == ["optimizer.betas", "[0.5,", "0.999]"]
    assert lines[13].split()[:2] == ["empty", "{}"]
    assert config_help_text(Demo, title=None).splitlines() == lines[1:]


def test_a_class_without_source_still_gets_keys_and_defaults():
    Made = dataclasses.make_dataclass("Made", [("a", int, 1), ("b", dict, field(default_factory=lambda: {"c": "d"}))])
    assert config_help(Made) == [("a", 1, ""), ("b", config_help(Made)[1][1], ""), ("b.c", "d", "")]
    with pytest.raises(TypeError, match="dataclass"):
        config_help(int)


@pytest.mark.parametrize("path", ["vep_torchrl.pretrain:PretrainConfig", "vep_torchrl.rl:TrainConfig",
                                  "vep_torchrl.experiment:ExperimentConfig"])
def test_the_commands_configs_list_every_key(path):
    module, _, name = path.partition(":")
    cls = getattr(importlib.import_module(module), name)
    keys = {key for key, _, _ in config_help(cls)}
    defaults = cls().to_dict()
    for key, value in defaults.items():
        assert key in keys
        if isinstance(value, dict):
            assert {f"{key}.{sub}" for sub in value} <= keys
    text = cls.help_text()
    assert len(text.splitlines()) == 1 + len(config_help(cls))
