"""CommonRoad scenario XML (formats 2018b and 2020a) read with the standard library into plain arrays.

Only what the pipeline uses is read: the lanelet network (bounds, successors, neighbours, speed limits,
2020a intersections) and the obstacles (box size, states at integer time steps). Anything malformed raises
DataError naming the file and the element path, e.g. `obstacle[id=42]/trajectory/state[3]/position/point/x`.

Format differences handled here:
- obstacles: 2018b `obstacle` with `role` dynamic|static; 2020a `dynamicObstacle` / `staticObstacle`.
- speed limits: 2018b `lanelet/speedLimit` (m/s); 2020a `trafficSign/trafficSignElement` with a max-speed
  sign id and its `additionalValue` (m/s), referenced from `lanelet/trafficSign@ref`.
- intersections: 2020a only (`intersection/incoming/successors{Right,Straight,Left}@ref`).
"""

from __future__ import annotations

import hashlib
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.errors import DataError

# Max-speed sign ids: Germany (StVO 274) and the USA (MUTCD R2-1), as CommonRoad 2020a writes them.
FLOAT32_MAX = float(np.finfo(np.float32).max)
MAX_SPEED_SIGN_IDS = frozenset({"274", "R2-1"})

# CommonRoad obstacle types -> pipeline.scene.AGENT_TYPES.
VEHICLE_TYPES = frozenset({"car", "truck", "bus", "motorcycle", "priorityVehicle", "taxi", "parkedVehicle"})
OBSTACLE_TYPE_MAP = {
    **{t: "VEHICLE" for t in VEHICLE_TYPES},
    "bicycle": "BICYCLE",
    "pedestrian": "PEDESTRIAN",
    "constructionZone": "CZONE_SIGN",
}


@dataclass
class XmlLanelet:
    id: str
    left: np.ndarray  # (P, 2) float64, left bound in driving direction
    right: np.ndarray  # (P, 2) float64
    successors: list[str] = field(default_factory=list)
    predecessors: list[str] = field(default_factory=list)
    adj_left: str | None = None
    adj_left_same: bool = False  # drivingDir="same"
    adj_right: str | None = None
    adj_right_same: bool = False
    speed_limit: float | None = None  # m/s


@dataclass
class XmlObstacle:
    id: str
    type: str  # CommonRoad type, e.g. "car"
    length: float
    width: float
    static: bool
    steps: np.ndarray  # (N,) int64 time steps, strictly increasing
    xy: np.ndarray  # (N, 2) float64
    orientation: np.ndarray  # (N,) float64, radians


@dataclass
class XmlScenario:
    path: str
    version: str
    benchmark_id: str
    dt: float
    lanelets: list[XmlLanelet]
    obstacles: list[XmlObstacle]
    intersections: list[list[str]]  # per 2020a intersection: the lanelet ids inside it (incomings' successors)


def read_scenario(path: str | Path) -> XmlScenario:
    root = _parse_root(path)
    return _Reader(str(path), root).scenario()


@dataclass
class XmlTraffic:
    """What grouping a folder into traffic windows needs from one file (data_prep.commonroad_windows)."""

    path: str
    signature: str  # traffic_signature
    anchors: dict[str, np.ndarray]  # lanelet id -> first point of its left bound: the map frame
    obstacles: list[XmlObstacle]  # dynamic obstacles


def traffic_signature(path: str | Path) -> str:
    """A hash of every obstacle's id and initial state: files that differ only in their planning problem
    share it. Reads only what it hashes, so the folder can be grouped before anything is built."""
    return _signature(_parse_root(path))


def read_traffic(path: str | Path) -> XmlTraffic:
    """One parse of the file: its traffic signature, lanelet anchors and dynamic obstacles."""
    root = _parse_root(path)
    reader = _Reader(str(path), root)
    anchors = {}
    for node in root.findall("lanelet"):
        lid = node.get("id")
        point = node.find("leftBound/point")
        if lid and point is not None:
            where = f"lanelet[id={lid}]/leftBound/point[0]"
            anchors[lid] = np.array([reader.number(point, "x", where), reader.number(point, "y", where)])
    obstacles = [o for o in (reader.obstacle(n) for n in _obstacle_nodes(root)) if not o.static]
    return XmlTraffic(str(path), _signature(root), anchors, obstacles)


def _signature(root: ET.Element) -> str:
    items = []
    for node in _obstacle_nodes(root):
        init = node.find("initialState")
        vals = [node.get("id", "")]
        if init is not None:
            for sub in ("position/point/x", "position/point/y", "orientation/exact", "time/exact"):
                vals.append(_canonical_number(init.findtext(sub)))
        items.append("|".join(vals))
    return hashlib.sha1("\n".join(sorted(items)).encode()).hexdigest()[:16]


