"""One held-out highway-env episode run closed loop at 10 Hz.

The episode is reset exactly as the data's (data_prep.highway_env: same environment, seed, expert); for the first
HANDOVER frames (1.5 s, the history a Sample needs) the IDM expert drives, then the ego is a PlanFollower: a
highway-env vehicle moved, step by step, to the rear-axle states the tracker (pipeline.closed_loop.tracker) gives
for the driver's latest plan, its box centre LENGTH / 2 ahead of the rear axle as the data's EGO_PARAMS say.
highway-env checks collisions every step; a crashed ego stays where it stopped, as a crashed vehicle does there.

Traffic (closed_loop.traffic):
- reactive: highway-env's own vehicles (IDM car following, MOBIL lane changes) react to the ego; the intersection's
  spawning runs once a second as in the data.
- replay: every other vehicle follows its recorded states of the same episode driven by the expert (data_prep's
  recording), appearing and leaving when it did there; nothing reacts to the ego (nuPlan's non-reactive agents).

The planner's Sample at frame k is built by the data builder (data_prep.builder.build_sample, cameras rendered) from
everything recorded up to k, and an ego future that only the route is made from: the 4 s the expert would drive from
the ego's current state (a fork of the simulation with the IDM expert in the ego's place). So the route, the command
and the instruction are what the data's would be for a driver in the ego's place, as nuPlan's closed loop gives the
scenario's mission; the planner never sees that future itself (the Sample's expert is not a planner input).
"""

from __future__ import annotations

import copy
from collections import deque

import numpy as np
import shapely
from highway_env.envs.intersection_env import IntersectionEnv
from highway_env.vehicle.kinematics import Vehicle

from data_prep.builder import GlobalScene, Track, build_sample
from data_prep.highway_env import (
    DT,
    EGO_PARAMS,
    SOURCE,
    CurveSpeedIDMVehicle,
    Episode,
    Recording,
    TrackLog,
    drivable_area,
    install_expert,
    make_env,
    raw_state,
)
from data_prep.highway_map import MIRROR
from pipeline.config import RenderConfig, Traffic
from pipeline.pdms.geometry import relative_to_absolute
from pipeline.scene import Sample

HANDOVER = 15  # frames the expert drives before the driver takes over: the 1.5 s of history a Sample needs
PLAN_FRAMES = 5  # frames between plans (0.5 s)
ROUTE_FRAMES = 40  # frames of the expert's continuation the route is matched on (4 s, as the data's window)
TRAFFIC_RADIUS_M = 300.0  # vehicles this far from the ego leave the simulation (checked once a second): highway-v0
# spreads 50 over kilometres, and at the traffic's speed differences none that far reaches the ego in an episode
FORK_RADIUS_M = 150.0  # vehicles farther from the ego are left out of the route fork
SPAWN_FRAMES = 10  # the intersection spawns traffic once a second


class _ExternallyMoved(Vehicle):
    """A vehicle whose motion is set from outside: highway-env's intersection rule still predicts it (at constant
    speed along its heading, as its own prediction does for any vehicle)."""

    def act(self, action=None) -> None:
        pass

    def predict_trajectory_constant_speed(self, times: np.ndarray) -> tuple[list[np.ndarray], list[float]]:
        direction = np.array([np.cos(self.heading), np.sin(self.heading)])
        return [self.position + self.speed * t * direction for t in times], [self.heading] * len(times)


def follow_route(vehicle: CurveSpeedIDMVehicle, route: list) -> None:
    """Give `vehicle` what is left of `route` from its lane on. A vehicle off its route (a planner that missed the
    roundabout's exit or took another turn) is re-routed from there to the route's destination, as a navigation
    system would (highway-env's shortest path; only its own lane when the destination cannot be reached): a route
    that no longer starts where the vehicle is would be ignored, the vehicle taking the nearest next lane at every
    junction, and highway-env logs a warning each time it looks ahead."""
    ahead = [i for i, r in enumerate(route) if r[:2] == vehicle.lane_index[:2]]
    if ahead:
        vehicle.route = route[ahead[0]:]
    elif route:
        vehicle.plan_route_to(route[-1][1])
    else:
        vehicle.route = []


class PlanFollower(_ExternallyMoved):
    """The closed-loop ego: each step moves it to the next queued (x, y, heading, speed) box-centre state in
    highway-env's frame. Keeps the expert's route and target speed, so that the expert can be put back in its place
    (the route fork)."""

    def __init__(self, expert: Vehicle):
        super().__init__(expert.road, np.array(expert.position, float), float(expert.heading), float(expert.speed))
        self.route = list(getattr(expert, "route", None) or [])
        self.target_speed = float(getattr(expert, "target_speed", expert.speed))
        self.queue: deque[tuple[float, float, float, float]] = deque()

    def step(self, dt: float) -> None:
        if self.impact is not None:  # highway-env's push-out of an overlap: a crash
            self.crashed, self.impact = True, None
        if self.crashed:
            self.speed = 0.0
        else:
            if not self.queue:
                raise RuntimeError("closed loop: the ego has no tracked state queued for this step")
            x, y, heading, speed = self.queue.popleft()
            self.position, self.heading, self.speed = np.array([x, y]), heading, speed
        self.on_state_update()


