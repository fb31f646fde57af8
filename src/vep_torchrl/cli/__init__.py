"""The ``vep`` command line: one command, a subcommand per stage (docs/design.md, The
command line), and its error policy (:func:`main`)."""

from __future__ import annotations

import contextlib
import errno
import os
import signal
import sys
import threading
from pathlib import Path

from ..errors import NoSpaceError
from .commands import DEMO
from .parser import DEBUG_ENV, UsageError, build_parser, parse_args

__all__ = ["DEMO", "build_parser", "main", "parse_args"]


def _one_line(text: str) -> str:
    """``text`` on one line: lines joined by a space after punctuation, else by "; "."""
    out = ""
    for line in (part.strip() for part in text.splitlines()):
        if not line:
            continue
        out = line if not out else out + (" " if out[-1] in ".:;,!?" else "; ") + line
    return out


def _message(err: BaseException) -> str:
    """What ``err`` says, on one line; a ``KeyError``'s own text, not its quoted ``repr``."""
    if isinstance(err, KeyError) and len(err.args) == 1 and isinstance(err.args[0], str):
        text = err.args[0]
        if text and not any(c.isspace() for c in text):  # a bare key, not a sentence
            text = f"missing key {text!r}"
    else:
        text = str(err)
    return _one_line(text) or type(err).__name__


def _debugging(argv: list[str]) -> bool:
    """``--debug``, or ``VEP_DEBUG`` set to 1, true or yes (any case); ``VEP_DEBUG=0`` is off."""
    return os.environ.get(DEBUG_ENV, "").strip().lower() in ("1", "true", "yes") or "--debug" in argv


class _Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the program is, so that it ends a run as Ctrl-C does: every
    ``finally`` and context manager runs (locks released, workers and prefetch threads
    stopped), and what was committed is kept."""


def _terminate(signum, frame) -> None:
    raise _Terminated()


def _end_progress_bars() -> None:
    """Close the progress bars a failed command left open (tqdm's, if it is loaded), so
    that the error starts a line of its own instead of trailing the bar."""
    tqdm = sys.modules.get("tqdm")
    for bar in list(getattr(getattr(tqdm, "tqdm", None), "_instances", ())):
        with contextlib.suppress(Exception):
            bar.close()


def _os_message(err: OSError) -> str:
    """The one line for an OSError: a full disk as the documented no-space line wherever it
    happens, a file name too long without the name's thousands of characters."""
    from ..data.memmap_io import no_space_error

    name = err.filename if isinstance(err.filename, str) else None
    if err.errno == errno.ENOSPC and not isinstance(err, NoSpaceError):
        return str(no_space_error(Path(name).parent if name else Path.cwd(), f" while writing {name}" if name else ""))
    if err.errno == errno.ENAMETOOLONG and name:
        longest = max(Path(name).parts, key=len)
        return (f"a file name is too long ({len(longest)} characters in {name[:60]!r}...; file systems take 255 bytes): "
                "choose a shorter path, run_dir or key")
    return _message(err)


class _QuietPipe:
    """``sys.stdout`` or ``sys.stderr`` for the length of a command, made quiet once its
    reader has gone (``vep inspect D | head``): the first ``BrokenPipeError`` points the
    descriptor at ``/dev/null`` (what Python's documentation of ``SIGPIPE`` recommends)
    and later writes go nowhere, so that the command finishes its work and exits with its
    own status, without ``[Errno 32]`` or a traceback at exit. Text the stream cannot encode
    (a lone surrogate that a config's ``"\\ud800"`` escape made) goes out as its escape."""

    def __init__(self, stream):
        self._stream = stream
        self.broken = False

    def _quiet(self) -> None:
        self.broken = True
        with contextlib.suppress(Exception):
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, self._stream.fileno())
            os.close(devnull)

    def write(self, text):
        if not self.broken:
            try:
                try:
                    return self._stream.write(text)
                except UnicodeEncodeError:  # a lone surrogate a config's YAML escape made: shown as its escape
                    encoding = getattr(self._stream, "encoding", None) or "utf-8"
                    return self._stream.write(text.encode(encoding, "backslashreplace").decode(encoding))
            except BrokenPipeError:
                self._quiet()
        return len(text)

    def flush(self) -> None:
        if not self.broken:
            try:
                self._stream.flush()
            except BrokenPipeError:
                self._quiet()

    def __getattr__(self, name):
        return getattr(self._stream, name)


