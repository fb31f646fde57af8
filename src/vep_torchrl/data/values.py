"""Monte Carlo value estimates over a flat, time-ordered buffer (paper Eq. 3 and Sec. IV).

For each frame ``t`` of an episode ending at ``T``::

    G_t = sum_{k=t}^{T} gamma^(k - t) r_k                                    (Eq. 3)

with ``r_k`` the reward received after frame ``k`` (``("next", "reward")``). With
``reset_on_reward=True``, ``T`` is instead "the closest frame in the episode that obtains a
reward" (paper Sec. V, Atari), so ``G_t = gamma^(steps to the next reward) * r_next``, which
lies in ``(0, 1]`` for binarised rewards. Frames after an episode's last reward get ``G = 0``
and are never sampled (Algorithm 1, line 3).

The computation is exact and vectorised: instead of a Python loop or a truncated convolution
(TorchRL's ``reward2go`` drops discount factors below 1e-7), it works on the *rewarded*
frames only. Every frame's value is ``gamma^(n_t - t) * G_{n_t}`` with ``n_t`` the next
rewarded frame of its episode, and the values at rewarded frames obey the linear recurrence
``G_j = r_j + gamma^(n_{j+1} - n_j) G_{j+1}``, solved by a parallel suffix scan in
``O(M log L)`` for ``M`` rewarded frames and at most ``L`` of them per episode.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Transform

from .schema import first_boundary_mismatch, first_step_mismatch

__all__ = ["MonteCarloValue", "monte_carlo_values", "normalize_per_task"]


def _flat(name: str, x: torch.Tensor) -> torch.Tensor:
    if not isinstance(x, torch.Tensor):
        x = torch.as_tensor(x)
    if x.ndim == 2 and x.shape[-1] == 1:
        x = x.squeeze(-1)
    if x.ndim != 1:
        raise ValueError(
            f"{name} must have shape [N] or [N, 1] (a flat, time-ordered buffer), got "
            f"{tuple(x.shape)}. For a [B, T] batch of windows use the MonteCarloValue transform."
        )
    return x


def _suffix_linear_scan(b: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
    """Solve ``x_j = b_j + a_j x_{j+1}`` (``x_M = 0``) for all ``j`` at once.

    Doubling scan: after the pass with span ``s``, ``x_j`` sums the terms of
    ``[j, j + 2s)`` and ``a_j`` holds the product of the coefficients over that window.
    The coefficients are discount factors that are 0 across an episode boundary, so the
    loop stops as soon as every window has crossed one (or underflowed), after about
    ``log2`` of the longest run of rewarded frames in one episode.
    """
    x = b.clone()
    a = a.clone()
    s = 1
    n = x.shape[0]
    while s < n and bool(a.any()):
        x[:-s] += a[:-s] * x[s:]
        a[:-s] = a[:-s] * a[s:]
        a[-s:] = 0
        s *= 2
    return x


def monte_carlo_values(
    reward: torch.Tensor,
    done: torch.Tensor,
    *,
    gamma: float,
    reset_on_reward: bool = False,
    binarize: bool = True,
    allow_open_end: bool = False,
) -> torch.Tensor:
    """Monte Carlo returns ``G_t`` of paper Eq. 3 over a flat, time-ordered buffer.

    Args:
        reward: ``[N]`` or ``[N, 1]`` rewards, ``reward[t]`` received after frame ``t``.
        done: same shape, ``True`` on the last frame of each episode (terminated or
            truncated: either way the return is not bootstrapped).
        gamma: discount factor in ``(0, 1]``.
        reset_on_reward: if ``True``, each return stops at the next rewarded frame
            (``T`` = the closest rewarded frame, paper Sec. V): ``G_t =
            gamma^(steps to next reward) * r``, the authors' Atari values.
        binarize: if ``True`` (default, the paper's sparse setting) positive rewards
            count as 1 and the others as 0; otherwise raw rewards are used.
        allow_open_end: the buffer's last frame must have ``done=True``; with ``True`` an
            open final episode is treated as truncated at the last frame instead.

    Returns:
        float32 values with the shape of ``reward``; 0 after an episode's last reward.
        Values too small for float32 (``gamma^k`` below ~1e-45) are stored as 0 too.

    Examples:
        >>> import torch
        >>> from vep_torchrl import monte_carlo_values
        >>> # two episodes: rewards after frames 1 and 3, then one without a reward
        >>> reward = torch.tensor([0.0, 1.0, 0.0, 1.0, 0.0, 0.0])
        >>> done = torch.tensor([False, False, False, True, False, True])
        >>> monte_carlo_values(reward, done, gamma=0.5).tolist()
        [0.625, 1.25, 0.5, 1.0, 0.0, 0.0]
        >>> values = monte_carlo_values(reward, done, gamma=0.9)
        >>> round(float(values[0]), 3), round(0.9 ** 1 * 1.0 + 0.9 ** 3 * 1.0, 3)  # G_0 by Eq. 3, by hand
        (1.629, 1.629)
        >>> monte_carlo_values(reward, done, gamma=0.5, reset_on_reward=True).tolist()
        [0.5, 1.0, 0.5, 1.0, 0.0, 0.0]
    """
    r = _flat("reward", reward)
    d = _flat("done", done)
    if r.shape != d.shape:
        raise ValueError(
            f"reward and done must have the same length, got {r.shape[0]} rewards and "
            f"{d.shape[0]} done flags."
        )
    if not 0.0 < float(gamma) <= 1.0:
        raise ValueError(f"gamma must lie in (0, 1], got {gamma}.")
    out_shape = reward.shape
    n = r.shape[0]
    if n == 0:
        return torch.zeros(out_shape, dtype=torch.float32)
    if r.is_floating_point():
        bad = ~torch.isfinite(r)
        if bool(bad.any()):
            i = int(bad.nonzero()[0])
            raise ValueError(
                f"reward holds {int(bad.sum())} non-finite value(s) (NaN or inf), the first "
                f"at frame {i} ({r[i].item()}). Clean or drop those frames first."
            )
    d = d.bool()
    if not bool(d[-1]):
        if not allow_open_end:
            start = int(d.nonzero()[-1]) + 1 if bool(d.any()) else 0
            raise ValueError(
                f"the last episode (frames {start}..{n - 1}) has no done flag. Mark its last "
                "frame done, or pass allow_open_end=True to treat it as truncated at frame "
                f"{n - 1} (its values then count only the rewards seen so far)."
            )
        d = d.clone()
        d[-1] = True

    rewarded = r > 0 if binarize else r != 0
    # Events are the frames where a return can change: rewarded frames and episode ends.
    # Between two events G only decays, so G_t = gamma^(n_t - t) * G_{n_t} for the next
    # event n_t (there always is one: the last frame is done).
    is_event = rewarded | d
    events = is_event.nonzero().squeeze(-1)
    r_events = (r[events] > 0).double() if binarize else r[events].double()
    if reset_on_reward:
        g_events = r_events
    else:
        coef = torch.zeros_like(r_events)
        gap = (events[1:] - events[:-1]).double()
        coef[:-1] = torch.where(d[events[:-1]], 0.0, torch.pow(float(gamma), gap))
        g_events = _suffix_linear_scan(r_events, coef)
    # Position in `events` of the next event at or after each frame.
    nxt = torch.cumsum(is_event, 0, dtype=torch.int32).sub_(is_event.int())
    # index_select: about twice as fast as advanced indexing for these 1-D gathers.
    steps = torch.index_select(events.int(), 0, nxt).sub_(torch.arange(n, dtype=torch.int32))
    # A float64 table of gamma^k keeps every value within one float32 rounding; a
    # vectorised float32 pow is off by up to 1e-5 relative.
    discount = torch.pow(float(gamma), torch.arange(int(steps.max()) + 1, dtype=torch.float64))
    values = torch.index_select(discount.float(), 0, steps)
    values.mul_(torch.index_select(g_events.float(), 0, nxt))
    return values.reshape(out_shape)


def normalize_per_task(values: torch.Tensor, task: torch.Tensor | None = None) -> torch.Tensor:
    """Scale non-negative values into ``(0, 1]`` by each task's maximum.

    ``g`` is drawn from ``(0, 1]`` (Algorithm 1, line 6), so values above 1 (episodes with
    several rewards, raw rewards) must be brought into that range; zeros stay zero.

    Args:
        values: non-negative values (any shape), e.g. from :func:`monte_carlo_values`.
        task: task id of each value, same number of entries (default: one task).

    Returns:
        float32 values with the shape of ``values``, each divided by its task's maximum
        (a task whose values are all 0 keeps its zeros).

    Examples:
        >>> import torch
        >>> from vep_torchrl import normalize_per_task
        >>> values = torch.tensor([0.5, 2.0, 1.0, 0.0, 0.25])
        >>> task = torch.tensor([0, 0, 0, 1, 1])
        >>> normalize_per_task(values, task).tolist()
        [0.25, 1.0, 0.5, 0.0, 1.0]
        >>> normalize_per_task(values).tolist()  # one task: divided by 2.0
        [0.25, 1.0, 0.5, 0.0, 0.125]
    """
    v = values.reshape(-1).float()
    if bool((v < 0).any()):
        raise ValueError(
            "cannot normalise negative values into (0, 1]: they come from negative raw "
            "rewards; use binarize=True."
        )
    if task is None:
        task = torch.zeros_like(v, dtype=torch.long)
    task = task.reshape(-1).long()
    peak = torch.zeros(int(task.max()) + 1 if task.numel() else 0, dtype=v.dtype)
    peak.scatter_reduce_(0, task, v, reduce="amax")
    scale = peak[task]
    out = torch.where(scale > 0, v / scale.clamp_min(torch.finfo(v.dtype).tiny), 0.0)
    return out.reshape(values.shape)


def _check_episode_order(
    tensordict: TensorDictBase, done: torch.Tensor, episode_key: NestedKey, step_key: NestedKey
) -> None:
    """Raise if the flat buffer is not made of contiguous, time-ordered episodes."""
    keys = tensordict.keys(include_nested=True)
    if episode_key in keys:
        ep = tensordict.get(episode_key).reshape(-1)
        mismatch = first_boundary_mismatch(ep, done)
        if mismatch is not None:
            i, cause = mismatch
            raise ValueError(
                f"episodes are not contiguous and time-ordered at frames {i}->{i + 1}: {cause} "
                f"(episode {int(ep[i])} -> {int(ep[i + 1])}). Monte Carlo values need whole "
                "episodes in order; compute them on the dataset, not on a random sample."
            )
    if step_key in keys:
        st = tensordict.get(step_key).reshape(-1)
        i = first_step_mismatch(st, done)
        if i is not None:
            raise ValueError(
                f"frames are not time-ordered at {i}->{i + 1}: step {int(st[i])} is followed by "
                f"step {int(st[i + 1])}. Sort each episode by step before computing values."
            )


class MonteCarloValue(Transform):
    """TorchRL transform that writes Monte Carlo values ``G_t`` (paper Eq. 3) to ``"mc_value"``.

    Applied to a whole flat dataset (``[N]``, time-ordered) or to a ``[B, T]`` batch of
    windows (e.g. from a ``SliceSampler``), where each row's end counts as a truncation.
    It reads ``("next", "reward")`` and ``("next", "done")`` and can normalise the values
    into ``(0, 1]`` per task (the sampler draws ``g`` from ``(0, 1]``).

    It needs future rewards, so it cannot run inside an environment's step: use it on
    datasets (``OfflineDataset.add_values``) or as a replay-buffer transform.

    Args:
        gamma: discount factor (the authors use 0.95).
        reset_on_reward: stop each return at the next rewarded frame (Atari, Sec. V).
        binarize: positive rewards count as 1, others 0 (the paper's sparse rewards).
        normalize: divide by each task's maximum value so values lie in ``(0, 1]``.
        allow_open_end: treat a final episode without ``done`` as truncated.
        task_names: names used in error messages, indexed by task id.
        in_keys: ``(reward_key, done_key)`` it reads.
        out_keys: ``(value_key,)`` it writes.
        task_key: the task id entry (for ``normalize`` and the per-task checks).
        episode_key, step_key: entries checked for whole, time-ordered episodes in a flat
            dataset (when present).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from vep_torchrl import MonteCarloValue
        >>> td = TensorDict({
        ...     "next": {"reward": torch.tensor([[0.0], [0.0], [1.0], [0.0], [3.0]]),
        ...              "done": torch.tensor([[False], [False], [True], [False], [True]])},
        ...     "task": torch.tensor([0, 0, 0, 1, 1]),
        ... }, batch_size=[5])
        >>> transform = MonteCarloValue(gamma=0.5)
        >>> transform(td)["mc_value"].tolist()  # G_t = 0.5 ** (steps to the reward) * 1 (Eq. 3)
        [0.25, 0.5, 1.0, 0.5, 1.0]
        >>> transform.config()
        {'gamma': 0.5, 'reset_on_reward': False, 'binarize': True, 'normalize': False}
        >>> MonteCarloValue(gamma=0.5, binarize=False).compute(td).tolist()  # raw rewards
        [0.25, 0.5, 1.0, 1.5, 3.0]
        >>> # divided by each task's maximum, into (0, 1]
        >>> MonteCarloValue(gamma=0.5, binarize=False, normalize=True).compute(td).tolist()
        [0.25, 0.5, 1.0, 0.5, 1.0]
        >>> transform.compute(td.reshape(1, 5)).shape  # a [B, T] batch of windows
        torch.Size([1, 5])
    """

    ENV_ERR = (
        "MonteCarloValue needs the rewards that follow each frame, so it cannot run in an "
        "environment's step; apply it to a dataset or a replay buffer sample."
    )

    def __init__(
        self,
        gamma: float,
        *,
        reset_on_reward: bool = False,
        binarize: bool = True,
        normalize: bool = False,
        allow_open_end: bool = False,
        in_keys: Sequence[NestedKey] = (("next", "reward"), ("next", "done")),
        out_keys: Sequence[NestedKey] = ("mc_value",),
        task_key: NestedKey = "task",
        episode_key: NestedKey = "episode",
        step_key: NestedKey = "step",
        task_names: Sequence[str] | None = None,
    ):
        if len(in_keys) != 2 or len(out_keys) != 1:
            raise ValueError(
                "MonteCarloValue takes in_keys=(reward_key, done_key) and out_keys=(value_key,), "
                f"got in_keys={in_keys} and out_keys={out_keys}."
            )
        if not 0.0 < float(gamma) <= 1.0:
            raise ValueError(f"gamma must lie in (0, 1], got {gamma}.")
        super().__init__(in_keys=list(in_keys), out_keys=list(out_keys))
        self.gamma = float(gamma)
        self.reset_on_reward = reset_on_reward
        self.binarize = binarize
        self.normalize = normalize
        self.allow_open_end = allow_open_end
        self.task_key = task_key
        self.episode_key = episode_key
        self.step_key = step_key
        self.task_names = list(task_names) if task_names is not None else None

    def config(self) -> dict:
        """The settings that determine the values, recorded in dataset metadata."""
        return {
            "gamma": self.gamma,
            "reset_on_reward": self.reset_on_reward,
            "binarize": self.binarize,
            "normalize": self.normalize,
        }

    def _task_name(self, t: int) -> str:
        if self.task_names is not None and t < len(self.task_names):
            return f"{self.task_names[t]!r} (task {t})"
        return f"task {t}"

    def compute(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The values of ``tensordict`` (``[N]`` or ``[B, T]``), without writing them."""
        reward_key, done_key = self.in_keys
        reward = tensordict.get(reward_key)
        done = tensordict.get(done_key)
        batch = tensordict.batch_size
        if len(batch) not in (1, 2):
            raise ValueError(
                f"MonteCarloValue expects a flat [N] dataset or [B, T] windows, got batch size "
                f"{tuple(batch)}."
            )
        if reward.shape[: len(batch)] != batch or done.shape[: len(batch)] != batch:
            raise ValueError(
                f"{reward_key} {tuple(reward.shape)} and {done_key} {tuple(done.shape)} must "
                f"start with the batch size {tuple(batch)}."
            )
        done = done.reshape(*batch, -1).any(-1)
        windows = len(batch) == 2
        if windows:
            done = done.clone()
            done[:, -1] = True  # each window ends where the sample ends
            flat_done = done.reshape(-1)
        else:
            flat_done = done
            _check_episode_order(tensordict, flat_done, self.episode_key, self.step_key)
        values = monte_carlo_values(
            reward.reshape(-1),
            flat_done,
            gamma=self.gamma,
            reset_on_reward=self.reset_on_reward,
            binarize=self.binarize,
            allow_open_end=self.allow_open_end,
        )
        task = None
        if self.task_key in tensordict.keys(include_nested=True):
            task = tensordict.get(self.task_key).reshape(-1).long()
        if not windows:
            self._check_tasks(values, task)
        if self.normalize:
            values = normalize_per_task(values, task)
        return values.reshape(batch)

    def _check_tasks(self, values: torch.Tensor, task: torch.Tensor | None) -> None:
        if task is None:
            task = torch.zeros_like(values, dtype=torch.long)
        if task.numel() == 0:
            return
        n_tasks = int(task.max()) + 1
        frames = torch.bincount(task, minlength=n_tasks)
        positive = torch.bincount(task, weights=(values > 0).double(), minlength=n_tasks)
        for t in range(n_tasks):
            if frames[t] > 0 and positive[t] == 0:
                raise ValueError(
                    f"{self._task_name(t)} has {int(frames[t])} frames but none with a non-zero "
                    "value: its episodes contain no positive reward"
                    + (" (binarize=True counts only rewards > 0)" if self.binarize else "")
                    + ". VEP samples only frames that lead to a reward: drop the task or "
                    "collect episodes that reach a reward."
                )

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.out_keys[0], self.compute(tensordict))
        return tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError(self.ENV_ERR)

    def set_container(self, container) -> None:
        from torchrl.envs import EnvBase

        if isinstance(container, EnvBase) or getattr(container, "parent", None) is not None:
            raise RuntimeError(self.ENV_ERR)
        super().set_container(container)
