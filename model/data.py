"""Streaming reader of dataprep shards for training: decoded, normalised, point-subsampled tensors.

Reads the tar shards of docs/shards.md through :mod:`dataprep.format.shards` (numpy + OpenEXR only, never
mitsuba) and turns each example into the model's tensors with :mod:`model.normalise` (the one
normalisation; nothing here re-implements it). One example becomes a dict:

==================  ===========  =============================================================
key                 shape        content
==================  ===========  =============================================================
``x0``              (14, H, W)   observation set A^F A^B N^F N^B D^F D^B, ``normalise_x0`` with
                                 z_ref below and the config's depth_scale_m; BACKGROUND (0)
                                 where ``mask`` is 0
``mask``            (1, H, W)    {0, 1}, the pixel-centre mask shared by all geometry maps
``image``           (3, H, W)    ``tone_map(rgb[..., :3])`` of the premultiplied radiance, then
                                 -1 wherever ``mask`` is 0 (as ``photo_to_condition`` masks a photo)
``K``               (3, 3)       camera intrinsics from the metadata (pixels)
``z_ref``           ()           ``reference_depth(cam_to_world)``: camera z of the scan centre, m
``surface_xyz``     (S, 3)       S = surface_points on-surface samples, camera frame, metres
``surface_normal``  (S, 3)       unit outward normals there, camera frame
``surface_albedo``  (S, 3)       linear albedo in [0, 1] as stored
``near_xyz``        (Nn, 3)      Nn = near_points near-surface / uniform samples, camera frame, m
``near_inside``     (Nn,)        float32 {0, 1}
``near_albedo``     (Nn, 3)      linear albedo in [0, 1] as stored
``skipped``         ()           int64: corrupt items this stream skipped since its previous example
                                 (always 0 unless ``skip_corrupt``); summing it over a run counts them
``key``             str          the example key
==================  ===========  =============================================================

Point subsampling: without replacement when the example stores at least as many points as asked,
with replacement otherwise; 0 keeps every stored point in stored order. The generator of one
example is seeded from (seed, epoch, key) only (plus the visit count in ``resample`` mode), never
from the worker or rank, so an example gets the same points whatever the DataLoader layout.

Splitting. The streams are the (rank, worker) pairs, stream = rank * num_workers + worker out of
total = world_size * num_workers. With at least as many shards as streams, shard i (in the given
order) belongs to stream i mod total: shard-level split, each stream reads only its shards, and
the ranks see disjoint shard sets that together cover all shards (their example counts differ
when shards differ in size; use ``resample`` for equal-length streams). With fewer shards than
streams the split falls back to examples: every stream reads every shard in the same
(seed, epoch)-shuffled order and keeps the examples whose running index is = stream mod total, so
each example still goes to exactly one stream and counts differ by at most one (each stream reads
all the bytes but decodes only its own examples). ``resample=True`` is an endless stream: each
stream draws shards uniformly with replacement from all shards with its own generator
(seed, epoch, stream), so uneven shards and many ranks need no bookkeeping.

Order within a stream: shards shuffled per epoch (seed, epoch, stream), then a streaming shuffle
buffer of ``shuffle_buffer`` examples (0 = file order) that holds the undecoded members, so its
memory is that of the compressed bytes. Everything is deterministic given seed, epoch, rank,
world size and num_workers; the multiset of examples and each example's tensors depend on seed and
epoch only. Call ``set_epoch(e)`` before each ``iter(loader)`` (worker processes copy the dataset
when an iterator starts, so ``persistent_workers`` must stay off).

Errors. An example whose size is not ``resolution`` raises :class:`ResolutionError` naming the
shard, key and both sizes (never resized, never skipped). A corrupt example or shard raises
:class:`CorruptExampleError` naming the shard and the key, with the reason: anything the bounded
readers of :mod:`dataprep.format.shards` refuse (member and npz sizes, JSON depth, EXR data windows), a
camera that ``shards.camera_problems`` refuses (NaN or inf in ``K`` or ``cam_to_world``, a
non-rigid ``cam_to_world``, non-positive focal lengths), NaN or inf in a layer the loader reads
(rgb, mask, the observation layers) or in the points it keeps (docs/format.md allows neither,
background pixels included), or any other exception while decoding (the type is in the
message). With ``skip_corrupt`` it is logged (warning, logger ``model.data``), counted and
skipped; a MemoryError is never skipped (the readers are bounded, so it is the machine's, not
the example's). The count reaches the trainer as the ``skipped`` field of the stream's next
example (so summing the field over a run counts every skip except those after a stream's last
example, which only the warning reports) and as ``dataset.skipped`` when num_workers is 0. A
truncated tar ends that shard after its last complete example. A tar cut exactly at a member header boundary reads as a shorter shard:
only ``dataprep verify`` (manifest counts and sha256) can tell.
"""
from __future__ import annotations

