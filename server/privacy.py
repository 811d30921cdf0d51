"""Differential privacy on the server (shared/federation/privacy.py says what each mode promises),
built from Flower 1.42's own parts and pinned to that version (tests/test_privacy.py fails when the
wrapped code changes): its noise (`compute_stdv`, `add_gaussian_noise_inplace`), its norm
(`get_norm`), its RDP accountant (`RdpAccountant`, on Google's dp-accounting) and its
budget-exhausted exit (`PrivacyBudgetExhausted`).

Flower's strategy wrappers (`DifferentialPrivacy{Server,Client}SideFixedClipping`) are not used as
they are, for three things they hard-code: their clipping and noise run over every array of the
record, and the packed model's int64 BatchNorm counters make Flower's in-place `array *= scale`
raise (shared/federation/packing.py packs one array per dtype); their accountant refuses any
strategy whose `aggregate_train` is not FedAvg's own, and ours checks every update first
(server/app.py); and they skip a whole round's aggregation when any one site failed, where this
server goes on with the rest. So the checked FedAvg calls this module at the same points:

- before a round, `PrivacyLedger.check_next` raises Flower's `PrivacyBudgetExhausted` when the
  round would take ε past the target (the ServerApp ends the run there, cleanly);
- "central": a reply whose update is longer than the clip norm is rejected (a site that did not
  clip, client/privacy.py), the m accepted updates are averaged with equal weights, and
  `add_noise` adds std z·C/m to the mean's floating-point arrays, so each round is a Gaussian
  mechanism of multiplier z on the mean (sensitivity C/m);
- "local": the sites noised their own updates; the server aggregates them as usual;
- after a released round, `PrivacyLedger.release` composes the round into the accountant; its
  state travels in every checkpoint's sidecar, so a resumed run goes on with the same ε sequence.

The accountant composes one Gaussian event per round without sampling amplification (every site
is asked every round) under add-or-remove-one-site neighbouring: ε bounds what a whole site's data
changes in the sequence of global models ("central"), or in each site's own updates ("local").
"""

from __future__ import annotations

import numpy as np
from flwr.serverapp.exception import PrivacyBudgetExhausted
from flwr.supercore.differential_privacy import add_gaussian_noise_inplace, compute_stdv, get_norm
from flwr.supercore.privacy_accounting import GaussianPrivacyEvent, NeighboringRelation, PrivacyConfig, SamplingMethod
from flwr.supercore.privacy_accounting.rdp_accountant import RdpAccountant

from shared.federation.privacy import Privacy

TOLERANCE = 1e-3  # a clipped float32 update's norm as it arrives may exceed C by rounding: this share of C


class PrivacyLedger:
    """The privacy a run has spent: Flower's RDP accountant, one Gaussian event per released round."""

    def __init__(self, privacy: Privacy, sites: int, state: dict | None = None):
        self.privacy = privacy
        self.population = sites if privacy.mode == "central" else 1  # "local": each site's own updates
        config = PrivacyConfig(
            target_delta=privacy.delta,
            population_size=self.population,
            neighboring_relation=NeighboringRelation.ADD_OR_REMOVE_ONE,
            sampling_method=SamplingMethod.NO_AMPLIFICATION,
            max_epsilon=privacy.target_epsilon or None,
        )
        self.accountant = RdpAccountant(config)
        if state is not None:
            self.accountant.load_state_dict(state)

    @property
    def accounted(self) -> bool:
        """Whether rounds are accounted (without noise, ε is unbounded: nothing to compose)."""
        return self.privacy.noise_multiplier > 0

    def event(self, sample: int | None = None) -> GaussianPrivacyEvent:
        sample = self.population if sample is None else min(max(sample, 1), self.population)
        return GaussianPrivacyEvent(self.privacy.noise_multiplier, sample, self.population)

    def check_next(self, global_round: int) -> None:
        """Raise Flower's PrivacyBudgetExhausted if round `global_round` would take ε past the target."""
        if not (self.accounted and self.privacy.target_epsilon):
            return
        if self.accountant.would_exceed(self.event()):
            spent = self.accountant.get_privacy_spent()
            raise PrivacyBudgetExhausted(
                f"round {global_round} would take ε past dp_target_epsilon {self.privacy.target_epsilon:g} "
                f"(ε = {spent.epsilon:.4g} at δ = {spent.delta:g} after {spent.num_releases} round(s))"
            )

    def release(self, accepted: int) -> dict:
        """Compose a released round averaged over `accepted` sites; the round log's `privacy` entry."""
        entry: dict = {
            "mode": self.privacy.mode,
            "noise_multiplier": self.privacy.noise_multiplier,
            "clip_norm": self.privacy.clip_norm,
            "delta": self.privacy.delta,
            "sites": accepted,
        }
        if not self.accounted:
            return {**entry, "epsilon": None, "rounds_accounted": 0}  # unbounded: clipping alone is not private
        self.accountant.compose(self.event(accepted))
        spent = self.accountant.get_privacy_spent()
        return {**entry, "epsilon": spent.epsilon, "rounds_accounted": spent.num_releases}

    def state(self) -> dict:
        return self.accountant.state_dict()

    def epsilon(self) -> float | None:
        """ε so far at the run's δ (None: unbounded, no noise)."""
        if not self.accounted:
            return None
        return self.accountant.get_epsilon(self.privacy.delta) if self.accountant.num_releases else 0.0


def update_norm(reference: dict[str, np.ndarray], update: dict[str, np.ndarray]) -> float:
    """The L2 norm of an update's change to the floating-point arrays (Flower's `get_norm`)."""
    floats = [k for k, v in reference.items() if np.issubdtype(v.dtype, np.floating)]
    return get_norm([update[k].astype(np.float64) - reference[k].astype(np.float64) for k in floats])


def unclipped(privacy: Privacy, reference: dict[str, np.ndarray], update: dict[str, np.ndarray]) -> str | None:
    """Why a central-DP update cannot be averaged: longer than the clip norm (None if it is within)."""
    norm = update_norm(reference, update)
    if norm > privacy.clip_norm * (1 + TOLERANCE):
        return f"update norm {norm:.4g} exceeds dp_clip_norm {privacy.clip_norm:g}: the site did not clip"
    return None


def add_noise(privacy: Privacy, mean: dict[str, np.ndarray], sites: int) -> float:
    """Central DP's noise on the mean of `sites` clipped updates, in place on its floating-point
    arrays (Flower's calibration, std z·C/n, with n the sites averaged); the std."""
    std = compute_stdv(privacy.noise_multiplier, privacy.clip_norm, sites)
    if std > 0:
        add_gaussian_noise_inplace([v for v in mean.values() if np.issubdtype(v.dtype, np.floating)], std)
    return std
