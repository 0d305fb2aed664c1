"""One forest field rendered by Drake: SceneGraph, a VTK render engine and an ``RgbdSensor``.

The reference for ``camera.py``'s analytic depth images (``tests/test_forest_camera.py``,
``tools/bench_depth.py``). Every geometry is anchored in the world frame with perception
properties:

- each cylinder a ``Cylinder(r, CYLINDER_LENGTH)`` centred at (x, y, 0), so it passes through
  the ground and the ceiling;
- the side walls ``Box(wall_thickness, L, L_z)`` centred at ``x = +-wall_x``;
- the ceiling a ``SLAB_THICKNESS`` thick box whose lower face is at ``z = ceiling_z``, the
  ground one whose top face is at ``z = 0``.

The walls, ground and ceiling reach ``SCENE_MARGIN`` beyond the field and the poses (in x and
y), far more than a ray travels within the sensor's depth range.

The sensor is a ``DepthRenderCamera`` on ``CameraInfo(width, height, fov_y)`` with
``ClippingRange(NEAR, 2 max_depth)`` and ``DepthRange(NEAR, max_depth)``; its pose
``X_WB`` is set in the context for each image (the sensor body frame B is the camera frame C:
+Z optical axis, +X right, +Y down; ``camera.camera_rotation``). Drake's 32-bit depth image
holds z-depth [m]; a pixel whose depth exceeds the range's maximum, or that sees nothing within
the clipping range, is ``inf`` (``ImageTraits<kDepth32F>::kTooFar``; both measured). The
clipping and depth ranges start at the same ``NEAR``, so geometry nearer than that is clipped
rather than reported as 0 (``kTooClose``).

``MakeRenderEngineVtk(RenderEngineVtkParams())`` renders without a display; the module imports
Drake at the top, so import it only where Drake's renderer is wanted.
"""

from __future__ import annotations

import numpy as np
from pydrake.geometry import (
    Box,
    ClippingRange,
    Cylinder,
    DepthRange,
    DepthRenderCamera,
    GeometryInstance,
    MakeRenderEngineVtk,
    PerceptionProperties,
    RenderCameraCore,
    RenderEngineVtkParams,
    RenderLabel,
    SceneGraph,
)
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.sensors import CameraInfo, RgbdSensor

from drake_funnels.scenarios.forest.camera import (
    CameraConfig,
    camera_positions,
    camera_rotation,
    check_poses,
)
from drake_funnels.scenarios.forest.field import ForestBatch

RENDERER = "forest_vtk"
#: Near end of the clipping and depth ranges [m].
NEAR = 0.01
#: Length of each cylinder [m] (centred at z = 0).
CYLINDER_LENGTH = 100.0
#: Thickness of the ground and ceiling boxes [m].
SLAB_THICKNESS = 0.2
#: How far [m] the walls, ground and ceiling reach beyond the field and the poses.
SCENE_MARGIN = 50.0


