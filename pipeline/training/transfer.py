"""Cross-dataset evaluation: what a checkpoint trained on, what a prepared folder holds, and whether the one can be
evaluated on the other.

    record = check_transfer("outputs/ngsim_route/sft/last.ckpt", "data/scenarionet", planner.spec)
    record["trained_on"]      # [{location, content_hash, share, stage, sources}]: SFT's data.out, or each folder of
                              # its train.mix; for an RL checkpoint also the folder of its rollout scenes
    record["evaluated_on"]    # {location, content_hash, sources}

The checkpoint's run record (pipeline.training.checkpoint) names the folders it trained on by location and content
hash; a folder still there with that hash gives its source names and camera settings, one that has changed or gone
gives `sources: null` and only the model's own requirements are checked. The evaluated folder must fit the model
(cameras on, of its image size and count) and have the training folders' camera settings (data_prep.compat). The
token grid and the route points are the checkpoint's own (stages.common refuses overrides of them): a source's
experts that leave the grid are clamped to its edge, which the evaluation reports as experts_off_grid.
"""

from __future__ import annotations

from data_prep.compat import check_fits_model, check_same_cameras
from data_prep.shards import read_manifest
from pipeline.errors import DataError
from pipeline.model.checkpoint import read_checkpoint
from pipeline.model.spec import ModelSpec
from pipeline.training.checkpoint import RL_RUN_INFO, RUN_INFO


def folder_record(location: str) -> dict:
    """A prepared folder's location, content hash and source names (as its manifest counts them)."""
    manifest = read_manifest(location)
    return {"location": location, "content_hash": manifest["content_hash"], "sources": sorted(manifest["sources"])}


def trained_on(checkpoint: str) -> list[dict]:
    """The folders the checkpoint's runs trained on: SFT's, each with its share of the SFT samples, then an RL
    checkpoint's rollout folder (share None); each with its stage and, where the folder is still there with the
    recorded content hash, its source names (None otherwise; [] without run records)."""
    records = read_checkpoint(checkpoint, mmap=True)  # the records only: the weights stay on disk
    data = (records.get(RUN_INFO) or {}).get("data") or {}
    folders = data.get("mix") or ([{**data, "share": 1.0}] if "location" in data else [])
    folders = [{**f, "stage": "sft"} for f in folders]
    rl = (records.get(RL_RUN_INFO) or {}).get("data")
    if rl:
        folders.append({**rl, "share": None, "stage": "rl"})
    out = []
    for folder in folders:
        try:
            now = folder_record(folder["location"])
        except DataError:
            now = {"content_hash": None}
        same = now["content_hash"] == folder["content_hash"]
        out.append({"location": folder["location"], "content_hash": folder["content_hash"], "share": folder["share"],
                    "stage": folder["stage"], "sources": now["sources"] if same else None})
    return out


def check_transfer(checkpoint: str, location: str, spec: ModelSpec) -> dict:
    """The checkpoint's training folders and the evaluated folder, after checking that the folder fits the model and
    was rendered as the training folders still there were (DataError naming the folder's manifest and field)."""
    check_fits_model(location, spec)
    trained = trained_on(checkpoint)
    still_there = [f["location"] for f in trained if f["sources"] is not None]
    if still_there:  # a mix's folders were checked alike when it trained
        check_same_cameras(still_there[0], [location])
    return {"trained_on": trained, "evaluated_on": folder_record(location)}
