"""Plants and the tracking env. A new plant: subclass EulerLagrangePlant, then register_plant."""

from metarl.envs.backends import BACKENDS
from metarl.envs.events import EventsConfig
from metarl.envs.friction import FrictionConfig
from metarl.envs.manipulator import Manipulator2DoF
from metarl.envs.plant import ACCEL_SIGNATURE, EulerLagrangePlant
from metarl.envs.reference import RecordingConfig, ReferenceConfig, TFSReference, TrackedReferenceConfig
from metarl.envs.registry import PLANTS, make_plant, register_plant
from metarl.envs.tracking_env import SimulationDiverged, TrackingEnv, TrackingEnvConfig

__all__ = [
    "ACCEL_SIGNATURE",
    "BACKENDS",
    "EventsConfig",
    "FrictionConfig",
    "Manipulator2DoF",
    "EulerLagrangePlant",
    "ReferenceConfig",
    "RecordingConfig",
    "TrackedReferenceConfig",
    "TFSReference",
    "SimulationDiverged",
    "TrackingEnv",
    "TrackingEnvConfig",
    "PLANTS",
    "register_plant",
    "make_plant",
]