class ForestRenderer:
    """A Drake diagram (SceneGraph + ``RgbdSensor``) of field ``env_index`` of ``batch``;
    :meth:`depth` renders the depth image at a drone position.

    ``extent``: (x_lo, x_hi, y_lo, y_hi) [m] the drone positions may take (the walls, ground and
    ceiling cover it plus ``SCENE_MARGIN``); default the field's wall-to-wall box.
    """

    def __init__(
        self,
        batch: ForestBatch,
        env_index: int,
        config: CameraConfig | None = None,
        extent: tuple[float, float, float, float] | None = None,
    ):
        config = CameraConfig() if config is None else config
        (env_index,), _ = check_poses(batch, [env_index], np.zeros((1, 3)))
        self.config = config
        forest = batch.config
        if extent is None:
            ys = batch.centres[env_index, :, 1]
            y_lo, y_hi = min(forest.start[1], *ys, 0.0), max(forest.start[1], *ys, 0.0)
            extent = (-forest.wall_x, forest.wall_x, y_lo, y_hi)
        x_lo, x_hi, y_lo, y_hi = (float(v) for v in extent)

        builder = DiagramBuilder()
        scene_graph = builder.AddSystem(SceneGraph())
        scene_graph.AddRenderer(RENDERER, MakeRenderEngineVtk(RenderEngineVtkParams()))
        source = scene_graph.RegisterSource("forest")
        shapes = []
        for (x, y), r in zip(batch.centres[env_index], batch.radii[env_index], strict=True):
            shapes.append((Cylinder(float(r), CYLINDER_LENGTH), (x, y, 0.0)))
        half_x = max(forest.wall_x, abs(x_lo), abs(x_hi)) + SCENE_MARGIN
        length, y_mid = (y_hi - y_lo) + 2 * SCENE_MARGIN, 0.5 * (y_lo + y_hi)
        height = forest.ceiling_z + 2 * SCENE_MARGIN
        for side in (-1.0, 1.0):
            wall = Box(forest.wall_thickness, length, height)
            shapes.append((wall, (side * forest.wall_x, y_mid, 0.5 * forest.ceiling_z)))
        slab = Box(2 * half_x, length, SLAB_THICKNESS)
        shapes.append((slab, (0.0, y_mid, forest.ceiling_z + 0.5 * SLAB_THICKNESS)))
        shapes.append((slab, (0.0, y_mid, -0.5 * SLAB_THICKNESS)))
        for i, (shape, p) in enumerate(shapes):
            instance = GeometryInstance(RigidTransform(np.asarray(p, float)), shape, f"g{i}")
            properties = PerceptionProperties()
            properties.AddProperty("label", "id", RenderLabel(i + 1))
            instance.set_perception_properties(properties)
            scene_graph.RegisterAnchoredGeometry(source, instance)

        core = RenderCameraCore(
            RENDERER,
            CameraInfo(config.width, config.height, np.radians(config.fov_deg)),
            ClippingRange(NEAR, 2.0 * config.max_depth),
            RigidTransform(),
        )
        camera = DepthRenderCamera(core, DepthRange(NEAR, config.max_depth))
        self.sensor = builder.AddSystem(
            RgbdSensor(scene_graph.world_frame_id(), RigidTransform(), camera, False)
        )
        builder.Connect(scene_graph.get_query_output_port(), self.sensor.query_object_input_port())
        self.diagram = builder.Build()
        self.context = self.diagram.CreateDefaultContext()
        self.sensor_context = self.sensor.GetMyMutableContextFromRoot(self.context)
        self.rotation = RotationMatrix(camera_rotation(config))

    def depth(self, position: np.ndarray) -> np.ndarray:
        """(H, W) float32 z-depth [m] seen from the drone position ``position`` (3,) [m]
        (inf beyond ``max_depth``, module docstring)."""
        (camera,) = camera_positions(np.reshape(position, (1, 3)), self.config)
        self.sensor.SetX_PB(self.sensor_context, RigidTransform(self.rotation, camera))
        image = self.sensor.depth_image_32F_output_port().Eval(self.sensor_context)
        return np.array(image.data[:, :, 0], dtype=np.float32)


def drake_depth_images(
    batch: ForestBatch, env_index: int, positions: np.ndarray, config: CameraConfig | None = None
) -> np.ndarray:
    """(R, H, W) float32 z-depth [m] rendered by Drake's ``RgbdSensor`` for field
    ``env_index`` of ``batch`` at the drone positions ``positions`` (R, 3) [m]: inf beyond
    ``config.max_depth`` (module docstring)."""
    config = CameraConfig() if config is None else config
    count = np.shape(positions)[0] if np.ndim(positions) else 0
    _, positions = check_poses(batch, np.full(count, env_index), positions)
    extent = None
    if len(positions):
        forest = batch.config
        ys = np.concatenate([batch.centres[env_index, :, 1], positions[:, 1]])
        x = max(forest.wall_x, float(np.abs(positions[:, 0]).max()))
        extent = (-x, x, float(ys.min()), float(ys.max()))
    renderer = ForestRenderer(batch, env_index, config, extent)
    images = np.empty((len(positions), config.height, config.width), dtype=np.float32)
    for i, p in enumerate(positions):
        images[i] = renderer.depth(p)
    return images
