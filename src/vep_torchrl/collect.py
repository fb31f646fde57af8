"""``vep collect``: suboptimal, unlabeled data from behaviour policies in Atari shooters and
in city navigation (:func:`collect_street_nav`, at the end of this module).

Each game is a task. ``num_envs`` copies of it step together (``AtariShooterEnv``); every
finished episode is written whole (pixels, unclipped rewards, terminated / truncated; no
actions) through :class:`OfflineDatasetWriter`, whose chunks are committed atomically, so
an interrupted run keeps every finished chunk and ``resume=True`` redoes only the missing
(or damaged) ones: a game is played in segments of ``chunk_frames`` frames, each from its
own seed, so a resumed collection equals an uninterrupted one (with one worker). Episodes still running when a game's budget is reached are dropped: a
dataset holds whole episodes only. ``workers > 1`` plays in several processes.

Behaviour policies act on the six shared actions:

- ``{"kind": "random"}``: uniform;
- ``{"kind": "sticky", "repeat": 0.8}``: repeat the previous action with that
  probability, else draw uniformly (longer moves, as a human-like random player);
- ``{"kind": "epsilon_greedy", "run": DIR, "epsilon": 0.1}``: the most likely action of a
  trained ``vep train`` agent, a uniform one with probability epsilon;
- ``{"kind": "softmax", "run": DIR, "temperature": 1.0}``: the agent's action
  distribution, its logits divided by the temperature;
- both take ``"checkpoint": FRAMES`` (a kept snapshot of the run, e.g. a weaker early one;
  default the newest), and ``{task}`` in ``DIR`` names the game being played, so that one
  spec plays every game with that game's own agent (``runs/agents/{task}``);
- ``{"kind": "mixture", "components": [spec, ...], "weights": [w, ...]}``: each episode
  is played by one component, drawn with those weights.

A trained agent sees what it saw in training: each frame embedded by its encoder and the
last ``num_frames`` embeddings concatenated, repeated at an episode's first frame (as
``CatFrames`` pads).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from .data.schema import TaskInfo
from .data.writer import OfflineDatasetWriter
from .envs import SHOOTER_ACTIONS, AtariShooterEnv, shooter_game

__all__ = ["ANT_POLICIES", "NAV_POLICIES", "BehaviourPolicy", "collect_ant_maze", "collect_atari", "collect_street_nav", "make_policy", "nav_episodes", "play_episodes"]


class BehaviourPolicy:
    """Actions for ``num_envs`` envs from a seeded numpy generator; ``begin(mask)`` marks
    the envs whose episodes start now, ``act(pixels)`` gets their current frames."""

    def __init__(self, num_envs: int, rng: np.random.Generator):
        self.num_envs, self.rng = num_envs, rng

    def begin(self, mask: np.ndarray) -> None:
        """Called with the envs starting an episode (all of them first)."""

    def act(self, pixels: torch.Tensor) -> np.ndarray:
        raise NotImplementedError


class _Random(BehaviourPolicy):
    def act(self, pixels: torch.Tensor) -> np.ndarray:
        return self.rng.integers(0, len(SHOOTER_ACTIONS), self.num_envs)


class _Sticky(BehaviourPolicy):
    def __init__(self, num_envs: int, rng: np.random.Generator, repeat: float):
        super().__init__(num_envs, rng)
        if not 0.0 <= repeat < 1.0:
            raise ValueError(f"a sticky policy's repeat is a probability in [0, 1), got {repeat}.")
        self.repeat = repeat
        self.last = self.rng.integers(0, len(SHOOTER_ACTIONS), num_envs)

    def begin(self, mask: np.ndarray) -> None:
        self.last[mask] = self.rng.integers(0, len(SHOOTER_ACTIONS), int(mask.sum()))

    def act(self, pixels: torch.Tensor) -> np.ndarray:
        fresh = self.rng.integers(0, len(SHOOTER_ACTIONS), self.num_envs)
        keep = self.rng.random(self.num_envs) < self.repeat
        self.last = np.where(keep, self.last, fresh)
        return self.last.copy()


class _Mixture(BehaviourPolicy):
    def __init__(self, num_envs: int, rng: np.random.Generator, components: list[BehaviourPolicy], weights: Sequence[float]):
        super().__init__(num_envs, rng)
        w = np.asarray(weights, dtype=np.float64)
        if len(w) != len(components) or not len(w) or (w < 0).any() or w.sum() <= 0:
            raise ValueError(f"a mixture needs one non-negative weight per component (not all 0), got {list(weights)}.")
        self.components, self.p = components, w / w.sum()
        self.which = np.zeros(num_envs, dtype=np.int64)

    def begin(self, mask: np.ndarray) -> None:
        self.which[mask] = self.rng.choice(len(self.components), size=int(mask.sum()), p=self.p)
        for c in self.components:
            c.begin(mask)

    def act(self, pixels: torch.Tensor) -> np.ndarray:
        actions = np.stack([c.act(pixels) for c in self.components])
        return actions[self.which, np.arange(self.num_envs)]


class _Agent(BehaviourPolicy):
    """A trained ``vep train`` agent, epsilon-greedy (``temperature is None``) or softmax."""

    def __init__(self, num_envs: int, rng: np.random.Generator, run: str, epsilon: float | None, temperature: float | None,
                 checkpoint: int | None = None, game: str | None = None):
        from .rl.train import load_trained

        super().__init__(num_envs, rng)
        if epsilon is not None and not 0.0 <= epsilon <= 1.0:
            raise ValueError(f"epsilon is a probability in [0, 1], got {epsilon}.")
        if temperature is not None and temperature <= 0:
            raise ValueError(f"a softmax temperature must be > 0, got {temperature}.")
        if "{task}" in run:
            if game is None:
                raise ValueError(f"the agent run {run!r} names {{task}}, but no game is being played here.")
            run = run.replace("{task}", game)
        ppo, config = load_trained(run, frames=checkpoint)
        family, trained_on = config.env_family()
        if family != "atari":
            raise ValueError(f"{run} was trained on {config.env}, not on an Atari shooter: its actions mean nothing here.")
        if game is not None and shooter_game(trained_on).name != shooter_game(game).name:
            raise ValueError(f"{run} was trained on {trained_on}, not on {game}: use that game's agent "
                             "(a run path with {task} picks each game's own).")
        self.encoder, self.head = ppo.encoder.eval(), ppo.policy_head.eval()
        self.num_frames, self.epsilon, self.temperature = ppo.config.num_frames, epsilon, temperature
        self.stack: torch.Tensor | None = None
        self.fresh = np.ones(num_envs, dtype=bool)

    def begin(self, mask: np.ndarray) -> None:
        self.fresh |= mask

    @torch.no_grad()
    def act(self, pixels: torch.Tensor) -> np.ndarray:
        emb = self.encoder(pixels).unsqueeze(1)  # [N, 1, D]
        repeated = emb.expand(-1, self.num_frames, -1)
        shifted = repeated if self.stack is None else torch.cat([self.stack[:, 1:], emb], dim=1)
        self.stack = torch.where(torch.from_numpy(self.fresh)[:, None, None], repeated, shifted)
        self.fresh[:] = False
        logits = self.head(self.stack.flatten(1)).double()
        if self.temperature is None:
            greedy = logits.argmax(-1).numpy()
            explore = self.rng.random(self.num_envs) < self.epsilon
            return np.where(explore, self.rng.integers(0, len(SHOOTER_ACTIONS), self.num_envs), greedy)
        cdf = torch.softmax(logits / self.temperature, -1).cumsum(-1).numpy()
        u = self.rng.random((self.num_envs, 1)) * cdf[:, -1:]
        return np.minimum((cdf < u).sum(-1), len(SHOOTER_ACTIONS) - 1)


def make_policy(spec: dict[str, Any], num_envs: int, rng: np.random.Generator, game: str | None = None) -> BehaviourPolicy:
    """A behaviour policy from its spec (see the module docstring) for ``game`` (which an
    agent spec's ``{task}`` names; ``None`` only checks a spec without ``{task}``)."""
    spec = dict(spec)
    kind = spec.pop("kind", None)
    if kind == "random" and not spec:
        return _Random(num_envs, rng)
    if kind == "sticky" and set(spec) <= {"repeat"}:
        return _Sticky(num_envs, rng, float(spec.get("repeat", 0.8)))
    if kind == "epsilon_greedy" and "run" in spec and set(spec) <= {"run", "epsilon", "checkpoint"}:
        return _Agent(num_envs, rng, str(spec["run"]), float(spec.get("epsilon", 0.1)), None, spec.get("checkpoint"), game)
    if kind == "softmax" and "run" in spec and set(spec) <= {"run", "temperature", "checkpoint"}:
        return _Agent(num_envs, rng, str(spec["run"]), None, float(spec.get("temperature", 1.0)), spec.get("checkpoint"), game)
    if kind == "mixture" and set(spec) == {"components", "weights"}:
        return _Mixture(num_envs, rng, [make_policy(c, num_envs, rng, game) for c in spec["components"]], spec["weights"])
    raise ValueError(
        f"bad behaviour policy {dict(kind=kind, **spec)!r}: use {{kind: random}}, {{kind: sticky, repeat: 0.8}}, "
        "{kind: epsilon_greedy, run: DIR, epsilon: 0.1, checkpoint: FRAMES}, {kind: softmax, run: DIR, temperature: 1.0} "
        "or {kind: mixture, components: [...], weights: [...]}; DIR may hold {task}, the game played."
    )


def play_episodes(
    game: str,
    num_envs: int,
    policy: dict[str, Any],
    seed: Sequence[int] | int,
    *,
    sticky_actions: float = 0.0,
    max_episode_frames: int = 108_000,
) -> Iterator[tuple[torch.Tensor, torch.Tensor, bool]]:
    """Finished episodes of ``game`` under ``policy``, forever: ``(pixels [T, 1, 84, 84],
    unclipped rewards [T], terminated)``; ``seed`` seeds the envs and the policy."""
    rng = np.random.default_rng(seed)
    env = AtariShooterEnv(game, num_envs, sticky_actions=sticky_actions, max_episode_frames=max_episode_frames)
    env.set_seed(int(rng.integers(2**31)))
    actor = make_policy(policy, num_envs, rng, game)
    pixels: list[list[torch.Tensor]] = [[] for _ in range(num_envs)]
    rewards: list[list[float]] = [[] for _ in range(num_envs)]
    try:
        td = env.reset()
        actor.begin(np.ones(num_envs, dtype=bool))
        while True:
            td["action"] = torch.from_numpy(actor.act(td["pixels"]))
            td, following = env.step_and_maybe_reset(td)
            reward = td["next", "raw_reward"].reshape(num_envs).tolist()
            for i in range(num_envs):
                pixels[i].append(td["pixels"][i])
                rewards[i].append(reward[i])
            ended = td["next", "done"].reshape(num_envs).numpy()
            terminated = td["next", "terminated"].reshape(num_envs).numpy()
            for i in np.flatnonzero(ended):
                yield torch.stack(pixels[i]), torch.tensor(rewards[i]), bool(terminated[i])
                pixels[i], rewards[i] = [], []
            if ended.any():
                actor.begin(ended)
            td = following
    finally:
        env.close()


def _worker(produce, kwargs: dict[str, Any], queue, stop) -> None:
    """A collection process: ``produce(**kwargs)``'s episodes onto ``queue`` until ``stop``
    is set (or the parent terminates it); errors go onto the queue too."""
    try:
        for episode in produce(**kwargs):
            if stop.is_set():
                return
            queue.put(episode)
    except Exception as err:  # the parent re-raises it with the task's name
        queue.put(("error", f"{type(err).__name__}: {err}"))


def _episodes_from_workers(produce, task: str, per_worker: list[dict[str, Any]]) -> Iterator[tuple[torch.Tensor, torch.Tensor, bool]]:
    """Episodes of ``produce(**kwargs)`` from one spawned process per entry of
    ``per_worker``, in the order they finish; the workers stop when the consumer closes
    this generator."""
    import torch.multiprocessing as mp

    ctx = mp.get_context("spawn")  # ale-py runs threads: never fork it
    queue, stop = ctx.Queue(), ctx.Event()
    procs = [ctx.Process(target=_worker, args=(produce, kwargs, queue, stop), daemon=True) for kwargs in per_worker]
    for proc in procs:
        proc.start()
    try:
        while True:
            try:
                item = queue.get(timeout=5.0)
            except Exception:  # queue.Empty: check that the workers are alive
                if not any(p.is_alive() for p in procs):
                    raise RuntimeError(f"every collection worker for {task} exited without an episode.") from None
                continue
            if isinstance(item[0], str):
                raise RuntimeError(f"a collection worker for {task} failed: {item[1]}")
            yield item
    finally:
        # the workers hold nothing worth waiting for: only unfinished or unwanted episodes
        stop.set()
        for proc in procs:
            proc.terminate()
            proc.join()


#: the collectors commit their chunks themselves, one per segment (see :func:`_fill`)
_BY_SEGMENT = 1 << 62


def _fill(writer: OfflineDatasetWriter, frames_per_task: int, segment_frames: int, episodes) -> None:
    """Write whole episodes of every task until it holds ``frames_per_task`` frames.

    A task is written in segments of about ``segment_frames`` frames: segment ``j`` of task
    ``t`` is the first episodes of ``episodes(t, j)`` (a fresh stream seeded by ``j``,
    ``(pixels, rewards, terminated)``) that reach the segment's frames, committed as the
    chunk keyed ``t<t>_s<j>``. A resumed run redoes exactly the segments that are not
    committed (never written, or set aside as damaged), so with one worker the same seed
    gives the same dataset, byte for byte, interrupted or not."""
    if writer.finished:  # resumed after the dataset was closed: nothing left to collect
        return
    done = writer.committed_keys()
    n = len(writer.tasks)
    bar = tqdm(total=frames_per_task * n, initial=min(sum(done.values()), frames_per_task * n), desc="collect", unit="frame")
    for task in range(n):
        written, segment = 0, 0
        while written < frames_per_task:
            key = f"t{task:04d}_s{segment:06d}"
            if key in done:
                written += done[key]
            else:
                want, got = min(segment_frames, frames_per_task - written), 0
                source = episodes(task, segment)
                for pixels, rewards, terminated in source:
                    writer.add_episode(pixels, rewards, task=task, terminated=terminated)
                    got += len(rewards)
                    bar.update(len(rewards))
                    if got >= want:
                        break
                source.close()
                writer.flush(key=key)
                written += got
            segment += 1
    bar.close()


def collect_atari(
    path: str,
    games: Sequence[str],
    frames_per_game: int,
    *,
    policy: dict[str, Any] | None = None,
    num_envs: int = 8,
    workers: int = 1,
    sticky_actions: float = 0.0,
    max_episode_frames: int = 108_000,
    chunk_frames: int = 50_000,
    seed: int = 0,
    resume: bool = False,
) -> OfflineDatasetWriter:
    """Collect ``frames_per_game`` frames (whole episodes) of each game into ``path`` and
    close the dataset; returns the closed writer (``OfflineDataset.load(path)`` reads it).

    ``workers > 1`` plays in that many processes (``num_envs`` split between them) and
    writes their episodes in the order they finish: the same seed then gives the same
    episodes per worker, but which of them make the budget depends on timing.
    """
    if frames_per_game < 1 or num_envs < 1:
        raise ValueError(f"frames_per_game and num_envs must be >= 1, got {frames_per_game}, {num_envs}.")
    if workers < 1 or num_envs % workers:
        raise ValueError(f"workers must be >= 1 and divide num_envs ({num_envs}), got {workers}.")
    policy = policy or {"kind": "random"}
    names = [shooter_game(g).name for g in games]
    tasks = [
        TaskInfo(name=n, env=f"AtariShooterEnv({n!r}, sticky_actions={sticky_actions})", behaviour_policy=repr(policy), seed=seed)
        for n in names
    ]
    for name in names:  # a bad spec (or a missing agent) fails before anything is written
        make_policy(policy, 1, np.random.default_rng(0), name)
    writer = OfflineDatasetWriter(
        path, tasks, chunk_frames=_BY_SEGMENT, resume=resume,
        extra_metadata={"collector": "vep collect", "policy": policy, "frames_per_game": frames_per_game,
                        "num_envs": num_envs, "workers": workers, "seed": seed, "chunk_frames": chunk_frames},
    )

    def episodes(task: int, segment: int) -> Iterator[tuple[torch.Tensor, torch.Tensor, bool]]:
        kwargs = {"game": names[task], "num_envs": num_envs, "policy": policy, "seed": [seed, task, segment],
                  "sticky_actions": sticky_actions, "max_episode_frames": max_episode_frames}
        if workers == 1:
            return play_episodes(**kwargs)
        per = [{**kwargs, "num_envs": num_envs // workers, "seed": [*kwargs["seed"], k]} for k in range(workers)]
        return _episodes_from_workers(play_episodes, names[task], per)

    with writer:  # closed when full; on an error the lock is released and the committed chunks stay
        _fill(writer, frames_per_game, chunk_frames, episodes)
    return writer


#: navigation behaviour policies (see :func:`collect_street_nav`)
NAV_POLICIES = ("route", "random")


def nav_episodes(nav, policy: dict[str, Any], rng: np.random.Generator) -> Iterator[tuple[list[np.ndarray], list[float], bool]]:
    """Episodes of a :class:`StreetNav` under a navigation policy spec, forever:
    ``(views, rewards, reached the goal)``."""
    from .envs.street_nav.demonstrator import RouteDemonstrator

    spec = dict(policy)
    kind = spec.pop("kind", None)
    if kind == "route":
        yield from RouteDemonstrator(nav, **spec).episodes(rng)
    elif kind == "random" and not spec:
        while True:
            nav.reset(rng)
            views, rewards, terminated, truncated = [], [], False, False
            while not (terminated or truncated):
                views.append(nav.pixels())
                r, terminated, truncated = nav.step(int(rng.integers(5)))
                rewards.append(r)
            yield views, rewards, terminated
    else:
        raise ValueError(
            f"bad navigation policy {policy!r}: use {{kind: route}} (options waypoints: 2, length: [lo, hi], "
            "completion: 1.0, min_return: 0, max_tries: 200) or {kind: random}."
        )


def _city_episodes(task: str, policy: dict[str, Any], env_kwargs: dict[str, Any], seed: Sequence[int]) -> Iterator[tuple[torch.Tensor, torch.Tensor, bool]]:
    """Episodes of ``policy`` in the city ``task`` as tensors, forever (one collection process)."""
    from .envs.street_nav import build_street_nav

    nav = build_street_nav(task, **env_kwargs)
    for views, rewards, reached in nav_episodes(nav, policy, np.random.default_rng(seed)):
        yield torch.from_numpy(np.stack(views)), torch.tensor(rewards, dtype=torch.float32), reached


def collect_street_nav(
    path: str,
    cities: Sequence[str],
    frames_per_city: int,
    *,
    policy: dict[str, Any] | None = None,
    env_kwargs: dict[str, Any] | None = None,
    workers: int = 1,
    chunk_frames: int = 50_000,
    seed: int = 0,
    resume: bool = False,
) -> OfflineDatasetWriter:
    """Collect ``frames_per_city`` frames (whole episodes) of navigation demonstrations in
    each city into ``path``, one task per city, and close the dataset.

    ``policy`` is ``{kind: route, ...}`` (the authors' generator: shortest paths through
    two random waypoints from starts within r hops of the source; the options ``length``,
    ``completion`` and ``min_return`` are the paper's data-quality dials, see
    :class:`RouteDemonstrator`) or ``{kind: random}`` (uniform actions until the horizon).
    ``env_kwargs`` reach :func:`build_street_nav` (``start_radius``, ``milestones``,
    ``displacement``, ``city_seed``, ``max_steps``, ``cache``, ...). Frames are RGB
    ``[3, 84, 84]``; rewards are the MDP's milestones. ``workers > 1`` plays in that many
    processes, each from its own seed, writing episodes in the order they finish.
    """
    from .envs.street_nav import build_street_nav, canonical_city

    if frames_per_city < 1 or workers < 1:
        raise ValueError(f"frames_per_city and workers must be >= 1, got {frames_per_city}, {workers}.")
    policy = policy or {"kind": "route"}
    env_kwargs = dict(env_kwargs or {})
    names = [canonical_city(c) for c in cities]
    probe = build_street_nav(names[0], **env_kwargs)  # bad settings fail before anything is written
    next(nav_episodes(probe, policy, np.random.default_rng(0)))
    return _collect_tasks(path, names, frames_per_city, _city_episodes, env="StreetNavEnv", benchmark="nav", policy=policy,
                          env_kwargs=env_kwargs, workers=workers, chunk_frames=chunk_frames, seed=seed, resume=resume)

#: ant-maze behaviour policies (see :func:`collect_ant_maze`)
ANT_POLICIES = ("trot", "follower", "random")


def _ant_policy(policy: dict[str, Any]) -> tuple[str, dict[str, Any]]:
    spec = dict(policy)
    kind = spec.pop("kind", None)
    options = {"trot": {"detour", "noise"}, "follower": {"run", "checkpoint", "detour", "noise"}, "random": set()}.get(kind)
    if options is None or not set(spec) <= options or (kind == "follower" and "run" not in spec):
        raise ValueError(f"bad ant-maze policy {policy!r}: use {{kind: trot}} (options detour: 0.0, noise: 0.0), "
                         "{kind: follower, run: <a vep train env=antgoto:... run>} (options checkpoint: <frames>, detour, noise) "
                         "or {kind: random}.")
    return kind, spec


def _ant_demonstrators(kind: str, spec: dict[str, Any], envs: list, rng: np.random.Generator) -> list:
    """The demonstrator of an ant-maze policy spec in each of ``envs`` (None: uniform random
    actions); a follower's policy is loaded once for all of them."""
    if kind == "trot":
        from .envs.ant_demonstrator import TrotDemonstrator

        return [TrotDemonstrator(env, rng, **spec) for env in envs]
    if kind == "follower":
        from .envs.ant_goto import FollowerDemonstrator, GoToPolicy

        policy = GoToPolicy(spec["run"], spec.get("checkpoint"))
        dials = {k: spec[k] for k in ("detour", "noise") if k in spec}
        return [FollowerDemonstrator(env, policy, rng, **dials) for env in envs]
    return [None] * len(envs)


def _maze_episodes(task: str, policy: dict[str, Any], env_kwargs: dict[str, Any], seed: Sequence[int]) -> Iterator[tuple[torch.Tensor, torch.Tensor, bool]]:
    """Episodes of ``policy`` in an ant maze as tensors, forever: 9-channel frames, the
    dataset reward (1 on the frame whose action reaches the goal, else 0), reached."""
    from .envs.ant_maze import AntMaze

    kind, spec = _ant_policy(policy)
    rng = np.random.default_rng(seed)
    # a list of styles (DMC-VB's training styles 2-5): one env per style, each episode in one
    styles = env_kwargs.get("style", 2)
    styles = list(styles) if isinstance(styles, (list, tuple)) else [styles]
    envs = [AntMaze(task, **{"start_goal": "random", "seed": int(rng.integers(2**31)), **env_kwargs, "style": s}) for s in styles]
    demos = _ant_demonstrators(kind, spec, envs, rng)
    try:
        while True:
            pick = int(rng.integers(len(envs)))
            env, demo = envs[pick], demos[pick]
            env.reset(rng)
            if demo is not None:
                demo.begin()
            frames, terminated, truncated = [], False, False
            while not (terminated or truncated):
                frames.append(env.pixels())
                action = demo.act() if demo is not None else rng.uniform(-1.0, 1.0, 8).astype(np.float32)
                _, terminated, truncated = env.step(action)
            rewards = torch.zeros(len(frames))
            rewards[-1] = float(terminated)  # the paper's pretraining reward: 1 where the goal is reached
            yield torch.from_numpy(np.stack(frames)), rewards, terminated
    finally:
        for env in envs:
            env.close()


def collect_ant_maze(
    path: str,
    mazes: Sequence[str],
    frames_per_maze: int,
    *,
    policy: dict[str, Any] | None = None,
    env_kwargs: dict[str, Any] | None = None,
    workers: int = 1,
    chunk_frames: int = 24_000,
    seed: int = 0,
    resume: bool = False,
) -> OfflineDatasetWriter:
    """Collect ``frames_per_maze`` frames (whole episodes) of ant-maze demonstrations per
    maze into ``path``, one task per maze, and close the dataset.

    ``policy`` is ``{kind: trot}`` (the scripted trot along a BFS path with a tilt reflex;
    ``detour`` and ``noise`` are the suboptimality dial), ``{kind: follower, run: RUN}`` (a
    trained go-to-target policy walking to the same path's waypoints, at the run's newest
    checkpoint or at ``checkpoint: <frames>``; the same dials) or ``{kind: random}``. Starts and
    goals are random cells (``env_kwargs.start_goal``), ``env_kwargs`` reach :class:`AntMaze`
    (``style``, ``max_steps``, ...); ``style`` may be a list (DMC-VB's training styles
    ``[2, 3, 4, 5]``): each episode is then played in one of them. Frames are the 3 cameras, uint8 ``[9, 64, 64]``; the
    reward is 1 on the frame that reaches the goal. ``workers > 1`` plays in that many
    processes (rendering is CPU-bound and scales with them).
    """
    from .envs.ant_maze import maze_name

    if frames_per_maze < 1 or workers < 1:
        raise ValueError(f"frames_per_maze and workers must be >= 1, got {frames_per_maze}, {workers}.")
    policy = policy or {"kind": "trot"}
    env_kwargs = dict(env_kwargs or {})
    names = [maze_name(m) for m in mazes]
    kind, spec = _ant_policy(policy)  # a bad spec fails before anything is written
    if kind == "follower":
        from .envs.ant_goto import GoToPolicy

        GoToPolicy(spec["run"], spec.get("checkpoint"))
    return _collect_tasks(path, names, frames_per_maze, _maze_episodes, env="AntMaze", benchmark="ant", policy=policy,
                          env_kwargs=env_kwargs, workers=workers, chunk_frames=chunk_frames, seed=seed, resume=resume)


def _collect_tasks(path: str, names: list[str], frames_per_task: int, produce, *, env: str, benchmark: str, policy: dict[str, Any],
                   env_kwargs: dict[str, Any], workers: int, chunk_frames: int, seed: int, resume: bool) -> OfflineDatasetWriter:
    """One dataset task per name, filled with ``produce(name, policy, env_kwargs, seed)``'s
    episodes (in ``workers`` processes, each from its own seed), and closed."""
    tasks = [TaskInfo(name=n, env=f"{env}({n!r}, **{env_kwargs!r})", behaviour_policy=repr(policy), seed=seed) for n in names]
    writer = OfflineDatasetWriter(
        path, tasks, chunk_frames=_BY_SEGMENT, resume=resume,
        extra_metadata={"collector": "vep collect", "benchmark": benchmark, "policy": policy, "env_kwargs": env_kwargs,
                        "frames_per_task": frames_per_task, "workers": workers, "seed": seed, "chunk_frames": chunk_frames},
    )

    def episodes(task: int, segment: int) -> Iterator[tuple[torch.Tensor, torch.Tensor, bool]]:
        kwargs = {"task": names[task], "policy": policy, "env_kwargs": env_kwargs, "seed": [seed, task, segment]}
        if workers == 1:
            return produce(**kwargs)
        return _episodes_from_workers(produce, names[task], [{**kwargs, "seed": [*kwargs["seed"], k]} for k in range(workers)])

    with writer:  # closed when full; on an error the lock is released and the committed chunks stay
        _fill(writer, frames_per_task, chunk_frames, episodes)
    return writer
