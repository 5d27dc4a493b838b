"""The refinement's cache of derived volumes (kneereg.volume_cache)."""

import numpy as np

from kneereg import volume_cache
from kneereg.volume import Volume


def test_same_volume_hits_a_new_one_misses():
    volume_cache.clear()
    v = Volume(np.ones((4, 5, 6), np.float32), 2.0)
    calls = []

    def make():
        calls.append(1)
        return v.block_mean(2)

    a = volume_cache.derived("bm", (v,), make)
    assert volume_cache.derived("bm", (v,), make) is a and len(calls) == 1
    # same values, another object; or the same object moved: computed anew
    volume_cache.derived("bm", (Volume(v.data.copy(), 2.0),), make)
    v.origin = v.origin + 1.0
    volume_cache.derived("bm", (v,), make)
    volume_cache.derived(("bm", 3), (v,), make)  # another kind
    assert len(calls) == 4


def test_least_recently_used_entries_go():
    volume_cache.clear()
    vols = [Volume(np.zeros((2, 2, 2), np.float32)) for _ in range(volume_cache.SIZE + 3)]
    for i, v in enumerate(vols):
        volume_cache.derived("k", (v,), lambda i=i: i)
    assert len(volume_cache._items) == volume_cache.SIZE
    assert volume_cache.derived("k", (vols[0],), lambda: "again") == "again"  # evicted
    assert volume_cache.derived("k", (vols[-1],), lambda: "again") == len(vols) - 1  # kept


def test_a_failing_make_caches_nothing():
    volume_cache.clear()
    arr = np.zeros(3)

    def bad():
        raise ValueError("context: expected a kneereg.Volume")

    for _ in range(2):
        try:
            volume_cache.derived("x", (arr,), bad)
        except ValueError:
            pass
    assert not volume_cache._items


def test_results_beyond_the_byte_budget_go(monkeypatch):
    volume_cache.clear()
    monkeypatch.setattr(volume_cache, "MAX_BYTES", 3 * 4000)  # three 1000-voxel float32 results
    vols = [Volume(np.zeros((10, 10, 10), np.float32)) for _ in range(5)]
    for v in vols:
        volume_cache.derived("copy", (v,), lambda v=v: Volume(v.data.copy()))
    assert len(volume_cache._items) == 3
    assert volume_cache.derived("copy", (vols[0],), lambda: "again") == "again"
