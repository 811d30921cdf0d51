"""YCB objects: where they live on disk, what their URDFs say, and render-ready meshes.

Real downloads are often incomplete (see ../shared/assets/ycb/SOURCE.md), so a missing visual
mesh falls back to the collision mesh and a missing texture to a plain per-object colour; each
fallback is reported once per object. Full-size meshes are decimated, and textures downscaled,
into a cache before use.
"""

from __future__ import annotations

import hashlib
import logging
import os
import sys
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from scenarios.prisms import PALETTE
from shared.base.errors import UserError
from shared.base.files import atomic_write_bytes
from shared.base.network import offline

log = logging.getLogger(__name__)

YCB_ROOT_ENV = "FEDGRASP_YCB_ROOT"
CACHE_ENV = "FEDGRASP_CACHE"
VISUAL_FACES = 2000  # target triangle count of decimated visual meshes
TEXTURE_SIZE = 512

# Plain colours for objects whose texture is missing (approximate dominant colour of each item).
FALLBACK_RGB: dict[str, tuple[float, float, float]] = {
    "YcbChipsCan": (0.80, 0.20, 0.15),
    "YcbCrackerBox": (0.78, 0.16, 0.12),
    "YcbFoamBrick": (0.85, 0.30, 0.25),
    "YcbGelatinBox": (0.80, 0.22, 0.25),
    "YcbHammer": (0.42, 0.33, 0.25),
    "YcbMasterChefCan": (0.15, 0.35, 0.70),
    "YcbMustardBottle": (0.95, 0.80, 0.10),
    "YcbPottedMeatCan": (0.20, 0.35, 0.65),
    "YcbPowerDrill": (0.10, 0.55, 0.55),
    "YcbStrawberry": (0.85, 0.10, 0.15),
    "YcbTomatoSoupCan": (0.75, 0.12, 0.10),
}


def cache_dir() -> Path:
    base = os.environ.get(CACHE_ENV) or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache", "fedgrasp"
    )
    return Path(base)


def default_ycb_root() -> Path:
    return cache_dir() / "ycb"


def resolve_ycb_root(arg: str | os.PathLike | None = None, *, fetch: bool = True) -> Path:
    """`--ycb-root` if given, else $FEDGRASP_YCB_ROOT, else the per-user cache; must hold objects.

    Where it holds none, and fetch is set and the machine is not offline (`shared.base.network`), the
    pinned object set is downloaded into it first (`scenarios.fetch`, with a progress bar)."""
    root = Path(arg or os.environ.get(YCB_ROOT_ENV) or default_ycb_root()).expanduser()
    if _has_objects(root):
        return root
    where = (
        f"run 'scenarios fetch-ycb --root {root}' online, or download {{url}} and unpack its Ycb* folders "
        f"into {root}, or point --ycb-root / ${YCB_ROOT_ENV} at them"
    )
    if not fetch or offline():
        from scenarios.fetch import ycb_source

        raise UserError(f"no YCB objects under {root} (offline); " + where.format(url=ycb_source()[0]))
    _fetch_into(root, where)
    return root


def _has_objects(root: Path) -> bool:
    return root.is_dir() and any(root.glob("Ycb*/model.urdf"))


def _fetch_into(root: Path, where: str) -> None:
    from scenarios.fetch import FetchError, fetch_ycb, ycb_source

    url, sha256 = ycb_source()
    print(f"fedgrasp: no YCB objects under {root}: fetching them from {url}", file=sys.stderr)
    try:
        installed = fetch_ycb(root, url, sha256=sha256)
    except FetchError as e:
        raise UserError(
            f"no YCB objects under {root} and the download failed ({e}); " + where.format(url=url)
        ) from None
    print(
        f"fedgrasp: {len(installed.names)} YCB objects installed in {root}{missing_note(installed.missing)}",
        file=sys.stderr,
    )


def missing_note(missing: list[str]) -> str:
    """What an incomplete download lacks, for the install message ("" when complete)."""
    if not missing:
        return ""
    kinds = sorted(
        {"textures" if f.endswith(".png") else "visual meshes" if "textured" in f else "files" for f in missing}
    )
    return f" ({len(missing)} files of the pinned set not in the archive: {', '.join(kinds)}; rendering falls back)"


@dataclass(frozen=True)
class YcbModel:
    """What a YCB object's model.urdf and folder provide."""

    name: str
    mass: float
    inertial_position: tuple[float, float, float]
    lateral_friction: float
    rolling_friction: float
    collision_mesh: Path
    visual_mesh: Path | None  # None: the file the URDF names is missing
    texture: Path | None  # None: no texture_map.png
    scale: tuple[float, float, float]


