"""Deterministic planning: which examples exist, what each one's camera and lighting are, and
which shard holds it. A pure function of the job spec and the sorted input lists: never of the
worker count, the order of execution, the time or a restart.

The job's global example order: scans sorted by id, each scan's views in order; example number g
(from 0) in that order is view g mod V of scan g // V. ``hdri = "cycle"`` gives example g the HDRI
number g mod M (HDRIs sorted by id), so every usable HDRI is drawn floor(E / M) or ceil(E / M)
times (the view index would give every scan the same few HDRIs: docs/jobs.md, "Per-example values").
"""
from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dataprep.inputs.hdri import hdri_id
from dataprep.jobs.spec import JobSpec
from dataprep.inputs.scans import ScanSource
from dataprep.format.shards import shard_name


def example_seed(job_seed: int, scan_id: str, view_index: int) -> int:
    """A 63-bit seed from (job seed, scan id, view index) alone (sha256, stable across platforms)."""
    digest = hashlib.sha256(f"{job_seed}/{scan_id}/{view_index}".encode()).digest()
    return int.from_bytes(digest[:8], "little") >> 1


def example_key(scan_id: str, view_index: int) -> str:
    return f"{scan_id}_v{view_index:03d}"


@dataclass(frozen=True)
class ExampleTask:
    """Everything that varies per example; drawn from the example's own seed."""

    key: str
    scan_id: str
    view_index: int
    seed: int               # numpy seed of this example; Mitsuba gets seed mod 2^32
    yaw_deg: float
    pitch_deg: float
    roll_deg: float
    fov_deg: float          # perspective; orthographic framing ignores it
    hdri_id: str | None     # None: no HDRI folder given (uniform white environment)
    rotation_deg: float
    ev: float


@dataclass(frozen=True)
class ShardTask:
    index: int
    name: str
    scan_ids: tuple[str, ...]
    examples: tuple[ExampleTask, ...]


@dataclass(frozen=True)
class Plan:
    job: JobSpec
    scans: tuple[ScanSource, ...]
    hdris: tuple[Path, ...]
    shards: tuple[ShardTask, ...]

    @property
    def num_examples(self) -> int:
        return sum(len(s.examples) for s in self.shards)

    @functools.cached_property
    def fingerprint_value(self) -> str:
        return self._fingerprint()

    def fingerprint(self) -> str:
        """sha256 of the job and every planned example: equal plans give equal datasets."""
        return self.fingerprint_value

    def _fingerprint(self) -> str:
        # The sha256 of json.dumps({"cycle"?, "hdris", "job", "shards"}, sort_keys=True), fed one
        # shard at a time (the same bytes as one dumps of the whole payload, which at 448k examples
        # took 38 s, mostly in dataclasses.asdict, and a 0.2 GB string).
        digest = hashlib.sha256()
        head = {"job": self.job.fingerprint(), "hdris": [hdri_id(p) for p in self.hdris]}
        if self.job.lighting.hdri == "cycle":   # the rule changed (module docstring): no old plan matches
            head["cycle"] = "global example order"
        digest.update(json.dumps(head, sort_keys=True)[:-1].encode())
        digest.update(b', "shards": [')
        names = [f.name for f in dataclasses.fields(ExampleTask)]
        for i, shard in enumerate(self.shards):
            examples = [{name: getattr(e, name) for name in names} for e in shard.examples]
            digest.update(((", " if i else "") + json.dumps([shard.name, examples], sort_keys=True)).encode())
        digest.update(b"]}")
        return digest.hexdigest()

    def slice(self, task_index: int, num_tasks: int) -> tuple[ShardTask, ...]:
        """The shards of one slice of a batch array: shard i belongs to slice i mod num_tasks."""
        if not 0 <= task_index < num_tasks:
            raise ValueError(f"task index {task_index} is not in [0, {num_tasks})")
        return tuple(s for s in self.shards if s.index % num_tasks == task_index)


def plan_example(job: JobSpec, scan_id: str, view_index: int, hdri_ids: list[str], example_index: int) -> ExampleTask:
    """Example `view_index` of scan `scan_id`, number `example_index` in the job's global order."""
    seed = example_seed(job.seed, scan_id, view_index)
    # Seven uniform numbers in [0, 1), drawn in one call (seven rng.uniform calls cost 70 us per
    # example: 31 s of a 448k-example plan). low + (high - low) * u is exactly what
    # Generator.uniform(low, high) computes from the same double, so the values are unchanged.
    u = np.random.default_rng(seed).random(7).tolist()
    cam, light = job.camera, job.lighting

    def uniform(k: int, low: float, high: float) -> float:
        return low + (high - low) * u[k]

    # Every value has its own draw, used or not (a zero-width uniform still consumes its draw), so
    # that changing one option does not reshuffle the others.
    yaw = cam.yaw_span_deg * view_index / cam.views_per_scan + uniform(0, -cam.yaw_jitter_deg, cam.yaw_jitter_deg)
    pitch = cam.pitch_deg + uniform(1, -cam.pitch_jitter_deg, cam.pitch_jitter_deg)
    roll = uniform(2, -cam.roll_jitter_deg, cam.roll_jitter_deg) + 0.0
    fov = uniform(3, *cam.fov_deg)
    # One draw whatever the number of HDRIs (rng.integers(1) would consume none).
    pick = min(int(u[4] * len(hdri_ids)), max(0, len(hdri_ids) - 1))
    rotation = uniform(5, 0.0, 360.0)
    ev = light.ev + uniform(6, -light.ev_jitter, light.ev_jitter)
    if light.rotation == "fixed":
        rotation = light.rotation_deg
    hdri = None
    if hdri_ids:
        hdri = hdri_ids[pick] if light.hdri == "random" else hdri_ids[example_index % len(hdri_ids)]
    return ExampleTask(example_key(scan_id, view_index), scan_id, view_index, seed, yaw % 360.0, pitch, roll,
                       fov, hdri, rotation, ev)


def make_plan(job: JobSpec, scans: list[ScanSource], hdris: list[Path]) -> Plan:
    scans = sorted(scans, key=lambda s: s.scan_id)
    hdris = sorted(hdris, key=hdri_id)
    ids = [hdri_id(p) for p in hdris]
    if len(set(ids)) != len(ids):
        raise ValueError(f"two HDRIs share an id: {sorted(i for i in ids if ids.count(i) > 1)}")
    per_shard, views = job.scans_per_shard, job.camera.views_per_scan
    shards = []
    for index, start in enumerate(range(0, len(scans), per_shard)):
        group = scans[start:start + per_shard]
        examples = tuple(plan_example(job, s.scan_id, k, ids, (start + i) * views + k)
                         for i, s in enumerate(group) for k in range(views))
        shards.append(ShardTask(index, shard_name(index), tuple(s.scan_id for s in group), examples))
    return Plan(job, tuple(scans), tuple(hdris), tuple(shards))
