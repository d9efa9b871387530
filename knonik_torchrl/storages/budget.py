"""The residency budget: which decoded episodes may be resident, and which go first.

:class:`ResidencyBudget` is the whole admission and eviction rule of the decoded-episode
cache, as pure methods over episode ids (no threads, no I/O, no state of its own):
:class:`~knonik_torchrl.storages.cache.EpisodeCache` passes it what is resident (least
recently used first), what is decoding and the standing prefetch hint, under its lock,
and carries out the :class:`Plan` it returns.

The rules:

- **Caps.** At most ``capacity`` episodes and ``capacity_bytes`` decoded bytes, a decode
  in flight counted at its full decoded size plus its ``workspace`` (the compressed blob
  and the decoder's frames: decoders write straight into the output); a resident
  episode counts its output only. :meth:`ResidencyBudget.mean_sized` makes the byte cap
  ``capacity`` mean-sized episodes, so that long episodes count for more.
- **Admission exceptions.** With no other decode in flight, a decode whose *output*
  fits may start whatever its workspace (memory then stays within the caps plus one
  workspace), so two decodes run at once only when both fit whole; and a decode always
  starts into an empty cache, so an episode larger than the budget is served alone.
- **Hints.** Only the first ``capacity`` episodes of a prefetch hint are considered,
  and a hinted episode is never evicted to decode another hinted one.
- **Batches.** A batch that must decode one of its own episodes evicts unhinted episodes
  first (least recently used first), then hinted ones, least wanted first; its own
  episodes are decoded whatever the caps say.
- **Landing.** When a decode lands the resident episodes are brought back under the
  caps: unhinted ones go first; hinted ones go only to keep the count cap (the byte
  cap may stay exceeded on hinted episodes, which go first later).

Every eviction goes through :meth:`ResidencyBudget.choose_victims`.
Without caps no rule needs the resident episodes' order: a plan only tests membership,
so a batch costs O(batch) however many episodes are resident.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Collection, Iterable, Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np

from knonik_torchrl.errors import InvalidArgumentError

__all__ = ["ResidencyBudget", "Room", "Admission", "Plan", "PoolLimits"]

Sizer = Callable[[int], int]


def _check_capacity(capacity: object) -> None:
    """``max_active_episodes``: an int >= 1 or None (a bool or float is refused)."""
    if capacity is not None and (
        isinstance(capacity, bool | np.bool_)
        or not isinstance(capacity, int | np.integer) or capacity < 1
    ):
        raise InvalidArgumentError(
            f"max_active_episodes must be an int >= 1 or None, got {capacity!r}."
        )


@dataclass(frozen=True)
class Room:
    """What must fit once the victims of :meth:`ResidencyBudget.choose_victims` are gone.

    Args:
        new: decodes about to start (each at its output plus its workspace).
        in_flight: decodes running (likewise; one also resident, a decode that just
            landed, counts once, as resident).
        count_only: only the count cap must hold (the byte cap may stay exceeded).
    """

    new: tuple[int, ...] = ()
    in_flight: frozenset[int] = frozenset()
    count_only: bool = False


@dataclass(frozen=True)
class Admission:
    """Whether a decode may start, and what to evict first (even when it may not)."""

    victims: tuple[int, ...]
    start: bool


@dataclass(frozen=True)
class Plan:
    """What the cache does, in this order: evict ``victims``, mark ``touch`` recently used
    (in this order), start decoding ``start`` (in this order)."""

    touch: tuple[int, ...] = ()
    victims: tuple[int, ...] = ()
    start: tuple[int, ...] = ()


@dataclass(frozen=True)
class PoolLimits:
    """How much an active pool of resident episodes may hold (:meth:`ResidencyBudget.pool_limits`).

    Args:
        episodes: most episodes in the pool.
        steps: most steps the pool's episodes hold together (None: no step cap).
    """

    episodes: int
    steps: float | None


@dataclass(frozen=True)
class ResidencyBudget:
    """Caps on decoded episodes and the rules that keep them (see the module docstring).

    Args:
        capacity: most episodes resident at once, decodes in flight included (``None``:
            no count cap).
        capacity_bytes: most decoded bytes resident at once, decodes in flight included;
            needs ``nbytes`` (``None``: no byte cap).
        nbytes: ``nbytes(episode) -> int``, the decoded size of an episode, known before
            decoding it (``None``: 0).
        workspace: ``workspace(episode) -> int``, what a decode holds besides its output
            while in flight (``None``: 0).
        mean_steps: the mean episode length the byte cap was sized from
            (:meth:`mean_sized`; ``None`` when the byte cap was given directly).

    Raises:
        InvalidArgumentError: ``capacity < 1``, or a byte cap below 1 or without ``nbytes``
            (a ``ValueError``).

    Examples:
        >>> budget = ResidencyBudget(capacity=2)
        >>> budget.fits([0], new=[1]), budget.fits([0], in_flight=[1], new=[2])
        (True, False)
        >>> budget.choose_victims([0, 1, 2], keep={2}, hinted=[0, 5], need=Room(new=(3,)))
        [1, 0]
        >>> budget.plan_hint([0, 1], in_flight=(), hint=[2, 1, 3])
        Plan(touch=(1,), victims=(0,), start=(2,))
    """

    capacity: int | None = None
    capacity_bytes: int | None = None
    nbytes: Sizer | None = field(default=None, compare=False)
    workspace: Sizer | None = field(default=None, compare=False)
    mean_steps: float | None = None

    def __post_init__(self) -> None:
        _check_capacity(self.capacity)
        if self.capacity_bytes is not None and (self.capacity_bytes < 1 or self.nbytes is None):
            raise InvalidArgumentError(
                f"capacity_bytes={self.capacity_bytes} needs to be >= 1 and an nbytes(episode) "
                f"function (got nbytes={self.nbytes!r})."
            )

    @classmethod
    def mean_sized(
        cls,
        capacity: int | None,
        episode_lengths: Sequence[int] | np.ndarray,
        step_bytes: int,
        *,
        nbytes: Sizer | None = None,
        workspace: Sizer | None = None,
    ) -> ResidencyBudget:
        """``capacity`` episodes and as many bytes as ``capacity`` mean-sized episodes hold.

        The mean is over ``episode_lengths`` (steps) times ``step_bytes``, rounded up;
        no byte cap without ``capacity`` or without episodes.

        Examples:
            >>> b = ResidencyBudget.mean_sized(3, [10, 20], 100, nbytes=lambda e: 0)
            >>> b.capacity, b.capacity_bytes, b.mean_steps
            (3, 4500, 15.0)
            >>> ResidencyBudget.mean_sized(None, [10, 20], 100).capacity_bytes is None
            True
        """
        _check_capacity(capacity)
        lengths = np.asarray(episode_lengths, dtype=np.int64)
        mean_steps = float(lengths.mean()) if lengths.size else 0.0
        capacity_bytes = None
        if capacity is not None and lengths.size:
            mean_bytes = mean_steps * step_bytes
            capacity_bytes = max(1, int(np.ceil(capacity * mean_bytes)))
        return cls(capacity, capacity_bytes, nbytes, workspace, mean_steps)

    # ------------------------------------------------------------- measures
    @property
    def capped(self) -> bool:
        """Whether any cap applies (without one every rule admits everything)."""
        return self.capacity is not None or self.capacity_bytes is not None

    def size(self, episode: int) -> int:
        """Decoded bytes of ``episode``."""
        return 0 if self.nbytes is None else int(self.nbytes(episode))

    def work(self, episode: int) -> int:
        """Bytes a decode of ``episode`` holds besides its output while in flight."""
        return 0 if self.workspace is None else int(self.workspace(episode))

    def considered(self, hint: Sequence[int]) -> list[int]:
        """The part of a prefetch hint that counts: its first ``capacity`` episodes."""
        return list(hint[: self.capacity or None])

    def held(self, resident: Iterable[int], in_flight: Iterable[int] = ()) -> int:
        """Bytes held: resident episodes' outputs, decodes in flight at output + workspace."""
        resident, decoding = set(resident), set(in_flight)
        return sum(self.size(e) for e in resident | decoding) + sum(
            self.work(e) for e in decoding - resident
        )

    def fits(
        self,
        resident: Iterable[int],
        in_flight: Iterable[int] = (),
        new: Iterable[int] = (),
        *,
        workspace: bool = True,
    ) -> bool:
        """Whether ``resident`` plus ``in_flight`` plus the ``new`` decodes fit the caps.

        ``workspace=False`` counts decodes at their output only (the admission exception).
        """
        resident, decoding = set(resident), set(in_flight)
        starting = {e for e in new if e not in resident and e not in decoding}
        if self.capacity is not None:
            if len(resident | decoding) + len(starting) > self.capacity:
                return False
        if self.capacity_bytes is not None:
            if workspace:
                held = self.held(resident, decoding | starting)
            else:
                held = sum(self.size(e) for e in resident | decoding | starting)
            if held > self.capacity_bytes:
                return False
        return True

    def has_room(self, resident: Iterable[int], need: Room) -> bool:
        """Whether ``need`` is met with ``resident`` resident."""
        if need.count_only:
            resident = set(resident)
            count = len(resident | need.in_flight) + len(
                {e for e in need.new if e not in resident and e not in need.in_flight}
            )
            return self.capacity is None or count <= self.capacity
        return self.fits(resident, need.in_flight, need.new)

    # ------------------------------------------------------------- eviction
    def choose_victims(
        self,
        resident: Collection[int],
        *,
        keep: Collection[int] = (),
        hinted: Sequence[int] = (),
        need: Room = Room(),
    ) -> list[int]:
        """Episodes to evict, in order, until ``need`` is met (the one eviction rule).

        Candidates are the ``resident`` episodes (least recently used first) not in
        ``keep``: first those not in ``hinted``, in ``resident`` order, then the hinted
        ones, least wanted (last in ``hinted``) first. Eviction stops as soon as ``need``
        is met, or when the candidates run out (``need`` may then still be unmet: the
        victims chosen so far are evicted anyway).
        """
        if not self.capped:
            return []
        rest = list(resident)
        victims: list[int] = []
        for victim in self._candidates(resident, set(keep), hinted):
            if self.has_room(rest, need):
                break
            rest.remove(victim)
            victims.append(victim)
        return victims

    @staticmethod
    def _candidates(
        resident: Collection[int], keep: set[int], hinted: Sequence[int]
    ) -> Iterator[int]:
        spare, present = set(hinted), set(resident)
        unhinted = (e for e in resident if e not in keep and e not in spare)
        least_wanted = dict.fromkeys(e for e in reversed(hinted) if e not in keep and e in present)
        return itertools.chain(unhinted, least_wanted)

    def admit(
        self,
        resident: Sequence[int],
        in_flight: Collection[int],
        new: Sequence[int],
        *,
        keep: Collection[int] = (),
        hinted: Sequence[int] = (),
    ) -> Admission:
        """Make room for the ``new`` decodes; whether they may start.

        Victims are chosen by :meth:`choose_victims` (never from ``keep``). When room
        cannot be made, the decodes may start anyway if no decode is in flight and
        either the cache is then empty or their outputs fit (workspace aside).
        """
        if not self.capped:
            return Admission((), True)
        need = Room(tuple(new), frozenset(in_flight))
        victims = self.choose_victims(resident, keep=keep, hinted=hinted, need=need)
        gone = set(victims)
        rest = [e for e in resident if e not in gone]
        if self.has_room(rest, need):
            start = True
        elif in_flight:
            start = False
        else:
            start = not rest or self.fits(rest, (), new, workspace=False)
        return Admission(tuple(victims), start)

    def settle(self, resident: Collection[int], landed: int, hint: Sequence[int] = ()) -> list[int]:
        """Victims once the decode of ``landed`` joined ``resident`` (decodes in flight
        were counted when they started: only the resident count here).

        Unhinted episodes go first, least recently used first, until both caps hold;
        then, if the count cap still does not, any but ``landed`` in the same order.
        """
        if not self.capped:
            return []
        spare = set(self.considered(hint)) | {landed}
        victims = self.choose_victims(resident, keep=spare)
        if self.capacity is not None:
            gone = set(victims)
            rest = [e for e in resident if e not in gone]
            victims += self.choose_victims(rest, keep={landed}, need=Room(count_only=True))
        return victims

    # ------------------------------------------------------------ decisions
    def plan_hint(
        self, resident: Collection[int], in_flight: Collection[int], hint: Sequence[int]
    ) -> Plan:
        """What a standing prefetch ``hint`` (priority order) does now.

        Its considered episodes are taken in order: a resident one is marked recently
        used, one in flight is left alone, a missing one starts once :meth:`admit` makes
        room for it without evicting any considered episode; the first that may not
        start holds back those after it. ``resident`` is iterated least recently used
        first; without caps it is only tested for membership: O(hint), not O(resident).
        """
        considered = self.considered(hint)
        if not self.capped:
            return _plan_uncapped(resident, in_flight, considered)
        keep = set(considered)
        rest, present, decoding = list(resident), set(resident), set(in_flight)
        touch: list[int] = []
        victims: list[int] = []
        start: list[int] = []
        for episode in considered:
            if episode in present:
                touch.append(episode)
                continue
            if episode in decoding:
                continue
            admission = self.admit(rest, decoding, [episode], keep=keep)
            _evict(rest, present, admission.victims, victims)
            if not admission.start:
                break
            decoding.add(episode)
            start.append(episode)
        return Plan(tuple(touch), tuple(victims), tuple(start))

    def plan_batch(
        self,
        resident: Collection[int],
        in_flight: Collection[int],
        batch: Sequence[int],
        hint: Sequence[int] = (),
    ) -> Plan:
        """What a batch that reads the (distinct) ``batch`` episodes does now.

        Room is made for its missing episodes together, unhinted episodes first, then
        those in ``hint``, least wanted first; then each missing episode starts in turn
        after one more try at room that spares the batch and the considered hint. The
        batch's episodes start whatever the caps say: the batch reads them now.
        Without caps ``resident`` is only tested for membership: O(batch).
        """
        if not self.capped:
            return _plan_uncapped(resident, in_flight, batch)
        rest, present, decoding = list(resident), set(resident), set(in_flight)
        victims: list[int] = []
        missing = [e for e in batch if e not in present and e not in decoding]
        if missing:
            first = self.admit(rest, decoding, missing, keep=set(batch), hinted=hint)
            _evict(rest, present, first.victims, victims)
        keep = set(batch) | set(self.considered(hint))
        touch: list[int] = []
        start: list[int] = []
        for episode in batch:
            if episode in present:
                touch.append(episode)
                continue
            if episode in decoding:
                continue
            admission = self.admit(rest, decoding, [episode], keep=keep)
            _evict(rest, present, admission.victims, victims)
            decoding.add(episode)
            start.append(episode)
        return Plan(tuple(touch), tuple(victims), tuple(start))

    # ---------------------------------------------------------------- pools
    def pool_limits(self, reserve: int) -> PoolLimits | None:
        """What an active pool may hold with ``reserve`` episodes decoded ahead of it.

        ``max(1, capacity - reserve)`` episodes and as many mean-sized episodes' steps
        (the byte cap's unit; no step cap when the byte cap was not sized from a mean).
        None without a count cap.

        Examples:
            >>> ResidencyBudget.mean_sized(4, [10, 20], 8, nbytes=lambda e: 0).pool_limits(1)
            PoolLimits(episodes=3, steps=45.0)
            >>> ResidencyBudget().pool_limits(1) is None
            True
        """
        if self.capacity is None:
            return None
        episodes = max(1, int(self.capacity) - reserve)
        steps = None if self.mean_steps is None else episodes * self.mean_steps
        return PoolLimits(episodes, steps)


def _plan_uncapped(
    resident: Collection[int], in_flight: Collection[int], episodes: Sequence[int]
) -> Plan:
    """Without caps nothing is evicted: touch the resident episodes, start the missing ones
    not already decoding (``resident``/``in_flight`` only tested for membership)."""
    touch = tuple(e for e in episodes if e in resident)
    start = tuple(dict.fromkeys(e for e in episodes if e not in resident and e not in in_flight))
    return Plan(touch, (), start)


def _evict(rest: list[int], present: set[int], chosen: Iterable[int], victims: list[int]) -> None:
    """Take ``chosen`` out of the simulated resident episodes, recording them."""
    for victim in chosen:
        rest.remove(victim)
        present.discard(victim)
        victims.append(victim)
