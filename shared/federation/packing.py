"""Model weights as a few flat arrays, for sending over Flower.

Flower moves every array of a record as its own object, one request each, across each hop
(SuperLink <-> SuperNode <-> ClientApp). The backbone has a few hundred tensors, so sending
them one by one costs seconds per message even on loopback (measured: about 30 ms per object
between SuperNode and SuperLink). Packed, the whole model is one array per dtype, which Flower
splits into its own large chunks. Both sides derive the same `Layout` from the model (keys in
sorted order), so nothing but the flat arrays travels.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Entry:
    key: str
    dtype: str
    shape: tuple[int, ...]

    @property
    def size(self) -> int:
        return int(np.prod(self.shape, dtype=np.int64))


@dataclass(frozen=True)
class Layout:
    entries: tuple[Entry, ...]

    @staticmethod
    def of(state: Mapping[str, object]) -> Layout:
        """The layout of a state dict (torch tensors or numpy arrays)."""
        arrays = {k: _numpy(v) for k, v in state.items()}
        return Layout(tuple(Entry(k, str(arrays[k].dtype), tuple(arrays[k].shape)) for k in sorted(arrays)))

    def sizes(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for e in self.entries:
            out[e.dtype] = out.get(e.dtype, 0) + e.size
        return out

    def pack(self, state: Mapping[str, object]) -> dict[str, np.ndarray]:
        """One contiguous 1-D array per dtype (keys: dtype names)."""
        parts: dict[str, list[np.ndarray]] = {}
        for e in self.entries:
            parts.setdefault(e.dtype, []).append(_numpy(state[e.key]).reshape(-1))
        return {dtype: np.ascontiguousarray(np.concatenate(p)) for dtype, p in parts.items()}

    def problem(self, flat: Mapping[str, np.ndarray]) -> str | None:
        """Why `flat` is not a packing of this layout (None if it is)."""
        expected = self.sizes()
        if set(flat) != set(expected):
            return f"packed arrays {sorted(flat)}, expected {sorted(expected)}"
        for dtype, n in expected.items():
            arr = flat[dtype]
            if str(arr.dtype) != dtype or arr.ndim != 1 or arr.shape[0] != n:
                return f"packed {dtype} array has dtype {arr.dtype} and shape {tuple(arr.shape)}, expected ({n},)"
        return None

    def unpack(self, flat: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The state dict (numpy views into `flat`) in layout order; call `problem` first."""
        offsets = {dtype: 0 for dtype in flat}
        out = {}
        for e in self.entries:
            start = offsets[e.dtype]
            out[e.key] = flat[e.dtype][start : start + e.size].reshape(e.shape)
            offsets[e.dtype] = start + e.size
        return out


def _numpy(value) -> np.ndarray:
    if hasattr(value, "detach"):
        return value.detach().cpu().numpy()
    return np.asarray(value)


def array_record(layout: Layout, state: Mapping[str, object]):
    """`state` packed by `layout` as the Flower `ArrayRecord` both apps send."""
    return packed_record(layout.pack(state))


def packed_record(packed: Mapping[str, np.ndarray]):
    """Already packed arrays (`Layout.pack`) as a Flower `ArrayRecord`."""
    from collections import OrderedDict

    from flwr.app import Array, ArrayRecord

    return ArrayRecord(OrderedDict((k, Array(v)) for k, v in packed.items()))
