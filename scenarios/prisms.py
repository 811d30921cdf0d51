"""The six prismatic shapes of the thesis, each built from cuboids, and their colour palette.

A shape is a list of cuboid parts (centre and half extents in the object frame, z up, origin at
the volume centroid, which is the body's centre of mass). `sample_prism` draws the dimensions; every bar stays
narrow enough for the gripper to close around it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

PRISM_SHAPES = ("block", "L-shape", "U-shape", "T-shape", "cross", "block-ring")

# Named palette (sRGB in [0, 1]); monochrome objects draw one colour each.
PALETTE: dict[str, tuple[float, float, float]] = {
    "red": (0.84, 0.15, 0.16),
    "green": (0.17, 0.63, 0.17),
    "blue": (0.12, 0.47, 0.71),
    "yellow": (0.95, 0.85, 0.15),
    "orange": (1.00, 0.50, 0.05),
    "purple": (0.58, 0.40, 0.74),
    "magenta": (0.89, 0.10, 0.62),
    "cyan": (0.09, 0.75, 0.81),
    "white": (0.93, 0.93, 0.93),
    "brown": (0.55, 0.34, 0.29),
}


@dataclass(frozen=True)
class Cuboid:
    centre: tuple[float, float, float]
    half_extents: tuple[float, float, float]


@dataclass(frozen=True)
class PrismSpec:
    shape: str
    colour: str
    parts: tuple[Cuboid, ...]

    @property
    def rgba(self) -> tuple[float, float, float, float]:
        return (*PALETTE[self.colour], 1.0)

    def footprint_radius(self) -> float:
        """Radius of the smallest origin-centred circle that holds the shape's outline."""
        return max(
            np.hypot(abs(c.centre[0]) + c.half_extents[0], abs(c.centre[1]) + c.half_extents[1]) for c in self.parts
        )

    @property
    def height(self) -> float:
        return max(c.centre[2] + c.half_extents[2] for c in self.parts) - min(
            c.centre[2] - c.half_extents[2] for c in self.parts
        )

    def to_record(self) -> dict:
        return {
            "shape": self.shape,
            "colour": self.colour,
            "rgba": list(self.rgba),
            "parts": [{"centre": list(c.centre), "half_extents": list(c.half_extents)} for c in self.parts],
        }


def _bar(x: float, y: float, lx: float, ly: float, h: float) -> Cuboid:
    return Cuboid((x, y, h / 2), (lx / 2, ly / 2, h / 2))


def shape_parts(shape: str, length: float, arm: float, width: float, height: float) -> list[Cuboid]:
    """Cuboids of `shape`: bars `width` wide, the main one `length` long, side arms `arm` long."""
    w, h, L, A = width, height, length, arm
    if shape == "block":
        return [_bar(0, 0, L, min(2 * w, 0.06), h)]
    if shape == "L-shape":
        return [_bar(0, 0, L, w, h), _bar(-L / 2 + w / 2, w / 2 + A / 2, w, A, h)]
    if shape == "U-shape":
        return [
            _bar(0, 0, L, w, h),
            _bar(-L / 2 + w / 2, w / 2 + A / 2, w, A, h),
            _bar(L / 2 - w / 2, w / 2 + A / 2, w, A, h),
        ]
    if shape == "T-shape":
        return [_bar(0, 0, L, w, h), _bar(0, -w / 2 - A / 2, w, A, h)]
    if shape == "cross":
        return [_bar(0, 0, L, w, h), _bar(0, w / 2 + A / 2, w, A, h), _bar(0, -w / 2 - A / 2, w, A, h)]
    if shape == "block-ring":
        side = L  # outer side of a square ring
        return [
            _bar(0, side / 2 - w / 2, side, w, h),
            _bar(0, -side / 2 + w / 2, side, w, h),
            _bar(side / 2 - w / 2, 0, w, side - 2 * w, h),
            _bar(-side / 2 + w / 2, 0, w, side - 2 * w, h),
        ]
    raise ValueError(f"unknown prism shape {shape!r}; valid: {', '.join(PRISM_SHAPES)}")


def centred(parts: list[Cuboid]) -> tuple[Cuboid, ...]:
    """Shift parts so the volume centroid is the origin (the body's frame is its centre of mass)."""
    vol = np.array([np.prod(c.half_extents) for c in parts])
    centres = np.array([c.centre for c in parts])
    cx, cy, cz = (vol[:, None] * centres).sum(0) / vol.sum()
    return tuple(
        Cuboid((float(c.centre[0] - cx), float(c.centre[1] - cy), float(c.centre[2] - cz)), c.half_extents)
        for c in parts
    )


def sample_prism(rng: np.random.Generator) -> PrismSpec:
    shape = PRISM_SHAPES[rng.integers(len(PRISM_SHAPES))]
    colour = list(PALETTE)[rng.integers(len(PALETTE))]
    width = rng.uniform(0.025, 0.035)
    height = rng.uniform(0.02, 0.05)
    length = rng.uniform(0.13, 0.16) if shape == "block-ring" else rng.uniform(0.06, 0.14)
    arm = rng.uniform(0.03, 0.06)
    return PrismSpec(shape, colour, centred(shape_parts(shape, length, arm, width, height)))


def prism_from_record(rec: dict) -> PrismSpec:
    parts = tuple(Cuboid(tuple(p["centre"]), tuple(p["half_extents"])) for p in rec["parts"])
    return PrismSpec(rec["shape"], rec["colour"], parts)