import glob as globlib
import hashlib
import logging
import re
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset, default_collate, get_worker_info

from dataprep.format.schema import OBSERVATION_LAYERS
from dataprep.format.shards import ShardError, camera_problems, decode_members, iter_members

from . import normalise

log = logging.getLogger(__name__)

TENSOR_KEYS = ("x0", "mask", "image", "K", "z_ref", "surface_xyz", "surface_normal", "surface_albedo",
               "near_xyz", "near_inside", "near_albedo", "skipped")
_SURFACE = ("surface_xyz", "surface_normal", "surface_albedo")
_NEAR = ("near_xyz", "near_inside", "near_albedo")


class ResolutionError(ValueError):
    """An example whose image size differs from the configured resolution."""


class CorruptExampleError(ValueError):
    """An example (or the rest of a shard) that cannot be read; names the shard and the key."""

    def __init__(self, shard, key, reason: str):
        self.shard, self.key = Path(shard), key
        super().__init__(f"{shard}: example {key!r}: {reason}")


# ------------------------------------------------------------------------------------ shard specs

_BRACE = re.compile(r"\{([^{}]*)\}")
_RANGE = re.compile(r"^(-?\d+)\.\.(-?\d+)$")


def brace_expand(pattern: str) -> list[str]:
    """Shell-style braces: ``{000000..000003}`` (zero padding kept), ``{a,b}``, nested, in order."""
    match = _BRACE.search(pattern)
    if match is None:
        return [pattern]
    body, head, tail = match.group(1), pattern[:match.start()], pattern[match.end():]
    numeric = _RANGE.match(body)
    if numeric:
        a, b = numeric.groups()
        width = len(a) if a.lstrip("-").startswith("0") or len(a) == len(b) else 0
        step = 1 if int(b) >= int(a) else -1
        options = [str(i).zfill(width) for i in range(int(a), int(b) + step, step)]
    elif "," in body:
        options = body.split(",")
    else:  # not a brace expression (e.g. "{x}"): keep it literally
        return [head + "{" + body + "}" + s for s in brace_expand(tail)]
    return [p for option in options for p in brace_expand(head + option + tail)]


def expand_shards(spec) -> list[Path]:
    """A folder (its ``shard-*.tar``, sorted), a glob, a brace pattern or a list of any of these ->
    shard paths in order. Raises FileNotFoundError naming the spec when nothing matches, or naming
    the missing files of an explicit (brace) list."""
    if isinstance(spec, (list, tuple)):
        if not spec:
            raise FileNotFoundError("no shards: empty list of shard specs")
        return [path for item in spec for path in expand_shards(item)]
    text = str(spec)
    path = Path(text)
    if path.is_dir():
        found = sorted(path.glob("shard-*.tar"))
        if not found:
            raise FileNotFoundError(f"{text}: folder holds no shard-*.tar")
        return found
    found, missing = [], []
    for item in brace_expand(text):
        if globlib.has_magic(item):
            found += [Path(p) for p in sorted(globlib.glob(item))]
        elif Path(item).is_file():
            found.append(Path(item))
        else:
            missing.append(item)
    if not found:
        raise FileNotFoundError(f"{text}: no shard matches")
    if missing:
        raise FileNotFoundError(f"{text}: {len(missing)} shard(s) missing, e.g. {missing[:3]}")
    return found


