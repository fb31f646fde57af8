"""Property tests: random specs (behaviour policies, augmentations, losses, samplers, probe
and optimizer settings) thrown at the validators and at ``vep pretrain``.

Each draw must end in one of two ways: a clean run (the object is built and works on a
batch; the command writes its outputs), or one ``ValueError`` line that names the section
at fault, with nothing left on disk. Never another exception (a ``TypeError`` from deep in
the code is a traceback the user cannot act on), never more than one line, never a hang
(each draw runs under an alarm). Hypothesis draws derandomised, so a failure replays.
"""

from __future__ import annotations

import contextlib
import json
import math
import signal

import numpy as np
import torch
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from vep_torchrl import PretrainConfig
from vep_torchrl.cli import main
from vep_torchrl.collect import make_policy
from vep_torchrl.pretrain import METHODS
from vep_torchrl.transforms.augment import make_augmentation

#: derandomised (every run draws the same examples), no deadline (a loaded CI machine), a
#: function-scoped fixture reused across draws on purpose (each draw cleans up after itself)
FAST = settings(max_examples=150, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
SLOW = settings(FAST, max_examples=12)

#: values a user (or a broken generator of configs) might write anywhere
SCALARS = st.one_of(
    st.none(), st.booleans(), st.integers(-(2**70), 2**70), st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=8), st.sampled_from([0, 1, 2, 4, 0.5, 0.1, -1, 1e-3, 1e9, "nan", ".inf", "auto", "cpu", "", "none"]),
)
VALUES = st.recursive(SCALARS, lambda inner: st.lists(inner, max_size=3) | st.dictionaries(
    st.one_of(st.text(max_size=6), st.integers(-3, 3)), inner, max_size=3), max_leaves=5)


def keys(real: list[str]) -> st.SearchStrategy:
    """The real keys, near misses of them, and anything."""
    return st.one_of(st.sampled_from(real), st.sampled_from([k[:-1] for k in real if len(k) > 1] + [k.upper() for k in real]),
                     st.text(max_size=6), st.integers(-2, 2))


def specs(real: list[str], kinds: list | None = None, values: st.SearchStrategy = VALUES) -> st.SearchStrategy:
    """Mappings over ``real`` keys (and others) with hostile values; ``kinds``: the ``kind``
    entry, mostly a real one."""
    body = st.dictionaries(keys(real), values, max_size=4)
    if kinds is None:
        return body
    kind = st.one_of(st.sampled_from(kinds), VALUES)
    return st.one_of(st.builds(lambda k, b: {**b, "kind": k}, kind, body), body)


@contextlib.contextmanager
def deadline(seconds: int):
    """Fail a draw that runs longer than ``seconds`` (a hang), from the main thread's alarm."""
    def expired(signum, frame):
        raise AssertionError(f"a draw ran longer than {seconds} s: a hang")
    previous = signal.signal(signal.SIGALRM, expired)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def assert_one_line(err: ValueError, *names: str) -> None:
    text = str(err)
    assert text and "\n" not in text, f"not one line: {text!r}"
    assert any(name in text for name in names), f"{text!r} names none of {names}"


# -- behaviour policies ------------------------------------------------------------------------

POLICY_KEYS = ["repeat", "run", "epsilon", "temperature", "checkpoint", "device", "horizon", "rollouts", "components",
               "weights"]
POLICY_KINDS = ["random", "sticky", "epsilon_greedy", "softmax", "planner", "mixture"]
POLICIES = st.recursive(
    specs(POLICY_KEYS, POLICY_KINDS),
    lambda inner: st.builds(lambda parts, weights: {"kind": "mixture", "components": parts, "weights": weights},
                            st.lists(inner, min_size=0, max_size=3),
                            st.one_of(st.lists(st.one_of(st.floats(allow_nan=True), st.integers(-2, 5)), max_size=3), VALUES)),
    max_leaves=4,
)


