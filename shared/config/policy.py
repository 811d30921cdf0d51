"""The implicit policy's settings (thesis 3.2.4, table 4.2) and their TOML file
(`eval-grasp --policy-config`, `tune`'s output): top-level `key = value` lines, one per field.

The thesis's seven policies of table 4.2 ship as files in `policies/` and load by name
(`default`, `mvnerf-dgrasp-1v`, ...). A file's keys override a base configuration (the
preset's): the shipped ones set the steps and optimiser settings, the preset the candidates.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

from shared.base.errors import UserError
from shared.base.files import atomic_write_bytes, read_user_file


@dataclass(frozen=True)
class PolicyConfig:
    candidates: int = 8000  # L, initial candidates uniform in the workspace
    steps: int = 32  # gradient-ascent steps
    lr_t: float = 0.01  # initial learning rate of the translation optimiser
    decay_t: float = 0.93  # its per-step exponential decay
    lr_r: float = 0.98  # initial learning rate of the rotation (quaternion) optimiser
    decay_r: float = 0.95  # its per-step exponential decay
    batch: int = 2048  # candidates optimised together (memory bound only; no effect on results)
    # Candidate pruning (successive halving; beyond the thesis, off by default): after every
    # `prune_every`-th step keep the best `prune_keep` of the candidates still running, never
    # fewer than `prune_min`. 0 = never (the thesis's policy).
    prune_every: int = 0
    prune_keep: float = 0.5
    prune_min: int = 16

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.type == "int":
                if isinstance(value, bool) or not isinstance(value, int):
                    raise UserError(f"policy config: {f.name} must be an integer, got {value!r}")
            elif isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise UserError(f"policy config: {f.name} must be a finite number, got {value!r}")
            elif isinstance(value, int):
                object.__setattr__(self, f.name, float(value))
        limits = {
            "candidates": (1, None),
            "steps": (0, None),
            "batch": (1, None),
            "lr_t": (0.0, None),
            "lr_r": (0.0, None),
            "decay_t": (0.0, 1.0),
            "decay_r": (0.0, 1.0),
            "prune_every": (0, None),
            "prune_keep": (0.0, 1.0),
            "prune_min": (1, None),
        }
        for name, (lo, hi) in limits.items():
            value = getattr(self, name)
            if value < lo or (hi is not None and value > hi):
                bound = f">= {lo}" if hi is None else f"in [{lo}, {hi}]"
                raise UserError(f"policy config: {name} must be {bound}, got {value!r}")
        if self.prune_keep <= 0.0:
            raise UserError(f"policy config: prune_keep must be in (0, 1], got {self.prune_keep!r}")

    @staticmethod
    def field_names() -> tuple[str, ...]:
        return tuple(f.name for f in fields(PolicyConfig))

    @staticmethod
    def from_dict(data: Mapping[str, Any]) -> PolicyConfig:
        """A config from a flat mapping of field names; absent fields keep their defaults."""
        valid = PolicyConfig.field_names()
        unknown = sorted(str(k) for k in data if k not in valid)
        if unknown:
            raise UserError(f"policy config: unknown key(s) {', '.join(unknown)}; valid keys: {', '.join(valid)}")
        return PolicyConfig(**dict(data))

    def to_dict(self) -> dict[str, int | float]:
        return asdict(self)


POLICY_DIR = Path(__file__).with_name("policies")
THESIS_POLICIES = (
    "default",
    "base-grasp-1v",
    "mvnerf-grasp-1v",
    "mvnerf-dgrasp-1v",
    "base-grasp-3v",
    "mvnerf-grasp-3v",
    "mvnerf-dgrasp-3v",
)  # thesis table 4.2, in its order
# Shipped beyond the thesis (named options, never the thesis tables' default)
# table 4.2's 1v dGrasp row with candidate pruning; the 1v dGrasp policy chosen for `small` (pruned)
EXTRA_POLICIES = ("mvnerf-dgrasp-1v-pruned", "small-dgrasp-1v-pruned", "small-dgrasp-1v-early")
SHIPPED_POLICIES = THESIS_POLICIES + EXTRA_POLICIES
VARIANT_POLICY = {"base": "base-grasp", "grasp": "mvnerf-grasp", "dgrasp": "mvnerf-dgrasp"}


def tuned_policy_name(variant: str, views: int) -> str:
    """The table 4.2 row tuned for a grasp model variant (shared.config.grasp.VARIANTS) with 1 or 3 views."""
    return f"{VARIANT_POLICY[variant]}-{views}v"


def policy_path(name_or_path: str | Path) -> Path:
    """A shipped policy's file by name (SHIPPED_POLICIES), else the path as given."""
    text = str(name_or_path)
    return POLICY_DIR / f"{text}.toml" if text in SHIPPED_POLICIES else Path(text)


def load_policy_config(name_or_path: str | Path, base: PolicyConfig | None = None) -> PolicyConfig:
    """Read a policy file (a SHIPPED_POLICIES name or a path): top-level `key = value` lines whose
    keys are PolicyConfig fields, overriding `base` (default: PolicyConfig())."""
    path = policy_path(name_or_path)
    text = read_user_file(path, "policy config")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise UserError(f"policy config {path} is not valid TOML ({e})".splitlines()[0]) from None
    try:
        PolicyConfig.from_dict(data)  # names the first bad key or value
        return replace(base or PolicyConfig(), **data)
    except UserError as e:
        raise UserError(f"{path}: {e}") from None


def save_policy_config(cfg: PolicyConfig, path: Path) -> None:
    """Write `cfg` as TOML atomically (a temporary file in the same folder, then os.replace)."""
    path = Path(path)
    lines = ["# fedgrasp implicit-policy configuration (thesis 3.2.4)"]
    for name, value in cfg.to_dict().items():
        lines.append(f"{name} = {value!r}")  # int and finite-float reprs are valid TOML
    try:
        atomic_write_bytes(path, ("\n".join(lines) + "\n").encode())
    except OSError as e:
        raise UserError(f"cannot write policy config {path}: {e}".splitlines()[0]) from None
