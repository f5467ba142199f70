"""A grain-style data loader in pure numpy: sources, sampler, operations, worker processes.

The design is google/grain's, reduced to what jaxcal needs and kept dependency-free:

- A **data source** is a protocol, not a base class: ``__len__``, ``__getitem__(record_key)``
  returning one element (a dict of numpy arrays), and a ``__repr__`` that identifies it (the
  repr is stored in the iterator state and checked on restore).
- :class:`IndexSampler` maps a *position* in this process's sequence to a
  :class:`RecordMetadata`: which record to read (``record_key``), its *global index*
  (unique across shards and epochs) and a per-record ``np.random.Generator`` seeded with
  ``np.random.Philox(key=seed + index)``. Any position can be recomputed from nothing, which is
  what makes resuming exact and workers deterministic.
- Operations: :class:`MapTransform` (``map(element)``), :class:`RandomMapTransform`
  (``random_map(element, rng)``, given the record's generator) and :class:`Batch` (stack
  consecutive elements). Maps after ``Batch`` see whole batches.
- :class:`DataLoader` runs the pipeline in-process (``worker_count=0``) or in worker processes
  with ``worker_buffer_size`` steps prefetched per worker.

Unlike grain, a *step* (one batch) is the unit of work handed to a worker: step ``s`` always
holds sampler positions ``[s B, (s + 1) B)``, whichever worker builds it. The batches are
therefore the same for any ``worker_count``, and the iterator state is just the next step
(plus the identity of sampler and source): ``get_state()`` is a small JSON-able dict and
``set_state()`` resumes with exactly the batches an uninterrupted run would have produced,
with or without workers, even with a different worker count.

Workers are started with ``spawn`` (or ``forkserver``), never ``fork``: forking a process in
which JAX or XLA has started its thread pools can deadlock the child. A worker pins JAX to the
CPU (a loader must not take accelerator memory from the training step) and sends an exception
back to the main process, where it is re-raised with the worker's traceback attached; a worker
that dies is reported instead of waited for. Large arrays (images) leave a worker through shared
memory blocks, which the main process copies out and frees, as grain does; small ones are pickled.

The same sources and operations run under the real ``grain.DataLoader``: sources satisfy grain's
protocol as they are, and :func:`as_grain_operations` wraps the operations in grain's classes.
"""

from __future__ import annotations

import abc
import dataclasses
import math
import multiprocessing
import os
import pickle
import queue
import sys
import time
import traceback
import weakref
from collections.abc import Iterator, Sequence
from multiprocessing import shared_memory
from typing import Any, Protocol, runtime_checkable

import numpy as np

STATE_VERSION = 1
# How long the main process waits on a worker's queue before checking that the worker lives.
_POLL_S = 0.5
# Arrays at least this large leave a worker through shared memory, smaller ones are pickled.
_SHARED_MIN_BYTES = 1 << 16


# ---- data sources ---------------------------------------------------------------------------


@runtime_checkable
class RandomAccessDataSource(Protocol):
    """What a data source provides (grain's protocol): random access to ``len(self)`` records."""

    def __len__(self) -> int: ...

    def __getitem__(self, record_key: int) -> Any: ...

    def __repr__(self) -> str: ...


class InMemoryDataSource:
    """``source``, each record read from it once and kept: a pool of large PNG views costs tens
    of milliseconds a record to decode, more than the training step it feeds. Memory grows to
    the whole source, so it is opt-in (``TrainConfig.cache_sources``). Records come back as
    shallow copies (a transform may replace a field, not mutate the cached arrays); the
    ``repr`` is the source's: a pipeline over the cached source is the same pipeline."""

    def __init__(self, source: RandomAccessDataSource):
        self._source = source
        self._records: dict[int, Any] = {}

    def __len__(self) -> int:
        return len(self._source)

    def __getitem__(self, record_key: int) -> Any:
        key = int(record_key)
        if key not in self._records:
            self._records[key] = self._source[key]
        record = self._records[key]
        return dict(record) if isinstance(record, dict) else record

    def __repr__(self) -> str:
        return repr(self._source)


