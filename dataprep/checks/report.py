"""One self-contained HTML page about a rendered dataset: what to check before training on it.

    dataprep report out/render --out report.html [--max-decoded 2000] [--thumbnails 24]

The page reads ``DIR/manifest.json`` for the inputs (used, failed, skipped, with reasons), the
shards and the software, and every example's JSON for the camera and lighting histograms, the
examples per scan and the HDRI usage. JSON members are small, and the tar reader seeks over
every other member, so this pass stays cheap on 450K examples. The EXRs, for the mask coverage
and depth histograms and the thumbnails, are decoded for at most ``max_decoded`` examples
spread evenly over the dataset's keys (:func:`evenly_spaced`); the page says how many.

Images are PNGs embedded as ``data:`` URIs and the page has no script and no external file, so
it opens anywhere, offline, and can be mailed as one file. Nothing here checks the data against
the format: that is ``dataprep verify``; unreadable shards are listed, not fatal.
"""
from __future__ import annotations

import base64
import html
import io
import json
import tarfile
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

from dataprep.format.colour import linear_to_srgb
from dataprep.format.exr import decode_example
from dataprep.format.manifest import MANIFEST
from dataprep.format.preview import to_uint8
from dataprep.format.sizes import format_bytes

THUMBNAIL_MAX = 256    # pixels: larger thumbnails are reduced by an integer factor to at most this
THUMBNAIL_SHOWN = 128  # pixels: width of a thumbnail on the page (small ones are enlarged, pixelated)
VIEW_FIELDS = (        # (ExampleTask field in the example JSON's "view", histogram title)
    ("yaw_deg", "yaw (deg)"), ("pitch_deg", "pitch (deg)"), ("roll_deg", "roll (deg)"),
    ("fov_deg", "horizontal fov (deg)"), ("ev", "exposure (EV)"), ("rotation_deg", "HDRI rotation (deg)"))
SECTIONS = ("Summary", "Inputs", "Examples per scan", "Shards", "Cameras and lighting", "HDRI usage",
            "Masks and depth", "Thumbnails", "Software", "Job")


@dataclass
class DatasetStats:
    """What the report shows, gathered from the manifest and the shards."""

    manifest: dict
    max_decoded: int                                               # the bound asked for
    views: dict[str, list[float]] = field(default_factory=dict)   # VIEW_FIELDS key -> one value per example
    per_scan: Counter = field(default_factory=Counter)             # scan id -> examples read
    hdri_use: Counter = field(default_factory=Counter)             # HDRI id (None: uniform white) -> examples
    software: Counter = field(default_factory=Counter)             # the examples' software, as JSON -> examples
    examples: int = 0                                              # example JSONs read
    decoded: list[dict] = field(default_factory=list)              # key, coverage, near_m, far_m per decoded EXR
    thumbnails: list[tuple[str, bytes]] = field(default_factory=list)  # (key, PNG)
    problems: list[str] = field(default_factory=list)              # what could not be read
    seconds_json: float = 0.0
    seconds_exr: float = 0.0


def evenly_spaced(items: list, count: int) -> list:
    """``count`` items at evenly spaced positions, first and last included (all if fewer)."""
    if count >= len(items):
        return list(items)
    if count <= 0:
        return []
    return [items[i] for i in sorted(set(np.linspace(0, len(items) - 1, count).round().astype(int)))]


def _scan_id(key: str) -> str:
    return key.rsplit("_v", 1)[0]


def _decoded_stats(key: str, planar: dict[str, np.ndarray]) -> dict:
    """Mask coverage and depth range of one example's layers, as decode_example(planar=True) gives them."""
    mask = planar["mask"][0] > 0
    if not mask.any():
        return {"key": key, "coverage": 0.0, "near_m": None, "far_m": None}
    return {"key": key, "coverage": float(mask.mean()), "near_m": float(planar["depth_front"][0][mask].min()),
            "far_m": float(planar["depth_back"][0][mask].max())}


