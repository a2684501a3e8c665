"""A Python learner in a running liftrl pipeline.

Start the pipeline without its own learner, then attach to it::

    $ liftrl train --learner external --name ext          # workers + actor, waits

    >>> import liftrl
    >>> with liftrl.attach("runs/ext") as run:
    ...     for segments in run:                            # one list per iteration
    ...         batch = liftrl.stack(segments)              # contiguous copies, (S, T, E, ...)
    ...         new_weights = train(run.weights(), batch)   # your update
    ...         run.push_weights(new_weights, stats={"loss/policy": 0.1})

Each iteration gives one :class:`Segment` per live worker: T chunk steps of E envs. Its arrays
are read-only numpy **views of the shared-memory samples** the workers and the actor wrote (no
copy): ``obs`` (T + 1 arrays ``(E, 36)``, the last is the bootstrap state), ``actions``
(T × ``(E, k, 8)``), ``logp``, ``values``, ``rewards``, ``env_steps``, ``terminated``,
``truncated`` (T × ``(E,)``), and the header fields ``versions`` (policy version per chunk),
``seqs``, ``worker``, ``index``, ``incarnation``. All float32.

A segment's memory goes back to its worker when the segment and every array taken from it are
gone (``del``, or the next loop turn); copies (``np.array(x)``, :func:`stack`) do not hold it.
Until then the worker's queue fills and the worker waits: a slow learner slows the run and
loses nothing. The actor hot-swaps what :meth:`Run.push_weights` publishes after the same checks
as any weights (length, dtype, finiteness; a refusal raises ``ValueError`` and the run goes on).

Metrics (``metrics.csv``, TensorBoard, the launcher's progress line) are written as for
liftrl's own learner; the update columns come from ``stats``. Checkpoints are written every
``run.checkpoint_every`` iterations and at :meth:`Run.close` (final); if the learner dies the
launcher says so and stops, and ``liftrl train --learner external --resume runs/ext`` plus a
new ``attach`` continue from the last checkpoint (the Python optimiser's state is the
learner's own to keep).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Dict, Iterator, List, Optional, Sequence, Tuple, Union

import numpy as np

from . import _liftrl

Segment = _liftrl.Segment

#: The metrics CSV columns ``push_weights(stats=...)`` accepts.
UPDATE_STATS: Tuple[str, ...] = tuple(_liftrl.UPDATE_STATS)


class Run:
    """The learner's seat in a run started with ``liftrl train --learner external``; made by
    :func:`attach`. Use it from the thread that made it."""

    def __init__(self, attached: "_liftrl.Attached", run_dir: Path):
        self._attached = attached
        self.run_dir = run_dir
        #: The run's resolved config (``config.toml`` as a dict).
        self.config: dict = json.loads(attached.config_json)
        #: The model's config (a checkpoint's ``liftrl.model_config``), for ``liftrl.torch``.
        self.model_config: dict = json.loads(attached.model_config_json)
        #: ``(name, offset, shape)`` of every tensor in the flat weights, in order.
        self.layout: List[Tuple[str, int, Tuple[int, ...]]] = [(n, o, tuple(s)) for n, o, s in attached.layout()]
        #: Length of the flat weights.
        self.n_floats: int = attached.n_floats

    @property
    def _a(self) -> "_liftrl.Attached":
        if self._attached is None:
            raise RuntimeError(f"this learner has left the run in {self.run_dir} (close or detach)")
        return self._attached

    @property
    def iteration(self) -> int:
        """The iteration being collected: the version of the weights the actor acts with."""
        return self._a.iteration

    @property
    def iterations(self) -> int:
        """The run's iterations (``run.iterations``)."""
        return self._a.iterations

    @property
    def env_steps(self) -> int:
        """Env steps collected so far."""
        return self._a.env_steps

    @property
    def finished(self) -> bool:
        """Whether every iteration is done."""
        return self._a.finished

    def weights(self) -> np.ndarray:
        """A copy of the current weights, flat float32 (the layout of :attr:`layout`)."""
        return self._a.weights()

    def collect(self, timeout: Optional[float] = None) -> Optional[List[Segment]]:
        """The current iteration's segments, one per live worker (worker order); ``None`` when
        the launcher is stopping the run. Push weights before collecting again."""
        return self._a.collect(timeout)

    def __iter__(self) -> Iterator[List[Segment]]:
        """Collects iteration after iteration until the run's iterations are done or it is
        stopped; push weights inside the loop."""
        while not self.finished:
            segments = self.collect()
            if segments is None:
                return
            yield segments
            del segments

    def pump(self) -> None:
        """Receives what is waiting without blocking; call it now and then during a long update
        so the workers collecting the next iteration never wait on the learner."""
        self._a.pump()

    def push_weights(self, weights: np.ndarray, stats: Optional[Dict[str, float]] = None) -> int:
        """Publishes ``weights`` (float32, shape ``(n_floats,)``) as the next version and logs
        the iteration (``stats``: any of :data:`UPDATE_STATS`). Returns the new version."""
        return self._a.push_weights(weights, stats)

    def save(self, path: Union[str, Path]) -> None:
        """Writes the current weights as a liftrl checkpoint (atomically)."""
        self._a.save(str(path))

    def close(self) -> Path:
        """Writes the final checkpoint and tells the launcher the learner is done (it stops the
        run). Returns the checkpoint's path."""
        return Path(self._a.close())

    def __enter__(self) -> "Run":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        # On an error the learner leaves without closing: the launcher reports it and stops,
        # and the last checkpoint is where `--resume` continues.
        if exc_type is None:
            self.close()
        self.detach()

    def detach(self) -> None:
        """Leaves the run now: its services go (segments still alive keep their samples)."""
        self._attached = None


def attach(run_dir: Union[str, Path], timeout: float = 60.0) -> Run:
    """Attaches a learner to the run in ``run_dir`` (started with ``liftrl train --learner
    external``), waiting up to ``timeout`` seconds for its launcher to come up. The run starts
    from its latest checkpoint, else from a fresh model."""
    run_dir = Path(run_dir)
    t0 = time.monotonic()
    while True:
        try:
            return Run(_liftrl.Attached(str(run_dir)), run_dir)
        except RuntimeError as e:
            if "no launcher is running" not in str(e):
                raise
            if time.monotonic() - t0 > timeout:
                raise
            time.sleep(0.2)


def stack(segments: Sequence[Segment]) -> Dict[str, np.ndarray]:
    """The segments as contiguous arrays (copies), segment-major: ``obs (S, T+1, E, 36)``,
    ``actions (S, T, E, k, 8)``, ``logp``, ``values``, ``rewards``, ``env_steps``,
    ``terminated``, ``truncated`` ``(S, T, E)``, ``versions (S, T)``."""
    fields = ("obs", "actions", "logp", "values", "rewards", "env_steps", "terminated", "truncated")
    out = {f: np.stack([np.stack(getattr(s, f)) for s in segments]) for f in fields}
    out["versions"] = np.stack([s.versions for s in segments])
    return out
