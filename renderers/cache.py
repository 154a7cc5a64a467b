"""A small least-recently-used cache with an eviction hook (GL buffers must be released).

The one LRU of the project: renderers keep lookups and framebuffers in it, and meshloc
keeps map-view features, renders and per-candidate data in it.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Callable, Generic, Hashable, TypeVar

K = TypeVar("K", bound=Hashable)
V = TypeVar("V")


class LRUCache(OrderedDict, Generic[K, V]):
    """At most ``size`` entries; the least recently used goes first (``on_evict`` sees its value)."""

    def __init__(self, size: int = 8, on_evict: Callable[[V], None] | None = None) -> None:
        super().__init__()
        if size < 1:
            raise ValueError(f"cache size must be >= 1, got {size}")
        self.size = int(size)
        self.on_evict = on_evict

    def get_or_make(self, key: K, make: Callable[[], V]) -> V:
        """The cached value of ``key`` (now the most recent), or ``make()`` stored under it."""
        if key in self:
            self.move_to_end(key)
            return self[key]
        val = make()
        self.put(key, val)
        return val

    def get_recent(self, key: K, default=None):
        """``get`` that also marks the entry as the most recently used."""
        if key in self:
            self.move_to_end(key)
            return self[key]
        return default

    def put(self, key: K, value: V) -> None:
        self[key] = value
        self.move_to_end(key)
        while len(self) > self.size:
            _, old = self.popitem(last=False)
            if self.on_evict is not None:
                self.on_evict(old)