def thumbnail_png(planar: dict[str, np.ndarray]) -> bytes:
    """The shaded RGB as dataprep.format.preview draws it (sRGB, exposure 1, clipped), at most THUMBNAIL_MAX wide."""
    rgb = np.moveaxis(planar["rgb"][:3].astype(np.float32), 0, -1)
    image = Image.fromarray(to_uint8(linear_to_srgb(rgb)))
    factor = -(-max(image.size) // THUMBNAIL_MAX)
    if factor > 1:
        image = image.reduce(factor)
    buffer = io.BytesIO()
    image.save(buffer, format="PNG", optimize=True)
    return buffer.getvalue()


def gather(out: Path, max_decoded: int = 2000, thumbnails: int = 24) -> DatasetStats:
    """Read ``out/manifest.json``, every listed shard's example JSONs, and the EXRs of at most
    ``max_decoded`` examples (evenly spaced over all keys; the thumbnails are evenly spaced among
    those). ValueError when the manifest is missing or not JSON."""
    out = Path(out)
    if not out.is_dir():
        raise ValueError(f"{out}: not a folder")
    try:
        manifest = json.loads((out / MANIFEST).read_text())
    except FileNotFoundError:
        hint = " (slices not merged yet: run dataprep merge-manifests first)" if any(out.glob("manifest.slice-*")) else ""
        raise ValueError(f"{out / MANIFEST}: missing{hint}") from None
    except (OSError, ValueError) as error:
        raise ValueError(f"{out / MANIFEST}: not readable JSON ({error})") from error
    stats = DatasetStats(manifest, max_decoded, views={name: [] for name, _ in VIEW_FIELDS})
    keys = [key for shard in manifest.get("shards", []) for key in shard.get("examples", [])]
    sample = set(evenly_spaced(keys, max_decoded))
    shown = set(evenly_spaced([k for k in keys if k in sample], thumbnails))
    for shard in manifest.get("shards", []):
        path = out / shard["name"]
        if not path.is_file():
            stats.problems.append(f"{shard['name']}: listed in the manifest but missing (not read)")
            continue
        key = None
        try:
            with tarfile.open(path, mode="r:") as tar:
                for info in tar:          # seeks over the members it does not read
                    key, _, ext = info.name.partition(".")
                    if ext == "json" or (ext == "exr" and key in sample):
                        _add_member(stats, f"{shard['name']}: {info.name}", key, ext,
                                    tar.extractfile(info).read(), key in shown)
        except (OSError, tarfile.TarError, EOFError) as error:
            where = f"after key {key!r}" if key else "at its start"
            stats.problems.append(f"{shard['name']}: unreadable tar {where}, the rest of it not read "
                                  f"({type(error).__name__}: {error})")
    return stats


def _add_member(stats: DatasetStats, where: str, key: str, ext: str, data: bytes, thumbnail: bool) -> None:
    """Count one example's JSON, or decode its EXR; a member that does not decode is a problem line."""
    start = time.perf_counter()
    try:
        if ext == "json":
            _add_json(stats, key, json.loads(data))
        else:
            # Planar: the stored channels without interleaving (2.7x faster at 512 px).
            layers = decode_example(data, where, planar=True)
            stats.decoded.append(_decoded_stats(key, layers))
            if thumbnail:
                stats.thumbnails.append((key, thumbnail_png(layers)))
    except (ValueError, KeyError, IndexError, AttributeError) as error:   # ExrError and JSON errors are ValueErrors
        stats.problems.append(f"{where}: not readable ({type(error).__name__}: {error})")
    if ext == "json":
        stats.seconds_json += time.perf_counter() - start
    else:
        stats.seconds_exr += time.perf_counter() - start


def _add_json(stats: DatasetStats, key: str, meta: dict) -> None:
    view = meta.get("view", {})
    stats.examples += 1
    for name, _ in VIEW_FIELDS:
        if isinstance(view.get(name), (int, float)):
            stats.views[name].append(float(view[name]))
    stats.per_scan[view.get("scan_id", _scan_id(key))] += 1
    stats.hdri_use[view.get("hdri_id")] += 1
    stats.software[json.dumps(meta.get("software", {}), sort_keys=True)] += 1


# ------------------------------------------------------------------------------------------ page

CSS = """
body { font: 14px/1.4 system-ui, sans-serif; margin: 2em auto; max-width: 1200px; padding: 0 1em; color: #222; }
h1 { font-size: 1.6em; } h2 { border-bottom: 1px solid #ccc; margin-top: 2em; }
table { border-collapse: collapse; margin: 0.5em 0; } td, th { border: 1px solid #ddd; padding: 2px 8px; text-align: left; }
td.n { text-align: right; font-variant-numeric: tabular-nums; } th { background: #f3f3f3; }
.bad { color: #b00; } .warn { color: #a60; } .ok { color: #070; }
.grid { display: flex; flex-wrap: wrap; gap: 8px; }
figure { margin: 0; width: %dpx; font-size: 11px; overflow-wrap: anywhere; }
figure img { width: %dpx; image-rendering: pixelated; background: #000; }
""" % (THUMBNAIL_SHOWN, THUMBNAIL_SHOWN)


def _e(value) -> str:
    return html.escape(str(value))


def _table(name: str, headers: list[str], rows: list[list], numeric: set[int] = frozenset()) -> str:
    """Table ``id=name`` (no header row when ``headers`` is empty), or a paragraph "none";
    ``numeric``: the right-aligned columns. Never in a scrolling box: the page shows all of it,
    in a browser and in a full-page screenshot or print."""
    if not rows:
        return f"<p id={name}>none</p>"
    head = "<thead><tr>" + "".join(f"<th>{_e(h)}</th>" for h in headers) + "</tr></thead>" if headers else ""
    body = "".join("<tr>" + "".join(f"<td class=n>{_e(v)}</td>" if i in numeric else f"<td>{_e(v)}</td>"
                                    for i, v in enumerate(row)) + "</tr>" for row in rows)
    return f"<table id={name}>{head}<tbody>{body}</tbody></table>"


def _heading(title: str) -> str:
    assert title in SECTIONS, title
    return f'<h2 id="{title.lower().replace(" ", "-")}">{_e(title)}</h2>'


def _img(png: bytes, alt: str) -> str:
    return f'<img alt="{_e(alt)}" src="data:image/png;base64,{base64.b64encode(png).decode()}">'


def _histograms(series: list[tuple[str, list[float]]], columns: int = 3) -> bytes:
    """One PNG of small histograms, one per (title, values); an empty series says so."""
    from matplotlib.figure import Figure

    rows = -(-len(series) // columns)
    figure = Figure(figsize=(4 * columns, 2.6 * rows), dpi=90)
    figure.subplots_adjust(left=0.06, right=0.98, bottom=0.12 / rows, top=1 - 0.12 / rows, wspace=0.25, hspace=0.5)
    for k, (title, values) in enumerate(series):
        axes = figure.add_subplot(rows, columns, k + 1)
        values = np.asarray(values, float)
        if len(values):
            span = np.ptp(values)
            axes.hist(values, bins=min(40, max(1, len(np.unique(values)))) if span > 0 else 1,
                      range=None if span > 0 else (values[0] - 0.5, values[0] + 0.5), color="#4878a8")
            axes.set_title(f"{title}: {values.min():.4g} to {values.max():.4g} (n = {len(values)})", fontsize=9)
        else:
            axes.set_title(f"{title}: no values", fontsize=9)
        axes.ticklabel_format(axis="x", style="plain", useOffset=False)
        axes.tick_params(labelsize=8)
        axes.set_ylabel("examples", fontsize=8)
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png")
    return buffer.getvalue()


def _failure_rows(manifest: dict) -> list[list]:
    rows = []
    for f in manifest.get("failures", []):
        kind, name = ("hdri", f.get("hdri")) if f.get("scan_id") is None and f.get("hdri") else ("scan", f.get("scan_id"))
        rows.append([kind, name, f.get("path", ""), f.get("reason", ""), len(f.get("examples", []))])
    return rows


def render_html(stats: DatasetStats, title: str, seconds: float) -> str:
    """The page: one section per SECTIONS entry, in that order; ``seconds``: time spent reading."""
    m = stats.manifest
    inputs = m.get("inputs", {})
    failures = _failure_rows(m)
    skipped = inputs.get("skipped", [])
    warnings = m.get("warnings", [])
    failed_scans = {r[1] for r in failures if r[0] == "scan"}
    failed_hdris = {r[1] for r in failures if r[0] == "hdri"}
    scans, hdris = inputs.get("scans", {}), inputs.get("hdris", {})
    views_per_scan = m.get("job", {}).get("camera", {}).get("views_per_scan")
    shards = m.get("shards", [])
    n = m.get("num_examples", sum(s.get("count", 0) for s in shards))
    usable = [d for d in stats.decoded if d["near_m"] is not None]
    empty = [d["key"] for d in stats.decoded if d["near_m"] is None]
    scan_skipped = sum(1 for s in skipped if s.get("kind") == "scan")
    hdri_skipped = sum(1 for s in skipped if s.get("kind") == "hdri")
    parts = [f"<!DOCTYPE html><html lang=en><head><meta charset=utf-8><title>{_e(title)}</title>",
             '<link rel="icon" href="data:,">', f"<style>{CSS}</style></head><body>",
             f"<h1>Dataset report: {_e(title)}</h1>"]

    parts.append(_heading("Summary"))
    summary = [
        ["examples (manifest)", n], ["examples read (JSON)", stats.examples],
        ["examples decoded (EXR)", f"{len(stats.decoded)} of {stats.examples}"],
        ["shards", len(shards)], ["size", format_bytes(sum(s.get("bytes", 0) for s in shards))],
        ["scans used / failed / skipped", f"{len(set(scans) - failed_scans)} / {len(failed_scans)} / {scan_skipped}"],
        ["HDRIs used / failed / skipped", f"{len(set(hdris) - failed_hdris)} / {len(failed_hdris)} / {hdri_skipped}"],
        ["warnings", len(warnings)], ["job fingerprint", m.get("job_fingerprint", "?")[:12]],
        ["plan fingerprint", m.get("plan_fingerprint", "?")[:12]],
        ["reading time", f"{seconds:.1f} s (of which JSON parsing {stats.seconds_json:.1f} s, "
                         f"EXR decoding {stats.seconds_exr:.1f} s)"]]
    parts.append(_table("summary-table", [], summary))
    if stats.problems:
        parts.append("<p class=bad>Could not read (run <code>dataprep verify</code>):</p><ul>"
                     + "".join(f"<li class=bad>{_e(p)}</li>" for p in stats.problems) + "</ul>")

    parts.append(_heading("Inputs"))
    scan_folders = inputs.get("scans_roots") or [inputs.get("scans_root")]
    hdri_folders = inputs.get("hdri_roots") or [inputs.get("hdri_root") or "none (uniform white environment)"]
    parts.append("<p>scans from " + ", ".join(f"<code>{_e(f)}</code>" for f in scan_folders) + "; HDRIs from "
                 + ", ".join(f"<code>{_e(f)}</code>" for f in hdri_folders) + "</p>")
    parts.append("<h3>Failed</h3>" + _table("failed", ["kind", "id", "path", "reason", "examples missing"], failures, {4}))
    parts.append("<h3>Skipped</h3>" + _table("skipped", ["kind", "path", "reason"],
                                             [[s.get("kind"), s.get("path"), s.get("reason")] for s in skipped]))
    parts.append("<h3>Warnings</h3>" + _table("warnings", ["scan", "path", "warning"],
                                              [[w.get("scan_id"), w.get("path"), w.get("warning")] for w in warnings]))

    parts.append(_heading("Examples per scan"))
    reasons = {r[1]: r[3] for r in failures if r[0] == "scan"}
    warned = Counter(w.get("scan_id") for w in warnings)
    scan_rows = []
    for scan_id in sorted(set(scans) | set(stats.per_scan)):
        got = stats.per_scan.get(scan_id, 0)
        status = (f"failed: {reasons[scan_id]}" if scan_id in reasons else
                  f"{warned[scan_id]} warnings" if warned[scan_id] else
                  "ok" if views_per_scan is None or got == views_per_scan else f"expected {views_per_scan}")
        scan_rows.append([scan_id, (scans.get(scan_id) or {}).get("mesh", ""), got, status])
    parts.append(f"<p>{len(scan_rows)} scans, {views_per_scan} views each planned.</p>")
    parts.append(_table("scans", ["scan", "mesh", "examples", "status"], scan_rows, {2}))

    parts.append(_heading("Shards"))
    sizes = [s.get("bytes", 0) / 2 ** 20 for s in shards]
    used_rows = [row for row in scan_rows if row[0] not in reasons]
    parts.append(_img(_histograms([(f"examples per used scan ({len(scan_rows) - len(used_rows)} failed: see Inputs)",
                                    [row[2] for row in used_rows]),
                                   ("shard size (MiB)", sizes),
                                   ("examples per shard", [s.get("count", 0) for s in shards])]), "shard sizes"))
    parts.append(_table("shard-table", ["shard", "examples", "size", "sha256"],
                        [[s["name"], s.get("count"), format_bytes(s.get("bytes", 0)), s.get("sha256", "")[:12]]
                         for s in shards], {1, 2}))

    parts.append(_heading("Cameras and lighting"))
    parts.append(f"<p>The planned view of every example read ({stats.examples}; the JSON <code>view</code>).</p>")
    parts.append(_img(_histograms([(t, stats.views[name]) for name, t in VIEW_FIELDS]), "camera and lighting"))

    parts.append(_heading("HDRI usage"))
    hdri_rows = [[h if h is not None else "(uniform white)", (hdris.get(h) or {}).get("file", ""), c]
                 for h, c in stats.hdri_use.most_common()]
    hdri_rows += [[h, v.get("file", ""), 0] for h, v in sorted(hdris.items()) if h not in stats.hdri_use]
    parts.append(_table("hdris", ["HDRI", "file", "examples"], hdri_rows, {2}))

    parts.append(_heading("Masks and depth"))
    parts.append(f"<p>Decoded {len(stats.decoded)} of {stats.examples} examples' EXRs (at most "
                 f"{stats.max_decoded}, evenly spaced over all keys in shard order).</p>")
    if empty:
        parts.append(f"<p class=bad>{len(empty)} decoded examples have an empty mask: "
                     f"{_e(', '.join(empty[:20]))}{' ...' if len(empty) > 20 else ''}</p>")
    parts.append(_img(_histograms([("mask coverage (fraction of pixels)", [d["coverage"] for d in stats.decoded]),
                                   ("nearest front depth (m)", [d["near_m"] for d in usable]),
                                   ("farthest back depth (m)", [d["far_m"] for d in usable])]), "masks and depth"))

    parts.append(_heading("Thumbnails"))
    parts.append(f"<p>{len(stats.thumbnails)} examples' shaded RGB (sRGB, exposure 1, as "
                 "<code>dataprep preview</code>), evenly spaced among the decoded ones.</p><div class=grid>")
    parts += [f"<figure>{_img(png, key)}<figcaption>{_e(key)}</figcaption></figure>" for key, png in stats.thumbnails]
    parts.append("</div>")

    parts.append(_heading("Software"))
    parts.append(_table("versions", ["package", "version"], [[k, v] for k, v in sorted(m.get("software", {}).items())]))
    if len(stats.software) > 1:
        parts.append(f"<p class=warn>The examples were rendered with {len(stats.software)} different software sets:</p>"
                     + _table("software-sets", ["software", "examples"], [[k, c] for k, c in stats.software.most_common()], {1}))
    elif stats.software:
        same = json.loads(next(iter(stats.software))) == m.get("software")
        parts.append(f"<p class={'ok' if same else 'warn'}>Every example read names "
                     f"{'the same versions' if same else 'one set of versions, not the manifest one'}.</p>")

    parts.append(_heading("Job"))
    job = m.get("job", {})
    parts.append(_table("job-table", ["section", "field", "value"],
                        [[section, k, json.dumps(v)] for section, fields in sorted(job.items()) if isinstance(fields, dict)
                         for k, v in sorted(fields.items())] +
                        [["", k, json.dumps(v)] for k, v in sorted(job.items()) if not isinstance(v, dict)]))
    parts.append("</body></html>")
    return "\n".join(parts)


def write_report(out: Path, html_path: Path, max_decoded: int = 2000, thumbnails: int = 24) -> DatasetStats:
    """Write the report of dataset folder ``out`` to ``html_path``; returns what it gathered."""
    start = time.perf_counter()
    stats = gather(out, max_decoded, thumbnails)
    page = render_html(stats, str(out), time.perf_counter() - start)
    html_path = Path(html_path)
    html_path.parent.mkdir(parents=True, exist_ok=True)
    html_path.write_text(page, encoding="utf-8")
    return stats
