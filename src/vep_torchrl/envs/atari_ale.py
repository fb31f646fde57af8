"""One Atari shooter on its own ``ale_py.ALEInterface``: the frames of :class:`AtariShooterEnv`,
plus the emulator's RAM and snapshots of its state.

Collection needs what ale-py's C++ ``AtariVectorEnv`` (behind ``AtariShooterEnv``) does not
expose: the 128 bytes of RAM, the simulator state stored beside each frame, and
``cloneState`` / ``restoreState``, which let a planner look ahead from the real state and
come back to it. :class:`AtariShooterPlayer` repeats the vector env's preprocessing step for
step (ale-py 0.12.1, ``src/ale/vector/preprocessed_env.cpp``), so that a dataset collected
with it holds frames made exactly as those an agent trained in ``AtariShooterEnv`` sees:
the same actions from the same state give the same frames, byte for byte
(``tests/test_atari.py`` plays both side by side):

- frame skip 4, the reward summed over the skipped frames, unclipped;
- the last two emulator frames captured in grayscale (``getScreenGrayscale``) and
  max-pooled in place into the first buffer. An episode ending within a step stops it at
  once, before that frame is captured, so the end frame pools what the buffers still hold
  (the C++ loop breaks before its capture too);
- the pooled 210x160 frame resized to 84x84 as ``cv::resize(..., INTER_AREA)`` does
  (:class:`AreaResize`);
- a reset plays a uniform ``0 .. noop_max - 1`` no-ops, each one *emulator frame* (the C++
  env's meaning, not gymnasium's agent steps), and its frame is the screen pooled with a
  black one. The count is drawn from the player's numpy generator, not the C++ env's
  ``std::mt19937``: the same distribution, other draws;
- ``max_episode_frames`` counts emulator frames after the no-ops, and truncates;
- sticky actions as ALE's: at each emulator frame, with probability ``sticky_actions`` the
  previous frame's action again. They are drawn here, not by ALE: ALE keeps the previous
  action outside the state it clones, so after a restore its next sticky repeat would be
  the look-ahead's last action, not the real one. With ``sticky_actions > 0`` the frames
  are therefore the vector env's in distribution, not draw for draw.

ale-py's Python bindings hold the GIL while emulating, so players do not step in parallel
on threads; collection plays in worker processes instead (``vep collect --workers``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .atari import shooter_game

__all__ = ["AreaResize", "AtariShooterPlayer", "PlayerSnapshot"]


def _area_taps(src: int, dst: int) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's ``computeResizeAreaTab`` for one axis: for each output index, the source
    indices it overlaps and their float32 overlap weights, in OpenCV's order (a partial
    cell, the whole cells, a partial cell), padded to the longest with weight 0."""
    scale = src / dst
    taps = []
    for d in range(dst):
        lo, hi = d * scale, d * scale + scale
        width = min(scale, src - lo)
        first, last = math.ceil(lo), min(math.floor(hi), src - 1)
        first = min(first, last)
        cell = [(first - 1, (first - lo) / width)] if first - lo > 1e-3 else []
        cell += [(s, 1.0 / width) for s in range(first, last)]
        if hi - last > 1e-3:
            cell.append((last, min(hi - last, 1.0, width) / width))
        taps.append(cell)
    index = np.zeros((max(map(len, taps)), dst), dtype=np.intp)
    weight = np.zeros(index.shape, dtype=np.float32)
    for d, cell in enumerate(taps):
        for k, (s, w) in enumerate(cell):
            index[k, d], weight[k, d] = s, np.float32(w)
    return index, weight


