"""Data: collectors that produce whole trials, and a replay buffer of whole trials.

Flow (paper Algorithm 1): a torchrl ``Collector`` runs the behaviour policy on
``TransformedEnv(env, BeliefFilter(dbmm), reference filters)`` and yields ``[n_envs, T]``
rollouts of whole trials; :func:`trajectories_to_sequences` turns them into ``[n_envs, T+1]``
training sequences (o_0..o_T); a :class:`TrialReplayBuffer` stores one trial per element and
serves minibatches of whole sequences (each trial once per epoch) or slices with the belief
the filter had at the slice start.
"""
from __future__ import annotations

import logging
import math
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from functools import partial
from pathlib import Path
from typing import NamedTuple

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers import RoundRobinWriter, SamplerWithoutReplacement, SliceSampler
from torchrl.envs import EnvBase

__all__ = [
    "make_collector",
    "trajectories_to_sequences",
    "TrialReplayBuffer",
    "SliceBatch",
    "make_replay_buffer",
]

_COLLECTOR_KINDS = ("single", "multi")
_STORAGES = ("memory", "memmap")
_BUFFER_MODES = ("all", "latest")
# Keys of a rollout that describe the done state or collector bookkeeping, not a trial's data.
_SKIP_KEYS = ("collector", "_reset", "_step")


