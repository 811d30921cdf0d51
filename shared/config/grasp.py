"""Grasp-value training settings (thesis 3.3.2 and 4.2.1)."""

from __future__ import annotations

from dataclasses import dataclass

VARIANTS = ("base", "grasp", "dgrasp", "clip")
"""base: backbone untrained, trained jointly with the readout, pose loss (thesis "base grasp").
grasp: frozen pretrained backbone, readout only, pose loss ("mVNeRF grasp").
dgrasp: frozen pretrained backbone, readout only, pose + trajectory loss ("mVNeRF dGrasp").
clip: dgrasp's losses with the CLIP readout and a prompt per demonstration (thesis 5.2), 1 view."""


@dataclass(frozen=True)
class GraspTrainConfig:
    batch_size: int = 16
    steps: int = 102_400  # 3200 epochs of 512 scenes at batch 16
    lr_readout: float = 1e-4
    lr_field: float = 1e-4  # base variant only
    lr_encoder: float = 1e-5  # base variant only (the thesis's ViT rate)
    negatives: int = 191
    near_negatives: int = 24  # of `negatives`, drawn near the demonstration
    perturbations: int = 32  # trajectory loss: poses drawn near each of the window's poses
    trajectory_weight: float = 1.0  # pose loss and trajectory loss weighted equally (thesis eq. 4.4)
    pose_gradient: str = "naive"  # how ∇ₐQ is formed inside the trajectory loss: "naive" (create_graph through the
    # frozen backbone) or "jacobian" (J = ∂E/∂a once by forward mode, then only the readout twice). Both give the same
    # numbers (tests/test_grasp_losses.py); on CPU the naive path measured about 2x faster (tests/bench/bench_grasp.py).
    log_every: int = 50
    checkpoint_every: int = 1000
    workers: int = 0  # DataLoader processes