# ------------------------------------------------------------------------------------ decoding

def _key_seed(key: str) -> list[int]:
    digest = hashlib.sha256(key.encode()).digest()
    return [int.from_bytes(digest[i:i + 4], "little") for i in range(0, 16, 4)]


def _subsample(rng: np.random.Generator, arrays: dict[str, np.ndarray], names, count: int, where: str):
    n = len(arrays[names[0]])
    for name in names:
        if len(arrays[name]) != n:
            raise ValueError(f"{where}: point array {name!r} has {len(arrays[name])} rows, {names[0]!r} {n}")
    if count <= 0:
        index = np.arange(n)
    elif n == 0:
        raise ValueError(f"{where}: no {names[0].split('_')[0]} points stored, {count} requested")
    else:
        index = rng.choice(n, size=count, replace=n < count)
    return {name: torch.from_numpy(np.ascontiguousarray(arrays[name][index], dtype=np.float32)) for name in names}


def example_tensors(example, *, resolution: int, depth_scale_m: float, surface_points: int, near_points: int, seed: int = 0,
                    epoch: int = 0, visit: int = 0, shard="<shard>") -> dict:
    """One decoded :class:`dataprep.format.shards.Example` -> the model's tensors (module docstring).

    The example's layers may be as ``decode_members`` gives them ((H, W, C) float32) or planar
    ((C, H, W), stored precision; what the dataset decodes, to skip two full copies per example).
    """
    where = f"{shard}: example {example.key!r}"
    layers = {name: torch.from_numpy(np.ascontiguousarray(a if example.planar else np.moveaxis(a, -1, 0)))
              for name, a in example.layers.items()}
    height, width = layers["mask"].shape[1:]
    if (height, width) != (resolution, resolution):
        raise ResolutionError(f"{where} is {width}x{height} pixels, the configured resolution is "
                              f"{resolution}x{resolution} (network.resolution); render the shards at that "
                              f"size or change the config (examples are never resized)")
    camera = example.meta.get("camera") if isinstance(example.meta, dict) else None
    problems = camera_problems(camera)
    if problems:
        raise ShardError(f"{where}: {'; '.join(problems)}")
    cam_to_world = np.asarray(camera["cam_to_world"], np.float64)
    z_ref = normalise.reference_depth(cam_to_world)
    mask = layers["mask"][0] > 0.5
    x0 = torch.cat([layers[layer.name].float() for layer in OBSERVATION_LAYERS])
    # The format allows no NaN or inf in any layer (normalise_x0 would clip an inf into range and
    # pass a NaN on). One float32 sum per tensor instead of isfinite().all(): NaN or inf anywhere
    # makes it non-finite, and it costs 0.7 ms instead of 15 on a 512^2 x0 (one thread); a finite
    # sum could overflow only for values ~1e32, which no map holds (such an example is refused too).
    if not all(torch.isfinite(torch.sum(t, dtype=torch.float32)) for t in (x0, layers["rgb"], layers["mask"])):
        bad = [name for name, t in layers.items() if not torch.isfinite(t).all()]
        raise ShardError(f"{where}: layers {bad} hold NaN or inf (docs/format.md allows neither)")
    x0 = normalise.normalise_x0(x0, mask, z_ref, depth_scale_m, channel_axis=0)
    image = normalise.tone_map(layers["rgb"][:3]).masked_fill_(~mask, -1.0)
    rng = np.random.default_rng([seed, epoch, visit, *_key_seed(example.key)])
    points = example.points
    out = {
        "x0": x0,
        "mask": mask[None].float(),
        "image": image,
        "K": torch.tensor(np.asarray(camera["K"], np.float32)),
        "z_ref": torch.tensor(z_ref, dtype=torch.float32),
    }
    out.update(_subsample(rng, points, _SURFACE, surface_points, where))
    out.update(_subsample(rng, points, _NEAR, near_points, where))
    bad = [name for name in ("K", "z_ref") + _SURFACE + _NEAR if not torch.isfinite(out[name].sum())]
    if bad:
        raise ShardError(f"{where}: {bad} hold NaN or inf in float32 (docs/format.md allows neither)")
    out["key"] = example.key
    return out


