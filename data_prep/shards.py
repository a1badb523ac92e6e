"""webdataset shards of Samples: the on-disk encoding, the atomic writer with its manifest, and the checked reader.

One Sample is one webdataset sample (tar members sharing a key). The encoding uses only open formats, so the
shards read without this code: `.npy` arrays (numpy's format, never pickled), a `meta.json` holding the scalar
fields and the map's structure, one lossless PNG per camera image, and a `sha256` member, the digest of all the
others, which catches corruption that the tar format cannot see. Variable-length map geometry is stored as one
concatenated point array per kind; the json gives each polygon's and lane's point count, in order.

| member              | contents                                                                        |
|---------------------|---------------------------------------------------------------------------------|
| meta.json           | format, command, instruction, meta, agent_tokens, polygons [{id, type, points}],|
|                     | lanes [{id, successors, left, right, speed_limit, points}], route_lane_ids,     |
|                     | red_lights, cameras ([frames, cameras] of the cam*.png members, or null: none)  |
| ego_history.npy     | (4, 7) float32        | expert.npy      (8, 3) float32                          |
| agent_types.npy     | (A,) int8             | agent_size.npy  (A, 3) float32                          |
| agent_states.npy    | (A, 51, 5) float32    | agent_valid.npy (A, 51) bool                            |
| polygon_points.npy  | (sum P, 2) float32    | lane_points.npy (sum P, 2) float32 | route.npy (R, 2)   |
| cam{f}_{c}.png      | RGB image of frame f (0: t0 - 0.5 s, 1: t0), camera c (0, 1, 2: left-front,      |
|                     | front, right-front by default; data.render.camera_yaws_deg sets them)            |
| sha256              | hex digest over the other members (name, length, bytes; names sorted)           |

A prepared folder holds `train-NNNNNN.tar`, `test-NNNNNN.tar` and `manifest.json`. Shards are written under
hidden temporary names and renamed when complete; the manifest, written last, lists every shard with its size,
sample count and digest, so a folder without one is an unfinished prepare and a shard that does not match it is
truncated, corrupt or another shard (DataError naming the shard and the field). Every reader (`read_samples`, the
streams of data_prep.stream) goes through `iter_records`, which checks a shard's size, sha256 and sample count and
each sample's split against the manifest; a manifest's shard names are plain file names, never paths or URLs
(webdataset's gopen would run a `pipe:` name as a command). `staged_folder` writes a prepared folder beside the old
one and swaps it in whole, so a failed prepare leaves the old one as it was.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import re
import shutil
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import webdataset as wds
from PIL import Image

from pipeline.errors import ConfigError, DataError
from pipeline.io import atomic_write_json
from pipeline.scene import AGENT_FRAMES, FUTURE_STEPS, HISTORY_STEPS, Agents, Lane, MapData, MapPolygon, Sample

FORMAT_VERSION = 2  # 2: the map's red_lights (format 1 shards predate traffic-light states: prepare again)
SPLITS = ("train", "test")
MANIFEST = "manifest.json"
DIGEST_MEMBER = "sha256"
_PNG_LEVEL = 6  # zlib level; rendered views are flat-coloured and compress several-fold at any level
# Fixed, so that the same samples give byte-identical shards (and the same content hash). An int: tarfile adds a
# 1 KiB PAX header to every member whose mtime is a float. Owner and mode are webdataset's defaults, written out so
# that no other version's defaults change them (uid and gid are tarfile's 0).
_TAR_MTIME = 0
_TAR_OWNER, _TAR_MODE = "bigdata", 0o444

# member -> (dtype, shape); None in a shape is a size that varies (A = agents, P = points)
_ARRAYS: dict[str, tuple[np.dtype, tuple]] = {
    "ego_history.npy": (np.dtype(np.float32), (HISTORY_STEPS, 7)),
    "expert.npy": (np.dtype(np.float32), (FUTURE_STEPS, 3)),
    "agent_types.npy": (np.dtype(np.int8), (None,)),
    "agent_size.npy": (np.dtype(np.float32), (None, 3)),
    "agent_states.npy": (np.dtype(np.float32), (None, AGENT_FRAMES, 5)),
    "agent_valid.npy": (np.dtype(bool), (None, AGENT_FRAMES)),
    "polygon_points.npy": (np.dtype(np.float32), (None, 2)),
    "lane_points.npy": (np.dtype(np.float32), (None, 2)),
    "route.npy": (np.dtype(np.float32), (None, 2)),
}
_AGENT_ARRAYS = ("agent_types.npy", "agent_size.npy", "agent_states.npy", "agent_valid.npy")


@dataclass
class EncodedSample:
    """A Sample as its tar members (no key yet: the writer numbers samples per split)."""

    split: str
    source: str  # what the manifest counts it under: source_name(meta)
    members: dict[str, bytes]


# ---------------------------------------------------------------------------------------------------- encoding


def _array_problem(arr: Any, name: str) -> str | None:
    """What is wrong with `arr` as member `name`, or None when it fits the schema."""
    dtype, shape = _ARRAYS[name]
    if not isinstance(arr, np.ndarray):
        return f"{name}: expected a numpy array, got {type(arr).__name__}"
    if arr.dtype != dtype or arr.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, arr.shape)):
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        return f"{name}: expected {dtype} of shape {want}, got {arr.dtype} of shape {arr.shape}"
    return None


def _npy(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=False)
    return buf.getvalue()


def _png(img: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(img, "RGB").save(buf, format="PNG", compress_level=_PNG_LEVEL)
    return buf.getvalue()


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _digest(members: dict[str, bytes]) -> str:
    h = hashlib.sha256()
    for name in sorted(members):
        if name == DIGEST_MEMBER:
            continue
        data = members[name]
        h.update(name.encode() + b"\0" + len(data).to_bytes(8, "little"))
        h.update(data)
    return h.hexdigest()


def encode_sample(sample: Sample) -> EncodedSample:
    """Sample -> tar members. A sample that breaks the Sample schema (dtype, shape, split, JSON-able meta) is
    a bug in its source: ValueError naming the sample and the field. A value that is not a finite float32 is bad
    input: DataError naming the sample (and its file) and the field."""
    m = sample.map
    problems = _schema_problems(sample)
    arrays = {
        "ego_history.npy": sample.ego_history,
        "expert.npy": sample.expert,
        "agent_types.npy": sample.agents.types,
        "agent_size.npy": sample.agents.size,
        "agent_states.npy": sample.agents.states,
        "agent_valid.npy": sample.agents.valid,
        "polygon_points.npy": _concat([p.exterior for p in m.polygons]) if not problems else None,
        "lane_points.npy": _concat([lane.centerline for lane in m.lanes]) if not problems else None,
        "route.npy": m.route,
    }
    problems += [p for name, arr in arrays.items() if arr is not None and (p := _array_problem(arr, name))]
    if not problems and any(len(arrays[k]) != len(sample.agents.tokens) for k in _AGENT_ARRAYS):
        problems.append(f"agents: {len(sample.agents.tokens)} tokens but arrays of other lengths")
    if problems:
        raise ValueError(f"sample {_sample_id(sample)}: " + "; ".join(problems))
    if (field_ := _non_finite_field(sample)) is not None:
        raise DataError(_sample_where(sample), field_, "finite values within float32's range (|x| <= 3.4e38; a "
                        "larger input value overflows to infinity when stored as float32)", reason="non_finite_value")
    cams = sample.cameras
    doc = {
        "format": FORMAT_VERSION,
        "command": int(sample.command),
        "instruction": sample.instruction,
        "meta": sample.meta,
        "agent_tokens": list(sample.agents.tokens),
        "polygons": [{"id": p.id, "type": p.type, "points": len(p.exterior)} for p in m.polygons],
        "lanes": [{"id": lane.id, "successors": list(lane.successors), "left": lane.left, "right": lane.right,
                   "speed_limit": lane.speed_limit, "points": len(lane.centerline)} for lane in m.lanes],
        "route_lane_ids": list(m.route_lane_ids),
        "red_lights": list(m.red_lights),
        "cameras": None if cams is None else list(cams.shape[:2]),
    }
    try:
        text = json.dumps(doc, sort_keys=True, separators=(",", ":"), default=_json_default, allow_nan=False)
    except (TypeError, ValueError) as e:
        raise ValueError(f"sample {_sample_id(sample)}: meta.json: {e}") from None

    members = {name: _npy(arr) for name, arr in arrays.items()}
    members["meta.json"] = text.encode()
    if cams is not None:
        for f, c in np.ndindex(*cams.shape[:2]):
            members[_camera_member(f, c)] = _png(np.ascontiguousarray(cams[f, c]))
    members[DIGEST_MEMBER] = _digest(members).encode()
    return EncodedSample(split=sample.meta["split"], source=source_name(sample.meta), members=members)


def source_name(meta: dict) -> str:
    """A sample's source as the manifest counts it: meta["source"], with meta["dataset"] where the source names one
    (a ScenarioNet database can hold several datasets' exports: `scenarionet/nuscenes`, `scenarionet/waymo`)."""
    source, dataset = str(meta.get("source", "")), meta.get("dataset")
    return f"{source}/{dataset}" if dataset else source


def _schema_problems(sample: Sample) -> list[str]:
    """Problems the array schema cannot see: polygon and lane point arrays, cameras, split."""
    points = [(f"polygon {p.id}.exterior", p.exterior) for p in sample.map.polygons]
    points += [(f"lane {lane.id}.centerline", lane.centerline) for lane in sample.map.lanes]
    problems = [f"{name}: expected float32 (P, 2), got {getattr(a, 'dtype', type(a).__name__)} "
                f"{getattr(a, 'shape', '')}"
                for name, a in points if not _is_points(a)]
    cams = sample.cameras
    if cams is not None and (not isinstance(cams, np.ndarray) or cams.dtype != np.uint8 or cams.ndim != 5
                             or cams.shape[4] != 3):
        problems.append(f"cameras: expected uint8 of shape (frames, cameras, H, W, 3), got "
                        f"{getattr(cams, 'dtype', type(cams).__name__)} {getattr(cams, 'shape', '')}")
    if sample.meta.get("split") not in SPLITS:
        problems.append(f"meta['split']: expected one of {SPLITS}, got {sample.meta.get('split')!r}")
    return problems


def _sample_id(sample: Sample) -> str:
    m = sample.meta
    return f"{m.get('source')}|{m.get('log')}|{m.get('ego_id')}|{m.get('t0')}"


def _sample_where(sample: Sample) -> str:
    """The sample, and the input file it was built from where its source records one (meta["file"])."""
    file = sample.meta.get("file")
    return f"sample {_sample_id(sample)}" + (f" (file {file})" if file else "")


def _non_finite_field(sample: Sample) -> str | None:
    """The first field holding a value that is not a finite float32 (agents' invalid frames aside, which may hold
    anything), or None. Sources refuse non-finite input, so such a value is one beyond float32's range that became
    infinite where the source cast it (1e39 m is finite in float64): bad input, never a silent drop."""
    a, m = sample.agents, sample.map
    fields = [("ego_history", sample.ego_history), ("expert", sample.expert), ("map.route", m.route)]
    fields += [(f"agents[{t}].size", size) for t, size in zip(a.tokens, a.size)]
    fields += [(f"agents[{t}].states", states[valid]) for t, states, valid in zip(a.tokens, a.states, a.valid)]
    fields += [(f"map.polygons[{p.id}].exterior", p.exterior) for p in m.polygons]
    fields += [(f"map.lanes[{lane.id}].centerline", lane.centerline) for lane in m.lanes]
    return next((name for name, values in fields if not np.isfinite(values).all()), None)


def _is_points(a: Any) -> bool:
    return isinstance(a, np.ndarray) and a.dtype == np.float32 and a.ndim == 2 and a.shape[1] == 2


def _concat(parts: list[np.ndarray]) -> np.ndarray:
    return np.concatenate(parts, axis=0) if parts else np.zeros((0, 2), np.float32)


# ---------------------------------------------------------------------------------------------------- decoding


def decode_sample(record: dict[str, Any], shard: str = "<memory>") -> Sample:
    """Tar members of one sample (as webdataset groups them: member suffix -> bytes, plus "__key__") -> Sample.
    Anything missing, corrupt or off-schema raises DataError naming the shard and the member."""
    key = record.get("__key__", "?")

    def bad(member: str, expected: str) -> DataError:
        return DataError(shard, f"{key}.{member}", expected, reason="corrupt_shard")

    if DIGEST_MEMBER not in record:
        raise bad(DIGEST_MEMBER, "the sample's digest member (the sample is incomplete)")
    members = {k: v for k, v in record.items() if not k.startswith("__")}
    if record[DIGEST_MEMBER].decode(errors="replace") != _digest(members):
        raise bad(DIGEST_MEMBER, "the digest of the sample's members (one is corrupt or missing; "
                  f"found {sorted(members)})")
    try:
        doc = json.loads(members["meta.json"])
    except (KeyError, ValueError) as e:
        raise bad("meta.json", f"a JSON document ({e})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT_VERSION:
        raise bad("meta.json", f"an object of format {FORMAT_VERSION}")

    arrays = {}
    for name in _ARRAYS:
        if name not in members:
            raise bad(name, "a .npy member")
        try:
            arr = np.load(io.BytesIO(members[name]), allow_pickle=False)
        except (ValueError, EOFError, OSError) as e:
            raise bad(name, f"a .npy array ({e})") from None
        if problem := _array_problem(arr, name):
            raise bad(name, problem)
        arrays[name] = arr

    try:
        polygon_points = _split(arrays["polygon_points.npy"], [p["points"] for p in doc["polygons"]])
        lane_points = _split(arrays["lane_points.npy"], [d["points"] for d in doc["lanes"]])
        polygons = [MapPolygon(id=p["id"], type=p["type"], exterior=pts)
                    for p, pts in zip(doc["polygons"], polygon_points)]
        lanes = [Lane(id=d["id"], centerline=pts, successors=list(d["successors"]), left=d["left"], right=d["right"],
                      speed_limit=d["speed_limit"]) for d, pts in zip(doc["lanes"], lane_points)]
        tokens = list(doc["agent_tokens"])
        scalars = (doc["command"], doc["instruction"], doc["meta"], doc["route_lane_ids"], doc["red_lights"],
                   doc["cameras"])
    except (KeyError, TypeError, ValueError) as e:
        raise bad("meta.json", f"the map structure and scalar fields of format {FORMAT_VERSION} ({e!r})") from None
    command, instruction, meta, route_lane_ids, red_lights, camera_grid = scalars
    if any(len(arrays[k]) != len(tokens) for k in _AGENT_ARRAYS):
        raise bad("meta.json", f"as many agent_tokens ({len(tokens)}) as rows in every agent array")

    cameras = None if camera_grid is None else _decode_cameras(members, camera_grid, bad)
    return Sample(
        ego_history=arrays["ego_history.npy"],
        command=command,
        instruction=instruction,
        expert=arrays["expert.npy"],
        agents=Agents(tokens=tokens, types=arrays["agent_types.npy"], size=arrays["agent_size.npy"],
                      states=arrays["agent_states.npy"], valid=arrays["agent_valid.npy"]),
        map=MapData(polygons=polygons, lanes=lanes, route=arrays["route.npy"], route_lane_ids=list(route_lane_ids),
                    red_lights=list(red_lights)),
        cameras=cameras,
        meta=meta,
    )


def _camera_member(frame: int, camera: int) -> str:
    return f"cam{frame}_{camera}.png"


def _decode_cameras(members: dict[str, bytes], grid: Any, bad: Callable[[str, str], DataError]) -> np.ndarray:
    if not (isinstance(grid, list) and len(grid) == 2 and all(isinstance(n, int) and n > 0 for n in grid)):
        raise bad("meta.json", f"cameras as [frames, cameras] or null, got {grid!r}")
    images = []
    for f, c in np.ndindex(*grid):
        name = _camera_member(f, c)
        if name not in members:
            raise bad(name, "a PNG camera image")
        try:
            images.append(np.asarray(Image.open(io.BytesIO(members[name])).convert("RGB")))
        except (OSError, ValueError, SyntaxError) as e:  # Pillow's errors for unreadable images
            raise bad(name, f"a PNG image ({e})") from None
    if len({im.shape for im in images}) != 1:
        raise bad("cam*.png", f"images of one size, got {sorted({im.shape for im in images})}")
    return np.stack(images).reshape(*grid, *images[0].shape)


def _split(points: np.ndarray, counts: list[int]) -> list[np.ndarray]:
    if sum(counts) != len(points) or any(c < 0 for c in counts):
        raise ValueError(f"point counts {counts} do not add up to the {len(points)} stored points")
    return np.split(points, np.cumsum(counts)[:-1]) if counts else []


# ---------------------------------------------------------------------------------------------------- writing


def shard_name(split: str, index: int) -> str:
    return f"{split}-{index:06d}.tar"


_SHARD_NAME = re.compile(r"(train|test)-[0-9]{6,}\.tar")


def _is_shard_name(name: str) -> bool:
    """A plain shard file name, `train-NNNNNN.tar` or `test-NNNNNN.tar`: no path, no scheme, ASCII digits."""
    return _SHARD_NAME.fullmatch(name) is not None


def _is_temp_name(name: str) -> bool:
    return name.startswith(".") and name.endswith(".tmp") and _is_shard_name(name[1:].rsplit(".", 2)[0])


class _SplitWriter:
    """Writes one split's shards, `samples_per_shard` samples each, each under a hidden temporary name that is
    renamed to `<split>-NNNNNN.tar` only once the tar is complete and on disk."""

    def __init__(self, directory: Path, split: str, samples_per_shard: int):
        self.directory, self.split, self.samples_per_shard = directory, split, samples_per_shard
        self.shards: list[dict] = []  # finished: name, split, samples
        self.samples = 0
        self._file: Any = None
        self._tar: wds.TarWriter | None = None
        self._tmp: Path | None = None
        self._in_shard = 0

    def write(self, members: dict[str, bytes]) -> None:
        if self._tar is None:
            name = shard_name(self.split, len(self.shards))
            self._tmp = self.directory / f".{name}.{os.getpid()}.tmp"
            self._file = open(self._tmp, "wb")
            self._tar = wds.TarWriter(self._file, encoder=False, mtime=_TAR_MTIME, user=_TAR_OWNER, group=_TAR_OWNER,
                                      mode=_TAR_MODE)
        self._tar.write({"__key__": f"{self.samples:08d}", **members})
        self.samples += 1
        self._in_shard += 1
        if self._in_shard == self.samples_per_shard:
            self.close_shard()

    def close_shard(self) -> None:
        if self._tar is None:
            return
        self._tar.close()  # writes the end-of-archive blocks
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        name = shard_name(self.split, len(self.shards))
        os.replace(self._tmp, self.directory / name)
        self.shards.append({"name": name, "split": self.split, "samples": self._in_shard})
        self._tar = self._file = self._tmp = None
        self._in_shard = 0

    def abort(self) -> None:
        if self._tar is not None:
            with contextlib.suppress(Exception):
                self._tar.close()  # flushes tarfile's buffer into the file about to be deleted
        if self._file is not None:
            self._file.close()
        if self._tmp is not None:
            with contextlib.suppress(OSError):
                self._tmp.unlink()
        self._tar = self._file = self._tmp = None


class DatasetWriter:
    """Writes a prepared folder. Opening it removes a previous run's manifest first (the folder then no longer
    claims to be complete), then its shards and leftover temporary files; `finish` writes the manifest last.
    Used as a context manager, an exception aborts: the shard being written is deleted, no manifest is written.
    `prepare` opens it on a fresh `staged_folder`, so that the previous dataset stays whole until the new one is."""

    def __init__(self, directory: str | Path, samples_per_shard: int):
        if samples_per_shard < 1:
            raise ValueError(f"data.samples_per_shard: expected a positive count, got {samples_per_shard}")
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        with contextlib.suppress(FileNotFoundError):
            (self.directory / MANIFEST).unlink()
        for p in self.directory.iterdir():
            if _is_shard_name(p.name) or _is_temp_name(p.name):
                p.unlink()
        self._splits = {s: _SplitWriter(self.directory, s, samples_per_shard) for s in SPLITS}
        self._counts: dict[str, Counter] = {s: Counter() for s in SPLITS}  # split -> source -> samples

    def write(self, sample: EncodedSample) -> None:
        self._splits[sample.split].write(sample.members)
        self._counts[sample.split][sample.source] += 1

    def counts(self) -> dict[str, int]:
        return {s: w.samples for s, w in self._splits.items()}

    def finish(self, config: dict, skipped: dict) -> dict:
        """Close the last shards, hash them, write and return the manifest."""
        for w in self._splits.values():
            w.close_shard()
        shards = sorted((s for w in self._splits.values() for s in w.shards), key=lambda s: s["name"])
        content_hash, digests = _hash_files(self.directory, [s["name"] for s in shards])
        for s in shards:
            s["bytes"] = (self.directory / s["name"]).stat().st_size
            s["sha256"] = digests[s["name"]]
        sources = sorted({src for c in self._counts.values() for src in c})
        manifest = {
            "format": FORMAT_VERSION,
            "splits": {s: {"samples": self._splits[s].samples, "shards": len(self._splits[s].shards),
                           "sources": dict(sorted(self._counts[s].items()))} for s in SPLITS},
            "sources": {src: {s: self._counts[s][src] for s in SPLITS} for src in sources},
            "skipped": skipped,
            "config": config,
            "content_hash": content_hash,
            "shards": shards,
        }
        atomic_write_json(self.directory / MANIFEST, manifest)
        # pipeline.io writes through mkstemp, whose files are private (0600); the manifest must be as readable
        # as the shards it describes.
        return manifest

    def abort(self) -> None:
        for w in self._splits.values():
            w.abort()

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.abort()


def _hash_files(directory: Path, names: Iterable[str]) -> tuple[str, dict[str, str]]:
    """(sha256 over the files' bytes concatenated in name order, per-file sha256)."""
    total, per_file = hashlib.sha256(), {}
    for name in sorted(names):
        h = hashlib.sha256()
        with open(directory / name, "rb") as f:
            while chunk := f.read(1 << 20):
                h.update(chunk)
                total.update(chunk)
        per_file[name] = h.hexdigest()
    return total.hexdigest(), per_file


def is_current(directory: str | Path, config: dict) -> bool:
    """True when `directory` holds a finished prepare made with `config` whose shards still hash to the
    manifest's content hash (and nothing else named like a shard is there)."""
    directory = Path(directory)
    try:
        manifest = read_manifest(str(directory))
    except DataError:
        return False
    names = [s["name"] for s in manifest.get("shards", [])]
    present = sorted(p.name for p in directory.iterdir() if _is_shard_name(p.name))
    if manifest.get("config") != config or present != sorted(names):
        return False
    return _hash_files(directory, names)[0] == manifest.get("content_hash")


# ---------------------------------------------------------------------------------------------------- staging


def _staging_names(out: Path) -> tuple[str, str]:
    """The hidden siblings of `out` that a prepare writes into and moves the old folder to (pid appended)."""
    return f".{out.name}.staging-", f".{out.name}.old-"


def remove_leftovers(out: str | Path) -> None:
    """Delete what killed runs of `staged_folder` left beside `out`: staging folders, and old folders moved
    aside, except that one goes back to `out` if the run was killed between its two renames (`out` is missing)."""
    out = Path(out).resolve()
    if not out.parent.is_dir():
        return
    staging_prefix, old_prefix = _staging_names(out)
    for leftover in sorted(out.parent.iterdir()):
        if leftover.name.startswith(old_prefix) and not out.exists():
            os.rename(leftover, out)
        elif leftover.name.startswith((staging_prefix, old_prefix)):
            shutil.rmtree(leftover)


@contextlib.contextmanager
def staged_folder(out: str | Path) -> Iterator[Path]:
    """A fresh folder beside `out` (`<parent>/.<name>.staging-<pid>`) to write a prepared folder into, which
    replaces `out` whole when the block ends without an exception: `out` is renamed aside, the staging folder
    renamed into its place and the old one deleted. An exception deletes the staging folder and leaves `out` as it
    was; so does a killed run, whose leftovers the next run deletes (`remove_leftovers`). Two prepares into one
    folder at once are not supported: the later one deletes the earlier one's staging folder, which then fails.

    Since `out` is replaced whole, it must hold only what a prepare writes (shards, temporary shards, manifest):
    ConfigError naming data.out otherwise, so that `data.out=.` or a folder of other files is never deleted."""
    out = Path(out).resolve()
    _refuse_foreign_files(out)
    staging_prefix, old_prefix = _staging_names(out)
    staging = out.parent / f"{staging_prefix}{os.getpid()}"
    staging.mkdir(parents=True)
    try:
        yield staging
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    if out.exists():
        old = out.parent / f"{old_prefix}{os.getpid()}"
        os.rename(out, old)
        os.rename(staging, out)
        shutil.rmtree(old)
    else:
        os.rename(staging, out)


def _refuse_foreign_files(out: Path) -> None:
    if not out.exists():
        return
    if not out.is_dir():
        raise ConfigError(f"data.out: expected a folder for the shards, got the file '{out}'")
    foreign = sorted(p.name for p in out.iterdir() if not (p.name == MANIFEST or _is_shard_name(p.name)
                                                            or _is_temp_name(p.name)))
    if foreign:
        listed = ", ".join(foreign[:5]) + (f" and {len(foreign) - 5} more" if len(foreign) > 5 else "")
        raise ConfigError(f"data.out: expected an empty folder or one that prepare wrote (prepare replaces it "
                          f"whole), got '{out}' holding {listed}")


# ---------------------------------------------------------------------------------------------------- reading


def join_location(location: str, name: str) -> str:
    """A member of a prepared folder given as a local directory or a URL prefix (http://, gs://, ...)."""
    return f"{location.rstrip('/')}/{name}" if _is_url(location) else str(Path(location) / name)


def _is_url(location: str) -> bool:
    return "://" in location


@dataclass(frozen=True)
class ManifestShard:
    """One shard as its folder's manifest records it, and where it is read from."""

    url: str  # a local path or a URL, the folder's location joined with the shard's plain name
    split: str
    samples: int
    size: int  # bytes
    sha256: str


def read_manifest(location: str | Path) -> dict:
    """The manifest of a prepared folder (local directory or URL prefix). DataError when it is absent (the prepare
    did not finish, or this is not a prepared folder) or when its shard list is malformed: every shard needs a
    plain shard file name of its split (`train-NNNNNN.tar`: a path or a URL there would be opened as one, and
    webdataset runs a `pipe:` URL as a command), a sample count, a size and a sha256."""
    url = join_location(str(location), MANIFEST)
    try:
        with open(url, "rb") if not _is_url(url) else wds.gopen(url) as f:
            manifest = json.loads(f.read())
    except (OSError, ValueError) as e:
        raise DataError(url, MANIFEST, "the manifest that prepare writes last (an unfinished or absent prepare "
                        f"has none): {e}", reason="missing_manifest") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT_VERSION or not isinstance(
            manifest.get("shards"), list):
        raise DataError(url, "format", f"a shard manifest of format {FORMAT_VERSION}", reason="bad_manifest")
    for i, shard in enumerate(manifest["shards"]):
        _check_manifest_shard(url, i, shard)
    return manifest


def _check_manifest_shard(url: str, i: int, shard: Any) -> None:
    def bad(field_: str, expected: str) -> DataError:
        return DataError(url, f"shards[{i}]{field_}", expected, reason="bad_manifest")

    if not isinstance(shard, dict):
        raise bad("", f"an object with name, split, samples, bytes and sha256, got {shard!r}")
    name = shard.get("name")
    if not isinstance(name, str) or not _is_shard_name(name):
        raise bad(".name", f"a plain shard file name, train-NNNNNN.tar or test-NNNNNN.tar (no path, no scheme), got "
                  f"{name!r}")
    if shard.get("split") != name.split("-")[0]:
        raise bad(".split", f"'{name.split('-')[0]}', the split its name gives, got {shard.get('split')!r}")
    for key in ("samples", "bytes"):
        value = shard.get(key)
        if not isinstance(value, int) or isinstance(value, bool) or value < 0:
            raise bad(f".{key}", f"a count >= 0, got {value!r}")
    digest = shard.get("sha256")
    if not isinstance(digest, str) or re.fullmatch(r"[0-9a-f]{64}", digest) is None:
        raise bad(".sha256", f"a sha256 hex digest, got {digest!r}")


def manifest_shards(location: str | Path, split: str) -> list[ManifestShard]:
    """The shards of one split of a prepared folder, in name order, as its manifest records them."""
    if split not in SPLITS:
        raise ValueError(f"split: expected one of {SPLITS}, got {split!r}")
    return [ManifestShard(url=join_location(str(location), s["name"]), split=s["split"], samples=s["samples"],
                          size=s["bytes"], sha256=s["sha256"])
            for s in read_manifest(location)["shards"] if s["split"] == split]


# Local shards whose whole file hashed to its manifest's sha256 in this process, by path: (device, inode, size,
# mtime_ns) when it was hashed, and that sha256. A file replaced or rewritten since has another identity.
_VERIFIED: dict[str, tuple[tuple[int, int, int, int], str]] = {}


def _open_local_shard(shard: ManifestShard) -> io.BufferedReader:
    """The shard's file, opened, after its size and sha256 are checked against the manifest (DataError naming the
    shard and the field otherwise). The hash is taken once per file per process, from the opened file itself, so
    what was checked is what is read: each loader worker and rank hashes only the shards it opens (checking at
    pipeline construction would have every worker hash the whole split), and later epochs reuse the result while
    the file keeps its identity (device, inode, size, mtime)."""
    try:
        f = open(shard.url, "rb")
    except FileNotFoundError:
        raise DataError(shard.url, "size", f"{shard.size} bytes as manifest.json records, found no file",
                        reason="missing_shard") from None
    try:
        st = os.fstat(f.fileno())
        if st.st_size != shard.size:
            raise DataError(shard.url, "size", f"{shard.size} bytes as manifest.json records, found {st.st_size} "
                            "(a truncated, corrupt or other shard)", reason="truncated_shard")
        identity = (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns)
        key = os.path.abspath(shard.url)
        if _VERIFIED.get(key) != (identity, shard.sha256):
            digest = _sha256(f)
            if digest != shard.sha256:
                raise _sha256_mismatch(shard, digest)
            _VERIFIED[key] = (identity, shard.sha256)
            f.seek(0)
    except BaseException:
        f.close()
        raise
    return f


def _sha256(f: Any) -> str:
    h = hashlib.sha256()
    while chunk := f.read(1 << 20):
        h.update(chunk)
    return h.hexdigest()


def _sha256_mismatch(shard: ManifestShard, digest: str) -> DataError:
    return DataError(shard.url, "sha256", f"{shard.sha256} as manifest.json records, got {digest} (the shard was "
                     "changed or replaced after prepare)", reason="corrupt_shard")


class _HashingStream:
    """A shard streamed from a URL, hashed and counted as it is read; `check` reads what the tar reader left (the
    end-of-archive padding) and compares size and sha256 with the manifest."""

    def __init__(self, shard: ManifestShard):
        self.shard, self.raw = shard, wds.gopen(shard.url)
        self.hash, self.size = hashlib.sha256(), 0

    def read(self, n: int = -1) -> bytes:
        data = self.raw.read(n)
        self.hash.update(data)
        self.size += len(data)
        return data

    def check(self) -> None:
        while self.read(1 << 20):
            pass
        if self.size != self.shard.size:
            raise DataError(self.shard.url, "size", f"{self.shard.size} bytes as manifest.json records, read "
                            f"{self.size} (a truncated, corrupt or other shard)", reason="truncated_shard")
        if self.hash.hexdigest() != self.shard.sha256:
            raise _sha256_mismatch(self.shard, self.hash.hexdigest())

    def close(self) -> None:
        self.raw.close()


def iter_records(shard: ManifestShard) -> Iterator[dict[str, Any]]:
    """The raw samples (member suffix -> bytes, "__key__", "__url__", and "__split__": the shard's split, which
    `decode_record` checks) of one shard, in order, checked against the manifest: a local shard's size and sha256
    before its first sample (`_open_local_shard`); a URL's as it streams, so a mismatch there raises after its last
    sample, while each sample's own digest still stops a corrupt one before it is yielded. Tar errors and a sample
    count other than the manifest's raise DataError naming the shard too."""
    count, last = 0, None
    try:
        stream = _HashingStream(shard) if _is_url(shard.url) else _open_local_shard(shard)
        with contextlib.closing(stream):
            files = wds.tariterators.tar_file_expander([{"url": shard.url, "stream": stream}])
            for record in wds.tariterators.group_by_keys(files):
                last = record["__key__"]
                count += 1
                yield {**record, "__split__": shard.split}
            if count != shard.samples:
                raise DataError(shard.url, "samples", f"{shard.samples} samples as manifest.json records, read "
                                f"{count} (truncated or corrupt shard)", reason="truncated_shard")
            if isinstance(stream, _HashingStream):
                stream.check()
    except DataError:
        raise
    except Exception as e:  # tarfile, gzip and I/O errors alike: the shard cannot be read past this point
        where = f"the sample after {last}" if last is not None else "its first sample"
        detail = str(e.args[0]).split(" @ ")[0] if e.args else ""  # webdataset appends " @ <stream>"
        raise DataError(shard.url, where, f"a readable tar archive ({type(e).__name__}: {detail})",
                        reason="corrupt_shard") from e


def decode_record(record: dict[str, Any]) -> Sample:
    """A record of `iter_records` -> its Sample, whose meta["split"] must be its shard's split (DataError naming
    the shard and the sample otherwise: a shard of the other split put in its place)."""
    shard = record.get("__url__", "<memory>")
    sample = decode_sample(record, shard)
    if sample.meta.get("split") != record["__split__"]:
        raise DataError(shard, f"{record['__key__']}.meta.json split", f"'{record['__split__']}', the split of its "
                        f"shard, got {sample.meta.get('split')!r}", reason="wrong_split")
    return sample


def read_samples(directory: str | Path, split: str) -> Iterator[Sample]:
    """Every Sample of one split of a finished prepare, in the order written, each shard checked as
    `iter_records` says."""
    for shard in manifest_shards(directory, split):
        for record in iter_records(shard):
            yield decode_record(record)