class ConcatDataSource:
    """Records of several sources one after another (grain's ``concatenate``): key ``k`` of
    the whole is key ``k - offset`` of the part it falls in. ``lengths`` takes only the first
    records of each part (``None``: all of them), so that a limit on one source's records
    leaves the next one's reachable."""

    def __init__(self, sources, lengths=None):
        self._sources = tuple(sources)
        if not self._sources:
            raise ValueError("ConcatDataSource needs at least one source")
        lengths = [None] * len(self._sources) if lengths is None else list(lengths)
        if len(lengths) != len(self._sources):
            raise ValueError(f"{len(lengths)} lengths for {len(self._sources)} sources")
        self._lengths = tuple(
            len(source) if n is None else min(len(source), int(n))
            for source, n in zip(self._sources, lengths, strict=True)
        )
        if min(self._lengths) < 1:
            raise ValueError(f"every part needs at least one record, got lengths {self._lengths}")
        self._starts = np.cumsum((0,) + self._lengths)

    def __len__(self) -> int:
        return int(self._starts[-1])

    def __getitem__(self, record_key: int) -> Any:
        key = int(record_key)
        if not 0 <= key < len(self):
            raise IndexError(f"record {key} outside [0, {len(self)})")
        part = int(np.searchsorted(self._starts, key, side="right")) - 1
        return self._sources[part][key - int(self._starts[part])]

    def __repr__(self) -> str:
        pairs = zip(self._sources, self._lengths, strict=True)
        parts = ", ".join(f"{source!r}[:{n}]" for source, n in pairs)
        return f"ConcatDataSource({parts})"


# ---- sharding -------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ShardOptions:
    """Which contiguous part of the records this process reads.

    ``drop_remainder=False`` gives the ``num_records % shard_count`` leftover records to the first
    shards (one each); ``True`` drops them so that every shard has the same number of records."""

    shard_index: int
    shard_count: int
    drop_remainder: bool = False

    def __post_init__(self):
        if self.shard_count < 1:
            raise ValueError(f"shard_count must be at least 1, got {self.shard_count}")
        if not 0 <= self.shard_index < self.shard_count:
            raise ValueError(
                f"shard_index must be in [0, {self.shard_count - 1}], got {self.shard_index}"
            )


class NoSharding(ShardOptions):
    """Every process reads all records."""

    def __init__(self):
        super().__init__(shard_index=0, shard_count=1, drop_remainder=False)


class ShardByJaxProcess(ShardOptions):
    """One shard per JAX process (multi-host training); JAX is imported only here."""

    def __init__(self, drop_remainder: bool = False):
        import jax

        super().__init__(
            shard_index=jax.process_index(),
            shard_count=jax.process_count(),
            drop_remainder=drop_remainder,
        )


def even_split(num_records: int, shard_options: ShardOptions) -> tuple[int, int]:
    """The half-open record range ``[start, stop)`` of ``shard_options``' shard."""
    per_shard, leftover = divmod(num_records, shard_options.shard_count)
    index = shard_options.shard_index
    if shard_options.drop_remainder:
        return per_shard * index, per_shard * (index + 1)
    return (
        per_shard * index + min(index, leftover),
        per_shard * (index + 1) + min(index + 1, leftover),
    )


# ---- sampler --------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class RecordMetadata:
    """One sampler position: the global ``index``, the ``record_key`` to read, its generator."""

    index: int
    record_key: int
    rng: np.random.Generator


def record_rng(seed: int, index: int) -> np.random.Generator:
    """The generator of the record at global ``index`` (grain's ``Philox(key=seed + index)``)."""
    return np.random.Generator(np.random.Philox(key=seed + index))