def main(argv: list[str] | None = None) -> int:
    """Run the ``vep`` command; returns the exit status.

    Every error is one line on stderr, ``error: <what is wrong and what to do>``: exit 2 for
    bad arguments or config (argparse errors, ``ValueError``, ``KeyError``, ``TypeError``,
    ``FileNotFoundError``, ``FileExistsError``, ``NotADirectoryError``, YAML errors), 1 for
    failures while running (:mod:`vep_torchrl.errors`, other ``OSError`` and
    ``RuntimeError``, and anything unexpected), 130 on Ctrl-C and 143 on SIGTERM (both end
    the run the same way, keeping what was committed). ``--debug`` (before or after the
    subcommand) or ``VEP_DEBUG=1`` (``true``, ``yes``) re-raises instead, showing the
    traceback. ``--help`` prints the help and exits through argparse (``SystemExit(0)``).
    Output into a pipe whose reader has gone (``vep inspect D | head``) is dropped quietly:
    the command finishes and exits with its own status.

    Args:
        argv: the arguments after ``vep`` (default: ``sys.argv[1:]``).

    Returns:
        The exit status: 0 on success, 1 or 2 on an error (printed on stderr, not raised).

    Examples:
        >>> import tempfile
        >>> from vep_torchrl import make_toy_dataset
        >>> from vep_torchrl.cli import main
        >>> data = make_toy_dataset(1, 2, track=4, max_steps=10, size=36, path=tempfile.mkdtemp())
        >>> main(["values", str(data.path), "--gamma", "0.9"])
        wrote mc_value for 14 frames (4 with value > 0, max 1) to .../values
        0
        >>> main(["inspect", str(data.path)])
        frames 14  episodes 2  frame shape (1, 36, 36)
        keys: episode, mc_value, next/done, ..., pixels, state, step, task
        task                    frames episodes   ep len   return  rewarded ep w/ rew    valued
        toy_0                       14        2      7.0     0.50         1         1         4
        ...
        values: {"binarize": true, "gamma": 0.9, "normalize": false, "reset_on_reward": false}
        ...
        valid: no problems found
        0

        A bad argument or a missing dataset is one ``error:`` line on stderr and exit 2:

        >>> main(["inspect", tempfile.mkdtemp()])
        2
        >>> main(["inspect", str(data.path), "--bins", "many"])
        2
    """
    out, err = sys.stdout, sys.stderr
    sys.stdout, sys.stderr = _QuietPipe(out), _QuietPipe(err)
    try:
        return _main(argv)
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        sys.stdout, sys.stderr = out, err


def _main(argv: list[str] | None) -> int:
    import yaml

    argv = list(sys.argv[1:] if argv is None else argv)
    debug = _debugging(argv)
    try:
        args = parse_args(argv)
    except UsageError as err:
        print(f"error: {_message(err)}", file=sys.stderr)
        return 2
    debug = debug or bool(getattr(args, "debug", False))
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _terminate) if main_thread else None
    try:
        from ..plugins import load_entry_points, load_plugins

        load_entry_points()  # installed packages' plugins, for every command
        load_plugins(args.plugins)  # configured commands read them again from their config, to record them
        return args.func(args)
    except KeyboardInterrupt as err:
        if debug:
            raise
        how = "terminated (SIGTERM)" if isinstance(err, _Terminated) else "interrupted (Ctrl-C)"
        _end_progress_bars()
        print(f"error: {how}; what was committed is kept: pretrain, train and collect continue with "
              "--resume, experiment by running it again", file=sys.stderr)
        return 128 + signal.SIGTERM if isinstance(err, _Terminated) else 130
    except (FileNotFoundError, FileExistsError, NotADirectoryError, IsADirectoryError, ValueError, KeyError, TypeError,
            yaml.YAMLError) as err:
        if debug:
            raise
        _end_progress_bars()
        print(f"error: {_message(err)}", file=sys.stderr)
        return 2
    except (OSError, RuntimeError) as err:  # vep_torchrl.errors.*, a full disk, a lock held elsewhere...
        if debug:
            raise
        _end_progress_bars()
        print(f"error: {_os_message(err) if isinstance(err, OSError) else _message(err)}", file=sys.stderr)
        return 1
    except Exception as err:
        if debug:
            raise
        _end_progress_bars()
        print(f"error: unexpected {type(err).__name__}: {_message(err)} (rerun with --debug for the traceback)",
              file=sys.stderr)
        return 1
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, previous)
