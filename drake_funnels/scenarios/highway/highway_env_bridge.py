"""highway-env as the reference for ``HighwayBatch``: our traffic as highway-env vehicles.

``make_road(batch, index)`` builds highway-env's ``Road`` on
``RoadNetwork.straight_road_network(num_lanes)`` (the same coordinates as our road frame;
the lanes run from x = -100 m so the road is drawn behind the ego) with
one ``ScheduledSpeedVehicle`` per other vehicle of environment ``index``. Stepping it with
highway-env's own loop (``road.act(); road.step(dt)``, i.e. ``Vehicle.step``'s kinematics)
reproduces ``batch.positions`` when ``dt`` divides the speed-switch period, so every switch
falls on a step (``simulate``); ``draw`` renders an environment with highway-env's graphics.
Importing this module imports highway-env and pygame.
"""

from __future__ import annotations

import numpy as np
import pygame
from highway_env.road.graphics import RoadGraphics, WorldSurface
from highway_env.road.lane import StraightLane
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.kinematics import Vehicle

from drake_funnels.scenarios.highway.traffic import HighwayBatch, HighwayScenarioConfig

# The lanes start this far behind x = 0 so that the road is drawn behind the ego too.
ROAD_START = -100.0  # [m]
ROAD_LENGTH = 10_100.0  # [m]

# Slack for deciding which constant-speed segment a float clock is in: a clock that is a
# sum of dt's may land a few ulps short of a switch time it should already have reached.
_CLOCK_SLACK = 1e-9  # [s]


class ScheduledSpeedVehicle(Vehicle):
    """A highway-env vehicle that keeps heading 0 in its lane and drives its speed schedule.

    It ignores every action and every other vehicle (``act`` only reads the schedule), and it
    is not collidable, so highway-env never pushes it (same-lane vehicles pass through each
    other, as in ``HighwayBatch``). During a step starting at clock time t it drives at
    ``speed_schedule[floor(t / switch_period)]``; past the schedule it holds the last speed.
    """

    def __init__(
        self,
        road: Road,
        position,
        speed_schedule,
        switch_period: float,
        clock: float = 0.0,
    ):
        schedule = np.asarray(speed_schedule, dtype=float)
        if schedule.ndim != 1 or schedule.size == 0 or np.any(schedule < 0):
            raise ValueError(
                f"speed_schedule must be a non-empty 1-d array of speeds >= 0, got {schedule!r}"
            )
        if not switch_period > 0:
            raise ValueError(f"switch_period must be positive, got {switch_period!r}")
        self.speed_schedule = schedule
        self.switch_period = float(switch_period)
        self.clock = float(clock)  # [s], advanced by step(dt)
        super().__init__(road, position, heading=0.0, speed=self.scheduled_speed())
        self.collidable = False
        self.check_collisions = False

    def scheduled_speed(self) -> float:
        segment = int(np.floor(self.clock / self.switch_period + _CLOCK_SLACK))
        return float(self.speed_schedule[min(max(segment, 0), self.speed_schedule.size - 1)])

    def act(self, action=None) -> None:
        """No reaction: zero steering and acceleration, speed from the schedule."""
        self.action = {"steering": 0.0, "acceleration": 0.0}
        self.speed = self.scheduled_speed()

    def step(self, dt: float) -> None:
        super().step(dt)
        self.clock += dt


def check_lane_width(config: HighwayScenarioConfig) -> None:
    if config.lane_width != StraightLane.DEFAULT_WIDTH:
        raise ValueError(
            f"highway-env's straight road has {StraightLane.DEFAULT_WIDTH} m lanes; the config "
            f"asks for lane_width {config.lane_width!r} m"
        )