# ------------------------------------------------------------------------------------ dataset

def _distributed() -> tuple[int, int]:
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return 0, 1


class ShardDataset(IterableDataset):
    """Examples of dataprep shards as tensor dicts, split over DDP ranks and DataLoader workers.

    See the module docstring for the splitting, ordering, seeding and error rules.
    """

    def __init__(self, shards, *, resolution: int, depth_scale_m: float, surface_points: int = 512, near_points: int = 512,
                 shuffle_buffer: int = 0, seed: int = 0, epoch: int = 0, resample: bool = False,
                 skip_corrupt: bool = False, rank: int | None = None, world_size: int | None = None):
        super().__init__()
        self.shards = expand_shards(shards)
        self.resolution, self.depth_scale_m = int(resolution), float(depth_scale_m)
        self.surface_points, self.near_points = int(surface_points), int(near_points)
        self.shuffle_buffer = int(shuffle_buffer)
        self.seed, self.epoch = int(seed), int(epoch)
        self.resample, self.skip_corrupt = bool(resample), bool(skip_corrupt)
        default_rank, default_world = _distributed()
        self.rank = default_rank if rank is None else int(rank)
        self.world_size = default_world if world_size is None else int(world_size)
        if not 0 <= self.rank < self.world_size:
            raise ValueError(f"rank {self.rank} is not in [0, world_size {self.world_size})")
        self.skipped = 0   # corrupt items skipped by iterators of this object (this process only)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    # -- layout
    def stream(self) -> tuple[int, int]:
        """(this stream's index, number of streams) for the current process."""
        info = get_worker_info()
        worker, workers = (info.id, info.num_workers) if info is not None else (0, 1)
        return self.rank * workers + worker, self.world_size * workers

    def split(self, stream: int, total: int) -> tuple[list[Path], int, int]:
        """(shards this stream reads in epoch order, example modulus, example residue)."""
        if len(self.shards) >= total:
            mine = [s for i, s in enumerate(self.shards) if i % total == stream]
            rng = np.random.default_rng([self.seed, self.epoch, stream, 0x5A4D])
            return [mine[i] for i in rng.permutation(len(mine))], 1, 0
        # Fewer shards than streams: all streams read all shards in one shared order, split examples.
        order = np.random.default_rng([self.seed, self.epoch, 0x5A4D]).permutation(len(self.shards))
        return [self.shards[i] for i in order], total, stream

    # -- iteration
    def _skip(self, error: Exception, state: dict, count: bool = True) -> None:
        """Raise ``error``, or (skip_corrupt) log and count it; ``count`` False: another stream counts it."""
        if not self.skip_corrupt:
            raise error
        if count:
            self.skipped += 1
            state["skips"] += 1
            log.warning("skipping corrupt data: %s", error)

    def _members(self, stream: int, total: int, state: dict):
        """(shard, key, members) in stream order, before the shuffle buffer."""
        if self.resample:
            rng = np.random.default_rng([self.seed, self.epoch, stream, 0x7E5A])
            barren = 0   # consecutive draws that gave nothing: all shards empty or corrupt
            while True:
                found = False
                for item in self._shard_members(self.shards[int(rng.integers(len(self.shards)))], 1, 0, [0], state):
                    found = True
                    yield item
                barren = 0 if found else barren + 1
                if barren >= max(100, 10 * len(self.shards)):
                    raise RuntimeError(f"resampling {len(self.shards)} shards: {barren} draws in a row gave no "
                                       f"example (are they all empty or corrupt? first: {self.shards[0]})")
        shards, modulus, residue = self.split(stream, total)
        counter = [0]   # running example index over this stream's shards (the example split)
        for shard in shards:
            yield from self._shard_members(shard, modulus, residue, counter, state)

    def _shard_members(self, shard: Path, modulus: int, residue: int, counter: list[int], state: dict):
        last = None
        try:
            for key, members in iter_members(shard):
                last = key
                index, counter[0] = counter[0], counter[0] + 1
                if index % modulus == residue:
                    yield shard, key, members
        except MemoryError:
            raise
        except Exception as error:  # noqa: BLE001 - iter_members raises ShardError; anything else is the shard's too
            # A truncated or unreadable tar ends this shard after its last complete example. With the
            # example split every stream reads it; only the owner of the next index counts it.
            where = f"after {last!r}" if last else "<first>"
            self._skip(CorruptExampleError(shard, where, str(error)), state, count=counter[0] % modulus == residue)

    def _shuffled(self, items, stream: int):
        if self.shuffle_buffer <= 1:
            yield from items
            return
        rng = np.random.default_rng([self.seed, self.epoch, stream, 0xB0FF])
        buffer = []
        for item in items:
            if len(buffer) < self.shuffle_buffer:
                buffer.append(item)
                continue
            i = int(rng.integers(len(buffer)))
            buffer[i], item = item, buffer[i]
            yield item
        while buffer:
            yield buffer.pop(int(rng.integers(len(buffer))))

    def __iter__(self):
        stream, total = self.stream()
        state = {"skips": 0}
        visits: dict[str, int] = {}
        for shard, key, members in self._shuffled(self._members(stream, total, state), stream):
            visit = visits.get(key, 0)
            if self.resample:
                visits[key] = visit + 1
            try:
                example = decode_members(shard, key, members, planar=True)
                out = example_tensors(example, resolution=self.resolution, depth_scale_m=self.depth_scale_m,
                                      surface_points=self.surface_points,
                                      near_points=self.near_points, seed=self.seed, epoch=self.epoch,
                                      visit=visit, shard=shard)
            except (ResolutionError, MemoryError):
                raise
            except Exception as error:  # noqa: BLE001 - malformed bytes raise RecursionError, IndexError, ...
                self._skip(CorruptExampleError(shard, key, f"{type(error).__name__}: {error}"), state)
                continue
            out["skipped"] = torch.tensor(state["skips"], dtype=torch.int64)
            state["skips"] = 0
            yield out


