"""`fedgrasp study bandwidth`: what each update codec (shared/federation/codec.py) saves on the wire
and what it costs in novel views and grasping, for fed (sites that hold different data; beyond the thesis).

Every point is a fed federation of the comparison's round count on the comparison's data
(`--data-from` a comparison, or rendered here), its sites sending their updates in one codec of
`compare.bandwidth_codecs`. `none` is the federation as the comparison runs it: with `--data-from`,
the comparison's own model and readout, reused, and its bytes read from the comparison's round log
where its proxy counted them, else measured on a one-round federation of the same sites (the small
comparison's runs predate the proxy's byte counts; without a codec every round sends the same). Each point: the bytes each site pushed per round as the proxy counted them
(server/wire_log.py), novel views image by image and a grasp probe on held-out scenes with the
comparison's policy (shared/studies/measured_point.py), both paired against `none`.

Run directory:
    data/         manifest.json       runs/  {tag}/ federations (fed-none-wire/: see above)
    backbones/    {tag}.json          points/  {tag}-nvs.json, {tag}/, {tag}-probe.json
    bandwidth.json, bandwidth.png, report.md, timings.json
"""

from __future__ import annotations

import json
import statistics
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

from shared.base.errors import UserError
from shared.base.files import atomic_write_json
from shared.federation.codec import Codec
from shared.studies.measured_point import MeasuringStudy, measure, reused_model
from shared.studies.stages import Setup
from shared.studies.study import open_study

BACKBONE = "fed"


@dataclass(frozen=True)
class Point:
    codec: str

    @property
    def tag(self) -> str:
        return f"{BACKBONE}-{self.codec.replace(':', '').replace('+', '-').replace('.', 'p')}"


@dataclass(kw_only=True)
class BandwidthStudy(MeasuringStudy):
    label: ClassVar[str] = "bandwidth"


def run_bandwidth(run_dir: Path, setup: Setup, resume: bool, data_from: Path | None = None, views: int = 1) -> Path:
    """The study's stages in order (each skipped when its result exists); returns report.md."""
    from shared.studies.bandwidth_report import write_report
    from shared.studies.convergence import Convergence, checked_data, comparison_policy, data
    from shared.studies.repository_run import prepare

    codecs = setup.preset.compare.bandwidth_codecs
    if not codecs or codecs[0] != "none":
        raise UserError("the bandwidth study's codecs start with none, the reference every other is paired with")
    for spec in codecs:
        Codec.parse(spec)
    policy = comparison_policy(data_from, views)
    settings = {"study": "bandwidth", **setup.settings(), "views": views, "policy": policy, "codecs": list(codecs)}
    open_study(run_dir, "study.json", {**settings, "data_from": str(data_from) if data_from else None}, resume)
    c = BandwidthStudy(run_dir, setup=setup, views=views, policy=policy, comparison=data_from)
    borrowed = Convergence(run_dir, setup=setup, views=views, policy=policy, comparison=data_from)
    prepare(run_dir)  # a run directory cloned elsewhere (kept in the repository) is relocated first
    manifest = c.stage("data", c.path("data", "manifest.json"), lambda: data(borrowed, data_from))
    checked_data(borrowed, manifest)  # the comparison's (or this study's) datasets rendered again where missing
    points = [Point(spec) for spec in codecs]
    for p in points:
        point_stages(c, p, manifest)
    return write_report(c, points)


def point_stages(c: BandwidthStudy, p: Point, manifest: dict) -> None:
    """The point's federation (and its bytes), novel views, readout and probe."""
    out = c.path("backbones", f"{p.tag}.json")
    reuse = reused_model(c.comparison, BACKBONE, c.views, out) if p.codec == "none" else None
    backbone = c.stage(
        f"{p.tag}: backbone",
        c.path("backbones", f"{p.tag}.json"),
        lambda: reuse["backbone"] if reuse else federate(c, p, manifest),
    )
    c.stage(f"{p.tag}: wire", c.path("points", f"{p.tag}-wire.json"), lambda: wire(c, p, manifest, reuse is not None))
    measure(c, p.tag, backbone, manifest, reuse["readout"] if reuse else None)


def counted_rounds(metrics: Path) -> list[dict]:
    """The rounds of a round log whose bytes the proxy counted (none: no log, or one without counts)."""
    if not metrics.is_file():
        return []
    lines = [json.loads(s) for s in metrics.read_text().splitlines() if s.strip()]
    return [ln for ln in lines if "wire" in ln and ln["round"] > 0]


def _run(c: BandwidthStudy, p: Point, manifest: dict, tag: str, rounds: int | None) -> Path:
    from shared.studies.comparison.federation_processes import run_federation
    from shared.studies.privacy import sites_dir, sites_of

    c.path("runs").mkdir(parents=True, exist_ok=True)
    return run_federation(c.setup, tag, sites_of(BACKBONE), c.views, sites_dir(manifest), c.path("runs", tag),
                          c.path("runs", f"{tag}.log"), rounds=rounds, codec=p.codec)  # fmt: skip


def federate(c: BandwidthStudy, p: Point, manifest: dict) -> dict:
    final = _run(c, p, manifest, p.tag, None)
    out = {"checkpoint": str(final), "kind": BACKBONE, "views": c.views, "sites": 4,
           "rounds": c.setup.preset.compare.rounds, "codec": p.codec}  # fmt: skip
    atomic_write_json(c.path("backbones", f"{p.tag}.json"), out)
    return out


def wire(c: BandwidthStudy, p: Point, manifest: dict, measured_apart: bool) -> dict:
    """Bytes per site per round as the proxy counted them: from the point's own federation, or (a
    reused model) from the comparison's round log where its proxy counted them, else from a one-round
    federation of the same sites and codec."""
    tag, run = p.tag, c.path("runs", p.tag)
    if measured_apart:
        run = Path(c.comparison or "") / "runs" / BACKBONE
        if not counted_rounds(run / "metrics.jsonl"):  # a comparison from before the proxy's counts
            tag, run = f"{p.tag}-wire", c.path("runs", f"{p.tag}-wire")
            _run(c, p, manifest, tag, 1)
    rounds = counted_rounds(run / "metrics.jsonl")
    if not rounds:
        raise UserError(f"{run}: its rounds counted no bytes on the wire (no proxy log)")
    sites = [sum(1 for x in ln["clients"] if x["status"] == "accepted") for ln in rounds]
    per_site = [ln["wire"]["pushed"] / n for ln, n in zip(rounds, sites, strict=True)]
    out = {
        "codec": p.codec,
        "rounds": len(rounds),
        "pushed_per_site": statistics.mean(per_site),
        "uploaded_per_site": statistics.mean(ln["wire"]["uploaded"] / n for ln, n in zip(rounds, sites, strict=True)),
        "pulled_per_site": statistics.mean(ln["wire"]["pulled"] / n for ln, n in zip(rounds, sites, strict=True)),
        "measured_on": str(run),
    }
    atomic_write_json(c.path("points", f"{p.tag}-wire.json"), out)
    return out
