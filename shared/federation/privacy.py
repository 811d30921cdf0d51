"""Differential privacy of a federation's updates: what the federation file, the server's flags and
each round's config say about it. The mechanisms are Flower 1.42's (server/privacy.py, client/privacy.py).

Three modes, all site-level (two neighbouring federations differ in one site's whole data):

- "off": the thesis's FedAvg.
- "central": each site clips its update (the change it made to the round's global weights) to L2
  norm `clip_norm` before sending it (Flower's `fixedclipping_mod`); the server averages the clipped
  updates with equal weights and adds Gaussian noise of std `noise_multiplier * clip_norm / n` to
  the mean of n (Flower's fixed-clipping wrappers' calibration). The server is trusted: it sees
  each site's clipped update before the noise.
- "local": each site clips and adds noise of std `noise_multiplier * clip_norm` itself (Flower's
  `LocalDpMod`), so what leaves the site is already private; the server aggregates as usual.

The privacy spent is accounted with Flower's RDP accountant as one Gaussian mechanism per round
without sampling amplification (every site takes part in every round): ε at `delta` after each
round. Only the floating-point weights are noised; the BatchNorm batch counters travel as they are
(they count a site's training steps, which its reply's `num-examples` states anyway).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

DP_MODES = ("off", "central", "local")


@dataclass(frozen=True)
class Privacy:
    """A federation's differential privacy (the federation file's `dp*` keys)."""

    mode: str = "off"
    noise_multiplier: float = 0.0  # z: noise std over the sensitivity of what is noised
    clip_norm: float = 0.0  # C: the largest L2 norm a site's update may have
    delta: float = 1e-5  # the δ that ε is reported at
    target_epsilon: float = 0.0  # the run stops before a round that would take ε past it (0: no limit)

    @property
    def on(self) -> bool:
        return self.mode != "off"

    def problem(self, aggregation: str, secure_aggregation: bool) -> str | None:
        """Why these settings cannot run with that aggregation (None if they can)."""
        if self.mode not in DP_MODES:
            return f"dp must be one of {', '.join(DP_MODES)}, got {self.mode!r}"
        if not self.on:
            return None
        if not (math.isfinite(self.clip_norm) and self.clip_norm > 0):
            return f"dp = {self.mode!r} needs dp_clip_norm > 0, got {self.clip_norm!r}"
        if not (math.isfinite(self.noise_multiplier) and self.noise_multiplier >= 0):
            return f"dp_noise_multiplier must be a finite number >= 0, got {self.noise_multiplier!r}"
        if self.mode == "local" and self.noise_multiplier == 0:
            return "dp = 'local' needs dp_noise_multiplier > 0 (0 would send the clipped update as it is)"
        if not 0 < self.delta < 1:
            return f"dp_delta must be in (0, 1), got {self.delta!r}"
        if not (math.isfinite(self.target_epsilon) and self.target_epsilon >= 0):
            return f"dp_target_epsilon must be a finite number >= 0 (0: no limit), got {self.target_epsilon!r}"
        if self.target_epsilon and self.noise_multiplier == 0:
            return "dp_target_epsilon needs dp_noise_multiplier > 0 (without noise ε is unbounded)"
        if secure_aggregation:
            return f"dp = {self.mode!r} and secure_aggregation do not compose here: use one of them"
        if self.mode == "central" and aggregation != "fedavg":
            return (
                f"dp = 'central' calibrates its noise to the mean of the clipped updates, not to {aggregation!r}: "
                "use aggregation = 'fedavg' (or dp = 'local', whose noise is added before any aggregation)"
            )
        return None

    def local_epsilon(self) -> float:
        """The per-round ε that makes `LocalDpMod`'s noise std `noise_multiplier * clip_norm`: it adds
        std = sensitivity * sqrt(2 ln(1.25 / δ)) / ε (the classical Gaussian mechanism, whose
        guarantee holds only for ε < 1; the accountant's RDP bound holds for any z, and is what is
        reported)."""
        return math.sqrt(2 * math.log(1.25 / self.delta)) / self.noise_multiplier
