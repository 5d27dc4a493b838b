"""A small cache of what the refinement derives from the volumes it is given.

The registrar refines one prepared CT dozens of times per registration (hypotheses,
spins, passes, other bones); each call cropped the bone, measured it, merged it into
its soft-tissue context and block-averaged the volume pyramid again (measured:
docs/registration.md). :func:`derived` keeps those results for
the next call with the same :class:`~kneereg.volume.Volume` objects.

Entries are keyed by the objects' identity, their data buffer, shape, spacing and
origin, and hold the objects themselves (so an id is not reused while cached); the
least recently used go beyond :data:`SIZE` entries or :data:`MAX_BYTES` of results.
Changing a Volume's data *in place* is not seen: make a new Volume (as every kneereg
function does).
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from typing import Any, Callable, Hashable, TypeVar

from .volume import Volume

__all__ = ["derived", "clear", "SIZE", "MAX_BYTES"]

SIZE = 32
"""Entries kept (a knee registration uses ~15: four bones, their contexts and levels)."""

MAX_BYTES = 1 << 30
"""At most this much voxel data is kept (a femur's merged context is ~25 MB at 1 mm)."""

T = TypeVar("T")
_items: OrderedDict[tuple, tuple[tuple, Any]] = OrderedDict()
_lock = threading.Lock()


def _key(obj: Any) -> Hashable:
    if isinstance(obj, Volume):
        return (id(obj), obj.data.__array_interface__["data"][0], obj.data.shape, tuple(obj.spacing), tuple(obj.origin))
    try:
        hash(obj)
    except TypeError:  # e.g. an array given where a Volume belongs: make() will say so
        return ("id", id(obj))
    return obj


def _nbytes(obj: Any) -> int:
    if isinstance(obj, Volume):
        return int(obj.data.nbytes)
    if isinstance(obj, (list, tuple)):
        return sum(_nbytes(o) for o in obj)
    return 0


def derived(kind: Hashable, objects: tuple, make: Callable[[], T]) -> T:
    """``make()``, or its result from an earlier call with the same ``kind`` and
    ``objects`` (Volumes by identity, anything else by value)."""
    key = (kind, *(_key(o) for o in objects))
    with _lock:
        hit = _items.get(key)
        if hit is not None:
            _items.move_to_end(key)
            return hit[1]
    out = make()
    with _lock:
        _items[key] = (objects, out)
        total = sum(_nbytes(v[1]) for v in _items.values())
        while len(_items) > 1 and (len(_items) > SIZE or total > MAX_BYTES):
            total -= _nbytes(_items.popitem(last=False)[1][1])
    return out


def clear() -> None:
    """Drop every entry (frees the memory the derived volumes hold)."""
    with _lock:
        _items.clear()
