"""The comparison report's diagnosis sections: per dGrasp model, is the value right and is the
policy right (`shared.studies.comparison.diagnosis`), and the pool model's learning curves (`learning_curves.py`)."""

from __future__ import annotations

from pathlib import Path

from shared.studies import report

DIAGNOSIS_COLUMNS = (
    ("demonstrations", lambda d: str(d["value"]["demonstrations"])),
    ("beaten by near neg.", lambda d: f"{d['value']['beaten_by_near']['mean']:.3f}"),
    ("beaten by uniform neg.", lambda d: f"{d['value']['beaten_by_uniform']['mean']:.3f}"),
    ("best of all", lambda d: f"{d['value']['best_of_all']['mean']:.2f}"),
    (
        "ascent drift, cm / deg (median)",
        lambda d: f"{d['value']['drift_m']['median'] * 100:.1f} / {d['value']['drift_deg']['median']:.0f}",
    ),
    ("strict, uniform start", lambda d: _policy_cell(d, "uniform_start")),
    ("strict, from verified grasps", lambda d: _policy_cell(d, "demonstration_start")),
)


def _policy_cell(d: dict, key: str) -> str:
    return "n/a" if not d.get("policy") else f"{d['policy'][key]['mean']['strict_success']['mean']:.2f}"


def diagnosis(run_dir: Path, backbones: tuple[str, ...]) -> list[str]:
    """Is the value right, is the policy right (`shared.studies.comparison.diagnosis`), per dGrasp model."""
    found = [(b, report.load(run_dir / "grasp" / f"{b}-diagnosis.json")) for b in backbones]
    found = [(b, d) for b, d in found if d is not None]
    if not found:
        return []
    return [
        "### Diagnosis (held-out scenes; `fedgrasp diagnose`)",
        "",
        "Value: each held-out demonstration's value against 191 training-style negatives (24 near it); the fraction "
        "of negatives valued at least as high (0 is best) and how often it beats them all; how far the policy's "
        "ascent started at it drifts. Policy: strict success on held-out prism-simple episodes from uniform "
        "candidates (as evaluated) and from the scripted planner's verified grasps (perturbed copies).",
        "",
        "| backbone | " + " | ".join(name for name, _ in DIAGNOSIS_COLUMNS) + " |",
        "|---|" + "---:|" * len(DIAGNOSIS_COLUMNS),
        *[f"| {b} | " + " | ".join(cell(d) for _, cell in DIAGNOSIS_COLUMNS) + " |" for b, d in found],
        "",
        "From: " + ", ".join(f"`grasp/{b}-diagnosis.json`" for b, _ in found),
        "",
    ]


def learning_curves(run_dir: Path) -> list[str]:
    """The pool model diagnosed at earlier checkpoints of its readout and of its backbone."""
    curves, final = (
        report.load(run_dir / "grasp" / "pool-curves.json"),
        report.load(run_dir / "grasp" / "pool-diagnosis.json"),
    )
    if curves is None or final is None:
        return []
    strict = lambda p: "n/a" if p.get("strict_success") is None else f"{p['strict_success']:.2f}"  # noqa: E731
    row = lambda label, p: f"| {label} | {p['beaten_by_near']:.3f} | {p['best_of_all']:.2f} | {strict(p)} |"  # noqa: E731
    last = {k: final["value"][k]["mean"] for k in ("beaten_by_near", "best_of_all")}
    if final.get("policy"):
        last["strict_success"] = final["policy"]["uniform_start"]["mean"]["strict_success"]["mean"]
    return [
        "### Learning curves (pool; held-out scenes)",
        "",
        "| model | beaten by near neg. | best of all | strict, uniform start |",
        "|---|---:|---:|---:|",
        *[row(f"readout at step {p['step']} ({p['fraction']:.2f}), final backbone", p) for p in curves["readout"]],
        *[row(f"backbone at step {p['step']} ({p['fraction']:.2f}), full readout", p) for p in curves["backbone"]],
        row("final readout and backbone", last),
        "",
        "From: `grasp/pool-curves.json`, `grasp/pool-diagnosis.json`",
        "",
    ]