# ------------------------------------------------------------------------------------ loader

def collate(examples: list[dict]) -> dict:
    """Stack every tensor field along a new batch dimension; ``key`` becomes a list of str.

    torch's default_collate does exactly that, and in a worker process it stacks straight into
    shared memory, saving the copy a plain torch.stack would need to reach the trainer (~15 MB
    per 512x512 example)."""
    return default_collate(examples)


def make_loader(shards, cfg, rank: int = 0, world_size: int = 1, epoch: int = 0, *, resample: bool = False,
                skip_corrupt: bool = False, drop_last: bool = True) -> DataLoader:
    """A DataLoader over ``shards`` (any :func:`expand_shards` spec) for a :class:`model.config.Config`:
    batch_size, num_workers, shuffle_buffer and seed from ``cfg.train``, resolution from
    ``cfg.network``, the depth normalisation from ``cfg.observations``, point counts from ``cfg.loss``. The dataset is ``loader.dataset`` (its
    ``set_epoch`` before each pass)."""
    dataset = ShardDataset(shards, resolution=cfg.network.resolution, depth_scale_m=cfg.observations.depth_scale_m,
                           surface_points=cfg.loss.surface_points,
                           near_points=cfg.loss.near_points, shuffle_buffer=cfg.train.shuffle_buffer,
                           seed=cfg.train.seed, epoch=epoch, resample=resample, skip_corrupt=skip_corrupt,
                           rank=rank, world_size=world_size)
    workers = cfg.train.num_workers
    return DataLoader(dataset, batch_size=cfg.train.batch_size, num_workers=workers, collate_fn=collate,
                      drop_last=drop_last, persistent_workers=False, pin_memory=torch.cuda.is_available(),
                      prefetch_factor=2 if workers > 0 else None)
