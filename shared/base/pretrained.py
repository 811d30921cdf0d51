"""Pretrained weights by name: where each lives, whether it is here, and fetching it.

The thesis starts every backbone from an ImageNet ViT-B/16, measures LPIPS with AlexNet, and
conditions grasping on CLIP. None of these ship in a package, so each has a source:

- `vit`: timm's `vit_base_patch16_224.augreg2_in21k_ft_in1k` on the Hugging Face hub
  (`model.safetensors`, timm's key names: what `shared.nerf.vit` loads). `--vit-weights` takes a
  file or any hub id of a timm ViT.
- `lpips-alexnet`: torchvision's `alexnet-owt-7be5be79.pth` from its published URL, into the torch
  hub cache where `shared.metrics.lpips` looks; torchvision names the file with the first 8 hex
  digits of its SHA-256, which the download is checked against (as `torch.hub` does).
- `clip`: OpenAI CLIP ViT-B/32 (`openai/clip-vit-base-patch32`), the files `transformers` loads.

Hub files go to `huggingface_hub`'s own cache (`$HF_HOME`, `$HF_ENDPOINT` for a mirror);
`$FEDGRASP_ALEXNET_URL` (and `$FEDGRASP_ALEXNET_SHA256`, a full hash or a prefix) points the
AlexNet download elsewhere. Offline (`shared.base.network`), nothing is downloaded: what is cached is
used, and what is not is a one-line error naming what to fetch.
"""

from __future__ import annotations

import hashlib
import os
import re
import tempfile
import urllib.error
import urllib.request
from dataclasses import dataclass
from pathlib import Path

from shared.base.errors import UserError
from shared.base.network import offline

ALEXNET_URL_ENV, ALEXNET_SHA256_ENV = "FEDGRASP_ALEXNET_URL", "FEDGRASP_ALEXNET_SHA256"
HUB_ID = re.compile(r"^[A-Za-z0-9][\w.-]*/[\w.-]+$")


@dataclass(frozen=True)
class HubWeights:
    """Files of one Hugging Face hub repository."""

    repo_id: str
    files: tuple[str, ...]
    revision: str = "main"


@dataclass(frozen=True)
class UrlWeights:
    """One file at a URL, checked against (a prefix of) its SHA-256."""

    url: str
    sha256: str
    filename: str


@dataclass(frozen=True)
class Weights:
    name: str
    what: str
    source: HubWeights | UrlWeights


VIT_HUB_ID = "timm/vit_base_patch16_224.augreg2_in21k_ft_in1k"
KNOWN: dict[str, Weights] = {
    w.name: w
    for w in (
        Weights(
            "vit",
            "ViT-B/16, ImageNet-21k + 1k (timm): every backbone's start",
            HubWeights(VIT_HUB_ID, ("model.safetensors",)),
        ),
        Weights(
            "lpips-alexnet",
            "AlexNet (torchvision): LPIPS's features",
            UrlWeights(
                "https://download.pytorch.org/models/alexnet-owt-7be5be79.pth", "7be5be79", "alexnet-owt-7be5be79.pth"
            ),
        ),
        Weights(
            "clip",
            "CLIP ViT-B/32 (OpenAI): language-conditioned grasping",
            HubWeights(
                "openai/clip-vit-base-patch32",
                (
                    "config.json",
                    "pytorch_model.bin",
                    "preprocessor_config.json",
                    "tokenizer.json",
                    "tokenizer_config.json",
                    "special_tokens_map.json",
                    "vocab.json",
                    "merges.txt",
                ),
            ),
        ),
    )
}


def source_text(weights: Weights) -> str:
    """Where `weights` is downloaded from, for messages."""
    src = weights.source
    if isinstance(src, HubWeights):
        return f"hub {src.repo_id}@{src.revision}: {', '.join(src.files)}"
    return os.environ.get(ALEXNET_URL_ENV) or src.url


def is_hub_id(text: str) -> bool:
    """'owner/name' that is not a path on this machine."""
    return bool(HUB_ID.match(text)) and not Path(text).expanduser().exists()