def inside(folder: Path, name: str | None, default: str) -> Path:
    """The file a URDF names, which must lie inside the object's own folder (no `..`, no absolute path)."""
    path = (folder / (name or default)).resolve()
    if not path.is_relative_to(folder.resolve()):
        raise UserError(f"{folder / 'model.urdf'} names a file outside its folder: {name!r}")
    return path


def _child(node: ET.Element | None, path: str, urdf: Path) -> ET.Element:
    found = node.find(path) if node is not None else None
    if found is None:
        raise UserError(f"{urdf} is not a usable YCB object URDF: it has no <{path}>")
    return found


def _value(node: ET.Element | None, default: float, urdf: Path) -> float:
    """The `value` attribute of `node` as a number (`default` when there is no node)."""
    if node is None:
        return default
    try:
        return float(node.get("value", ""))
    except ValueError:
        raise UserError(f"{urdf} is not a usable YCB object URDF: <{node.tag}> value {node.get('value')!r}") from None


def _vector(text: str | None, default: tuple[float, float, float], urdf: Path) -> tuple[float, float, float]:
    if not text:
        return default
    try:
        x, y, z = (float(v) for v in text.split())
    except ValueError:
        raise UserError(f"{urdf} is not a usable YCB object URDF: {text!r} is not three numbers") from None
    return (x, y, z)


def read_model(folder: Path) -> YcbModel:
    """The object in `folder` as its model.urdf describes it; a broken URDF is a one-line error."""
    urdf = folder / "model.urdf"
    try:
        link = ET.parse(urdf).getroot().find("link")
    except (ET.ParseError, OSError) as e:
        raise UserError(f"cannot read {urdf}: {e}".splitlines()[0]) from None
    coll = link.find("collision/geometry/mesh") if link is not None else None
    vis = link.find("visual/geometry/mesh") if link is not None else None
    inertial = _child(link, "inertial", urdf)
    contact = link.find("contact") if link is not None else None
    origin = inertial.find("origin")
    collision = inside(folder, coll.get("filename") if coll is not None else None, "collision_vhacd.obj")
    visual = inside(folder, vis.get("filename"), "") if vis is not None else None
    if not collision.is_file():
        raise UserError(f"YCB object {folder.name} has no collision mesh ({collision.name})")
    texture = folder / "texture_map.png"
    return YcbModel(
        name=folder.name,
        mass=_value(_child(inertial, "mass", urdf), 0.0, urdf),
        inertial_position=_vector(origin.get("xyz") if origin is not None else None, (0.0, 0.0, 0.0), urdf),
        lateral_friction=_value(contact.find("lateral_friction") if contact is not None else None, 1.0, urdf),
        rolling_friction=_value(contact.find("rolling_friction") if contact is not None else None, 0.0, urdf),
        collision_mesh=collision,
        visual_mesh=visual if visual is not None and visual.is_file() else None,
        texture=texture if texture.is_file() else None,
        scale=_vector(coll.get("scale") if coll is not None else None, (1.0, 1.0, 1.0), urdf),
    )


@dataclass(frozen=True)
class RenderAsset:
    """A render-ready visual: mesh file, optional texture and the colour to tint it with."""

    mesh: Path
    texture: Path | None
    rgba: tuple[float, float, float, float]
    fallbacks: tuple[str, ...]


def _read_obj(path: Path) -> tuple[np.ndarray, np.ndarray]:
    verts: list[list[float]] = []
    faces: list[list[int]] = []
    for line in path.read_text(errors="replace").splitlines():
        if line.startswith("v "):
            verts.append([float(v) for v in line.split()[1:4]])
        elif line.startswith("f "):
            idx = [int(tok.split("/")[0]) for tok in line.split()[1:]]
            idx = [i - 1 if i > 0 else len(verts) + i for i in idx]
            faces.extend([idx[0], idx[k], idx[k + 1]] for k in range(1, len(idx) - 1))
    return np.asarray(verts, dtype=np.float64), np.asarray(faces, dtype=np.int64)


def _decimated_mesh(src: Path, out: Path) -> None:
    import fast_simplification

    verts, faces = _read_obj(src)
    if len(faces) > VISUAL_FACES:
        verts, faces = fast_simplification.simplify(verts, faces, target_reduction=1.0 - VISUAL_FACES / len(faces))
    lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in verts] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    atomic_write_bytes(out, ("\n".join(lines) + "\n").encode())