class ReplayTracks:
    """The expert episode's other vehicles, raw highway-env states per frame (shared by every fork, never copied)."""

    def __init__(self, recording: Recording):
        drivable_tracks = [t for t in recording.scene.tracks[1:] if t.type == "VEHICLE"]
        self.tracks = drivable_tracks
        self.raw = [np.concatenate([t.states[:, :2] * MIRROR, -t.states[:, 2:3], t.states[:, 3:5] * MIRROR], axis=1)
                    for t in drivable_tracks]

    def __deepcopy__(self, memo):
        return self

    def sync(self, road, k: int) -> None:
        """Put on the road exactly the replayed vehicles recorded at frame k, at their recorded states."""
        present = {v.replay_index: v for v in road.vehicles if isinstance(v, ReplayVehicle)}
        keep = [v for v in road.vehicles if not isinstance(v, ReplayVehicle)]
        for i, track in enumerate(self.tracks):
            if k >= len(track.valid) or not track.valid[k]:
                continue
            v = present.get(i) or ReplayVehicle(road, self, i, self.tracks[i])
            v.place(k)
            keep.append(v)
        road.vehicles = keep


class ReplayVehicle(_ExternallyMoved):
    """A vehicle of the expert's episode, at its recorded state at every frame; it does not react."""

    def __init__(self, road, source: ReplayTracks, index: int, track: Track):
        super().__init__(road, np.zeros(2), 0.0, 0.0)
        self.source, self.replay_index = source, index
        self.LENGTH, self.WIDTH = track.length, track.width
        self.diagonal = float(np.hypot(self.LENGTH, self.WIDTH))

    def place(self, k: int) -> None:
        x, y, heading, vx, vy = self.source.raw[self.replay_index][k]
        self.position, self.heading, self.speed = np.array([x, y]), float(heading), float(np.hypot(vx, vy))
        self.on_state_update()  # its lane, which the others' car following looks vehicles up by

    def step(self, dt: float) -> None:  # moved by ReplayTracks.sync after every step
        pass


class Simulation:
    """highway-env's road stepped at 10 Hz, with the world's traffic rule. `fork` copies it (the road network and
    the replayed tracks shared, not copied)."""

    def __init__(self, env, replay: ReplayTracks | None, k: int = 0):
        self.env, self.replay, self.k = env, replay, k
        if replay is not None and k == 0:
            others = [v for v in env.road.vehicles if v is env.vehicle]
            env.road.vehicles = others
            replay.sync(env.road, 0)

    @property
    def road(self):
        return self.env.road

    @property
    def ego(self) -> Vehicle:
        return self.env.vehicle

    def set_ego(self, vehicle: Vehicle) -> None:
        road = self.env.road
        road.vehicles[road.vehicles.index(self.env.vehicle)] = vehicle
        self.env.vehicle = vehicle

    def step(self) -> None:
        self.road.step(DT)
        self.k += 1
        if self.replay is not None:
            self.replay.sync(self.road, self.k)
        elif isinstance(self.env, IntersectionEnv) and self.k % SPAWN_FRAMES == 0:
            self.env._clear_vehicles()  # what IntersectionEnv.step does once per (1 Hz) policy step
            self.env._spawn_vehicle(spawn_probability=self.env.config["spawn_probability"])
        if self.replay is None and self.k % SPAWN_FRAMES == 0:  # (replayed vehicles do not act: cheap to keep)
            here = self.ego.position
            self.road.vehicles = [v for v in self.road.vehicles
                                  if np.linalg.norm(v.position - here) <= TRAFFIC_RADIUS_M]

    def fork(self, radius_m: float) -> Simulation:
        """A copy with the vehicles within radius_m of the ego only (the others cannot matter to it for seconds)."""
        memo = {id(self.env.road.network): self.env.road.network}
        if self.replay is not None:
            memo[id(self.replay)] = self.replay
        road, everyone = self.env.road, self.env.road.vehicles
        here = self.ego.position
        road.vehicles = [v for v in everyone if np.linalg.norm(v.position - here) <= radius_m]
        try:
            env = copy.deepcopy(self.env, memo)
        finally:
            road.vehicles = everyone
        if hasattr(env.road, "enforce_road_rules"):  # the intersection's priority rule: pairwise predictions, slow,
            env.road.enforce_road_rules = lambda: None  # and it only sets who yields, not which way anyone goes
        return Simulation(env, self.replay, self.k)


