"""Federation files (`deploy/federations/*.toml`): who takes part and how the rounds run; read by
`server`, written by the comparison for its federations."""

from __future__ import annotations

import dataclasses
import hashlib
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

from shared.base.errors import UserError
from shared.base.files import atomic_write_text, read_user_file
from shared.config.presets import PRESETS
from shared.config.scenario_names import SITE_SCENARIOS
from shared.federation.codec import Codec
from shared.federation.privacy import Privacy

AGGREGATIONS = ("fedavg", "median", "trimmed-mean", "krum", "multi-krum", "bulyan")


@dataclass(frozen=True)
class Aggregation:
    """How the server combines a round's updates (server/aggregation.py says how each is applied)."""

    method: str = "fedavg"  # the thesis's; or one of Flower's robust aggregators
    weight_cap: float = 3.0  # a site counts for at most this x the round's lower median claim (0: no cap)
    expected_examples: int = 0  # the most examples a site may claim in a round (0: not stated)
    screen_distance: float = 10.0  # reject updates this x farther from the global model than the median (0: off)
    malicious_sites: int = 0  # f, for krum, multi-krum and bulyan
    trim_fraction: float = 0.2  # cut from each end by trimmed-mean
    secure_aggregation: bool = False  # SecAgg+: the server sees only the sum (server/secure.py)

    def problem(self, min_clients: int) -> str | None:
        """Why these settings cannot run with rounds of `min_clients` or more replies (None if they can)."""
        if self.method not in AGGREGATIONS:
            return f"aggregation must be one of {', '.join(AGGREGATIONS)}, got {self.method!r}"
        for name in ("weight_cap", "screen_distance"):
            value = getattr(self, name)
            if not (math.isfinite(value) and (value == 0 or value >= 1)):
                return f"{name} must be 0 (off) or a finite number >= 1, got {value!r}"
        if self.expected_examples < 0 or self.malicious_sites < 0:
            return "expected_examples and malicious_sites must be >= 0"
        if self.secure_aggregation and self.method != "fedavg":
            return f"secure_aggregation hides each site's update, so it cannot run {self.method!r}: use fedavg"
        if not 0 <= self.trim_fraction < 0.5:
            return f"trim_fraction must be in [0, 0.5), got {self.trim_fraction!r}"
        need = {"krum": 2 * self.malicious_sites + 3, "multi-krum": 2 * self.malicious_sites + 3}
        need["bulyan"] = 4 * self.malicious_sites + 3
        if self.method in need and min_clients < need[self.method]:
            return (
                f"{self.method} with malicious_sites = {self.malicious_sites} needs rounds of at least "
                f"{need[self.method]} replies; min_clients is {min_clients}"
            )
        return None


# the federation file's keys for the Aggregation's fields
AGGREGATION_KEYS = {"aggregation": "method", **{f.name: f.name for f in dataclasses.fields(Aggregation)[1:]}}
# ... and the Privacy's (shared/federation/privacy.py)
PRIVACY_KEYS = {"dp": "mode", **{f"dp_{f.name}": f.name for f in dataclasses.fields(Privacy)[1:]}}


@dataclass(frozen=True)
class Federation:
    name: str
    preset: str  # tiny, small or paper
    rounds: int  # one round = one local epoch on every client (the thesis matches global epochs)
    clients: int  # SuperNodes expected before the run starts
    min_clients: int  # fewest replies a round may aggregate
    round_timeout: float  # seconds a round waits for replies
    eval_every: int  # rounds between novel-view evaluations on the server (0: never)
    sites: tuple[str, ...] = ()  # the scenario each expected site holds (documentation and deployment)
    aggregation: Aggregation = Aggregation()
    privacy: Privacy = Privacy()
    # the learning-rate schedule's warm-up and drop as in a run of this many rounds (0: this run's
    # rounds; decay_rounds -1: no drop, a trunk that budgets branch from: shared/studies/budgets.py)
    warmup_rounds: int = 0
    decay_rounds: int = 0
    codec: str = "none"  # what the sites send instead of their whole weights (shared/federation/codec.py)

    def __post_init__(self) -> None:
        if self.rounds < 1 or self.clients < 1:
            raise UserError(f"federation {self.name}: rounds and clients must be at least 1")
        if not 1 <= self.min_clients <= self.clients:
            raise UserError(f"federation {self.name}: min_clients must be between 1 and clients ({self.clients})")
        if not (math.isfinite(self.round_timeout) and self.round_timeout > 0) or self.eval_every < 0:
            raise UserError(f"federation {self.name}: round_timeout must be a finite number > 0 and eval_every >= 0")
        if self.preset not in PRESETS:
            raise UserError(f"federation {self.name}: unknown preset {self.preset!r}; valid: {', '.join(PRESETS)}")
        if problem := self.aggregation.problem(self.min_clients):
            raise UserError(f"federation {self.name}: {problem}")
        if problem := self.privacy.problem(self.aggregation.method, self.aggregation.secure_aggregation):
            raise UserError(f"federation {self.name}: {problem}")
        if problem := codec_problem(self.codec, self.aggregation, self.privacy):
            raise UserError(f"federation {self.name}: {problem}")
        if self.warmup_rounds < 0 or self.decay_rounds < -1:
            raise UserError(f"federation {self.name}: warmup_rounds must be >= 0 and decay_rounds >= -1 (-1: no drop)")
        if self.sites and len(self.sites) != self.clients:
            raise UserError(f"federation {self.name}: {len(self.sites)} sites listed for {self.clients} clients")
        bad = [s for s in self.sites if s not in SITE_SCENARIOS]
        if bad:
            raise UserError(
                f"federation {self.name}: unknown site scenario {bad[0]!r}; valid: {', '.join(SITE_SCENARIOS)}"
            )