def _textured_mesh(src: Path, out: Path) -> None:
    """Copy an OBJ keeping its UVs but not its material, so the full-size texture is never loaded."""
    keep = [ln for ln in src.read_text(errors="replace").splitlines() if not ln.startswith(("mtllib", "usemtl"))]
    atomic_write_bytes(out, ("\n".join(keep) + "\n").encode())


def read_texture(path: Path) -> np.ndarray:
    """A texture image (BGR); one that cannot be decoded is a one-line error naming it."""
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None or image.size == 0:
        raise UserError(f"YCB texture {path} cannot be read as an image")
    return image


def _fallback_rgb(name: str, texture: Path | None) -> tuple[float, float, float]:
    if texture is not None:  # a texture without a mesh to map it: use its mean colour
        small = cv2.resize(read_texture(texture), (64, 64), interpolation=cv2.INTER_AREA).reshape(-1, 3)
        lit = small[small.max(axis=1) > 40]  # texture atlases have black unused regions
        b, g, r = (lit if len(lit) else small).mean(0) / 255.0
        return (float(r), float(g), float(b))
    if name in FALLBACK_RGB:
        return FALLBACK_RGB[name]
    colours = list(PALETTE.values())
    return colours[int(hashlib.sha1(name.encode()).hexdigest(), 16) % len(colours)]


def render_asset(model: YcbModel, cache: Path | None = None) -> RenderAsset:
    """Build (once, into the cache) the mesh and texture used to render `model`."""
    key = hashlib.sha1(
        f"{model.collision_mesh.resolve()}|{model.visual_mesh}|{model.texture}|{VISUAL_FACES}|{TEXTURE_SIZE}".encode()
    ).hexdigest()[:16]
    folder = (cache or cache_dir()) / "ycb-render" / f"{model.name}-{key}"
    folder.mkdir(parents=True, exist_ok=True)
    fallbacks = []
    textured = model.visual_mesh is not None and model.texture is not None
    mesh = folder / "visual.obj"
    if not mesh.exists():
        if textured:
            assert model.visual_mesh is not None  # textured: both visual mesh and texture
            _textured_mesh(model.visual_mesh, mesh)
        else:
            _decimated_mesh(model.visual_mesh or model.collision_mesh, mesh)
    if model.visual_mesh is None:
        fallbacks.append("visual mesh missing: rendering the collision mesh")
    texture = None
    if model.visual_mesh is not None and model.texture is not None:  # textured
        texture = folder / "texture.png"
        if not texture.exists():
            img = read_texture(model.texture)
            ok, buf = cv2.imencode(".png", cv2.resize(img, (TEXTURE_SIZE, TEXTURE_SIZE), interpolation=cv2.INTER_AREA))
            atomic_write_bytes(texture, buf.tobytes())
        rgba = (1.0, 1.0, 1.0, 1.0)
    else:
        fallbacks.append("texture missing or unusable: plain colour")
        rgba = (*_fallback_rgb(model.name, model.texture), 1.0)
    return RenderAsset(mesh, texture, rgba, tuple(fallbacks))


class YcbLibrary:
    """The YCB objects under one root; reports each object's fallbacks once (when `report`)."""

    def __init__(self, root: Path, cache: Path | None = None, report: bool = True):
        self.root = Path(root)
        self.cache = cache
        self.report = report
        self.names = sorted(p.parent.name for p in self.root.glob("Ycb*/model.urdf"))
        self._models: dict[str, YcbModel] = {}
        self._assets: dict[str, RenderAsset] = {}
        self._vertices: dict[str, np.ndarray] = {}

    def model(self, name: str) -> YcbModel:
        if name not in self._models:
            if name not in self.names:
                raise UserError(f"YCB object {name!r} is not under {self.root}")
            self._models[name] = read_model(self.root / name)
        return self._models[name]

    def asset(self, name: str) -> RenderAsset:
        if name not in self._assets:
            asset = render_asset(self.model(name), self.cache)
            if self.report and asset.fallbacks:
                log.warning("YCB %s: %s", name, "; ".join(asset.fallbacks))
            self._assets[name] = asset
        return self._assets[name]

    def vertices(self, name: str) -> np.ndarray:
        """Collision-mesh vertices (N, 3) in the body frame (centre of mass at the origin)."""
        if name not in self._vertices:
            model = self.model(name)
            verts, _ = _read_obj(model.collision_mesh)
            self._vertices[name] = verts * np.asarray(model.scale) - np.asarray(model.inertial_position)
        return self._vertices[name]
