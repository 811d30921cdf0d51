"""Federation files (`deploy/federations/*.toml`): who takes part and how the rounds run; read by
`server`, written by the comparison for its federations."""

from __future__ import annotations

import dataclasses
import hashlib
import tomllib
from dataclasses import dataclass
from pathlib import Path

from shared.errors import UserError
from shared.files import atomic_write_text, read_user_file
from shared.scenario_names import SITE_SCENARIOS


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

    def __post_init__(self) -> None:
        if self.rounds < 1 or self.clients < 1:
            raise UserError(f"federation {self.name}: rounds and clients must be at least 1")
        if not 1 <= self.min_clients <= self.clients:
            raise UserError(f"federation {self.name}: min_clients must be between 1 and clients ({self.clients})")
        if self.round_timeout <= 0 or self.eval_every < 0:
            raise UserError(f"federation {self.name}: round_timeout must be > 0 and eval_every >= 0")
        if self.sites and len(self.sites) != self.clients:
            raise UserError(f"federation {self.name}: {len(self.sites)} sites listed for {self.clients} clients")
        bad = [s for s in self.sites if s not in SITE_SCENARIOS]
        if bad:
            raise UserError(
                f"federation {self.name}: unknown site scenario {bad[0]!r}; valid: {', '.join(SITE_SCENARIOS)}"
            )


FIELDS = tuple(f.name for f in dataclasses.fields(Federation) if f.name != "name")


def load_federation(path: Path, **overrides) -> Federation:
    """Read a federation file; `overrides` (e.g. preset, rounds from the command line) win."""
    path = Path(path)
    text = read_user_file(path, "federation file")
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise UserError(f"{path} is not valid TOML ({e})") from None
    unknown = sorted(set(raw) - set(FIELDS))
    if unknown:
        raise UserError(f"{path}: unknown key {unknown[0]!r}; valid keys: {', '.join(FIELDS)}")
    missing = [k for k in FIELDS if k not in raw and k != "sites"]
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
    for key, kind in types.items():
        if not isinstance(raw[key], kind) or isinstance(raw[key], bool):
            raise UserError(f"{path}: {key} must be {getattr(kind, '__name__', 'a number')}, got {raw[key]!r}")
    return Federation(name=path.stem, sites=tuple(raw.pop("sites", ())), **{k: raw[k] for k in types})


def save_federation(fed: Federation, path: Path) -> Path:
    """Write `fed` as a federation file that `load_federation` reads back (the name is the file's)."""
    values = {k: getattr(fed, k) for k in FIELDS}
    lines = [f"{k} = {_toml_value(v)}" for k, v in values.items() if not (k == "sites" and not v)]
    atomic_write_text(path, "\n".join(lines) + "\n")
    return path


def _toml_value(value: object) -> str:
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
