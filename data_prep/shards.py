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
|                     | cameras ([frames, cameras] of the cam*.png members, or null: none)              |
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
truncated or corrupt (DataError naming the shard).
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import webdataset as wds
from PIL import Image

from pipeline.errors import DataError
from pipeline.io import atomic_write_json
from pipeline.scene import AGENT_FRAMES, FUTURE_STEPS, HISTORY_STEPS, Agents, Lane, MapData, MapPolygon, Sample

FORMAT_VERSION = 1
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
    source: str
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
    a bug in its source: ValueError naming the sample and the field."""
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
    return EncodedSample(split=sample.meta["split"], source=str(sample.meta.get("source", "")), members=members)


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
        scalars = (doc["command"], doc["instruction"], doc["meta"], doc["route_lane_ids"], doc["cameras"])
    except (KeyError, TypeError, ValueError) as e:
        raise bad("meta.json", f"the map structure and scalar fields of format {FORMAT_VERSION} ({e!r})") from None
    command, instruction, meta, route_lane_ids, camera_grid = scalars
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
        map=MapData(polygons=polygons, lanes=lanes, route=arrays["route.npy"], route_lane_ids=list(route_lane_ids)),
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


def _is_shard_name(name: str) -> bool:
    split, _, rest = name.partition("-")
    return split in SPLITS and rest.endswith(".tar") and rest[:-4].isdigit()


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
    Used as a context manager, an exception aborts: the shard being written is deleted, no manifest is written."""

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


# ---------------------------------------------------------------------------------------------------- reading


def join_location(location: str, name: str) -> str:
    """A member of a prepared folder given as a local directory or a URL prefix (http://, gs://, ...)."""
    return f"{location.rstrip('/')}/{name}" if "://" in location else str(Path(location) / name)


def read_manifest(location: str | Path) -> dict:
    """The manifest of a prepared folder (local directory or URL prefix). DataError when it is absent: the
    prepare did not finish, or this is not a prepared folder."""
    url = join_location(str(location), MANIFEST)
    try:
        with wds.gopen(url) as f:
            manifest = json.loads(f.read())
    except (OSError, ValueError) as e:
        raise DataError(url, MANIFEST, "the manifest that prepare writes last (an unfinished or absent prepare "
                        f"has none): {e}", reason="missing_manifest") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT_VERSION or not isinstance(
            manifest.get("shards"), list):
        raise DataError(url, "format", f"a shard manifest of format {FORMAT_VERSION}", reason="bad_manifest")
    return manifest


def split_shards(manifest: dict, split: str) -> list[dict]:
    if split not in SPLITS:
        raise ValueError(f"split: expected one of {SPLITS}, got {split!r}")
    return [s for s in manifest["shards"] if s["split"] == split]


def iter_records(url: str, expected_samples: int | None = None) -> Iterator[dict[str, Any]]:
    """The raw samples (member suffix -> bytes, "__key__", "__url__") of one shard, in order. Tar errors and a
    sample count other than the manifest's (a tar cut at a member boundary or past a bad header reads as a
    shorter archive) raise DataError naming the shard."""
    count, last = 0, None
    try:
        with wds.gopen(url) as stream:
            files = wds.tariterators.tar_file_expander([{"url": url, "stream": stream}])
            for record in wds.tariterators.group_by_keys(files):
                last = record["__key__"]
                count += 1
                yield record
    except DataError:
        raise
    except Exception as e:  # tarfile, gzip and I/O errors alike: the shard cannot be read past this point
        where = f"the sample after {last}" if last is not None else "its first sample"
        detail = str(e.args[0]).split(" @ ")[0] if e.args else ""  # webdataset appends " @ <stream>"
        raise DataError(url, where, f"a readable tar archive ({type(e).__name__}: {detail})",
                        reason="corrupt_shard") from e
    if expected_samples is not None and count != expected_samples:
        raise DataError(url, "samples", f"{expected_samples} samples as manifest.json records, read {count} "
                        "(truncated or corrupt shard)", reason="truncated_shard")


def decode_record(record: dict[str, Any]) -> Sample:
    return decode_sample(record, record.get("__url__", "<memory>"))


def read_samples(directory: str | Path, split: str) -> Iterator[Sample]:
    """Every Sample of one split of a finished prepare, in the order written. Shards whose size differs from
    the manifest's, or that fail any check while reading, raise DataError naming the shard."""
    directory = str(directory)
    manifest = read_manifest(directory)
    for shard in split_shards(manifest, split):
        url = join_location(directory, shard["name"])
        if "://" not in url:
            size = Path(url).stat().st_size if Path(url).exists() else None
            if size != shard["bytes"]:
                raise DataError(url, "size", f"{shard['bytes']} bytes as manifest.json records, found "
                                f"{'no file' if size is None else size}", reason="truncated_shard")
        for record in iter_records(url, shard["samples"]):
            yield decode_record(record)

