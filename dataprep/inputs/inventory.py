"""A job's inputs, every entry accounted for: scans and HDRIs found, HDRIs checked, the rest skipped.

Every entry directly under ``--scans`` and every file under ``--hdri`` ends in exactly one of:
a scan or HDRI the plan uses; a failure with its reason (a scan that cannot be loaded, an HDRI
that cannot be decoded or is not a usable environment map); or a skip with its reason (a hidden
file, an empty folder, a folder without a mesh, an unsupported format such as ``.fbx`` or
``.zip``). Skips and HDRI failures go into the manifest (``inputs.skipped``, ``failures``) and the
summary, so an interrupted download is visible instead of silently missing.

HDRIs are validated once, before planning, by decoding them (``hdri.check_environment``: finite,
2:1, non-negative, not black): a broken map then costs only itself, and the plan (and its
fingerprint) depends on the usable maps alone. Maps with NaN or infinite pixels are refused, not
repaired: a map with them is a broken file, and clamping would change its light silently.
Decoding 500 maps takes minutes, so the results are kept in the output folder
(``hdri_checks.json``) keyed by absolute path, size and mtime; a resume re-checks only changed files.
"""
from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path

from dataprep.inputs.hdri import HDRI_SUFFIXES, check_environment, hdri_id
from dataprep.inputs.scan import ScanError, require_folder
from dataprep.inputs.scans import MESH_EXTS, SIDECAR, TEXTURE_DIRS, discover_scans, ScanSource
from dataprep.format.shards import file_sha256, write_json_atomic

HDRI_CHECKS = "hdri_checks.json"
ARCHIVES = (".zip", ".tar", ".gz", ".tgz", ".bz2", ".xz", ".7z", ".rar")
OTHER_MESH_FORMATS = (".fbx", ".blend", ".dae", ".abc", ".usd", ".usda", ".usdz", ".stl", ".off", ".3ds", ".max", ".c4d")


# Folders are searched this deep below a scan folder or the HDRI root: deeper than any scan or HDRI
# collection's layout, and far from the recursion limit that a recursive walk (Path.rglob and
# os.walk on Python 3.11) hits at ~1,000 levels, which stopped the whole job.
MAX_DEPTH = 16


def walk_files(root: Path, max_depth: int = MAX_DEPTH) -> tuple[list[Path], list[Path]]:
    """(files, folders not searched because they lie deeper than ``max_depth``) under ``root``,
    sorted; iterative, and symlinked folders inside are not followed (as Path.rglob)."""
    files, too_deep, stack = [], [], [(Path(root), 0)]
    while stack:
        folder, depth = stack.pop()
        try:
            entries = list(os.scandir(folder))
        except OSError:
            continue                       # unreadable folder: its files cannot be used either
        for entry in entries:
            if entry.is_dir(follow_symlinks=False):
                if depth + 1 > max_depth:
                    too_deep.append(Path(entry.path))
                else:
                    stack.append((Path(entry.path), depth + 1))
            elif entry.is_file():
                files.append(Path(entry.path))
    return sorted(files), sorted(too_deep)


@dataclass(frozen=True)
class Skipped:
    """An input entry the job does not use, and why."""

    kind: str      # "scan" or "hdri"
    path: str      # relative to its root
    reason: str


@dataclass(frozen=True)
class HdriCheck:
    """One HDRI file's validation: usable, or the reason it is not."""

    path: Path
    size: int
    mtime_ns: int
    sha256: str
    problem: str | None    # None: usable
    over_budget: bool = False   # refused by its header's estimate against the memory budget, not decoded

    def key(self, root: Path) -> str:
        return str(self.path.relative_to(root))