class IndexSampler:
    """Shard, shuffle and repeat ``num_records`` records; random access to every position.

    This process's sequence is its shard's records, ``num_epochs`` times over (``None``: forever),
    each epoch in a fresh order when ``shuffle``. Position ``p`` of shard ``i`` of ``n`` has the
    global index ``p n + i``: unique over shards and epochs, so the per-record generators never
    repeat. Batches run on across epoch boundaries, as in grain."""

    def __init__(
        self,
        num_records: int,
        shard_options: ShardOptions | None = None,
        shuffle: bool = False,
        num_epochs: int | None = 1,
        seed: int = 0,
    ):
        if int(num_records) < 1:
            raise ValueError(f"IndexSampler needs at least one record, got {num_records}")
        if num_epochs is not None and int(num_epochs) < 1:
            raise ValueError(f"num_epochs must be positive or None, got {num_epochs}")
        if not isinstance(seed, int | np.integer) or not 0 <= int(seed) < 2**32:
            raise ValueError(f"seed must be an integer in [0, 2**32), got {seed!r}")
        self.num_records = int(num_records)
        self.shard_options = shard_options if shard_options is not None else NoSharding()
        self.shuffle = bool(shuffle)
        self.num_epochs = None if num_epochs is None else int(num_epochs)
        self.seed = int(seed)
        self._start, self._stop = even_split(self.num_records, self.shard_options)
        if self._stop <= self._start:
            raise ValueError(
                f"shard {self.shard_options.shard_index} of {self.shard_options.shard_count} "
                f"gets no record out of {self.num_records}"
            )
        self._permutation_epoch = -1
        self._permutation = None

    @property
    def records_per_epoch(self) -> int:
        """How many records this shard reads per epoch."""
        return self._stop - self._start

    @property
    def num_positions(self) -> int | None:
        """The length of this process's sequence (``None``: endless)."""
        if self.num_epochs is None:
            return None
        return self.records_per_epoch * self.num_epochs

    def __len__(self) -> int:
        total = self.num_positions
        return sys.maxsize if total is None else total

    def _epoch_order(self, epoch: int) -> np.ndarray:
        # One permutation per epoch, from its own stream (not any record's generator).
        if epoch != self._permutation_epoch:
            generator = np.random.Generator(
                np.random.Philox(np.random.SeedSequence([self.seed, epoch]))
            )
            self._permutation = generator.permutation(self.records_per_epoch)
            self._permutation_epoch = epoch
        return self._permutation

    def __getitem__(self, position: int) -> RecordMetadata:
        position = int(position)
        total = self.num_positions
        if position < 0 or (total is not None and position >= total):
            raise IndexError(f"sampler position {position} outside [0, {total})")
        epoch, within = divmod(position, self.records_per_epoch)
        if self.shuffle:
            within = int(self._epoch_order(epoch)[within])
        index = position * self.shard_options.shard_count + self.shard_options.shard_index
        return RecordMetadata(index, self._start + within, record_rng(self.seed, index))

    def __iter__(self) -> Iterator[RecordMetadata]:
        position = 0
        while self.num_positions is None or position < self.num_positions:
            yield self[position]
            position += 1

    def __repr__(self) -> str:
        return (
            f"IndexSampler(num_records={self.num_records}, shard_options={self.shard_options!r}, "
            f"shuffle={self.shuffle}, num_epochs={self.num_epochs}, seed={self.seed})"
        )


# ---- operations -----------------------------------------------------------------------------


class MapTransform(abc.ABC):
    """A 1:1 transformation: ``map(element) -> element``."""

    @abc.abstractmethod
    def map(self, element):
        """The transformed element."""


class RandomMapTransform(abc.ABC):
    """A 1:1 random transformation, given the record's own generator."""

    @abc.abstractmethod
    def random_map(self, element, rng: np.random.Generator):
        """The transformed element; all randomness must come from ``rng``."""


# grain's short names.
Map = MapTransform
RandomMap = RandomMapTransform


@dataclasses.dataclass(frozen=True)
class Batch:
    """Stack ``batch_size`` consecutive elements; a last short batch is kept unless dropped."""

    batch_size: int
    drop_remainder: bool = False

    def __post_init__(self):
        if int(self.batch_size) < 1:
            raise ValueError(f"batch_size must be positive, got {self.batch_size}")