def make_road(batch: HighwayBatch, index: int, time: float = 0.0) -> Road:
    """highway-env ``Road`` holding environment ``index`` of ``batch`` at ``time`` [s].

    The vehicles are ``ScheduledSpeedVehicle``s in ``batch`` order, placed at
    ``batch.positions(time)`` with their clocks at ``time``. The ego is not added.
    """
    config = batch.config
    check_lane_width(config)
    if not 0 <= index < len(batch):
        raise ValueError(f"index {index!r} is outside the batch of {len(batch)} environments")
    network = RoadNetwork.straight_road_network(
        config.num_lanes, start=ROAD_START, length=ROAD_LENGTH
    )
    road = Road(
        network=network,
        np_random=np.random.RandomState(int(batch.seeds[index])),  # unused by our vehicles
        record_history=False,
    )
    x = batch.positions(time)[index]
    y = batch.vehicle_y[index]
    for j in range(config.num_vehicles):
        road.vehicles.append(
            ScheduledSpeedVehicle(
                road,
                [x[j], y[j]],
                batch.speeds[index, j],
                config.speed_switch_period,
                clock=time,
            )
        )
    return road


def simulate(batch: HighwayBatch, index: int, dt: float, num_steps: int) -> np.ndarray:
    """Steps highway-env from t = 0 and returns the vehicles' positions (num_steps + 1, V, 2)
    [m] at t = 0, dt, ..., num_steps dt. ``dt`` must divide the speed-switch period."""
    period = batch.config.speed_switch_period
    ratio = period / dt if dt > 0 else np.nan
    if not (np.isfinite(ratio) and abs(ratio - round(ratio)) <= 1e-12 * ratio and ratio >= 1):
        raise ValueError(f"dt {dt!r} s must divide the speed-switch period {period!r} s")
    road = make_road(batch, index)
    out = [np.array([v.position for v in road.vehicles]).reshape(-1, 2)]
    for _ in range(num_steps):
        road.act()
        road.step(dt)
        out.append(np.array([v.position for v in road.vehicles]).reshape(-1, 2))
    return np.stack(out)


def make_surface(size: tuple[int, int]) -> WorldSurface:
    """An offscreen highway-env ``WorldSurface`` of ``size`` (width, height) [px]."""
    return WorldSurface(size, 0, pygame.Surface(size))


def draw(
    surface: WorldSurface,
    batch: HighwayBatch,
    index: int,
    time: float,
    ego_pose,
    ego_speed: float,
    ego_color: tuple[int, int, int],
    scaling: float,
    centering_position: tuple[float, float],
    boxes=(),
) -> np.ndarray:
    """Environment ``index`` of ``batch`` at ``time`` [s] with the ego at ``ego_pose`` (x, y,
    heading), drawn by highway-env on ``surface``: an RGB image (height, width, 3) following
    the ego in x, centred on the road in y, flipped so that +y (left) is up.

    ``boxes``: ``(x_lo, x_hi, y_lo, y_hi, rgba)`` groups (arrays of road-frame bounds [m] and
    an (r, g, b, a) colour, 0..255) drawn translucent over the road, under the vehicles."""
    road = make_road(batch, index, time=time)
    ego = Vehicle(road, ego_pose[:2], heading=ego_pose[2])
    ego.speed = ego_speed
    ego.color = ego_color
    road.vehicles.append(ego)
    surface.scaling = scaling
    surface.centering_position = list(centering_position)
    surface.move_display_window_to([ego.position[0], np.mean(batch.config.road_y_limits)])
    RoadGraphics.display(road, surface)
    if boxes:
        overlay = pygame.Surface(surface.get_size(), pygame.SRCALPHA)
        for x_lo, x_hi, y_lo, y_hi, rgba in boxes:
            for corners in zip(x_lo, x_hi, y_lo, y_hi, strict=True):
                (px0, py0), (px1, py1) = (surface.pos2pix(*c) for c in _corners(*corners))
                rect = pygame.Rect(
                    min(px0, px1), min(py0, py1), abs(px1 - px0) + 1, abs(py1 - py0) + 1
                )
                pygame.draw.rect(overlay, rgba, rect)
        surface.blit(overlay, (0, 0))
    RoadGraphics.display_traffic(road, surface, offscreen=True)
    image = np.moveaxis(pygame.surfarray.array3d(surface), 0, 1)  # (H, W, 3)
    return np.ascontiguousarray(image[::-1])


def _corners(x_lo, x_hi, y_lo, y_hi):
    """The (x, y) of a box's lower and upper corner."""
    return (x_lo, y_lo), (x_hi, y_hi)