class World:
    """One episode: `with World(...) as world`, then per frame `world.act()`, `world.record()`, optionally
    `world.sample()` and `world.follow(states)`, then `world.step()`. `world.scene()` is the recording so far."""

    def __init__(self, episode: Episode, frames: int, traffic: Traffic, expert: Recording,
                 render: RenderConfig | None):
        """`expert`: data_prep's recording of the episode (its map; the replayed traffic)."""
        self.episode, self.frames, self.traffic, self.render = episode, frames, traffic, render
        self.map = expert.scene.map
        self._expert = expert
        self.log = TrackLog(frames + ROUTE_FRAMES + PLAN_FRAMES)  # room for the route fork's frames
        self.sim: Simulation | None = None
        self._expert_vehicle = None

    def __enter__(self) -> World:
        env = make_env(self.episode.env_id)
        try:
            env.reset(seed=self.episode.seed)
            _, expert = install_expert(env)
        except BaseException:
            env.close()
            raise
        self._expert_vehicle = expert
        replay = ReplayTracks(self._expert) if self.traffic == Traffic.replay else None
        self.sim = Simulation(env, replay)
        return self

    def __exit__(self, *exc) -> None:
        self.sim.env.close()

    @property
    def k(self) -> int:
        return self.sim.k

    @property
    def ego(self) -> Vehicle:
        return self.sim.ego

    @property
    def crashed(self) -> bool:
        return bool(self.sim.ego.crashed)

    def act(self) -> None:
        """Every vehicle decides its action for this step (the follower has none)."""
        self.sim.road.act()

    def record(self) -> None:
        self.log.record(self.k, self.sim.ego, self.sim.road)

    def step(self) -> None:
        self.sim.step()

    def hand_over(self) -> PlanFollower:
        """Replace the expert by a PlanFollower at its state."""
        expert = self.sim.ego
        follower = PlanFollower(expert)
        self.log.replace(expert, follower)
        self.sim.set_ego(follower)
        return follower

    def follow(self, states_centre: np.ndarray) -> None:
        """Queue (F, 3 + 1) project-frame box-centre x, y, heading and speed for the follower's next F steps."""
        follower = self.sim.ego
        if not isinstance(follower, PlanFollower):
            raise RuntimeError("closed loop: follow() before hand_over()")
        follower.queue.clear()
        for x, y, h, v in np.asarray(states_centre, np.float64):
            follower.queue.append((float(x), float(-y), float(-h), float(v)))

    def expert_future(self, frames: int = ROUTE_FRAMES) -> np.ndarray:
        """(frames, 5) raw states of the IDM expert driving on from the ego's current state in a fork."""
        fork = self.sim.fork(FORK_RADIUS_M)
        ego = fork.ego
        expert = CurveSpeedIDMVehicle(fork.road, np.array(ego.position, float), heading=float(ego.heading),
                                      speed=float(ego.speed), target_lane_index=ego.lane_index,
                                      target_speed=float(getattr(ego, "target_speed", ego.speed)))
        follow_route(expert, list(getattr(ego, "route", None) or []))
        expert.crashed = bool(ego.crashed)
        fork.set_ego(expert)
        out = np.zeros((frames, 5))
        expert.act()
        for f in range(frames):
            fork.step()
            out[f] = raw_state(expert)
            if f < frames - 1:
                fork.road.act()
        return out

    def scene(self, future: np.ndarray | None = None) -> GlobalScene:
        """The recording up to the current frame as a GlobalScene; `future` (F, 5) raw states continue the ego's
        track after it (the route fork's)."""
        k = self.k
        log = self.log
        tracks = []
        drivable = self.drivable
        for i in range(len(log.kind)):
            raw, valid = log.state[i].copy(), log.valid[i].copy()
            valid[k + 1:] = False
            if i == 0 and future is not None:
                raw[k + 1:k + 1 + len(future)] = future
                valid[k + 1:k + 1 + len(future)] = True
            tracks.append(log.track(i, raw, valid, None if i == 0 else drivable))
        return GlobalScene(source=SOURCE, log=self.episode.log, tracks=tracks, map=self.map, dt=DT,
                           location=self.episode.env_id)

    @property
    def drivable(self) -> shapely.Geometry:
        if not hasattr(self, "_drivable"):
            self._drivable = drivable_area(self.map)
        return self._drivable

    def sample(self) -> Sample:
        """The driver's Sample at the current frame (recorded; see the module docstring for its route)."""
        scene = self.scene(self.expert_future())
        sample = build_sample(scene, 0, self.k, ego_params=EGO_PARAMS, render=self.render)
        sample.meta["split"] = self.episode.split
        return sample


def centre_states(origin: np.ndarray, rear_local: np.ndarray) -> np.ndarray:
    """(F, >=4) rear-axle x, y, heading, speed in the ego frame at `origin` (global rear-axle pose) -> (F, 4) the
    box centre's global x, y, heading and the speed (the data's EGO_PARAMS: centre LENGTH / 2 ahead)."""
    rear = relative_to_absolute(np.asarray(origin, np.float64), np.asarray(rear_local, np.float64)[:, :3])
    d = EGO_PARAMS.rear_axle_to_center
    centre = rear.copy()
    centre[:, 0] += d * np.cos(rear[:, 2])
    centre[:, 1] += d * np.sin(rear[:, 2])
    return np.concatenate([centre, np.asarray(rear_local, np.float64)[:, 3:4]], axis=1)