def stack_elements(elements: Sequence[Any]):
    """Stack a list of like-structured elements (dicts, tuples, lists of arrays) leaf by leaf."""
    first = elements[0]
    if isinstance(first, dict):
        return {key: stack_elements([e[key] for e in elements]) for key in first}
    if isinstance(first, tuple | list):
        return type(first)(stack_elements(list(leaves)) for leaves in zip(*elements, strict=True))
    return np.stack([np.asarray(e) for e in elements])


@dataclasses.dataclass(frozen=True)
class _Pipeline:
    """What one step computes: read a batch's records, map them, stack them, map the batch.

    Picklable (it is what worker processes receive); pure given the step number."""

    data_source: Any
    sampler: IndexSampler
    element_ops: tuple
    batch: Batch | None
    batch_ops: tuple

    @classmethod
    def build(cls, data_source, sampler, operations) -> _Pipeline:
        operations = tuple(operations)
        batches = [i for i, op in enumerate(operations) if isinstance(op, Batch)]
        if len(batches) > 1:
            raise ValueError(f"at most one Batch operation is supported, got {len(batches)}")
        split = batches[0] if batches else len(operations)
        element_ops, batch_ops = operations[:split], operations[split + 1 :]
        for op in operations:
            if not isinstance(op, MapTransform | RandomMapTransform | Batch):
                raise ValueError(
                    f"operation {op!r} is not a MapTransform, RandomMapTransform or Batch"
                )
        if any(isinstance(op, RandomMapTransform) for op in batch_ops):
            raise ValueError(
                "a RandomMapTransform after Batch has no record of its own to draw from: "
                "put random maps before Batch"
            )
        batch = operations[split] if batches else None
        return cls(data_source, sampler, element_ops, batch, batch_ops)

    @property
    def num_steps(self) -> int | None:
        total = self.sampler.num_positions
        if total is None or self.batch is None:
            return total
        size = self.batch.batch_size
        return total // size if self.batch.drop_remainder else math.ceil(total / size)

    def positions(self, step: int) -> range:
        if self.batch is None:
            return range(step, step + 1)
        start = step * self.batch.batch_size
        stop = start + self.batch.batch_size
        total = self.sampler.num_positions
        return range(start, stop if total is None else min(stop, total))

    def element(self, position: int):
        metadata = self.sampler[position]
        element = self.data_source[metadata.record_key]
        for op in self.element_ops:
            if isinstance(op, RandomMapTransform):
                element = op.random_map(element, metadata.rng)
            else:
                element = op.map(element)
        return element

    def produce(self, step: int):
        elements = [self.element(position) for position in self.positions(step)]
        if self.batch is None:
            return elements[0]
        batch = stack_elements(elements)
        for op in self.batch_ops:
            batch = op.map(batch)
        return batch

    def identity(self) -> dict:
        """What a saved state must match to be restored into this pipeline."""
        return {
            "sampler": repr(self.sampler),
            "data_source": repr(self.data_source),
            "batch": None if self.batch is None else repr(self.batch),
        }


# ---- the loader and its iterator ------------------------------------------------------------


class DataLoader:
    """Read ``data_source`` in ``sampler``'s order through ``operations``.

    ``worker_count`` processes build steps in parallel, each keeping up to
    ``worker_buffer_size`` finished steps ahead of the consumer. ``start_method`` is
    ``"spawn"`` (default) or ``"forkserver"``; both start workers from a clean interpreter, so
    the source and operations must be picklable (module-level classes)."""

    def __init__(
        self,
        *,
        data_source,
        sampler: IndexSampler,
        operations: Sequence = (),
        worker_count: int = 0,
        worker_buffer_size: int = 2,
        start_method: str = "spawn",
    ):
        if int(worker_count) < 0:
            raise ValueError(f"worker_count must be non-negative, got {worker_count}")
        if int(worker_buffer_size) < 1:
            raise ValueError(f"worker_buffer_size must be positive, got {worker_buffer_size}")
        if start_method not in ("spawn", "forkserver"):
            raise ValueError(
                f"start_method must be 'spawn' or 'forkserver', got {start_method!r}: "
                "'fork' can deadlock a process in which JAX has started threads"
            )
        if len(data_source) < sampler.num_records:
            raise ValueError(
                f"{data_source!r} has {len(data_source)} records, the sampler expects "
                f"{sampler.num_records}"
            )
        self._pipeline = _Pipeline.build(data_source, sampler, operations)
        self.worker_count = int(worker_count)
        self.worker_buffer_size = int(worker_buffer_size)
        self.start_method = start_method

    @property
    def num_steps(self) -> int | None:
        """How many outputs (batches) one pass of the sampler gives (``None``: endless)."""
        return self._pipeline.num_steps

    def __iter__(self) -> DataLoaderIterator:
        return DataLoaderIterator(self)


