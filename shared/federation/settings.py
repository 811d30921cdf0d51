"""The settings that cross a federation's processes, typed: one place declares every key.

Three records travel, each a frozen dataclass with `to_config` / `from_config` for Flower's
flat `{kebab-key: bool | int | float | str}` form:

- `RunSettings`: what `server` submits with `flwr run --run-config` and the ServerApp reads from
  `context.run_config`; also the run directory's `federation.json` (without the three submission
  fields, which `--resume` sets anew). `pyproject.toml`'s `[tool.flwr.app.config]` declares the
  same keys for Flower (`tests/test_federation_settings.py` checks they agree).
- `RoundSettings`: the `ConfigRecord` the ServerApp sends each site each round (Flower adds
  `server-round`; the server adds the site's `site-index`).
- `NodeSettings`: what `client` gives its SuperNode as `--node-config`, which the ClientApp reads
  from `context.node_config`.

`config_args` writes a record as Flower's `key=value ...` argument, the one form both CLIs use.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar, Self

from shared.base.errors import UserError
from shared.federation.file import Aggregation, Federation
from shared.federation.privacy import Privacy

Value = bool | int | float | str  # what Flower's config records hold


def _kebab(name: str) -> str:
    return name.replace("_", "-")


class ConfigForm:
    """Flower's flat form of a settings dataclass: one kebab-case key per field, tuples joined by
    commas; read back with each field's type (absent keys keep their defaults)."""

    def to_config(self) -> dict[str, Value]:
        out: dict[str, Value] = {}
        for f in fields(self):  # type: ignore[arg-type]
            value = getattr(self, f.name)
            out[_kebab(f.name)] = ",".join(str(v) for v in value) if isinstance(value, tuple) else value
        return out

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> Self:
        kwargs: dict[str, Any] = {}
        for f in fields(cls):  # type: ignore[arg-type]
            key = _kebab(f.name)
            if key not in config:
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                    raise ValueError(f"settings: {key!r} missing")
                continue
            kwargs[f.name] = _typed(key, str(f.type), config[key])
        return cls(**kwargs)


def _typed(key: str, kind: str, value: Any) -> Any:
    if kind.startswith("tuple"):
        return tuple(v for v in str(value).split(",") if v)
    if kind == "bool":
        if not isinstance(value, bool):  # a hand-edited 1 or "yes" must not silently turn a switch off
            raise ValueError(f"settings: {key!r} must be true or false, got {value!r}")
        return value
    if kind in ("int", "float", "str"):
        return {"int": int, "float": float, "str": str}[kind](value)
    raise TypeError(f"settings: {key!r} of type {kind} has no config form")


@dataclass(frozen=True)
class RunSettings(ConfigForm):
    """One federated run, as the server submits it and the ServerApp reads it."""

    name: str = ""
    preset: str = "tiny"
    rounds: int = 2
    clients: int = 2
    min_clients: int = 2
    round_timeout: float = 1800.0
    eval_every: int = 0
    eval_data: tuple[str, ...] = ()  # absolute paths of the novel-view evaluation's datasets
    views: int = 1
    seed: int = 0
    vit_weights: str = ""  # absolute path, "" for a randomly initialised ViT
    aggregation: str = "fedavg"
    weight_cap: float = 3.0
    expected_examples: int = 0
    screen_distance: float = 10.0
    malicious_sites: int = 0
    trim_fraction: float = 0.2
    secure_aggregation: bool = False
    warmup_rounds: int = 0  # the schedule's warm-up as in a run of this many rounds (0: `rounds`)
    decay_rounds: int = 0  # its drop as in a run of this many rounds (0: `rounds`; -1: none, a trunk)
    dp: str = "off"  # differential privacy (shared/federation/privacy.py): off, central, local
    dp_noise_multiplier: float = 0.0
    dp_clip_norm: float = 0.0
    dp_delta: float = 1e-5
    dp_target_epsilon: float = 0.0
    codec: str = "none"  # the sites' update codec (shared/federation/codec.py)
    # set per submission (a resumed run submits again from its last round)
    run_dir: str = ""
    round_offset: int = 0
    resume_from: str = ""  # the checkpoint the first round starts from ("" for fresh weights)

    SUBMISSION: ClassVar[tuple[str, ...]] = ("run-dir", "round-offset", "resume-from")

    @staticmethod
    def of(fed: Federation, *, eval_data: tuple[str, ...], views: int, seed: int, vit_weights: str) -> RunSettings:
        a = fed.aggregation
        return RunSettings(
            fed.name, fed.preset, fed.rounds, fed.clients, fed.min_clients, float(fed.round_timeout), fed.eval_every,
            eval_data, views, seed, vit_weights, a.method, float(a.weight_cap), a.expected_examples,
            float(a.screen_distance), a.malicious_sites, float(a.trim_fraction), a.secure_aggregation,
            fed.warmup_rounds, fed.decay_rounds, fed.privacy.mode, float(fed.privacy.noise_multiplier),
            float(fed.privacy.clip_norm), float(fed.privacy.delta), float(fed.privacy.target_epsilon), fed.codec,
        )  # fmt: skip

    def aggregation_settings(self) -> Aggregation:
        return Aggregation(
            self.aggregation, self.weight_cap, self.expected_examples, self.screen_distance,
            self.malicious_sites, self.trim_fraction, self.secure_aggregation,
        )  # fmt: skip

    def privacy(self) -> Privacy:
        return Privacy(self.dp, self.dp_noise_multiplier, self.dp_clip_norm, self.dp_delta, self.dp_target_epsilon)

    def to_json(self) -> str:
        """`federation.json`: the run's settings without the submission's."""
        return json.dumps({k: v for k, v in self.to_config().items() if k not in self.SUBMISSION}, indent=2)

    @staticmethod
    def from_json(text: str) -> RunSettings:
        try:
            saved = json.loads(text)
            if not isinstance(saved, dict) or not {"preset", "rounds", "clients"} <= set(saved):
                raise ValueError("no preset, rounds and clients")
            return RunSettings.from_config({k: v for k, v in saved.items() if k not in RunSettings.SUBMISSION})
        except (ValueError, TypeError) as e:
            raise UserError(f"federation.json: not the settings of a federated run ({e})") from None

    def submission(self, run_dir: str, round_offset: int, resume_from: str) -> RunSettings:
        return dataclasses.replace(self, run_dir=run_dir, round_offset=round_offset, resume_from=resume_from)


