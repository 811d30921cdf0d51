"""Run by hand (python tests/bench/comparison_nvs_pairs.py, ~8 min on 2 cores): the novel views of the
small comparison's three backbones image by image (the studies' `measured_point.evaluate_nvs_images`, as
its 10-round points will), and their paired differences with 90 % intervals over test scenes (its
`psnr_gap`). Writes docs/results/small/comparison-nvs/ (README "Results")."""

import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))
from shared.studies.convergence_report import psnr_gap  # noqa: E402
from shared.studies.measured_point import evaluate_nvs_images  # noqa: E402

run, out = REPO / "docs/results/small/comparison", REPO / "docs/results/small/comparison-nvs"
out.mkdir(exist_ok=True)
tests = json.loads((run / "data" / "manifest.json").read_text())["test"]
images = {}
for b in ("pool", "pool-fed", "fed"):
    backbone = json.loads((run / "backbones" / f"{b}.json").read_text())
    images[b] = evaluate_nvs_images(backbone, tests, 1, out / f"{b}.json")
    print(b, images[b]["mean"], flush=True)
pairs = (("pool-fed", "pool"), ("fed", "pool"), ("fed", "pool-fed"))
gaps = [{"a": a, "b": b, **psnr_gap(images[a], images[b])} for a, b in pairs]
what = "paired novel-view differences of the comparison's backbones, image by image on its test views"
(out / "gaps.json").write_text(
    json.dumps({"what": what + " (90 % cluster-bootstrap intervals over test scenes)", "gaps": gaps}, indent=1)
)
for g in gaps:
    print(g["a"], "-", g["b"], round(g["difference"], 3), round(g["low90"], 3), round(g["high90"], 3), g["verdict"])