class DataLoaderIterator(Iterator):
    """Yields the loader's outputs in order; ``get_state``/``set_state`` save and resume."""

    def __init__(self, loader: DataLoader):
        self._pipeline = loader._pipeline
        self._next_step = 0
        self._pool = None
        if loader.worker_count > 0:
            self._pool = _WorkerPool(
                self._pipeline,
                loader.worker_count,
                loader.worker_buffer_size,
                loader.start_method,
            )

    def __next__(self):
        total = self._pipeline.num_steps
        if total is not None and self._next_step >= total:
            raise StopIteration
        step = self._next_step
        if self._pool is None:
            output = self._pipeline.produce(step)
        else:
            output = self._pool.get(step, total)
        self._next_step = step + 1
        return output

    def get_state(self) -> dict:
        """A JSON-able dict: the next step and what it refers to."""
        return {"version": STATE_VERSION, "next_step": self._next_step, **self._pipeline.identity()}

    def set_state(self, state: dict) -> None:
        """Resume at ``state`` (from :meth:`get_state` of a loader built the same way)."""
        if not isinstance(state, dict) or state.get("version") != STATE_VERSION:
            raise ValueError(f"not a loader state of version {STATE_VERSION}: {state!r}")
        for key, value in self._pipeline.identity().items():
            if state.get(key) != value:
                raise ValueError(
                    f"loader state was saved for {key} {state.get(key)!r}, "
                    f"this loader has {value!r}"
                )
        step = state.get("next_step")
        if not isinstance(step, int) or step < 0:
            raise ValueError(f"loader state has an invalid next_step {step!r}")
        self._next_step = step
        if self._pool is not None:
            self._pool.restart_at(step)

    def close(self) -> None:
        """Stop the worker processes (also done when the iterator is garbage-collected)."""
        if self._pool is not None:
            self._pool.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc_info):
        self.close()


# ---- worker processes -----------------------------------------------------------------------


class _WorkerPool:
    """``count`` processes; step ``s`` is built by worker ``s % count``, in order.

    Each worker has its own request and result queue and serves requests first come, first
    served, so reading the workers' result queues in step order gives the steps in order.
    Requests carry a generation number: after ``restart_at`` (a ``set_state`` or an error),
    results still in flight from the previous generation are read and dropped."""

    def __init__(self, pipeline: _Pipeline, count: int, buffer_size: int, start_method: str):
        try:
            payload = pickle.dumps(pipeline)
        except Exception as error:
            raise ValueError(
                f"worker_count > 0 needs a picklable data source and operations: {error}"
            ) from error
        context = multiprocessing.get_context(start_method)
        self._count = count
        self._window = count * buffer_size
        self._requests = [context.Queue() for _ in range(count)]
        self._results = [context.Queue() for _ in range(count)]
        self._stop = context.Event()
        self._processes = [
            context.Process(
                target=_worker_main,
                args=(payload, self._requests[w], self._results[w], self._stop, os.getpid()),
                name=f"jaxcal-data-worker-{w}",
                daemon=True,
            )
            for w in range(count)
        ]
        for process in self._processes:
            process.start()
        self._generation = 0
        self._submitted = 0
        self._finalizer = weakref.finalize(
            self, _shutdown, self._processes, self._requests, self._results, self._stop
        )

    def restart_at(self, step: int) -> None:
        self._generation += 1
        self._submitted = step

    def get(self, step: int, total: int | None):
        if self._submitted < step:
            self._submitted = step
        limit = step + self._window if total is None else min(step + self._window, total)
        while self._submitted < limit:
            worker = self._submitted % self._count
            self._requests[worker].put((self._generation, self._submitted))
            self._submitted += 1
        worker = step % self._count
        while True:
            generation, result_step, ok, payload = self._receive(worker, step)
            if generation is None:  # the worker could not start
                self.restart_at(step)
                _raise_from_worker(payload, worker)
            if generation != self._generation:  # from before a restart: drop it
                if ok:
                    _release(payload)
                continue
            if result_step != step:
                raise RuntimeError(f"data worker {worker} sent step {result_step}, expected {step}")
            if not ok:
                # The step is lost with the error: ask again next time rather than wait forever.
                self.restart_at(step)
                _raise_from_worker(payload, worker)
            return _unshare(payload)

    def _receive(self, worker: int, step: int):
        while True:
            try:
                return self._results[worker].get(timeout=_POLL_S)
            except queue.Empty:
                process = self._processes[worker]
                if not process.is_alive():
                    self.restart_at(step)
                    raise RuntimeError(
                        f"data worker {worker} exited with code {process.exitcode} "
                        f"while building step {step}"
                    ) from None

    def close(self) -> None:
        self._finalizer()