FIELDS = tuple(f.name for f in dataclasses.fields(Federation) if f.name not in ("name", "aggregation", "privacy"))
OPTIONAL = ("sites", "warmup_rounds", "decay_rounds", "codec", *AGGREGATION_KEYS, *PRIVACY_KEYS)
SETTING_KEYS = (*FIELDS, *AGGREGATION_KEYS, *PRIVACY_KEYS)


def load_federation(path: Path, **overrides) -> Federation:
    """Read a federation file; `overrides` (e.g. preset, rounds from the command line) win."""
    path = Path(path)
    text = read_user_file(path, "federation file")
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise UserError(f"{path} is not valid TOML ({e})") from None
    unknown = sorted(set(raw) - set(SETTING_KEYS))
    if unknown:
        raise UserError(f"{path}: unknown key {unknown[0]!r}; valid keys: {', '.join(SETTING_KEYS)}")
    missing = [k for k in FIELDS if k not in raw and k not in OPTIONAL]
    if missing:
        raise UserError(f"{path}: missing key {missing[0]!r}")
    raw.update({k: v for k, v in overrides.items() if v is not None})
    types: dict[str, type | tuple[type, ...]] = {
        "preset": str,
        "rounds": int,
        "clients": int,
        "min_clients": int,
        "round_timeout": (int, float),
        "eval_every": int,
    }
    numbers = (int, float)
    optional: dict[str, type | tuple[type, ...]] = {
        "aggregation": str,
        "weight_cap": numbers,
        "expected_examples": int,
        "screen_distance": numbers,
        "malicious_sites": int,
        "trim_fraction": numbers,
        "warmup_rounds": int,
        "decay_rounds": int,
        "dp": str,
        "codec": str,
        **{key: numbers for key in PRIVACY_KEYS if key != "dp"},
    }
    if "secure_aggregation" in raw and not isinstance(raw["secure_aggregation"], bool):
        raise UserError(f"{path}: secure_aggregation must be true or false, got {raw['secure_aggregation']!r}")
    for key, kind in {**types, **optional}.items():
        if key in raw and (not isinstance(raw[key], kind) or isinstance(raw[key], bool)):
            raise UserError(f"{path}: {key} must be {getattr(kind, '__name__', 'a number')}, got {raw[key]!r}")
    aggregation = Aggregation(**{field: raw[key] for key, field in AGGREGATION_KEYS.items() if key in raw})
    privacy = Privacy(**{field: raw[key] for key, field in PRIVACY_KEYS.items() if key in raw})
    schedule = {k: raw[k] for k in ("warmup_rounds", "decay_rounds", "codec") if k in raw}
    return Federation(
        name=path.stem,
        sites=tuple(raw.pop("sites", ())),
        aggregation=aggregation,
        privacy=privacy,
        **{k: raw[k] for k in types},
        **schedule,
    )


def codec_problem(spec: str, aggregation: Aggregation, privacy: Privacy) -> str | None:
    """Why the update codec `spec` cannot run with these settings (None if it can)."""
    try:
        codec = Codec.parse(spec)
    except UserError as e:
        return str(e)
    if codec.on and aggregation.secure_aggregation:
        return f"codec {codec.name!r} and secure_aggregation do not compose: SecAgg+ masks the whole weights"
    if codec.grows_norms and privacy.mode == "central":
        return (
            f"codec {codec.name!r} can make a decoded update longer than the site's clipped one (error feedback, "
            "int8 rounding), so the server could not check dp = 'central''s clip norm: use lowrank or dense, "
            "+fp16 at most, or dp = 'local'"
        )
    return None


def save_federation(fed: Federation, path: Path) -> Path:
    """Write `fed` as a federation file that `load_federation` reads back (the name is the file's)."""
    values = {k: getattr(fed, k) for k in FIELDS}
    values.update({key: getattr(fed.aggregation, field) for key, field in AGGREGATION_KEYS.items()})
    values.update({key: getattr(fed.privacy, field) for key, field in PRIVACY_KEYS.items()})
    lines = [f"{k} = {_toml_value(v)}" for k, v in values.items() if not (k == "sites" and not v)]
    atomic_write_text(path, "\n".join(lines) + "\n")
    return path


def _toml_value(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, tuple | list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return repr(value)


def site_sampling_seed(federation_seed: int, site_index: int) -> int:
    """The seed of a site's training draws (scene, view and ray order): one per (federation seed,
    site index), so sites that hold the same data (pool-fed) still train independently. Their data
    keeps its own seed (`client --seed`)."""
    digest = hashlib.blake2b(f"fedgrasp-site:{federation_seed}:{site_index}".encode(), digest_size=4).digest()
    return int.from_bytes(digest, "little") & 0x7FFFFFFF
