"""The language-conditioned comparison as `eval-grasp --language` runs it (thesis table 5.7): the
CLIP model's prompt policy and the random baseline on the same scenes and repeats; the JSON, its
table beside the thesis's numbers, and the shape and colour confusion figures."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from shared.base.errors import UserError
from shared.base.files import atomic_write_json, atomic_write_text
from shared.config.policy import load_policy_config
from shared.config.presets import get_preset
from shared.engine.compilation import CompileMode, resolve
from shared.engine.plots import save_figure
from shared.evaluation.language import confusion_figure, evaluate_language
from shared.evaluation.model_planner import prompt_planner_factory
from shared.grasp.model import load_grasp_model
from shared.language.clip import load_clip
from shared.nerf.build import default_device
from shared.studies.report import language_table


def language_comparison(
    grasp_model: Path,
    out: Path,
    *,
    clip_model: str | None,
    policy_config: str | None,
    preset: str | None,
    scenes: int,
    repeats: int,
    seed: int,
    renderer: str,
    compile: CompileMode,
) -> tuple[dict[str, Any], str]:
    """Evaluate, write `out` (+ `.md` table, confusion PNGs beside it); (the result, the table)."""
    model, sidecar = load_grasp_model(grasp_model, default_device())
    if sidecar.get("variant") != "clip":
        raise UserError(f"--language needs a clip grasp model; {grasp_model} is {sidecar.get('variant')!r}")
    clip = load_clip(clip_model or sidecar.get("clip_model") or "", default_device())
    p = get_preset(preset or sidecar.get("preset", "tiny"))
    cfg = load_policy_config(policy_config, p.policy) if policy_config else p.policy
    planner = prompt_planner_factory(model, clip, cfg, compile=resolve(compile, default_device()))
    ours = evaluate_language(
        planner, scenes, repeats, seed, width=p.render.width, height=p.render.height, renderer=renderer
    )
    random = evaluate_language(
        None, scenes, repeats, seed, width=p.render.width, height=p.render.height, renderer=renderer
    )
    settings: dict[str, Any] = {"grasp_model": str(grasp_model), "clip_model": clip.source, "policy": cfg.to_dict()}
    settings |= {"preset": p.name, "scenes": scenes, "repeats": repeats, "seed": seed}
    result = {"clip": ours, "random": random, "settings": settings}
    atomic_write_json(out, result)
    table = language_table(result, out.name)
    atomic_write_text(out.with_suffix(".md"), table + "\n")
    for who, res in (("clip", ours), ("random", random)):
        for attribute in ("shape", "colour"):
            fig = confusion_figure(res, attribute, f"{who}: {attribute}")
            save_figure(fig, out.with_name(f"{out.stem}-{who}-{attribute}.png"))
    return result, table
