"""A value landscape as TensorBoard's picture (shared/grasp/landscape.py): orientation, colour range, centre."""

import numpy as np
from matplotlib import colormaps

from shared.grasp.landscape import landscape_image


def test_the_picture_spans_the_colour_map_marks_the_grasp_and_puts_large_offsets_on_top():
    values = np.add.outer(np.arange(5.0), np.zeros(5))  # grows with the b offset (rows), constant along a
    image = landscape_image({"values": values}, scale=3)
    assert image.shape == (15, 15, 3) and image.dtype == np.uint8
    low, high = (np.round(np.array(colormaps["viridis"](x)[:3]) * 255).astype(np.uint8) for x in (0.0, 1.0))
    assert (image[0, 0] == high).all() and (image[-1, 0] == low).all()  # row 0 on top: the largest b offset
    assert (image[7, 7] == (255, 0, 0)).all() and (image[7, 0] != (255, 0, 0)).any()  # the grasp, at the centre
    flat = landscape_image({"values": np.full((3, 3), 2.0)}, scale=1)
    assert (flat[0, 0] == low).all()  # a flat landscape: one colour, no division by zero