def _shutdown(processes, requests, results, stop, timeout_s: float = 5.0) -> None:
    """Stop the workers, reading (and freeing the shared memory of) what they still send."""
    stop.set()
    for request_queue in requests:
        try:
            request_queue.put(None)
        except (OSError, ValueError):
            pass
    deadline = time.monotonic() + timeout_s
    while any(p.is_alive() for p in processes) and time.monotonic() < deadline:
        _drain(results)
        for process in processes:
            process.join(timeout=0.05)
    for process in processes:
        if process.is_alive():
            process.terminate()
            process.join(timeout=2.0)
    _drain(results)
    for channel in (*requests, *results):
        channel.cancel_join_thread()
        channel.close()


def _drain(results) -> None:
    for result_queue in results:
        while True:
            try:
                _, _, ok, payload = result_queue.get_nowait()
            except (queue.Empty, OSError, ValueError, EOFError):
                break
            if ok:
                _release(payload)


# ---- shared memory: large arrays cross from worker to main process without pickling ---------


@dataclasses.dataclass(frozen=True)
class _SharedArray:
    """A reference to an array a worker left in a shared memory block."""

    name: str
    shape: tuple
    dtype: str


def _map_leaves(fn, tree):
    if isinstance(tree, dict):
        return {key: _map_leaves(fn, value) for key, value in tree.items()}
    if isinstance(tree, tuple | list):
        return type(tree)(_map_leaves(fn, value) for value in tree)
    return fn(tree)


def _share(tree):
    """Move the large arrays of ``tree`` into shared memory blocks (in a worker)."""
    created = []

    def move(leaf):
        if (
            not isinstance(leaf, np.ndarray)
            or leaf.nbytes < _SHARED_MIN_BYTES
            or leaf.dtype.hasobject
            or not _shared_memory_has_room(leaf.nbytes)
        ):
            return leaf
        block = shared_memory.SharedMemory(create=True, size=leaf.nbytes)
        created.append(block.name)
        np.ndarray(leaf.shape, leaf.dtype, buffer=block.buf)[...] = leaf
        block.close()
        return _SharedArray(block.name, leaf.shape, leaf.dtype.str)

    try:
        return _map_leaves(move, tree)
    except BaseException:
        for name in created:
            _free_block(name)
        raise


def _shared_memory_has_room(nbytes: int) -> bool:
    # Writing past a full /dev/shm kills the writer with SIGBUS: fall back to pickling instead.
    try:
        stats = os.statvfs("/dev/shm")
    except OSError:
        return False
    return stats.f_bavail * stats.f_frsize > 4 * nbytes


