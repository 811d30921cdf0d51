import numpy as np
import pytest

from scenarios.prisms import PALETTE, PRISM_SHAPES, sample_prism, shape_parts


@pytest.mark.parametrize(
    "shape, parts", [("block", 1), ("L-shape", 2), ("U-shape", 3), ("T-shape", 2), ("cross", 3), ("block-ring", 4)]
)
def test_shapes_are_made_of_cuboids(shape, parts):
    assert len(shape_parts(shape, 0.12, 0.05, 0.03, 0.03)) == parts


def test_sampled_prisms_are_centred_and_graspable():
    rng = np.random.default_rng(0)
    seen = set()
    for _ in range(200):
        p = sample_prism(rng)
        seen.add(p.shape)
        vol = np.array([np.prod(c.half_extents) for c in p.parts])
        centroid = (vol[:, None] * np.array([c.centre for c in p.parts])).sum(0) / vol.sum()
        assert np.allclose(centroid, 0.0, atol=1e-12)  # body frame = centre of mass
        assert p.colour in PALETTE
        assert min(2 * min(c.half_extents[:2]) for c in p.parts) <= 0.06  # some bar fits the gripper
        assert p.footprint_radius() < 0.15
    assert seen == set(PRISM_SHAPES)


def test_unknown_shape():
    with pytest.raises(ValueError):
        shape_parts("sphere", 0.1, 0.1, 0.1, 0.1)
