"""The grain-style loader: sampler order, sharding, epochs, determinism, resume, worker errors."""

import json
import os
from pathlib import Path

import numpy as np
import pytest

from jaxcal.data.loader import (
    Batch,
    ConcatDataSource,
    DataLoader,
    IndexSampler,
    InMemoryDataSource,
    MapTransform,
    RandomMapTransform,
    ShardByJaxProcess,
    ShardOptions,
    as_grain_operations,
    even_split,
)

# Sources and operations live at module level: worker processes unpickle them by name.


class TinySource:
    """Record ``k`` is ``{"key": k, "image": a 2x3x3 uint8 image that encodes k}``."""

    def __init__(self, n):
        self.n = n

    def __len__(self):
        return self.n

    def __getitem__(self, key):
        image = np.full((2, 3, 3), key % 256, np.uint8)
        return {"key": np.int64(key), "image": image}

    def __repr__(self):
        return f"TinySource({self.n})"


class BadSource(TinySource):
    """Record ``bad`` raises a ValueError naming its file, or kills the worker (``exit=True``)."""

    def __init__(self, n, bad, exit=False):
        super().__init__(n)
        self.bad, self.exit = bad, exit

    def __getitem__(self, key):
        if key == self.bad and self.exit:
            os._exit(3)
        if key == self.bad:
            raise ValueError(f"record {key}: cannot decode frame_{key}.png")
        return super().__getitem__(key)


class BigSource(TinySource):
    """Records with a 120 KB image: large enough to travel through shared memory."""

    def __getitem__(self, key):
        image = np.random.default_rng(key).integers(0, 256, (100, 400, 3), dtype=np.uint8)
        return {"key": np.int64(key), "image": image}


class AddNoise(RandomMapTransform):
    def random_map(self, element, rng):
        return {**element, "noise": rng.standard_normal(2)}


class Double(MapTransform):
    def map(self, element):
        return {**element, "twice": element["key"] * 2}


def keys_of(batches):
    return np.concatenate([batch["key"] for batch in batches]).tolist()


def run(loader, steps=None):
    iterator = iter(loader)
    out = [batch for _, batch in zip(range(steps or 10**9), iterator, strict=False)]
    iterator.close()
    return out


def make_loader(source, *, workers=0, shuffle=True, epochs=2, batch=4, seed=7, drop=False):
    sampler = IndexSampler(
        len(source), ShardOptions(0, 1), shuffle=shuffle, num_epochs=epochs, seed=seed
    )
    return DataLoader(
        data_source=source,
        sampler=sampler,
        operations=[AddNoise(), Double(), Batch(batch, drop_remainder=drop)],
        worker_count=workers,
    )


class CountingSource(TinySource):
    """Counts how often each record is read."""

    def __init__(self, n):
        super().__init__(n)
        self.reads = {}

    def __getitem__(self, key):
        self.reads[key] = self.reads.get(key, 0) + 1
        return super().__getitem__(key)


def test_in_memory_source_reads_each_record_once_and_batches_the_same():
    counting = CountingSource(10)
    cached = InMemoryDataSource(counting)
    assert len(cached) == 10 and repr(cached) == repr(counting)  # the same pipeline identity
    plain = run(make_loader(TinySource(10), epochs=3))
    again = run(make_loader(cached, epochs=3))
    assert len(again) == len(plain)
    for a, b in zip(plain, again, strict=True):
        np.testing.assert_array_equal(a["key"], b["key"])
        np.testing.assert_array_equal(a["image"], b["image"])
        np.testing.assert_array_equal(a["noise"], b["noise"])
    assert counting.reads == {k: 1 for k in range(10)}  # 30 records served, 10 decoded
    record = cached[3]
    record["image"] = None  # a transform replacing a field leaves the cache intact
    assert cached[3]["image"] is not None


def test_concatenated_sources_serve_each_part_in_turn_within_its_limit():
    a, b = TinySource(5), CountingSource(4)
    joined = ConcatDataSource([a, b], lengths=[3, None])
    assert len(joined) == 7
    # The limit on the first part leaves the second reachable, each of its records read once.
    assert [int(joined[key]["key"]) for key in range(7)] == [0, 1, 2, 0, 1, 2, 3]
    assert b.reads == {key: 1 for key in range(4)}
    assert repr(joined) == f"ConcatDataSource({a!r}[:3], {b!r}[:4])"
    for key in (-1, 7):
        with pytest.raises(IndexError, match="outside"):
            joined[key]
    with pytest.raises(ValueError, match="2 lengths for 1 sources"):
        ConcatDataSource([a], lengths=[1, 2])
    with pytest.raises(ValueError, match="at least one record"):
        ConcatDataSource([a, b], lengths=[0, None])


