"""The dataset manifest: the job, every input with its checksum, every shard with its count and
sha256, failures and software versions. Built from the per-shard records only, so a full run,
a run resumed after kill -9, and merged slices all write the same manifest.
"""
from __future__ import annotations

import json
from pathlib import Path

from dataprep.format.shards import write_json_atomic

MANIFEST = "manifest.json"


def slice_manifest_name(task_index: int, num_tasks: int) -> str:
    return f"manifest.slice-{task_index:04d}-of-{num_tasks:04d}.json"


def build_manifest(header: dict, records: list[dict]) -> dict:
    """``header``: job, fingerprints, inputs, shard names, software (see execute.manifest_header)."""
    by_name = {r["shard"]: r for r in records}
    missing = [name for name in header["shard_names"] if name not in by_name]
    if missing:
        raise ValueError(f"manifest: {len(missing)} shards have no record ({', '.join(missing[:5])}...)")
    shards = [{"name": name, "count": by_name[name]["count"], "sha256": by_name[name]["sha256"],
               "bytes": by_name[name]["bytes"], "examples": by_name[name]["examples"]}
              for name in header["shard_names"]]
    scans = dict(header["inputs"]["scans"])
    for record in records:
        for scan_id, files in record["inputs"].items():
            scans[scan_id] = {**scans.get(scan_id, {}), "files": files}
    # Inputs refused before planning (HDRIs) first, then each shard's failures in shard order.
    failures = header.get("input_failures", []) + [f for name in header["shard_names"] for f in by_name[name]["failures"]]
    return {**{k: v for k, v in header.items() if k not in ("shard_names", "input_failures")},
            "inputs": {**header["inputs"], "scans": scans},
            "shards": shards, "num_examples": sum(s["count"] for s in shards),
            "failures": [{k: f[k] for k in ("scan_id", "hdri", "path", "reason", "examples") if k in f} for f in failures],
            # Notes starting "warning:" (e.g. cleaning removed many faces): rendered, but worth a look.
            "warnings": [w for name in header["shard_names"] for w in by_name[name].get("warnings", [])]}


def write_manifest(out: Path, manifest: dict, name: str = MANIFEST) -> Path:
    path = Path(out) / name
    write_json_atomic(path, manifest)
    return path


def merge_slice_manifests(out: Path) -> Path:
    """Join the slice manifests of a batch-array job into manifest.json (all slices must be done)."""
    out = Path(out)
    slices = sorted(out.glob("manifest.slice-*-of-*.json"))
    if not slices:
        raise ValueError(f"{out}: no slice manifests (manifest.slice-*-of-*.json)")
    loaded = [json.loads(p.read_text()) for p in slices]
    header = loaded[0]["header"]
    for path, data in zip(slices, loaded):
        if data["header"]["plan_fingerprint"] != header["plan_fingerprint"]:
            raise ValueError(f"{path}: belongs to another plan ({data['header']['plan_fingerprint'][:12]} vs "
                             f"{header['plan_fingerprint'][:12]})")
    num_tasks = loaded[0]["slice"]["num_tasks"]
    present = {data["slice"]["task_index"] for data in loaded}
    if present != set(range(num_tasks)):
        raise ValueError(f"{out}: slices {sorted(set(range(num_tasks)) - present)} of {num_tasks} are missing")
    records = [r for data in loaded for r in data["records"]]
    return write_manifest(out, build_manifest(header, records))
