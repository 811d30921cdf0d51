"""Packing a model's weights into one flat array per dtype for the wire (shared.federation.packing)."""

import numpy as np
import torch

from shared.config.presets import get_preset
from shared.federation.packing import Layout
from shared.nerf.model import MVNeRF


def test_pack_unpack_round_trip_is_exact_and_key_order_free():
    state = MVNeRF(get_preset("tiny").nerf).state_dict()
    layout = Layout.of(state)
    flat = layout.pack(state)
    assert set(flat) == {str(v.numpy().dtype) for v in state.values()}
    assert sum(a.size for a in flat.values()) == sum(v.numel() for v in state.values())
    back = layout.unpack(flat)
    assert set(back) == set(state)
    for k, v in state.items():
        assert back[k].dtype == v.numpy().dtype and np.array_equal(back[k], v.numpy()), k
    shuffled = dict(reversed(list(state.items())))  # e.g. a checkpoint read back in another order
    assert Layout.of(shuffled) == layout
    assert all(np.array_equal(a, b) for a, b in zip(layout.pack(shuffled).values(), flat.values()))


def test_problem_names_what_does_not_fit():
    state = {"a": torch.zeros(2, 3), "b": torch.ones(4), "n": torch.tensor(3)}
    layout = Layout.of(state)
    flat = layout.pack(state)
    assert layout.problem(flat) is None
    assert "expected (10,)" in layout.problem({**flat, "float32": flat["float32"][:-1]})
    assert "expected" in layout.problem({"float32": flat["float32"]})
    assert "dtype float64" in layout.problem({**flat, "float32": flat["float32"].astype(np.float64)})
    small = Layout.of({"a": torch.zeros(2)})
    assert small.problem(flat) is not None
