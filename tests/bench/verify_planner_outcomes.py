"""Run by hand (python tests/bench/verify_planner_outcomes.py, ~30 min on 2 cores): Outcome agreement of today's planner (autograd value step, oneDNN encoder) and the fast one (by hand,
ATen encoder) on 20 prism-simple scenes of the verification seed stream, with the pool model of the
running small comparison. Writes docs/results/scale/verification-outcomes.json."""

import contextlib
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from shared.base.host_memory import keep_freed_memory  # noqa: E402

keep_freed_memory()
import shared.grasp.model as gm  # noqa: E402
import shared.grasp.planning as planning  # noqa: E402
from shared.config.policy import load_policy_config  # noqa: E402
from shared.config.presets import get_preset  # noqa: E402
from shared.evaluation import seed_streams  # noqa: E402
from shared.evaluation.episode import evaluate_scenarios  # noqa: E402
from shared.evaluation.model_planner import model_planner_factory  # noqa: E402
from shared.grasp.model import load_grasp_model  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
model_path = REPO / "docs/results/small/comparison/grasp/pool/model.safetensors"
p = get_preset("small")
cfg = load_policy_config("small-dgrasp-1v-pruned", p.policy)
real_fn, real_ctx = gm.observation_value_fn, gm._without_onednn
results = {}
for label in ("before", "after"):
    if label == "before":
        gm._without_onednn = contextlib.nullcontext
        planning.observation_value_fn = lambda *a, **k: real_fn(*a, **{**k, "by_hand": False})
    else:
        gm._without_onednn = real_ctx
        planning.observation_value_fn = real_fn
    model, _ = load_grasp_model(model_path)
    t = time.perf_counter()
    r = evaluate_scenarios(
        ["prism-simple"],
        20,
        1,
        model_planner_factory(model, cfg),
        seed_streams.VERIFICATION,
        width=p.render.width,
        height=p.render.height,
        progress=False,
        workers=1,
    )
    results[label] = {"seconds": time.perf_counter() - t, "episodes": r["episodes"], "mean": r["mean"]}
    print(label, results[label]["seconds"], r["mean"]["strict_success"], flush=True)


def objects(eps):
    out = {}
    for e in eps:
        for o in e["objects"]:
            out[(e["scene"], o["index"])] = (o["strict"], o["with_recovery"])
    return out


a, b = objects(results["before"]["episodes"]), objects(results["after"]["episodes"])
same = sum(a[k] == b[k] for k in a)
summary = {
    "what": "per-object outcomes of today's planner (autograd value step, oneDNN encoder) and the fast one "
    "(by-hand value step, ATen encoder), small-dgrasp-1v-pruned, pool readout of docs/results/small/comparison",
    "scenes": 20,
    "scenario": "prism-simple",
    "scene_seed": seed_streams.VERIFICATION,
    "objects": len(a),
    "agree": same,
    "agreement": same / len(a),
    "strict_success": {k: v["mean"]["strict_success"]["mean"] for k, v in results.items()},
    "seconds": {k: round(v["seconds"], 1) for k, v in results.items()},
    "differ": [list(k) + [a[k], b[k]] for k in a if a[k] != b[k]],
    "episodes": {k: v["episodes"] for k, v in results.items()},
}
json.dump(summary, open(REPO / "docs/results/scale/verification-outcomes.json", "w"), indent=1)
print("agreement", same, "/", len(a))
