"""Plugins: user code that registers a method reaches `vep pretrain`, YAML configs and
experiments, is recorded with its file's hash, and a resumed run refuses changed plugins."""

import hashlib
import importlib.metadata
import json
import textwrap

import pytest

from vep_torchrl.cli import main
from vep_torchrl.data import make_toy_dataset
from vep_torchrl.plugins import ENTRY_POINT_GROUP, load_entry_points, plugin_records

PLUGIN = textwrap.dedent('''
    from vep_torchrl.pretrain import Method, get_method, register_method

    vep = get_method("vep")
    register_method(Method("{name}", vep.sampler, vep.loss, vep.sampler_kwargs, {{**vep.loss_kwargs, "margin": 0.3}},
                           True, "a plugin's method"))
''')


@pytest.fixture(autouse=True)
def _registry_as_it_was():
    """The plugins' methods stay out of the other tests' registry."""
    from vep_torchrl.pretrain import METHODS

    before = dict(METHODS)
    yield
    METHODS.clear()
    METHODS.update(before)


def _plugin(folder, name="plugin_vep"):
    path = folder / f"{name}.py"
    path.write_text(PLUGIN.format(name=name))
    return path


@pytest.fixture
def toy(tmp_path):
    ds = make_toy_dataset(num_tasks=2, episodes_per_task=6, path=tmp_path / "toy")
    ds.add_values(gamma=0.95, reset_on_reward=True)
    return tmp_path / "toy"


def _pretrain(toy, run, *extra):
    return main(["pretrain", f"dataset={toy}", f"run_dir={run}", "steps=4", "batch_size=8", "checkpoint_every=2",
                 "log_every=2", *extra])


def test_a_plugin_method_trains_from_the_command_line_is_recorded_and_guards_its_resume(toy, tmp_path, capsys):
    plugin = _plugin(tmp_path)
    run = tmp_path / "run"
    assert _pretrain(toy, run, "method=plugin_vep", "--plugin", str(plugin)) == 0
    config = json.loads((run / "config.json").read_text())
    assert config["config"]["plugins"] == [str(plugin)] and config["config"]["method"] == "plugin_vep"
    assert config["plugins"] == {str(plugin): {"version": None, "sha256": hashlib.sha256(plugin.read_bytes()).hexdigest()}}
    assert (run / "encoder" / "config.json").exists()
    # the plugin's file changed: a resume is refused, and says why
    plugin.write_text(plugin.read_text() + "\n# edited\n")
    capsys.readouterr()
    assert _pretrain(toy, run, "method=plugin_vep", "steps=6", "--plugin", str(plugin), "--resume") == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --resume: ") and "ran with other plugins" in err and str(plugin) in err


def test_plugins_from_a_yaml_config_and_one_line_for_one_that_fails(toy, tmp_path, capsys):
    plugin = _plugin(tmp_path, "yaml_vep")
    (tmp_path / "c.yaml").write_text(f"plugins: [{plugin}]\nmethod: yaml_vep\n")
    assert _pretrain(toy, tmp_path / "run", "--config", str(tmp_path / "c.yaml")) == 0
    broken = tmp_path / "broken.py"
    broken.write_text("raise RuntimeError('no GPU here')\n")
    capsys.readouterr()
    assert _pretrain(toy, tmp_path / "run2", "--plugin", str(broken)) == 2
    err = capsys.readouterr().err
    assert err == (f"error: plugin {str(broken)!r} failed to import: RuntimeError: no GPU here (a plugin is a module name on "
                   "the Python path or the path of a .py file; see docs/extending.md)\n")
    assert not (tmp_path / "run2").exists()
    assert main(["pretrain", "method=not_registered"]) == 2
    assert "load it with --plugin MODULE or plugins: [MODULE]" in capsys.readouterr().err


def test_an_experiment_hands_its_plugins_to_every_step(tmp_path, monkeypatch):
    from vep_torchrl.experiment import ExperimentConfig, _pretrain_config, _train_config

    plugin = _plugin(tmp_path, "exp_vep")
    monkeypatch.chdir(tmp_path)  # named by a relative path: imported once, recorded by its absolute path
    config = ExperimentConfig.load(None, ["plugins=[exp_vep.py]", "methods=[exp_vep, random]", f"run_dir={tmp_path / 'x'}"])
    assert config.plugins == [str(plugin)]
    assert ExperimentConfig.from_dict(config.to_dict()).plugins == [str(plugin)]  # a job reads it again: not a second import
    assert _pretrain_config(config, tmp_path / "x", "exp_vep").plugins == [str(plugin)]
    assert _train_config(config, tmp_path / "x", {"class": "ConvEncoder", "embed_dim": 8}, "random", "Phoenix", 0).plugins == [str(plugin)]


def test_installed_packages_plugins_load_from_their_entry_points(tmp_path, monkeypatch):
    _plugin(tmp_path, "entry_vep")
    monkeypatch.syspath_prepend(str(tmp_path))
    point = importlib.metadata.EntryPoint(name="mine", value="entry_vep", group=ENTRY_POINT_GROUP)
    monkeypatch.setattr(importlib.metadata, "entry_points",
                        lambda group=None: [point] if group == ENTRY_POINT_GROUP else [])
    assert load_entry_points() == ["entry_vep"]
    from vep_torchrl.pretrain import METHODS

    assert "entry_vep" in METHODS
    assert plugin_records(["entry_vep"])["entry_vep"]["sha256"] == hashlib.sha256((tmp_path / "entry_vep.py").read_bytes()).hexdigest()


def test_the_docs_plugin_example_trains_resumes_and_its_encoder_serves_frozen(toy, tmp_path):
    from pathlib import Path

    from vep_torchrl.transforms import FrozenEncoder

    example = Path(__file__).resolve().parent.parent / "examples" / "extending" / "vep_wide.py"
    run = tmp_path / "wide"
    assert _pretrain(toy, run, "method=vep_wide", "--plugin", str(example)) == 0
    assert _pretrain(toy, run, "method=vep_wide", "steps=6", "--plugin", str(example), "--resume") == 0
    assert json.loads((run / "summary.json").read_text())["steps"] == 6
    checkpoint = json.loads((run / "encoder" / "config.json").read_text())
    assert checkpoint["method"] == "vep_wide" and checkpoint["step"] == 6 and str(example) in checkpoint["plugins"]
    assert checkpoint["training"]["sampler"] == {} and checkpoint["sampler"]["config"]["v_thresh"] == 0.2
    assert FrozenEncoder(run / "encoder").embed_dim == 64