@dataclass(frozen=True)
class RoundSettings(ConfigForm):
    """What every site is told each round; `site_index` is the server's numbering of the site."""

    preset: str
    rounds: int
    round_offset: int
    views: int
    seed: int
    site_index: int = -1
    server_round: int = 0  # Flower's, 1-based within this submission
    warmup_rounds: int = 0  # RunSettings' (0: `rounds`)
    decay_rounds: int = 0  # RunSettings' (0: `rounds`; -1: no drop)
    dp: str = "off"  # RunSettings': what the site's privacy mod does (client/privacy.py)
    dp_noise_multiplier: float = 0.0
    dp_clip_norm: float = 0.0
    dp_delta: float = 1e-5
    codec: str = "none"  # RunSettings': how the site sends its update (shared/federation/codec.py)
    codec_shapes: str = ""  # the float32 tensors' shapes in packing order, for a low-rank codec

    def privacy(self) -> Privacy:
        return Privacy(self.dp, self.dp_noise_multiplier, self.dp_clip_norm, self.dp_delta)

    def shared_config(self) -> dict[str, Value]:
        """What every site gets alike: the server adds `site-index` per site, Flower `server-round`."""
        return {k: v for k, v in self.to_config().items() if k not in ("site-index", "server-round")}

    def schedule_rounds(self) -> tuple[int, int | None]:
        """The learning-rate schedule's warm-up and drop in rounds (`shared.nerf.schedule.EpochSchedule`'s
        fields: a drop of None never comes)."""
        return self.warmup_rounds or self.rounds, None if self.decay_rounds == -1 else (
            self.decay_rounds or self.rounds
        )

    @property
    def global_round(self) -> int:
        """The round's number in the whole run (1-based), across resumes."""
        return self.server_round + self.round_offset


@dataclass(frozen=True)
class NodeSettings(ConfigForm):
    """One site's SuperNode: its scenario and data, and what its operator allows."""

    scenario: str
    data_dir: str
    seed: int = 0
    ycb_root: str = ""
    allow_preset: tuple[str, ...] = ("tiny", "small")
    allow_views: tuple[str, ...] = ("1", "3")
    threads: int = 0  # torch threads for this site's training; 0: the machine's cores shared by its sites
    site_index: int = -1  # `client --site-index`; -1: the server numbers the sites
    worker: str = field(default="", compare=False)  # the site worker's socket in `client` ("" : train in the ClientApp)


def config_args(config: dict[str, Value]) -> str:
    """Flower's `key=value ...` form (`--run-config`, `--node-config`): strings as TOML basic strings
    (JSON's escapes are TOML's; non-ASCII kept as it is, which TOML reads, where JSON's surrogate
    pairs it would not). Flower splits the argument with a pattern that ends a string at its next
    double quote, so a value holding one cannot travel."""
    parts = []
    for key, value in config.items():
        if isinstance(value, str) and '"' in value:
            raise UserError(f"{key}: {value[:60]!r} cannot be passed to Flower (it holds a double quote)")
        parts.append(f"{key}={json.dumps(value, ensure_ascii=False)}")
    return " ".join(parts)
