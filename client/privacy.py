"""Differential privacy on the site (shared/federation/privacy.py): the round's update clipped by
Flower 1.42's `fixedclipping_mod` ("central": the server adds the noise, server/privacy.py), or
clipped and noised by its `LocalDpMod` ("local"), before the reply leaves this process. Pinned to
that version (tests/test_privacy.py fails when the wrapped code changes).

Flower's mods clip and noise every array of the reply in place, and the packed model's int64
BatchNorm counters (shared/federation/packing.py) make their `array *= scale` raise. So
`privacy_mod` hands them a view of the message with the floating-point arrays only, and puts the
counters back into the reply they return, unchanged. What DP to apply comes with each round's
config (shared/federation/settings.py `RoundSettings`): the server's federation file sets it for
every site alike.
"""

from __future__ import annotations

from typing import cast

import numpy as np
from flwr.app import Array, ArrayRecord, ConfigRecord, Context, Message, MessageType, RecordDict
from flwr.clientapp.mod import LocalDpMod, fixedclipping_mod
from flwr.clientapp.typing import ClientAppCallable
from flwr.supercore.differential_privacy import KEY_CLIPPING_NORM

from shared.federation.privacy import Privacy


def round_privacy(config: ConfigRecord) -> Privacy:
    """The DP a round's config asks for (off when it says nothing)."""
    get = config.get
    return Privacy(
        str(get("dp", "off")),
        float(cast(float, get("dp-noise-multiplier", 0.0))),
        float(cast(float, get("dp-clip-norm", 0.0))),
        float(cast(float, get("dp-delta", 1e-5))),
    )


def privacy_mod(msg: Message, ctxt: Context, call_next: ClientAppCallable) -> Message:
    """A ClientApp mod: the reply's floating-point weights clipped (and noised, "local") by Flower's mods."""
    content = msg.content
    if (
        msg.metadata.message_type != MessageType.TRAIN
        or "arrays" not in content.array_records
        or "config" not in content.config_records
    ):
        return call_next(msg, ctxt)
    config = content.config_records["config"]
    privacy = round_privacy(config)
    if not privacy.on:
        return call_next(msg, ctxt)
    if problem := privacy.problem("fedavg", False):
        raise ValueError(f"the round's differential privacy settings: {problem}")
    arrays = content.array_records["arrays"]
    floats = [k for k, a in arrays.items() if np.issubdtype(a.numpy().dtype, np.floating)]
    held: dict[str, Array] = {}
    order: list[str] = []

    def inner(view: Message, context: Context) -> Message:
        view.content = content  # the ClientApp gets the whole message, as without DP
        reply = call_next(view, context)
        if reply.has_error() or "arrays" not in reply.content.array_records:
            return reply
        sent = reply.content.array_records["arrays"]
        order.extend(sent.keys())
        held.update({k: a for k, a in sent.items() if k not in floats})
        reply.content["arrays"] = ArrayRecord({k: sent[k] for k in floats})
        return reply

    msg.content = RecordDict(
        {
            "arrays": ArrayRecord({k: arrays[k] for k in floats}),
            "config": ConfigRecord({**config, KEY_CLIPPING_NORM: privacy.clip_norm}),
        }
    )
    mod = (
        fixedclipping_mod
        if privacy.mode == "central"
        else LocalDpMod(privacy.clip_norm, privacy.clip_norm, privacy.local_epsilon(), privacy.delta)
    )
    try:
        out = mod(msg, ctxt, inner)
    finally:
        msg.content = content
    if out.has_error() or not order:
        return out
    private = out.content.array_records["arrays"]
    out.content["arrays"] = ArrayRecord({k: private[k] if k in floats else held[k] for k in order})
    return out