def _skip_reason_for_scan_entry(entry: Path) -> str:
    """Why an entry under the scan root that is neither a scan nor a scan's problem is not used."""
    if entry.name.startswith("."):
        return "hidden"
    if entry.name.startswith("__"):
        return "archive metadata folder (such as __MACOSX)"
    root = entry.parent
    if entry.is_dir() and entry.name.lower() in TEXTURE_DIRS and any(
            p.suffix.lower() in MESH_EXTS for p in root.iterdir() if p.is_file()):
        return (f"a texture folder beside a mesh: {root} looks like one scan's folder, not a folder of scans; "
                f"give its parent (--scans {root.parent}) or render it alone with dataprep view --scan {root}")
    if entry.is_dir():
        files, too_deep = walk_files(entry)
        if not files and too_deep:
            return f"no mesh file within {MAX_DEPTH} folder levels (a deeper tree is not searched)"
        links = sorted(p.name for p in entry.iterdir() if p.is_symlink() and p.is_dir())
        if not files and links:
            return (f"holds only symlinked folders ({', '.join(links[:4])}), which are not followed: link or "
                    f"copy the scan folder itself into the scan root")
        if not files:
            return "empty folder (an interrupted download?)"
        nested = sorted(p for p in files if p.suffix.lower() in MESH_EXTS)
        if nested:
            return (f"no mesh file directly in it (found {nested[0].relative_to(entry)} in a subfolder; "
                    f"name it with mesh = \"...\" in {SIDECAR})")
        kinds = sorted({p.suffix.lower() or p.name for p in files})
        return f"no mesh file ({', '.join(MESH_EXTS)}); it holds {', '.join(kinds[:6])}"
    suffix = entry.suffix.lower()
    if suffix in ARCHIVES:
        return f"an archive ({suffix}): unpack it into a scan folder"
    if suffix in OTHER_MESH_FORMATS:
        return f"unsupported mesh format {suffix} (supported: {', '.join(MESH_EXTS)})"
    return f"not a mesh file (supported: {', '.join(MESH_EXTS)})"


def scan_inventory(root: Path) -> tuple[list[ScanSource], list[Skipped]]:
    """The scans under `root` (as ``scans.discover_scans``) and every other entry, skipped with a reason."""
    root = Path(root)
    sources = discover_scans(root)
    used = {s.mesh for s in sources if s.folder.resolve() == root.resolve()} | \
           {s.folder for s in sources if s.folder.resolve() != root.resolve()}
    skipped = [Skipped("scan", entry.name, _skip_reason_for_scan_entry(entry))
               for entry in sorted(root.iterdir()) if entry not in used]
    return sources, skipped


def hdri_inventory(root: Path) -> tuple[list[Path], list[Skipped]]:
    """The HDRI files under `root` (recursively, sorted as ``hdri.discover_hdris``) and every other
    file, skipped: hidden ones (also hidden .exr, such as macOS's ._sky.exr) and non-HDRI files."""
    root = Path(root)
    require_folder(root, "folder of HDRIs", "--hdri")
    hdris, skipped = [], []
    files, too_deep = walk_files(root)
    skipped += [Skipped("hdri", str(folder.relative_to(root)), f"folder deeper than {MAX_DEPTH} levels: not searched")
                for folder in too_deep]
    for path in files:
        relative = path.relative_to(root)
        if any(part.startswith(".") for part in relative.parts):
            skipped.append(Skipped("hdri", str(relative), "hidden"))
        elif path.suffix.lower() in HDRI_SUFFIXES:
            hdris.append(path)
        else:
            skipped.append(Skipped("hdri", str(relative), f"not an HDRI ({', '.join(HDRI_SUFFIXES)})"))
    return hdris, skipped


def _stat(path: Path) -> tuple[int, int]:
    status = path.stat()
    return status.st_size, status.st_mtime_ns


def check_hdris(paths: list[Path], cache_file: Path | None = None, memory_budget: int | None = None) -> list[HdriCheck]:
    """Decode every HDRI once (reusing `cache_file`'s verdicts for files of the same size and
    mtime); a usable map has ``problem`` None. With ``memory_budget`` (bytes), a map whose decoding
    is estimated from its header to need more is refused without being decoded (a verdict that
    depends on the budget, so it is not cached)."""
    from dataprep.inputs.budget import check_hdri
    cached = {}
    if cache_file is not None and cache_file.is_file():
        try:
            cached = json.loads(cache_file.read_text())
        except ValueError:
            cached = {}      # a cache cut by kill -9 is rebuilt, not trusted
    checks = []
    for path in paths:
        size, mtime = _stat(path)
        old = cached.get(str(path.resolve()))
        same = bool(old) and old.get("size") == size and old.get("mtime_ns") == mtime
        if memory_budget:
            try:
                check_hdri(path, memory_budget)
            except ScanError as error:
                sha = old["sha256"] if same else file_sha256(path)
                checks.append(HdriCheck(path, size, mtime, sha, error.reason, over_budget=True))
                continue
        if same:
            checks.append(HdriCheck(path, size, mtime, old["sha256"], old["problem"]))
            continue
        try:
            check_environment(path)      # streamed: a chunk of rows in memory, not the map
            problem = None
        except ScanError as error:
            problem = error.reason
        except MemoryError:
            problem = "out of memory while decoding it (its header promised less; a corrupt file?)"
        checks.append(HdriCheck(path, size, mtime, file_sha256(path), problem))
    return checks


