"""A site's side of secure aggregation: Flower's own SecAgg+ client mod, and the round in the legacy
FitIns / FitRes form that Flower 1.42's SecAgg+ workflow speaks (server/secure.py has the protocol).

What leaves the site is masked: the mod quantises the floating-point weights the round returns,
adds its pairwise and private masks, and sends that; the server can only unmask the sum over the
sites. Before masking, the site checks its own update (the server cannot): non-finite weights, or
weights beyond SecAgg+'s clipping range, fail the round here (the protocol then recovers the sum
without this site), since they would silently corrupt the sum.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from flwr.app import Context, Message

from client.round import RoundRequest

CLIPPING_RANGE = 8.0  # SecAgg+'s default: each weight is clipped to [-8, 8] before quantisation


def is_secure(msg: Message) -> bool:
    return msg.has_content() and "fitins.parameters" in msg.content.array_records


def secure_aggregation_mod(msg: Message, context: Context, call_next: Callable[[Message, Context], Message]) -> Message:
    """Flower's `secaggplus_mod` for the messages of a secure-aggregation run; others pass straight on."""
    from flwr.common.secure_aggregation.secaggplus_constants import RECORD_KEY_CONFIGS

    if msg.has_content() and RECORD_KEY_CONFIGS in msg.content.config_records:
        from flwr.client.mod import secaggplus_mod

        return secaggplus_mod(msg, context, call_next)
    return call_next(msg, context)


def secure_train(msg: Message, context: Context, run_round: Callable[[RoundRequest], tuple[dict, dict]]) -> Message:
    """The round for SecAgg+: global weights from the FitIns (every packed group, named by the
    config's `packed-keys`), the reply a FitRes holding the floating-point groups only (integer
    buffers, BatchNorm's step counters, stay the server's) and the site's weight."""
    from flwr.common import Code, FitRes, Status, ndarrays_to_parameters, parameters_to_ndarrays
    from flwr.compat.common.recorddict_compat import fitres_to_recorddict, recorddict_to_fitins

    fitins = recorddict_to_fitins(msg.content, keep_input=True)
    keys = str(fitins.config["packed-keys"]).split(",")
    packed = dict(zip(keys, parameters_to_ndarrays(fitins.parameters), strict=True))
    config: dict[str, Any] = {k: v for k, v in fitins.config.items() if k != "packed-keys"}
    request = RoundRequest.of(dict(context.node_config), config, packed, context.node_id)
    new, metrics = run_round(request)
    floats = [np.asarray(new[k]) for k in keys if np.issubdtype(new[k].dtype, np.floating)]
    for array in floats:
        if not np.all(np.isfinite(array)):
            raise ValueError("this site's update is not finite: not sent into the secure sum")
        if np.abs(array).max(initial=0.0) > CLIPPING_RANGE:
            raise ValueError(f"this site's weights exceed SecAgg+'s clipping range of {CLIPPING_RANGE}")
    cap = int(config.get("secure-weight-cap", 0))  # server/secure.py: SecAgg+'s max_weight, or 0: count once
    weight = min(int(metrics["num-examples"]), cap) if cap else 1
    res = FitRes(Status(Code.OK, ""), ndarrays_to_parameters(floats), weight, {**metrics, "secure": 1})
    return Message(content=fitres_to_recorddict(res, keep_input=False), reply_to=msg)
