"""Find scans in a folder, load each into a `Scan`, and refuse the ones that cannot be used.

Layout: every immediate subfolder of the scan root that holds a mesh (.obj, .ply, .glb,
.gltf) directly, or a sidecar naming one, is one scan named after the folder; a mesh file lying directly in the root is one scan
named after the file's stem. Dots in names become '_' (WebDataset splits keys at the first
dot). A folder may hold a `scan.toml` sidecar with the keys `mesh`, `albedo`, `up`, `facing`
`unit` and `height_m` (see `read_sidecar`); `up`, `facing`, `unit` and `height_m` are not applied here but carried in
`ScanSource` for `canonical.canonicalise`.

Albedo, in order of precedence:
1. the sidecar's `albedo` image (the mesh's UVs index it);
2. per-vertex colours when every part has them (PLY colours, glTF COLOR_0);
3. the texture the file names: OBJ `map_Kd` in its MTL (Kd is ignored when a map is present,
   as Blender does), PLY `comment TextureFile`, glTF `baseColorTexture` times
   `baseColorFactor`; several materials are packed into one atlas by trimesh;
4. one loose texture beside the mesh or in its `tex/` or `textures/` folder whose name
   contains albedo, diffuse, basecolor, base_color, _dif or _texture (RenderPeople style);
5. a constant glTF baseColorFactor; OBJ `v x y z r g b` colours of a mesh with UVs but no
   texture.

Colour encoding: 8-bit images and PLY/OBJ vertex colours are sRGB-encoded and decoded with
`colour`; glTF COLOR_0 and baseColorFactor are linear by the glTF 2.0 specification. Alpha is
dropped (a note records when it was not opaque).

Geometry is returned in the file's own frame: glTF node transforms are applied (trimesh's
`Scene.dump`), except to skinned meshes, which their skin's joints place as glTF 2.0 says
(`gltf_pose`; the mesh node's own transform and its parents' are ignored, so a rig whose
armature node scales by 0.01 comes in at its stored size). The joints stand as their nodes
say (no animation is played), which for the usual export is the bind pose; morph targets
apply at their default weights. UVs follow the OBJ convention (v = 0 at the image's bottom
row); trimesh flips glTF's v on load and splits vertices at UV seams.
"""
from __future__ import annotations

import io
import json
import os
import re
import struct
import tomllib
from collections import defaultdict
from dataclasses import dataclass, replace
from pathlib import Path
from urllib.parse import unquote

import numpy as np
import trimesh
from PIL import Image

from dataprep.inputs.canonical import AXES, EXPLICIT_RANGE_M, UNITS, rotation_to_canonical
from dataprep.format.colour import decode_8bit_srgb, decode_srgb, linear_to_srgb, rows_per_chunk, srgb_to_linear
from dataprep.inputs.gltf_pose import posed_gltf
from dataprep.inputs.mesh_files import GLB_JSON, check_mesh_file, glb_document
from dataprep.inputs.scan import Scan, ScanError, require_folder

MESH_EXTS = (".obj", ".ply", ".glb", ".gltf")
IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".tga", ".webp")
ALBEDO_WORDS = ("albedo", "diffuse", "basecolor", "base_color", "_dif", "_texture")
TEXTURE_DIRS = ("tex", "textures")
SIDECAR = "scan.toml"
SIDECAR_KEYS = ("mesh", "albedo", "up", "facing", "unit", "height_m")


@dataclass(frozen=True)
class ScanSource:
    """Where one scan lives and how to read it; `problem` is set when discovery already
    knows the scan cannot be loaded (`load_scan` raises it), so one bad folder does not stop
    the discovery of the others."""

    scan_id: str
    folder: Path
    mesh: Path | None
    albedo: Path | None = None
    up: str = "+y"
    facing: str = "+z"
    unit: str = "auto"
    height_m: float | None = None   # the scan's height along `up` in metres, for scans without a usable unit
    sidecar: Path | None = None
    texture_prefix: str = ""      # loose textures must start with this (a mesh loose in the root)
    problem: ScanError | None = None

    @property
    def frame(self) -> dict:
        """Keyword arguments for `canonical.canonicalise`."""
        return {"up": self.up, "facing": self.facing, "unit": self.unit, "height_m": self.height_m}


def scan_id_for(name: str) -> str:
    return name.replace(".", "_")


