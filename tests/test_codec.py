"""Update codecs (shared/federation/codec.py) against independent truth: a random low-rank update is
reproduced to float precision, top-k with error feedback sends every coordinate's mass eventually,
the quantisers' errors stay within their bounds, and the names read back."""

from __future__ import annotations

import numpy as np
import pytest

from shared.base.errors import UserError
from shared.federation.codec import BLOCK, Codec, dequantize, parse_shapes, quantize, shapes_text

SHAPES = [(64, 48), (48,), (16, 3, 3, 3), (), (5, 4)]  # a linear layer, a bias, a conv, a scalar, a small matrix


def _low_rank_update(rng, rank: int) -> np.ndarray:
    parts = []
    for shape in SHAPES:
        if len(shape) >= 2:
            rows, cols = shape[0], int(np.prod(shape[1:]))
            parts.append((rng.normal(size=(rows, rank)) @ rng.normal(size=(rank, cols))).reshape(-1))
        else:
            parts.append(rng.normal(size=int(np.prod(shape))))
    return np.concatenate(parts).astype(np.float32)


def test_a_low_rank_update_is_reproduced_to_float_precision_and_costs_less():
    rng = np.random.default_rng(0)
    delta = _low_rank_update(rng, rank=3)
    codec = Codec.parse("lowrank:3")
    arrays, residual = codec.encode(delta, SHAPES)
    back = codec.decode(arrays, SHAPES, delta.size)
    assert residual is None and back.dtype == np.float32
    assert np.allclose(back, delta, rtol=0, atol=1e-4 * np.abs(delta).max())
    assert sum(a.size for a in arrays.values()) < 0.3 * delta.size  # 3 x (64 + 48) + ... instead of 64 x 48 + ...


def test_a_truncated_update_is_the_best_rank_r_one_and_never_longer():
    rng = np.random.default_rng(1)
    delta = rng.normal(size=sum(int(np.prod(s)) for s in SHAPES)).astype(np.float32)
    codec = Codec.parse("lowrank:2")
    back = codec.decode(codec.encode(delta, SHAPES)[0], SHAPES, delta.size)
    assert np.linalg.norm(back) <= np.linalg.norm(delta)  # an orthogonal projection per matrix
    w = delta[: 64 * 48].reshape(64, 48).astype(np.float64)
    s = np.linalg.svd(w, compute_uv=False)
    error = np.linalg.norm(back[: 64 * 48].reshape(64, 48) - w)
    assert error == pytest.approx(np.sqrt(np.sum(s[2:] ** 2)), rel=1e-4)  # Eckart-Young
    assert np.array_equal(back[64 * 48 : 64 * 48 + 48], delta[64 * 48 : 64 * 48 + 48])  # the bias sent whole


@pytest.mark.parametrize("quant", ["fp32", "fp16"])
def test_top_k_with_error_feedback_sends_every_coordinates_mass_eventually(quant):
    rng = np.random.default_rng(2)
    codec = Codec.parse(f"topk:0.1+{quant}")
    n, rounds = 1000, 6
    truth, sent, residual = np.zeros(n), np.zeros(n), None
    for t in range(rounds + 60):  # six real updates, then rounds with nothing new: the residual drains
        delta = rng.normal(size=n).astype(np.float32) if t < rounds else np.zeros(n, np.float32)
        truth += delta
        arrays, residual = codec.encode(delta, [(n,)], residual)
        assert arrays["index"].size == 100 and len(np.unique(arrays["index"])) == 100
        sent += codec.decode(arrays, [(n,)], n)
        if t == rounds - 1:
            assert np.abs(sent - truth).max() > 0.5  # mid-way, much is still held back
    assert np.allclose(sent + residual, truth, atol=1e-4)  # nothing lost at any time: sent + held = true
    assert np.abs(residual).max() < (1e-6 if quant == "fp32" else 1e-3)  # and by now it has all been sent