@FAST
@given(spec=POLICIES)
def test_a_random_policy_spec_is_a_working_policy_or_one_line(spec, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # a spec's "run" names a folder: none of the test's
    with deadline(10):
        try:
            policy = make_policy(spec, 3, np.random.default_rng(0))
        except ValueError as err:
            assert_one_line(err, "policy", "planner", "mixture", "sticky", "repeat", "weights", "agent", "run", "device",
                            "checkpoint", "epsilon", "temperature")
            return
        except FileNotFoundError as err:  # an agent spec whose run does not exist: the CLI's one line
            assert "\n" not in str(err) and str(err)
            return
        if spec.get("kind") in ("random", "sticky", "mixture") and "planner" not in json.dumps(spec, default=str):
            policy.begin(np.ones(3, dtype=bool))
            actions = np.asarray(policy.act(None))
            assert actions.shape == (3,) and ((actions >= 0) & (actions < 6)).all()


# -- augmentations -----------------------------------------------------------------------------

@FAST
@given(spec=specs(["pad"], ["none", "shift"], values=st.one_of(VALUES, st.integers(0, 20))))
def test_a_random_augment_spec_shifts_a_batch_or_is_one_line(spec):
    with deadline(10):
        try:
            augment = make_augmentation(spec, seed=0)
        except ValueError as err:
            assert_one_line(err, "augment")
            return
        if augment is None:
            return
        frames = torch.randint(0, 256, (4, 3, 3, 36, 36), dtype=torch.uint8)
        try:
            shifted = augment._apply_transform(frames)
        except ValueError as err:  # a pad too large for these frames: refused by name
            assert_one_line(err, "pad")
            return
        assert shifted.shape == frames.shape and shifted.dtype == torch.uint8


# -- pretraining sections: loss, sampler, probe, optimizer, augment -----------------------------

def _keywords(target) -> list[str]:
    import inspect

    return [p for p in inspect.signature(target).parameters if p not in ("self", "encoder")]


#: the built-in methods (other tests register plugins' methods in the same worker: the draws
#: would then depend on which tests ran before)
BUILT_IN = ["som", "tcn", "vep", "vep_eq1", "vep_infonce", "vep_temporal", "vip", "vr"]
LOSS_KEYS = sorted({k for m in BUILT_IN for k in _keywords(METHODS[m].loss)})
SAMPLER_KEYS = sorted({k for m in BUILT_IN for k in _keywords(METHODS[m].sampler)})
PROBE_KEYS = ["every", "held_out", "frames_per_task", "seed", "unseen", "triplets"]
OPTIMIZER_KEYS = ["name", "lr", "betas", "weight_decay", "eps", "amsgrad"]
SECTIONS = st.one_of(
    st.tuples(st.just("loss"), specs(LOSS_KEYS)),
    st.tuples(st.just("sampler"), specs(SAMPLER_KEYS)),
    st.tuples(st.just("probe"), specs(PROBE_KEYS)),
    st.tuples(st.just("optimizer"), specs(OPTIMIZER_KEYS)),
    st.tuples(st.just("augment"), specs(["pad"], ["none", "shift"])),
)


@FAST
@given(method=st.sampled_from(BUILT_IN), section=SECTIONS)
@example(method="som", section=("probe", {"ever": None, 0: None}))  # found here: sorting text with an integer key
def test_a_random_pretraining_section_validates_or_is_one_line_naming_it(method, section):
    name, spec = section
    with deadline(10):
        try:
            PretrainConfig.from_dict({"method": method, name: spec}).validate()
        except ValueError as err:
            assert_one_line(err, name, method)


@SLOW
@given(method=st.sampled_from(BUILT_IN), section=SECTIONS)
@example(method="vep", section=("augment", {"kind": "shift", "pad": 2}))  # and runs that go through, every time
@example(method="tcn", section=("optimizer", {"name": "adamw", "lr": 3e-4}))
@example(method="vr", section=("probe", {"every": 1, "frames_per_task": 10}))
def test_vep_pretrain_with_a_random_section_runs_or_refuses_in_one_line_leaving_nothing(method, section, small_toy, tmp_path,
                                                                                       capsys):
    name, spec = section
    run = tmp_path / "run"
    override = f"{name}={json.dumps(spec, default=str)}"  # JSON is YAML; NaN and Infinity arrive as strings
    with deadline(60):
        rc = main(["pretrain", f"dataset={small_toy}", f"run_dir={run}", f"method={method}", "steps=1", "batch_size=8",
                   "device=cpu", "threads=1", "probe.every=0", override])
    err = capsys.readouterr().err
    if rc == 0:
        assert (run / "encoder").is_dir() and (run / "summary.json").is_file()
        summary = json.loads((run / "summary.json").read_text())
        assert summary["steps"] == 1 and math.isfinite(summary["final"]["loss"])
    else:
        assert rc == 2, f"rc {rc}: {err}"
        assert err.startswith("error: ") and err.count("\n") == 1, err
        assert "unexpected" not in err and "Traceback" not in err, err
        assert not run.exists(), f"a refused run left {sorted(p.name for p in run.rglob('*'))}"
    import shutil

    shutil.rmtree(run, ignore_errors=True)