class AreaResize:
    """``cv::resize(img, (height, width), interpolation=INTER_AREA)`` of a uint8 grayscale
    image to a smaller size, bit for bit, in numpy.

    OpenCV (on its path for non-integer scale factors, which 210x160 -> 84x84 takes; integer
    factors take an integer fast path, not reproduced here) sums each row's weighted pixels
    in float32, one overlapping source pixel after the other, then the weighted rows the
    same way, and rounds to nearest even (``saturate_cast<uchar>``). A weight-matrix product
    adds the same terms in another order (or fused), so its sums can land on the other side
    of a .5 and round the other way (1 pixel in 1,400 of SpaceInvaders frames); so the
    precomputed overlap weights are applied here as per-tap tables, each tap one vectorised
    multiply-add in OpenCV's order. The weights of a pixel sum to 1: no clamping needed.
    """

    def __init__(self, src_hw: tuple[int, int], dst_hw: tuple[int, int]):
        (sh, sw), (dh, dw) = src_hw, dst_hw
        if dh > sh or dw > sw:
            raise ValueError(f"AreaResize only shrinks (INTER_AREA upscales bilinearly), got {src_hw} -> {dst_hw}.")
        self.src_hw = (sh, sw)
        self._xi, xw = _area_taps(sw, dw)
        self._yi, yw = _area_taps(sh, dh)
        self._xw, self._yw = xw[:, :, None], yw[:, :, None]
        self._rows = np.empty((len(self._xi), dw, sh), dtype=np.float32)  # per x tap: [x, y]
        self._cols = np.empty((len(self._yi), dh, dw), dtype=np.float32)  # per y tap: [y, x]

    def __call__(self, image: np.ndarray) -> np.ndarray:
        if image.shape != self.src_hw or image.dtype != np.uint8:
            raise ValueError(f"AreaResize expects a uint8 image of shape {self.src_hw}, got {image.dtype} {image.shape}.")
        np.multiply(np.ascontiguousarray(image.T)[self._xi], self._xw, out=self._rows)
        across = self._rows[0]
        for tap in self._rows[1:]:
            across = across + tap  # each output column: its source columns, left to right
        np.multiply(np.ascontiguousarray(across.T)[self._yi], self._yw, out=self._cols)
        down = self._cols[0]
        for tap in self._cols[1:]:
            down = down + tap  # each output row: its source rows, top to bottom
        return np.rint(down).astype(np.uint8)


@dataclass(frozen=True)
class PlayerSnapshot:
    """Everything a step depends on: the emulator, the sticky actions' generator and
    previous action, the episode's emulator frames and the two capture buffers (an episode
    ending early in a step pools what they hold).

    Made by :meth:`AtariShooterPlayer.clone`, handed back to :meth:`AtariShooterPlayer.restore`.

    Args:
        ale: the emulator's state (``ale_py.ALEState``, from ``cloneState``).
        rng: the state of the player's numpy bit generator.
        last: the previous emulator frame's action (``ale_py.Action``), which a sticky
            action repeats.
        elapsed: the episode's emulator frames so far (after the no-op start).
        buffers: uint8 ``[2, 210, 160]``, the two grayscale capture buffers.

    Examples:
        >>> from vep_torchrl.envs import AtariShooterPlayer, PlayerSnapshot
        >>> player = AtariShooterPlayer("DemonAttack", seed=0)
        >>> _ = player.reset()
        >>> snapshot = player.clone()
        >>> isinstance(snapshot, PlayerSnapshot), snapshot.elapsed, snapshot.buffers.shape
        (True, 0, (2, 210, 160))
        >>> first = [player.step(1)[0] for _ in range(3)]
        >>> player.restore(snapshot)
        >>> again = [player.step(1)[0] for _ in range(3)]
        >>> all((a == b).all() for a, b in zip(first, again))
        True
    """

    ale: object  # ale_py.ALEState
    rng: dict
    last: object  # ale_py.Action
    elapsed: int
    buffers: np.ndarray


