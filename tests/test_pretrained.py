"""Pretrained weights by name (`shared.base.pretrained`, `fedgrasp weights`), against a stand-in hub and
URL on 127.0.0.1 serving small files the test writes; never the internet."""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys

import pytest
from hub_server import serve_hub
from timm_checkpoint import write_timm_checkpoint

from shared.base.pretrained import KNOWN, VIT_HUB_ID, is_hub_id

ALEXNET = b"not really alexnet, but the bytes the published hash names"


def _run(code: str, env: dict[str, str]) -> subprocess.CompletedProcess:
    """Python in a fresh process: huggingface_hub reads $HF_ENDPOINT and $HF_HUB_OFFLINE once, at import."""
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)


@pytest.fixture
def hub(tmp_path):
    vit = write_timm_checkpoint(tmp_path / "vit.safetensors").read_bytes()
    files = {f"{VIT_HUB_ID}/model.safetensors": vit, "me/tiny-vit/model.safetensors": vit, "alexnet.pth": ALEXNET}
    with serve_hub(files) as h:
        env = {k: v for k, v in os.environ.items() if k not in ("FEDGRASP_OFFLINE", "HF_HUB_OFFLINE")}
        env.update(
            HF_ENDPOINT=h.url,
            HF_HOME=str(tmp_path / "hf"),
            TORCH_HOME=str(tmp_path / "torch"),
            FEDGRASP_ALEXNET_URL=f"{h.url}/alexnet.pth",
            FEDGRASP_ALEXNET_SHA256=hashlib.sha256(ALEXNET).hexdigest(),
        )
        h.env, h.vit = env, vit  # type: ignore[attr-defined]
        yield h


def test_hub_ids_and_paths(tmp_path, monkeypatch):
    assert is_hub_id("timm/vit_base_patch16_224.augreg2_in21k_ft_in1k") and not is_hub_id("vit.safetensors")
    (tmp_path / "owner").mkdir()
    (tmp_path / "owner" / "name").write_text("x")
    monkeypatch.chdir(tmp_path)
    assert not is_hub_id("owner/name")  # a path that exists here is a path


def test_weights_command_lists_fetches_then_works_offline(hub, tmp_path):
    cmd = "from shared.commands import main; raise SystemExit(main(['weights', *__import__('sys').argv[1:]]))"
    listed = subprocess.run([sys.executable, "-c", cmd, "--list"], env=hub.env, capture_output=True, text=True)
    assert listed.returncode == 0 and listed.stdout.count("missing") == len(KNOWN) and not hub.requests
    got = subprocess.run(
        [sys.executable, "-c", cmd, "vit", "lpips-alexnet"], env=hub.env, capture_output=True, text=True
    )
    assert got.returncode == 0, got.stderr
    vit = next(tmp_path.glob("hf/hub/models--timm--vit_base_patch16_224*/snapshots/*/model.safetensors"))
    assert vit.read_bytes() == hub.vit
    assert (tmp_path / "torch/hub/checkpoints/alexnet-owt-7be5be79.pth").read_bytes() == ALEXNET
    asked = len(hub.requests)
    offline = subprocess.run([sys.executable, "-c", cmd, "--offline"], env=hub.env, capture_output=True, text=True)
    assert offline.returncode == 0 and len(hub.requests) == asked  # offline: not one request
    lines = {line.split()[0]: line.split()[1] for line in offline.stdout.splitlines() if not line.startswith(" ")}
    assert lines == {"vit": "present", "lpips-alexnet": "present", "clip": "missing"}
    # a study's default start is now the thesis's ViT where it fits (paper), found without the network
    study = (
        "from shared.commands.study import default_vit_weights as d; from shared.config.presets import get_preset as p; "
        "print(d(p('paper'))); print(d(p('tiny')))"
    )
    out = _run(study, {**hub.env, "HF_HUB_OFFLINE": "1"})
    assert out.stdout.split() == [str(vit), "None"] and "smaller than ViT-B/16" in out.stderr


def test_vit_weights_takes_a_hub_id_and_the_file_loads(hub):
    code = (
        "from shared.base.cli import vit_weights_arg; from shared.nerf.backbone_run import build_model; "
        "from shared.config.presets import get_preset; p = vit_weights_arg('me/tiny-vit'); "
        "_, report = build_model(get_preset('tiny'), p); print(p); print(report['sha256'])"
    )
    out = _run(code, hub.env)
    assert out.returncode == 0, out.stderr
    path, sha = out.stdout.split()
    assert open(path, "rb").read() == hub.vit and sha == hashlib.sha256(hub.vit).hexdigest()


def test_offline_hub_id_not_cached_is_one_line(hub):
    code = "from shared.commands import main; raise SystemExit(main(['train-nerf', '--offline', 'x.mcap', '--run-dir', 'r', '--vit-weights', 'me/tiny-vit']))"
    out = _run(code, hub.env)
    assert out.returncode == 2 and not hub.requests
    assert (
        out.stderr.strip().count("\n") == 0
        and "me/tiny-vit/model.safetensors is not in the Hugging Face cache (offline)" in out.stderr
    )


def test_alexnet_of_the_wrong_hash_is_not_kept(hub, tmp_path):
    env = {**hub.env, "FEDGRASP_ALEXNET_SHA256": "7be5be79"}  # the published prefix: these bytes do not have it
    code = "from shared.commands import main; raise SystemExit(main(['weights', 'lpips-alexnet']))"
    out = _run(code, env)
    assert out.returncode == 2 and "does not start with the published 7be5be79" in out.stderr
    assert not (tmp_path / "torch").exists() or not any((tmp_path / "torch").rglob("*.pth*"))


def test_unknown_name_is_one_line(capsys):
    from shared.commands import main

    assert main(["weights", "resnet"]) == 2
    assert "unknown weights resnet; valid: vit, lpips-alexnet, clip" in capsys.readouterr().err