def resolve_vit_weights(spec: str | os.PathLike) -> Path:
    """`--vit-weights`: an existing file, else a hub id (its model.safetensors, fetched unless offline)."""
    text = str(spec)
    if Path(text).expanduser().is_file():
        return Path(text).expanduser().resolve()
    if not is_hub_id(text):
        raise UserError(f"--vit-weights: file not found, and not a hub id (owner/name): {text}")
    return hub_files(HubWeights(text, ("model.safetensors",)), fetch=True)[0]


def cached_vit_weights() -> Path | None:
    """The default ViT's file when it is already in the hub cache (never downloads)."""
    return cached(KNOWN["vit"])


def cached(weights: Weights) -> Path | None:
    """The first file of `weights` where it is already on this machine, else None."""
    if isinstance(weights.source, HubWeights):
        try:
            return hub_files(weights.source, fetch=False)[0]
        except UserError:
            return None
    path = torch_hub_path(weights.source.filename)
    return path if path.is_file() else None


def fetch(weights: Weights) -> Path:
    """Make `weights` present (downloading what is missing unless offline); returns its first file."""
    if isinstance(weights.source, HubWeights):
        return hub_files(weights.source, fetch=True)[0]
    return fetch_url_file(weights.source)


def hub_files(source: HubWeights, *, fetch: bool) -> list[Path]:
    """Local paths of the repository's files: from the cache, or downloaded when fetch is set and
    the machine is online. A missing file is a UserError."""
    if not fetch or offline():
        return [_cached_hub_file(source, name) for name in source.files]
    from huggingface_hub import hf_hub_download
    from huggingface_hub.errors import HfHubHTTPError

    paths = []
    for name in source.files:
        try:
            paths.append(Path(hf_hub_download(source.repo_id, name, revision=source.revision)))
        except (HfHubHTTPError, OSError, ValueError) as e:
            raise UserError(f"cannot fetch {source.repo_id}/{name}: {' '.join(str(e).split())[:300]}") from None
    return paths


def _cached_hub_file(source: HubWeights, name: str) -> Path:
    """The cached file, found on disk alone (no request of any kind, not even huggingface_hub's own)."""
    from huggingface_hub import try_to_load_from_cache

    found = try_to_load_from_cache(source.repo_id, name, revision=source.revision)
    if isinstance(found, str):
        return Path(found)
    why = "offline" if offline() else "not fetched"
    raise UserError(
        f"{source.repo_id}/{name} is not in the Hugging Face cache ({why}); fetch it online with "
        "'fedgrasp weights', or give a local file"
    )


def torch_hub_path(filename: str) -> Path:
    """Where torch hub keeps a checkpoint ($TORCH_HOME, else $XDG_CACHE_HOME/torch, /hub/checkpoints)."""
    cache = os.environ.get("XDG_CACHE_HOME", os.path.join("~", ".cache"))
    home = os.environ.get("TORCH_HOME", os.path.join(cache, "torch"))
    return Path(home).expanduser() / "hub" / "checkpoints" / filename


def fetch_url_file(source: UrlWeights) -> Path:
    """Download source into the torch hub cache (temporary name, checked, then renamed)."""
    from tqdm import tqdm

    path = torch_hub_path(source.filename)
    if path.is_file():
        return path
    url = os.environ.get(ALEXNET_URL_ENV) or source.url
    expected = (os.environ.get(ALEXNET_SHA256_ENV) or source.sha256).strip().lower()
    if offline():
        raise UserError(f"{path.name} is not in {path.parent} (offline); download {url} there")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    tmp, digest = Path(tmp_name), hashlib.sha256()
    try:
        with os.fdopen(fd, "wb") as out, urllib.request.urlopen(url, timeout=60) as response:
            size = response.headers.get("Content-Length")
            with tqdm(
                total=int(size) if size and size.isdigit() else None,
                unit="B",
                unit_scale=True,
                desc=path.name,
                disable=None,
            ) as bar:
                while chunk := response.read(1 << 16):
                    out.write(chunk)
                    digest.update(chunk)
                    bar.update(len(chunk))
        if not digest.hexdigest().startswith(expected):
            raise UserError(f"{url}: sha256 {digest.hexdigest()} does not start with the published {expected}")
        os.replace(tmp, path)
    except (urllib.error.URLError, OSError, ValueError) as e:
        raise UserError(f"cannot fetch {url}: {getattr(e, 'reason', e)}") from None
    finally:
        tmp.unlink(missing_ok=True)
    return path