def write_hdri_checks(checks: list[HdriCheck], cache_file: Path) -> None:
    """Keyed by absolute path: a cache never vouches for a file it did not see."""
    write_json_atomic(cache_file, {str(c.path.resolve()): {k: v for k, v in asdict(c).items()
                                                           if k not in ("path", "over_budget")}
                                   for c in checks if not c.over_budget})


def hdri_failure(check: HdriCheck, root: Path) -> dict:
    """A refused HDRI as a manifest failure (no examples: the plan never drew it)."""
    return {"scan_id": None, "hdri": hdri_id(check.path), "path": check.key(root), "reason": check.problem,
            "examples": []}


# ----------------------------------------------------------------------- changed inputs on resume

def scan_files(source: ScanSource, scans_root: Path) -> list[Path]:
    """Every file the scan may read: its folder (recursively) or, for a mesh loose in the root,
    the mesh and the files named after it."""
    root = Path(scans_root)
    if source.folder.resolve() == root.resolve():
        return sorted(p for p in source.folder.iterdir() if p.is_file() and p.name.startswith(source.texture_prefix))
    return walk_files(source.folder)[0]


_HASHED: dict[tuple[str, int, int], str] = {}   # (path, size, mtime_ns) -> sha256, per process


def file_record(path: Path) -> dict:
    """What a shard record keeps of an input file: its checksum, and size + mtime to skip
    re-hashing unchanged files on resume. A worker hashes each HDRI once, not once per shard."""
    size, mtime = _stat(path)
    key = (str(path), size, mtime)
    if key not in _HASHED:
        _HASHED[key] = file_sha256(path)
    return {"sha256": _HASHED[key], "size": size, "mtime_ns": mtime}


def scan_file_records(source: ScanSource, scans_root: Path) -> dict[str, dict]:
    return {str(p.relative_to(scans_root)): file_record(p) for p in scan_files(source, scans_root)}


def _changed(path: Path, recorded) -> str | None:
    """Why the file at `path` is not the recorded one (None: it is)."""
    if not path.is_file():
        return "removed"
    if isinstance(recorded, str):                      # an older record: the sha256 alone
        recorded = {"sha256": recorded}
    size, mtime = _stat(path)
    if recorded.get("size") == size and recorded.get("mtime_ns") == mtime:
        return None                                    # same size and mtime: not re-hashed
    if file_sha256(path) == recorded["sha256"]:
        return None
    return "content changed" if recorded.get("size") in (None, size) else f"size {recorded['size']} -> {size}"


def changed_inputs(record: dict, sources: dict[str, ScanSource], scans_root: Path,
                   hdri_paths: dict[str, Path], hdri_root: Path | None) -> list[tuple[str, str]]:
    """(file, what changed) for every input of a finished shard that is not what it was when
    the shard was rendered: the scans' files (added, removed, changed) and the HDRIs it used."""
    changes = []
    for scan_id, files in record.get("inputs", {}).items():
        source = sources.get(scan_id)
        if source is None:
            continue                                   # a removed scan changes the plan: refused before
        now = {str(p.relative_to(scans_root)) for p in scan_files(source, scans_root)}
        changes += [(name, "added") for name in sorted(now - set(files))]
        changes += [(name, why) for name, recorded in sorted(files.items())
                    if (why := _changed(scans_root / name, recorded)) is not None]
    for hdri, recorded in record.get("hdris", {}).items():
        if hdri in hdri_paths and (why := _changed(hdri_paths[hdri], recorded)) is not None:
            changes.append((str(hdri_paths[hdri].relative_to(hdri_root)), why))
    return changes