def read_sidecar(path: Path) -> dict:
    """Parse and check a scan.toml; ScanError naming the file and the key when it is wrong."""
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as err:
        raise ScanError(path, f"cannot read sidecar: {err}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ScanError(path, f"not valid TOML: {err}") from None
    allowed = {"mesh": None, "albedo": None, "up": AXES, "facing": AXES, "unit": ("auto", *UNITS)}
    for key, value in data.items():
        if key not in allowed and key != "height_m":
            raise ScanError(path, f"unknown key {key!r} (allowed: {', '.join(SIDECAR_KEYS)})")
        if key == "height_m":
            low, high = EXPLICIT_RANGE_M
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not low <= value <= high:
                raise ScanError(path, f"key 'height_m': {value!r} is not a height in metres in [{low}, {high}]")
            continue
        choices = allowed[key]
        if not isinstance(value, str) or not value or (choices is not None and value not in choices):
            want = "a file name" if choices is None else "one of " + ", ".join(choices)
            raise ScanError(path, f"key {key!r}: {value!r} is not {want}")
    if "height_m" in data and data.get("unit", "auto") != "auto":
        raise ScanError(path, "keys 'unit' and 'height_m' both set the scan's size; keep one")
    try:
        rotation_to_canonical(data.get("up", "+y"), data.get("facing", "+z"))
    except ValueError as err:
        raise ScanError(path, f"keys 'up' and 'facing': {err}") from None
    return data


def _meshes_in(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in MESH_EXTS)


def _folder_source(folder: Path, mesh: Path | None = None) -> ScanSource:
    """The scan a folder holds (`mesh` overrides what the folder would choose)."""
    scan_id = scan_id_for(folder.name)
    sidecar = folder / SIDECAR
    try:
        settings = read_sidecar(sidecar) if sidecar.is_file() else {}
        for key in ("mesh", "albedo"):
            # Refused here, at discovery: a file outside the folder is neither fingerprinted nor
            # the scan's own (docs/scans.md, "Files a scan reads").
            if key in settings:
                target = os.path.normpath(os.path.join(os.path.abspath(folder), settings[key]))
                if os.path.commonpath([os.path.abspath(folder), target]) != os.path.abspath(folder):
                    raise ScanError(sidecar, f"key {key!r}: {settings[key]!r} ({target}) lies outside the scan "
                                             f"folder; a scan reads only files inside its folder")
        if mesh is None and "mesh" in settings:
            mesh = folder / settings["mesh"]
        elif mesh is None:
            found = _meshes_in(folder)
            if len(found) != 1:
                names = ", ".join(p.name for p in found)
                raise ScanError(folder, f"ambiguous: several meshes ({names}); name one with "
                                        f"mesh = \"...\" in {SIDECAR}" if found else
                                "no mesh file (.obj, .ply, .glb, .gltf)")
            mesh = found[0]
    except ScanError as err:
        return ScanSource(scan_id, folder, None, problem=err)
    return ScanSource(scan_id, folder, mesh,
                      albedo=folder / settings["albedo"] if "albedo" in settings else None,
                      up=settings.get("up", "+y"), facing=settings.get("facing", "+z"),
                      unit=settings.get("unit", "auto"),
                      height_m=float(settings["height_m"]) if "height_m" in settings else None,
                      sidecar=sidecar if sidecar.is_file() else None)


def discover_scans(root: Path) -> list[ScanSource]:
    """One ScanSource per scan under `root`, sorted by scan_id (then path), never raising for
    a single bad scan; ScanError only when `root` itself is not a folder."""
    root = Path(root)
    if root.is_file() and root.suffix.lower() in MESH_EXTS:
        raise ScanError(root, f"is a mesh file, not a folder of scans: --scans takes the folder that holds the "
                              f"scans (here {root.parent.parent}); one scan renders with dataprep view --scan {root}")
    require_folder(root, "folder of scans", "--scans")
    sources = []
    for entry in sorted(root.iterdir()):
        if entry.name.startswith((".", "__")):      # .git, __MACOSX and the like
            continue
        if entry.is_dir() and (_meshes_in(entry) or (entry / SIDECAR).is_file()):
            sources.append(_folder_source(entry))
        elif entry.is_file() and entry.suffix.lower() in MESH_EXTS:
            sources.append(ScanSource(scan_id_for(entry.stem), root, entry, texture_prefix=entry.stem))
    by_id = defaultdict(list)
    for source in sources:
        by_id[source.scan_id].append(source)
    # Every holder of a shared id fails (not just the later ones), whatever the listing order.
    shared = {i: ", ".join(str(s.mesh or s.folder) for s in g) for i, g in by_id.items() if len(g) > 1}
    sources = [replace(s, problem=ScanError(s.mesh or s.folder, f"scan id {s.scan_id!r} is shared by "
                                            f"{shared[s.scan_id]}; rename one"))
               if s.scan_id in shared else s for s in sources]
    return sorted(sources, key=lambda s: (s.scan_id, str(s.mesh or s.folder)))


def source_for_path(path: Path) -> ScanSource:
    """The ScanSource for a scan folder (as discovery would see it) or a mesh file; a mesh that
    is its folder's only one (or the one its sidecar names) is that folder's scan."""
    path = Path(path)
    if path.is_dir():
        return _folder_source(path)
    if not path.is_file():
        raise ScanError(path, "no such file or folder")
    folder = path.parent
    sidecar = folder / SIDECAR
    named = read_sidecar(sidecar).get("mesh") if sidecar.is_file() else None
    if named == path.name or (named is None and [p.name for p in _meshes_in(folder)] == [path.name]):
        return _folder_source(folder, mesh=path)
    return ScanSource(scan_id_for(path.stem), folder, path, texture_prefix=path.stem)


def load_scan_path(path: Path) -> Scan:
    """Load a scan from a folder or a mesh file (see `source_for_path`)."""
    return load_scan(source_for_path(path))


def load_scan(source: ScanSource) -> Scan:
    """Read, check and convert one scan; any problem is one ScanError naming the file."""
    if source.problem is not None:
        raise source.problem
    path = source.mesh
    if not path.is_file():
        raise ScanError(path, "mesh file not found")
    fmt = path.suffix.lower().lstrip(".")
    try:
        inside(source, path, "the mesh")
        # Before check_mesh_file and trimesh, which would read what the file names.
        named, notes = named_textures(source)
        notes += check_mesh_file(path)     # truncated or malformed files are errors, not partial meshes
    except OSError as err:        # unreadable mesh or MTL (permissions, a folder named *.obj)
        raise ScanError(err.filename or path, f"cannot read: {err.strerror or err}") from None
    # The textures this module decodes itself (the sidecar's, or an OBJ/PLY's only one) reach
    # trimesh as a 1x1 stand-in: its own decoded copy cost 4 bytes a texel beside ours. Should the
    # file turn out to need trimesh's images after all (several materials), it is read again.
    own = named if source.albedo is not None or len(named) == 1 else []
    parts = _read_parts(path, fmt, own)
    vertices, faces, uv, texture, colours, texture_source, albedo_notes = _albedo(
        source, parts, fmt, named, reread=(lambda: _read_parts(path, fmt)) if own else None)
    if not np.isfinite(vertices).all():
        bad = int((~np.isfinite(vertices)).any(axis=1).sum())
        raise ScanError(path, f"{bad} vertices are NaN or infinite")
    if uv is not None and not np.isfinite(uv).all():
        raise ScanError(path, "UV coordinates are NaN or infinite")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise ScanError(path, "face indices out of range")
    notes = [f"loaded {fmt.upper()} {path.name}: {len(vertices)} vertices, {len(faces)} faces",
             *notes, *albedo_notes]
    return Scan(scan_id=source.scan_id, source=path, vertices=vertices, faces=faces, uv=uv,
                texture=texture, vertex_colors=colours, texture_source=texture_source, notes=notes)


class _StandInResolver(trimesh.resolvers.FilePathResolver):
    """trimesh's resolver, but the files in `stand_in` read as a 1x1 PNG."""

    def __init__(self, path: Path, stand_in: list[Path]):
        super().__init__(str(path))
        self.stand_in = {os.path.abspath(p) for p in stand_in}

    def get(self, name: str):
        if os.path.abspath(os.path.join(self.parent, name.strip())) in self.stand_in:
            return STAND_IN_PNG
        return super().get(name)


def _png_bytes(image: Image.Image) -> bytes:
    buffer = io.BytesIO()
    image.save(buffer, format="PNG")
    return buffer.getvalue()


STAND_IN_PNG = _png_bytes(Image.new("RGB", (1, 1), (128, 128, 128)))


def _read_parts(path: Path, fmt: str, stand_in: list[Path] = ()) -> list[trimesh.Trimesh]:
    # trimesh ignores skins and morph targets: hand it the file with those meshes posed.
    posed = posed_gltf(path) if fmt in ("glb", "gltf") else None
    try:
        # process=False: merging vertices would weld UV seams and reorder what the file says.
        # The resolver finds a .gltf's external buffers and images beside the file.
        source = str(path) if posed is None else io.BytesIO(posed)
        scene = trimesh.load_scene(source, file_type=fmt, process=False,
                                   resolver=_StandInResolver(path, list(stand_in)))
        parts = [g for g in scene.dump() if isinstance(g, trimesh.Trimesh) and len(g.faces)]
    except Exception as err:      # trimesh raises anything from ValueError to KeyError
        raise ScanError(path, f"cannot read mesh ({type(err).__name__}: {err})") from None
    if not parts:
        raise ScanError(path, "empty mesh: no triangles")
    return parts


def inside(source: ScanSource, path: Path, what: str) -> Path:
    """`path`, a file the scan reads, if the folder rule allows it (docs/scans.md, "Files a scan
    reads"); ScanError naming the file and the rule otherwise. Lexical (``os.path.normpath`` of the
    absolute path, symlinks not followed), so a name with '..' or an absolute one cannot leave the
    folder that `inputs.scan_files` fingerprints."""
    folder, target = os.path.abspath(source.folder), os.path.abspath(path)
    if os.path.commonpath([folder, target]) != folder or target == folder:
        raise ScanError(os.path.normpath(path),
                        f"{what} lies outside the scan folder {source.folder}: a scan reads only files "
                        "inside its folder (no absolute paths, no '..' out of it)")
    if source.texture_prefix and (os.path.dirname(target) != folder
                                  or not os.path.basename(target).startswith(source.texture_prefix)):
        raise ScanError(path, f"{what} is not beside {source.mesh.name if source.mesh else 'the mesh'} and named "
                              f"after it ({source.texture_prefix}*): a mesh loose in the scan root reads only "
                              "such files; give the scan its own folder")
    return path


def named_textures(source: ScanSource) -> tuple[list[Path], list[str]]:
    """Texture files the mesh file itself names (OBJ map_Kd in its MTL files, PLY TextureFile),
    each checked to exist (trimesh only logs a warning for a missing one and carries on without
    it) and to lie where the scan may read it, as must every MTL and a glTF's external buffers
    and images (`inside`)."""
    path, fmt = source.mesh, source.mesh.suffix.lower().lstrip(".")
    notes, found = [], []
    if fmt == "obj":
        data = path.read_bytes()
        for match in re.finditer(rb"^[ \t]*mtllib[ \t]+(.+?)[ \t]*\r?$", data, re.M):
            mtl = _existing(path.parent, match.group(1).decode("utf-8", "replace"))
            if mtl is None:
                notes.append(f"material library {match.group(1).decode('utf-8', 'replace')} not found")
                continue
            inside(source, mtl, f"material library named in {path.name}")
            for line in mtl.read_text(encoding="utf-8", errors="replace").splitlines():
                words = line.split()
                if len(words) > 1 and words[0].lower() == "map_kd":
                    name = " ".join(words[1:])
                    tex = _existing(mtl.parent, name)
                    if tex is None:
                        raise ScanError(mtl.parent / words[-1], f"texture named in {mtl.name} not found")
                    if not str(tex).endswith(name.strip().strip('"').replace("\\", "/").split()[-1]):
                        notes.append(f"texture {words[-1]} named in {mtl.name} found as "
                                     f"{tex.relative_to(mtl.parent)} (letter case differs)")
                    # trimesh looks the name up beside the OBJ, not the MTL: that file may not leave either.
                    for candidate in (tex, _existing(path.parent, name)):
                        if candidate is not None:
                            inside(source, candidate, f"texture named in {mtl.name}")
                    found.append(tex)
        # trimesh reads the first 'mtllib' anywhere in the text, a comment included.
        first = re.search(rb"mtllib[ \t]*(.*?)[ \t]*\r?$", data, re.M)
        if first is not None and (mtl := _existing(path.parent, first.group(1).decode("utf-8", "replace"))):
            inside(source, mtl, f"material library named in {path.name}")
    elif fmt == "ply":
        header = path.read_bytes()[:65536].split(b"end_header")[0].decode("latin-1")
        for name in re.findall(r"^comment\s+TextureFile\s+(.+?)\s*$", header, re.M):
            tex = _existing(path.parent, name)
            if tex is None:
                raise ScanError(path.parent / name, f"texture named in {path.name} not found")
            found.append(inside(source, tex, f"texture named in {path.name}"))
    elif fmt in ("glb", "gltf"):
        for kind, uri in gltf_uris(path):
            inside(source, path.parent / unquote(uri), f"{kind} named in {path.name}")
    return list(dict.fromkeys(found)), notes


def gltf_document(path: Path) -> dict | None:
    """The JSON of a .gltf, or of a GLB's first chunk (read without its binary chunk); None when
    the file has none (check_mesh_file then says what is wrong with it)."""
    try:
        with open(path, "rb") as f:
            head = f.read(20)
            if head[:4] == b"glTF":
                if len(head) < 20:
                    return None
                length, kind = struct.unpack_from("<II", head, 12)
                document = json.loads(f.read(length)) if kind == GLB_JSON else None
            else:
                document = json.loads(head + f.read())
    except (ValueError, struct.error):
        return None
    return document if isinstance(document, dict) else None


def gltf_uris(path: Path) -> list[tuple[str, str]]:
    """("buffer" or "image", uri) of every external (not data:) file a glTF/GLB names."""
    document = gltf_document(path) or {}
    return [(kind, item["uri"]) for kind, key in (("buffer", "buffers"), ("image", "images"))
            for item in (document.get(key) if isinstance(document.get(key), list) else [])
            if isinstance(item, dict) and isinstance(item.get("uri"), str) and not item["uri"].startswith("data:")]


def _existing(folder: Path, name: str) -> Path | None:
    """A file named in a mesh or MTL: the whole name (it may hold spaces), else its last word
    (map_Kd may carry options such as '-bm 0.5 file.png'); OBJ writers on Windows use '\\'.
    Failing those, the one file whose path matches but for letter case (files made on Windows
    or macOS, whose file systems ignore it; the caller notes the difference)."""
    name = name.strip().strip('"').replace("\\", "/")
    candidates = (name, name.split()[-1] if name.split() else name)
    for candidate in candidates:
        if (folder / candidate).is_file():
            return folder / candidate
    for candidate in candidates:
        matches = _case_insensitive(folder, candidate)
        if len(matches) == 1:
            return matches[0]
    return None


def _case_insensitive(folder: Path, relative: str) -> list[Path]:
    """Files under ``folder`` whose path is ``relative`` but for letter case."""
    paths = [folder]
    for part in Path(relative).parts:
        paths = [child for p in paths if p.is_dir() for child in p.iterdir() if child.name.lower() == part.lower()]
    return [p for p in paths if p.is_file()]


def _has_prefix(name: str, prefix: str) -> bool:
    """`body_albedo.png` belongs to `body`, `body2_albedo.png` does not."""
    return name.startswith(prefix) and (not prefix or not name[len(prefix):len(prefix) + 1].isalnum())


def _images(folder: Path) -> list[Path]:
    """Image files in `folder` and its tex/ or textures/ subfolder."""
    dirs = [folder, *(d for d in sorted(folder.iterdir()) if d.is_dir() and d.name.lower() in TEXTURE_DIRS)]
    return [p for d in dirs for p in sorted(d.iterdir()) if p.is_file() and p.suffix.lower() in IMAGE_EXTS]


def loose_textures(folder: Path, prefix: str = "") -> list[Path]:
    """Albedo-looking images in `folder` and its tex/ or textures/ subfolder."""
    return [p for p in _images(folder)
            if _has_prefix(p.name, prefix) and any(word in p.stem.lower() for word in ALBEDO_WORDS)]


def _no_albedo(source: ScanSource) -> str:
    """The refusal of a scan without albedo: what images there are, and the rule they miss."""
    images = [str(p.relative_to(source.folder)) for p in _images(source.folder)]
    rule = (f"a loose texture's name contains one of {', '.join(ALBEDO_WORDS)}"
            + (f" and starts with {source.texture_prefix!r}" if source.texture_prefix else ""))
    if not images:
        return (f"no albedo: neither UVs with a texture nor vertex colours, and no image in {source.folder} "
                f"or its {'/, '.join(TEXTURE_DIRS)}/ subfolder")
    shown = ", ".join(images[:6]) + (f" and {len(images) - 6} more" if len(images) > 6 else "")
    return (f"no albedo: neither UVs with a texture nor vertex colours, and no loose texture: the images in "
            f"{source.folder} ({shown}) miss the naming rule ({rule}); rename the albedo image to match it, "
            f"or name it with albedo = \"...\" in {SIDECAR}")


def read_texture(path: Path) -> tuple[np.ndarray, list[str]]:
    """An image file -> (H, W, 3) float32 linear albedo, top row first, and notes."""
    if not path.is_file():
        raise ScanError(path, "texture file not found")
    try:
        with Image.open(path) as image:
            image.load()
            return _linear_image(image)
    except Exception as err:      # PIL raises OSError, SyntaxError, ValueError, DecompressionBomb...
        raise ScanError(path, f"cannot decode texture ({type(err).__name__}: {err})") from None


def _check_decodes(path: Path) -> None:
    """The image at `path` decodes (its pixels are read and dropped, never converted)."""
    try:
        with Image.open(path) as image:
            image.load()
    except Exception as err:      # noqa: BLE001 - PIL's errors, as in read_texture
        raise ScanError(path, f"cannot decode texture ({type(err).__name__}: {err})") from None


GREY_16BIT = ("I;16", "I;16B", "I;16L", "I")


def _row_chunks(image: Image.Image):
    """(first row, last row + 1, the rows as an image) in chunks of `colour.rows_per_chunk`: a
    mode conversion per chunk costs a chunk, not a second full-size image (every conversion used
    here works pixel by pixel, so the result is the same as converting the whole image)."""
    width, height = image.size
    step = rows_per_chunk(width)
    for top in range(0, height, step):
        bottom = min(height, top + step)
        yield top, bottom, image.crop((0, top, width, bottom))


def _linear_image(image: Image.Image, factor: np.ndarray | None = None) -> tuple[np.ndarray, list[str]]:
    """Decode through the sRGB tables of `colour` (bit-identical to a float64 decode), row chunk by
    row chunk into one float32 output: the peak is the decoded image plus a chunk."""
    notes = []
    width, height = image.size
    linear = np.empty((height, width, 3), np.float32)
    for top, bottom, rows in _row_chunks(image):
        if image.mode in GREY_16BIT:       # 16-bit grey, still sRGB-encoded
            codes = np.asarray(rows)
            if codes.dtype != np.uint16:   # "I" is int32, "I;16B" big-endian
                codes = np.clip(codes, 0, 65535).astype(np.uint16)
            decode_srgb(codes, out=linear[top:bottom, :, 0])
            linear[top:bottom, :, 1:] = linear[top:bottom, :, :1]
        else:
            decode_srgb(np.asarray(rows if rows.mode == "RGB" else rows.convert("RGB")), out=linear[top:bottom])
    if (note := _alpha_note(image)) is not None:
        notes.append(note)
    if factor is not None and not np.all(factor == 1.0):
        linear *= factor.astype(np.float32)
        notes.append(f"texture multiplied by baseColorFactor {np.round(factor, 4).tolist()}")
    return linear, notes


def _alpha_note(image: Image.Image) -> str | None:
    """A note when the image has alpha (a band or a transparent colour) that is not opaque."""
    if not (image.mode in ("RGBA", "LA", "PA") or "transparency" in image.info):
        return None
    transparent = sum(sum(rows.convert("RGBA").getchannel("A").histogram()[:255])
                      for _, _, rows in _row_chunks(image))
    if not transparent:
        return None
    return f"texture alpha dropped ({transparent / (image.size[0] * image.size[1]):.1%} of texels not opaque)"


def _material_image(material) -> Image.Image | None:
    image = getattr(material, "baseColorTexture", None)           # glTF (PBRMaterial)
    return image if image is not None else getattr(material, "image", None)   # OBJ, PLY


def _factor(material) -> np.ndarray | None:
    """glTF baseColorFactor (linear RGB); trimesh stores it as 8-bit RGBA."""
    value = getattr(material, "baseColorFactor", None)
    return None if value is None else np.asarray(value, dtype=np.float64)[:3] / 255.0


def _albedo(source: ScanSource, parts: list[trimesh.Trimesh], fmt: str, named: list[Path], reread=None):
    """(vertices, faces, uv, texture, vertex_colours, texture_source, notes) for the parts;
    `reread()` gives the parts with trimesh's own images where `parts` hold stand-ins."""
    path = source.mesh
    textured = [p for p in parts if isinstance(p.visual, trimesh.visual.TextureVisuals)]
    coloured = [p for p in parts
                if isinstance(p.visual, trimesh.visual.ColorVisuals) and p.visual.kind == "vertex"]
    materials = list({id(p.visual.material): p.visual.material for p in textured}.values())
    # glTF images are embedded. An OBJ/PLY texture counts only when the file names it: for an
    # OBJ with UVs and no material trimesh invents a 2x2 grey placeholder image.
    embedded = fmt in ("glb", "gltf")
    has_texture = any(_material_image(m) is not None for m in materials) if embedded else bool(named)

    if source.albedo is not None:
        texture, notes = read_texture(inside(source, source.albedo, f"albedo named in {SIDECAR}"))
        return (*_with_uv(path, parts, source.albedo.name), texture, None, source.albedo,
                [f"albedo {source.albedo.name} from {SIDECAR}", *notes])
    if coloured and len(coloured) == len(parts):
        vertices, faces = _concatenate(parts)
        rgb = np.concatenate([p.visual.vertex_colors[:, :3] for p in parts])
        linear = rgb.astype(np.float32) / 255 if embedded else decode_8bit_srgb(rgb)
        return vertices, faces, None, None, linear, None, ["albedo from vertex colours"]
    if coloured:
        raise ScanError(path, "mixes vertex-coloured and textured parts")
    if len(materials) == 1 and has_texture and not (embedded or len(named) > 1):
        texture, notes = read_texture(named[0])       # our own read: errors name the file
        return (*_with_uv(path, parts, named[0].name), texture, None, named[0],
                [f"albedo from {named[0].name}", *notes])
    if len(materials) == 1 and has_texture:
        material = materials[0]
        try:
            texture, notes = _linear_image(_material_image(material), _factor(material))
        except Exception as err:
            raise ScanError(path, f"cannot decode its texture ({type(err).__name__}: {err})") from None
        return (*_with_uv(path, parts, "an embedded texture"), texture, None, None,
                ["albedo from embedded texture", *notes])
    if embedded and not has_texture and _gltf_declares_texture(path):
        # trimesh drops an embedded image it cannot decode without a word; do not fall back
        # to a flat baseColorFactor in its place.
        raise ScanError(path, "cannot decode its embedded baseColorTexture")
    if has_texture:
        for texture_path in named:     # trimesh skips a texture it cannot decode: fail instead
            _check_decodes(texture_path)
        if reread is not None:
            parts = reread()
            materials = list({id(p.visual.material): p.visual.material for p in parts
                              if isinstance(p.visual, trimesh.visual.TextureVisuals)}.values())
        return _packed(path, parts, materials)
    loose = loose_textures(source.folder, source.texture_prefix)
    if len(loose) > 1:
        names = ", ".join(str(p.relative_to(source.folder)) for p in loose)
        raise ScanError(path, f"ambiguous: several loose textures ({names}); name one with "
                              f"albedo = \"...\" in {SIDECAR}")
    if loose and textured and all(p.visual.uv is not None for p in parts):
        texture, notes = read_texture(inside(source, loose[0], "loose texture"))
        return (*_with_uv(path, parts, loose[0].name), texture, None, loose[0],
                [f"albedo from loose texture {loose[0].relative_to(source.folder)}", *notes])
    if textured and len(textured) == len(parts) and all(_factor(m) is not None for m in materials):
        vertices, faces = _concatenate(parts)
        linear = np.concatenate([_factor_colours(p) for p in parts]).astype(np.float32)
        return vertices, faces, None, None, linear, None, ["albedo from glTF baseColorFactor (no texture)"]
    if not embedded and parts and all(len(p.vertex_attributes.get("color", ())) == len(p.vertices)
                                      for p in parts):
        # An OBJ with `v x y z r g b` and `vt` but no texture: trimesh keeps the colours as a
        # mesh vertex attribute beside its placeholder texture visuals.
        vertices, faces = _concatenate(parts)
        rgb = np.concatenate([np.asarray(p.vertex_attributes["color"], np.float64)[:, :3] for p in parts])
        linear = srgb_to_linear(np.clip(rgb / (255.0 if rgb.max() > 1 else 1.0), 0, 1)).astype(np.float32)
        return vertices, faces, None, None, linear, None, ["albedo from OBJ vertex colours (sRGB)"]
    raise ScanError(path, _no_albedo(source))


def _concatenate(parts) -> tuple[np.ndarray, np.ndarray]:
    offsets = np.cumsum([0] + [len(p.vertices) for p in parts[:-1]])
    vertices = np.concatenate([np.asarray(p.vertices, dtype=np.float64) for p in parts])
    faces = np.concatenate([np.asarray(p.faces, dtype=np.int64) + o for p, o in zip(parts, offsets)])
    return vertices, faces


def _with_uv(path: Path, parts, texture: str):
    """(vertices, faces, uv) of parts that all carry per-vertex UVs."""
    for p in parts:
        uv = getattr(p.visual, "uv", None)
        if uv is None or len(uv) != len(p.vertices):
            raise ScanError(path, f"has a texture ({texture}) but no UV coordinates")
    vertices, faces = _concatenate(parts)
    return vertices, faces, np.concatenate([np.asarray(p.visual.uv, dtype=np.float64)[:, :2] for p in parts])


def _gltf_declares_texture(path: Path) -> bool:
    """Whether a glTF/GLB's JSON gives any material a baseColorTexture."""
    try:
        data = path.read_bytes()
        header = glb_document(data) if data[:4] == b"glTF" else json.loads(data)
    except (OSError, ValueError, struct.error):
        return False
    return any("baseColorTexture" in m.get("pbrMetallicRoughness", {}) for m in header.get("materials", []))


def _factor_colours(part) -> np.ndarray:
    """baseColorFactor, times glTF COLOR_0 when the primitive has one (trimesh keeps it as a
    vertex attribute of the texture visuals)."""
    rgb = np.broadcast_to(_factor(part.visual.material), (len(part.vertices), 3))
    colour = part.visual.vertex_attributes.get("color")
    if colour is not None and len(colour) == len(part.vertices):
        colour = np.asarray(colour)
        scale = np.iinfo(colour.dtype).max if colour.dtype.kind in "ui" else 1.0
        rgb = rgb * colour[:, :3] / scale
    return rgb


def _packed(path: Path, parts, materials):
    """Several materials: trimesh packs their images into one atlas (and remaps UVs). It
    would multiply baseColorFactor into the sRGB-encoded bytes, so bake it in linear first."""
    for material in materials:
        factor, image = _factor(material), getattr(material, "baseColorTexture", None)
        if image is not None and factor is not None and not np.all(factor == 1.0):
            linear, _ = _linear_image(image, factor)
            encoded = np.empty(linear.shape, np.uint8)
            step = rows_per_chunk(linear.shape[1])
            for top in range(0, len(linear), step):          # float64 a chunk at a time
                rows = slice(top, top + step)
                encoded[rows] = np.round(linear_to_srgb(linear[rows]) * 255)
            del linear
            material.baseColorTexture = Image.fromarray(encoded)
            material.baseColorFactor = None
    try:
        merged = trimesh.util.concatenate(parts)
        # The packed atlas is RGBA with transparent padding: its alpha says nothing about the scan.
        texture, _ = _linear_image(_material_image(merged.visual.material).convert("RGB"))
        notes = [note for m in materials if _material_image(m) is not None
                 if (note := _alpha_note(_material_image(m))) is not None]
    except Exception as err:
        raise ScanError(path, f"cannot combine its {len(materials)} materials' textures "
                              f"({type(err).__name__}: {err})") from None
    uv = getattr(merged.visual, "uv", None)
    if uv is None or len(uv) != len(merged.vertices):
        raise ScanError(path, "has textures but no UV coordinates")
    height, width = texture.shape[:2]
    return (np.asarray(merged.vertices, dtype=np.float64), np.asarray(merged.faces, dtype=np.int64),
            np.asarray(uv, dtype=np.float64)[:, :2], texture, None, None,
            [f"albedo: {len(materials)} materials packed into one {width}x{height} atlas by trimesh", *notes])