# ----------------------------------------------------------------------------- collectors
def make_collector(
    env: EnvBase | Callable[[], EnvBase],
    policy: Callable | None,
    frames_per_batch: int,
    total_frames: int,
    kind: str = "single",
    num_workers: int = 2,
    seed: int | None = None,
    policy_factory: Callable[[int], Callable] | None = None,
    horizon: int | None = None,
) -> Collector | MultiSyncCollector:
    """A collector whose every batch is whole trials ``[n_envs, T]`` (``[W·n_envs, T]`` multi).

    Args:
        env: the (transformed, batched) env, or a picklable zero-argument factory (a top-level
            function or ``functools.partial``: ``"multi"`` workers are spawned). ``"multi"``
            needs a factory.
        policy: behaviour policy (a ``TensorDictModule`` writing ``action``), or ``None`` (with
            no ``policy_factory``) for torchrl's random policy: uniform over the action spec,
            drawn from torch's global generator (seed it with ``torch.manual_seed``). For
            ``"multi"`` it is copied into every worker: a seeded generator inside it would
            repeat the same action stream in every worker, so prefer ``policy_factory``.
        frames_per_batch: steps per batch over all envs (and workers): ``n_envs · horizon``
            (per worker) so that every batch row is one whole trial.
        total_frames: steps to collect in total (a multiple of ``frames_per_batch``).
        kind: ``"single"`` or ``"multi"``.
        num_workers: worker processes for ``"multi"``.
        seed: env seed, set before the first reset (reference filters with their own
            generators, e.g. EnKF/particle filter, are seeded by the caller). ``"multi"`` worker i uses ``seed + i``,
            so its data equal a ``"single"`` collector's with that seed.
        policy_factory: ``policy_factory(s)`` builds the policy seeded with ``s`` (``seed``,
            or ``seed + i`` for worker i); must be picklable for ``"multi"``.
        horizon: trial length; read from ``env.horizon`` when not given.

    Every batch starts with a reset (``reset_at_each_iter``): the initial beliefs b̃_0, b_0
    are then computed by the DBMM as it is when the batch is collected, not by the model of
    the previous batch (the auto-reset after a trial's last step happens before the trainer's
    update). The BeliefFilter in a ``"multi"`` worker filters with a pickled copy of the DBMM
    made when the workers start: build a new collector after each training update.

    Examples:
        >>> from envs.bridge import BridgeMaintenanceEnv, BridgeParams
        >>> env = BridgeMaintenanceEnv(BridgeParams(horizon=5), batch_size=3)
        >>> collector = make_collector(env, None, frames_per_batch=15, total_frames=15, seed=0)
        >>> batch = next(iter(collector)); collector.shutdown()
        >>> batch.batch_size  # 3 whole trials of 5 steps, random actions
        torch.Size([3, 5])
    """
    if kind not in _COLLECTOR_KINDS:
        raise ValueError(f"kind={kind!r}: expected one of {_COLLECTOR_KINDS}")
    _positive_int("frames_per_batch", frames_per_batch)
    _positive_int("total_frames", total_frames)
    if total_frames % frames_per_batch:
        raise ValueError(
            f"total_frames={total_frames} must be a multiple of frames_per_batch={frames_per_batch}"
        )
    if policy is not None and policy_factory is not None:
        raise ValueError("give at most one of policy and policy_factory")
    base_seed = 0 if seed is None else int(seed)
    if kind == "single":
        if not isinstance(env, EnvBase):
            env = env()
        _check_whole_trials(env, frames_per_batch, horizon)
        if seed is not None:
            # Before the Collector exists: it resets the env on construction.
            env.set_seed(base_seed)
        if policy_factory is not None:
            policy = policy_factory(base_seed)
        return Collector(
            env, policy, frames_per_batch=frames_per_batch, total_frames=total_frames,
            split_trajs=False, reset_at_each_iter=True, auto_register_policy_transforms=False,
        )
    _positive_int("num_workers", num_workers)
    if isinstance(env, EnvBase):
        raise ValueError("kind='multi' needs a picklable env factory, not an env instance")
    if frames_per_batch % num_workers:
        raise ValueError(
            f"frames_per_batch={frames_per_batch} must be a multiple of num_workers={num_workers}"
        )
    # Worker i gets seed + i for its env (and policy_factory(seed + i)): it produces exactly
    # what a single-process collector with that seed would.
    env_fns = [partial(_seeded_env, env, None if seed is None else base_seed + i,
                       frames_per_batch // num_workers, horizon)
               for i in range(num_workers)]
    kwargs = {}
    if policy_factory is not None:
        kwargs["policy_factory"] = [partial(policy_factory, base_seed + i) for i in range(num_workers)]
    return MultiSyncCollector(
        env_fns, policy, frames_per_batch=frames_per_batch, total_frames=total_frames,
        split_trajs=False, cat_results=0, reset_at_each_iter=True,
        # Keep the collected keys exactly the env's (no implicit InitTracker from torchrl ≥ 0.16).
        auto_register_policy_transforms=False, **kwargs,
    )


def _seeded_env(factory: Callable[[], EnvBase], seed: int | None, frames_per_batch: int,
                horizon: int | None) -> EnvBase:
    env = factory()
    _check_whole_trials(env, frames_per_batch, horizon)
    if seed is not None:
        env.set_seed(seed)
    return env


def _check_whole_trials(env: EnvBase, frames_per_batch: int, horizon: int | None) -> None:
    n_envs = max(1, math.prod(env.batch_size))
    if horizon is None:
        horizon = getattr(env, "horizon", None)
    if horizon is not None and frames_per_batch != n_envs * horizon:
        raise ValueError(
            f"frames_per_batch={frames_per_batch} (per process) must equal n_envs × horizon = "
            f"{n_envs} × {horizon} so that every batch row is one whole trial"
        )


def _positive_int(name: str, value) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or value < 1:
        raise ValueError(f"{name}={value!r}: expected a positive int")


# ------------------------------------------------------------------------------ sequences
def trajectories_to_sequences(td: TensorDictBase, mask_key: NestedKey = "mask") -> TensorDict:
    """Turn ``[B, T]`` rollouts of whole trials into ``[B, T+1]`` sequences (o_0..o_T).

    Every key present at the root and under ``"next"`` (``observation``, ``state``,
    ``exact_belief``, ``prior_belief``, ``posterior_belief``, reference beliefs, ``step_count``)
    becomes ``cat(root[:, :T], next[:, T-1:T])``, so row t holds the quantity *after* o_t for
    t = 0..T. Root-only keys (``action``) get a zero last step, which the filter ignores
    (a_T is never taken). ``"next"``-only keys (``reward``) are aligned with the action that
    earned them and padded with zero at T. ``mask`` is all True (whole trials).

    Raises ``ValueError`` if ``td`` is not ``[B, T]`` with ``"next"``, or if a row does not
    start at a trial start (``step_count`` ≠ 0 at t = 0) or contains a trial boundary.

    Examples:
        >>> from envs.bridge import BridgeMaintenanceEnv, BridgeParams
        >>> env = BridgeMaintenanceEnv(BridgeParams(horizon=4), batch_size=2)
        >>> sequences = trajectories_to_sequences(env.rollout(4, break_when_any_done=False))
        >>> sequences.batch_size, sequences["mask"].all().item()
        (torch.Size([2, 5]), True)
    """
    if td.batch_dims != 2:
        raise ValueError(f"trajectories_to_sequences: expected a [B, T] rollout, got batch {tuple(td.batch_size)}")
    nxt = td.get("next", None)
    if nxt is None:
        raise ValueError("trajectories_to_sequences: the rollout has no 'next' entry")
    batch, horizon = td.batch_size
    step_count = td.get("step_count", None)
    if step_count is not None:
        start = step_count[:, 0].reshape(batch, -1)
        if (start != 0).any():
            raise ValueError(
                "trajectories_to_sequences: key 'step_count' is not 0 at t=0 for rows "
                f"{torch.nonzero((start != 0).any(-1)).flatten().tolist()}: batches must hold whole trials"
            )
    done = nxt.get("done", None)
    if done is not None and horizon > 1:
        inner = done[:, :-1].reshape(batch, horizon - 1, -1).any(-1)
        if inner.any():
            raise ValueError(
                "trajectories_to_sequences: key ('next', 'done') is True before the last step: "
                "a row spans more than one trial"
            )
    out = TensorDict({}, batch_size=[batch, horizon + 1], device=td.device)
    root_keys = {k for k in td.keys(True, True) if not _skipped(k)}
    next_keys = {k for k in nxt.keys(True, True) if not _skipped(k)}
    for key in root_keys:
        value = td.get(key)
        if key in next_keys:
            last = nxt.get(key)[:, -1:]
        else:
            last = torch.zeros_like(value[:, -1:])
        out.set(key, torch.cat([value, last], dim=1))
    for key in next_keys - root_keys:
        value = nxt.get(key)
        out.set(key, torch.cat([value, torch.zeros_like(value[:, -1:])], dim=1))
    out.set(mask_key, torch.ones(batch, horizon + 1, dtype=torch.bool, device=td.device))
    return out


def _skipped(key: NestedKey) -> bool:
    head = key if isinstance(key, str) else key[0]
    return head == "next" or head in _SKIP_KEYS


# --------------------------------------------------------------------------- replay buffer
@contextmanager
def _quiet_storage_init() -> Iterator[None]:
    """Silence torchrl's INFO line "Initialized Lazy...Storage with ... shape" (printed at the
    first write of every storage: noise in every training run's output)."""
    logger = logging.getLogger("torchrl")
    level = logger.level
    logger.setLevel(max(level, logging.WARNING))
    try:
        yield
    finally:
        logger.setLevel(level)


class SliceBatch(NamedTuple):
    """Windows of stored trials (made, with an example, by :meth:`TrialReplayBuffer.sample_slices`).

    Attributes:
        sequences: ``[b, L]`` the stored keys on the window, plus ``trial_step`` (int64).
        initial_prior: ``[b, P]`` the stored prior belief at each window's first step: the
            belief the online filter had there.
        prev_observation, prev_action: ``[b, ...]`` o and a just before the window (zeros for
            windows starting at a trial start).
        is_first: ``[b]`` bool, the window starts at a trial start.
        trial: ``[b]`` int64 storage index of each window's trial.
        prev_observed: ``[b]`` bool, ``prev_observation`` was observed (``None`` when the
            trials carry no ``observed`` key; False at a trial start).
    """

    sequences: TensorDict
    initial_prior: Tensor
    prev_observation: Tensor
    prev_action: Tensor
    is_first: Tensor
    trial: Tensor
    prev_observed: Tensor | None = None


def _right_pad(mask: Tensor, like: Tensor) -> Tensor:
    return mask.reshape(mask.shape + (1,) * (like.ndim - mask.ndim))


class TrialReplayBuffer:
    """A ``TensorDictReplayBuffer`` of whole trials: one element is one sequence ``[L]``.

    Sequences are ``[B, L]`` tensordicts as made by :func:`trajectories_to_sequences`
    (``observation``, ``action``, ``mask``, beliefs and ground truth for t = 0..L-1, and
    optionally ``observed``: bool ``[B, L]``, False where the observation is missing and its
    value a placeholder, e.g. NaN).

    Args:
        capacity: most trials held; exceeding it raises (no trial is dropped silently).
        storage: ``"memory"`` (``LazyTensorStorage``) or ``"memmap"`` (``LazyMemmapStorage``
            in ``scratch_dir``).
        buffer_mode: ``"all"`` keeps every trial collected so far (bridge); ``"latest"`` keeps
            only the newest loop's trials (continuous): :meth:`new_loop` empties the buffer.
        seed: seed of the sampling generator.
        observation_key, action_key, mask_key, prior_key, observed_key: keys of the stored
            sequences.

    The torchrl ``TensorDictReplayBuffer`` (one element = one trial ``[L]``) is ``self.buffer``.
    Whole trials are drawn by its ``SamplerWithoutReplacement``; windows by a torchrl
    ``SliceSampler`` over an index of the stored steps. Both draw from the buffer's own
    ``torch.Generator`` (``self.generator``); the generator and the sampler's position are in
    :meth:`state_dict`, so a restored buffer draws the same minibatches as the original.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> rb = TrialReplayBuffer(capacity=10, seed=0)
        >>> trials = TensorDict({"observation": torch.randint(3, (6, 4)),
        ...                      "action": torch.zeros(6, 4, dtype=torch.int64),
        ...                      "mask": torch.ones(6, 4, dtype=torch.bool)}, batch_size=[6, 4])
        >>> rb.extend(trials).tolist()
        [0, 1, 2, 3, 4, 5]
        >>> [batch.batch_size[0] for batch in rb.epoch(4)]  # every trial once, shuffled
        [4, 2]
        >>> rb.sample(3).batch_size
        torch.Size([3, 4])
    """

    def __init__(self, capacity: int, storage: str = "memory", scratch_dir: str | Path | None = None,
                 buffer_mode: str = "all", seed: int = 0,
                 observation_key: NestedKey = "observation", action_key: NestedKey = "action",
                 mask_key: NestedKey = "mask", prior_key: NestedKey = "prior_belief",
                 observed_key: NestedKey = "observed"):
        _positive_int("capacity", capacity)
        if storage not in _STORAGES:
            raise ValueError(f"storage={storage!r}: expected one of {_STORAGES}")
        if buffer_mode not in _BUFFER_MODES:
            raise ValueError(f"buffer_mode={buffer_mode!r}: expected one of {_BUFFER_MODES}")
        if storage == "memory":
            backend = LazyTensorStorage(capacity, ndim=1)
        else:
            if scratch_dir is None:
                raise ValueError("storage='memmap' needs a scratch_dir")
            backend = LazyMemmapStorage(capacity, scratch_dir=str(scratch_dir), ndim=1, existsok=True)
        self.capacity = capacity
        self.storage_kind = storage
        self.buffer_mode = buffer_mode
        self.observation_key, self.action_key = observation_key, action_key
        self.mask_key, self.prior_key, self.observed_key = mask_key, prior_key, observed_key
        self.generator = torch.Generator().manual_seed(int(seed))
        # drop_last=False: an epoch ends with the remainder batch; ``sample`` skips remainders itself.
        self.buffer = TensorDictReplayBuffer(
            storage=backend, writer=RoundRobinWriter(), sampler=SamplerWithoutReplacement(drop_last=False),
            batch_size=None, generator=self.generator,
        )
        self.buffer.set_rng(self.generator)
        self._schema: dict | None = None
        self._lengths = torch.zeros(0, dtype=torch.long)  # [N] unmasked prefix length of each trial
        self._step_index: tuple[tuple[int, int], TensorDictReplayBuffer] | None = None
        self.loops_added = 0

    def __len__(self) -> int:
        return len(self.buffer)

    def seed(self, seed: int) -> None:
        """Reseed the sampling generator and start a fresh permutation of the trials.

        (Reseeding ``self.generator`` alone would leave the sampler's current permutation,
        drawn with the old seed, in use.)
        """
        self.generator.manual_seed(int(seed))
        self.buffer.sampler._empty()

    # ----------------------------------------------------------------- writing
    def new_loop(self) -> None:
        """Mark the start of an evaluation loop's data; in ``"latest"`` mode drop older trials."""
        if self.buffer_mode == "latest" and len(self):
            self.buffer.empty()
            self._lengths = self._lengths[:0]
            self._step_index = None
        self.loops_added += 1

    def extend_rollout(self, rollout: TensorDictBase) -> Tensor:
        """Add a ``[B, T]`` rollout of whole trials (converted by :func:`trajectories_to_sequences`)."""
        return self.extend(trajectories_to_sequences(rollout, mask_key=self.mask_key))

    def extend(self, sequences: TensorDictBase) -> Tensor:
        """Add ``[B, L]`` sequences; returns their ``[B]`` storage indices.

        Everything is validated before anything is written, so a ``ValueError`` (wrong batch
        dims, a key/shape/dtype differing from what the buffer holds, NaN/inf observations at
        observed steps or actions, a non-bool mask or ``observed``, full buffer) leaves the
        buffer unchanged.
        """
        self._validate(sequences)
        # Clone so later in-place edits of the caller's (e.g. collector's) tensors don't reach us.
        with _quiet_storage_init():
            index = self.buffer.extend(sequences.detach().clone().cpu())
        self._lengths = torch.cat([self._lengths, sequences.get(self.mask_key).sum(-1).cpu().long()])
        self._step_index = None
        return index

    def _validate(self, seq: TensorDictBase) -> None:
        if not isinstance(seq, TensorDictBase):
            raise ValueError(f"extend: expected a TensorDict [B, L], got {type(seq).__name__}")
        if seq.batch_dims != 2:
            raise ValueError(f"extend: expected sequences with batch [B, L], got {tuple(seq.batch_size)}")
        if seq.get("next", None) is not None:
            raise ValueError("extend: got a rollout with 'next'; use extend_rollout or trajectories_to_sequences")
        for key in (self.observation_key, self.action_key, self.mask_key):
            if seq.get(key, None) is None:
                raise ValueError(f"extend: key {key!r} is missing")
        mask = seq.get(self.mask_key)
        observed = seq.get(self.observed_key, None)
        for key, flag in ((self.mask_key, mask), (self.observed_key, observed)):
            if flag is not None and (flag.dtype != torch.bool or flag.shape != seq.batch_size):
                raise ValueError(
                    f"extend: key {key!r} must be bool {tuple(seq.batch_size)}, got "
                    f"{flag.dtype} {tuple(flag.shape)}"
                )
        for key in (self.observation_key, self.action_key):
            value = seq.get(key)
            if value.is_floating_point():
                # Padding (mask False) and missing observations (observed False) may hold anything;
                # every other step must be finite.
                read = mask & observed if key == self.observation_key and observed is not None else mask
                valid = value[read]
                if not torch.isfinite(valid).all():
                    bad = "NaN" if torch.isnan(valid).any() else "inf"
                    where = "observed, unmasked" if read is not mask else "unmasked"
                    raise ValueError(f"extend: key {key!r} contains {bad} values at {where} steps")
        schema = {
            key: (tuple(value.shape[1:]), value.dtype)
            for key, value in seq.items(True, True)
        }
        if self._schema is not None and len(self) > 0:
            for key, expected in self._schema.items():
                got = schema.get(key)
                if got is None:
                    raise ValueError(f"extend: key {key!r} is missing (the buffer holds it)")
                if got != expected:
                    raise ValueError(
                        f"extend: key {key!r} has per-trial shape/dtype {got}, the buffer holds {expected}"
                    )
            extra = set(schema) - set(self._schema)
            if extra:
                raise ValueError(f"extend: keys {sorted(map(str, extra))} are not in the buffer's trials")
        if len(self) + seq.batch_size[0] > self.capacity:
            raise ValueError(
                f"extend: {seq.batch_size[0]} trials would exceed capacity {self.capacity} "
                f"(holding {len(self)}); raise capacity or use buffer_mode='latest'"
            )
        self._schema = schema

    # ----------------------------------------------------------------- reading
    def get(self, index: Tensor | Sequence[int]) -> TensorDict:
        """Trials at storage ``index`` ``[b]`` as an in-memory ``[b, L]`` tensordict."""
        index = torch.as_tensor(index, dtype=torch.long)
        return self.buffer[index].clone()

    def all(self) -> TensorDict:
        """Every stored trial ``[N, L]``, in storage order."""
        return self.get(torch.arange(len(self)))

    def _draw(self, batch_size: int) -> TensorDict:
        """The sampler's next ``[≤ batch_size, L]`` trials of its current permutation."""
        data = self.buffer.sample(batch_size).exclude("index")
        # A memmap storage hands out views of its files: copy, as ``get`` does.
        return data.clone() if self.storage_kind == "memmap" else data

    def _remaining(self) -> int | None:
        """Trials left in the sampler's current permutation (``None``: no permutation of the
        current contents yet; the sampler draws one at its next call)."""
        sampler = self.buffer.sampler
        order = sampler._sample_list
        if order is None or sampler.len_storage != len(self):
            return None
        return int(order.numel())

    def epoch(self, batch_size: int, drop_last: bool = False) -> Iterator[TensorDict]:
        """Minibatches ``[batch_size, L]`` of whole sequences: each trial exactly once, shuffled.

        The permutation is drawn from the buffer's generator, so successive epochs differ and
        a restored buffer continues the same sequence of permutations. With ``drop_last`` the
        last, smaller minibatch is drawn but not yielded.
        """
        _positive_int("batch_size", batch_size)
        n = len(self)
        if n == 0:
            raise ValueError("epoch: the replay buffer is empty")
        remaining = self._remaining()
        if remaining is not None and remaining != n:
            # A pass left half-way (an interrupted epoch, or ``sample``): start a new one.
            self.buffer.sampler._empty()
        for start in range(0, n, batch_size):
            batch = self._draw(batch_size)
            if drop_last and batch.batch_size[0] < batch_size:
                return
            yield batch

    def sample(self, batch_size: int) -> TensorDict:
        """``[batch_size, L]`` distinct trials drawn uniformly, independently of earlier calls
        (the first ``batch_size`` of a fresh shuffled pass: the draws the trainer's seeded runs
        were measured with; a pass carried across calls trained railway worse, see
        docs/EXPERIMENTS.md)."""
        _positive_int("batch_size", batch_size)
        n = len(self)
        if batch_size > n:
            raise ValueError(f"sample: batch_size={batch_size} exceeds the {n} stored trials")
        self.buffer.sampler._empty()
        return self._draw(batch_size)

    def _steps(self, slice_len: int, min_start: int) -> TensorDictReplayBuffer:
        """A replay buffer over the stored steps ``t >= min_start`` (keys ``trial``, ``step``),
        sampled by a ``SliceSampler``; rebuilt when the buffer's contents change."""
        key = (slice_len, min_start)
        if self._step_index is not None and self._step_index[0] == key:
            return self._step_index[1]
        counts = (self._lengths - min_start).clamp_min(0)
        trial = torch.repeat_interleave(torch.arange(len(counts)), counts)
        offsets = torch.cumsum(counts, 0) - counts
        step = min_start + torch.arange(trial.numel()) - offsets[trial]
        index = TensorDictReplayBuffer(
            storage=LazyTensorStorage(max(1, trial.numel())),
            # Uniform trial, then uniform start in [min_start, length - slice_len]. init_key=None:
            # its ``is_init`` would flag every window start; ``is_first`` (t = 0) is what matters.
            sampler=SliceSampler(slice_len=slice_len, traj_key="trial", strict_length=True, cache_values=True,
                                 init_key=None, truncated_key=None),
            batch_size=None, generator=self.generator,
        )
        index.set_rng(self.generator)
        with _quiet_storage_init():
            index.extend(TensorDict({"trial": trial, "step": step}, batch_size=[trial.numel()]))
        self._step_index = (key, index)
        return index

    def sample_slices(self, batch_size: int, slice_len: int, min_start: int = 0) -> SliceBatch:
        """``[batch_size, slice_len]`` windows of random trials, with their starting belief.

        A torchrl ``SliceSampler`` picks each window's trial uniformly and its start uniformly
        in ``[min_start, n_valid - slice_len]`` of that trial.

        Returns:
            a :class:`SliceBatch`. Continue the online filter exactly with
            ``dbmm.filter(s.sequences["observation"], s.sequences["action"], s.sequences["mask"],
            initial_prior=s.initial_prior)``; for autoregressive models (railway) sample with
            ``min_start=1`` and also pass ``prev_observation=s.prev_observation,
            prev_action=s.prev_action`` (``DBMM.filter`` takes one ``is_first`` per batch).

        Examples:
            >>> import torch
            >>> from tensordict import TensorDict
            >>> rb = TrialReplayBuffer(capacity=4, seed=0)
            >>> _ = rb.extend(TensorDict({"observation": torch.randint(3, (4, 10)),
            ...                           "action": torch.zeros(4, 10, dtype=torch.int64),
            ...                           "mask": torch.ones(4, 10, dtype=torch.bool),
            ...                           "prior_belief": torch.full((4, 10, 5), 0.2)}, batch_size=[4, 10]))
            >>> s = rb.sample_slices(batch_size=3, slice_len=6)
            >>> s.sequences.batch_size, s.initial_prior.shape, s.is_first.shape
            (torch.Size([3, 6]), torch.Size([3, 5]), torch.Size([3]))
        """
        _positive_int("batch_size", batch_size)
        _positive_int("slice_len", slice_len)
        if not isinstance(min_start, int) or min_start < 0:
            raise ValueError(f"min_start={min_start!r}: expected an int >= 0")
        n = len(self)
        if n == 0:
            raise ValueError("sample_slices: the replay buffer is empty")
        if self._schema is not None and self.prior_key not in self._schema:
            raise ValueError(f"sample_slices: the stored trials have no {self.prior_key!r} (run the BeliefFilter)")
        shortest = int(self._lengths.min())
        if shortest - min_start < slice_len:
            raise ValueError(
                f"sample_slices: slice_len={slice_len} (+ min_start={min_start}) exceeds the shortest "
                f"stored trial ({shortest} steps)"
            )
        picked = self._steps(slice_len, min_start).sample(batch_size * slice_len)
        trials = picked["trial"].reshape(batch_size, slice_len)[:, 0]
        steps = picked["step"].reshape(batch_size, slice_len)
        start = steps[:, 0]
        data = self.get(trials)
        rows = torch.arange(batch_size)
        slices = data[rows.unsqueeze(-1), steps]
        slices.set("trial_step", steps)
        before = (start - 1).clamp_min(0)
        first = start == 0
        # No o_{-1}/a_{-1} exists at a trial start: zeros, flagged by is_first.
        prev_observation = data.get(self.observation_key)[rows, before]
        prev_action = data.get(self.action_key)[rows, before]
        prev_observation = torch.where(_right_pad(first, prev_observation), torch.zeros_like(prev_observation),
                                       prev_observation)
        prev_action = torch.where(_right_pad(first, prev_action), torch.zeros_like(prev_action), prev_action)
        observed = data.get(self.observed_key, None)
        prev_observed = None if observed is None else observed[rows, before] & ~first
        return SliceBatch(slices, data.get(self.prior_key)[rows, start], prev_observation, prev_action, first,
                          trials, prev_observed)

    # -------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict:
        """Trials (as plain tensors, loadable with ``torch.load(weights_only=True)``), RNG,
        the sampler's permutation and the mode."""
        data = self.all() if len(self) else None
        return {
            "trials": None if data is None else data.to_dict(),
            "n_trials": len(self),
            "generator": self.generator.get_state(),
            "sampler": dict(self.buffer.sampler.state_dict()),
            "buffer_mode": self.buffer_mode,
            "loops_added": self.loops_added,
        }

    def load_state_dict(self, state: dict) -> None:
        """Replace the contents with a :meth:`state_dict`'s: same trials in the same order, same
        next minibatches."""
        for key in ("trials", "n_trials", "generator", "buffer_mode"):
            if key not in state:
                raise ValueError(f"load_state_dict: key {key!r} missing from the replay-buffer state")
        if state["buffer_mode"] != self.buffer_mode:
            raise ValueError(
                f"load_state_dict: buffer_mode {state['buffer_mode']!r} differs from {self.buffer_mode!r}"
            )
        trials = None
        if state["trials"] is not None:
            n = int(state["n_trials"])
            trials = TensorDict.from_dict(state["trials"], batch_dims=2)
            if trials.batch_size[0] != n:
                raise ValueError(
                    f"load_state_dict: 'trials' holds {trials.batch_size[0]} trials, 'n_trials' says {n}"
                )
        self.buffer.empty()
        self._schema = None
        self._lengths = self._lengths[:0]
        self._step_index = None
        if trials is not None:
            self.extend(trials)
        self.generator.set_state(state["generator"])
        if state.get("sampler") is not None:
            self.buffer.sampler.load_state_dict(state["sampler"])
        self.loops_added = int(state.get("loops_added", 0))


def make_replay_buffer(capacity: int, storage: str = "memory", scratch_dir: str | Path | None = None,
                       buffer_mode: str = "all", seed: int = 0, **keys) -> TrialReplayBuffer:
    """A :class:`TrialReplayBuffer` of whole trials (see its arguments).

    Examples:
        >>> rb = make_replay_buffer(100, buffer_mode="latest", seed=1)
        >>> len(rb), rb.buffer_mode
        (0, 'latest')
    """
    return TrialReplayBuffer(capacity, storage=storage, scratch_dir=scratch_dir,
                             buffer_mode=buffer_mode, seed=seed, **keys)
