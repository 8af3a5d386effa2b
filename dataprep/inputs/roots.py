"""Several scan folders (and HDRI folders) in one job: `dataprep render --scans A --scans B`.

One folder is the job as it always was. With several, every path a record or the manifest writes
is relative to their common parent folder (so `A/ann/ann.obj` and `B/ann/ann.obj` stay apart), and
each scan's id is its folder's id prefixed with its collection's folder name (`A_ann`, `B_ann`):
ids that are unique and that do not change when another collection is added. With ``bare_ids``
the ids stay as each folder gives them, and an id found in two folders is refused, naming both.
HDRI ids are their file stems in every case; two maps with one stem are refused, naming both.
"""
from __future__ import annotations

import dataclasses
import os
from pathlib import Path

from dataprep.inputs.inventory import Skipped, hdri_inventory, scan_inventory
from dataprep.inputs.hdri import hdri_id
from dataprep.inputs.scan import ScanError
from dataprep.inputs.scans import ScanSource, scan_id_for


def as_roots(roots: Path | str | list | tuple | None) -> list[Path]:
    """One folder or several -> their resolved paths, none inside another (whether each is a
    folder is for the inventory to say, with the hint for what was given instead)."""
    if roots is None:
        return []
    roots = [Path(r).resolve() for r in (roots if isinstance(roots, (list, tuple)) else [roots])]
    for a in roots:
        for b in roots:
            if a != b and b.is_relative_to(a):
                raise ScanError(b, f"lies inside {a}, also given: give each folder once")
    if len(set(roots)) != len(roots):
        raise ScanError(roots[0], "given twice")
    return roots


def common_root(roots: list[Path]) -> Path:
    """The folder the paths of records and of the manifest are relative to."""
    return roots[0] if len(roots) == 1 else Path(os.path.commonpath(roots))


def scans_in_roots(roots: list[Path], bare_ids: bool = False) -> tuple[list[ScanSource], list[Skipped]]:
    """scan_inventory over every root: the sources (ids as the module docstring says) and the
    skipped entries (paths relative to the common root)."""
    if len(roots) == 1:
        return scan_inventory(roots[0])
    if not bare_ids:
        names = {}
        for root in roots:
            other = names.setdefault(scan_id_for(root.name), root)
            if other != root:
                raise ScanError(root, f"has the same folder name as {other}: the scan ids would clash; rename "
                                      "one, or keep each folder's own ids with --bare-ids")
    common, sources, skipped, seen = common_root(roots), [], [], {}
    for root in roots:
        found, passed = scan_inventory(root)
        prefix = "" if bare_ids else scan_id_for(root.name) + "_"
        for source in found:
            source = dataclasses.replace(source, scan_id=prefix + source.scan_id)
            if source.scan_id in seen:
                raise ScanError(source.folder, f"scan id {source.scan_id!r} is also the id of {seen[source.scan_id]}: "
                                               "rename one, or drop --bare-ids to prefix ids with their folder's name")
            seen[source.scan_id] = source.folder if source.folder != root else source.mesh
            sources.append(source)
        skipped += [dataclasses.replace(s, path=str((root / s.path).relative_to(common))) for s in passed]
    return sorted(sources, key=lambda s: (s.scan_id, str(s.mesh))), skipped


def hdris_in_roots(roots: list[Path]) -> tuple[list[Path], list[Skipped]]:
    """hdri_inventory over every root; a stem found twice is refused naming both files."""
    if len(roots) == 1:
        return hdri_inventory(roots[0])
    common, found, skipped, seen = common_root(roots), [], [], {}
    for root in roots:
        maps, passed = hdri_inventory(root)
        for path in maps:
            other = seen.setdefault(hdri_id(path), path)
            if other != path:
                raise ScanError(path, f"has the HDRI id {hdri_id(path)!r} of {other}: rename one")
        found += maps
        skipped += [dataclasses.replace(s, path=str((root / s.path).relative_to(common))) for s in passed]
    return sorted(found, key=hdri_id), skipped