# ---- sampler and sharding ---------------------------------------------------------------


def test_sampler_rng_is_philox_of_seed_plus_global_index():
    sampler = IndexSampler(10, ShardOptions(1, 3), shuffle=True, num_epochs=2, seed=5)
    for position in (0, 4, 5):
        metadata = sampler[position]
        assert metadata.index == position * 3 + 1
        expected = np.random.Generator(np.random.Philox(key=5 + metadata.index)).random(3)
        np.testing.assert_array_equal(metadata.rng.random(3), expected)
    # Random access is reproducible: a fresh sampler gives the same record at any position.
    again = IndexSampler(10, ShardOptions(1, 3), shuffle=True, num_epochs=2, seed=5)
    assert [again[p].record_key for p in (5, 0, 3)] == [sampler[p].record_key for p in (5, 0, 3)]


def test_every_record_once_per_epoch_across_shards():
    num_records, shard_count, epochs = 23, 4, 3
    per_epoch = {epoch: [] for epoch in range(epochs)}
    indices = []
    for shard in range(shard_count):
        sampler = IndexSampler(
            num_records, ShardOptions(shard, shard_count), shuffle=True, num_epochs=epochs, seed=1
        )
        n = sampler.records_per_epoch
        assert sampler.num_positions == n * epochs
        for position, metadata in enumerate(sampler):
            per_epoch[position // n].append(metadata.record_key)
            indices.append(metadata.index)
    for keys in per_epoch.values():
        assert sorted(keys) == list(range(num_records))
    assert len(set(indices)) == len(indices)  # per-record generators never repeat
    # The shuffle differs between epochs.
    assert per_epoch[0] != per_epoch[1]


def test_even_split_remainder_to_first_shards_or_dropped():
    ranges = [even_split(10, ShardOptions(i, 4)) for i in range(4)]
    assert ranges == [(0, 3), (3, 6), (6, 8), (8, 10)]
    dropped = [even_split(10, ShardOptions(i, 4, drop_remainder=True)) for i in range(4)]
    assert dropped == [(0, 2), (2, 4), (4, 6), (6, 8)]


def test_shard_by_jax_process_single_host():
    options = ShardByJaxProcess()
    assert (options.shard_index, options.shard_count) == (0, 1)


def test_bad_sampler_and_shard_arguments_raise():
    with pytest.raises(ValueError, match="shard_index"):
        ShardOptions(3, 3)
    with pytest.raises(ValueError, match="seed"):
        IndexSampler(5, seed=-1)
    with pytest.raises(ValueError, match="no record"):
        IndexSampler(2, ShardOptions(2, 3))


# ---- batches, epochs, determinism --------------------------------------------------------


def test_epoch_boundaries_lose_and_repeat_nothing():
    source = TinySource(10)
    batches = run(make_loader(source, epochs=3, batch=4))
    keys = keys_of(batches)
    assert [len(b["key"]) for b in batches] == [4] * 7 + [2]  # 30 records, batches straddle epochs
    for epoch in range(3):
        assert sorted(keys[10 * epoch : 10 * (epoch + 1)]) == list(range(10))
    dropped = run(make_loader(source, epochs=3, batch=4, drop=True))
    assert keys_of(dropped) == keys[:28]


def test_batches_stack_elements_and_maps_apply():
    batch = run(make_loader(TinySource(6), shuffle=False, epochs=1, batch=3), steps=1)[0]
    assert batch["image"].shape == (3, 2, 3, 3) and batch["image"].dtype == np.uint8
    np.testing.assert_array_equal(batch["key"], [0, 1, 2])
    np.testing.assert_array_equal(batch["twice"], [0, 2, 4])
    assert batch["noise"].shape == (3, 2)


def test_deterministic_and_independent_of_worker_count():
    source = TinySource(13)
    serial = run(make_loader(source, workers=0))
    again = run(make_loader(source, workers=0))
    parallel = run(make_loader(source, workers=2))
    assert len(serial) == len(parallel) == 7
    for a, b, c in zip(serial, again, parallel, strict=True):
        for key in a:
            np.testing.assert_array_equal(a[key], b[key])
            np.testing.assert_array_equal(a[key], c[key])
    other_seed = run(make_loader(source, seed=8))
    assert keys_of(other_seed) != keys_of(serial)


def test_resume_mid_epoch_with_workers_gives_the_remaining_batches():
    source = TinySource(15)
    reference = run(make_loader(source, epochs=2, batch=4))
    iterator = iter(make_loader(source, workers=2, epochs=2, batch=4))
    for _ in range(3):
        next(iterator)
    state = json.loads(json.dumps(iterator.get_state()))
    iterator.close()
    resumed = iter(make_loader(source, workers=1, epochs=2, batch=4))
    resumed.set_state(state)
    rest = list(resumed)
    resumed.close()
    assert len(rest) == len(reference) - 3
    for a, b in zip(reference[3:], rest, strict=True):
        np.testing.assert_array_equal(a["key"], b["key"])
        np.testing.assert_array_equal(a["noise"], b["noise"])


def test_set_state_on_a_running_iterator_discards_prefetched_steps():
    source = TinySource(12)
    reference = run(make_loader(source, epochs=1, batch=2))
    with iter(make_loader(source, workers=2, epochs=1, batch=2)) as iterator:
        first = next(iterator)
        state = iterator.get_state()
        next(iterator), next(iterator)
        iterator.set_state(state)  # rewind while later steps are in flight
        rest = list(iterator)
    assert keys_of([first, *rest]) == keys_of(reference)


def test_state_from_another_loader_is_refused():
    state = iter(make_loader(TinySource(10), seed=1)).get_state()
    with pytest.raises(ValueError, match="sampler"):
        iter(make_loader(TinySource(10), seed=2)).set_state(state)
    same_sampler = IndexSampler(10, ShardOptions(0, 1), shuffle=True, num_epochs=2, seed=1)
    other_source = DataLoader(
        data_source=TinySource(11), sampler=same_sampler, operations=[Batch(4)]
    )
    with pytest.raises(ValueError, match="data_source"):
        iter(other_source).set_state(state)


def shared_blocks():
    return {p.name for p in Path("/dev/shm").glob("psm_*")} if Path("/dev/shm").is_dir() else set()


def test_large_arrays_cross_through_shared_memory_and_are_freed():
    before = shared_blocks()
    source = BigSource(10)
    reference = run(make_loader(source, epochs=1, batch=4))
    with iter(make_loader(source, workers=2, epochs=1, batch=4)) as iterator:
        first = next(iterator)
        state = iterator.get_state()
        next(iterator)
        iterator.set_state(state)  # drops prefetched results: their blocks must be freed too
        rest = list(iterator)
    for a, b in zip(reference, [first, *rest], strict=True):
        np.testing.assert_array_equal(a["image"], b["image"])
    assert shared_blocks() <= before


# ---- worker failures ----------------------------------------------------------------------


def test_worker_error_surfaces_in_the_main_process():
    loader = make_loader(BadSource(12, bad=5), workers=2, shuffle=False, epochs=1, batch=2)
    iterator = iter(loader)
    assert keys_of([next(iterator), next(iterator)]) == [0, 1, 2, 3]
    with pytest.raises(ValueError, match="frame_5.png") as raised:
        next(iterator)
    assert any("data worker" in note for note in raised.value.__notes__)
    # The failed step is asked for again, not waited for forever.
    with pytest.raises(ValueError, match="frame_5.png"):
        next(iterator)
    iterator.close()


def test_worker_that_dies_is_reported():
    loader = make_loader(
        BadSource(8, bad=2, exit=True), workers=1, shuffle=False, epochs=1, batch=2
    )
    # Results the worker had not yet flushed die with it, so the error may come a step early.
    with iter(loader) as iterator, pytest.raises(RuntimeError, match="exited with code 3"):
        list(iterator)


def test_unpicklable_source_with_workers_is_a_clear_error():
    class Local(TinySource):
        pass

    with pytest.raises(ValueError, match="picklable"):
        iter(make_loader(Local(4), workers=1))


def test_random_map_after_batch_is_refused():
    with pytest.raises(ValueError, match="before Batch"):
        DataLoader(
            data_source=TinySource(4),
            sampler=IndexSampler(4),
            operations=[Batch(2), AddNoise()],
        )


# ---- the same pipeline under grain ---------------------------------------------------------


def test_same_source_and_operations_run_under_grain():
    grain = pytest.importorskip("grain")
    source = TinySource(9)
    ours = run(make_loader(source, shuffle=False, epochs=2, batch=4))
    sampler = grain.samplers.IndexSampler(
        num_records=9,
        shard_options=grain.sharding.NoSharding(),
        shuffle=False,
        num_epochs=2,
        seed=7,
    )
    theirs = grain.DataLoader(
        data_source=source,
        sampler=sampler,
        operations=as_grain_operations([AddNoise(), Double(), Batch(4)]),
        worker_count=0,
    )
    theirs = list(theirs)
    assert len(theirs) == len(ours)
    for a, b in zip(ours, theirs, strict=True):
        for key in a:  # the same records, and the same per-record randomness
            np.testing.assert_array_equal(a[key], b[key])
