"""Update codecs: what a site sends instead of its whole new weights, and how the server reads it back.

A site's update is the change it made to the round's global weights: the packed float32 array
(shared/federation/packing.py) minus the one it was sent. A codec is named
`METHOD[:PARAMETER][+QUANT]`:

- `dense`: the whole update;
- `lowrank:R`: per weight matrix (a tensor of 2 or more dimensions, as rows x the rest), the
  update's best rank-R approximation (truncated SVD, Eckart-Young) sent as its two factors, where
  they are smaller than the matrix; vectors and small matrices dense. Each round's factors are the
  update's own (Holden et al.'s federated NeRF keeps a layer's right singular vectors fixed and
  sends only the left factor; that needs the sites and the server to hold the same basis, which
  this codec does not assume);
- `topk:F`: the largest fraction F of the coordinates by magnitude, as indices and values, with
  error feedback: what a round leaves out is added to the site's next update, so every
  coordinate's mass is sent eventually (the residual lives in the site's Flower context);
- `+fp16` or `+int8` quantise what is sent (int8: a float32 scale per block of `BLOCK` values);
  the default is float32.

`none` (the default) sends the weights as before. The other dtypes' arrays (the BatchNorm
counters) are sent as they are. The server decodes before any check, so screening and robust
aggregation see the update the site meant (server/app.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shared.base.errors import UserError

METHODS = ("none", "dense", "lowrank", "topk")
QUANTS = ("fp32", "fp16", "int8")
BLOCK = 256  # int8: values per scale
INDEX_BYTES = 4  # top-k's indices: uint32
VALUE_BYTES = {"fp32": 4, "fp16": 2, "int8": 1 + 4 / BLOCK}  # per value sent, int8 with its share of a scale
PREFIX = "codec."  # the encoded arrays' keys in the reply's record
FLOAT = "float32"  # the packed array a codec encodes; the other dtypes' arrays travel as they are


@dataclass(frozen=True)
class Codec:
    method: str = "none"
    rank: int = 0  # lowrank
    fraction: float = 0.0  # topk
    quant: str = "fp32"

    @staticmethod
    def parse(spec: str) -> Codec:
        text = spec.strip()
        body, _, quant = text.partition("+")
        method, _, parameter = body.partition(":")
        quant = quant or "fp32"
        if method not in METHODS or quant not in QUANTS or (method == "none" and (parameter or "+" in text)):
            raise UserError(
                f"codec {spec!r}: expected none, dense, lowrank:RANK or topk:FRACTION, optionally +fp16 or +int8"
            )
        try:
            if method == "lowrank":
                rank = int(parameter)
                if rank < 1:
                    raise ValueError
                return Codec(method, rank=rank, quant=quant)
            if method == "topk":
                fraction = float(parameter)
                if not 0 < fraction <= 1:
                    raise ValueError
                if fraction * (INDEX_BYTES + VALUE_BYTES[quant]) >= VALUE_BYTES["fp32"]:
                    raise UserError(
                        f"codec {spec!r}: {fraction:g} of the coordinates as index and value is more than the whole "
                        "float32 update (and more than the server takes as a reply): send fewer, or dense"
                    )
                return Codec(method, fraction=fraction, quant=quant)
        except ValueError:
            raise UserError(f"codec {spec!r}: lowrank takes a rank >= 1, topk a fraction in (0, 1]") from None
        if parameter:
            raise UserError(f"codec {spec!r}: {method} takes no parameter")
        return Codec(method, quant=quant)

    @property
    def name(self) -> str:
        if self.method == "none":
            return "none"
        parameter = {"lowrank": f":{self.rank}", "topk": f":{self.fraction:g}"}.get(self.method, "")
        return f"{self.method}{parameter}" + ("" if self.quant == "fp32" else f"+{self.quant}")

    @property
    def on(self) -> bool:
        return self.method != "none"

    @property
    def grows_norms(self) -> bool:
        """Whether a decoded update can be longer than the site's (error feedback, int8 rounding)."""
        return self.method == "topk" or self.quant == "int8"

    def encode(
        self, delta: np.ndarray, shapes: list[tuple[int, ...]], residual: np.ndarray | None = None
    ) -> tuple[dict[str, np.ndarray], np.ndarray | None]:
        """(the arrays to send, the residual to keep: top-k's error feedback, else None)."""
        delta = np.asarray(delta, dtype=np.float32)
        if self.method == "topk":
            return self._encode_topk(delta if residual is None else delta + residual)
        if self.method == "lowrank":
            parts = lowrank_parts(delta, shapes, self.rank)
            return {k: v for name, part in parts.items() for k, v in quantize(name, part, self.quant).items()}, None
        return quantize("dense", delta, self.quant), None

    def _encode_topk(self, full: np.ndarray) -> tuple[dict[str, np.ndarray], np.ndarray]:
        k = max(1, math.ceil(self.fraction * full.size))
        index = np.sort(np.argpartition(np.abs(full), full.size - k)[full.size - k :]).astype(np.uint32)
        arrays = {"index": index, **quantize("values", full[index], self.quant)}
        sent = np.zeros_like(full)
        sent[index] = dequantize("values", arrays, k)
        return arrays, full - sent

    def decode(self, arrays: dict[str, np.ndarray], shapes: list[tuple[int, ...]], size: int) -> np.ndarray:
        """The update `encode` sent (float32, `size` values); ValueError if `arrays` is not one."""
        if self.method == "topk":
            index = np.asarray(arrays["index"])
            if index.dtype != np.uint32 or index.ndim != 1 or (index.size and int(index.max()) >= size):
                raise ValueError("top-k indices out of range")
            out = np.zeros(size, np.float32)
            out[index] = dequantize("values", arrays, index.size)
            return out
        if self.method == "lowrank":
            return lowrank_join(
                {name: dequantize(name, arrays, n) for name, n in lowrank_sizes(shapes, self.rank).items()},
                shapes,
                self.rank,
            )
        out = dequantize("dense", arrays, size)
        if out.size != size:
            raise ValueError(f"dense update of {out.size} values, expected {size}")
        return out


