"""`fedgrasp study views|variants` end to end at tiny: every stage, the report's numbers traceable to
their JSON files, the thesis's numbers beside them, resume; and the command's one-line errors.
(`study federated` is `compare`: tests/test_compare.py.)"""

import hashlib
import json

import pytest
from timm_checkpoint import write_timm_checkpoint

from shared.commands import main as fedgrasp
from shared.config.policy import tuned_policy_name
from shared.config.scenario_names import SCENARIOS
from shared.studies.reference import DEFAULT_POLICY, MODEL_NAMES, TUNED_POLICY, VIEWS


def rows(report: str, title: str) -> dict[tuple[str, str], list[str]]:
    """The table under `### {title}`: (label, source) -> its cells."""
    section = report.split(f"### {title}")[1].split("### ")[0].split("## ")[0]
    out = {}
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == len(SCENARIOS) + 3 and cells[1] in ("ours", "thesis"):
            out[(cells[0], cells[1])] = cells[2:]
    return out


def check_cells(cells: list[str], values: list, places: int) -> None:
    assert len(cells) == len(values)
    for cell, value in zip(cells, values):
        assert cell == f"{value:.{places}f}", (cells, values)


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_views_study_end_to_end(tmp_path, ycb_root, capsys):
    run, vit = tmp_path / "views", write_timm_checkpoint(tmp_path / "vit.safetensors")
    args = ["study", "views", "--preset", "tiny", "--run-dir", str(run), "--ycb-root", str(ycb_root)]
    assert fedgrasp([*args, "--vit-weights", str(vit)]) == 0
    printed = capsys.readouterr().out
    report = (run / "report.md").read_text()
    assert "Table 3.3 (PSNR" in printed and "not meaningful science" in report and "| total |" in report
    for views in (1, 3):
        backbone = json.loads((run / "backbones" / f"{views}v.json").read_text())
        sidecar = json.loads(open(backbone["checkpoint"].replace(".safetensors", ".json")).read())
        assert sidecar["views"] == views and sidecar["vit_sha256"] == hashlib.sha256(vit.read_bytes()).hexdigest()
        nvs = json.loads((run / "nvs" / f"{views}v.json").read_text())
        assert nvs["views"] == views and set(nvs["scenarios"]) == set(SCENARIOS)
        for metric, places in (("psnr", 2), ("ssim", 3)):
            table = rows(report, f"Table 3.3 ({metric.upper()}")
            ours = [nvs["scenarios"][s][metric] for s in SCENARIOS] + [nvs["mean"][metric]]
            check_cells(table[(f"{views}-view", "ours")], ours, places)
            check_cells(table[(f"{views}-view", "thesis")], list(VIEWS[metric][views]), places)
    assert "`nvs/1v.json`, `nvs/3v.json`" in report and str(vit.resolve()) in report
    # the two backbones differ: the 1-view one was conditioned on one source view
    assert rows(report, "Table 3.3 (PSNR")[("1-view", "ours")] != rows(report, "Table 3.3 (PSNR")[("3-view", "ours")]
    # a resume finds every stage done and writes the same report; a new study there is refused
    assert fedgrasp([*args, "--vit-weights", str(vit), "--resume"]) == 0
    assert (run / "report.md").read_text() == report
    assert fedgrasp([*args, "--vit-weights", str(vit)]) == 2
    assert fedgrasp([*args, "--resume"]) == 2  # the ViT weights are part of what a resume must match
    assert "vit_weights" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.timeout(1500)
def test_variants_study_end_to_end(tmp_path, ycb_root, capsys):
    run = tmp_path / "variants"
    args = ["study", "variants", "--preset", "tiny", "--run-dir", str(run), "--ycb-root", str(ycb_root)]
    assert fedgrasp(args) == 0
    report = (run / "report.md").read_text()
    for (variant, views), name in MODEL_NAMES.items():
        key = f"{variant}-{views}v"
        sidecar = json.loads((run / "grasp" / key / "model.json").read_text())
        assert (sidecar["variant"], sidecar["views"]) == (variant, views)
        assert (sidecar["backbone"] is None) == (variant == "base")
        assert (run / "grasp" / f"{key}-landscape" / "landscapes.png").exists()
        tuned = json.loads((run / "grasp" / f"{key}-tuned.json").read_text())
        assert tuned["settings"]["policy_name"] == tuned_policy_name(variant, views)
        assert tuned["settings"]["policy"]["candidates"] == 32  # the preset's count, the row's steps and rates
        assert tuned["settings"]["policy_file"].endswith(f"{tuned_policy_name(variant, views)}.toml")
        for number, metric, policy, table in (
            ("3.5", "strict_success", "default", DEFAULT_POLICY),
            ("3.6", "lifted_with_recovery", "default", DEFAULT_POLICY),
            ("4.3", "strict_success", "tuned", TUNED_POLICY),
            ("4.4", "lifted_with_recovery", "tuned", TUNED_POLICY),
        ):
            if (variant, views) not in table[metric]:
                assert not (run / "grasp" / f"{key}-{policy}.json").exists()  # chapter 3 has no dGrasp
                continue
            result = json.loads((run / "grasp" / f"{key}-{policy}.json").read_text())
            cells = rows(report, f"Table {number}:")
            ours = [result["scenarios"][s][metric]["mean"] for s in SCENARIOS] + [result["mean"][metric]["mean"]]
            check_cells(cells[(name, "ours")], ours, 2)
            check_cells(cells[(name, "thesis")], list(table[metric][(variant, views)]), 2)
            assert f"`grasp/{key}-{policy}.json`" in report
    assert json.loads((run / "grasp" / "grasp-1v-default.json").read_text())["settings"]["policy"]["steps"] == 32
    assert fedgrasp([*args, "--resume"]) == 0 and (run / "report.md").read_text() == report


@pytest.mark.parametrize(
    "extra, words",
    [
        (["views", "--views", "3"], ["--views", "federated study only"]),
        (["variants", "--policy-config", "default"], ["--policy-config", "federated study only"]),
        (["convergence", "--brief"], ["--brief", "federated study only"]),
        (["federated", "--policy-config", "nope.toml"], ["nope.toml", "not found"]),
        (["federated", "--vit-weights", "missing.safetensors"], ["--vit-weights", "not found"]),
        (["views", "--preset", "huge"], ["huge", "tiny", "paper"]),
    ],
)
def test_bad_study_input_is_one_line(tmp_path, capsys, extra, words):
    run = tmp_path / "never"
    try:
        code = fedgrasp(["study", extra[0], "--run-dir", str(run), *extra[1:]])
    except SystemExit as e:  # an argument its type rejects (--vit-weights): argparse's one-line exit
        code = e.code
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    for word in words:
        assert word in err
    assert not run.exists()


def test_unknown_study_and_broken_vit_weights(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        fedgrasp(["study", "nerfs", "--run-dir", str(tmp_path / "x")])
    assert e.value.code == 2 and "views" in capsys.readouterr().err
    bad = tmp_path / "vit.safetensors"
    bad.write_bytes(b"not a checkpoint")
    assert fedgrasp(["study", "views", "--run-dir", str(tmp_path / "y"), "--vit-weights", str(bad)]) == 2
    assert "ViT weights" in capsys.readouterr().err and not (tmp_path / "y").exists()
