"""CLIP's features for language-conditioned grasping (thesis 5.2): the loader on a tiny CLIP the
test writes, the patch grid, its bilinear read at a known projection, and the fusion readout."""

from __future__ import annotations

import pytest
import torch
from tiny_clip import write_tiny_clip

from shared.base.errors import UserError
from shared.language.clip import GRID, load_clip, patch_centres, sample_grid, tile


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    return load_clip(write_tiny_clip(tmp_path_factory.mktemp("clip")))


def test_clip_loads_a_saved_directory_and_encodes_text_and_patches(clip):
    text = clip.text(["pick up red l-shape", "take blue cross"])
    assert text.shape == (2, clip.dim) and torch.allclose(text.norm(dim=-1), torch.ones(2), atol=1e-5)
    assert not torch.allclose(text[0], text[1])
    grid = clip.image_grid(torch.rand(2, 3, 60, 80))
    assert grid.shape == (2, GRID, GRID, clip.dim)
    assert all(not p.requires_grad for p in clip.model.parameters())  # frozen


def test_clip_missing_or_bad_model_is_one_line(tmp_path):
    with pytest.raises(UserError, match="--clip-model: cannot load CLIP from directory"):
        load_clip(tmp_path)  # an empty directory
    (tmp_path / "file").write_text("x")
    with pytest.raises(UserError, match="is not a directory"):
        load_clip(tmp_path / "file")


def test_clip_tiles_are_the_images_patches_in_row_major_order():
    image = torch.arange(48 * 64, dtype=torch.float32).view(1, 1, 48, 64).expand(1, 3, 48, 64)
    patches = tile(image, 0.25, 12)  # a 12 x 16 patch, read at 12 x 12
    assert patches.shape == (GRID * GRID, 3, 12, 12)
    # the first patch is the top-left corner, the last the bottom-right; means rise along rows
    means = patches[:, 0].mean(dim=(1, 2)).view(GRID, GRID)
    assert torch.all(means[:, 1:] > means[:, :-1]) and torch.all(means[1:] > means[:-1])
    assert patch_centres(64, 0.25)[0] == 8 and patch_centres(64, 0.25)[-1] == 56


def test_clip_grid_read_at_a_known_projection():
    """At a patch centre the read is that patch's vector; halfway between two it is their mean;
    beyond the outermost centres it is the border's."""
    grid = torch.randn(1, GRID, GRID, 5)
    cu, cv = patch_centres(80, 0.25), patch_centres(60, 0.25)
    uv = torch.tensor([[[cu[2], cv[4]], [(cu[2] + cu[3]) / 2, cv[4]], [0.0, 0.0], [80.0, 60.0]]])
    got = sample_grid(grid, uv, 60, 80)[0]
    assert torch.allclose(got[0], grid[0, 4, 2], atol=1e-5)
    assert torch.allclose(got[1], (grid[0, 4, 2] + grid[0, 4, 3]) / 2, atol=1e-5)
    assert torch.allclose(got[2], grid[0, 0, 0], atol=1e-5) and torch.allclose(got[3], grid[0, -1, -1], atol=1e-5)


def test_clip_fusion_readout_shapes_and_gradients():
    from shared.grasp.clip_readout import ClipGraspValueReadout, ClipReadoutConfig

    cfg = ClipReadoutConfig(clip_dim=16)
    readout = ClipGraspValueReadout(cfg, embed_width=24)
    emb = torch.randn(3, 5, 42, 4, 24, requires_grad=True)
    image, text = torch.randn(3, 5, 16, requires_grad=True), torch.randn(16)
    q = readout(emb, image, text)
    assert q.shape == (3, 5)
    q.sum().backward()
    assert emb.grad is not None and emb.grad.abs().sum() > 0 and image.grad.abs().sum() > 0
    assert all(p.grad is not None for p in readout.parameters())
    # each candidate's value depends on its own inputs only
    other = emb.detach().clone()
    other[0, 0] += 1.0
    q2 = readout(other, image.detach(), text)
    assert torch.allclose(q2[1:], q.detach()[1:]) and torch.allclose(q2[0, 1:], q.detach()[0, 1:])
    # and on the prompt
    assert not torch.allclose(readout(emb.detach(), image.detach(), torch.randn(16)), q.detach())
    first = readout.first.fc0.in_features
    assert first == 42 * cfg.readout.pose_width + 3 * cfg.clip_width  # figure 5.7's srb_i = M x 64 + 3 x 64