def quantize(name: str, values: np.ndarray, quant: str) -> dict[str, np.ndarray]:
    values = np.ascontiguousarray(values, dtype=np.float32)
    if quant == "fp16":
        return {name: values.astype(np.float16)}
    if quant == "int8":
        padded = np.pad(values, (0, -values.size % BLOCK)).reshape(-1, BLOCK)
        scale = np.abs(padded).max(axis=1) / 127.0
        q = np.rint(padded / np.where(scale > 0, scale, 1.0)[:, None]).astype(np.int8)
        return {name: q.reshape(-1)[: values.size], f"{name}.scale": scale.astype(np.float32)}
    return {name: values}


def dequantize(name: str, arrays: dict[str, np.ndarray], size: int) -> np.ndarray:
    values = np.asarray(arrays[name])
    if values.ndim != 1 or values.size != size:
        raise ValueError(f"{name}: {values.size} values, expected {size}")
    if values.dtype == np.int8:
        scale = np.asarray(arrays[f"{name}.scale"], dtype=np.float32)
        if scale.shape != (-(-size // BLOCK),):
            raise ValueError(f"{name}.scale: shape {scale.shape}")
        return (np.pad(values.astype(np.float32), (0, -size % BLOCK)).reshape(-1, BLOCK) * scale[:, None]).reshape(-1)[
            :size
        ]
    if values.dtype not in (np.float16, np.float32):
        raise ValueError(f"{name}: dtype {values.dtype}")
    return values.astype(np.float32)


def _factored(shape: tuple[int, ...], rank: int) -> tuple[int, int, int] | None:
    """(rows, columns, rank) when a tensor of `shape` is sent as rank-`rank` factors, else None."""
    if len(shape) < 2:
        return None
    rows, cols = shape[0], int(np.prod(shape[1:]))
    r = min(rank, rows, cols)
    return (rows, cols, r) if r * (rows + cols) < rows * cols else None


def lowrank_sizes(shapes: list[tuple[int, ...]], rank: int) -> dict[str, int]:
    sizes = {"left": 0, "right": 0, "dense": 0}
    for shape in shapes:
        f = _factored(shape, rank)
        if f is None:
            sizes["dense"] += int(np.prod(shape))
        else:
            sizes["left"] += f[0] * f[2]
            sizes["right"] += f[2] * f[1]
    return sizes


def lowrank_parts(delta: np.ndarray, shapes: list[tuple[int, ...]], rank: int) -> dict[str, np.ndarray]:
    parts: dict[str, list[np.ndarray]] = {"left": [], "right": [], "dense": []}
    at = 0
    for shape in shapes:
        n = int(np.prod(shape))
        piece, at = delta[at : at + n], at + n
        f = _factored(shape, rank)
        if f is None:
            parts["dense"].append(piece)
            continue
        rows, cols, r = f
        u, s, vt = np.linalg.svd(piece.reshape(rows, cols).astype(np.float64), full_matrices=False)
        parts["left"].append((u[:, :r] * s[:r]).reshape(-1))
        parts["right"].append(vt[:r].reshape(-1))
    if at != delta.size:
        raise ValueError(f"the shapes hold {at} values, the update {delta.size}")
    return {k: np.concatenate(v).astype(np.float32) if v else np.zeros(0, np.float32) for k, v in parts.items()}


def lowrank_join(parts: dict[str, np.ndarray], shapes: list[tuple[int, ...]], rank: int) -> np.ndarray:
    at = {"left": 0, "right": 0, "dense": 0}
    out = []
    for shape in shapes:
        f = _factored(shape, rank)
        if f is None:
            n = int(np.prod(shape))
            out.append(parts["dense"][at["dense"] : at["dense"] + n])
            at["dense"] += n
            continue
        rows, cols, r = f
        left = parts["left"][at["left"] : at["left"] + rows * r].reshape(rows, r)
        right = parts["right"][at["right"] : at["right"] + r * cols].reshape(r, cols)
        at["left"], at["right"] = at["left"] + rows * r, at["right"] + r * cols
        out.append((left.astype(np.float64) @ right).astype(np.float32).reshape(-1))
    return np.concatenate(out) if out else np.zeros(0, np.float32)


def shapes_text(shapes: list[tuple[int, ...]]) -> str:
    """The float32 tensors' shapes in packing order, as the round config carries them."""
    return ";".join("x".join(str(d) for d in shape) or "1" for shape in shapes)


def parse_shapes(text: str) -> list[tuple[int, ...]]:
    return [tuple(int(d) for d in part.split("x")) for part in text.split(";") if part]
