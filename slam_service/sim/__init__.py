"""slam_service.sim: seeded worlds, the ray-casting renderer, vehicles + PID, sensors and the sequence
writer (DESIGN.md, Layers). Imports geometry, messages and the writers of io."""

from slam_service.sim.observations import (
    ObservationError,
    ObservationModel,
    PointObservations,
    observe_landmarks,
    observe_trajectory,
    visible_landmarks,
)
from slam_service.sim.render import (
    CameraRenderer,
    PackedWorld,
    RenderedView,
    RenderError,
    RenderOptions,
    cast_rays,
    depth_to_png16,
    render_stereo,
)
from slam_service.sim.sequence import (
    SimulationError,
    SimulationPlan,
    SimulationSummary,
    plan_simulation,
    simulate_sequence,
)
from slam_service.sim.settings import SimulationConfig
from slam_service.sim.world import (
    Box,
    TexturedPlane,
    World,
    WorldError,
    make_room_world,
)

__all__ = [
    "Box",
    "CameraRenderer",
    "ObservationError",
    "ObservationModel",
    "PackedWorld",
    "PointObservations",
    "RenderError",
    "RenderOptions",
    "RenderedView",
    "SimulationConfig",
    "SimulationError",
    "SimulationPlan",
    "SimulationSummary",
    "TexturedPlane",
    "World",
    "WorldError",
    "cast_rays",
    "depth_to_png16",
    "make_room_world",
    "observe_landmarks",
    "observe_trajectory",
    "plan_simulation",
    "render_stereo",
    "simulate_sequence",
    "visible_landmarks",
]
