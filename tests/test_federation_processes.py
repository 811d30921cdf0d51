"""How the comparison starts `server` for one of its federations (shared/studies/comparison/federation_processes.py)."""

from pathlib import Path

from shared.studies.comparison.federation_processes import server_command


def test_a_federation_stopped_before_its_first_round_is_resumed_not_started_again(tmp_path):
    run, fed, bindir = tmp_path / "fed", tmp_path / "fed.toml", Path("/venv/bin")
    fresh = server_command(bindir, run, fed, 9000, 1, Path("/w/vit.safetensors"))
    assert fresh[:3] == ["/venv/bin/server", "--port", "9000"] and "--resume" not in fresh
    assert fresh[fresh.index("--federation") + 1] == str(fed) and fresh[-2:] == ["--vit-weights", "/w/vit.safetensors"]
    seeded = server_command(bindir, run, fed, 9000, 1, None, seed=3)  # a budget's second federation seed
    assert seeded[seeded.index("--seed") + 1] == "3"
    run.mkdir()
    (run / "federation.json").write_text("{}")  # what `server` writes before any round (no rounds/ yet)
    assert server_command(bindir, run, fed, 9000, 1, None) == [
        "/venv/bin/server",
        "--port",
        "9000",
        "--resume",
        str(run),
    ]