class AtariShooterPlayer:
    """One copy of a shooter game, stepped on the six shared actions, with frames identical
    to :class:`AtariShooterEnv`'s (see the module docstring), RAM and snapshots.

    Args:
        game: a suite game (see :data:`SHOOTER_GAMES`).
        seed: seeds the no-op starts and the sticky actions (and the emulator).
        sticky_actions: ALE's repeat-action probability (drawn here: see the module docstring).
        frame_skip, noop_max, image_size, max_episode_frames: as in :class:`AtariShooterEnv`.

    Examples:
        >>> import torch
        >>> from vep_torchrl.envs import AtariShooterEnv, AtariShooterPlayer
        >>> player = AtariShooterPlayer("Phoenix", seed=0, noop_max=0)
        >>> frame = player.reset()
        >>> frame.shape, frame.dtype, player.ram().shape
        ((84, 84), dtype('uint8'), (128,))
        >>> frame, reward, terminated, truncated = player.step(1)  # FIRE
        >>> reward, terminated, truncated
        (0.0, False, False)

        The same frames as the vector env's, byte for byte:

        >>> env = AtariShooterEnv("Phoenix", 1, noop_max=0)
        >>> first = env.reset()
        >>> twin = AtariShooterPlayer("Phoenix", seed=0, noop_max=0)
        >>> torch.equal(first["pixels"][0, 0], torch.from_numpy(twin.reset()))
        True
        >>> env.close()
    """

    def __init__(self, game: str, seed: int, *, sticky_actions: float = 0.0, frame_skip: int = 4, noop_max: int = 30,
                 image_size: int = 84, max_episode_frames: int = 108_000):
        import ale_py

        self.game = shooter_game(game)
        if not 0.0 <= sticky_actions < 1.0:
            raise ValueError(f"sticky_actions is a probability in [0, 1), got {sticky_actions}.")
        if frame_skip < 1 or noop_max < 0 or max_episode_frames < 1:
            raise ValueError(f"frame_skip and max_episode_frames must be >= 1 and noop_max >= 0, "
                             f"got {frame_skip}, {max_episode_frames}, {noop_max}.")
        self.frame_skip, self.noop_max, self.max_episode_frames = int(frame_skip), int(noop_max), int(max_episode_frames)
        self.sticky_actions = float(sticky_actions)
        seed = int(seed) % 2**31  # ALE seeds are 32-bit signed ints
        self._rng = np.random.default_rng(seed)
        self._ale = ale_py.ALEInterface()
        self._ale.setLoggerMode(ale_py.LoggerMode.Error)
        self._ale.setInt("random_seed", seed)
        self._ale.setFloat("repeat_action_probability", 0.0)
        self._ale.loadROM(ale_py.roms.get_rom_path(self.game.rom))
        minimal = self._ale.getMinimalActionSet()
        self._actions = [minimal[i] for i in self.game.actions]
        self._noop = self._last = ale_py.Action.NOOP
        self._buffers = np.zeros((2, *self._ale.getScreenDims()), dtype=np.uint8)
        self._resize = AreaResize(self._buffers.shape[1:], (image_size, image_size))
        self._elapsed = 0

    def reset(self) -> np.ndarray:
        """Start an episode (after the no-op start); returns its first frame, uint8 ``[84, 84]``."""
        self._ale.reset_game()
        self._last = self._noop  # as ALE's reset: the no-ops and the first sticky repeat are NOOP
        for _ in range(int(self._rng.integers(self.noop_max)) if self.noop_max else 0):
            self._ale.act(self._noop)
            if self._ale.game_over(with_truncation=False):
                self._ale.reset_game()
        self._ale.getScreenGrayscale(self._buffers[0])
        self._buffers[1] = 0
        self._elapsed = 0
        return self._frame()

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool]:
        """One agent step of shared action ``action``: ``(frame, reward, terminated,
        truncated)``; after either, :meth:`reset` starts the next episode."""
        reward = self._play(action, capture=True)
        terminated = self._ale.game_over(with_truncation=False)
        return self._frame(), reward, terminated, not terminated and self._elapsed >= self.max_episode_frames

    def advance(self, action: int) -> tuple[float, bool]:
        """One agent step without capturing frames (a look-ahead's): ``(reward, ended)``."""
        reward = self._play(action, capture=False)
        return reward, self._ale.game_over(with_truncation=False) or self._elapsed >= self.max_episode_frames

    def _play(self, action: int, capture: bool) -> float:
        ale, act, reward = self._ale, self._actions[action], 0
        for left in range(self.frame_skip, 0, -1):
            if not self.sticky_actions or self._rng.random() >= self.sticky_actions:
                self._last = act
            reward += ale.act(self._last)
            self._elapsed += 1
            if ale.game_over(with_truncation=False) or self._elapsed >= self.max_episode_frames:
                break
            if capture and left <= 2:
                ale.getScreenGrayscale(self._buffers[left - 1])
        return float(reward)

    def _frame(self) -> np.ndarray:
        np.maximum(self._buffers[0], self._buffers[1], out=self._buffers[0])
        return self._resize(self._buffers[0])

    def ram(self) -> np.ndarray:
        """The emulator's RAM now, uint8 ``[128]`` (a copy)."""
        return self._ale.getRAM()

    def clone(self) -> PlayerSnapshot:
        """A snapshot of this player; :meth:`restore` returns to it exactly."""
        # ALE's own generator serves only its sticky actions (off here), so it needs no saving
        return PlayerSnapshot(self._ale.cloneState(), self._rng.bit_generator.state, self._last,
                              self._elapsed, self._buffers.copy())

    def restore(self, snapshot: PlayerSnapshot) -> None:
        self._ale.restoreState(snapshot.ale)
        self._rng.bit_generator.state = snapshot.rng
        self._last, self._elapsed = snapshot.last, snapshot.elapsed
        np.copyto(self._buffers, snapshot.buffers)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(game={self.game.name!r})"