def test_the_quantisers_errors_are_within_their_bounds():
    rng = np.random.default_rng(3)
    x = (rng.normal(size=10_000) * np.repeat([1e-4, 1.0, 100.0, 0.0], 2500)).astype(np.float32)
    q = quantize("v", x, "int8")
    assert q["v"].dtype == np.int8 and q["v.scale"].size == -(-x.size // BLOCK)
    back = dequantize("v", q, x.size)
    bound = np.repeat(q["v.scale"], BLOCK)[: x.size] / 2
    assert np.all(np.abs(back - x) <= bound * (1 + 1e-5)) and np.all(back[7500:] == 0)
    h = dequantize("v", quantize("v", x, "fp16"), x.size)
    big = np.abs(x) > 1e-3
    assert np.all(np.abs(h[big] - x[big]) <= np.abs(x[big]) * 2**-11)


def test_names_read_back_and_bad_ones_are_refused():
    for spec in ("none", "dense", "dense+fp16", "lowrank:4+int8", "topk:0.05", "topk:0.25+fp16"):
        assert Codec.parse(spec).name == spec
    assert Codec.parse("dense+fp32").name == "dense"
    for bad in (
        "gzip",
        "lowrank",
        "lowrank:0",
        "topk:2",
        "topk:x",
        "dense:3",
        "none+fp16",
        "dense+int4",
        "topk:0.5",
        "topk:0.7+fp16",
    ):
        with pytest.raises(UserError, match="codec"):
            Codec.parse(bad)
    assert Codec.parse("topk:0.1").grows_norms and Codec.parse("dense+int8").grows_norms
    assert not Codec.parse("lowrank:4+fp16").grows_norms
    assert parse_shapes(shapes_text(SHAPES)) == [s if s else (1,) for s in SHAPES]


def test_a_malformed_encoding_is_an_error_not_a_wrong_update():
    codec = Codec.parse("topk:0.3")
    arrays, _ = codec.encode(np.ones(10, np.float32), [(10,)])
    with pytest.raises(ValueError):
        codec.decode(arrays, [(10,)], 4)  # indices past the model
    with pytest.raises(ValueError):
        Codec.parse("dense").decode({"dense": np.ones(3, np.float32)}, [(10,)], 10)
    with pytest.raises(ValueError):
        Codec.parse("dense").decode({"dense": np.ones(10, np.int64)}, [(10,)], 10)


def test_the_sites_mod_sends_the_encoded_update_and_keeps_top_ks_residual_between_rounds(monkeypatch):
    from flwr.app import Array, ArrayRecord, ConfigRecord, Context, Message, MessageType, RecordDict
    from flwr.supercore.task_identity import TaskIdentity

    from client.update_codec import RESIDUAL, codec_mod
    from shared.federation.codec import PREFIX

    for name in ("_run_id", "_task_id", "_node_id"):
        monkeypatch.setattr(TaskIdentity, name, 1)
    rng = np.random.default_rng(4)
    context = Context(1, 1, {}, RecordDict(), {})  # one site's, across its rounds (the SuperNode keeps it)
    codec, start = Codec.parse("topk:0.2"), rng.normal(size=50).astype(np.float32)
    held = np.zeros(50, np.float32)
    for _ in range(2):
        new = start + rng.normal(size=50).astype(np.float32)
        config = ConfigRecord({"codec": codec.name, "codec-shapes": ""})
        arrays = ArrayRecord({"float32": Array(start.copy()), "int64": Array(np.array([3], np.int64))})
        msg = Message(
            content=RecordDict({"arrays": arrays, "config": config}), dst_node_id=1, message_type=MessageType.TRAIN
        )
        reply = lambda m, _c: Message(  # noqa: E731
            content=RecordDict(
                {"arrays": ArrayRecord({"float32": Array(new), "int64": Array(np.array([4], np.int64))})}
            ),
            reply_to=m,
        )
        out = codec_mod(msg, context, reply).content["arrays"]
        assert sorted(out.keys()) == [PREFIX + "index", PREFIX + "values", "int64"] and out["int64"].numpy()[0] == 4
        sent = codec.decode(
            {k.removeprefix(PREFIX): v.numpy() for k, v in out.items() if k.startswith(PREFIX)}, [(50,)], 50
        )
        expected, held = codec.encode(new - start, [(50,)], held)  # the same codec by hand, the residual carried
        assert np.array_equal(sent, codec.decode(expected, [(50,)], 50))
        assert np.array_equal(context.state[RESIDUAL]["residual"].numpy(), held)
        start = new
