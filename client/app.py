"""The ClientApp: each round, hand the global weights to the site, reply with its new weights.

Flower starts this in a fresh process per message (with `client`, forked from the site's warm
forkserver, client/forkserver.py). With `client`, the site's worker (a thread of
`client` holding torch, the model and the data; client/worker.py) trains the round, so this
process imports neither torch nor the model. Without one (node config `worker` unset), the round
runs here (client/round.py: the same code). The reply holds only weights and metrics; images
never leave the site.
"""

from __future__ import annotations

import time
from typing import cast

from flwr.app import ArrayRecord, ConfigRecord, Context, Message, MetricRecord, RecordDict
from flwr.clientapp import ClientApp

from client.faults import faulty_reply, requested, requested_mods
from client.privacy import privacy_mod
from client.round import RoundRequest, Site
from client.secure import is_secure, secure_aggregation_mod, secure_train
from client.update_codec import codec_mod
from shared.federation.packing import packed_record

# the first: tests' faults only (client/faults.py); the last two, nearest the round: its update clipped (and
# noised) by client/privacy.py, then encoded by client/update_codec.py
app = ClientApp(mods=[*requested_mods(), secure_aggregation_mod, codec_mod, privacy_mod])
FAULTS = requested()  # {} but in the tests (client/faults.py)


@app.train()
def train(msg: Message, context: Context) -> Message:
    """One round. Under secure aggregation (client/secure.py) the message is in the legacy FitIns
    form SecAgg+ uses, and the reply in its FitRes form, of which only the masked sum is seen."""
    if is_secure(msg):
        return secure_train(msg, context, run_round)
    request = RoundRequest.of(
        dict(context.node_config),
        dict(cast(ConfigRecord, msg.content["config"])),
        {k: v.numpy() for k, v in cast(ArrayRecord, msg.content["arrays"]).items()},
        context.node_id,
    )
    packed, metrics = run_round(request)
    return Message(
        content=RecordDict({"arrays": packed_record(packed), "metrics": MetricRecord(metrics)}), reply_to=msg
    )


def run_round(request: RoundRequest) -> tuple[dict, dict]:
    """The site's round (in its worker, or here): (its new packed weights, the metrics of its reply)."""
    entered, start = time.time(), time.perf_counter()
    worker = request.node.worker
    if worker:
        from client.worker import call_worker

        reply = call_worker(worker, request)
    else:
        reply = Site().run(request)
    metrics = {**reply.metrics, "worker": int(bool(worker)), "client-seconds": time.perf_counter() - start}
    if FAULTS:
        return faulty_reply(FAULTS, request.round.global_round, request.node_id, reply.packed, metrics, entered)
    return reply.packed, metrics