def _unshare(tree):
    """Copy shared arrays of ``tree`` into process memory and free their blocks (main)."""

    def take(leaf):
        if not isinstance(leaf, _SharedArray):
            return leaf
        block = shared_memory.SharedMemory(name=leaf.name)
        try:
            return np.ndarray(leaf.shape, np.dtype(leaf.dtype), buffer=block.buf).copy()
        finally:
            block.close()
            block.unlink()

    return _map_leaves(take, tree)


def _release(tree) -> None:
    """Free the shared blocks of a result that will not be used."""
    _map_leaves(
        lambda leaf: _free_block(leaf.name) if isinstance(leaf, _SharedArray) else None, tree
    )


def _free_block(name: str) -> None:
    try:
        block = shared_memory.SharedMemory(name=name)
    except FileNotFoundError:
        return
    block.close()
    block.unlink()


def _pack_error(error: BaseException) -> tuple:
    text = "".join(traceback.format_exception(error))
    try:
        return pickle.dumps(error), text
    except Exception:
        return pickle.dumps(RuntimeError(f"{type(error).__name__}: {error}")), text


def _raise_from_worker(payload: tuple, worker: int):
    error_bytes, text = payload
    error = pickle.loads(error_bytes)
    error.add_note(f"raised in data worker {worker}:\n{text}")
    raise error


def _pin_jax_to_cpu() -> None:
    # Workers may render with JAX (the streets source); they must not take accelerator memory.
    if "jax" in sys.modules:
        sys.modules["jax"].config.update("jax_platforms", "cpu")
    else:
        os.environ["JAX_PLATFORMS"] = "cpu"


def _worker_main(payload: bytes, requests, results, stop, parent_pid: int) -> None:
    _pin_jax_to_cpu()
    try:
        pipeline: _Pipeline = pickle.loads(payload)
    except BaseException as error:
        results.put((None, None, False, _pack_error(error)))
        return
    if "cv2" in sys.modules:  # parallelism comes from the workers: one OpenCV thread each
        sys.modules["cv2"].setNumThreads(1)
    while not stop.is_set():
        try:
            request = requests.get(timeout=5.0)
        except queue.Empty:
            if os.getppid() != parent_pid:  # the main process is gone
                return
            continue
        if request is None or stop.is_set():
            return
        generation, step = request
        try:
            results.put((generation, step, True, _share(pipeline.produce(step))))
        except Exception as error:
            results.put((generation, step, False, _pack_error(error)))


# ---- running the same pipeline under grain --------------------------------------------------


def as_grain_operations(operations: Sequence) -> list:
    """``operations`` wrapped in the real grain's classes, for ``grain.DataLoader``."""
    import grain

    classes = _grain_adapters()
    converted = []
    for op in operations:
        if isinstance(op, Batch):
            converted.append(grain.transforms.Batch(op.batch_size, op.drop_remainder))
        elif isinstance(op, RandomMapTransform):
            converted.append(classes["GrainRandomMap"](op))
        elif isinstance(op, MapTransform):
            converted.append(classes["GrainMap"](op))
        else:
            raise ValueError(f"operation {op!r} has no grain equivalent")
    return converted


_GRAIN_ADAPTERS: dict = {}


def _grain_adapters() -> dict:
    """grain subclasses that delegate to our operations, made once grain is imported.

    They are reachable as attributes of this module (``__getattr__`` below), so grain's worker
    processes can unpickle them."""
    if not _GRAIN_ADAPTERS:
        import grain

        def map_(self, element):
            return self.op.map(element)

        def random_map(self, element, rng):
            return self.op.random_map(element, rng)

        def init(self, op):
            self.op = op

        for name, base, method in (
            ("GrainMap", grain.transforms.Map, {"map": map_}),
            ("GrainRandomMap", grain.transforms.RandomMap, {"random_map": random_map}),
        ):
            namespace = {"__init__": init, "__module__": __name__, "__qualname__": name, **method}
            _GRAIN_ADAPTERS[name] = type(name, (base,), namespace)
    return _GRAIN_ADAPTERS


def __getattr__(name: str):
    if name in ("GrainMap", "GrainRandomMap"):
        return _grain_adapters()[name]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
