"""The learning curves' choice of checkpoints (the curves themselves run in tests/test_compare.py)."""

import pytest

from shared.studies.comparison.learning_curves import checkpoint_at


def test_the_checkpoint_nearest_a_fraction_of_the_last_step(tmp_path):
    (tmp_path / "checkpoints").mkdir()
    for step in (250, 500, 750, 1000):
        (tmp_path / "checkpoints" / f"step-{step:07d}.safetensors").write_bytes(b"")
        (tmp_path / "checkpoints" / f"step-{step:07d}.optimizer.safetensors").write_bytes(b"")  # never a model
    assert checkpoint_at(tmp_path, 0.25) == (tmp_path / "checkpoints" / "step-0000250.safetensors", 250)
    assert checkpoint_at(tmp_path, 0.6)[1] == 500 and checkpoint_at(tmp_path, 0.7)[1] == 750
    assert checkpoint_at(tmp_path, 1.0)[1] == 1000


def test_a_run_without_checkpoints_says_where_it_looked(tmp_path):
    with pytest.raises(FileNotFoundError, match="checkpoints"):
        checkpoint_at(tmp_path, 0.5)