def _canonical_number(text: str | None) -> str:
    """The same value written differently ("0" / "0.0") must hash the same."""
    try:
        return f"{float(text):.4f}"  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return ""


def _parse_root(path: str | Path) -> ET.Element:
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as e:
        raise DataError(path, "xml", f"well-formed XML ({e})", reason="malformed_xml") from None
    except OSError as e:
        raise DataError(path, "file", f"a readable file ({e.strerror})", reason="unreadable_file") from None
    if root.tag != "commonRoad":
        raise DataError(path, "commonRoad", f"a <commonRoad> root element, got <{root.tag}>", reason="not_commonroad")
    return root


def _obstacle_nodes(root: ET.Element) -> list[ET.Element]:
    return root.findall("obstacle") + root.findall("dynamicObstacle") + root.findall("staticObstacle")


class _Reader:
    def __init__(self, path: str, root: ET.Element):
        self.path, self.root = path, root

    def fail(self, field_: str, expected: str, reason: str) -> DataError:
        return DataError(self.path, field_, expected, reason=reason)

    def number(self, node: ET.Element, sub: str, where: str) -> float:
        el = node.find(sub)
        if el is None or el.text is None or not el.text.strip():
            raise self.fail(f"{where}/{sub}", "a number", "missing_element")
        try:
            value = float(el.text)
        except ValueError:
            raise self.fail(f"{where}/{sub}", f"a number, got '{el.text.strip()}'", "bad_number") from None
        if not math.isfinite(value) or abs(value) > FLOAT32_MAX:  # the shards store float32
            raise self.fail(f"{where}/{sub}", f"a finite number float32 can hold, got {el.text.strip()}", "non_finite")
        return value

    def scenario(self) -> XmlScenario:
        version = self.root.get("commonRoadVersion", "")
        dt_text = self.root.get("timeStepSize")
        try:
            dt = float(dt_text) if dt_text is not None else float("nan")
        except ValueError:
            dt = float("nan")
        if not (math.isfinite(dt) and dt > 0):
            raise self.fail("commonRoad@timeStepSize", f"a positive number, got {dt_text!r}", "bad_time_step")
        lanelets = self.lanelets()
        ids = {ll.id for ll in lanelets}
        obstacles = [self.obstacle(n) for n in _obstacle_nodes(self.root)]
        if len({o.id for o in obstacles}) != len(obstacles):
            raise self.fail("obstacle@id", "unique obstacle ids", "duplicate_id")
        return XmlScenario(
            path=self.path,
            version=version,
            benchmark_id=self.root.get("benchmarkID", Path(self.path).stem),
            dt=dt,
            lanelets=lanelets,
            obstacles=obstacles,
            intersections=[self.intersection(n, ids) for n in self.root.findall("intersection")],
        )

    # --- lanelet network -------------------------------------------------------------------------
    def lanelets(self) -> list[XmlLanelet]:
        nodes = self.root.findall("lanelet")
        if not nodes:
            raise self.fail("lanelet", "at least one lanelet (the lanelet network is empty)", "empty_lanelet_network")
        sign_limits = self.sign_speed_limits()
        out = []
        for node in nodes:
            lid = node.get("id")
            if not lid:
                raise self.fail("lanelet@id", "an id attribute", "missing_element")
            where = f"lanelet[id={lid}]"
            ll = XmlLanelet(lid, self.bound(node, "leftBound", where), self.bound(node, "rightBound", where))
            ll.successors = [self.ref(e, f"{where}/successor") for e in node.findall("successor")]
            ll.predecessors = [self.ref(e, f"{where}/predecessor") for e in node.findall("predecessor")]
            for side in ("Left", "Right"):
                e = node.find(f"adjacent{side}")
                if e is not None:
                    setattr(ll, f"adj_{side.lower()}", self.ref(e, f"{where}/adjacent{side}"))
                    setattr(ll, f"adj_{side.lower()}_same", e.get("drivingDir") == "same")
            if node.find("speedLimit") is not None:
                ll.speed_limit = self.number(node, "speedLimit", where)
            limits = [sign_limits[e.get("ref")] for e in node.findall("trafficSign") if e.get("ref") in sign_limits]
            if limits:
                ll.speed_limit = min(limits)
            out.append(ll)
        ids = {ll.id for ll in out}
        if len(ids) != len(out):
            raise self.fail("lanelet@id", "unique lanelet ids", "duplicate_id")
        for ll in out:  # references must resolve: a dangling one means a cut or corrupted file
            for name, refs in (("successor", ll.successors), ("predecessor", ll.predecessors),
                               ("adjacentLeft", [ll.adj_left]), ("adjacentRight", [ll.adj_right])):
                for r in refs:
                    if r is not None and r not in ids:
                        raise self.fail(f"lanelet[id={ll.id}]/{name}@ref", f"an existing lanelet id, got {r}",
                                        "dangling_reference")
        return out

    def bound(self, node: ET.Element, name: str, where: str) -> np.ndarray:
        b = node.find(name)
        if b is None:
            raise self.fail(f"{where}/{name}", "a bound polyline", "missing_element")
        pts = b.findall("point")
        if len(pts) < 2:
            raise self.fail(f"{where}/{name}/point", f"at least 2 points, got {len(pts)}", "missing_element")
        return np.array([[self.number(p, "x", f"{where}/{name}/point[{i}]"),
                          self.number(p, "y", f"{where}/{name}/point[{i}]")] for i, p in enumerate(pts)])

    def ref(self, el: ET.Element, where: str) -> str:
        r = el.get("ref")
        if not r:
            raise self.fail(f"{where}@ref", "a lanelet id", "missing_element")
        return r

    def sign_speed_limits(self) -> dict[str, float]:
        limits: dict[str, float] = {}
        for sign in self.root.findall("trafficSign"):
            sid = sign.get("id", "")
            for k, el in enumerate(sign.findall("trafficSignElement")):
                code = (el.findtext("trafficSignID") or "").strip()
                if code in MAX_SPEED_SIGN_IDS:
                    value = self.number(el, "additionalValue", f"trafficSign[id={sid}]/trafficSignElement[{k}]")
                    limits[sid] = min(value, limits.get(sid, math.inf))
        return limits

    def intersection(self, node: ET.Element, ids: set[str]) -> list[str]:
        where = f"intersection[id={node.get('id', '')}]"
        inside: list[str] = []
        for inc in node.findall("incoming"):
            for tag in ("successorsRight", "successorsStraight", "successorsLeft"):
                for e in inc.findall(tag):
                    r = self.ref(e, f"{where}/incoming/{tag}")
                    if r not in ids:
                        raise self.fail(f"{where}/incoming/{tag}@ref", f"an existing lanelet id, got {r}",
                                        "dangling_reference")
                    if r not in inside:
                        inside.append(r)
        return inside

    # --- obstacles --------------------------------------------------------------------------------
    def obstacle(self, node: ET.Element) -> XmlObstacle:
        oid = node.get("id")
        if not oid:
            raise self.fail(f"{node.tag}@id", "an id attribute", "missing_element")
        where = f"{node.tag}[id={oid}]"
        if node.tag == "obstacle":
            static = (node.findtext("role") or "").strip() == "static"
        else:
            static = node.tag == "staticObstacle"
        otype = (node.findtext("type") or "").strip()
        if not otype:
            raise self.fail(f"{where}/type", "an obstacle type", "missing_element")
        length, width = self.shape(node, where)
        init = node.find("initialState")
        if init is None:
            raise self.fail(f"{where}/initialState", "an initial state", "missing_element")
        states = [(init, f"{where}/initialState")]
        traj = node.find("trajectory")
        if traj is not None:
            states += [(s, f"{where}/trajectory/state[{i}]") for i, s in enumerate(traj.findall("state"))]
        steps = np.empty(len(states), np.int64)
        xy = np.empty((len(states), 2))
        ori = np.empty(len(states))
        for i, (s, w) in enumerate(states):
            t = self.number(s, "time/exact", w)
            if t != int(t):
                raise self.fail(f"{w}/time/exact", f"an integer time step, got {t}", "bad_number")
            steps[i] = int(t)
            xy[i] = self.number(s, "position/point/x", w), self.number(s, "position/point/y", w)
            ori[i] = self.number(s, "orientation/exact", w)
        if len(steps) > 1 and np.any(np.diff(steps) <= 0):
            raise self.fail(f"{where}/trajectory/state/time/exact", "strictly increasing time steps", "bad_time_step")
        return XmlObstacle(oid, otype, length, width, static, steps, xy, ori)

    def shape(self, node: ET.Element, where: str) -> tuple[float, float]:
        rect = node.find("shape/rectangle")
        circle = node.find("shape/circle")
        if rect is not None:
            length = self.number(rect, "length", f"{where}/shape/rectangle")
            width = self.number(rect, "width", f"{where}/shape/rectangle")
            sub = "rectangle"
        elif circle is not None:
            length = width = 2.0 * self.number(circle, "radius", f"{where}/shape/circle")
            sub = "circle"
        else:
            raise self.fail(f"{where}/shape", "a rectangle or circle shape", "missing_element")
        for name, v in (("length", length), ("width", width)):
            if v <= 0:
                fld = f"{where}/shape/{sub}/{name if sub == 'rectangle' else 'radius'}"
                raise self.fail(fld, f"a positive size, got {v}", "zero_size_box")
        return length, width
