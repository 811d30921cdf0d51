"""The site's update codec (shared/federation/codec.py) as a ClientApp mod: the reply's new float32
weights become their change to the round's global weights, encoded as the round's config names;
the server decodes them (server/app.py). It runs outside the privacy mod (client/privacy.py), so
what it encodes is the update as DP left it: compressing is post-processing and spends no ε.

Top-k's error feedback keeps what a round left out in the site's Flower context (`context.state`,
kept by the SuperNode from one message of a run to the next), and adds it to the next update. A
restarted SuperNode starts again with nothing held back.
"""

from __future__ import annotations

import numpy as np
from flwr.app import Array, ArrayRecord, Context, Message, MessageType

from shared.federation.codec import FLOAT, PREFIX, Codec, parse_shapes

RESIDUAL = "codec-residual"  # context.state's record of top-k's held-back update


def codec_mod(msg: Message, ctxt: Context, call_next) -> Message:
    """A ClientApp mod: the reply's weights sent as the round's codec encodes their update."""
    content = msg.content
    config = content.config_records.get("config")
    if (
        msg.metadata.message_type != MessageType.TRAIN
        or config is None
        or "arrays" not in content.array_records
        or str(config.get("codec", "none")) == "none"
    ):
        return call_next(msg, ctxt)
    codec = Codec.parse(str(config["codec"]))
    start = content.array_records["arrays"][FLOAT].numpy().copy()  # the global weights, before the round
    reply = call_next(msg, ctxt)
    if reply.has_error() or "arrays" not in reply.content.array_records:
        return reply
    sent = reply.content.array_records["arrays"]
    shapes = parse_shapes(str(config.get("codec-shapes", ""))) or [(start.size,)]
    held = ctxt.state.array_records.get(RESIDUAL)
    residual = held["residual"].numpy() if held is not None and held["residual"].numpy().size == start.size else None
    encoded, residual = codec.encode(sent[FLOAT].numpy().astype(np.float32) - start, shapes, residual)
    if residual is not None:
        ctxt.state[RESIDUAL] = ArrayRecord({"residual": Array(np.ascontiguousarray(residual))})
    arrays = {PREFIX + k: Array(np.ascontiguousarray(v)) for k, v in encoded.items()}
    arrays.update({k: a for k, a in sent.items() if k != FLOAT})
    reply.content["arrays"] = ArrayRecord(arrays)
    return reply
